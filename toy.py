"""Single-step value estimation (the paper's Sec. V-A, Fig. 3): point estimate vs FlowCritic.

States s ~ U([-3, 3]^2), one step, return = reward; rewards inside |s| <= 1 carry heavy-tailed noise
(a 20 % component with sigma = 10). Both critics have the same MLP and see the same (s, r) pairs
from [-2, 2]^2: an MSE regression, and a velocity field trained with flow matching whose value is
the truncated mean of n ODE samples, with the CoV from the same samples.

    python toy.py --out assets --overwrite   # 3 seeds (2-5 min on one core): toy.png, table, last line JSON
    python toy.py --quick --out /tmp         # ~5 s, a small MLP that still shows the effect; what the test runs

Single step, so the flow target z_hat is the sampled reward itself: nothing is bootstrapped and
the old-network velocity clipping (Eq. 20) has nothing to stabilise; the loss is plain CFM.
Rewards are used raw (no scaling), and there is no policy: this checks the critic only. An existing
toy.png is never replaced without --overwrite.
"""
import importlib.util
import json
import math
import os
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, replace

import numpy as np
import torch
import torch.nn as nn

import envs  # available_memory() (flowcritic imports it anyway)
from flowcritic import (VelocityField, cli, coefficient_of_variation, flow_matching_loss, flow_path, mlp,
                        sample_returns, truncated_mean)

QUICK = dict(seeds=2, hidden=(64, 64), steps=1000, learning_rate=3e-3, n_data=4096, grid=21)


@dataclass
class Args:
    """Single-step value estimation (the paper's Sec. V-A, Fig. 3): MSE point estimate vs FlowCritic.
    --quick runs a seconds-long version (2 seeds, MLP 64x64, 1000 steps) that still shows the effect."""

    seeds: int = 3
    """number of seeds (1..seeds); the table shows mean and std over them"""
    n_samples: int = 10
    """n: ODE samples per state for the value and the CoV (Table I)"""
    trunc_m: int = 1
    """m: largest samples dropped by the truncated estimator (Table I)"""
    hidden: tuple[int, ...] = (256, 256, 256)
    """MLP widths of both critics (ReLU); the paper's control-task critic is 512x4"""
    n_data: int = 20_000
    """training pairs (s, r), s ~ U([-2, 2]^2), drawn once per seed"""
    steps: int = 3000
    """Adam steps for each critic (same minibatches for both)"""
    batch_size: int = 256
    """minibatch size"""
    learning_rate: float = 5e-4
    """Adam learning rate (Table I)"""
    max_grad_norm: float = 1.0
    """gradient-norm clip (Table I)"""
    ode_steps: int = 5
    """Euler steps of the sampling ODE (paper: 5)"""
    grid: int = 61
    """evaluation grid points per axis over [-3, 3]"""
    out: str = "."
    """folder for toy.png (created if missing)"""
    overwrite: bool = False
    """replace an existing toy.png in --out"""
    quick: bool = False
    """seconds-long run (what the test runs): 2 seeds, MLP 64x64, 1000 steps at lr 3e-3, 4096 pairs, 21x21 grid
    (flags given beside it override these)"""
    threads: int = 1
    """torch CPU threads (one is fastest for these small matmuls on a shared CPU)"""
    seed_offset: int = 0
    """seeds are seed_offset + 1 .. seed_offset + seeds"""


# ----------------------------------------------------------------------------- the environment (Sec. V-A)
MU1, MU2, ELL = (0.8, 0.8), (-0.8, -0.8), 0.5
EPS_MIX, SIGMA1, SIGMA2, SIGMA3 = 0.2, 0.05, 10.0, 0.01
EXTRA_N, EXTRA_M = 30, 3  # the paper's best ablation pair (Fig. 6c)


def v_star(s):
    d1 = ((s - torch.tensor(MU1)) ** 2).sum(-1)
    d2 = ((s - torch.tensor(MU2)) ** 2).sum(-1)
    return 1.5 * torch.exp(-d1 / (2 * ELL**2)) - 1.5 * torch.exp(-d2 / (2 * ELL**2))


def sample_reward(s, k=None):
    """r ~ (1 - eps) N(V*, s1^2) + eps N(V*, s2^2) inside |s| <= 1, N(V*, s3^2) elsewhere; [B] or [B, k]."""
    shape = s.shape[:1] if k is None else (s.shape[0], k)
    v = v_star(s) if k is None else v_star(s)[:, None].expand(shape)
    noisy = s.norm(dim=-1) <= 1.0
    noisy = noisy if k is None else noisy[:, None].expand(shape)
    sigma = torch.where(torch.rand(shape) < EPS_MIX, SIGMA2, SIGMA1)
    sigma = torch.where(noisy, sigma, torch.full(shape, SIGMA3))
    return v + sigma * torch.randn(shape)


