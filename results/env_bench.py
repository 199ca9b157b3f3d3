"""Throughput of envs.py's batched tasks against bare mujoco.rollout (the C limit) and Gymnasium's SyncVectorEnv.

    python results/env_bench.py --env Ant --num-envs 1024
    python results/env_bench.py --env Go2Clutter --num-envs 512 --threads 2

Prints one markdown table: steps/s of each implementation, relative to the rollout limit and to
SyncVectorEnv, and steps per CPU-second. `--bench` (the flag of the old `python envs.py --bench`) is
accepted and changes nothing. Not a training benchmark: no policy, random actions.
"""
import argparse
import os
import signal
import sys
import time

import gymnasium as gym
import mujoco
import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import envs  # noqa: E402
from grid import OneLineParser  # noqa: E402  (one-line errors)


def rollout_state(env):
    """The batch's state rows (mjSTATE_INTEGRATION) as mujoco.rollout's full-physics state rows."""
    scratch, spec = mujoco.MjData(env.model), mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty((env.num_envs, mujoco.mj_stateSize(env.model, spec)))
    for i in range(env.num_envs):
        mujoco.mj_setState(env.model, scratch, env.batch.state[i], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_getState(env.model, scratch, state[i], spec)
    return state


def rollout_limit(env, threads):
    """Bare mujoco.rollout from the env's current states, same model and frame skip: physics only (no
    observation, reward, reset or mj_rnePostConstraint), the C limit the benchmark compares against.
    Returns step(ctrl [N, nu]) -> the full-physics states after one control step, and the thread pool."""
    from mujoco import rollout

    model, fs, n = env.model, env.frame_skip, env.num_envs
    state = rollout_state(env)
    pool, datas = rollout.Rollout(nthread=threads), [mujoco.MjData(model) for _ in range(threads)]
    out, sens = np.empty((n, fs, state.shape[1])), np.empty((n, fs, model.nsensordata))

    def step(ctrl):
        pool.rollout([model] * n, datas, state, np.repeat(ctrl[:, None], fs, axis=1), nstep=fs, state=out,
                     sensordata=sens, skip_checks=True, initial_warmstart=None, chunk_size=max(1, n // (threads * 10)))
        state[:] = out[:, -1]
        return state

    return step, pool


def bench(env_name, num_envs, steps, gym_envs, threads, rounds=5):
    """Steps/s of envs.py vs bare mujoco.rollout (the C limit) vs Gymnasium's SyncVectorEnv.

    Same model, envs, random actions and frame skip for envs.py and the rollout limit (which
    skips everything but physics: no observation, reward, reset or mj_rnePostConstraint). The three
    run in interleaved rounds, so load from other processes hits them alike; each figure is its total
    env steps over its total time. Also printed: steps per CPU-second, which load affects less.
    Returns one dict per implementation: envs, env_steps timed, steps_per_s, steps_per_cpu_s.
    """
    env = envs.make(env_name, num_envs, num_threads=threads)
    env.reset()
    lo, hi = env.action_low, env.action_high

    def run_envs(n):
        for _ in range(n):
            env.step(lo + (hi - lo) * torch.rand(num_envs, env.act_dim))
        return n * num_envs

    step_limit, pool = rollout_limit(env, threads)
    rng, (ctrl_lo, ctrl_hi) = np.random.default_rng(0), env.model.actuator_ctrlrange.T

    def run_rollout(n):
        for _ in range(n):
            step_limit(rng.uniform(ctrl_lo, ctrl_hi, (num_envs, env.model.nu)))
        return n * num_envs

    runs = [("envs.py", num_envs, run_envs, steps),
            (f"bare mujoco.rollout, {threads} threads (limit)", num_envs, run_rollout, steps)]
    genv = None
    if f"{env_name}-v5" in gym.registry:
        genv = gym.make_vec(f"{env_name}-v5", num_envs=gym_envs, vectorization_mode="sync")
        genv.reset(seed=0)

        def run_gym(n):
            for _ in range(n):
                genv.step(genv.action_space.sample())
            return n * gym_envs

        # about a quarter of the others' env steps, so that it takes a similar time
        runs.append(("gymnasium SyncVectorEnv", gym_envs, run_gym, max(rounds, steps * num_envs // (4 * gym_envs))))

    wall, cpu, done = [0.0] * len(runs), [0.0] * len(runs), [0] * len(runs)
    for _, _, fn, n in runs:
        fn(max(1, n // (2 * rounds)))  # warm-up
    for _ in range(rounds):
        for k, (_, _, fn, n) in enumerate(runs):
            t0, c0 = time.perf_counter(), time.process_time()
            done[k] += fn(n // rounds)
            wall[k] += time.perf_counter() - t0
            cpu[k] += time.process_time() - c0
    env.close(), pool.close()
    if genv is not None:
        genv.close()
    rows = [{"implementation": label, "envs": n_envs, "env_steps": done[k], "steps_per_s": done[k] / wall[k],
             "steps_per_cpu_s": done[k] / max(cpu[k], 1e-9)} for k, (label, n_envs, _, _) in enumerate(runs)]

    print(f"\n{env_name}: {num_envs} envs, frame_skip {env.frame_skip}, {threads} threads, {rounds} interleaved "
          f"rounds, load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs\n")
    print("| implementation | envs | steps/s | vs rollout limit | vs SyncVectorEnv | steps per CPU-second |")
    print("|---|---:|---:|---:|---:|---:|")
    sps = [r["steps_per_s"] for r in rows]
    for r in rows:
        vs_sync = f"{r['steps_per_s'] / sps[2]:.2f}x" if len(rows) > 2 else "-"
        print(f"| {r['implementation']} | {r['envs']} | {r['steps_per_s']:,.0f} | {r['steps_per_s'] / sps[1]:.2f}x "
              f"| {vs_sync} | {r['steps_per_cpu_s']:,.0f} |")
    return rows


def positive_int(text):
    if int(text) < 1:  # int() raising ValueError gives argparse's "invalid positive_int value"
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return int(text)


def main():
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # piped into `head`: end quietly, as Unix tools do
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bench", action="store_true", help=argparse.SUPPRESS)  # the old envs.py flag: a no-op
    p.add_argument("--env", default="Ant", choices=list(envs.TASKS), help="built-in task name")
    p.add_argument("--num-envs", type=positive_int, default=1024)
    p.add_argument("--steps", type=positive_int, default=50, help="batched steps timed per implementation")
    p.add_argument("--gym-envs", type=positive_int, default=16, help="envs in Gymnasium's SyncVectorEnv")
    p.add_argument("--threads", type=positive_int, default=os.cpu_count() or 1,
                   help="threads for MuJoCo's batch and the rollout limit")
    p.add_argument("--rounds", type=positive_int, default=5, help="interleaved timing rounds; each times steps/rounds")
    args = p.parse_args()
    if args.steps < args.rounds:
        p.error(f"--steps {args.steps} is less than --rounds {args.rounds} (each round times steps / rounds)")
    try:  # envs.py's checks before any work: a batch larger than memory is refused by its estimate, in one line
        envs.check_make(args.env, args.num_envs, num_threads=args.threads)
        if f"{args.env}-v5" in gym.registry:  # Gymnasium's SyncVectorEnv of --gym-envs
            envs.check_make(f"{args.env}-v5", args.gym_envs)
    except ValueError as e:
        p.error(str(e))
    bench(args.env, args.num_envs, args.steps, args.gym_envs, args.threads, args.rounds)


if __name__ == "__main__":
    main()
