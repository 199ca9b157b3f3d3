"""Does the flow critic learn the return distribution? Its samples against Monte-Carlo returns.

    python results/distribution.py --ckpt runs/grid/cpu/Hopper_flow_s1/checkpoint.pt
    python results/distribution.py --ckpt runs/var_Hopper/checkpoint.pt --tag calibrated   # a labelled variant

From a few hundred states visited by the trained policy, each restored with set_state in many
envs at once, the same (stochastic) policy is rolled out to get Monte-Carlo discounted returns, in
the critic's units (rewards divided by the run's reward scale), over `--horizon` steps with the
critic's value bootstrapping the rest (gamma^horizon of it) and no time limit. They are compared with
`--samples` samples of the velocity field per state: std ratio, W1, calibration of the quantiles
(PIT), and the CoV that the weights of Eq. 26 see (n = 10, as in training). The critic samples as it did in
training (its --ode-steps, --ode-solver and, with --flow-scale, its location and scale). Existing outputs are kept
unless --overwrite. A checkpoint whose task no longer builds (its xml gone) or whose saved args do not
fit its weights is refused in one line, before any rollout.

    python results/distribution.py --sampler-check   # which sampler resolves a narrow distribution, per evaluation

--sampler-check (no checkpoint) trains the cpu preset's velocity field ([256]x2) on known state-dependent Gaussian
returns as narrow as the trained runs' (std 0.05 within a state, 0.5 across states) and measures the output / target
std of each sampler against its cost: Euler at 5-100 steps on the plain flow, and Euler / Heun on the standardised
flow (--flow-scale); the exact-velocity column is the same integration with the true marginal velocity. Writes
distribution_sampler.json.
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import time  # noqa: E402

import envs  # noqa: E402
from grid import OneLineParser  # noqa: E402  (one-line errors)
import flowcritic as fc  # noqa: E402


def exact_ratio(s, steps, solver, n=100_000):
    """Output / target std of the sampler with the exact marginal velocity from N(0, 1) to N(0, s^2)."""
    x, dt = torch.randn(n, generator=torch.Generator().manual_seed(0)).double(), 1.0 / steps
    vel = lambda x, t: (t * s * s - (1 - t)) / ((1 - t) ** 2 + t * t * s * s) * x
    for k in range(steps):
        v = vel(x, k * dt)
        if solver == "heun":
            v = 0.5 * (v + vel(x + dt * v, (k + 1) * dt))
        x = x + dt * v
    return float(x.std() / s)


def sampler_check(out, grad_steps=3000, within=0.05, across=0.5, obs_dim=8):
    """--sampler-check: see the docstring. The standardised field learns (z - loc) / scale with loc, scale the
    targets' mean and their std about the state's mean, as --flow-scale does in training."""
    torch.manual_seed(0)
    w = torch.randn(obs_dim) / obs_dim**0.5
    mean_of = lambda obs: 2.5 + across * obs @ w  # the state's mean return; its std is `within`
    loc, scale = 2.5, within
    results = {"within_state_std": within, "across_state_std": across, "grad_steps": grad_steps, "samplers": []}
    for standardised in (False, True):
        field = fc.VelocityField(obs_dim, (256, 256))
        opt = torch.optim.Adam(field.parameters(), lr=3e-4, eps=1e-5)
        for _ in range(grad_steps):
            obs = torch.randn(256, obs_dim)
            z = mean_of(obs) + within * torch.randn(256)
            z = (z - loc) / scale if standardised else z
            eps, t = torch.randn(256), torch.rand(256)
            o, u = fc.flow_path(eps, z, t)
            loss = fc.flow_matching_loss(field(obs, o, t), None, u, None)
            opt.zero_grad()
            loss.backward()
            opt.step()
        obs = torch.randn(200, obs_dim)
        for solver, steps in ([("euler", 5), ("euler", 20), ("euler", 50), ("euler", 100), ("heun", 5)] if not
                              standardised else [("euler", 5), ("euler", 10), ("heun", 3), ("heun", 5)]):
            with torch.inference_mode():
                t0 = time.perf_counter()
                z = fc.sample_returns(field, obs, torch.randn(200, 1000), steps, solver=solver).double()
                wall = time.perf_counter() - t0
            z = loc + scale * z if standardised else z
            s_field = 1.0 if standardised else within
            row = {"flow": "standardised" if standardised else "plain", "solver": solver, "steps": steps,
                   "field_evaluations": steps * (2 if solver == "heun" else 1), "sample_s": round(wall, 3),
                   "std_ratio_median": float((z.std(1) / within).median()),
                   "mean_error_median": float((z.mean(1) - mean_of(obs)).abs().median()),
                   "exact_velocity_std_ratio": exact_ratio(s_field, steps, solver)}
            results["samplers"].append(row)
            print(json.dumps(row), flush=True)
    with open(os.path.join(out, "distribution_sampler.json"), "w") as f:
        json.dump(results, f, indent=1)


def mixture_moments(rewards, alive, boot_mean, boot_var, gamma, lam):
    """The mean and second moment of mixture_target's z_0 per rollout, in closed form: z_0 = sum_{k<n} gamma^k r_k
    + gamma^n Z(s_n), n = k + 1 with probability (1 - lam) lam^k (the rest at n = K), no bootstrap once the
    episode has ended (it then holds the whole return). rewards [K, B]; alive [K, B]: the episode lives on
    after step k; boot_mean, boot_var [K, B]: Z's mean and variance at s_{k+1}."""
    K = rewards.shape[0]
    k = torch.arange(K, dtype=torch.float64)[:, None]
    p = (1 - lam) * lam**k
    p[-1] = lam ** (K - 1)
    live_before = torch.cat([torch.ones_like(alive[:1]), alive[:-1]])
    x = torch.cumsum(gamma**k * rewards * live_before, 0) + torch.where(alive, gamma ** (k + 1) * boot_mean, 0.0)
    return (p * x).sum(0), (p * (x**2 + torch.where(alive, gamma ** (2 * k + 2) * boot_var, 0.0))).sum(0)