def regions(s):
    """Masks: the noisy disc |s| <= 1, the quiet rest of the training box, and outside the box."""
    noisy = s.norm(dim=-1) <= 1.0
    inside = (s.abs() <= 2.0).all(-1)
    return {"noisy": noisy, "quiet": inside & ~noisy, "ood": ~inside}


def eval_grid(points):
    xs = np.linspace(-3, 3, points)
    gx, gy = np.meshgrid(xs, xs)
    return xs, torch.tensor(np.stack([gx.ravel(), gy.ravel()], -1), dtype=torch.float32)


def parse_args(argv):
    """Command line -> Args: --quick is a preset (QUICK), and flags given beside it override it."""
    quick = False
    for flag in argv:  # the last one wins, as in tyro
        quick = True if flag == "--quick" else False if flag == "--no-quick" else quick
    return check_args(cli(Args, argv, replace(Args(), quick=True, **QUICK) if quick else Args()))


def check_args(args):
    """args, each value checked against its meaning before any training (ValueError)."""
    for name, low, high in (("seeds", 1, 1000), ("n_samples", 2, 10**4), ("n_data", 1, 10**7), ("steps", 1, 10**7),
                            ("batch_size", 1, 10**6), ("ode_steps", 1, 1000), ("grid", 2, 301),
                            ("threads", 1, os.cpu_count() or 1), ("seed_offset", 0, 2**31 - 1000)):
        if not low <= getattr(args, name) <= high:
            raise ValueError(f"--{name.replace('_', '-')} must be in [{low}, {high}], got {getattr(args, name)}")
    if not 0 <= args.trunc_m < args.n_samples:
        raise ValueError(f"--trunc-m must be in [0, n_samples), got {args.trunc_m} with n_samples {args.n_samples}")
    if not args.hidden or min(args.hidden) < 1:
        raise ValueError(f"--hidden needs one or more positive widths, got {list(args.hidden)}")
    for name in ("learning_rate", "max_grad_norm"):
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be a positive number, got {getattr(args, name)}")
    empty = [k for k, mask in regions(eval_grid(args.grid)[1]).items() if not mask.any()]
    if empty:
        raise ValueError(f"--grid {args.grid} puts no state in the {' and '.join(empty)} region; use an odd grid >= 5")
    if importlib.util.find_spec("matplotlib") is None:
        raise ValueError("toy.py draws its figure with matplotlib: pip install matplotlib")
    need, free = memory_estimate(args), envs.available_memory()
    if free is not None and need > free:
        raise ValueError(f"the two critics need about {need / 1e9:,.1f} GB (weights, gradients and Adam's moments at "
                         f"--hidden {' '.join(map(str, args.hidden))}, activations at --batch-size, --grid and "
                         f"--n-samples), more than the {free / 1e9:,.1f} GB of memory available")
    if not args.out:  # os.path.join("", "toy.png") is the current folder's, and makedirs("") fails after training
        raise ValueError("--out must name a folder (got an empty string); use --out . for the current one")
    path = os.path.join(args.out, "toy.png")
    if os.path.exists(path) and not os.path.isfile(path):
        raise ValueError(f"{path} is not a file; choose another --out")
    if os.path.exists(path) and not args.overwrite:
        raise ValueError(f"{path} exists; pass --overwrite to replace it, or choose another --out")
    folder = args.out
    while not os.path.exists(folder):  # the nearest existing folder on the way must take the new ones
        folder = os.path.dirname(os.path.abspath(folder))
    if not os.path.isdir(folder) or not can_create_in(folder):
        raise ValueError(f"--out {args.out}: {folder} is not a writable folder")
    return args


def can_create_in(folder):
    """Whether a file can be created in folder, tried: os.access says yes as root even where nothing can be
    created (/proc, a read-only mount). The probe file is removed at once."""
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".toy-probe-")
    except OSError:
        return False
    os.close(fd)
    os.unlink(probe)
    return True


