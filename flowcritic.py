"""FlowCritic: PPO whose critic is a flow-matching model of the return distribution.

Zhong et al., "FlowCritic: Bridging Value Estimation with Flow Matching in Reinforcement Learning".
One file, read top to bottom against the paper's Algorithm 1: Args, the networks, the equations as small
functions (velocity field, Euler sampling, distributional TD target, clipped flow-matching loss, truncated
estimator, CoV weights, weighted PPO loss), the critics (FlowCritic and the baselines PPO, AVC, CVE, QD),
then train(), one flat loop in Algorithm 1's order. Run management (folder, checkpoints, resume, signals,
evaluation, logging) is the Runner in the marked section at the bottom, the command line last.

    python flowcritic.py --env HalfCheetah             # FlowCritic, cpu preset: 1M steps, ~11 min on 2 cores
    python flowcritic.py --env Ant --preset paper      # the paper's Table I (30M steps: hours on a CPU)
    python flowcritic.py --env Hopper --critic mse     # PPO baseline (also avc, cve, qd)
    python flowcritic.py --resume runs/RUN/checkpoint.pt   # continue a stopped run in its folder

    torchrun --nproc_per_node 2 flowcritic.py --env HalfCheetah   # data-parallel: 2 processes (DataParallel)

Not included: the paper's Isaac Gym tasks (the MuJoCo tasks live in envs.py); the benchmark is results/bench.py.
"""
import copy
import difflib
import fcntl
import io
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import types
import warnings
from dataclasses import asdict, dataclass, replace
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import envs


@dataclass
class Args:
    # ---- the experiment and the algorithm (Algorithm 1, Table I)
    env: str = "Ant"
    """task name from envs.py (e.g. Ant, Humanoid, Go2) or any Gymnasium id"""
    critic: str = "flow"
    """value model: flow (FlowCritic), mse (PPO), avc (mean of 5), cve (min of 5), qd (51 quantiles)"""
    preset: Literal["cpu", "paper"] = "cpu"
    """cpu: sized for a 2-core CPU, 1M steps (see PRESETS); paper: Table I as published. Explicit flags override it"""
    seed: int = 1
    """seed of the experiment (torch, numpy and the environments)"""
    total_timesteps: int = 30_000_000
    """total environment steps of the run (Table I: 30M)"""
    num_envs: int = 1024
    """N_e: number of parallel environments (Table I: 1024)"""
    num_steps: int = 16
    """T: rollout length per environment and iteration (Table I: 16)"""
    update_epochs: int = 4
    """K: epochs over the iteration's data (Table I: 4)"""
    num_minibatches: int = 2
    """minibatches per epoch (Table I: 2 minibatches of 8192)"""
    learning_rate: float = 5e-4
    """Adam learning rate of both the actor and the critic optimiser (Table I: 5e-4)"""
    anneal_lr: bool = False
    """anneal both learning rates linearly to 0 over the run (CleanRL; not in Table I); a resume that changes
    --total-timesteps re-bases the line at the rate it had reached, so the rate never jumps"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda, also the lambda of the distributional return target (Eq. 15)"""
    clip_coef: float = 0.2
    """PPO ratio clip epsilon"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    ent_coef: float = 0.0
    """entropy bonus coefficient (not in Table I; CleanRL's continuous default)"""
    max_grad_norm: float = 1.0
    """gradient-norm clip, applied to actor and critic separately"""
    actor_hidden: tuple[int, ...] = (256, 256)
    """actor MLP widths (Tanh)"""
    critic_hidden: tuple[int, ...] = (512, 512, 512, 512)
    """critic MLP widths (ReLU); for flow this is the velocity field f(o, t, s)"""
    init_std: float = 1.0
    """initial exploration std of the actor (rsl_rl's init_noise_std), also with --init-from"""
    n_samples: int = 10
    """n: return samples per state for the value estimate and CoV (Eq. 21, 25)"""
    trunc_m: int = 1
    """m: largest samples dropped by the truncated estimator (Eq. 22); 0 disables truncation"""
    vclip: bool = True
    """clip the velocity update against the iteration's old field (Eq. 20); off = plain CFM loss"""
    vclip_delta: float = 0.2
    """delta: velocity clipping threshold (Eq. 19)"""
    cov_alpha: float = 0.1
    """alpha: CoV temperature of w = exp(-alpha * CoV) (Eq. 26); 0 disables the weighting"""
    ode_steps: int = 5
    """steps of the sampling ODE (Eq. 12), Euler's (Eq. 13) unless --ode-solver says otherwise"""
    target: Literal["paper", "mixture"] = "paper"
    """distributional return target: paper, Eq. 15 (an average over independent bootstrap samples, too narrow);
    mixture, one n-step return, n drawn with probability (1-lambda) lambda^(n-1) (mixture_target; not in the paper)"""
    flow_scale: bool = False
    """standardised flow: the field models (z - loc) / scale, loc and scale running statistics of the targets and of
    their spread about the value, saved with the critic; vclip's delta stays in return units (not in the paper)"""
    ode_solver: Literal["euler", "heun"] = "euler"
    """sampling ODE integrator: euler (Eq. 13); heun, 2 field evaluations per step (not in the paper)"""
    n_critics: int = 5
    """ensemble size for avc / cve"""
    n_quantiles: int = 51
    """quantiles for qd"""
    huber_kappa: float = 1.0
    """quantile Huber loss kappa for qd"""
    norm_obs: bool = True
    """running mean/std observation normalisation (saved with the model, baked into the export)"""
    scale_rewards: bool = True
    """divide rewards by a running std of the discounted return (no mean shift, see RewardScaler)"""
    bf16: Literal["auto", "on", "off"] = "auto"
    """bf16 for the return-sampling pass; auto: on where a quick check at start-up finds it faster than fp32"""
    env_kwargs: str = "{}"
    """JSON dict of extra keyword arguments for envs.make (e.g. '{"randomize": false}')"""
    mirror_coef: float = 0.0
    """weight of a left-right mirror loss on the actor mean, mean (mu(M s) - M mu(s))^2 with the target M mu(s)
    held fixed (Yu et al. 2018; rsl_rl's symmetry mirror_loss_coeff), for tasks with a mirror (the Go2 tasks);
    not in the paper: 0, off"""
    mirror_augment: bool = False
    """rsl_rl's symmetry data augmentation: every minibatch's samples also enter the PPO loss mirrored (M s, M a,
    the same advantage, weight and old log-probability); the critic trains on the collected states only (rsl_rl
    fits its value at the mirrored states too; here the flow loss of Eq. 18-19 stays as Algorithm 1 has it). Not in
    the paper; for tasks with a mirror"""
    # ---- running it: where, how often, from what (a resumed run may change these, see RUNTIME_FIELDS)
    exp_name: str = "flowcritic"
    """name of this experiment, part of the run name"""
    cuda: bool = False
    """use CUDA when available"""
    threads: int = 0
    """torch CPU threads (0: all cores)"""
    checkpoint_every: int = 50
    """write a checkpoint every this many iterations (and at the end, and when stopped by a signal)"""
    keep_every: int = 0
    """also keep every this many iterations' checkpoint and policy as checkpoint_<iteration>.pt and policy_<iteration>.pt
    (rsl_rl's model_<iteration>.pt: a later fine-tune needs the critic of the snapshot it starts from); 0: the latest only"""
    eval_every: int = 200_000
    """evaluate the deterministic policy every this many env steps (the paper: 200k; 0: never)"""
    eval_episodes: int = 10
    """episodes per evaluation, one per evaluation env, run in parallel"""
    init_from: Optional[str] = None
    """start a new run from a trained actor: a checkpoint.pt (its actor, critic, normalisers, reward scale) or an exported
    policy.pt (actor mean and observation normaliser); optimisers and step count start fresh. Where this run's
    policy observation holds more history frames than the source's, the new frames' weights start at zero"""
    critic_warmup: int = 0
    """iterations at the start of a run in which only the critic learns (the actor and its observation normaliser stay
    as they are): a fresh critic under a trained policy (--init-from a policy.pt, or a critic of another shape) first
    learns that policy's values"""
    resume: Optional[str] = None
    """checkpoint to continue from, in its own folder; run-time flags (--total-timesteps, --threads, --run-dir, ...) may change"""
    run_dir: Optional[str] = None
    """output folder, must not hold a run (default: runs/{env}__{exp_name}__{critic}__{seed}__{time})"""
    track: bool = False
    """log to Weights & Biases (needs `pip install wandb`)"""
    wandb_project: str = "flowcritic"
    """wandb project name"""


CRITICS = ("flow", "mse", "avc", "cve", "qd")

# Table I is sized for 1024 GPU envs and 30M steps: on a 2-core CPU it runs ~1.5k steps/s and its 16k-step
# batches give 1,464 gradient steps in 3M env steps. The cpu preset is CleanRL's ppo_continuous_action
# budget (2048-step batches, 10 epochs x 32 minibatches, lr 3e-4 annealed, 64x64 actor), stepped as 8
# batched envs x 256 steps instead of 1 env x 2048, for 1M steps; every FlowCritic setting (n, m,
# delta, alpha, ODE steps) stays at Table I. One thread: these small matmuls gain nothing from a second
# one, and two threads per process run ~7x slower when other processes share the cores. README: "Two presets".
PRESETS = {
    "paper": {},
    "cpu": dict(total_timesteps=1_000_000, num_envs=8, num_steps=256, update_epochs=10, num_minibatches=32,
                learning_rate=3e-4, anneal_lr=True, max_grad_norm=0.5, actor_hidden=(64, 64),
                critic_hidden=(256, 256), eval_every=50_000, threads=1),
}
# Settings of older checkpoints that no longer exist and changed nothing a resume computes: dropped on resume.
RETIRED_FIELDS = {"bench"}
# What a resumed run may change: where and how it runs, not what it computes.
RUNTIME_FIELDS = {"total_timesteps", "threads", "cuda", "checkpoint_every", "keep_every", "eval_every", "eval_episodes",
                  "resume", "run_dir", "track", "wandb_project", "exp_name"}


# ----------------------------------------------------------------------------- networks

def mlp(sizes, activation, out_std=1.0):
    layers = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, out_std if last else math.sqrt(2))
        nn.init.zeros_(lin.bias)
        layers += [lin] if last else [lin, activation()]
    return nn.Sequential(*layers)


