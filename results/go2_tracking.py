"""Command tracking of an exported Go2 policy in its training env, beside go2_deploy.py's held-out models.

    python results/go2_tracking.py --policy assets/go2/policy.pt --cmd 0 0.4 0

--envs robots of a Go2 task (--task), with the randomisation table, the pushes and the observation noise
on (as in training), hold one constant command; the deterministic policy (the exported actor mean) runs --steps
control steps. Printed as one JSON line: the mean body-frame velocity (vx, vy, yaw rate) over all
envs after the first 2 s, the falls (episodes ended by termination) and the robots that fell at least
once, vy and those robots for the envs below and above the median of --split (a GO2_RANDOMIZATION
quantity, as drawn for the first episode), the task's reward per step with its terms, and the feet's
mean swing peak at touchdown (m above the terrain under the foot, sampled at the control rate) with the
touchdowns per second and robot. A gap that is already here
is a gap of training, not of transfer to another model.

--shown-cmd shows the policy another command than the one the reward scores, e.g. 0 0 0 to see what
standing still earns under --cmd:

    python results/go2_tracking.py --cmd 0.5 0 0 --shown-cmd 0 0 0

--objective measures what PPO maximises instead: commands drawn and resampled every 5 s as in training, falls
ending episodes (no time limit, as training bootstraps it), and the mean discounted return sum_k gamma^k r_(t+k)
(gamma 0.99, stopped at a fall) from every state visited after the first 2 s, over a lookahead of 500 steps
(gamma^500 < 0.007), with its standard error over the robots. With --action-noise at a run's exploration std it
is the stochastic policy's objective, so two snapshots of one run show whether its updates raised it. It also
gives flowcritic.py --mirror-coef's loss, mean (pi(M s) - M pi(s))^2 of the deterministic policy, on every
10th of those states:

    python results/go2_tracking.py --objective --task Go2Clutter --envs 128 --steps 800 --env-kwargs '{...}'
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
from grid import OneLineParser  # noqa: E402  (one-line errors)


LOOKAHEAD, GAMMA = 500, 0.99


def objective(a, env, policy):
    """--objective: the mean discounted return over the states visited after the first 2 s (see the docstring)."""
    gen = torch.Generator().manual_seed(a.seed)
    obs, rewards, falls, terms, states = env.reset(), [], [], [], []
    with torch.no_grad():
        for t in range(a.steps):
            action = policy(obs)
            if t >= 100 and t % 10 == 0:
                states.append(obs.clone())
            obs, r, terminated, _, info = env.step(action + a.action_noise * torch.randn(action.shape, generator=gen))
            rewards.append(r.numpy().astype(np.float64))
            falls.append(terminated.numpy())
            if t >= 100:
                terms.append(info["reward_terms"])
        # flowcritic.py --mirror-coef's loss on these states: mean (pi(M s) - M pi(s))^2, pi the policy's mean
        index, sign, a_index, a_sign = (torch.as_tensor(m) for m in env.mirror_maps())
        s = torch.cat(states)
        mu = policy(s)
        mirror_loss = (policy(s[:, index] * sign.to(s.dtype)) - mu[:, a_index] * a_sign.to(s.dtype)).pow(2).mean()
    ret, returns = np.zeros(a.envs), []
    for r, fell in zip(reversed(rewards), reversed(falls)):  # G_t = r_t + gamma G_(t+1), 0 after a fall
        ret = r + GAMMA * ret * ~fell
        returns.append(ret)
    per_robot = np.mean(returns[::-1][100 : a.steps - LOOKAHEAD], 0)
    # returns from the last LOOKAHEAD steps are cut short; they are left out: gamma^500 of a return is < 0.7 % of it
    print(json.dumps({"task": a.task, "objective": True, "action_noise": a.action_noise, "gamma": GAMMA,
                      "envs": a.envs, "steps": a.steps,
                      "return": round(float(per_robot.mean()), 4),
                      "return_se": round(float(per_robot.std(ddof=1) / np.sqrt(a.envs)), 4),
                      "reward_per_step": round(float(np.mean(rewards[100:])), 5),
                      "falls_per_1000_steps": round(1000 * float(np.mean(falls)), 3),
                      "mirror_loss": round(float(mirror_loss), 4), "mean_abs_action": round(float(mu.abs().mean()), 4),
                      "reward_terms": {k: round(float(np.mean([d[k] for d in terms])), 5)
                                       for k in terms[0] if any(d[k] for d in terms)}}))


def main():
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default=os.path.join(ROOT, "assets/go2/policy.pt"), help="exported Go2 policy")
    p.add_argument("--cmd", type=float, nargs=3, metavar=("VX", "VY", "WZ"),
                   help="the constant command the robots get, m/s, m/s, rad/s (default: 0 0.4 0)")
    p.add_argument("--shown-cmd", type=float, nargs=3, metavar=("VX", "VY", "WZ"),
                   help="the command in the policy's observation (default: --cmd)")
    p.add_argument("--task", default="Go2", choices=("Go2", "Go2Clutter"))
    p.add_argument("--action-noise", type=float, default=0.0,
                   help="std of Gaussian noise added to every action, as the stochastic policy of training samples it")
    p.add_argument("--env-kwargs", default="{}", help="task options as JSON, as flowcritic.py takes them "
                   "(e.g. reward settings: the velocities do not depend on them, the reward does)")
    p.add_argument("--envs", type=int, default=64, help="robots (default: 64)")
    p.add_argument("--steps", type=int, default=400, help="control steps, 50 per second (default: 400)")
    p.add_argument("--split", default="joint_damping", help="a GO2_RANDOMIZATION quantity (default: joint_damping)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--objective", action="store_true",
                   help="commands drawn as in training; print the mean discounted return (see above)")
    a = p.parse_args()
    if a.objective and (a.cmd is not None or a.shown_cmd is not None):
        sys.exit("error: --objective draws the commands as training does; it takes no --cmd or --shown-cmd")
    a.cmd = (0.0, 0.4, 0.0) if a.cmd is None and not a.objective else a.cmd
    if a.envs < 2 or a.steps <= 100 + LOOKAHEAD * a.objective:
        sys.exit(f"error: --envs must be >= 2 and --steps > {100 + LOOKAHEAD * a.objective} (the first 2 s are not "
                 "counted" + (f", nor the last {LOOKAHEAD}, the returns' lookahead)" if a.objective else ")"))
    if not 0 <= a.seed < 2**31:
        sys.exit(f"error: --seed must be in [0, 2^31), got {a.seed}")
    if not 0 <= a.action_noise <= 10:
        sys.exit(f"error: --action-noise must be a std in [0, 10] (actions are ~1), got {a.action_noise}")
    for name in ("cmd", "shown_cmd"):
        if getattr(a, name) is not None and not all(abs(c) <= 10 for c in getattr(a, name)):
            sys.exit(f"error: --{name.replace('_', '-')} needs three numbers within +-10, got {getattr(a, name)}")
    if a.split not in envs.GO2_RANDOMIZATION:
        sys.exit(f"error: --split {a.split!r} is not one of {', '.join(envs.GO2_RANDOMIZATION)}")
    try:
        kwargs = json.loads(a.env_kwargs)
        assert isinstance(kwargs, dict)
    except (ValueError, AssertionError):
        sys.exit(f"error: --env-kwargs must be a JSON object, got {a.env_kwargs!r}")
    fixed = {"history": "the policy's obs_history", "max_episode_steps": "no time limit",
             **({} if a.objective else {"command_resample_steps": "a constant --cmd"})}
    if set(kwargs) & set(fixed):
        sys.exit("error: --env-kwargs: " + ", ".join(f"{k} is set here ({fixed[k]})" for k in kwargs if k in fixed))
    extra = {"metadata.json": ""}
    try:
        policy = torch.jit.load(a.policy, map_location="cpu", _extra_files=extra)
        meta = json.loads(extra["metadata.json"])
    except (OSError, RuntimeError, ValueError) as e:
        sys.exit(f"error: --policy {a.policy}: not an exported policy ({str(e).splitlines()[0]})")
    if meta.get("robot") != "go2":
        sys.exit(f"error: --policy {a.policy} is a policy for {meta.get('env')}, not a Go2")
    torch.set_num_threads(1)
    try:
        own = {"history": meta.get("obs_history", 1), "gait_frequency": meta.get("gait_frequency", 0.0)}
        held = {"max_episode_steps": 10**9, **({} if a.objective else {"command_resample_steps": 10**9})}
        env = envs.make(a.task, num_envs=a.envs, seed=a.seed, **{**kwargs, **own, **held})
    except (TypeError, ValueError) as e:
        sys.exit(f"error: --env-kwargs: {e}")
    if a.objective:
        return objective(a, env, policy)
    shown = a.cmd if a.shown_cmd is None else a.shown_cmd
    gen = torch.Generator().manual_seed(a.seed)
    names = list(env.obs_scales)  # the frame's layout: each term's columns in this order
    start = sum(len(env.obs_scales[k]) for k in names[:names.index("command")])
    cmd_cols = [f * env.frame_dim + start + i for f in range(env.history) for i in range(3)]
    shown_obs = torch.as_tensor(np.tile(np.multiply(shown, env.obs_scales["command"]), env.history))
    obs, vel, falls, reward, terms = env.reset(), [], 0, [], []
    peak, peaks = np.zeros((a.envs, 4)), []  # each foot's highest point since its last contact
    split_by, fell = env.params[a.split].copy(), np.zeros(a.envs, bool)  # the first episode's draw; a fall redraws it
    with torch.no_grad():
        for t in range(a.steps):
            env.commands[:] = a.cmd  # the command the reward scores from this step on
            obs[:, cmd_cols] = shown_obs.to(obs.dtype)  # every frame shows it
            action = policy(obs)
            obs, r, terminated, _, info = env.step(action + a.action_noise * torch.randn(action.shape, generator=gen))
            falls += int(terminated.sum())
            fell |= terminated.numpy()
            peak[terminated.numpy()] = 0.0  # a new episode: no swing carried over from the last
            peak = np.maximum(peak, env.foot_height)
            if t >= 100:
                vel.append(np.concatenate([env.base_lin_vel[:, :2], env.base_ang_vel[:, 2:]], 1))
                reward.append(float(r.mean()))
                terms.append(info["reward_terms"])
                peaks.append(peak[env.first_contact])
            peak *= ~env.foot_contacts
    vel, peaks = np.mean(vel, 0), np.concatenate(peaks)
    terms = {k: round(float(np.mean([d[k] for d in terms])), 5) for k in terms[0]}
    low = split_by < np.median(split_by)
    split_vy = lambda rows: round(float(vel[rows, 1].mean()), 3) if rows.any() and not rows.all() else None  # None: no spread
    print(json.dumps({"task": a.task, "cmd": list(a.cmd), "shown_cmd": list(shown), "action_noise": a.action_noise,
                      "vel": vel.mean(0).round(3).tolist(), "falls": falls, "envs": a.envs,
                      "robots_fell": int(fell.sum()), "split": a.split, f"vy_low_{a.split}": split_vy(low),
                      f"vy_high_{a.split}": split_vy(~low), f"fell_low_{a.split}": int(fell[low].sum()),
                      f"fell_high_{a.split}": int(fell[~low].sum()),
                      "reward_per_step": round(float(np.mean(reward)), 5),
                      "reward_terms": {k: v for k, v in terms.items() if v},
                      "swing_peak_m": round(float(peaks.mean()), 4) if len(peaks) else None,
                      "touchdowns_per_s": round(len(peaks) / a.envs / ((a.steps - 100) * env.dt), 2)}))


if __name__ == "__main__":
    main()
