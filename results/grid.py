"""The results grid: FlowCritic vs the baselines at the cpu preset, the ablations, Table I at 1M steps.

    python results/grid.py --jobs 2        # run what is missing (resumable), then rebuild the report
    python results/grid.py --report        # only rebuild figures and the README table from the CSVs

A finished run is one row of results/runs.csv (its evaluations go to results/curves.csv) and is never
run again; an interrupted run resumes from its checkpoint in runs/grid/. Each run is one
`flowcritic.py` process with --threads 1 (two OpenMP threads per process collapse small matmuls
when the cores are shared). The report (figures, README table) is rebuilt from the CSVs alone.

Nothing counts unchecked: every CSV row is validated first (its header, types, ranges, a known task,
critic and variant, integer seeds, no run twice), and a bad one is refused in one line naming the
file, its line and the column. A report from no runs (runs.csv missing or empty) is refused, and so
is a README table that would report fewer runs than it does now, unless --fewer-runs: a lost or
truncated runs.csv must not quietly empty the README. A missing curves.csv is said in one line
(curves.png is then left as it was).
"""
import argparse
import csv
import fcntl
import json
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TASKS = ("HalfCheetah", "Hopper", "Walker2d", "Ant", "Humanoid")
STEPS = 1_000_000  # env steps per run
RUN_COLUMNS = ("env", "critic", "variant", "seed", "steps", "eval_return", "train_return", "wall_s", "sps",
               "commit", "cpu", "bf16")
CURVE_COLUMNS = ("env", "critic", "variant", "seed", "step", "eval_return")
# variant -> extra flowcritic.py flags; "cpu" is the preset itself.
VARIANTS = {
    "cpu": [],
    "no_cov_weight": ["--cov-alpha", "0"],
    "no_vclip": ["--no-vclip"],
    "no_truncation": ["--trunc-m", "0"],
    "table1": ["--preset", "paper"],
}
# HalfCheetah: where the first seeds showed the largest gap between FlowCritic and PPO
ABLATION_TASK = "HalfCheetah"
ABLATIONS = ("no_vclip", "no_truncation", "no_cov_weight")
NAMES = {"flow": "FlowCritic", "mse": "PPO", "avc": "PPO_AVC", "cve": "PPO_CVE", "qd": "PPO_QD"}


PARTS = ("main", "baselines", "ablations", "table1")


def grid(tasks, seeds_main, seeds_base, parts=PARTS):
    """(env, critic, variant, seed) in the order they run: flow and mse on every task and seed first,
    except that the first seed of the ablations runs right after flow and mse on the ablation task
    (it is what says why FlowCritic loses there), and that the baselines reach 3 seeds on four tasks
    first (the issue's bar), then the ablations and the Table I contrast, then the baselines on the fifth
    task (Humanoid, the slowest: 9 runs that would hold back the rest for ~4 hours)."""
    abl = lambda seeds: [(ABLATION_TASK, "flow", v, s) for s in seeds for v in ABLATIONS if ABLATION_TASK in tasks]
    main = lambda seeds: [(t, c, "cpu", s) for s in seeds for t in tasks for c in ("flow", "mse")]
    first = [j for j in main(seeds_main[:1]) if j[0] == ABLATION_TASK]
    base = lambda ts: [(t, c, "cpu", s) for s in seeds_base for t in ts for c in ("avc", "cve", "qd")]
    order = [
        ("main", first + (abl(seeds_base[:1]) if "ablations" in parts else [])
         + [j for j in main(seeds_main) if j not in first]),
        ("baselines", base(tasks[:4])),
        ("ablations", abl(seeds_base[1:]) if "main" in parts else abl(seeds_base)),
        ("table1", [(t, c, "table1", s) for s in seeds_base for t in tasks[:2] for c in ("flow", "mse")]),
        ("baselines", base(tasks[4:])),
    ]
    return [j for p, part in order if p in parts for j in part]


def _number(v, integer=False, low=0, optional=False):
    """Why the cell v is not a number >= low (any finite one if low is None; '' or 'None' if optional), or None."""
    if optional and v in ("", "None"):
        return None
    if integer and not re.fullmatch(r"[0-9]+", v):
        return f"{v!r} is not an integer >= {low}"
    try:
        x = float(v)
    except ValueError:
        return f"{v!r} is not a number"
    if not math.isfinite(x) or (low is not None and x < low):
        return f"{v!r} is not a finite number" + (f" >= {low}" if low is not None else "")
    return None


def _one_of(choices):
    return lambda v: None if v in choices else f"{v!r} is not one of {', '.join(choices)}"