class Normalizer(nn.Module):
    """Running mean/std of observations; a module so it is saved with the model and exported."""

    def __init__(self, dim, clip=10.0):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.tensor(1e-4))
        self.clip = clip

    @torch.no_grad()
    def update(self, x):
        x = x.reshape(-1, x.shape[-1]).double()
        b_mean, b_var, b_count = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, tot = b_mean - self.mean, self.count + b_count
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / tot
        self.mean += (delta * b_count / tot).float()
        self.var.copy_((m2 / tot).float())
        self.count.copy_(tot)

    def forward(self, x):
        return torch.clamp((x - self.mean) / torch.sqrt(self.var + 1e-8), -self.clip, self.clip)


class Actor(nn.Module):
    """Gaussian policy: Tanh MLP mean, state-independent log-std."""

    def __init__(self, obs_dim, act_dim, hidden, init_std=1.0):
        super().__init__()
        self.mean = mlp([obs_dim, *hidden, act_dim], nn.Tanh, out_std=0.01)
        self.logstd = nn.Parameter(torch.full((act_dim,), math.log(init_std)))

    def dist(self, obs):
        mean = self.mean(obs)
        # validate_args=False: a diverged (NaN) mean is reported by train() in one line, not a tensor dump
        return torch.distributions.Normal(mean, self.logstd.exp().expand_as(mean), validate_args=False)


# oneDNN has bf16 kernels only on CPUs with avx512_bf16, AMX or avx512 (its bf16 inner product is refused on an
# AVX2-only CPU, e.g. some AMD EPYC VMs); elsewhere bf16 runs through torch's own (slower) kernels.
ONEDNN_BF16 = torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def linear_relu(x, lin):
    """relu(lin(x)). In bf16 on the CPU this is oneDNN's fused linear+ReLU, which saves a pass over
    the activations: the return sampling runs ~1.4x faster on this machine (see README, benchmark)."""
    if x.dtype == torch.bfloat16 and x.device.type == "cpu" and ONEDNN_BF16 and not torch.is_grad_enabled():
        return torch.ops.mkldnn._linear_pointwise(x, lin.weight, lin.bias, "relu", [], "")
    return torch.relu(lin(x))


class VelocityField(nn.Module):
    """f_theta(o, t, s): velocity of the return sample o at flow time t, conditioned on the state s.

    The input is the concatenation [s, o, t] with raw scalar t (the paper does not specify a time
    embedding; the 5-step Euler sampler only queries t in {0, .2, .4, .6, .8}). The first layer is
    linear, so its state part W_s s + b is computed once per state (`embed`) and shared by all n
    samples and all ODE steps (`velocity`); `forward` is the plain concatenated MLP.
    """

    def __init__(self, obs_dim, hidden):
        super().__init__()
        self.obs_dim = obs_dim
        self.net = mlp([obs_dim + 2, *hidden, 1], nn.ReLU)

    def embed(self, obs):
        first = self.net[0]
        return F.linear(obs, first.weight[:, : self.obs_dim], first.bias)

    def velocity(self, h, o, t):
        w = self.net[0].weight
        x = torch.relu(h + o * w[:, self.obs_dim] + t * w[:, self.obs_dim + 1])
        *hidden, out = (m for m in self.net if isinstance(m, nn.Linear))
        for lin in hidden[1:]:
            x = linear_relu(x, lin)
        return out(x).squeeze(-1)

    def forward(self, obs, o, t):
        return self.net(torch.cat([obs, o[:, None], t[:, None]], -1)).squeeze(-1)


# ----------------------------------------------------------------------------- the paper's equations

def sample_returns(field, obs, eps, ode_steps=5, chunk=256, solver="euler"):
    """z = F_theta(s, eps): integrate do/dt = f(o, t, s) from o^0 = eps to t = 1 (Eq. 11-13).

    Euler with fixed step 1/ode_steps (Eq. 13), or Heun's method (solver="heun", not in the paper: the mean of
    the slopes at both ends of each step, 2 evaluations; 5 steps resolve N(0, 1) -> N(mu, 1) to a std ratio
    of 0.995, Euler 0.77, see results/distribution.md). obs [B, d], eps [B, n] -> z [B, n]; all n samples of
    all states go through the network together, `chunk` states at a time so that the activations
    stay in cache. The network runs in the field's dtype (a bf16 copy on --bf16); the ODE state o is
    accumulated in fp32.
    """
    dtype = field.net[0].weight.dtype
    out = []
    dt = 1.0 / ode_steps
    for i in range(0, obs.shape[0], chunk):
        h = field.embed(obs[i : i + chunk].to(dtype))
        B, n = eps[i : i + chunk].shape
        h = h[:, None, :].expand(B, n, h.shape[-1]).reshape(B * n, -1)
        o = eps[i : i + chunk].reshape(B * n, 1).float()
        for k in range(ode_steps):
            v = field.velocity(h, o.to(dtype), k * dt)[:, None].float()
            if solver == "heun":
                v = 0.5 * (v + field.velocity(h, (o + dt * v).to(dtype), (k + 1) * dt)[:, None].float())
            o = o + dt * v
        out.append(o.view(B, n))
    return torch.cat(out)


def truncated_mean(z, m):
    """V_trunc(s) = mean of the n - m smallest of the n return samples (Eq. 22); m = 0 is Eq. 21."""
    n = z.shape[-1]
    return z.sort(dim=-1).values[..., : n - m].mean(-1)


def coefficient_of_variation(z):
    """kappa = sigma / (|mu| + 1e-8) over the n samples, population std (Eq. 25).

    CoV is not shift-invariant, so returns are never centred: rewards are only divided by a scale.
    """
    return z.std(dim=-1, unbiased=False) / (z.mean(-1).abs() + 1e-8)


def cov_weights(kappa, alpha, dp=None):
    """w = exp(-alpha kappa), normalised over the whole batch to sum to N_e * T (Eq. 26); under torchrun the
    batch is every rank's (dp merges the count and the sum)."""
    w = torch.exp(-alpha * kappa)
    if dp is None or dp.world == 1:
        return w * (w.numel() / w.sum())
    n, total = dp.sum(torch.stack([torch.tensor(float(w.numel()), dtype=torch.float64, device=w.device), w.sum().double()]))
    return w * (n / total).float()


WEIGHT_STATS = ("p5", "p50", "p95", "min", "max", "off_5pct", "cov_p50", "cov_p95")


def weight_spread(weights, kappa):
    """How much the batch's weights weight: their 5th/50th/95th percentiles, min, max, the share more than 5 %
    from 1, and the CoV's median and 95th percentile (NaN for critics without a CoV). At alpha 0.1 and a CoV
    of 0.01 every w sits within 0.1 % of 1: these say whether Eq. 26 acts at all."""
    q = torch.quantile(weights.float(), torch.tensor([0.05, 0.5, 0.95], device=weights.device))
    c = torch.quantile(kappa.float(), torch.tensor([0.5, 0.95], device=kappa.device)) if kappa is not None else None
    values = [*q.tolist(), weights.min().item(), weights.max().item(), ((weights - 1).abs() > 0.05).float().mean().item(),
              *(c.tolist() if c is not None else [float("nan")] * 2)]
    return dict(zip(WEIGHT_STATS, values))


def gae(rewards, values, next_values, terminated, dones, gamma, lam):
    """Generalised advantage sum_l (gamma lam)^l delta_{t+l} over the rollout (Eq. 24).

    rewards, terminated, dones: [T, N]; values, next_values: [T, N] or [T, N, k] (k sample columns).
    next_values[t] is V(s_{t+1}), or V(true final obs) where the episode was truncated at t: a time
    limit bootstraps, a termination does not (1 - terminated), and no sum crosses an episode end
    (1 - dones). With one return sample per state in place of V, delta_t is the distributional TD
    sample zeta_t (Eq. 14) and advantage + values is the distributional return target z_hat (Eq. 15).
    """
    extra = (None,) * (values.dim() - 2)
    not_term = (1.0 - terminated.float())[(..., *extra)]
    not_done = (1.0 - dones.float())[(..., *extra)]
    delta = rewards[(..., *extra)] + gamma * not_term * next_values - values
    adv = torch.zeros_like(values)
    last = torch.zeros_like(values[0])
    for t in reversed(range(values.shape[0])):
        last = delta[t] + gamma * lam * not_done[t] * last
        adv[t] = last
    return adv


def mixture_target(rewards, next_boots, terminated, dones, gamma, lam):
    """Mixture distributional return target (not in the paper): one n-step return sum_{k<n} gamma^k r_{t+k}
    + gamma^n Z(s_{t+n}) with ONE bootstrap sample, the horizon n drawn with probability (1 - lam) lam^(n-1);
    an episode end or the rollout's end takes the remaining mass, as GAE truncates.

    Eq. 15 averages the n-step targets over independent bootstrap samples, whose fixed point is ~0.42 of the
    return's std at gamma 0.99, lam 0.95; a mixture of n-step targets has the return distribution itself as
    its fixed point (Tang et al. 2022, arXiv 2207.07570, on path dependence in multi-step distributional RL).
    Backwards as gae(): z_t = r_t + gamma (1 - term_t) [Z(s_{t+1}) if the horizon stops at t else z_{t+1}].
    rewards, terminated, dones: [T, N]; next_boots: [T, N, k], k independent columns (next_values of gae()).
    """
    extra = (None,) * (next_boots.dim() - 2)
    not_term = (1.0 - terminated.float())[(..., *extra)]
    stop = (torch.rand(next_boots.shape, device=next_boots.device) >= lam) | dones[(..., *extra)]
    stop[-1] = True
    z = torch.zeros_like(next_boots)
    nxt = next_boots[-1]
    for t in reversed(range(next_boots.shape[0])):
        nxt = rewards[(t, ..., *extra)] + gamma * not_term[t] * torch.where(stop[t], next_boots[t], nxt)
        z[t] = nxt
    return z


def split_bootstrap(x, T, N, trunc_idx):
    """Per-state outputs of the one batched pass -> x(s_t) [T, N, ...] and x(s_{t+1}) [T, N, ...].

    x holds s_0..s_{T-1} (row t*N + env), then s_T, then the true final states of the episodes
    truncated at the flat indices trunc_idx; those replace the buffer's s_{t+1}, which there is
    already the first state of the next episode (time-limit bootstrapping).
    """
    cur = x[: (T + 1) * N].view(T + 1, N, *x.shape[1:])
    nxt = cur[1:].clone()
    nxt.view(T * N, *x.shape[1:])[trunc_idx] = x[(T + 1) * N :]
    return cur[:-1], nxt


def flow_path(eps, z_hat, t):
    """Linear path o^t = (1 - t) eps + t z_hat and its target velocity u = z_hat - eps (Eq. 16-17)."""
    return (1 - t) * eps + t * z_hat, z_hat - eps


