"""The results grid: FlowCritic vs the baselines at the cpu preset, the ablations, Table I at 1M steps.

    python results/grid.py --jobs 2        # run what is missing (resumable), then rebuild the report
    python results/grid.py --report        # only rebuild figures, the README tables and aggregate.json from the CSVs
    python results/grid.py --list          # one command per pending run, for GNU parallel, a SLURM array, Ray

A finished run is one row of results/runs.csv (its evaluations go to results/curves.csv) and is never
run again; an interrupted run resumes from its checkpoint in runs/grid/. Each run is one
`flowcritic.py` process with --threads 1 (two OpenMP threads per process collapse small matmuls
when the cores are shared). The report (figures, README table) is rebuilt from the CSVs alone.

Beyond one machine: --list prints each pending run as one self-contained command (`grid.py --run ENV
CRITIC VARIANT SEED` with the folders spelled out), which runs it or resumes it and appends its row under
the results folder's lock, so that any number of them can run at once, anywhere the folders are shared
(results/benchmarks.md has a SLURM array); --report then reads the union.

Nothing counts unchecked: every CSV row is validated first (its header, types, ranges, a known task,
critic and variant, integer seeds, no run twice), and a bad one is refused in one line naming the
file, its line and the column. A report from no runs (runs.csv missing or empty) is refused, and so
is a README table that would report fewer runs than it does now, unless --fewer-runs: a lost or
truncated runs.csv must not quietly empty the README. A missing curves.csv is said in one line
(curves.png is then left as it was).

The statistics (see the comment above `RANDOM_RETURNS`): mean ± sample std (ddof 1) per cell; FlowCritic -
each baseline by Welch's t-interval and test, Holm-corrected within its family (the paper's; the variants') (a
verdict other than "n.s." (not significant) only where the adjusted test rejects at 5 %); across tasks rliable's IQM of
normalised scores and average probability of improvement over PPO (a variant: over FlowCritic too) with
stratified bootstrap intervals,
written to results/aggregate.json too; the share of runs in each mode of the bimodal tasks.
"""
import argparse
import contextlib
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
               "commit", "cpu", "bf16", "clean", "resumed")  # commit, clean, resumed: the run's provenance
CURVE_COLUMNS = ("env", "critic", "variant", "seed", "step", "eval_return")
# the CoV weights' spread per run (flowcritic.py's summary "weights"): each statistic's mean over every
# iteration (_all) and over the last 10 % of training (_last); flow runs logged after the statistics existed
WEIGHT_STATS = ("p5", "p50", "p95", "min", "max", "off_5pct", "cov_p50", "cov_p95")  # flowcritic.WEIGHT_STATS
WEIGHT_COLUMNS = ("env", "critic", "variant", "seed", *(f"{k}_{w}" for k in WEIGHT_STATS for w in ("all", "last")))
# variant -> extra flowcritic.py flags; "cpu" is the preset itself.
VARIANTS = {
    "cpu": [],
    "no_cov_weight": ["--cov-alpha", "0"],
    "no_vclip": ["--no-vclip"],
    "no_truncation": ["--trunc-m", "0"],
    "table1": ["--preset", "paper"],
    "calibrated": ["--target", "mixture", "--flow-scale", "--ode-solver", "heun"],  # results/distribution.md
    # the weighting sweep (results/distribution.md): calibrated, with alpha raised to where the weights can act
    "calibrated_alpha10": ["--target", "mixture", "--flow-scale", "--ode-solver", "heun", "--cov-alpha", "10"],
    "calibrated_alpha30": ["--target", "mixture", "--flow-scale", "--ode-solver", "heun", "--cov-alpha", "30"],
}
SWEEP = ("calibrated", "calibrated_alpha10", "calibrated_alpha30")  # on ABLATION_TASK, seeds 1-3
# the labelled variants' rows: every task, the main seeds; alpha 30 by the sweep's rule (results/distribution.md)
VARIANT_GRID = ("calibrated", "calibrated_alpha30")
# HalfCheetah: where the first seeds showed the largest gap between FlowCritic and PPO
ABLATION_TASK = "HalfCheetah"
ABLATIONS = ("no_vclip", "no_truncation", "no_cov_weight")
NAMES = {"flow": "FlowCritic", "mse": "PPO", "avc": "PPO_AVC", "cve": "PPO_CVE", "qd": "PPO_QD"}


PARTS = ("main", "baselines", "ablations", "table1", "sweep", "weights", "variants")