def main():
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", help="checkpoint.pt of a flow run on a built-in MuJoCo task")
    p.add_argument("--sampler-check", action="store_true", help="measure the samplers on known narrow returns (no --ckpt)")
    p.add_argument("--states", type=int, default=200, help="states to test")
    p.add_argument("--rollouts", type=int, default=32, help="Monte-Carlo rollouts per state")
    p.add_argument("--horizon", type=int, default=500, help="rollout steps (gamma^horizon of the return is bootstrapped)")
    p.add_argument("--samples", type=int, default=1000, help="critic samples per state")
    p.add_argument("--out", default=os.path.join(ROOT, "results"),
                   help="folder for distribution_{env}.png / .json (default: the repository's results/)")
    p.add_argument("--overwrite", action="store_true", help="replace existing distribution_{env}.png / .json")
    p.add_argument("--tag", default="", help="name the outputs distribution_{env}_{tag}.png / .json (e.g. a variant)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    if a.sampler_check:
        torch.set_num_threads(1)
        return sampler_check(a.out)
    if a.ckpt is None:
        sys.exit("error: --ckpt is required (or --sampler-check)")
    if min(a.states, a.rollouts, a.horizon, a.samples) < 2:
        sys.exit("error: --states, --rollouts, --horizon and --samples must be >= 2")
    if not 0 <= a.seed < 2**31:
        sys.exit(f"error: --seed must be in [0, 2^31), got {a.seed}")
    if not os.path.isdir(a.out) or not os.access(a.out, os.W_OK):
        sys.exit(f"error: --out {a.out} is not a writable folder")
    try:
        ckpt = fc.load_checkpoint(a.ckpt)
    except ValueError as e:
        sys.exit(f"error: {str(e).replace('--resume', '--ckpt', 1)}")
    args = fc.Args(**{k: tuple(v) if isinstance(v, list) else v for k, v in ckpt["args"].items()
                      if k in fc.Args.__dataclass_fields__})
    if args.critic != "flow" or args.env not in envs.TASKS or args.env.startswith("Go2"):
        sys.exit(f"error: {a.ckpt} is a {args.critic} run on {args.env}; this needs a flow run on a Gymnasium MuJoCo task")
    if a.tag and not a.tag.replace("_", "").replace("-", "").isalnum():
        sys.exit(f"error: --tag is a name of letters, digits, - and _, got {a.tag!r}")
    name = f"distribution_{args.env}" + (f"_{a.tag}" if a.tag else "")
    outputs = [os.path.join(a.out, f"{name}.{ext}") for ext in ("png", "json")]
    if not a.overwrite and any(os.path.exists(f) for f in outputs):
        sys.exit(f"error: {' / '.join(f for f in outputs if os.path.exists(f))} exists; pass --overwrite to replace it, "
                 "or choose another --out")
    torch.manual_seed(a.seed)
    torch.set_num_threads(1)

    try:
        env = envs.make(args.env, 16, seed=a.seed + 777, **json.loads(args.env_kwargs))  # the task as trained
    except (TypeError, ValueError) as e:  # e.g. the run's --env-kwargs xml has gone since
        sys.exit(f"error: {a.ckpt}: its task no longer builds ({e})")
    try:  # the networks its saved args describe, with its weights
        actor = fc.Actor(env.obs_dim, env.act_dim, args.actor_hidden)
        actor.load_state_dict(ckpt["actor"])
        critic = fc.FlowCritic(env.critic_obs_dim, args)
        critic.load_state_dict(ckpt["critic"])
        obs_norm, cobs_norm = fc.Normalizer(env.obs_dim), fc.Normalizer(env.critic_obs_dim)
        obs_norm.load_state_dict(ckpt["obs_norm"])
        cobs_norm.load_state_dict(ckpt["cobs_norm"])
    except (RuntimeError, TypeError, ValueError) as e:  # torch's message: a title line, then one per mismatch
        lines = [line.strip() for line in str(e).splitlines() if line.strip()] or [type(e).__name__]
        sys.exit(f"error: {a.ckpt}: its saved args and weights disagree ({lines[min(1, len(lines) - 1)]})")
    scale = float(torch.sqrt(ckpt["reward_scaler"]["var"][0] + 1e-8)) if args.scale_rewards else 1.0
    nrm = (lambda o: obs_norm(o)) if args.norm_obs else (lambda o: o)
    cnrm = (lambda o: cobs_norm(o)) if args.norm_obs else (lambda o: o)
    lo, hi = env.action_low, env.action_high

    # states the trained policy visits: snapshots every 37 steps of 16 envs after a 100-step warm-up
    qpos, qvel, cobs = [], [], []
    obs = env.reset()
    with torch.inference_mode():
        for t in range(100 + 37 * (a.states // 16 + 1)):
            if t >= 100 and (t - 100) % 37 == 0:
                qpos.append(env.qpos.copy()), qvel.append(env.qvel.copy()), cobs.append(env.critic_obs())
            obs = env.step(torch.clamp(actor.dist(nrm(obs)).sample(), lo, hi))[0]
    env.close()
    qpos, qvel = np.concatenate(qpos)[: a.states], np.concatenate(qvel)[: a.states]
    cobs = torch.cat(cobs)[: a.states]

    # Monte-Carlo: every state in `rollouts` envs, the stochastic policy, termination ends the return
    mc = envs.make(args.env, a.states * a.rollouts, seed=a.seed + 999, **json.loads(args.env_kwargs))
    mc.max_episode_steps = 10**9  # no time limit: the critic bootstraps through time limits
    obs = mc.set_state(np.repeat(qpos, a.rollouts, 0), np.repeat(qvel, a.rollouts, 0))
    ret = torch.zeros(a.states * a.rollouts, dtype=torch.float64)
    alive = torch.ones_like(ret, dtype=torch.bool)
    # On the same rollouts, the critic's own mixture target at each first state (mixture_moments): per step,
    # the rewards, whether the episode lives on, and Z's mean and variance at s_{k+1} from 4 critic samples
    # (their own generator: the rollouts draw as they did without this), over the rollout length of training.
    K, gen, steps = min(a.horizon, args.num_steps), torch.Generator().manual_seed(a.seed), []
    with torch.inference_mode():
        for k in range(a.horizon):
            obs, r, term, trunc, _ = mc.step(torch.clamp(actor.dist(nrm(obs)).sample(), lo, hi))
            ret += torch.where(alive, args.gamma**k * r.double() / scale, 0.0)
            alive &= ~(term | trunc)
            if k < K:
                zk = critic.sample(cnrm(mc.critic_obs()), torch.randn(len(ret), 4, generator=gen)).double()
                steps.append((r.double() / scale, alive.clone(), zk.mean(1), zk.var(1)))
        z_end = critic.sample(cnrm(mc.critic_obs()), torch.randn(len(ret), args.n_samples))
        ret += torch.where(alive, args.gamma**a.horizon * fc.truncated_mean(z_end, args.trunc_m).double(), 0.0)
    mc.close()
    mc_ret = ret.view(a.states, a.rollouts).numpy()

    with torch.inference_mode():
        z = critic.sample(cnrm(cobs), torch.randn(a.states, a.samples)).double().numpy()
        z10 = critic.sample(cnrm(cobs), torch.randn(a.states, args.n_samples)).numpy()
        # the value estimate the update sees, V_trunc of n samples (Eq. 22), drawn 20 times per state
        v_draws = torch.stack([fc.truncated_mean(critic.sample(cnrm(cobs), torch.randn(
            a.states, args.n_samples)), args.trunc_m) for _ in range(20)], 1).double().numpy()

    qs = np.linspace(0.01, 0.99, 99)
    mc_std, z_std = mc_ret.std(1), z.std(1)
    w1 = np.abs(np.quantile(z, qs, axis=1) - np.quantile(mc_ret, qs, axis=1)).mean(0)
    pit = np.array([(z[i][None, :] < mc_ret[i][:, None]).mean(1) for i in range(a.states)]).ravel()
    lo10, hi90 = np.quantile(z, 0.1, axis=1), np.quantile(z, 0.9, axis=1)
    cover80 = ((mc_ret >= lo10[:, None]) & (mc_ret <= hi90[:, None])).mean()
    cov_mc = mc_std / np.abs(mc_ret.mean(1))
    cov_z10 = z10.std(1) / np.abs(z10.mean(1))
    res = {
        "ckpt": a.ckpt, "env": args.env, "tag": a.tag,
        "variant": {k: getattr(args, k) for k in ("target", "flow_scale", "ode_solver", "ode_steps")}, "global_step": ckpt["global_step"], "states": a.states,
        "rollouts": a.rollouts, "horizon": a.horizon, "samples": a.samples,
        "mc_return_mean": float(mc_ret.mean()), "critic_mean": float(z.mean()),
        "mean_error_median": float(np.median(np.abs(z.mean(1) - mc_ret.mean(1)))),
        "std_ratio_median": float(np.median(z_std / mc_std)),
        "std_ratio_q25_q75": [float(np.quantile(z_std / mc_std, q)) for q in (0.25, 0.75)],
        "w1_median": float(np.median(w1)), "w1_over_mc_std_median": float(np.median(w1 / mc_std)),
        "coverage_of_critic_10_90_interval": float(cover80),
        "cov_mc_median": float(np.median(cov_mc)), "cov_critic_n10_median": float(np.median(cov_z10)),
        # noise of the n-sample value estimate (std over 20 draws, median over states) vs how much the
        # value differs between the states (std over states of the 1000-sample mean)
        "v_trunc_noise_median": float(np.median(v_draws.std(1))), "v_spread_over_states": float(z.mean(1).std()),
        "v_trunc_bias_median": float(np.median(v_draws.mean(1) - z.mean(1))),
    }
    # The critic against its own mixture target at s (one Bellman step of --target mixture from the critic's
    # outputs, whatever the run's target): std ratios to the critic's and to the MC returns; and the target's
    # part from G_n + gamma^n E[Z(s_n)] alone, whose variance with exact means is at most Var G (total variance:
    # Var G - E[gamma^2n Var Z(s_n)]), ~(1 - E[gamma^2n]) Var G where Var Z is alike across states.
    rew, live, boot_m, boot_v = (torch.stack(x) for x in zip(*steps))
    moments = [mixture_moments(rew, live, boot_m, v, args.gamma, args.gae_lambda) for v in (boot_v, 0 * boot_v)]
    (m1, m2), (_, m2_mean) = [(x.view(a.states, a.rollouts).mean(1) for x in m) for m in moments]
    var_t, var_tm = (m2 - m1**2).numpy(), (m2_mean - m1**2).numpy()
    one = torch.ones(K, 1, dtype=torch.float64)
    e2n = float(mixture_moments(0 * one, one.bool(), one, 0 * one, args.gamma, args.gae_lambda)[1])  # E[gamma^2n]
    res["target_std_over_critic_std_median"] = float(np.median(np.sqrt(var_t) / z_std))
    res["target_std_over_mc_std_median"] = float(np.median(np.sqrt(var_t) / mc_std))
    res["target_mean_part_over_mc_var_median"] = float(np.median(var_tm / mc_ret.var(1, ddof=1)))
    res["one_minus_e_gamma_2n"] = 1 - e2n
    print(json.dumps(res))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    ax[0].loglog(mc_std, z_std, ".", ms=4)
    m = [min(mc_std.min(), z_std.min()), max(mc_std.max(), z_std.max())]
    ax[0].plot(m, m, "k--", lw=1, label="equal")
    ax[0].set_xlabel("Monte-Carlo return std")
    ax[0].set_ylabel("critic sample std")
    ax[0].set_title(f"spread: median ratio {res['std_ratio_median']:.2f}")
    ax[0].legend()
    ax[1].hist(pit, bins=20, range=(0, 1), density=True)
    ax[1].axhline(1, color="k", ls="--", lw=1)
    ax[1].set_xlabel("critic CDF at the Monte-Carlo return (PIT)")
    ax[1].set_title(f"calibration: {cover80:.0%} inside the 10-90 % interval")
    order = np.argsort(mc_std)
    for j, i in enumerate(order[[len(order) // 4, len(order) // 2, 3 * len(order) // 4]]):
        ax[2].hist(mc_ret[i], bins=15, alpha=0.35, density=True, color=f"C{j}")
        ax[2].hist(z[i], bins=40, density=True, histtype="step", color=f"C{j}")
    ax[2].set_xlabel("return (critic units)")
    ax[2].set_title("3 states: Monte-Carlo (filled) vs critic (line)")
    fig.suptitle(f"{args.env}, FlowCritic{' (' + a.tag + ')' if a.tag else ''} at {ckpt['global_step']:,} steps: {a.states} states, "
                 f"{a.rollouts} rollouts each, {a.samples} critic samples", fontsize=10)
    fig.tight_layout()
    fig.savefig(outputs[0], dpi=110)
    with open(outputs[1], "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