def flow_matching_loss(v_new, v_old, u, delta):
    """Clipped CFM loss max(|v_new - u|^2, |v_old + clip(v_new - v_old, -delta, delta) - u|^2) (Eq. 20).

    v_old comes from the velocity field as it was at the start of the iteration (Eq. 18); delta=None
    gives the unclipped loss of Eq. 18's left-hand side (the ablation without velocity clipping).
    """
    loss = (v_new - u) ** 2
    if delta is not None:
        v_clipped = v_old + torch.clamp(v_new - v_old, -delta, delta)
        loss = torch.max(loss, (v_clipped - u) ** 2)
    return loss.mean()


def weighted_ppo_loss(logratio, advantages, weights, clip_coef):
    """-E[w min(rho A, clip(rho, 1-eps, 1+eps) A)], the CoV-weighted PPO objective (Eq. 27)."""
    ratio = logratio.exp()
    surrogate = torch.min(ratio * advantages, torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef) * advantages)
    return -(weights * surrogate).mean()


def quantile_huber_loss(quantiles, targets, kappa):
    """QR-DQN quantile Huber loss between predicted quantiles [B, Q] and target samples [B, K]."""
    Q = quantiles.shape[-1]
    tau = (torch.arange(Q, device=quantiles.device, dtype=quantiles.dtype) + 0.5) / Q
    u = targets[:, None, :] - quantiles[:, :, None]  # [B, Q, K]
    huber = torch.where(u.abs() <= kappa, 0.5 * u**2, kappa * (u.abs() - 0.5 * kappa))
    return ((tau[None, :, None] - (u.detach() < 0).float()).abs() * huber / kappa).sum(1).mean()


# ----------------------------------------------------------------------------- critics
# Each critic has the same interface:
#   evaluate(obs) -> value [B], bootstrap columns [B, k] (what the lambda-return is built on), CoV or None
#   loss(obs, target [B, k]) -> scalar;  begin_update() snapshots what the loss compares against.


class FlowCritic(nn.Module):
    def __init__(self, obs_dim, args):
        super().__init__()
        self.field = VelocityField(obs_dim, args.critic_hidden)
        self.args = args
        self.bf16 = args.bf16 == "on"  # train() resolves "auto" per machine (bf16_is_faster)
        if args.flow_scale:  # --flow-scale: the field models (z - loc) / scale (not in the paper)
            self.register_buffer("loc", torch.zeros(()))
            self.register_buffer("scale", torch.ones(()))
            self.register_buffer("count", torch.zeros(()))

    def sample(self, obs, eps, field=None):
        """Return samples z [B, n] for prior samples eps [B, n] (Eq. 11-13), in return units."""
        a = self.args
        z = sample_returns(self.field if field is None else field, obs, eps, a.ode_steps, solver=a.ode_solver)
        return self.loc + self.scale * z if a.flow_scale else z

    @torch.no_grad()
    def update_scale(self, z_hat, values, rate=0.05):
        """--flow-scale: loc, scale <- running mean of the targets z_hat and std of z_hat - V(s), the spread within
        a state that the flow must resolve (5 Euler steps from N(0, 1) cannot resolve a std of 0.05); an
        average over the iterations so far, then an exponential one (rate), so the field's units drift slowly."""
        r = max(rate, 1.0 / float(self.count + 1))
        self.loc.lerp_(z_hat.mean(), r)
        self.scale.lerp_((z_hat - values).std().clamp_min(1e-4), r)
        self.count += 1

    @torch.inference_mode()
    def evaluate(self, obs):
        a = self.args
        eps = torch.randn(obs.shape[0], a.n_samples, device=obs.device)
        field = copy.deepcopy(self.field).to(torch.bfloat16) if self.bf16 else self.field
        z = self.sample(obs, eps, field)
        # The single sample F(s_t, eps_t) of the target (Eq. 14-15) is sample 0 of the n, so zeta_t
        # and zeta_{t+1} share the prior sample of s_{t+1} and the target telescopes as in GAE.
        return truncated_mean(z, a.trunc_m), z[:, :1], coefficient_of_variation(z)

    def begin_update(self):
        # f_theta_old of Eq. 18: the field as it was at the start of the iteration's update. Set with
        # object.__setattr__ so it is not a submodule: neither trained nor saved in checkpoints.
        object.__setattr__(self, "old", copy.deepcopy(self.field).requires_grad_(False))

    def loss(self, obs, target):
        # Standard CFM pairing: a fresh prior sample and flow time per state and minibatch (Eq. 10).
        z_hat, delta = target[:, 0], self.args.vclip_delta
        if self.args.flow_scale:  # the field's units; the trust region stays delta in return units
            z_hat, delta = (z_hat - self.loc) / self.scale, delta / self.scale
        eps, t = torch.randn_like(z_hat), torch.rand_like(z_hat)
        o, u = flow_path(eps, z_hat, t)
        v_new = self.field(obs, o, t)
        with torch.no_grad():
            v_old = self.old(obs, o, t)
            # how often the trust region of Eq. 19 binds: logged as losses/vclip_frac
            self.vclip_frac = ((v_new - v_old).abs() > delta).float().mean()
        return flow_matching_loss(v_new, v_old, u, delta if self.args.vclip else None)


class EnsembleCritic(nn.Module):
    """mse: one regression critic (PPO). avc: mean of k critics. cve: minimum of k critics (SAC-N)."""

    def __init__(self, obs_dim, args, k=1, reduce="mean"):
        super().__init__()
        self.nets = nn.ModuleList(mlp([obs_dim, *args.critic_hidden, 1], nn.ReLU) for _ in range(k))
        self.reduce = reduce

    def values(self, obs):
        return torch.cat([net(obs) for net in self.nets], -1)  # [B, k]

    @torch.inference_mode()
    def evaluate(self, obs):
        v = self.values(obs)
        v = v.mean(-1) if self.reduce == "mean" else v.min(-1).values
        return v, v[:, None], None

    def begin_update(self):
        pass

    def loss(self, obs, target):
        return ((self.values(obs) - target) ** 2).mean()  # every member regresses on the same return


class QuantileCritic(nn.Module):
    """qd: 51 quantiles, quantile Huber loss, value = mean of the quantiles (QR-DQN / TQC in PPO).

    The target of quantile j is the lambda-return built on quantile j itself (each column through
    gae()), the quantile analogue of FlowCritic's distributional return target.
    """

    def __init__(self, obs_dim, args):
        super().__init__()
        self.net = mlp([obs_dim, *args.critic_hidden, args.n_quantiles], nn.ReLU)
        self.kappa = args.huber_kappa

    @torch.inference_mode()
    def evaluate(self, obs):
        q = self.net(obs)
        return q.mean(-1), q, None

    def begin_update(self):
        pass

    def loss(self, obs, target):
        return quantile_huber_loss(self.net(obs), target, self.kappa)


def make_critic(obs_dim, args):
    if args.critic == "flow":
        return FlowCritic(obs_dim, args)
    if args.critic == "qd":
        return QuantileCritic(obs_dim, args)
    k = 1 if args.critic == "mse" else args.n_critics
    return EnsembleCritic(obs_dim, args, k, "min" if args.critic == "cve" else "mean")


def bf16_is_faster(hidden, obs_dim, states=1024, n=10):
    """A quick measured check (~0.2 s) of the return sampling in bf16 vs fp32 on this machine's CPU.

    bf16 pays on CPUs with AMX or avx512_bf16 at wide fields and is slower elsewhere; CPUs also round
    bf16 differently, so the choice is made (and reported) per machine rather than fixed."""
    with torch.random.fork_rng(devices=[]):  # the run's generator untouched: every critic starts the same actor
        field = VelocityField(obs_dim, hidden)
        obs, eps = torch.randn(states, obs_dim), torch.randn(states, n)
    times = {}
    with torch.inference_mode():
        for dtype in (torch.float32, torch.bfloat16):
            f = copy.deepcopy(field).to(dtype)
            sample_returns(f, obs[:256], eps[:256])
            t0 = time.perf_counter()
            for _ in range(3):
                sample_returns(f, obs, eps)
            times[dtype] = time.perf_counter() - t0
    return times[torch.bfloat16] < 0.9 * times[torch.float32], times[torch.float32] / times[torch.bfloat16]


class RewardScaler:
    """Divide rewards by the running std of the discounted return (as Gymnasium's NormalizeReward).

    The prior is N(0, 1) and delta = 0.2 is in velocity units, so the modelled returns must be O(1);
    the scale is shared by all states and there is no mean shift, which keeps the CoV meaningful.
    """

    def __init__(self, num_envs, gamma, device, gather=lambda x: x):
        self.ret = torch.zeros(num_envs, dtype=torch.float64, device=device)
        self.stats = Normalizer(1).to(device)
        self.gamma, self.gather = gamma, gather  # gather: torchrun's ranks share one scale (DataParallel.cat)

    def state_dict(self):
        return {"ret": self.ret, **self.stats.state_dict()}

    def load_state_dict(self, state):
        ret = state.pop("ret")
        if ret.shape == self.ret.shape:  # else resumed with another number of ranks: the envs restart anyway
            self.ret.copy_(ret)
        self.stats.load_state_dict(state)

    def __call__(self, reward, dones):
        self.ret = self.ret * self.gamma + reward
        self.stats.update(self.gather(self.ret[:, None].float()))
        self.ret[dones] = 0.0
        return reward / torch.sqrt(self.stats.var[0] + 1e-8)


# ----------------------------------------------------------------------------- training (Algorithm 1)

def annealed_lr(lr, iteration, num_iterations, rebase=None):
    """CleanRL's linear anneal to 0 at the run's end. rebase = (iteration i0, rate r0): a resume changed the run's
    length at i0, so the line runs from r0 there to 0 at the new end instead of jumping to where a run of the
    new length would have been."""
    if rebase is None:
        return lr * (1 - (iteration - 1) / num_iterations)
    i0, r0 = rebase
    return r0 * (num_iterations + 1 - iteration) / (num_iterations + 1 - i0)