def grid(tasks, seeds_main, seeds_base, parts=PARTS):
    """(env, critic, variant, seed) in the order they run: flow and mse on every task and seed first,
    except that the first seed of the ablations runs right after flow and mse on the ablation task
    (it is what says why FlowCritic loses there), and that the baselines reach 3 seeds on four tasks
    first (the issue's bar), then the ablations and the Table I contrast, then the baselines on the fifth
    task (Humanoid, the slowest: 9 runs that would hold back the rest for ~4 hours), then the weighting
    sweep, a sixth FlowCritic seed per task (its weights' spread) and the labelled variants' rows."""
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
        ("sweep", [(ABLATION_TASK, "flow", v, s) for s in seeds_base for v in SWEEP if ABLATION_TASK in tasks]),
        # the paper's FlowCritic once more per task, now that runs log how much its weights vary (a sixth seed)
        ("weights", [(t, "flow", "cpu", len(seeds_main) + 1) for t in tasks]),
        # seed by seed, both variants on every task: each seed added makes both comparisons one seed stronger
        ("variants", [(t, "flow", v, s) for s in seeds_main for v in VARIANT_GRID for t in tasks]),
    ]
    jobs = [j for p, part in order if p in parts for j in part]
    return list(dict.fromkeys(jobs))  # a job in two parts (the sweep's calibrated seeds) runs once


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
    "clean": _one_of(("True", "False", "unknown")), "resumed": _one_of(("True", "False", "unknown")),
}
CURVE_CHECKS = {**CHECKS, "eval_return": lambda v: _number(v, low=None)}  # an evaluation point has its value
WEIGHT_CHECKS = {**CHECKS, **{c: lambda v: _number(v, low=None) for c in WEIGHT_COLUMNS[4:]}}
CSV_FILES = (("runs.csv", RUN_COLUMNS), ("curves.csv", CURVE_COLUMNS), ("weights.csv", WEIGHT_COLUMNS))