# column -> why a cell is bad (None: good); commit and cpu are free text
CHECKS = {
    "env": _one_of(TASKS), "critic": _one_of(tuple(NAMES)), "variant": _one_of(tuple(VARIANTS)),
    "seed": lambda v: _number(v, integer=True), "steps": lambda v: _number(v, integer=True, low=1),
    "step": lambda v: _number(v, integer=True),
    "eval_return": lambda v: _number(v, low=None, optional=True),  # a run without evaluation: ''
    "train_return": lambda v: _number(v, low=None, optional=True),  # no episode finished: ''
    "wall_s": _number, "sps": _number, "bf16": _one_of(("", "True", "False")),
}
CURVE_CHECKS = {**CHECKS, "eval_return": lambda v: _number(v, low=None)}  # an evaluation point has its value


def read_csv(path, columns):
    """The rows of runs.csv or curves.csv ([] if missing or empty), each checked before it counts: the
    header must be `columns` (appends write in that order), every cell must pass CHECKS, and no run may
    appear twice in runs.csv. A bad row ends the program with one line: file, line, column, why."""
    if not os.path.isfile(path) or os.path.getsize(path) == 0:
        return []
    rows, seen = [], {}
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames != list(columns):
            sys.exit(f"error: {path} line 1: the header is not {','.join(columns)}")
        checks = CHECKS if columns == RUN_COLUMNS else CURVE_CHECKS
        for row in reader:
            where = f"{path} line {reader.line_num}"
            if None in row:  # DictReader puts the values beyond the header under None
                n = len(columns)
                sys.exit(f"error: {where}: {n + len(row[None])} values, the header has {n} columns")
            for c in columns:
                why = "missing" if row[c] is None else checks.get(c, lambda v: None)(row[c])
                if why:
                    sys.exit(f"error: {where}, column {c}: {why}")
            if "steps" in columns:  # runs.csv: one row per run, or a run would count as two seeds
                if key(row) in seen:
                    sys.exit(f"error: {where} repeats the run of line {seen[key(row)]}"
                             f" ({' '.join(map(str, key(row)))})")
                seen[key(row)] = reader.line_num
            rows.append(row)
    return rows


def append_csv(path, columns, rows):
    new = not os.path.isfile(path) or os.path.getsize(path) == 0  # an empty file gets its header too
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, columns)
        if new:
            w.writeheader()
        w.writerows(rows)


def say(text):
    """print, except that a reader gone (`| head`) leaves the grid supervising its runs, quietly."""
    try:
        print(text, flush=True)
    except BrokenPipeError:  # the Python docs' recipe: stdout onto /dev/null, so that no later write fails
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def key(row):
    return row["env"], row["critic"], row["variant"], int(row["seed"])


def commit():
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def command(job, run_dir, steps, extra):
    env, critic, variant, seed = job
    fc = [sys.executable, os.path.join(ROOT, "flowcritic.py")]
    ckpt = os.path.join(run_dir, "checkpoint.pt")
    if os.path.isfile(ckpt):  # interrupted: continue where it stopped
        return fc + ["--resume", ckpt, "--total-timesteps", str(steps), "--threads", "1"]
    return fc + ["--env", env, "--critic", critic, "--seed", str(seed), *VARIANTS[variant],
                 "--total-timesteps", str(steps), "--threads", "1", "--checkpoint-every", "10",
                 "--exp-name", variant, "--run-dir", run_dir, *extra]


def record(job, run_dir, out):
    """A finished run -> one row of runs.csv and its evaluation points in curves.csv."""
    s = json.load(open(os.path.join(run_dir, "summary.json")))
    env, critic, variant, seed = job
    row = dict(env=env, critic=critic, variant=variant, seed=seed, steps=s["global_step"],
               eval_return=s["eval_return"], train_return=s["episodic_return"], wall_s=s["wall_s"], sps=s["sps"],
               commit=commit(), cpu=s["cpu"], bf16=s["bf16"])
    append_csv(os.path.join(out, "curves.csv"), CURVE_COLUMNS,
               [dict(env=env, critic=critic, variant=variant, seed=seed, step=st, eval_return=r) for st, r in s["eval_curve"]])
    append_csv(os.path.join(out, "runs.csv"), RUN_COLUMNS, [row])  # last: a row means the run is complete
    return row


def run_dir_of(job, runs_dir):
    env, critic, variant, seed = job
    return os.path.join(runs_dir, variant, f"{env}_{critic}_s{seed}")