class DataParallel:
    """torchrun's data parallelism (rsl_rl's multi-GPU runner, CleanRL's ppo_atari_multigpu.py): R processes, each
    stepping num_envs / R envs (rank r from env seed seed + r num_envs / R), and one update with the batch and the
    gradient steps of one process with num_envs: each minibatch is the union of the ranks' minibatch_size / R.
    Per rank, as they are per sample: rollouts, value samples, targets and truncation, GAE, the flow's noise, the
    reward scaler's running returns. Merged, as they are batch statistics, to what one process would compute:
    gradients (the mean of the ranks' minibatch means), each minibatch's advantage mean and std, the weights'
    normalisation over the whole batch (Eq. 26), the normalisers', the reward scale's and --flow-scale's
    statistics. Rank 0 logs, evaluates and checkpoints. One process (no torchrun): every method is the identity."""

    def __init__(self, cuda=False, environ=os.environ):
        self.world, self.rank = int(environ.get("WORLD_SIZE", 1)), int(environ.get("RANK", 0))
        self.device = torch.device("cpu")
        if cuda:  # one GPU per rank (NCCL: untested here, no GPU on the machines this was written on)
            self.device = torch.device("cuda", int(environ.get("LOCAL_RANK", 0)))
            torch.cuda.set_device(self.device)
        if self.world > 1 and not torch.distributed.is_initialized():
            torch.distributed.init_process_group("nccl" if cuda else "gloo")

    def sum(self, x):
        if self.world > 1:
            x = x.clone()
            torch.distributed.all_reduce(x)
        return x

    def cat(self, x, dim=0):
        """The ranks' x concatenated along dim, in rank order (the layout of one process's envs)."""
        if self.world == 1:
            return x
        parts = [torch.empty_like(x) for _ in range(self.world)]
        torch.distributed.all_gather(parts, x.contiguous())
        return torch.cat(parts, dim)

    def mean_std(self, x):
        """x's mean and sample std over the union of the ranks' x."""
        if self.world == 1:
            return x.mean(), x.std()
        n, s1, s2 = self.sum(torch.stack([torch.tensor(float(x.numel()), dtype=torch.float64, device=x.device),
                                          x.double().sum(), x.double().pow(2).sum()]))
        mean = s1 / n
        return mean.float(), ((s2 - n * mean**2) / (n - 1)).clamp_min(0).sqrt().float()

    def permutation(self, n, device):
        return torch.randperm(n, device=device)

    def average_grads(self, *modules):
        if self.world == 1:
            return
        grads = [p.grad for m in modules for p in m.parameters() if p.grad is not None]
        flat = torch.cat([g.reshape(-1) for g in grads]) / self.world
        torch.distributed.all_reduce(flat)  # one call for every parameter
        for g, part in zip(grads, flat.split([g.numel() for g in grads])):
            g.copy_(part.view_as(g))

    def any(self, flag):
        return bool(self.sum(torch.tensor(float(bool(flag)), device=self.device)) > 0) if self.world > 1 else bool(flag)

    def broadcast(self, obj):
        """rank 0's obj on every rank (a barrier too: no rank goes on before all have arrived)."""
        if self.world == 1:
            return obj
        box = [obj]
        torch.distributed.broadcast_object_list(box, src=0)
        torch.distributed.barrier()
        return box[0]

    def close(self):
        if self.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def mirror_terms(actor, norm, raw_obs, act, old_logp, logratio, adv, weights, dist, mirror, args):
    """rsl_rl's two symmetry tools, not in the paper, for tasks with a left-right mirror M (the Go2 tasks).

    --mirror-augment: the minibatch enters the PPO loss a second time mirrored (M s, M a, the same advantage,
    weight and old log-probability). --mirror-coef c: c mean (mu(M s) - M mu(s))^2 with the target M mu(s) held
    fixed (Yu et al. 2018). Returns the policy loss and the mirror loss (None without --mirror-coef)."""
    obs_index, obs_sign, act_index, act_sign = mirror
    m_dist = actor.dist(norm(raw_obs[:, obs_index] * obs_sign))
    if args.mirror_augment:
        m_logratio = m_dist.log_prob(act[:, act_index] * act_sign).sum(-1) - old_logp
        pg_loss = weighted_ppo_loss(torch.cat([logratio, m_logratio]), adv.repeat(2), weights.repeat(2), args.clip_coef)
    else:
        pg_loss = weighted_ppo_loss(logratio, adv, weights, args.clip_coef)
    if not args.mirror_coef:
        return pg_loss, None
    mirror_loss = (m_dist.mean - dist.mean.detach()[:, act_index] * act_sign).pow(2).mean()
    return pg_loss + args.mirror_coef * mirror_loss, mirror_loss


ONE_PROCESS = DataParallel(environ={})


def update(actor, critic, actor_opt, critic_opt, b, weights, iteration, args, norm, mirror=None, dp=ONE_PROCESS):
    """K epochs of minibatch updates (Algorithm 1, lines 9-14): the critic's loss and the weighted PPO objective
    (Eq. 25), one backward pass for both. b: the batch's tensors by name. Returns the last minibatch's losses."""
    batch_size, minibatch_size = weights.numel(), weights.numel() // args.num_minibatches
    critic.begin_update()
    clipfracs, vclipfracs, mirror_loss = [], [], None
    for epoch in range(args.update_epochs):
        perm = dp.permutation(batch_size, weights.device)
        for start in range(0, batch_size, minibatch_size):
            mb = perm[start : start + minibatch_size]
            v_loss = critic.loss(b["cobs"][mb], b["tgt"][mb])
            if args.critic == "flow":
                vclipfracs.append(critic.vclip_frac)

            dist = actor.dist(b["obs"][mb])
            newlogp = dist.log_prob(b["act"][mb]).sum(-1)
            logratio = newlogp - b["logp"][mb]
            mb_adv = b["adv"][mb]
            if args.norm_adv:
                mean, std = dp.mean_std(mb_adv)  # over the whole minibatch, every rank's part
                mb_adv = (mb_adv - mean) / (std + 1e-8)
            pg_loss = weighted_ppo_loss(logratio, mb_adv, weights[mb], args.clip_coef)
            if mirror is not None:
                pg_loss, mirror_loss = mirror_terms(actor, norm, b["raw_obs"][mb], b["act"][mb], b["logp"][mb], logratio,
                                                    mb_adv, weights[mb], dist, mirror, args)
            entropy = dist.entropy().sum(-1).mean()
            # Critic and actor share no parameters: one backward pass gives each its own gradient.
            critic_opt.zero_grad(set_to_none=True)
            actor_opt.zero_grad(set_to_none=True)
            (v_loss + pg_loss - args.ent_coef * entropy).backward()
            dp.average_grads(critic, actor)
            nn.utils.clip_grad_norm_(critic.parameters(), args.max_grad_norm)
            nn.utils.clip_grad_norm_(actor.parameters(), args.max_grad_norm)
            critic_opt.step()
            if iteration > args.critic_warmup:  # --critic-warmup: a fresh critic first learns the policy
                actor_opt.step()
            with torch.no_grad():
                approx_kl = ((logratio.exp() - 1) - logratio).mean()
                clipfracs.append(((logratio.exp() - 1.0).abs() > args.clip_coef).float().mean())
    return {"value_loss": v_loss, "policy_loss": pg_loss, "entropy": entropy, "approx_kl": approx_kl,
            "clipfrac": torch.stack(clipfracs).mean(), "mirror_loss": mirror_loss,
            "vclip_frac": torch.stack(vclipfracs).mean() if vclipfracs else None}


