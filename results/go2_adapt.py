"""The adaptation comparison's screens: each policy on the held-out variants in the deploy loop, one CSV row per
(policy, screen) with its falls and the one-axis command segments tracked within the bars (go2_eval.BARS).

    python results/go2_adapt.py runs/ad_h5_s1/policy_100.pt runs/ad_h25_s1/policy_100.pt ...

Screens: the default script on every variant (18 cells); stepping right and turning right for 8 s (6 cells each);
the script with the training env's sensor noise, 5 trials per variant (90 cells); clutter at 0.5 m/s on the
training model, 20 layouts (falls). Appends to results/go2_adapt.csv and skips the (policy, screen) rows it
already holds, so an interrupted screen resumes where it stopped.
"""
import contextlib
import csv
import io
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import go2_eval  # noqa: E402

CSV = os.path.join(os.path.dirname(os.path.abspath(__file__)), "go2_adapt.csv")
FIELDS = ["policy", "history", "global_step", "screen", "runs", "falls", "cells_met", "cells_total"]
SCREENS = {"script": ["--variants"],
           "right": ["--variants", "--cmd", "0", "-0.4", "0", "--duration", "8"],
           "turn_right": ["--variants", "--cmd", "0", "0", "-0.8", "--duration", "8"],
           "noise": ["--variants", "--sensor-noise", "--trials", "5"],
           "clutter": ["--terrain", "clutter", "--cmd", "0.5", "0", "0", "--trials", "20"]}


def main(policies):
    done = set()
    if os.path.exists(CSV):
        with open(CSV) as f:
            done = {(r["policy"], r["screen"]) for r in csv.DictReader(f)}
    torch.set_num_threads(1)
    for path in policies:
        meta = go2_eval.go2_deploy.load_policy(path)[1]
        for screen, flags in SCREENS.items():
            if (path, screen) in done:
                continue
            with contextlib.redirect_stdout(io.StringIO()):
                results = go2_eval.run(go2_eval.go2_deploy.parse_args(["--policy", path, *flags], cls=go2_eval.Args))
            met, total = go2_eval.cells_within_bars(results)
            row = dict(policy=path, history=meta.get("obs_history", 1), global_step=meta.get("global_step"),
                       screen=screen, runs=len(results), falls=sum(r["fell"] for r in results),
                       cells_met=met if screen != "clutter" else "", cells_total=total if screen != "clutter" else "")
            new = not os.path.exists(CSV)
            with open(CSV, "a", newline="") as f:
                w = csv.DictWriter(f, FIELDS)
                if new:
                    w.writeheader()
                w.writerow(row)
            print(", ".join(f"{k} {v}" for k, v in row.items()), flush=True)


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except go2_eval.DeployError as e:
        sys.exit(f"error: {e}")