def memory_estimate(args):
    """Bytes the run needs at least, float32: both critics' weights with their gradients and Adam's two moments,
    the training minibatch's activations, and the evaluation's (sample_returns runs 256 grid states at a time,
    each with max(n, EXTRA_N) samples; the point critic sees the whole grid at once)."""
    h = list(args.hidden)
    params = lambda widths: sum((a + 1) * b for a, b in zip(widths[:-1], widths[1:]))  # noqa: E731
    weights = params([2, *h, 1]) + params([4, *h, 1])
    train = 2 * 3 * args.batch_size * sum(h)  # per net: pre-activation, ReLU output and its gradient
    states = args.grid**2
    evaluation = 3 * min(states, 256) * max(args.n_samples, EXTRA_N) * max(h) + 2 * states * max(h)
    return 4 * (4 * weights + train + evaluation)


# ----------------------------------------------------------------------------- training

def train(args, seed):
    torch.manual_seed(seed)
    s = torch.rand(args.n_data, 2) * 4 - 2
    r = sample_reward(s)
    point = mlp([2, *args.hidden, 1], nn.ReLU)
    field = VelocityField(2, args.hidden)
    opt_point = torch.optim.Adam(point.parameters(), lr=args.learning_rate)
    opt_field = torch.optim.Adam(field.parameters(), lr=args.learning_rate)
    for _ in range(args.steps):
        mb = torch.randint(0, args.n_data, (args.batch_size,))
        mb_s, mb_r = s[mb], r[mb]

        loss = ((point(mb_s).squeeze(-1) - mb_r) ** 2).mean()
        opt_point.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(point.parameters(), args.max_grad_norm)
        opt_point.step()

        # CFM (Eq. 18 without the clip): a fresh prior sample and flow time per pair and step
        eps, t = torch.randn_like(mb_r), torch.rand_like(mb_r)
        o, u = flow_path(eps, mb_r, t)
        loss = flow_matching_loss(field(mb_s, o, t), None, u, None)
        opt_field.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(field.parameters(), args.max_grad_norm)
        opt_field.step()
    return point, field


@torch.inference_mode()
def evaluate(args, point, field, grid):
    """Per grid state: every estimator's value and spread. The oracle rows use samples of the true
    reward distribution in place of the flow's, i.e. what a perfectly learned flow would give."""
    n, m = args.n_samples, args.trunc_m
    n_max = max(n, EXTRA_N)
    z = sample_returns(field, grid, torch.randn(grid.shape[0], n_max), args.ode_steps)
    y = sample_reward(grid, n_max)
    out = {"point": point(grid).squeeze(-1)}
    for name, samples in (("flow", z), ("oracle", y)):
        out[f"{name} n={n} m={m}"] = truncated_mean(samples[:, :n], m)
        out[f"{name} n={n} m=0"] = truncated_mean(samples[:, :n], 0)
        out[f"{name} n={EXTRA_N} m={EXTRA_M}"] = truncated_mean(samples[:, :EXTRA_N], EXTRA_M)
        out[f"{name} median n={n}"] = samples[:, :n].median(-1).values
        out[f"{name} cov n={n}"] = coefficient_of_variation(samples[:, :n])
        out[f"{name} std n={n}"] = samples[:, :n].std(-1, unbiased=False)
    return out


# ----------------------------------------------------------------------------- report