def train(args, quiet=False):
    """Algorithm 1. Run management (folder, checkpoints, resume and --init-from, signals, evaluation, logging)
    is the Runner at the bottom of the file; the loop calls it at the start and the end of each iteration."""
    run = Runner(args, quiet)
    if run.finished:
        run.dp.close()
        return run.summary
    dp = run.dp  # torchrun: this process's share of the envs; one process: all of them
    device, N, T = run.device, args.num_envs // dp.world, args.num_steps
    batch_size, num_iterations = N * T, run.num_iterations
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)

    env_kwargs = json.loads(args.env_kwargs)
    env = envs.make(args.env, N, seed=args.seed + dp.rank * N, device=str(device), **env_kwargs)
    eval_env = envs.make(args.env, args.eval_episodes, seed=args.seed + 10_000, device=str(device), **env_kwargs) \
        if args.eval_every and dp.rank == 0 else None
    obs_dim, cobs_dim, act_dim = env.obs_dim, env.critic_obs_dim, env.act_dim
    act_low, act_high = env.action_low.to(device), env.action_high.to(device)
    mirror = [torch.as_tensor(m, device=device, dtype=torch.long if i % 2 == 0 else torch.float32)
              for i, m in enumerate(env.mirror_maps())] if args.mirror_coef or args.mirror_augment else None
    bf16, bf16_speedup = args.bf16 == "on", None
    if args.critic == "flow" and args.bf16 == "auto":
        bf16, bf16_speedup = dp.broadcast((True, None) if device.type == "cuda" else  # timed on rank 0 alone
                                          None if dp.rank else bf16_is_faster(args.critic_hidden, cobs_dim))

    actor = Actor(obs_dim, act_dim, args.actor_hidden, args.init_std).to(device)
    critic = make_critic(cobs_dim, args).to(device)
    critic.bf16 = bf16
    # Asymmetric actor-critic (rsl_rl): the critic may see privileged state; each has its own normaliser.
    obs_norm, cobs_norm = Normalizer(obs_dim).to(device), Normalizer(cobs_dim).to(device)
    norm = obs_norm if args.norm_obs else (lambda x: x)
    cnorm = cobs_norm if args.norm_obs else (lambda x: x)
    scaler = RewardScaler(N, args.gamma, device, dp.cat)
    # fused Adam: one kernel for all parameters, ~20 % of the update time at the cpu preset's small networks
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)
    global_step, iteration = run.start(env, eval_env, actor=actor, critic=critic, obs_norm=obs_norm,
                                       cobs_norm=cobs_norm, actor_opt=actor_opt, critic_opt=critic_opt, scaler=scaler,
                                       bf16=(bf16, bf16_speedup))
    if dp.rank:  # the same initial networks on every rank (above), then a random stream of its own
        torch.manual_seed(args.seed + (dp.rank << 32) + (iteration << 40))

    obs_buf = torch.zeros(T, N, obs_dim, device=device)
    cobs_buf = torch.zeros(T, N, cobs_dim, device=device)
    act_buf = torch.zeros(T, N, act_dim, device=device)
    logp_buf = torch.zeros(T, N, device=device)
    rew_buf = torch.zeros(T, N, device=device)
    term_buf = torch.zeros(T, N, dtype=torch.bool, device=device)
    done_buf = torch.zeros(T, N, dtype=torch.bool, device=device)
    next_obs, next_cobs = env.reset(), env.critic_obs()
    with run:  # signals end the iteration and write a checkpoint; the envs and the log close on the way out
        while iteration < num_iterations and not run.stop:
            iteration += 1
            run.begin_iteration()
            if args.anneal_lr:
                for opt in (actor_opt, critic_opt):
                    opt.param_groups[0]["lr"] = annealed_lr(args.learning_rate, iteration, num_iterations, run.lr_rebase)
            # -- 1. collect N_e x T transitions with the current policy (Algorithm 1, line 3)
            final_cobs, trunc_idx = [], []
            with torch.inference_mode():
                for step in range(T):
                    obs_buf[step], cobs_buf[step] = next_obs, next_cobs
                    dist = actor.dist(norm(next_obs))
                    action = dist.sample()
                    if not torch.isfinite(action).all():
                        raise Diverged(f"iteration {iteration}: non-finite actions (policy mean or std)")
                    act_buf[step], logp_buf[step] = action, dist.log_prob(action).sum(-1)
                    next_obs, reward, terminated, truncated, info = env.step(torch.clamp(action, act_low, act_high))
                    next_cobs = env.critic_obs()
                    done = terminated | truncated
                    rew_buf[step] = scaler(reward, done) if args.scale_rewards else reward
                    term_buf[step], done_buf[step] = terminated, done
                    tr = torch.nonzero(truncated & ~terminated).squeeze(-1)
                    if tr.numel():  # time limits bootstrap from the true final state (split_bootstrap)
                        trunc_idx.append(step * N + tr)
                        final_cobs.append(info["final_critic_obs"][tr])
                    run.record_step(info)
                    global_step += args.num_envs
            run.collected()

            # -- 2. value samples of every state of the iteration in one batched pass (lines 5-8):
            # s_0..s_{T-1}, the bootstrap state s_T, and the true final states of truncated episodes.
            trunc_idx = torch.cat(trunc_idx) if trunc_idx else torch.zeros(0, dtype=torch.long, device=device)
            states = torch.cat([cobs_buf.reshape(-1, cobs_dim), next_cobs] + final_cobs)
            value, boot, kappa = critic.evaluate(cnorm(states))
            values, next_values = split_bootstrap(value, T, N, trunc_idx)
            boots, next_boots = split_bootstrap(boot, T, N, trunc_idx)

            # -- 3. advantages on V_trunc (Eq. 23-24) and the distributional return target z_hat (Eq. 15)
            advantages = gae(rew_buf, values, next_values, term_buf, done_buf, args.gamma, args.gae_lambda)
            targets = (gae(rew_buf, boots, next_boots, term_buf, done_buf, args.gamma, args.gae_lambda) + boots
                       if args.target == "paper" else  # --target mixture, --flow-scale: not in the paper
                       mixture_target(rew_buf, next_boots, term_buf, done_buf, args.gamma, args.gae_lambda))
            if args.flow_scale:
                critic.update_scale(dp.cat(targets[..., 0], 1), dp.cat(values, 1))
            returns = advantages + values
            # -- 4. CoV weights over the whole batch (Eq. 25-26); baselines and alpha = 0 use w = 1
            if kappa is not None and args.cov_alpha > 0:
                weights = cov_weights(kappa[:batch_size], args.cov_alpha, dp)  # s_0..s_{T-1} only, in buffer order
            else:
                weights = torch.ones(batch_size, device=device)

            # -- 5. K epochs of minibatch updates of the critic and the weighted PPO objective (lines 9-14)
            b_raw_obs = obs_buf.reshape(-1, obs_dim)
            batch = dict(raw_obs=b_raw_obs, obs=norm(b_raw_obs), cobs=cnorm(cobs_buf.reshape(-1, cobs_dim)),
                         act=act_buf.reshape(-1, act_dim), logp=logp_buf.reshape(-1), adv=advantages.reshape(-1),
                         tgt=targets.reshape(batch_size, -1))
            losses = update(actor, critic, actor_opt, critic_opt, batch, weights, iteration, args, norm, mirror, dp)
            check_finite(iteration, losses["value_loss"], losses["policy_loss"], actor, critic)
            # The normalisers move only between iterations: rollout, values and update see the same stats.
            if args.norm_obs:
                if iteration > args.critic_warmup:  # a warm-up holds the policy whole: its actor and normaliser
                    obs_norm.update(dp.cat(obs_buf, 1))
                cobs_norm.update(dp.cat(cobs_buf, 1))

            # -- 6. evaluation, logging, checkpoints
            var_y = returns.var()
            run.end_iteration(global_step, iteration, {
                "charts/value_mean": values.mean().item(),
                "charts/cov_mean": kappa[:batch_size].mean().item() if kappa is not None else float("nan"),
                **{f"weights/{k}": v for k, v in weight_spread(dp.cat(weights), dp.cat(kappa[:batch_size])
                                                                if kappa is not None else None).items()},
                **{f"losses/{k}": v.item() for k, v in losses.items() if v is not None},
                "losses/explained_variance": (1 - (returns - values).var() / var_y).item() if var_y > 0 else float("nan"),
                **({"losses/flow_loss": losses["value_loss"].item()} if args.critic == "flow" else {}),
            })
    summary = run.finish()
    dp.close()
    return summary


# ============================================================================= run management
# Below: running the experiment rather than the algorithm (rsl_rl's runner split): the exported policy and
# checkpoints, --init-from, the Runner that train() calls, validation and the command line.


class ExportedPolicy(nn.Module):
    """Deterministic deployment policy: observation normaliser + actor mean, in one TorchScript file."""

    def __init__(self, obs_norm, actor_mean):
        super().__init__()
        self.obs_norm, self.actor_mean = obs_norm, actor_mean

    def forward(self, obs):
        return self.actor_mean(self.obs_norm(obs))


SCRIPTED = {}  # compiled deployment policies by structure, refilled with the weights at each export


def script_policy(actor, obs_norm):
    """The deployment policy in TorchScript. torch.jit.script parses ExportedPolicy's source from this file as it
    is on disk at every call, so a policy is compiled once per structure (a run does so at its start) and later
    exports only copy the weights in: they survive edits to flowcritic.py under a running training."""
    sd = {"obs_norm": obs_norm.state_dict(), "actor_mean": actor.mean.state_dict()}
    key = (type(actor.mean), obs_norm.clip, *((p, k, tuple(v.shape)) for p in sd for k, v in sd[p].items()))
    if key not in SCRIPTED:
        SCRIPTED[key] = torch.jit.script(ExportedPolicy(copy.deepcopy(obs_norm).cpu(), copy.deepcopy(actor.mean).cpu()))
    module = SCRIPTED[key].eval()
    for p in sd:
        getattr(module, p).load_state_dict(sd[p])
    return module


def export_policy(path, actor, obs_norm, metadata):
    buf = io.BytesIO()  # serialised in memory: a full disk is then an OSError here, not an abort inside torch
    torch.jit.save(script_policy(actor, obs_norm), buf, _extra_files={"metadata.json": json.dumps(metadata)})
    write_atomic(path, buf.getvalue())


def load_policy(path):
    """Load an exported policy: (TorchScript module, metadata dict)."""
    extra = {"metadata.json": ""}
    module = torch.jit.load(path, map_location="cpu", _extra_files=extra)
    return module, json.loads(extra["metadata.json"])


CHECKPOINT_FORMAT = "flowcritic-checkpoint/1"
CHECKPOINT_KEYS = {"actor", "critic", "obs_norm", "cobs_norm", "actor_opt", "critic_opt", "reward_scaler", "torch_rng",
                   "args", "global_step", "iteration", "history", "eval_history", "wall_s"}
RUN_FILES = ("checkpoint.pt", "policy.pt", "summary.json")


def write_atomic(path, data):
    """Write bytes through a temporary name unique to this process, then rename: a run killed or out of disk
    mid-write leaves the previous file intact and no partial one."""
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError as e:  # e.g. a full disk: say which file
        raise OSError(e.errno, f"cannot write {path}: {e.strerror}") from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_checkpoint(path, state):
    buf = io.BytesIO()
    torch.save(state, buf)
    write_atomic(path, buf.getvalue())


def load_checkpoint(path):
    if not os.path.isfile(path):
        raise ValueError(f"--resume: no such checkpoint file: {path or repr(path)}")
    try:
        with warnings.catch_warnings():  # torch warns (a second line) when handed e.g. an exported policy
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        if "TorchScript" in str(e):
            raise ValueError(f"--resume: {path} is an exported policy (TorchScript), not a checkpoint")
        raise ValueError(f"--resume: {path} is not a checkpoint written by flowcritic.py ({type(e).__name__})")
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"--resume: {path} is not a {CHECKPOINT_FORMAT} checkpoint written by flowcritic.py")
    missing = sorted(CHECKPOINT_KEYS - set(ckpt))
    if missing:
        raise ValueError(f"--resume: {path} lacks {', '.join(missing)}: not a whole checkpoint")
    return ckpt


