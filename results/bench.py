"""Benchmark: iteration time of FlowCritic vs PPO (mse) at a given config, and the return sampling's GFLOP/s
against this CPU's matmul peak, in fp32 and bf16 (with the two's difference in V_trunc and CoV).

    python results/bench.py --env HalfCheetah --threads 1          # the cpu preset: 3 interleaved rounds of 4 iterations
    python results/bench.py --env Ant --preset paper --threads 2   # Table I's config
    python results/bench.py --resume runs/RUN/checkpoint.pt        # bf16 vs fp32 on a trained flow field

Takes flowcritic.py's flags. The iteration times are the runs' own charts/collect_time + charts/learn_time,
read back from their TensorBoard logs; nothing is kept.
"""
import copy
import json
import os
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402
import flowcritic as fc  # noqa: E402


def iteration_times(run_dir):
    """Seconds per iteration (rollout + update) as the run logged them."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    collect, learn = (acc.Scalars(f"charts/{k}_time") for k in ("collect", "learn"))
    return [c.value + l.value for c, l in zip(collect, learn)]


def benchmark(args):
    """Iteration time of flow vs mse at the given config, and GFLOP/s of the return sampling."""
    torch.set_num_threads(args.threads or os.cpu_count())
    print(f"{args.env}, preset {args.preset} ({args.num_envs}x{args.num_steps}, critic {list(args.critic_hidden)}), "
          f"CPU: {fc.cpu_name()}, {torch.get_num_threads()} threads")
    dims = [args.critic_hidden[0]] * len(args.critic_hidden)
    x = torch.randn(8192, dims[0])
    w = torch.randn(dims[0], dims[0])
    peaks = {}
    for dt in (torch.float32, torch.bfloat16):
        a, b = x.to(dt), w.to(dt)
        for _ in range(3):
            a @ b
        t0 = time.perf_counter()
        for _ in range(20):
            a @ b
        peaks[dt] = 2 * a.shape[0] * b.shape[0] * b.shape[1] * 20 / (time.perf_counter() - t0) / 1e9
    print(f"matmul peak ({x.shape[0]}x{dims[0]} @ {dims[0]}x{dims[0]}): fp32 {peaks[torch.float32]:.0f} GFLOP/s, "
          f"bf16 {peaks[torch.bfloat16]:.0f} GFLOP/s")

    n_states = (args.num_steps + 1) * args.num_envs
    env = envs.make(args.env, args.num_envs, seed=0, **json.loads(args.env_kwargs))
    obs_dim = env.critic_obs_dim
    field, cobs_norm = fc.VelocityField(obs_dim, args.critic_hidden), fc.Normalizer(obs_dim)
    if args.resume:  # a trained field (e.g. runs/ant_flow/checkpoint.pt) for the bf16-vs-fp32 comparison
        ckpt = fc.load_checkpoint(args.resume)
        field.load_state_dict({k[len("field."):]: v for k, v in ckpt["critic"].items()})
        cobs_norm.load_state_dict(ckpt["cobs_norm"])
    env.reset()
    states = [env.critic_obs()]  # real states: the first steps of episodes under random actions
    while len(states) * args.num_envs < n_states:
        lo, hi = env.action_low, env.action_high
        env.step(lo + (hi - lo) * torch.rand(args.num_envs, env.act_dim))
        states.append(env.critic_obs())
    env.close()
    sizes = [obs_dim + 2, *args.critic_hidden, 1]
    flops_per_eval = 2 * sum(sizes[i + 1] * sizes[i] for i in range(1, len(sizes) - 1)) + 2 * 2 * sizes[1]
    flops = n_states * args.n_samples * args.ode_steps * flops_per_eval + 2 * n_states * obs_dim * sizes[1]
    obs = cobs_norm(torch.cat(states)[:n_states])
    eps = torch.randn(n_states, args.n_samples)
    res = {}
    for name, bf16 in (("fp32", False), ("bf16", True)):
        f = copy.deepcopy(field).to(torch.bfloat16) if bf16 else field
        with torch.inference_mode():
            fc.sample_returns(f, obs[:4096], eps[:4096], args.ode_steps)
            t0 = time.perf_counter()
            z = fc.sample_returns(f, obs, eps, args.ode_steps)
            el = time.perf_counter() - t0
        res[name] = z
        peak = peaks[torch.bfloat16 if bf16 else torch.float32]
        print(f"return sampling {name}: {n_states} states x {args.n_samples} samples x {args.ode_steps} steps "
              f"in {el:.2f}s = {flops / el / 1e9:.0f} GFLOP/s ({flops / el / 1e9 / peak:.0%} of {name} matmul peak)")
    v32, v16 = fc.truncated_mean(res["fp32"], args.trunc_m), fc.truncated_mean(res["bf16"], args.trunc_m)
    c32, c16 = fc.coefficient_of_variation(res["fp32"]), fc.coefficient_of_variation(res["bf16"])
    rel = ((c32 - c16).abs() / c32.abs().clamp_min(1e-3)).median()
    print(f"bf16 vs fp32 ({'trained field: ' + args.resume if args.resume else 'untrained field'}): "
          f"|dV_trunc| mean {(v32 - v16).abs().mean():.2e} max {(v32 - v16).abs().max():.2e} "
          f"(|V_trunc| mean {v32.abs().mean():.2f}), CoV median relative difference {rel:.2%}")

    # Interleaved rounds, so that a machine whose load changes affects both critics alike.
    it = {"mse": [], "flow": []}
    for _ in range(3):
        for critic in it:
            with tempfile.TemporaryDirectory() as tmp:
                a = replace(args, critic=critic, resume=None, init_from=None, run_dir=tmp, checkpoint_every=10**9,
                            total_timesteps=4 * args.num_envs * args.num_steps, eval_every=0, track=False)
                fc.train(a, quiet=True)
                times = iteration_times(tmp)
            it[critic] += times[1:]  # the first iteration pays one-off allocation costs
    times = {c: float(np.median(v)) for c, v in it.items()}
    for critic in it:
        print(f"{critic}: {times[critic]:.2f} s/iteration = {args.num_envs * args.num_steps / times[critic]:.0f} env steps/s")
    print(f"flow / mse iteration time: {times['flow'] / times['mse']:.2f}x")


def main():
    try:
        args = fc.parse_args(sys.argv[1:])
        if args.resume is not None and args.critic != "flow":
            raise ValueError(f"--resume compares a trained flow field in bf16 and fp32: {args.resume} is a "
                             f"--critic {args.critic} run")
        fc.check_args(replace(args, resume=None, init_from=None, run_dir=None))
    except ValueError as e:
        sys.exit(f"error: {e}")
    benchmark(args)


if __name__ == "__main__":
    main()
