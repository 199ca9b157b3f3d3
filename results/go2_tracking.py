"""Command tracking of an exported Go2 policy in its training env, beside go2_deploy.py's held-out models.

    python results/go2_tracking.py --policy assets/go2/policy.pt --cmd 0 0.4 0

--envs robots of the flat Go2 task, with the randomisation table, the pushes and the observation noise
on (as in training), hold one constant command; the deterministic policy (the exported actor mean) runs --steps
control steps. Printed as one JSON line: the mean body-frame velocity (vx, vy, yaw rate) over all
envs after the first 2 s, the falls (episodes ended by termination), and vy for the envs below and
above the median of --split (a GO2_RANDOMIZATION quantity). A gap that is already here is a gap of
training, not of transfer to another model.
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import envs  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default=os.path.join(ROOT, "assets/go2/policy.pt"), help="exported Go2 policy")
    p.add_argument("--cmd", type=float, nargs=3, default=(0.0, 0.4, 0.0), metavar=("VX", "VY", "WZ"))
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=400, help="control steps (50 per second)")
    p.add_argument("--split", default="joint_damping", help="a GO2_RANDOMIZATION quantity")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    if a.envs < 2 or a.steps <= 100:
        sys.exit("error: --envs must be >= 2 and --steps > 100 (the first 2 s are not counted)")
    if a.split not in envs.GO2_RANDOMIZATION:
        sys.exit(f"error: --split {a.split!r} is not one of {', '.join(envs.GO2_RANDOMIZATION)}")
    extra = {"metadata.json": ""}
    try:
        policy = torch.jit.load(a.policy, map_location="cpu", _extra_files=extra)
        meta = json.loads(extra["metadata.json"])
    except (OSError, RuntimeError, ValueError) as e:
        sys.exit(f"error: --policy {a.policy}: not an exported policy ({str(e).splitlines()[0]})")
    if meta.get("robot") != "go2":
        sys.exit(f"error: --policy {a.policy} is a policy for {meta.get('env')}, not a Go2")
    torch.set_num_threads(1)
    env = envs.make("Go2", num_envs=a.envs, seed=a.seed, history=meta.get("obs_history", 1),
                    command_resample_steps=10**9, max_episode_steps=10**9)
    obs, vel, falls = env.reset(), [], 0
    with torch.no_grad():
        for t in range(a.steps):
            env.commands[:] = a.cmd  # the command the policy sees from this step on
            obs, _, terminated, _, _ = env.step(policy(obs))
            falls += int(terminated.sum())
            if t >= 100:
                vel.append(np.concatenate([env.base_lin_vel[:, :2], env.base_ang_vel[:, 2:]], 1))
    vel = np.mean(vel, 0)
    low = env.params[a.split] < np.median(env.params[a.split])
    print(json.dumps({"cmd": list(a.cmd), "vel": vel.mean(0).round(3).tolist(), "falls": falls, "envs": a.envs,
                      "split": a.split, f"vy_low_{a.split}": round(float(vel[low, 1].mean()), 3),
                      f"vy_high_{a.split}": round(float(vel[~low, 1].mean()), 3)}))


if __name__ == "__main__":
    main()