def load_init(path):
    """--init-from: {"actor_mean", "obs_norm"} state dicts, plus "critic", "cobs_norm", "critic_kind" and
    "reward_stats" from a checkpoint (None from an exported policy)."""
    if not os.path.isfile(path):
        raise ValueError(f"--init-from: no such file: {path}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        try:
            sd = load_policy(path)[0].state_dict()
        except Exception:
            raise ValueError(f"--init-from: {path} is neither a checkpoint nor a policy written by flowcritic.py")
        part = lambda prefix: {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
        src = {"actor_mean": part("actor_mean."), "obs_norm": part("obs_norm."), "critic": None,
               "cobs_norm": None, "critic_kind": None, "reward_stats": None, "env": load_policy(path)[1].get("env")}
    else:
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"--init-from: {path} is not a {CHECKPOINT_FORMAT} checkpoint written by flowcritic.py")
        missing = sorted({"actor", "obs_norm", "critic", "cobs_norm", "args", "reward_scaler"} - set(ckpt))
        if missing:
            raise ValueError(f"--init-from: {path} lacks {', '.join(missing)}: not a whole checkpoint")
        src = {"actor_mean": {k[5:]: v for k, v in ckpt["actor"].items() if k.startswith("mean.")},
               "obs_norm": ckpt["obs_norm"], "critic": ckpt["critic"], "cobs_norm": ckpt["cobs_norm"],
               "critic_kind": ckpt["args"]["critic"], "env": ckpt["args"].get("env"),
               "reward_stats": {k: v for k, v in ckpt["reward_scaler"].items() if k != "ret"}}
    if "0.weight" not in src["actor_mean"] or "mean" not in src["obs_norm"]:
        raise ValueError(f"--init-from: {path} holds no actor")
    return src


def init_actor(src, actor, obs_norm):
    """Copy the source actor mean and normaliser; extra observation columns (more history frames: the same
    quantities, older) get zero input weights and the source's statistics, so the policy is unchanged."""
    widths = lambda sd: [sd["0.weight"].shape[1]] + [v.shape[0] for k, v in sd.items() if k.endswith("bias")]
    sd = dict(src["actor_mean"])
    got, want = widths(sd), widths(actor.mean.state_dict())
    if got[1:] != want[1:] or want[0] % got[0]:
        raise ValueError(f"--init-from: the source actor is {got} wide (observation, hidden..., action), this run's "
                         f"{want}: the widths must match, the observation be 1 or more copies of the source's")
    w = sd["0.weight"]
    sd["0.weight"] = torch.cat([w, w.new_zeros(w.shape[0], want[0] - got[0])], 1)
    actor.mean.load_state_dict(sd)
    obs_norm.load_state_dict({n: v.repeat(want[0] // got[0]) if v.dim() else v for n, v in src["obs_norm"].items()})


def holds_run(folder):
    return os.path.isdir(folder) and any(
        f in RUN_FILES or f.startswith("events.out.tfevents") for f in os.listdir(folder))


def check_writable(folder, flag):
    """The folder, or the nearest existing folder above it, must be writable (a probe file is made and removed)."""
    probe = os.path.abspath(folder)
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    try:  # a file made and removed: os.access says yes to root even where nothing can be written (/proc)
        assert os.path.isdir(probe)
        tempfile.TemporaryFile(dir=probe).close()
    except (AssertionError, OSError):
        raise ValueError(f"{flag}: cannot write to {folder} ({probe} is not a writable folder)") from None


class OtherRankFailed(Exception):
    """torchrun: rank 0 could not start (its own error line says why); the other ranks stop with it, quietly."""


class Diverged(RuntimeError):
    pass


def check_finite(iteration, v_loss, pg_loss, actor, critic):
    for name, x in (("value loss", v_loss), ("policy loss", pg_loss), ("actor parameters", actor.parameters()),
                    ("critic parameters", critic.parameters())):
        if not all(torch.isfinite(p).all() for p in ([x] if torch.is_tensor(x) else x)):
            raise Diverged(f"iteration {iteration}: non-finite {name}")


def evaluate_policy(env, actor, obs_norm, act_low, act_high):
    """Mean return of the deterministic policy (actor mean, frozen normaliser): one episode per env.

    The paper's evaluation protocol. Its own env instance (own seeds, own generators) and no random
    draws from torch, so training is unchanged by it."""
    obs = env.reset()
    ret = torch.zeros(env.num_envs, dtype=torch.float64)
    done = torch.zeros(env.num_envs, dtype=torch.bool)
    with torch.inference_mode():
        while not done.all():
            action = actor.mean(obs_norm(obs) if obs_norm is not None else obs)
            obs, reward, terminated, truncated, _ = env.step(torch.clamp(action, act_low, act_high))
            ret += torch.where(done, 0.0, reward.double().cpu())
            done |= (terminated | truncated).cpu()
    return ret.mean().item()


def mean_last_tenth(points, global_step):
    """The paper's metric: the mean over the points (step, value) in the last 10 % of training."""
    last = [v for s, v in points if s >= 0.9 * global_step]
    return float(np.mean(last)) if last else None


def git_commit():
    """{"commit", "clean"} of the checkout this file runs from (None outside git): a run's provenance."""
    here = os.path.dirname(os.path.abspath(__file__))
    git = lambda *c: subprocess.run(["git", *c], cwd=here, capture_output=True, text=True, check=True, timeout=30).stdout
    try:
        return {"commit": git("rev-parse", "--short", "HEAD").strip(),
                "clean": git("status", "--porcelain", "--untracked-files=no") == ""}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "clean": None}


def cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            return next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        import platform

        return platform.processor() or platform.machine()


def quiet_writer_thread(e, default=threading.excepthook):
    """TensorBoard writes from a thread: an OSError there (a full disk) is re-raised at the run's next write, which
    ends the run in one line (Runner.__exit__); the thread's own traceback would only repeat it."""
    if not (issubclass(e.exc_type, OSError) and type(e.thread).__name__ == "_AsyncWriterThread"):
        default(e)


class Runner:
    """The run around train()'s loop (rsl_rl's runner): validation, the run folder and TensorBoard, checkpoints
    with resume and --init-from as one code path, Ctrl-C / SIGTERM, divergence, the evaluation schedule, the
    progress line and the summary. train() calls start() once, begin_iteration() / collected() / end_iteration()
    in each iteration, and finish(); `with runner:` closes the log and the envs however the loop ends."""

    def __init__(self, args, quiet=False):
        check_args(args)
        self.dp = DataParallel(args.cuda and torch.cuda.is_available())  # torchrun: rank 0 alone writes and prints
        self.args, self.quiet = args, quiet or self.dp.rank > 0
        self.launcher = "python" if self.dp.world == 1 else f"torchrun --standalone --nproc_per_node {self.dp.world}"
        if args.threads:
            torch.set_num_threads(args.threads)
            envs.MujocoVecEnv.num_threads = args.threads  # MuJoCo's batch threads too
        self.device = self.dp.device
        self.ckpt = load_checkpoint(args.resume) if args.resume is not None else None
        self.run_dir = self.dp.broadcast(run_folder(args)[0])  # its name has rank 0's clock
        self.ckpt_path = os.path.join(self.run_dir, "checkpoint.pt")
        self.batch_size = args.num_envs * args.num_steps
        self.num_iterations = args.total_timesteps // self.batch_size
        # Finished: every iteration ran and the run's files are all there (a full disk or a signal at the last
        # iteration can leave the policy or the summary unwritten: a resume then writes them).
        self.finished = self.ckpt is not None and self.ckpt["iteration"] >= self.num_iterations and all(
            os.path.isfile(os.path.join(self.run_dir, f)) for f in RUN_FILES)
        if self.finished:  # nothing runs, so nothing is rewritten
            path = os.path.join(self.run_dir, "summary.json")
            if not self.quiet:
                print(f"nothing to do: the run is at step {self.ckpt['global_step']} and --total-timesteps is "
                      f"{args.total_timesteps}")
            self.summary = json.load(open(path)) if os.path.isfile(path) else {"global_step": self.ckpt["global_step"]}
        # signals: what this process received; stop: what every rank agreed on at the end of an iteration (torchrun:
        # a signal can land between the agreement and the loop's test on one rank only; acting on it there would
        # leave the other rank alone in the next iteration's collectives)
        self.signals, self.stop, self.handlers, self.lr_rebase = [], [], {}, None
        self.provenance = {**git_commit(), "resumed": False}  # where the run started; a resume keeps it
        self.history, self.eval_history, self.weight_history, self.wall_before = [], [], [], 0.0

    def start(self, env, eval_env, bf16, **state):
        """Load what the run starts from (--resume: everything; --init-from: the actor, and the critic where it
        fits), open the log, print the header. state: the modules, optimisers and reward scaler by name."""
        a, ckpt = self.args, self.ckpt
        self.env, self.eval_env, self.state, self.bf16 = env, eval_env, state, bf16[0]
        self.act_low, self.act_high = env.action_low.to(self.device), env.action_high.to(self.device)
        actor, critic, obs_norm = state["actor"], state["critic"], state["obs_norm"]
        script_policy(actor, obs_norm)  # compiled now, while flowcritic.py on disk is the file this run executes
        self.global_step, self.iteration, note = 0, 0, ""
        if a.init_from is not None and ckpt is None:
            src = load_init(a.init_from)
            init_actor(src, actor, obs_norm)
            if src["env"] not in (None, a.env) and not self.dp.rank:  # the widths fit, the task is another
                print(f"warning: --init-from {a.init_from} was trained on {src['env']}, this run is {a.env}",
                      file=sys.stderr, flush=True)
            shapes = lambda sd: {k: v.shape for k, v in sd.items()}
            same = src["critic"] is not None and src["critic_kind"] == a.critic and \
                shapes(src["critic"]) == shapes(critic.state_dict())
            if same:  # with the reward scale its values are in (a fresh scale is biased low for ~1/(1-gamma) steps)
                critic.load_state_dict(src["critic"])
                state["cobs_norm"].load_state_dict(src["cobs_norm"])
                state["scaler"].stats.load_state_dict(src["reward_stats"])
            note = f"\ninitialised from {a.init_from}: actor and observation normaliser" + (
                ", critic, reward scale" if same else "; the critic starts fresh (the source has none of this kind and shape)")
        if a.critic_warmup > (ckpt["iteration"] if ckpt is not None else 0):
            note += f"\ncritic warm-up: the actor and its normaliser stay fixed for the first {a.critic_warmup} iterations"
        if ckpt is not None:
            try:
                for name in ("actor", "critic", "obs_norm", "cobs_norm", "actor_opt", "critic_opt"):
                    state[name].load_state_dict(ckpt[name])
            except (RuntimeError, ValueError, KeyError) as e:
                raise ValueError(f"--resume: {a.resume}'s {name} does not fit the network its saved settings build "
                                 f"({str(e).splitlines()[0][:200]})") from None
            state["scaler"].load_state_dict(ckpt["reward_scaler"])
            torch.set_rng_state(ckpt["torch_rng"])
            self.lr_rebase = ckpt.get("lr_rebase")
            self.provenance = {**ckpt.get("provenance", {"commit": None, "clean": None}), "resumed": True}
            if a.anneal_lr and a.total_timesteps != ckpt["args"]["total_timesteps"]:  # a longer or shorter run
                self.lr_rebase = (ckpt["iteration"], state["actor_opt"].param_groups[0]["lr"])
            self.global_step, self.iteration, self.wall_before = ckpt["global_step"], ckpt["iteration"], ckpt["wall_s"]
            self.history = [tuple(h) for h in ckpt["history"]]
            self.eval_history = [tuple(h) for h in ckpt["eval_history"]]
            self.weight_history = [tuple(h) for h in ckpt.get("weight_history", [])]  # older checkpoints: none
            env.load_curriculum_state(ckpt.get("env_curriculum", {}))  # e.g. Go2Stairs' terrain levels

        failed = None
        if not self.dp.rank:  # rank 0 alone writes; the others go on only once it holds the folder and the log
            try:
                self.open_log()
            except (ValueError, OSError) as e:
                failed = e
        if self.dp.broadcast(failed is not None):
            raise failed if failed is not None else OtherRankFailed()
        if self.dp.rank:
            self.writer = self.lock = types.SimpleNamespace(add_scalar=lambda *a: None, close=lambda: None)
            return self.global_step, self.iteration
        if not self.quiet:
            sampling = "" if a.critic != "flow" else f", sampling in {'bf16' if bf16[0] else 'fp32'}" + (
                f" (bf16 {bf16[1]:.2f}x fp32 here)" if bf16[1] else "")
            print(f"{a.env}, critic {a.critic}, preset {a.preset}, seed {a.seed}, {self.device}{sampling}: "
                  f"{self.num_iterations - self.iteration} iterations of {a.num_envs}x{a.num_steps} to step "
                  f"{self.num_iterations * self.batch_size}\nrun folder: {self.run_dir}   stop with Ctrl-C, resume with: "
                  f"{self.launcher} flowcritic.py --resume {self.ckpt_path}" + note, flush=True)
        return self.global_step, self.iteration

    def open_log(self):
        """The run folder, its lock and TensorBoard (and wandb): rank 0's, before the first iteration."""
        a = self.args
        os.makedirs(self.run_dir, exist_ok=True)
        self.lock = open(os.path.join(self.run_dir, ".lock"), "a")  # one process per run folder; the OS frees it
        try:  # when the process ends, however it ends
            fcntl.flock(self.lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ValueError(f"{self.run_dir} is in use by another running flowcritic.py; choose another --run-dir")
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(self.run_dir)
        threading.excepthook = quiet_writer_thread
        self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(a).items()))
        if a.track:
            import wandb

            wandb.init(project=a.wandb_project, config=vars(a), name=os.path.basename(os.path.normpath(self.run_dir)),
                       sync_tensorboard=True)

    def __enter__(self):
        def on_signal(signum, frame):  # Ctrl-C / SIGTERM (a scheduler's stop): end the iteration, checkpoint, exit
            self.signals.append(signum)

        if threading.current_thread() is threading.main_thread():
            self.handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        self.start_time, self.start_step = time.time(), self.global_step
        if self.eval_env is not None and self.global_step == 0 and not self.eval_history:
            self.evaluate()
        self.agree_stop()  # a signal during that evaluation stops the run at step 0
        return self

    def agree_stop(self):
        if self.dp.any(self.signals):  # torchrun: a signal to one rank stops them all, at the same iteration
            self.stop = self.signals[:1] or [signal.SIGTERM]

    def __exit__(self, kind, error, tb):
        if kind is None and not self.dp.rank and not all(os.path.isfile(os.path.join(self.run_dir, f)) for f in RUN_FILES[:2]):
            self.save()  # stopped before the first checkpoint, or a resumed run whose last export did not land
        for s, h in self.handlers.items():
            signal.signal(s, h)
        kept = f"the last good checkpoint is kept: {self.ckpt_path}" if os.path.isfile(self.ckpt_path) \
            else "no checkpoint was written"
        try:
            self.writer.close()
        except OSError as e:  # its last flush found the disk full
            if kind is None:
                kind, error = OSError, e
        self.lock.close()  # frees the folder for this process too (a resume after an error kept in memory)
        self.env.close()
        if self.eval_env is not None:
            self.eval_env.close()
        if kind is Diverged:
            raise Diverged(f"diverged at {error}; {kept}") from None
        if kind is not None and issubclass(kind, OSError):  # e.g. a full disk: resume once there is room
            if getattr(error, "filename", None) is None:  # TensorBoard's error, re-raised without its file's name
                error = f"cannot write the TensorBoard log in {self.run_dir}: {error}"
            raise OSError(f"{error}; {kept}") from None

    def begin_iteration(self):
        self.t_collect = time.time()
        self.ep_returns, self.ep_lengths, self.unstable, self.reward_terms, self.metrics = [], [], 0, {}, {}

    def record_step(self, info):
        """Per-step env info: finished episodes, unstable resets, batch means of reward terms and task metrics."""
        self.unstable += info.get("unstable", 0)
        if len(info["episode_return"]):
            self.ep_returns += info["episode_return"].tolist()
            self.ep_lengths += info["episode_length"].tolist()
        T = self.args.num_steps
        for k, v in info.get("reward_terms", {}).items():
            self.reward_terms[k] = self.reward_terms.get(k, 0.0) + v / T
        for k, v in info.get("metrics", {}).items():
            self.metrics[k] = self.metrics.get(k, 0.0) + v / T

    def collected(self):
        self.t_learn = time.time()

    def evaluate(self):
        t0 = time.time()
        self.eval_env.load_curriculum_state(self.env.curriculum_state())  # levels where the sizes match
        ret = evaluate_policy(self.eval_env, self.state["actor"], self.state["obs_norm"] if self.args.norm_obs else None,
                              self.act_low, self.act_high)
        self.eval_history.append((self.global_step, ret))
        self.writer.add_scalar("eval/episodic_return", ret, self.global_step)
        return ret, time.time() - t0

    def end_iteration(self, global_step, iteration, scalars):
        """Evaluate when due (every --eval-every steps and at the end), log, print, checkpoint when due."""
        a, self.global_step, self.iteration = self.args, global_step, iteration
        eval_ret, t_eval = None, 0.0
        if self.eval_env is not None and (global_step // a.eval_every > (global_step - self.batch_size) // a.eval_every
                                          or iteration == self.num_iterations):
            eval_ret, t_eval = self.evaluate()
        now = time.time()
        sps = int((global_step - self.start_step) / (now - self.start_time))
        mean_ret = float(np.mean(self.ep_returns)) if self.ep_returns else float("nan")
        if self.ep_returns:
            self.history.append((global_step, mean_ret, len(self.ep_returns)))
        self.weight_history.append((global_step, *(scalars[f"weights/{k}"] for k in WEIGHT_STATS)))
        collect, learn = self.t_learn - self.t_collect, now - self.t_learn - t_eval
        scalars = {
            "charts/episodic_return": mean_ret, "charts/SPS": sps,
            "charts/learning_rate": self.state["actor_opt"].param_groups[0]["lr"], **scalars,
            "charts/collect_time": collect, "charts/learn_time": learn, "charts/eval_time": t_eval,
            "charts/unstable_resets": self.unstable,
            "charts/episodic_length": float(np.mean(self.ep_lengths)) if self.ep_lengths else float("nan"),
            **{f"rewards/{k}": v for k, v in self.reward_terms.items()},
            **{f"env/{k}": v for k, v in self.metrics.items()},
        }
        for k, v in scalars.items():
            if not (isinstance(v, float) and math.isnan(v)):
                self.writer.add_scalar(k, v, global_step)
        if not self.quiet:
            eta = (self.num_iterations - iteration) * self.batch_size / max(sps, 1)
            ret_s = f"{mean_ret:.1f}" if self.ep_returns else "-"
            ev = f" eval {eval_ret:.1f} ({t_eval:.1f}s)" if eval_ret is not None else ""
            print(f"iter {iteration}/{self.num_iterations} step {global_step} return {ret_s}{ev} SPS {sps} "
                  f"(collect {collect:.2f}s learn {learn:.2f}s) v_loss {scalars['losses/value_loss']:.4f} "
                  + (f"cov {scalars['charts/cov_mean']:.3f} " if a.critic == "flow" else "")
                  + "".join(f"{k} {v:.3g} " for k, v in self.metrics.items()) + f"ETA {eta / 60:.1f} min", flush=True)
        self.agree_stop()
        if iteration % a.checkpoint_every == 0 or iteration == self.num_iterations or self.stop or (
                a.keep_every and iteration % a.keep_every == 0):
            self.save()

    def save(self):
        """checkpoint.pt (everything a resume needs) and policy.pt (the deployment policy), each written atomically;
        with --keep-every, copies named by iteration, never overwritten. torchrun: rank 0's (the networks and
        statistics are the same on every rank; the other ranks' random streams restart from the seed on resume)."""
        if self.dp.rank:
            return
        a, s, env = self.args, self.state, self.env
        save_checkpoint(self.ckpt_path, {
            "format": CHECKPOINT_FORMAT, **{k: s[k].state_dict() for k in
                                            ("actor", "critic", "obs_norm", "cobs_norm", "actor_opt", "critic_opt")},
            "reward_scaler": s["scaler"].state_dict(), "torch_rng": torch.get_rng_state(), "args": asdict(a),
            "global_step": self.global_step, "iteration": self.iteration, "history": self.history,
            "eval_history": self.eval_history, "weight_history": self.weight_history, "lr_rebase": self.lr_rebase,
            "provenance": self.provenance,
            "wall_s": self.wall_before + time.time() - self.start_time,
            "env_curriculum": env.curriculum_state(),
        })
        meta = {"format": "flowcritic-policy/1", "env": a.env, "critic": a.critic, "obs_dim": env.obs_dim,
                "act_dim": env.act_dim, "action_low": self.act_low.tolist(), "action_high": self.act_high.tolist(),
                "global_step": self.global_step, **env.export_metadata()}
        export_policy(os.path.join(self.run_dir, "policy.pt"), s["actor"], s["obs_norm"], meta)
        if a.keep_every and self.iteration and self.iteration % a.keep_every == 0:
            for name in ("checkpoint", "policy"):
                kept = os.path.join(self.run_dir, f"{name}_{self.iteration}.pt")
                if not os.path.exists(kept):  # never overwritten
                    with open(os.path.join(self.run_dir, f"{name}.pt"), "rb") as f:
                        write_atomic(kept, f.read())

    def finish(self):
        """The run's summary (the paper's metric: the mean eval return over the last 10 % of training), written
        to summary.json unless a signal stopped the run (then it is not finished)."""
        a, global_step = self.args, self.global_step
        wall = self.wall_before + time.time() - self.start_time  # over every start and resume of the run
        summary = {"env": a.env, "critic": a.critic, "seed": a.seed, "preset": a.preset,
                   "global_step": global_step, "eval_return": mean_last_tenth(self.eval_history, global_step),
                   "episodic_return": None, "sps": int(global_step / wall), "wall_s": round(wall, 1),
                   "bf16": self.bf16 if a.critic == "flow" else None, "cpu": cpu_name(), "run_dir": self.run_dir,
                   "eval_curve": self.eval_history, **self.provenance}
        # The CoV weights' spread (weight_spread), per statistic: its mean over every iteration and over the last 10 %.
        finite = lambda xs: float(np.mean(xs)) if xs and all(map(math.isfinite, xs)) else None
        summary["weights"] = {k: {"mean": finite([h[i + 1] for h in self.weight_history]),
                                  "last_tenth": finite([h[i + 1] for h in self.weight_history if h[0] >= 0.9 * global_step])}
                              for i, k in enumerate(WEIGHT_STATS)}
        # Training episodes: the mean episodic return over the last 10 %, weighted by episode count.
        last = [(r, n) for s, r, n in self.history if s >= 0.9 * global_step]
        if last:
            summary["episodic_return"] = float(np.average([r for r, _ in last], weights=[n for _, n in last]))
        if self.stop:
            name = signal.Signals(self.stop[0]).name
            if not self.quiet and os.path.isfile(self.ckpt_path):
                print(f"stopped by {name} at step {global_step}; checkpoint written; resume with: "
                      f"{self.launcher} flowcritic.py --resume {self.ckpt_path}", flush=True)
            summary["stopped_by"] = name
            return summary
        if self.dp.rank:
            return summary
        write_atomic(os.path.join(self.run_dir, "summary.json"), json.dumps(summary).encode())
        return summary


# ----------------------------------------------------------------------------- command line

def check_args(args):
    """Bad input fails before any work, with one clear line."""
    def need(ok, msg):
        if not ok:
            raise ValueError(msg)

    if args.critic not in CRITICS:
        raise ValueError(f"unknown critic {args.critic!r}; valid: {', '.join(CRITICS)}")
    if args.env not in envs.TASKS and args.env not in gym.registry:
        near = difflib.get_close_matches(args.env, list(envs.TASKS) + list(gym.registry), n=1)
        raise ValueError(f"unknown env {args.env!r}" + (f" (did you mean {near[0]}?)" if near else "") +
                         f"; valid: {', '.join(envs.TASKS)} or a Gymnasium id such as Pusher-v5")
    for name in ("num_envs", "num_steps", "update_epochs", "num_minibatches", "ode_steps", "n_critics",
                 "n_quantiles", "checkpoint_every", "eval_episodes", "total_timesteps"):
        need(getattr(args, name) >= 1, f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("threads", "eval_every", "critic_warmup", "keep_every"):
        need(getattr(args, name) >= 0, f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    for name in ("learning_rate", "clip_coef", "max_grad_norm", "vclip_delta", "huber_kappa", "init_std"):
        v = getattr(args, name)
        need(math.isfinite(v) and v > 0, f"--{name.replace('_', '-')} must be a finite number > 0, got {v}")
    for name in ("ent_coef", "cov_alpha", "mirror_coef"):
        v = getattr(args, name)
        need(math.isfinite(v) and v >= 0, f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")
    need(0 < args.gamma <= 1, f"--gamma must be in (0, 1], got {args.gamma}")
    need(0 <= args.gae_lambda <= 1, f"--gae-lambda must be in [0, 1], got {args.gae_lambda}")
    for name in ("actor_hidden", "critic_hidden"):
        h = getattr(args, name)
        need(len(h) > 0 and min(h) >= 1, f"--{name.replace('_', '-')} must be one or more widths >= 1, got {h}")
    need((args.num_envs * args.num_steps) % args.num_minibatches == 0,
         f"batch {args.num_envs}x{args.num_steps} is not divisible by {args.num_minibatches} minibatches")
    world = int(os.environ.get("WORLD_SIZE", 1))  # torchrun: each rank holds num_envs / world of the envs
    need(args.num_envs % world == 0 and (args.num_envs // world * args.num_steps) % args.num_minibatches == 0,
         f"--num-envs {args.num_envs} over {world} torchrun processes: each needs the same number of envs and a "
         f"batch divisible by {args.num_minibatches} minibatches")
    need(args.total_timesteps >= args.num_envs * args.num_steps,
         f"--total-timesteps {args.total_timesteps} is less than one batch of {args.num_envs}x{args.num_steps}")
    need(args.num_envs * args.num_steps // args.num_minibatches >= 2,
         f"a minibatch of {args.num_envs}x{args.num_steps} / {args.num_minibatches} holds fewer than 2 samples "
         f"(advantage normalisation needs 2): fewer --num-minibatches or a larger batch")
    need(0 <= args.seed < 2**32, f"--seed must be in [0, 2^32) (numpy's seed range), got {args.seed}")
    need(args.exp_name != "" and "/" not in args.exp_name and args.exp_name not in (".", ".."),
         f"--exp-name is a name, not a path: got {args.exp_name!r}")
    need(args.n_samples >= 2, f"--n-samples must be >= 2 (CoV needs a spread), got {args.n_samples}")
    need(0 <= args.trunc_m < args.n_samples,
         f"--trunc-m must be in [0, n_samples), got {args.trunc_m} with n_samples {args.n_samples}")
    try:
        kw = json.loads(args.env_kwargs)
        assert isinstance(kw, dict)
    except Exception:
        raise ValueError(f"--env-kwargs must be a JSON object, got {args.env_kwargs!r}")
    envs.check_make(args.env, args.num_envs, seed=args.seed, **kw)
    need((args.mirror_coef == 0 and not args.mirror_augment) or hasattr(envs.TASKS.get(args.env), "mirror_maps"),
         f"--mirror-coef and --mirror-augment need a task with a left-right mirror "
         f"({', '.join(k for k, c in envs.TASKS.items() if hasattr(c, 'mirror_maps'))}), got --env {args.env}")
    if args.init_from is not None and args.resume is None:  # a resumed run was initialised at its start
        load_init(args.init_from)  # its widths against this run's are checked as it loads, before anything is written
    if args.track:
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise ValueError("--track needs wandb: pip install wandb")
    if args.run_dir is not None:
        check_writable(args.run_dir, "--run-dir")
    run_dir, own = run_folder(args)
    if holds_run(run_dir) and not own:
        if not os.path.isfile(os.path.join(run_dir, "checkpoint.pt")):  # e.g. stopped before its first checkpoint
            raise ValueError(f"{run_dir} holds a run that left no checkpoint.pt to continue; "
                             f"move that folder away or choose another --run-dir")
        raise ValueError(f"{run_dir} already holds a run; continue it with --resume {os.path.join(run_dir, 'checkpoint.pt')} "
                         f"or choose another --run-dir")
    assets = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")
    if own and os.path.commonpath([os.path.abspath(run_dir), assets]) == assets:
        raise ValueError(f"--resume {args.resume}: a shipped checkpoint continues in a folder of its own, never in "
                         f"assets/: give --run-dir (e.g. --run-dir runs/go2c_next)")
    latest = os.path.join(run_dir, "checkpoint.pt")
    if own and os.path.isfile(latest) and not os.path.samefile(latest, args.resume):
        raise ValueError(f"--resume {args.resume}: continuing it in its folder would overwrite that folder's "
                         f"checkpoint.pt, another checkpoint; give --run-dir for a new folder")


def run_folder(args):
    """The run's folder, and whether it is the folder of the checkpoint being resumed (which holds a run)."""
    if args.resume is None:
        name = f"{args.env}__{args.exp_name}__{args.critic}__{args.seed}__{int(time.time())}"
        return args.run_dir or os.path.join("runs", name), False
    own = os.path.dirname(os.path.abspath(args.resume))
    run_dir = args.run_dir or own
    return run_dir, os.path.isdir(run_dir) and os.path.samefile(run_dir, own)


def cli(cls, argv, default):
    """tyro's parser, with its errors as one line (`error: ...`) instead of a box of help text."""
    import contextlib
    import difflib
    import tyro

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(cls, args=argv, default=default)
    except SystemExit as e:
        if e.code in (0, None):
            raise
        lines = [l.strip(" │╭╮╰╯─") for l in err.getvalue().splitlines()[1:]]
        message = " ".join(lines[: lines.index("")] if "" in lines else lines) or "bad command line"
        flags = [f"--{f.replace('_', '-')}" for f in cls.__dataclass_fields__]
        unknown = [a.split("=")[0] for a in argv if a.startswith("--") and a.split("=")[0] not in flags
                   and a.split("=")[0].removeprefix("--no-") not in (f[2:] for f in flags)]
        if message.startswith("Unrecognized options") and unknown:  # tyro lists their values as options too
            near = {u: difflib.get_close_matches(u, flags, n=1) for u in unknown}
            message = "unrecognized option" + ("s " if len(unknown) > 1 else " ") + ", ".join(
                u + (f" (did you mean {near[u][0]}?)" if near[u] else "") for u in unknown)
        raise ValueError(message.removeprefix("Error parsing "))


def parse_args(argv):
    """Command line -> Args. Defaults come from --preset; with --resume, from the run it continues,
    of which only the run-time settings (RUNTIME_FIELDS) may change."""
    preset = Args.preset
    for flag, value in zip(argv, argv[1:] + [None]):  # --preset X or --preset=X; the last one wins, as in tyro
        if flag.startswith("--preset="):
            preset = flag.partition("=")[2]
        elif flag == "--preset" and value is not None:
            preset = value
    if preset not in PRESETS:
        raise ValueError(f"--preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    args = cli(Args, argv, replace(Args(), preset=preset, **PRESETS[preset]))
    if args.resume is not None:  # an empty path is refused, not taken for "no --resume"
        ckpt = load_checkpoint(args.resume)
        known = {f for f in Args.__dataclass_fields__}
        unknown = set(ckpt["args"]) - known - RETIRED_FIELDS
        if unknown:
            raise ValueError(f"--resume: {args.resume} was written with settings this flowcritic.py does not have "
                             f"({', '.join(sorted(unknown))}): continue it with the version that wrote it")
        saved = Args(**{k: tuple(v) if isinstance(v, list) else v for k, v in ckpt["args"].items() if k in known})
        saved = replace(saved, run_dir=None, resume=args.resume)
        args = cli(Args, argv, saved)  # flags not given keep the run's values
        for k in known - RUNTIME_FIELDS:
            if getattr(args, k) != getattr(saved, k):
                raise ValueError(f"--resume continues a run as it was: --{k.replace('_', '-')} is "
                                 f"{getattr(saved, k)!r} in that run (got {getattr(args, k)!r}); start a new run instead")
    return args  # validated once, by train()


def main():
    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    try:
        summary = train(parse_args(sys.argv[1:]))
    except OtherRankFailed:
        sys.exit(1)
    except (ValueError, Diverged, OSError) as e:  # bad input (before any work), a diverged run, a full disk: one line
        if rank and not isinstance(e, OSError):
            sys.exit(1)  # torchrun: every rank has the same input and the same networks; rank 0 says it
        sys.exit(f"error: {e}")
    except RuntimeError as e:
        if world == 1:
            raise
        sys.exit(f"error: rank {rank}: a collective failed: another rank stopped ({str(e).splitlines()[0][:150]})")
    if int(os.environ.get("RANK", 0)) == 0:  # torchrun: one summary line
        print(json.dumps(summary))
    if "stopped_by" in summary:
        sys.exit(128 + signal.Signals[summary["stopped_by"]].value)


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # piped into `head`: end quietly, as Unix tools do
    main()
