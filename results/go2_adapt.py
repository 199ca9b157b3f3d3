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


def plot(out):
    """The default script's cells met against the run's step, a line per run folder (runs/<run>/policy_<i>.pt)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    with open(CSV) as f:
        rows = [r for r in csv.DictReader(f) if r["screen"] == "script"]
    curves = {}
    for r in rows:
        if r["policy"].startswith("runs/"):
            curves.setdefault(r["policy"].split("/")[1], []).append((int(r["global_step"]) / 1e6, int(r["cells_met"])))
    shipped = [int(r["cells_met"]) for r in rows if r["policy"] == "assets/go2/policy.pt"][:1]
    fig, ax = plt.subplots(figsize=(7, 3.8))
    # colour: the input named in the run folder (h5, h25, est); solid: the ft_ runs (std 0.1, lambda 1)
    colour = lambda run: "C2" if "est" in run else "C1" if "h25" in run else "C0"  # noqa: E731
    for run, pts in sorted(curves.items()):
        x, y = zip(*([(0.0, shipped[0])] if shipped else []) + sorted(pts))
        ax.plot(x, y, marker="o", ms=3, color=colour(run), ls="-" if run.startswith("ft_") else "--", label=run)
    ax.set(xlabel="fine-tune steps from assets/go2/checkpoint.pt (M)",
           ylabel="cells met of 18 (default script, 6 variants)", ylim=(-0.5, 18.5))
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main(argv):
    if argv[:1] == ["--plot"] and len(argv) == 2:
        return plot(argv[1])
    screens = list(SCREENS)
    if argv[:1] == ["--screens"]:
        screens, argv = argv[1].split(","), argv[2:]
        if not set(screens) <= set(SCREENS):
            raise go2_eval.DeployError(f"--screens takes some of {','.join(SCREENS)}, got {','.join(screens)}")
    if not argv or any(a.startswith("--") for a in argv):
        raise go2_eval.DeployError("usage: go2_adapt.py [--screens S,...] POLICY... | --plot OUT.png")
    metas = {path: go2_eval.go2_deploy.load_policy(path)[1] for path in argv}  # every policy loads before any screen
    done = set()
    if os.path.exists(CSV):
        with open(CSV) as f:
            done = {(r["policy"], r["screen"]) for r in csv.DictReader(f)}
    torch.set_num_threads(1)
    for path, meta in metas.items():
        for screen in screens:
            flags = SCREENS[screen]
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