def run_grid(jobs, out, runs_dir, steps, extra, n_jobs):
    done = {key(r) for r in read_csv(os.path.join(out, "runs.csv"), RUN_COLUMNS)}
    todo = [j for j in jobs if j not in done]
    todo.sort(key=lambda j: not os.path.isfile(os.path.join(run_dir_of(j, runs_dir), "checkpoint.pt")))  # resume first
    say(f"{len(jobs) - len(todo)} of {len(jobs)} runs done; {len(todo)} to run, {n_jobs} at a time")
    running, stop = {}, []

    def on_signal(signum, frame):  # stop: the runs write their checkpoints, nothing new starts
        stop.append(signum)
        for p, *_ in running.values():
            p.send_signal(signal.SIGTERM)
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    while (todo and not stop) or running:
        while todo and not stop and len(running) < n_jobs:
            job = todo.pop(0)
            run_dir = run_dir_of(job, runs_dir)
            if os.path.isfile(os.path.join(run_dir, "summary.json")) and not os.path.isfile(os.path.join(run_dir, "checkpoint.pt")):
                raise SystemExit(f"error: {run_dir} has a summary but no checkpoint; remove it or record it by hand")
            os.makedirs(run_dir, exist_ok=True)
            log = open(os.path.join(run_dir, "stdout.log"), "a")
            cmd = command(job, run_dir, steps, extra)
            say(f"start {' '.join(map(str, job))}: {' '.join(cmd[1:])}")
            running[job] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT), run_dir, log, time.time())
        time.sleep(0.5)
        for job, (p, run_dir, log, t0) in list(running.items()):
            if p.poll() is None:
                continue
            log.close()
            del running[job]
            if p.returncode == 0 and os.path.isfile(os.path.join(run_dir, "summary.json")):
                row = record(job, run_dir, out)
                say(f"done  {' '.join(map(str, job))}: eval {row['eval_return']} train {row['train_return']} "
                    f"in {time.time() - t0:.0f}s")
            elif p.returncode in (128 + signal.SIGINT, 128 + signal.SIGTERM):  # stopped with a checkpoint
                say(f"stopped {' '.join(map(str, job))}: it resumes from its checkpoint")
                stop.append(p.returncode - 128)  # someone wants the cores: start nothing new
            else:
                say(f"FAILED {' '.join(map(str, job))} (exit {p.returncode}), see {run_dir}/stdout.log")
    if stop:
        say("grid stopped; run the same command again to go on")
        sys.exit(128 + stop[0])


# ----------------------------------------------------------------------------- report

def bootstrap_diff(a, b, n=10_000, seed=0):
    """Mean(a) - mean(b) and its 95 % percentile bootstrap interval, resampling seeds within each group."""
    rng = np.random.default_rng(seed)
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = rng.choice(a, (n, len(a))).mean(1) - rng.choice(b, (n, len(b))).mean(1)
    return a.mean() - b.mean(), np.percentile(d, 2.5), np.percentile(d, 97.5)


def returns(rows):
    """{(env, critic): [eval_return of each seed]} over the finished cpu-preset runs."""
    res = {}
    for r in rows:
        if r["variant"] == "cpu" and r["eval_return"] not in ("", "None"):
            res.setdefault((r["env"], r["critic"]), []).append(float(r["eval_return"]))
    return res


def table(rows, tasks=TASKS, critics=("flow", "mse", "avc", "cve", "qd")):
    """Table III layout: mean +- std of eval_return over seeds (n), best mean per task in bold, and
    flow - mse with a 95 % bootstrap interval and the verdict it supports."""
    res = returns(rows)
    lines = ["| task | " + " | ".join(NAMES[c] for c in critics) + " | FlowCritic − PPO (95 % CI) |",
             "|---" * (len(critics) + 2) + "|"]
    for t in tasks:
        means = {c: np.mean(res[(t, c)]) for c in critics if (t, c) in res}
        if not means:
            continue
        best = max(means, key=means.get)
        cells = []
        for c in critics:
            v = res.get((t, c))
            if not v:
                cells.append("–")
                continue
            cell = f"{np.mean(v):.0f} ± {np.std(v):.0f} ({len(v)})" if len(v) > 1 else f"{v[0]:.0f} (1)"  # no std of 1
            cells.append(f"**{cell}**" if c == best and len(means) > 1 else cell)
        cells.append(diff_cell(res.get((t, "flow")), res.get((t, "mse"))))
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def diff_cell(a, b):
    """'mean(a) - mean(b) [95 % CI]: verdict', or '–' with fewer than 2 seeds on either side."""
    if len(a or ()) < 2 or len(b or ()) < 2:
        return "–"
    d, lo, hi = bootstrap_diff(a, b)
    return f"{d:+.0f} [{lo:+.0f}, {hi:+.0f}]: {'wins' if lo > 0 else 'loses' if hi < 0 else 'tie'}"