def read_csv(path, columns):
    """The rows of runs.csv, curves.csv or weights.csv ([] if missing or empty), each checked before it counts: the
    header must be `columns` (appends write in that order), every cell must pass CHECKS, and no run may
    appear twice in runs.csv. A bad row ends the program with one line: file, line, column, why."""
    if not os.path.isfile(path) or os.path.getsize(path) == 0:
        return []
    rows, seen = [], {}
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames != list(columns):
            sys.exit(f"error: {path} line 1: the header is not {','.join(columns)}")
        checks = {RUN_COLUMNS: CHECKS, CURVE_COLUMNS: CURVE_CHECKS, WEIGHT_COLUMNS: WEIGHT_CHECKS}[tuple(columns)]
        for row in reader:
            where = f"{path} line {reader.line_num}"
            if None in row:  # DictReader puts the values beyond the header under None
                n = len(columns)
                sys.exit(f"error: {where}: {n + len(row[None])} values, the header has {n} columns")
            for c in columns:
                why = "missing" if row[c] is None else checks.get(c, lambda v: None)(row[c])
                if why:
                    sys.exit(f"error: {where}, column {c}: {why}")
            if tuple(columns) in (RUN_COLUMNS, WEIGHT_COLUMNS):  # one row per run, or a run would count twice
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
    """A finished run -> one row of runs.csv and its evaluation points in curves.csv, appended under the results
    folder's lock (runs started by --jobs, by --run commands on other machines, at once); a run already
    there (the same run recorded twice) is left as it is."""
    s = json.load(open(os.path.join(run_dir, "summary.json")))
    env, critic, variant, seed = job
    row = dict(env=env, critic=critic, variant=variant, seed=seed, steps=s["global_step"],
               eval_return=s["eval_return"], train_return=s["episodic_return"], wall_s=s["wall_s"], sps=s["sps"],
               commit=s.get("commit") or commit(), cpu=s["cpu"], bf16=s["bf16"],
               # where the run started (flowcritic.py records it; runs before that: the driver's commit, unknown)
               clean="unknown" if s.get("clean") is None else s["clean"],
               resumed="unknown" if s.get("resumed") is None else s["resumed"])
    with open(os.path.join(out, ".append.lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # freed when the file closes, or by the OS if the process dies
        if tuple(job) in {key(r) for r in read_csv(os.path.join(out, "runs.csv"), RUN_COLUMNS)}:
            return row
        append_csv(os.path.join(out, "curves.csv"), CURVE_COLUMNS,
                   [dict(env=env, critic=critic, variant=variant, seed=seed, step=st, eval_return=r) for st, r in s["eval_curve"]])
        w = s.get("weights") or {}
        if all(w.get(k, {}).get(x) is not None for k in WEIGHT_STATS for x in ("mean", "last_tenth")):
            append_csv(os.path.join(out, "weights.csv"), WEIGHT_COLUMNS, [dict(
                env=env, critic=critic, variant=variant, seed=seed, **{f"{k}_all": w[k]["mean"] for k in WEIGHT_STATS},
                **{f"{k}_last": w[k]["last_tenth"] for k in WEIGHT_STATS})])
        append_csv(os.path.join(out, "runs.csv"), RUN_COLUMNS, [row])  # last: a row means the run is complete
    return row


def read_locked(out):
    """{name: rows} of out's three CSVs, read under the append lock held shared: no half-appended row is read
    (a folder no append has touched has no lock file, and none is made for reading)."""
    path = os.path.join(out, ".append.lock")
    with open(path) if os.path.isfile(path) else contextlib.nullcontext() as lock:
        if lock is not None:
            fcntl.flock(lock, fcntl.LOCK_SH)
        return {name: read_csv(os.path.join(out, name), cols) for name, cols in CSV_FILES}


def merge(src, out, steps):
    """--merge: the runs of another results folder (e.g. a grid run on another machine) that out lacks, with
    their curves and weights, appended under out's lock; both folders' rows are checked first, and a run of
    another length than the grid's (--steps, within 5 %: a run ends at a whole batch) is refused."""
    theirs = {name: read_csv(os.path.join(src, name), cols) for name, cols in CSV_FILES}
    for r in theirs["runs.csv"]:
        if abs(int(r["steps"]) - steps) > 0.05 * steps:
            sys.exit(f"error: --merge {src}: the run {' '.join(map(str, key(r)))} has {int(r['steps']):,} steps, "
                     f"this grid's runs {steps:,} (--steps); merge it into another --out")
    for name, cols in CSV_FILES:
        read_csv(os.path.join(out, name), cols)
    with open(os.path.join(out, ".append.lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        have = {key(r) for r in read_csv(os.path.join(out, "runs.csv"), RUN_COLUMNS)}
        new = [r for r in theirs["runs.csv"] if key(r) not in have]
        keys = {key(r) for r in new}
        for name, cols in CSV_FILES[1:]:
            append_csv(os.path.join(out, name), cols, [r for r in theirs[name] if key(r) in keys])
        append_csv(os.path.join(out, "runs.csv"), RUN_COLUMNS, new)  # last, as record()
    say(f"merged {len(new)} runs from {src} into {out} ({len(theirs['runs.csv']) - len(new)} already there)")


def run_dir_of(job, runs_dir):
    env, critic, variant, seed = job
    return os.path.join(runs_dir, variant, f"{env}_{critic}_s{seed}")


def pending(jobs, out):
    done = {key(r) for r in read_csv(os.path.join(out, "runs.csv"), RUN_COLUMNS)}
    return [j for j in jobs if j not in done]


def list_commands(jobs, out, runs_dir, steps, extra):
    """One shell line per pending run: `grid.py --run` with everything it needs spelled out."""
    for job in pending(jobs, out):
        say(shlex.join([sys.executable, os.path.abspath(__file__), "--run", *map(str, job), "--out", os.path.abspath(out),
                        "--runs-dir", os.path.abspath(runs_dir), "--steps", str(steps)] + (["--extra", shlex.join(extra)] if extra else [])))


def run_grid(jobs, out, runs_dir, steps, extra, n_jobs):
    todo = pending(jobs, out)
    todo.sort(key=lambda j: not os.path.isfile(os.path.join(run_dir_of(j, runs_dir), "checkpoint.pt")))  # resume first
    say(f"{len(jobs) - len(todo)} of {len(jobs)} runs done; {len(todo)} to run, {n_jobs} at a time")
    running, stop, failed = {}, [], []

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
                failed.append(job)
                say(f"FAILED {' '.join(map(str, job))} (exit {p.returncode}), see {run_dir}/stdout.log")
    if stop:
        say("grid stopped; run the same command again to go on")
        sys.exit(128 + stop[0])
    if failed:  # a scheduler must not count them as done
        sys.exit(f"error: {len(failed)} of {len(jobs)} runs failed (see FAILED above)")


# ----------------------------------------------------------------------------- report
# The statistics (issue 39 §3). Per cell, FlowCritic - a baseline: the mean difference with its 95 % Welch
# t-interval and Welch's two-sided p (scipy.stats.ttest_ind, equal_var=False), Holm-corrected within its
# family (comparisons()); "wins" / "loses" only where the Holm-adjusted p is below 5 %, else "n.s.": not
# significant, which at these seed counts and interval widths is not a demonstrated tie.
# Welch, not an exact permutation test: at 3 vs 3 seeds a permutation test has 20 arrangements, so its
# smallest two-sided p is 0.1, and at 5 vs 5 it is 2/252 = 0.008, above Holm's first threshold 0.05/19: it
# could never reject here. Welch gives an interval on the difference and keeps its 95 % coverage at these
# seed counts on normal data (the percentile bootstrap it replaces covered 81-87 %); it assumes normal
# means, which a bimodal task strains (hence the mode shares below).
# Across tasks, rliable's definitions (Agarwal et al. 2021, "Deep RL at the Edge of the Statistical
# Precipice", NeurIPS): the IQM (25 % trimmed mean of every run's normalised score, all tasks pooled) and
# the average probability of improvement (P(X > Y) per task, the Mann-Whitney U over n*m, averaged over
# tasks), each with a stratified bootstrap 95 % percentile interval (runs resampled within each task). The
# rliable package itself is not used: rliable 1.2.0 installs beside the pinned packages, but the arch 7.2.0
# and pandas 3.1.2 that pip resolves for it fail at `import rliable` (arch calls pandas' deprecate_kwarg
# with an old signature), and its bootstrap draws from numpy's global generator whatever random_state says.
# Scores are normalised per task as (x - random) / (PPO mean - random): RANDOM_RETURNS, PPO at the cpu preset.

# mean return of uniform random actions, Gymnasium v5 defaults, 100 episodes (reset seeds 0-99, action
# seed 0): `python results/grid.py --random-returns` measures them again (~15 s)
RANDOM_RETURNS = {"HalfCheetah": -282.5, "Hopper": 16.7, "Walker2d": 1.8, "Ant": -48.0, "Humanoid": 112.6}
# the bimodal tasks: task -> (threshold on eval_return, the mode above it, the mode below it). HalfCheetah:
# the largest gap in the pooled cpu-preset returns (none between 1,960 and 2,778); Walker2d: the seeds that
# never walk stay at ~600-750, every other run is above 2,900.
MODES = {"HalfCheetah": (2500, "fast gait", "slow gait"), "Walker2d": (1500, "walks", "never walks")}
ALPHA, REPS = 0.05, 10_000  # the tests' level; bootstrap resamples of the aggregates
BASELINES = ("mse", "avc", "cve", "qd")


def labelled(rows):
    """The labelled variants of flowcritic.py's method in rows: VARIANTS other than the preset, Table I and the ablations."""
    return sorted({r["variant"] for r in rows} - {"cpu", "table1", *ABLATIONS})


def groups(rows):
    """{(env, critic, variant): [eval_return of each seed]} over the finished runs."""
    res = {}
    for r in rows:
        if r["eval_return"] not in ("", "None"):
            res.setdefault((r["env"], r["critic"], r["variant"]), []).append(float(r["eval_return"]))
    return res


def arm_name(critic, variant):
    return NAMES[critic] if variant in ("cpu", "table1") else f"{NAMES[critic]} {variant}"


def welch(a, b):
    """mean(a) - mean(b), its 95 % Welch t-interval (low, high) and Welch's two-sided p."""
    from scipy import stats

    r = stats.ttest_ind(a, b, equal_var=False)
    ci = r.confidence_interval(1 - ALPHA)
    p = float(r.pvalue) if math.isfinite(r.pvalue) else 1.0  # no spread on either side: no evidence either way
    return float(np.mean(a) - np.mean(b)), float(ci.low), float(ci.high), p


def holm(p):
    """Holm's step-down adjusted p-values: the i-th smallest is max over k <= i of min(1, (m - k + 1) p_(k))."""
    p = np.asarray(p, float)
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1, np.maximum.accumulate((len(p) - np.arange(len(p))) * p[order]))
    out = np.empty_like(p)
    out[order] = adj
    return out


def comparisons(rows):
    """Every comparison the report shows, {(table, env, x, y): dict(d, lo, hi, p, p_holm, verdict)}, x and y
    (critic, variant) arms with >= 2 seeds each: FlowCritic - each baseline per task, each labelled variant -
    PPO and - FlowCritic, and Table I's FlowCritic - PPO. Holm's correction runs within two families: the
    paper's method against the baselines (and Table I's contrast), and the labelled variants' comparisons,
    so that adding a variant does not move the paper's verdicts."""
    res, pairs = groups(rows), []
    flow = ("flow", "cpu")
    for t in TASKS:
        pairs += [("versus", t, flow, (c, "cpu")) for c in BASELINES]
        pairs += [("versus", t, ("flow", v), y) for v in labelled(rows) for y in (("mse", "cpu"), flow)]
        pairs.append(("table1", t, ("flow", "table1"), ("mse", "table1")))
    pairs = [k for k in pairs if all(len(res.get((k[1], *arm), ())) >= 2 for arm in k[2:])]
    out = {}
    for family in (True, False):  # the paper's method (x is FlowCritic or Table I's), then the labelled variants
        ks = [k for k in pairs if (k[2][1] in ("cpu", "table1")) == family]
        tests = [welch(res[(k[1], *k[2])], res[(k[1], *k[3])]) for k in ks]
        for k, (d, lo, hi, p), ph in zip(ks, tests, holm([t[3] for t in tests])):
            verdict = "n.s." if ph >= ALPHA else "wins" if d > 0 else "loses"
            out[k] = dict(d=d, lo=lo, hi=hi, p=p, p_holm=float(ph), verdict=verdict, family=len(ks))
    return out


def seeds_cell(x):
    """A cell of returns over seeds: 'mean ± sample std (n)', or 'x (1)' for one seed."""
    return f"{np.mean(x):.0f} ± {np.std(x, ddof=1):.0f} ({len(x)})" if len(x) > 1 else f"{x[0]:.0f} (1)"


def weights_by_arm(weights):
    """weights.csv's rows grouped by (env, critic, variant)."""
    wts = {}
    for w in weights:
        wts.setdefault((w["env"], w["critic"], w["variant"]), []).append(w)
    return wts


def diff_cell(c):
    """'d [low, high] p_Holm: verdict', or '–' where a side has fewer than 2 seeds."""
    if c is None:
        return "–"
    return f"{c['d']:+.0f} [{c['lo']:+.0f}, {c['hi']:+.0f}] {c['p_holm']:.2f} {c['verdict']}"


def iqm(x):
    """rliable's IQM: the mean of the middle 50 % of the scores (scipy's trim_mean cuts int(n/4) at each end)."""
    from scipy import stats

    return stats.trim_mean(x, 0.25, axis=-1)


def improvement(x, y):
    """P(X > Y) on one task, the Mann-Whitney U over n*m (ties count half), over the last axis of x and y."""
    gt = (x[..., :, None] > y[..., None, :]).mean((-1, -2))
    return gt + 0.5 * (x[..., :, None] == y[..., None, :]).mean((-1, -2))


def resample(x, rng, reps=REPS):
    """reps stratified-bootstrap copies of one task's runs x: (reps, len(x)), drawn with replacement."""
    x = np.asarray(x, float)
    return x[rng.integers(0, len(x), (reps, len(x)))]


def interval(point, boot):
    """[point, low, high]: the point estimate and the bootstrap's 95 % percentile interval."""
    return [round(float(v), 4) for v in (point, np.percentile(boot, 100 * ALPHA / 2), np.percentile(boot, 100 * (1 - ALPHA / 2)))]


def improvement_interval(xs, ys, rng, reps=REPS):
    """Average P(X > Y) over tasks (xs, ys: each task's runs) with its stratified-bootstrap interval."""
    bx, by = [resample(x, rng, reps) for x in xs], [resample(y, rng, reps) for y in ys]
    return interval(np.mean([improvement(x, y) for x, y in zip(xs, ys)]), np.mean([improvement(x, y) for x, y in zip(bx, by)], 0))


def normalised(res, task, x):
    """Scores on the aggregates' scale, (x - random) / (PPO mean - random): random 0, PPO's mean 1 (res: groups())."""
    return (np.asarray(x, float) - RANDOM_RETURNS[task]) / (np.mean(res[(task, "mse", "cpu")]) - RANDOM_RETURNS[task])


def aggregate(rows, reps=REPS, seed=0):
    """Each cpu-preset critic and labelled variant against PPO over the tasks both have (PPO with >= 1 seed):
    {name: dict(tasks, seeds, iqm, ppo_iqm, p_improvement)}, each statistic [point, low, high] (95 %)."""
    res, out = groups(rows), {}
    arms = [(c, "cpu") for c in ("flow", *BASELINES[1:])] + [("flow", v) for v in labelled(rows)]
    for critic, variant in arms:
        # >= 2 seeds a side: one run has no spread for the bootstrap to resample (a variant's first seeds)
        tasks = [t for t in TASKS if len(res.get((t, critic, variant), ())) >= 2 and len(res.get((t, "mse", "cpu"), ())) >= 2]
        if not tasks or (variant != "cpu" and len(tasks) < 2):  # a variant on one task: its table row says it
            continue
        rng = np.random.default_rng(seed)
        xs = [normalised(res, t, res[(t, critic, variant)]) for t in tasks]
        ys = [normalised(res, t, res[(t, "mse", "cpu")]) for t in tasks]
        bx, by = [resample(x, rng, reps) for x in xs], [resample(y, rng, reps) for y in ys]
        out[arm_name(critic, variant)] = dict(
            tasks=tasks, seeds=[len(x) for x in xs], ppo_seeds=[len(y) for y in ys],
            iqm=interval(iqm(np.concatenate(xs)), iqm(np.concatenate(bx, 1))),
            ppo_iqm=interval(iqm(np.concatenate(ys)), iqm(np.concatenate(by, 1))),
            p_improvement=interval(np.mean([improvement(x, y) for x, y in zip(xs, ys)]),
                                   np.mean([improvement(x, y) for x, y in zip(bx, by)], 0)))
        both = [i for i, t in enumerate(tasks) if len(res.get((t, "flow", "cpu"), ())) >= 2]
        if variant != "cpu" and both:  # a variant against what it varies, the paper's FlowCritic (own draws)
            zs = [normalised(res, tasks[i], res[(tasks[i], "flow", "cpu")]) for i in both]
            out[arm_name(critic, variant)]["p_vs_flowcritic"] = improvement_interval(
                [xs[i] for i in both], zs, np.random.default_rng(seed + 1), reps)
    return out


def aggregate_json(rows, reps=REPS):
    """What results/aggregate.json holds: the aggregates and what they were computed with."""
    ppo = {t: float(np.mean(v)) for (t, c, var), v in groups(rows).items() if c == "mse" and var == "cpu"}
    return dict(normalisation="(eval_return - random) / (PPO mean - random), per task; PPO: the cpu preset",
                random_returns=RANDOM_RETURNS, ppo_mean={t: ppo[t] for t in TASKS if t in ppo},
                interval="95 % stratified bootstrap (percentile), runs resampled within each task",
                bootstrap_reps=reps, bootstrap_seed=0, vs_ppo=aggregate(rows, reps))


def table(rows, tasks=TASKS, variant="cpu", critics=("flow", "mse", "avc", "cve", "qd"), tests=None):
    """Table III layout: mean ± sample std (ddof 1) of eval_return over seeds (n), the best mean per task in
    bold; with tests (Table I's), FlowCritic - PPO last. The labelled variants: variants_table."""
    res = groups(rows)
    arms = [(c, variant) for c in critics]
    lines = ["| task | " + " | ".join(arm_name(*a) for a in arms) + " |" + (" FlowCritic − PPO |" if tests else ""),
             "|---" * (len(arms) + 1 + bool(tests)) + "|"]
    for t in tasks:
        means = {a: np.mean(res[(t, *a)]) for a in arms if (t, *a) in res}
        if not means:
            continue
        best, cells = max(means, key=means.get), []
        for a in arms:
            v = res.get((t, *a))
            if not v:
                cells.append("–")
                continue
            cell = seeds_cell(v)
            cells.append(f"**{cell}**" if a == best and len(means) > 1 else cell)
        if tests:
            cells.append(diff_cell(tests.get((variant, t, ("flow", variant), ("mse", variant)))))
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def versus(rows, tests, tasks=TASKS):
    """Per task, FlowCritic - each baseline: the mean difference, its 95 % Welch interval, the Holm-adjusted p
    and the verdict it supports (the labelled variants' comparisons: variants_table)."""
    cols = [(("flow", "cpu"), (c, "cpu")) for c in BASELINES]
    lines = ["| task | " + " | ".join(f"{arm_name(*x) if x != ('flow', 'cpu') else ''} − {arm_name(*y)}".lstrip()
                                     for x, y in cols) + " |",
             "|---" * (len(cols) + 1) + "|"]
    res = groups(rows)
    for t in tasks:
        if (t, *cols[0][0]) in res:
            lines.append(f"| {t} | " + " | ".join(diff_cell(tests.get(("versus", t, x, y))) for x, y in cols) + " |")
    return "\n".join(lines)


def weight_cell(ws, part):
    """The mean over seeds of the weights' 5th-95th percentile range and share > 5 % from 1 (part: all / last)."""
    if not ws:
        return "–"
    m = lambda k: np.mean([float(w[f"{k}_{part}"]) for w in ws])
    return f"{m('p5'):.3f}–{m('p95'):.3f}, {100 * m('off_5pct'):.0f} %"


def variants_table(rows, tests, weights, tasks=TASKS, variants=None):
    """Per task, FlowCritic at the cpu preset and each labelled variant (default: all in rows): mean ± std (n),
    the difference to PPO and to FlowCritic (as versus), and how much the CoV weights varied (weights.csv: the
    seeds' mean 5th-95th percentile of the batch's weights and share more than 5 % from 1, over the run / its
    last 10 %)."""
    variants = labelled(rows) if variants is None else variants
    res, wts = groups(rows), weights_by_arm(weights)
    lines = ["| task | variant | return | − PPO | − FlowCritic | weights: run | last 10 % |",
             "|---" * 7 + "|"]
    # every task with a variant's rows or a logged paper run: the paper's weights per task, variants or not
    for t in [t for t in tasks if any((t, "flow", v) in res for v in variants) or (t, "flow", "cpu") in wts]:
        for v in ("cpu", *variants):
            if (t, "flow", v) not in res:
                continue
            x, ws = res[(t, "flow", v)], wts.get((t, "flow", v))
            cell = seeds_cell(x)
            vs = [diff_cell(tests.get(("versus", t, ("flow", v), y))) for y in (("mse", "cpu"), ("flow", "cpu"))]
            vs[1] = "–" if v == "cpu" else vs[1]
            lines.append(f"| {t} | {'FlowCritic' if v == 'cpu' else v} | {cell} | {vs[0]} | {vs[1]} | "
                         f"{weight_cell(ws, 'all')} | {weight_cell(ws, 'last')} |")
    return "\n".join(lines)


def variants_summary(rows, tests, weights, variants, tasks=TASKS):
    """The README's short form of variants_table, one row per task: FlowCritic's weights (run; last 10 %), then
    per variant its return, its difference to FlowCritic and its weights over the last 10 %."""
    res, wts = groups(rows), weights_by_arm(weights)
    lines = ["| task | FlowCritic's weights: run; last 10 % | " + " | ".join(variants) + " |",
             "|---" * (2 + len(variants)) + "|"]
    for t in [t for t in tasks if any((t, "flow", v) in res for v in variants) or (t, "flow", "cpu") in wts]:
        cells = [f"{weight_cell(wts.get((t, 'flow', 'cpu')), 'all')}; {weight_cell(wts.get((t, 'flow', 'cpu')), 'last')}"]
        for v in variants:
            x = res.get((t, "flow", v))
            c = tests.get(("versus", t, ("flow", v), ("flow", "cpu")))  # its interval: variants_table
            d = "–" if c is None else f"{c['d']:+.0f}, {c['p_holm']:.2f} {c['verdict']}"
            cells.append("–" if not x else f"{seeds_cell(x)}; {d}; {weight_cell(wts.get((t, 'flow', v)), 'last')}")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def aggregate_table(agg):
    lines = ["| X | tasks | IQM | P(X > PPO) | P(X > FlowCritic) |", "|---|---|---|---|---|"]
    f = lambda s, nd=3: f"{s[0]:.{nd}f} [{s[1]:.{nd}f}, {s[2]:.{nd}f}]" if s else "–"  # 3 places: 0.996 is not 1.00
    for name, a in agg.items():
        lines.append(f"| {name} | {len(a['tasks'])} | {f(a['iqm'])} | {f(a['p_improvement'])} | {f(a.get('p_vs_flowcritic'))} |")
    return "\n".join(lines)


def modes(rows):
    """The share of runs in each mode of the bimodal tasks (MODES' thresholds), per cpu-preset critic (the paper's
    arms: the variants' returns are in their own table)."""
    res = groups(rows)
    arms = [(c, "cpu") for c in NAMES]
    arms = [a for a in arms if any(len(res.get((t, *a), ())) >= 2 for t in MODES)]
    lines = ["| upper mode | " + " | ".join(arm_name(*a) for a in arms) + " |", "|---" * (len(arms) + 1) + "|"]
    for t, (thr, up, down) in MODES.items():
        cells = [f"{sum(x > thr for x in res[(t, *a)])}/{len(res[(t, *a)])}" if len(res.get((t, *a), ())) >= 2 else "–"
                 for a in arms]
        lines.append(f"| {t} {up} (> {thr:,}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def random_returns(tasks=TASKS, episodes=100):
    """RANDOM_RETURNS measured: the mean return of uniform random actions on each Gymnasium v5 task."""
    import gymnasium as gym

    out = {}
    for t in tasks:
        env = gym.make(f"{t}-v5")
        env.action_space.seed(0)
        total = 0.0
        for ep in range(episodes):
            env.reset(seed=ep)
            done = False
            while not done:
                _, r, term, trunc, _ = env.step(env.action_space.sample())
                total, done = total + float(r), term or trunc
        out[t] = round(total / episodes, 1)
    return out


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
            sd = y.std(0, ddof=1) if len(y) > 1 else np.zeros_like(x)  # sample std, as the tables
            ax.fill_between(x, y.mean(0) - sd, y.mean(0) + sd, alpha=0.2)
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
            ax.bar(i, np.mean(v), yerr=np.std(v, ddof=1) if len(v) > 1 else 0, capsize=4, color=["C0", "C1", "C2", "C3", "C7"][i])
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


def plot_variants(rows, path, tasks=TASKS):
    """Every seed's score on the aggregates' scale (`normalised`) for PPO, FlowCritic and the labelled variants of
    VARIANT_GRID, grouped by task; a bar: the mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = groups(rows)
    arms = [("mse", "cpu"), ("flow", "cpu")] + [("flow", v) for v in VARIANT_GRID]
    tasks = [t for t in tasks if res.get((t, "mse", "cpu")) and any(res.get((t, "flow", v)) for v in VARIANT_GRID)]
    if not tasks:
        return False
    fig, ax = plt.subplots(figsize=(8, 3.2))
    w = 0.8 / len(arms)
    for j, (c, v) in enumerate(arms):
        for i, t in enumerate(tasks):
            x = normalised(res, t, res.get((t, c, v), []))
            if len(x):
                pos = i - 0.4 + w * (j + 0.5)
                ax.bar(pos, x.mean(), w * 0.9, color=f"C{j}", alpha=0.35, label=arm_name(c, v) if i == 0 else None)
                ax.scatter(np.full(len(x), pos), x, color=f"C{j}", s=9, zorder=3)
    ax.axhline(1, color="k", lw=0.6)
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylabel("(return - random) / (PPO mean - random)", fontsize=8)
    ax.set_title("1M steps, cpu preset: every seed (dots), the mean (bars)", fontsize=9)
    ax.legend(fontsize=7, ncol=len(arms))
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


BEGIN, END = "<!-- results-table:begin -->", "<!-- results-table:end -->"  # the README's block
# results/benchmarks.md's block: every labelled variant's full rows (the README has their short form)
VBEGIN, VEND = "<!-- variants-table:begin -->", "<!-- variants-table:end -->"


def block_span(text, begin=BEGIN, end=END):
    """(start, end) of what lies between the markers (the README's by default), or None without them."""
    return (text.index(begin) + len(begin), text.index(end)) if begin in text and end in text else None


def runs_in(md):
    """How many runs a results block reports: the sum of its cells' seed counts, '(n)'."""
    return sum(int(n) for n in re.findall(r"\((\d+)\)", md))


def report(out, readme, fewer_runs=False):
    """Figures and the README block from the CSVs. Refused, before anything is written: no runs, a README
    without its markers, or a block that would report fewer runs than it does (unless fewer_runs)."""
    runs_csv, curves_csv = os.path.join(out, "runs.csv"), os.path.join(out, "curves.csv")
    data = read_locked(out)
    rows, curves = data["runs.csv"], data["curves.csv"]
    if not rows:
        sys.exit(f"error: no runs in {runs_csv}: nothing to report (run the grid first)")
    tests, agg = comparisons(rows), aggregate_json(rows)
    t1 = ", Table I's below included" if any(k[0] == "table1" for k in tests) else ""
    md = (table(rows) + "\n\nFlowCritic − each baseline: difference [95 % Welch CI], Holm-adjusted p "
          f"({sum(k[2][1] in ('cpu', 'table1') for k in tests)} tests{t1}), wins / loses if < 0.05, "
          "else n.s.:\n\n" + versus(rows, tests))
    paper = sorted((c["p_holm"], k) for k, c in tests.items() if k[2][1] in ("cpu", "table1"))
    if paper:
        md += ("\n\nThe paper's method's two smallest Holm-adjusted p: " + "; ".join(
            f"{p:.2f} ({k[1]}{', Table I' if k[0] == 'table1' else ''}, − {NAMES[k[3][0]]})" for p, k in paper[:2]) + ".")
    if any(r["variant"] == "table1" for r in rows):
        md += ("\n\nTable I's defaults (`--preset paper`) at the same 1M steps:\n\n" + table(rows, TASKS[:2], "table1", ("flow", "mse"), tests))
    shown = [v for v in VARIANT_GRID if v in labelled(rows)]  # the sweep's other alphas: results/distribution.md
    if shown or data["weights.csv"]:
        md += ("\n\nThe CoV weights (5th–95th percentile of a batch, share > 5 % from 1; FlowCritic: seed 6, the run logged with them) and "
               "the labelled variants ([not the paper's](results/distribution.md#a-calibrated-variant-not-in-the-paper)): "
               f"return; − FlowCritic, Holm p ({sum(k[2][1] not in ('cpu', 'table1') for k in tests)} "
               "tests); weights, last 10 % ([all rows](results/benchmarks.md#the-labelled-variants)):\n\n"
               + variants_summary(rows, tests, data["weights.csv"], shown))
    md += ("\n\nAcross tasks (rliable: IQM of (x − random) / (PPO mean − random), probabilities of improvement; "
           "95 % stratified bootstrap):\n\n" + aggregate_table(agg["vs_ppo"]) + "\n\n" + modes(rows))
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
    plot_variants(rows, os.path.join(out, "variants.png"))
    if text is not None:
        with open(readme, "w") as f:
            f.write(text)
    bench = os.path.join(out, "benchmarks.md")  # --out results/: its block; another --out has none
    btext = open(bench).read() if os.path.isfile(bench) else ""
    if block_span(btext, VBEGIN, VEND):
        a, b = block_span(btext, VBEGIN, VEND)
        with open(bench, "w") as f:
            f.write(btext[:a] + "\n" + variants_table(rows, tests, data["weights.csv"]) + "\n" + btext[b:])
    with open(os.path.join(out, "aggregate.json"), "w") as f:
        json.dump(agg, f, indent=1)
        f.write("\n")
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
    p.add_argument("--merge", metavar="DIR", help="append the runs of another results folder that --out lacks, then report")
    p.add_argument("--list", action="store_true", help="print one self-contained command per pending run, run nothing")
    p.add_argument("--run", nargs=4, metavar=("ENV", "CRITIC", "VARIANT", "SEED"),
                   help="run (or resume) this one run and append its row (what --list prints)")
    p.add_argument("--random-returns", action="store_true",
                   help="only measure the random-policy returns that normalise the aggregates, and print them")
    p.add_argument("--fewer-runs", action="store_true",
                   help="rewrite the README table even if it then reports fewer runs than it does now")
    a = p.parse_args()
    if sum(map(bool, (a.report, a.list, a.run, a.random_returns, a.merge))) > 1:
        sys.exit("error: --report, --list, --run, --merge and --random-returns are different modes: give one")
    if a.random_returns:
        return say(json.dumps(random_returns(a.tasks)))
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
    ours = {os.path.abspath(a.out)} | (set() if a.merge else {os.path.abspath(a.runs_dir)})  # --merge runs nothing
    if (a.steps != STEPS or a.extra) and not a.report and repo & ours:
        # a run's key is its task, critic, variant and seed: other runs there would pass for the grid's
        sys.exit(f"error: --steps and --extra make runs unlike the grid's ({STEPS:,} steps, no extra flags): "
                 f"give them their own --out and --runs-dir")
    if not os.path.isdir(a.out) or not os.access(a.out, os.W_OK):
        sys.exit(f"error: --out {a.out} is not a writable folder")
    read_locked(a.out)  # a bad row is refused before the lock or any run
    if a.merge:
        if not os.path.isfile(os.path.join(a.merge, "runs.csv")):
            sys.exit(f"error: --merge {a.merge} has no runs.csv")
        merge(a.merge, a.out, a.steps)
        return report(a.out, a.readme, a.fewer_runs)
    if a.run:
        env, critic, variant, seed = a.run
        if env not in TASKS or critic not in NAMES or variant not in VARIANTS or not seed.isdigit() or int(seed) < 1:
            sys.exit(f"error: --run {' '.join(a.run)}: expected a task ({', '.join(TASKS)}), a critic ({', '.join(NAMES)}), "
                     f"a variant ({', '.join(VARIANTS)}) and a seed >= 1")
        return run_grid([(env, critic, variant, int(seed))], a.out, a.runs_dir, a.steps, extra, 1)
    if a.list:
        jobs = grid(tuple(a.tasks), range(1, a.seeds + 1), range(1, min(3, a.seeds) + 1), a.only)
        return list_commands(jobs, a.out, a.runs_dir, a.steps, extra)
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