def plot(path, args, xs, err_point, err_flow, cov, std):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    g = len(xs)
    extent = (xs[0], xs[-1], xs[0], xs[-1])
    # one colour scale for (a) and (b); the few flow outliers above the 99th percentile saturate
    vmax = float(np.percentile(np.concatenate([err_point, err_flow]), 99))
    fig, axes = plt.subplots(1, 4, figsize=(20, 4.6))
    panels = (
        (err_point, "(a) |V_point - V*| (MSE regression)", dict(vmin=0, vmax=vmax, cmap="viridis")),
        (err_flow, f"(b) |V_flow - V*| (truncated mean, n={args.n_samples}, m={args.trunc_m})",
         dict(vmin=0, vmax=vmax, cmap="viridis")),
        (cov, f"(c) CoV of FlowCritic (n={args.n_samples}), log scale",
         dict(norm=LogNorm(*np.percentile(cov, [1, 99])), cmap="magma")),
        (std, "(d) std of the same samples (CoV numerator), log scale",
         dict(norm=LogNorm(*np.percentile(std, [1, 99])), cmap="magma")),
    )
    theta = np.linspace(0, 2 * np.pi, 200)
    for ax, (img, title, kw) in zip(axes, panels):
        im = ax.imshow(img.reshape(g, g), origin="lower", extent=extent, interpolation="nearest", **kw)
        ax.plot(np.cos(theta), np.sin(theta), "w--", lw=1.2, label="|s| = 1 (noisy)")
        ax.plot([-2, 2, 2, -2, -2], [-2, -2, 2, 2, -2], "w-", lw=1.2, label="training box")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        fig.colorbar(im, ax=ax, fraction=0.046, extend="max" if "vmax" in kw else "both")
    axes[0].legend(loc="lower right", fontsize=7, facecolor="gray", framealpha=0.6)
    fig.suptitle(f"Single-step environment, mean over {args.seeds} seeds, MLP {list(args.hidden)} ReLU, "
                 f"{args.steps} Adam steps x {args.batch_size}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args: Args):
    args = check_args(args)
    torch.set_num_threads(args.threads)
    start = time.time()
    xs, grid = eval_grid(args.grid)
    masks = regions(grid)
    truth = v_star(grid)

    stats, maps = {}, {"err_point": 0.0, "err_flow": 0.0, "cov": 0.0, "std": 0.0}
    main_flow = f"flow n={args.n_samples} m={args.trunc_m}"
    print(f"MLP {list(args.hidden)} ReLU for both critics, {args.n_data} pairs from [-2, 2]^2, {args.steps} Adam "
          f"steps x {args.batch_size} (lr {args.learning_rate}, grad clip {args.max_grad_norm}), "
          f"{args.ode_steps} Euler steps, {torch.get_num_threads()} thread(s)", flush=True)
    for seed in range(args.seed_offset + 1, args.seed_offset + args.seeds + 1):
        t0 = time.time()
        point, field = train(args, seed)
        est = evaluate(args, point, field, grid)
        for key, v in est.items():
            if " cov " in key:  # median: the mean is dominated by the states where |mu| ~ 0 (Eq. 25)
                rows = {f"{key} (median)": v}
            elif " std " in key:
                rows = {f"{key} (mean)": v}
            else:
                rows = {f"|err| {key}": (v - truth).abs(), f"bias {key}": v - truth}
            for row, val in rows.items():
                reduce = torch.median if row.endswith("(median)") else torch.mean
                stats.setdefault(row, []).append([float(reduce(val[mk])) for mk in masks.values()])
        maps["err_point"] = maps["err_point"] + (est["point"] - truth).abs().numpy() / args.seeds
        maps["err_flow"] = maps["err_flow"] + (est[main_flow] - truth).abs().numpy() / args.seeds
        maps["cov"] = maps["cov"] + est[f"flow cov n={args.n_samples}"].numpy() / args.seeds
        maps["std"] = maps["std"] + est[f"flow std n={args.n_samples}"].numpy() / args.seeds
        print(f"seed {seed}: {time.time() - t0:.1f} s", flush=True)

    names = list(masks)
    print(f"\nmean +- std over {args.seeds} seeds; grid {args.grid}x{args.grid} over [-3, 3]^2 "
          f"({', '.join(f'{k}: {int(v.sum())} states' for k, v in masks.items())})")
    print("'oracle' = the same estimator on samples of the true reward distribution (a perfect flow)")
    print(f"{'':34s}" + "".join(f"{k:>18s}" for k in names))
    for row, vals in stats.items():
        a = np.array(vals)
        print(f"{row:34s}" + "".join(f"{mu:10.3f} +-{sd:6.3f}" for mu, sd in zip(a.mean(0), a.std(0))))

    path = os.path.join(args.out, "toy.png")
    if all(np.isfinite(m).all() for m in maps.values()):
        os.makedirs(args.out, exist_ok=True)
        plot(path, args, xs, maps["err_point"], maps["err_flow"], maps["cov"], maps["std"])
        print(f"\nfigure: {path}; total {time.time() - start:.1f} s")
    else:
        print(f"\nfigure: not drawn, estimates not finite (training diverged); total {time.time() - start:.1f} s")

    def summary(row):  # NaN (a diverged run) as null: json.dumps would write NaN, which is not JSON
        return {k: float(v) if np.isfinite(v) else None for k, v in zip(names, np.array(stats[row]).mean(0))}

    result = {"err_point": summary("|err| point"), "err_flow": summary(f"|err| {main_flow}"),
              "cov_median": summary(f"flow cov n={args.n_samples} (median)")}
    print(json.dumps(result, allow_nan=False))
    return result


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # piped into `head`: end quietly, as Unix tools do
    try:
        cli_args = parse_args(sys.argv[1:])
    except ValueError as e:
        sys.exit(f"error: {e}")
    main(cli_args)