def versus(rows, tasks=TASKS, baselines=("mse", "avc", "cve", "qd")):
    """FlowCritic - each baseline per task, with the 95 % bootstrap interval and its verdict (the paper's
    claim is that FlowCritic beats every one of them on every task)."""
    res = returns(rows)
    lines = ["| task | " + " | ".join(f"FlowCritic − {NAMES[c]}" for c in baselines) + " |",
             "|---" * (len(baselines) + 1) + "|"]
    for t in tasks:
        if (t, "flow") in res:
            lines.append(f"| {t} | " + " | ".join(diff_cell(res[(t, "flow")], res.get((t, c))) for c in baselines) + " |")
    return "\n".join(lines)


def plot_curves(curves, path, tasks=TASKS):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in tasks if any(r["env"] == t and r["variant"] == "cpu" for r in curves)]
    if not tasks:
        return False
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 3.2), squeeze=False)
    for ax, t in zip(axes[0], tasks):
        for c in NAMES:
            by_seed = {}
            for r in curves:
                if r["env"] == t and r["critic"] == c and r["variant"] == "cpu":
                    by_seed.setdefault(r["seed"], {})[int(r["step"])] = float(r["eval_return"])
            if not by_seed:
                continue
            steps = sorted(set.intersection(*(set(v) for v in by_seed.values())))
            y = np.array([[v[s] for s in steps] for v in by_seed.values()])
            x = np.array(steps) / 1e6
            ax.plot(x, y.mean(0), label=f"{NAMES[c]} ({len(by_seed)})", lw=1.5 if c == "flow" else 1)
            ax.fill_between(x, y.mean(0) - y.std(0), y.mean(0) + y.std(0), alpha=0.2)
        ax.set_title(t)
        ax.set_xlabel("env steps (M)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("evaluation return")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_ablations(rows, path, task=ABLATION_TASK):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = [("cpu", "flow", "FlowCritic"), ("no_vclip", "flow", "w/o velocity clip"),
             ("no_truncation", "flow", "w/o truncation"), ("no_cov_weight", "flow", "w/o CoV weight"), ("cpu", "mse", "PPO")]
    vals = [[float(r["eval_return"]) for r in rows if r["env"] == task and r["variant"] == v and r["critic"] == c
             and int(r["seed"]) <= 3 and r["eval_return"] not in ("", "None")] for v, c, _ in order]
    if sum(map(len, vals[1:4])) == 0:
        return False
    fig, ax = plt.subplots(figsize=(6.5, 3.2))
    for i, v in enumerate(vals):
        if v:
            ax.bar(i, np.mean(v), yerr=np.std(v), capsize=4, color=["C0", "C1", "C2", "C3", "C7"][i])
            ax.scatter([i] * len(v), v, color="k", s=8, zorder=3)
        else:
            ax.text(i, 0, "not run yet", ha="center", va="bottom", fontsize=8, rotation=90)
    ax.set_xticks(range(len(order)), [f"{o[2]}\n({len(v)} seeds)" for o, v in zip(order, vals)], fontsize=7)
    ax.set_ylabel(f"{task} evaluation return")
    ax.set_title(f"Ablations on {task}, 1M steps, mean ± std over seeds (dots: seeds)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


BEGIN, END = "<!-- results-table:begin -->", "<!-- results-table:end -->"  # the README's block


def block_span(text):
    """(start, end) of what lies between the README's BEGIN and END markers, or None without them."""
    return (text.index(BEGIN) + len(BEGIN), text.index(END)) if BEGIN in text and END in text else None


def runs_in(md):
    """How many runs a results block reports: the sum of its cells' seed counts, '(n)'."""
    return sum(int(n) for n in re.findall(r"\((\d+)\)", md))


def report(out, readme, fewer_runs=False):
    """Figures and the README block from the CSVs. Refused, before anything is written: no runs, a README
    without its markers, or a block that would report fewer runs than it does (unless fewer_runs)."""
    runs_csv, curves_csv = os.path.join(out, "runs.csv"), os.path.join(out, "curves.csv")
    rows, curves = read_csv(runs_csv, RUN_COLUMNS), read_csv(curves_csv, CURVE_COLUMNS)
    if not rows:
        sys.exit(f"error: no runs in {runs_csv}: nothing to report (run the grid first)")
    md = table(rows) + ("\n\nFlowCritic against each baseline, mean difference and 95 % bootstrap interval "
                        "(resampling seeds):\n\n" + versus(rows))
    t1 = [r for r in rows if r["variant"] == "table1"]
    if t1:
        md += "\n\nTable I's defaults (`--preset paper`) at the same 1M steps:\n\n" + table(t1 and [
            dict(r, variant="cpu") for r in t1], tasks=TASKS[:2], critics=("flow", "mse"))
    text = None
    if readme:
        text = open(readme).read()
        if not block_span(text):
            sys.exit(f"error: --readme {readme} has no {BEGIN} ... {END} block to rebuild")
        a, b = block_span(text)
        if runs_in(md) < runs_in(text[a:b]) and not fewer_runs:
            sys.exit(f"error: {runs_csv} gives {runs_in(md)} runs, the table in {readme} reports {runs_in(text[a:b])}; "
                     "pass --fewer-runs to rewrite it anyway")
        text = text[:a] + "\n" + md + "\n" + text[b:]
    if not plot_curves(curves, os.path.join(out, "curves.png")):
        print(f"warning: no cpu-preset points in {curves_csv}{'' if curves else ' (missing or empty)'}: "
              "curves.png not rebuilt", file=sys.stderr)
    plot_ablations(rows, os.path.join(out, "ablations.png"))
    if text is not None:
        with open(readme, "w") as f:
            f.write(text)
    say(md)


class OneLineParser(argparse.ArgumentParser):
    def error(self, message):  # argparse would print its usage block too: bad input gets one line
        sys.exit(f"error: {message}")


def main():
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (each on one thread)")
    p.add_argument("--report", action="store_true", help="only rebuild the figures and the README table")
    p.add_argument("--out", default=os.path.join(ROOT, "results"), help="folder of runs.csv, curves.csv, figures")
    p.add_argument("--runs-dir", default=os.path.join(ROOT, "runs", "grid"), help="run folders (checkpoints)")
    p.add_argument("--readme", help="README whose table is rebuilt ('' = none; default: the repository's, "
                   "when --out is the repository's results/)")
    p.add_argument("--steps", type=int, default=STEPS, help="env steps per run")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--seeds", type=int, default=5, help="seeds of flow and mse (the baselines get min(3, this))")
    p.add_argument("--only", nargs="+", default=list(PARTS), choices=PARTS, help="parts of the grid to run")
    p.add_argument("--extra", default="", help="extra flowcritic.py flags for new runs (e.g. for a quick test)")
    p.add_argument("--fewer-runs", action="store_true",
                   help="rewrite the README table even if it then reports fewer runs than it does now")
    a = p.parse_args()
    try:
        extra = shlex.split(a.extra)
    except ValueError as e:  # an unclosed quote
        sys.exit(f"error: --extra {a.extra!r}: {e}")
    if a.readme is None:  # another --out is another grid: it must not rewrite this repository's table
        a.readme = os.path.join(ROOT, "README.md") if os.path.abspath(a.out) == os.path.join(ROOT, "results") else ""
    if a.readme and not os.path.isfile(a.readme):
        sys.exit(f"error: --readme {a.readme} is not a file")
    if a.jobs < 1 or a.steps < 1 or a.seeds < 1:
        sys.exit("error: --jobs, --steps and --seeds must be >= 1")
    repo = {os.path.join(ROOT, "results"), os.path.join(ROOT, "runs", "grid")}
    if (a.steps != STEPS or a.extra) and not a.report and repo & {os.path.abspath(a.out), os.path.abspath(a.runs_dir)}:
        # a run's key is its task, critic, variant and seed: other runs there would pass for the grid's
        sys.exit(f"error: --steps and --extra make runs unlike the grid's ({STEPS:,} steps, no extra flags): "
                 f"give them their own --out and --runs-dir")
    if not os.path.isdir(a.out) or not os.access(a.out, os.W_OK):
        sys.exit(f"error: --out {a.out} is not a writable folder")
    for name, columns in (("runs.csv", RUN_COLUMNS), ("curves.csv", CURVE_COLUMNS)):
        read_csv(os.path.join(a.out, name), columns)  # a bad row is refused before the lock or any run
    if not a.report:
        lock = open(os.path.join(a.out, ".grid.lock"), "w")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # one driver per results folder
        except OSError:
            sys.exit(f"error: another grid.py is running on {a.out}")
        jobs = grid(tuple(a.tasks), range(1, a.seeds + 1), range(1, min(3, a.seeds) + 1), a.only)
        run_grid(jobs, a.out, a.runs_dir, a.steps, extra, a.jobs)
    report(a.out, a.readme, a.fewer_runs)


if __name__ == "__main__":
    main()
