"""Tests for FlowCritic: each equation against a brute-force version, env semantics against
Gymnasium itself, the Go2 model and deploy loop, the toy and the results scripts, and bad input to every program.

Run: python -m pytest -q test_flowcritic.py
"""
import copy
import csv
import dataclasses
import errno
import fcntl
import functools
import importlib.util
import json
import math
import os
import pathlib
import shlex
import signal
import subprocess
import sys
import tempfile
import time

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import envs
import flowcritic as fc
import go2_deploy
import toy

ROOT = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT / "results"))
import distribution  # noqa: E402  (results/: the scripts import their helpers as siblings)
import env_bench  # noqa: E402
import go2_adapt  # noqa: E402
import go2_eval  # noqa: E402  (the evaluation harness around go2_deploy's loop)
import grid  # noqa: E402

# The shipped policies are TorchScript by design (what robot-side loaders take, ONNX beside them), and the pinned
# torch deprecates torch.jit: its warnings are known, so the summary shows only new ones.
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.:DeprecationWarning")

DEPLOY = str(ROOT / "go2_deploy.py")
GO2_DIR = ROOT / "assets" / "go2"
GO2_LEGS = ("FL", "FR", "RL", "RR")

# The one tiny flowcritic.py configuration: 4 iterations of 4 x 32 Hopper steps in 512, two minibatches, one epoch,
# no evaluation. A test that needs another size or an evaluation passes it. bf16 off, not auto: a timing check must
# not decide between two runs compared bit for bit. In-process runs (tiny_args) start from Args' own defaults (the
# paper's learning rate 5e-4, no annealing, gradient clip 1.0), command-line runs (tiny_cli) from the cpu preset's
# (3e-4, annealed, 0.5): the fields TINY does not name in which the two differ.
TINY = dict(env="Hopper", num_envs=4, num_steps=32, num_minibatches=2, update_epochs=1, actor_hidden=(16, 16),
            critic_hidden=(16, 16), total_timesteps=512, eval_every=0, eval_episodes=2, threads=1, bf16="off")


def tiny_cli(**kw):
    """TINY (with kw's changes) as flowcritic.py flags; a value None leaves its flag out."""
    argv = []
    for k, v in {**TINY, **kw}.items():
        if v is not None:
            argv += [f"--{k.replace('_', '-')}", *(map(str, v) if isinstance(v, tuple) else [str(v)])]
    return argv


def tiny_args(run_dir, **kw):
    """TINY (with kw's changes) as the Args of an in-process fc.train()."""
    return fc.Args(**{**TINY, "run_dir": str(run_dir), **kw})


# Programs run as `python program argv...` would, each in a child forked from one process that has already
# imported their slow modules: a short run is mostly the program's start (importing torch takes 2-6 s of a
# core). The child runs the file as __main__ in its own folder, environment and argv, with its stdout and
# stderr (file descriptors: C-level writes count too) in files, and exits with the interpreter's code
# (SystemExit's, or 1 after a traceback) once the atexit handlers have run, skipping only the interpreter's
# teardown of its modules (~1 s with torch loaded); SIGALRM kills it past its timeout.
# Input: one line per batch, a JSON list of [program, argv, cwd, env, stdout file, stderr file, timeout s];
# output: one line, their exit codes. A batch runs as many at once as there are cores. No torch op runs
# before the fork, so each child starts its own threads.
_FORKED_MAIN = r"""
import atexit, json, os, runpy, signal, sys, traceback
import gymnasium, mujoco, numpy, torch

def child(program, argv, cwd, env, out, err, timeout):
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    os.dup2(os.open(os.devnull, os.O_RDONLY), 0)  # not this process's input, the list of cases
    for fd, path in ((1, out), (2, err)):
        os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
    sys.argv, sys.path[0] = [program, *argv], os.path.dirname(program)
    signal.alarm(timeout)
    try:
        runpy.run_path(program, run_name="__main__")
        code = 0
    except SystemExit as e:  # as the interpreter: None is 0, an int itself, anything else printed and 1
        code = e.code
        if not (code is None or isinstance(code, int)):
            print(code, file=sys.stderr)
            code = 1
    except BaseException:
        traceback.print_exc()
        code = 1
    atexit._run_exitfuncs()
    sys.stdout.flush(), sys.stderr.flush()
    os._exit(code or 0)

running = {}
def reap(codes):
    pid, status = os.wait()
    codes[running.pop(pid)] = os.waitstatus_to_exitcode(status)

for line in sys.stdin:
    cases, codes = json.loads(line), {}
    for i, case in enumerate(cases):
        if len(running) >= (os.cpu_count() or 1):
            reap(codes)
        pid = os.fork()
        if not pid:
            child(*case)
        running[pid] = i
    while running:
        reap(codes)
    print(json.dumps([codes[i] for i in range(len(cases))]), flush=True)
"""


@functools.cache
def _forked_main():
    return subprocess.Popen([sys.executable, "-c", _FORKED_MAIN], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)


def _run_forked(cases, timeout=300):
    """[(program, argv, cwd, env)] -> [CompletedProcess], run at once by _FORKED_MAIN's process."""
    server = _forked_main()
    with tempfile.TemporaryDirectory() as logs:
        io = [(os.path.join(logs, f"{i}.out"), os.path.join(logs, f"{i}.err")) for i in range(len(cases))]
        server.stdin.write(json.dumps([[str(prog), list(argv), str(cwd), dict(env), out, err, timeout]
                                        for (prog, argv, cwd, env), (out, err) in zip(cases, io)]) + "\n")
        server.stdin.flush()
        codes = json.loads(server.stdout.readline())
        return [subprocess.CompletedProcess([prog, *argv], code, open(out).read(), open(err).read())
                for (prog, argv, _, _), code, (out, err) in zip(cases, codes, io)]


def _python(program, *argv, cwd=ROOT, env=None, timeout=300):
    """`python program argv...` in cwd, by _run_forked."""
    return _run_forked([(program, argv, cwd, os.environ if env is None else env)], timeout)[0]


def _run(*argv, timeout=300):
    return _python(str(ROOT / "flowcritic.py"), *argv, timeout=timeout)


def _files(folder):
    """{name: bytes} of a folder's files, to check that nothing changed."""
    return {f: open(os.path.join(folder, f), "rb").read() for f in sorted(os.listdir(folder))}


# ===================================================================== flowcritic.py

# ---------------------------------------------------------------- equations against brute force

def _field(obs_dim=3, hidden=(32, 32), seed=0):
    torch.manual_seed(seed)
    return fc.VelocityField(obs_dim, hidden)


def test_velocity_field_split_first_layer_equals_concatenated_mlp():
    f = _field()
    obs, o, t = torch.randn(7, 3), torch.randn(7), torch.rand(7)
    torch.testing.assert_close(f.velocity(f.embed(obs), o[:, None], t[:, None]), f(obs, o, t))


def test_sample_returns_matches_explicit_euler_loop():
    f = _field()
    obs, eps = torch.randn(5, 3), torch.randn(5, 4)
    with torch.no_grad():
        z = fc.sample_returns(f, obs, eps, ode_steps=5, chunk=2)
        ref = torch.zeros(5, 4)
        for b in range(5):
            for i in range(4):
                o = eps[b, i].clone()
                for k in range(5):
                    o = o + 0.2 * f(obs[b : b + 1], o.view(1), torch.tensor([k * 0.2]))[0]
                ref[b, i] = o
    torch.testing.assert_close(z, ref, rtol=1e-5, atol=1e-5)


def test_fused_bf16_sampling_path_equals_plain_bf16_path():
    f = copy.deepcopy(_field(7, (64, 64, 64))).to(torch.bfloat16)
    obs, eps = torch.randn(300, 7), torch.randn(300, 10)
    with torch.inference_mode():
        fused = fc.sample_returns(f, obs, eps)  # oneDNN linear+ReLU (grad disabled), where the CPU has its bf16
    plain = fc.sample_returns(f, obs, eps).detach()  # grad enabled: plain linear, relu
    torch.testing.assert_close(fused, plain)


def test_truncated_mean_drops_the_m_largest():
    z = torch.randn(6, 10)
    for m in (0, 1, 3):
        ref = torch.tensor([np.mean(sorted(row.tolist())[: 10 - m]) for row in z], dtype=torch.float32)
        torch.testing.assert_close(fc.truncated_mean(z, m), ref)


def test_cov_and_weights_against_explicit_formula():
    z = torch.randn(4, 8, 10) + 2.0
    kappa = fc.coefficient_of_variation(z)
    zn = z.numpy()
    ref = np.sqrt(((zn - zn.mean(-1, keepdims=True)) ** 2).mean(-1)) / (np.abs(zn.mean(-1)) + 1e-8)
    np.testing.assert_allclose(kappa.numpy(), ref, rtol=1e-5)
    w = fc.cov_weights(kappa.reshape(-1), 0.1)
    raw = np.exp(-0.1 * ref.reshape(-1))
    np.testing.assert_allclose(w.numpy(), raw / raw.sum() * raw.size, rtol=1e-5)
    assert abs(w.sum().item() - 32) < 1e-3


def test_weight_spread_against_numpy():
    kappa = torch.rand(2048) ** 4 * 3  # mostly small CoVs, a tail of large ones
    w = fc.cov_weights(kappa, 0.1)
    got = fc.weight_spread(w, kappa)
    wn, kn = w.numpy().astype(np.float64), kappa.numpy().astype(np.float64)
    ref = dict(zip(fc.WEIGHT_STATS, [*np.percentile(wn, [5, 50, 95]), wn.min(), wn.max(), np.mean(np.abs(wn - 1) > 0.05),
                                     *np.percentile(kn, [50, 95])]))
    assert got.keys() == ref.keys()
    for k in ref:
        assert abs(got[k] - ref[k]) < 1e-5 * max(1, abs(ref[k])), (k, got[k], ref[k])
    none = fc.weight_spread(torch.ones(64), None)  # a baseline: w = 1, no CoV
    assert [none[k] for k in ("p5", "p50", "p95", "min", "max", "off_5pct")] == [1, 1, 1, 1, 1, 0]
    assert math.isnan(none["cov_p50"]) and math.isnan(none["cov_p95"])


def _brute_gae(r, v, nv, term, done, gamma, lam):
    T, N = r.shape
    adv = np.zeros((T, N))
    for n in range(N):
        for t in range(T):
            total, coef = 0.0, 1.0
            for l in range(t, T):
                delta = r[l, n] + gamma * (1 - term[l, n]) * nv[l, n] - v[l, n]
                total += coef * delta
                if done[l, n]:
                    break
                coef *= gamma * lam
            adv[t, n] = total
    return adv


def test_gae_against_explicit_sums_with_terminations_and_truncations():
    g = torch.Generator().manual_seed(0)
    T, N = 9, 5
    r, v, nv = torch.randn(T, N, generator=g), torch.randn(T, N, generator=g), torch.randn(T, N, generator=g)
    term = torch.rand(T, N, generator=g) < 0.15
    trunc = (torch.rand(T, N, generator=g) < 0.15) & ~term
    done = term | trunc
    adv = fc.gae(r, v, nv, term, done, 0.99, 0.95)
    ref = _brute_gae(r.numpy(), v.numpy(), nv.numpy(), term.numpy(), done.numpy(), 0.99, 0.95)
    np.testing.assert_allclose(adv.numpy(), ref, rtol=1e-5, atol=1e-5)


def test_distributional_return_target_is_eq15_with_shared_prior_samples():
    # z_hat_t = sum_l (gl)^l zeta_{t+l} + F(s_t, eps_t), zeta_t = r_t + g F(s_{t+1}, eps_{t+1}) - F(s_t, eps_t)
    g = torch.Generator().manual_seed(1)
    T, N, gamma, lam = 6, 3, 0.9, 0.8
    r = torch.randn(T, N, generator=g)
    F_s = torch.randn(T + 1, N, 1, generator=g)  # one prior sample per state, column k=0
    term = torch.zeros(T, N, dtype=torch.bool)
    term[3, 1] = True
    z_hat = fc.gae(r, F_s[:-1], F_s[1:], term, term, gamma, lam) + F_s[:-1]
    for n in range(N):
        for t in range(T):
            total, coef = 0.0, 1.0
            for l in range(t, T):
                zeta = r[l, n] + gamma * (0.0 if term[l, n] else F_s[l + 1, n, 0]) - F_s[l, n, 0]
                total += coef * zeta
                if term[l, n]:
                    break
                coef *= gamma * lam
            assert abs(z_hat[t, n, 0].item() - (total + F_s[t, n, 0].item())) < 1e-5
    # Without terminations and lambda = 1 the sum telescopes into the discounted return + bootstrap.
    z1 = fc.gae(r, F_s[:-1], F_s[1:], term & False, term & False, gamma, 1.0) + F_s[:-1]
    disc = sum(gamma**l * r[l] for l in range(T)) + gamma**T * F_s[T, :, 0]
    torch.testing.assert_close(z1[0, :, 0], disc, rtol=1e-5, atol=1e-5)


def _chain_targets(kind, bank, rewards_mu, rewards_sd, T, M, gamma, lam, g):
    """One iteration of a tabular distributional critic on a 3-state cycle s -> s+1 mod 3 with rewards
    N(mu_s, sd_s^2): `bank[s]` holds its return samples, bootstraps are draws from it, the new bank is the targets."""
    states = (torch.arange(T + 1)[:, None] % 3).expand(T + 1, M)
    F_s = torch.zeros(T + 1, M, 1)
    for s in range(3):
        at = states == s
        F_s[at] = bank[s][torch.randint(bank[s].numel(), (int(at.sum()),), generator=g)][:, None]
    r = rewards_mu[states[:-1]] + rewards_sd[states[:-1]] * torch.randn(T, M, generator=g)
    no = torch.zeros(T, M, dtype=torch.bool)
    if kind == "paper":  # Eq. 15, the prior sample of s_{t+1} shared by zeta_t and zeta_{t+1}, as FlowCritic.evaluate
        z = fc.gae(r, F_s[:-1], F_s[1:], no, no, gamma, lam) + F_s[:-1]
    else:
        z = fc.mixture_target(r, F_s[1:], no, no, gamma, lam)
    return [z[:, :, 0][states[:-1] == s] for s in range(3)]


def test_mixture_target_has_the_return_distribution_as_its_fixed_point_where_eq15_is_too_narrow():
    """A 3-state cycle with Gaussian rewards (known return distribution: Gaussian, var sum_k gamma^2k sd^2): the
    mixture target's spread against brute-force Monte-Carlo returns, in one step from exact bootstraps and at the
    fixed point of a tabular critic fed its own targets; Eq. 15's average is too narrow in both (issue 39)."""
    g = torch.Generator().manual_seed(0)
    gamma, lam, T, M = 0.9, 0.8, 12, 2000
    mu, sd = torch.tensor([1.0, 0.0, -0.5]), torch.tensor([0.5, 1.0, 0.2])
    # brute-force Monte-Carlo returns from each state (200 steps, gamma^200 ~ 1e-9)
    k = torch.arange(200)
    mc = [(gamma ** k * (mu[(s + k) % 3] + sd[(s + k) % 3] * torch.randn(20000, 200, generator=g))).sum(-1)
          for s in range(3)]
    true_sd = torch.tensor([(gamma ** (2 * k) * sd[(s + k) % 3] ** 2).sum().sqrt() for s in range(3)])
    torch.testing.assert_close(torch.stack([m.std() for m in mc]), true_sd, rtol=0.03, atol=0)
    # the horizon: P(n) = (1 - lam) lam^(n-1), the rollout's end taking the rest; rewards 1, bootstrap 0
    one, no = torch.ones(T, 20000), torch.zeros(T, 20000, dtype=torch.bool)
    n = torch.log1p(-(1 - gamma) * fc.mixture_target(one, torch.zeros(T, 20000, 1), no, no, gamma, lam)[0, :, 0]) \
        / math.log(gamma)
    hist = torch.bincount(n.round().long(), minlength=T + 1)[1:].float() / 20000
    want = torch.tensor([(1 - lam) * lam ** (i - 1) for i in range(1, T)] + [lam ** (T - 1)])
    torch.testing.assert_close(hist, want, atol=0.012, rtol=0)
    # one step from exact bootstraps (the Monte-Carlo returns themselves)
    ratio = {kind: torch.stack([z.std() for z in _chain_targets(kind, mc, mu, sd, T, M, gamma, lam, g)]) / true_sd
             for kind in ("paper", "mixture")}
    assert ((ratio["mixture"] - 1).abs() < 0.06).all(), ratio
    assert (ratio["paper"] < 0.85).all(), ratio
    # the fixed point: 25 iterations of a tabular critic whose bootstraps are its own previous targets
    for kind, lo, hi in (("mixture", 0.92, 1.08), ("paper", 0.0, 0.8)):
        bank = [torch.zeros(1) for _ in range(3)]
        for _ in range(25):
            bank = _chain_targets(kind, bank, mu, sd, T, M, gamma, lam, g)
        r = torch.stack([b.std() for b in bank]) / true_sd
        means = torch.stack([b.mean() for b in bank])
        assert ((r > lo) & (r < hi)).all(), (kind, r)
        torch.testing.assert_close(means, torch.stack([m.mean() for m in mc]), atol=0.1, rtol=0)


def test_mixture_target_stops_at_terminations_and_bootstraps_truncations():
    g = torch.Generator().manual_seed(3)
    T, N, gamma = 5, 4, 0.9
    r, nb = torch.randn(T, N, generator=g), torch.randn(T, N, 1, generator=g)
    term = torch.zeros(T, N, dtype=torch.bool)
    trunc = torch.zeros(T, N, dtype=torch.bool)
    term[2, 0], trunc[1, 1] = True, True
    z = fc.mixture_target(r, nb, term, term | trunc, gamma, 1.0)  # lam 1: the return to the episode's or rollout's end
    assert abs(z[0, 0, 0] - (r[0, 0] + gamma * r[1, 0] + gamma**2 * r[2, 0])) < 1e-5  # terminated: no bootstrap
    assert abs(z[0, 1, 0] - (r[0, 1] + gamma * r[1, 1] + gamma**2 * nb[1, 1, 0])) < 1e-5  # truncated: final state's
    assert abs(z[0, 2, 0] - (sum(gamma**l * r[l, 2] for l in range(T)) + gamma**T * nb[-1, 2, 0])) < 1e-5
    torch.testing.assert_close(fc.mixture_target(r, nb, term, term | trunc, gamma, 0.0),
                               r[..., None] + gamma * (~term)[..., None] * nb)  # lam 0: one-step TD


def test_split_bootstrap_uses_true_final_state_on_truncation():
    T, N = 3, 2
    x = torch.arange((T + 1) * N + 1, dtype=torch.float32) * 10  # last row: final state of a truncation
    trunc_idx = torch.tensor([1 * N + 0])  # env 0 truncated at t = 1
    cur, nxt = fc.split_bootstrap(x, T, N, trunc_idx)
    assert cur.tolist() == [[0, 10], [20, 30], [40, 50]]
    assert nxt.tolist() == [[20, 30], [80, 50], [60, 70]]


def test_flow_path_and_clipped_flow_matching_loss():
    eps, z, t = torch.randn(50), torch.randn(50), torch.rand(50)
    o, u = fc.flow_path(eps, z, t)
    torch.testing.assert_close(o, (1 - t) * eps + t * z)
    torch.testing.assert_close(u, z - eps)
    v_new, v_old = torch.randn(50), torch.randn(50)
    ref = []
    for i in range(50):
        clipped = v_old[i] + min(max(v_new[i] - v_old[i], -0.2), 0.2)
        ref.append(max((v_new[i] - u[i]) ** 2, (clipped - u[i]) ** 2))
    torch.testing.assert_close(fc.flow_matching_loss(v_new, v_old, u, 0.2), torch.stack(ref).mean())
    torch.testing.assert_close(fc.flow_matching_loss(v_new, v_old, u, None), ((v_new - u) ** 2).mean())
    # A step that moves v_new far past the clip range towards u gets no gradient (as PPO's value clip).
    v_new = (v_old + 1.0).requires_grad_()
    fc.flow_matching_loss(v_new, v_old, v_old + 2.0, 0.2).backward()
    assert torch.all(v_new.grad == 0)
    # A step away from u keeps the full gradient back towards it.
    v_new2 = (v_old + 1.0).requires_grad_()
    fc.flow_matching_loss(v_new2, v_old, v_old - 2.0, 0.2).backward()
    torch.testing.assert_close(v_new2.grad, 2 * (v_new2 - (v_old - 2.0)).detach() / 50)


def test_weighted_ppo_loss_against_explicit_sum():
    lr, adv, w = torch.randn(20) * 0.3, torch.randn(20), torch.rand(20) * 2
    ref = 0.0
    for i in range(20):
        rho = math.exp(float(lr[i]))
        ref += w[i] * min(rho * adv[i], min(max(rho, 0.8), 1.2) * adv[i])
    torch.testing.assert_close(fc.weighted_ppo_loss(lr, adv, w, 0.2), -ref / 20)


def test_quantile_huber_loss_against_explicit_loops():
    q, tgt = torch.randn(3, 5), torch.randn(3, 4)
    ref = 0.0
    for b in range(3):
        for i in range(5):
            tau = (i + 0.5) / 5
            for j in range(4):
                u = float(tgt[b, j] - q[b, i])
                h = 0.5 * u * u if abs(u) <= 1 else abs(u) - 0.5
                ref += abs(tau - (u < 0)) * h
    # QR-DQN: sum over predicted quantiles, mean over target samples and the batch
    assert abs(fc.quantile_huber_loss(q, tgt, 1.0).item() - ref / (3 * 4)) < 1e-5


def test_normalizer_running_stats_match_numpy():
    norm = fc.Normalizer(3)
    chunks = [torch.randn(40, 3) * 3 + 1 for _ in range(4)]
    for c in chunks:
        norm.update(c)
    allx = torch.cat(chunks).numpy()
    np.testing.assert_allclose(norm.mean.numpy(), allx.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(norm.var.numpy(), allx.var(0), rtol=1e-3)


def test_flow_field_fits_bimodal_return_distribution_better_than_gaussian():
    torch.manual_seed(0)
    f = fc.VelocityField(1, (64, 64, 64))
    opt = torch.optim.Adam(f.parameters(), lr=1e-3)

    def sample_truth(n):
        return torch.where(torch.rand(n) < 0.5, torch.randn(n) * 0.3 - 2.0, torch.randn(n) * 0.3 + 2.0)

    obs = torch.ones(512, 1)
    for _ in range(2000):
        z = sample_truth(512)
        eps, t = torch.randn(512), torch.rand(512)
        o, u = fc.flow_path(eps, z, t)
        loss = fc.flow_matching_loss(f(obs, o, t), None, u, None)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        z = fc.sample_returns(f, torch.ones(1, 1), torch.randn(1, 4000), ode_steps=5)[0]
    truth = sample_truth(4000)
    w1_flow = (z.sort().values - truth.sort().values).abs().mean().item()
    gauss = torch.randn(4000) * truth.std() + truth.mean()  # the best Gaussian (moment-matched)
    w1_gauss = (gauss.sort().values - truth.sort().values).abs().mean().item()
    # 5 Euler steps blur the two modes a little (W1 ~0.2 here, ~0.08 with 20 steps); the
    # moment-matched Gaussian is ~0.87 away.
    assert w1_flow < 0.35, w1_flow
    assert w1_flow < 0.4 * w1_gauss, (w1_flow, w1_gauss)
    # bf16 sampling keeps V_trunc and CoV close to fp32 on this trained field
    with torch.no_grad():
        obs, eps = torch.ones(64, 1), torch.randn(64, 10)
        z32 = fc.sample_returns(f, obs, eps)
        z16 = fc.sample_returns(copy.deepcopy(f).to(torch.bfloat16), obs, eps)
    # (the mean of this distribution is ~0, where CoV itself is ill-conditioned, so compare samples and sigma)
    # bf16's unit roundoff u = 2^-8 on |z| ~ 2, 20 roundings (5 Euler steps x 4 layers) as a random walk: sqrt(20) u|z|
    tol = 20**0.5 * 2**-8 * z32.abs().mean()
    # Means, not maxima: the few samples near the saddle between the modes amplify rounding, by CPU-specific amounts.
    assert (z32 - z16).abs().mean() < tol
    assert (fc.truncated_mean(z32, 1) - fc.truncated_mean(z16, 1)).abs().mean() < tol
    assert (z32.std(-1) - z16.std(-1)).abs().mean() < tol


# ---------------------------------------------------------------- critics

def test_flow_critic_evaluate_and_loss_wiring():
    args = dataclasses.replace(fc.Args(), critic_hidden=(16, 16), n_samples=6, trunc_m=2, bf16="off")
    critic, obs = fc.FlowCritic(3, args), torch.randn(5, 3)
    torch.manual_seed(0)
    v, boot, kappa = critic.evaluate(obs)
    torch.manual_seed(0)
    with torch.no_grad():
        z = fc.sample_returns(critic.field, obs, torch.randn(5, 6), args.ode_steps)
    torch.testing.assert_close(boot, z[:, :1])  # the target's single sample is one of the n (Eq. 14-15)
    torch.testing.assert_close(v, torch.tensor([sorted(row)[:4] for row in z.tolist()]).mean(-1))
    torch.testing.assert_close(kappa, z.std(-1, unbiased=False) / z.mean(-1).abs())
    # the clipped loss compares against the field as it was at begin_update (Eq. 18-20)
    critic.begin_update()
    old = copy.deepcopy(critic.field)
    with torch.no_grad():
        critic.field.net[-1].bias += 1.0  # moves every velocity by 1 > delta
    target = torch.randn(5, 1)
    for vclip in (True, False):
        critic.args = dataclasses.replace(args, vclip=vclip)
        torch.manual_seed(1)
        got = critic.loss(obs, target)
        torch.manual_seed(1)
        eps, t = torch.randn(5), torch.rand(5)
        o, u = fc.flow_path(eps, target[:, 0], t)
        v_new, v_old = critic.field(obs, o, t), old(obs, o, t)
        want = torch.max((v_new - u) ** 2, (v_old + (v_new - v_old).clamp(-0.2, 0.2) - u) ** 2) if vclip else (v_new - u) ** 2
        torch.testing.assert_close(got, want.mean())


class _GaussianVelocity(torch.nn.Module):
    """The exact marginal velocity E[z - eps | o^t = o] of the linear path from N(0, 1) to N(mu, s^2), per state
    obs = [mu, s]: the field a perfectly trained f_theta would be, with sample_returns' embed / velocity interface."""

    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(1, 1))  # sample_returns reads the field's dtype from net[0]

    def embed(self, obs):
        return obs

    def velocity(self, h, o, t):
        mu, s, o = h[:, 0], h[:, 1], o[:, 0]
        return mu + (t * s**2 - (1 - t)) / ((1 - t) ** 2 + t**2 * s**2) * (o - t * mu)


def test_sampler_resolves_a_narrow_gaussian_only_standardised_or_with_many_steps():
    """Issue 39's cause 2 with the exact velocity of a narrow Gaussian target N(2.5, 0.087^2): 5 Euler steps from
    N(0, 1) give ~0.32 of its std, 100 give ~0.95; the standardised flow (--flow-scale: the field models
    (z - loc) / scale, here N(0, 1)) with Heun's 5 steps gives ~1 and maps back to the target's mean and std."""
    field, eps = _GaussianVelocity(), torch.randn(1, 20000, generator=torch.Generator().manual_seed(0))
    narrow, unit = torch.tensor([[2.5, 0.087]]), torch.tensor([[0.0, 1.0]])
    ratio = lambda z, s: (z.std() / s).item()
    with torch.no_grad():
        euler = {k: ratio(fc.sample_returns(field, narrow, eps, k), 0.087) for k in (5, 20, 100)}
        heun_narrow = ratio(fc.sample_returns(field, narrow, eps, 5, solver="heun"), 0.087)
        std_euler = ratio(fc.sample_returns(field, unit, eps, 5), 1.0)
    assert 0.28 < euler[5] < 0.36 and 0.74 < euler[20] < 0.81 and 0.93 < euler[100] < 0.97, euler
    assert 0.74 < std_euler < 0.80  # standardised alone: 5 Euler steps resolve a unit spread to ~0.77
    assert not 0.8 < heun_narrow < 1.25, heun_narrow  # Heun alone does not either (stiff near t = 1: ~1.45)
    args = dataclasses.replace(fc.Args(), critic_hidden=(8,), flow_scale=True, ode_solver="heun", bf16="off")
    critic = fc.FlowCritic(2, args)
    critic.field = _GaussianVelocity()
    critic.loc.fill_(2.5), critic.scale.fill_(0.087)
    with torch.no_grad():
        z = critic.sample(unit, eps)  # the field's N(0, 1), mapped back
    assert abs(ratio(z, 0.087) - 1) < 0.03 and abs(z.mean().item() - 2.5) < 0.01, (ratio(z, 0.087), z.mean())
    # the Heun step against an explicit loop, on a real field
    f, obs, eps = _field(), torch.randn(3, 3), torch.randn(3, 2)
    with torch.no_grad():
        ref = eps.clone()
        for k in range(4):
            t0, t1 = torch.full((3, 2), k / 4), torch.full((3, 2), (k + 1) / 4)
            vel = lambda o, t: torch.stack([f(obs, o[:, i], t[:, i]) for i in range(2)], 1)
            v0 = vel(ref, t0)
            ref = ref + 0.25 * 0.5 * (v0 + vel(ref + 0.25 * v0, t1))
        torch.testing.assert_close(fc.sample_returns(f, obs, eps, 4, solver="heun"), ref, rtol=1e-5, atol=1e-5)


def test_standardised_flow_learns_in_its_units_and_keeps_the_trust_region_in_return_units():
    args = dataclasses.replace(fc.Args(), critic_hidden=(16, 16), flow_scale=True, bf16="off")
    critic, plain = fc.FlowCritic(3, args), fc.FlowCritic(3, dataclasses.replace(args, flow_scale=False))
    plain.field.load_state_dict(critic.field.state_dict())
    assert set(critic.state_dict()) == {*plain.state_dict(), "loc", "scale", "count"}  # saved in the checkpoint
    assert set(plain.state_dict()) == {f"field.{k}" for k in plain.field.state_dict()}  # the default: as before
    z_hat, values = 3 + 0.1 * torch.randn(64), 3 + 0.05 * torch.randn(64)
    critic.update_scale(z_hat, values)  # the first call sets them, later ones average
    torch.testing.assert_close((critic.loc, critic.scale), (z_hat.mean(), (z_hat - values).std()))
    critic.update_scale(z_hat + 1, values + 1, rate=0.05)
    torch.testing.assert_close(critic.loc, z_hat.mean() + 0.5)  # 1 / (count + 1) = 1/2 > rate
    obs, target = torch.randn(64, 3), z_hat[:, None]
    for c in (critic, plain):
        c.begin_update()
        with torch.no_grad():
            c.field.net[-1].bias += 1.0
    torch.manual_seed(1)
    got = critic.loss(obs, target)
    plain.args = dataclasses.replace(plain.args, vclip_delta=args.vclip_delta / critic.scale.item())
    torch.manual_seed(1)
    want = plain.loss(obs, (target - critic.loc) / critic.scale)
    torch.testing.assert_close(got, want)


def test_ensemble_min_mean_and_quantile_columns():
    args = dataclasses.replace(fc.Args(), critic_hidden=(8,))
    obs = torch.randn(6, 4)
    for reduce in ("mean", "min"):
        c = fc.EnsembleCritic(4, args, k=3, reduce=reduce)
        v, boot, kappa = c.evaluate(obs)
        with torch.no_grad():
            each = torch.cat([net(obs) for net in c.nets], -1)
        torch.testing.assert_close(v, each.mean(-1) if reduce == "mean" else each.min(-1).values)
        assert kappa is None and boot.shape == (6, 1)
        target = torch.randn(6, 1)
        torch.testing.assert_close(c.loss(obs, target), ((each - target) ** 2).mean())
    q = fc.QuantileCritic(4, dataclasses.replace(args, n_quantiles=7))
    v, boot, _ = q.evaluate(obs)
    assert boot.shape == (6, 7)
    torch.testing.assert_close(v, boot.mean(-1))  # each quantile column gets its own lambda-return target


@pytest.mark.parametrize("critic", ["flow", "mse", "avc", "cve", "qd"])
def test_every_critic_runs_end_to_end(critic, tmp_path):
    p = _run(*tiny_cli(critic=critic, eval_every=512, run_dir=tmp_path))  # evaluated at its start and its end
    assert p.returncode == 0, p.stderr[-2000:]
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["critic"] == critic and summary["global_step"] == 512
    assert json.load(open(tmp_path / "summary.json")) == summary
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "policy.pt").exists()


# ---------------------------------------------------------------- train() wiring against brute force

def test_calibrated_variant_stays_off_the_default_path_and_trains_saves_and_resumes(tmp_path, monkeypatch):
    """--target mixture, --flow-scale and --ode-solver heun are labelled variants: a default run never reaches
    their code (its checkpoints are bit-identical to those before they existed, checked at their introduction);
    with them a run trains, keeps loc / scale in its checkpoint and continues them on --resume."""
    def never(*a, **kw):
        raise AssertionError("a variant's code on the default path")

    sample_returns = fc.sample_returns
    with monkeypatch.context() as m:
        m.setattr(fc, "mixture_target", never)
        m.setattr(fc.FlowCritic, "update_scale", never)
        m.setattr(fc, "sample_returns", lambda *a, solver="euler", **kw: sample_returns(*a, **kw) if solver == "euler"
                  else never())
        fc.train(tiny_args(tmp_path / "paper"), quiet=True)
    assert "loc" not in torch.load(tmp_path / "paper" / "checkpoint.pt", weights_only=True)["critic"]
    run = tmp_path / "calibrated"
    s = fc.train(tiny_args(run, target="mixture", flow_scale=True, ode_solver="heun", total_timesteps=256), quiet=True)
    critic = torch.load(run / "checkpoint.pt", weights_only=True)["critic"]
    assert s["global_step"] == 256 and critic["count"] == 2 and 0 < critic["scale"] < 100 and critic["scale"] != 1
    fc.train(fc.parse_args(["--resume", str(run / "checkpoint.pt"), "--total-timesteps", "512"]), quiet=True)
    resumed = torch.load(run / "checkpoint.pt", weights_only=True)
    assert resumed["critic"]["count"] == 4 and resumed["args"]["target"] == "mixture"


class _OracleCritic(torch.nn.Module):
    """Known functions of the state stand in for the critic: V, two bootstrap columns, and kappa."""

    def __init__(self):
        super().__init__()
        self.p = torch.nn.Parameter(torch.zeros(1))
        self.calls = []
        self.bf16, self.vclip_frac = False, torch.tensor(0.0)

    @staticmethod
    def of(s):
        return 0.1 * s.sum(-1), torch.stack([torch.sin(s[:, 0]), torch.cos(s[:, 1])], -1), s[:, 2].abs()

    def evaluate(self, obs):
        return self.of(obs)

    def begin_update(self):
        pass

    def loss(self, obs, target):
        self.calls.append((obs.clone(), target.clone()))
        return (self.p ** 2).sum()


class _Recorder:
    def __init__(self, env):
        self.env, self.steps = env, []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self):
        obs = self.env.reset()
        self.first = self.env.critic_obs().clone()
        return obs

    def step(self, action):
        out = self.env.step(action)
        self.steps.append((self.env.critic_obs().clone(), out[1].clone(), out[2].clone(), out[3].clone(),
                           out[4]["final_critic_obs"].clone()))
        return out


def test_one_iteration_of_train_against_brute_force(tmp_path, monkeypatch):
    """States vs trunc_idx, V(true final state) on time limits, GAE and the per-column targets,
    kappa[:batch] -> weights, and minibatch alignment of targets, weights and advantages."""
    N, T, gamma, lam, alpha = 3, 12, 0.9, 0.8, 0.5
    oracle, rec, pg_calls = _OracleCritic(), [], []
    real_make, real_pg = envs.make, fc.weighted_ppo_loss
    monkeypatch.setattr(envs.Hopper, "max_episode_steps", 5)  # time limits inside the rollout
    monkeypatch.setattr(fc, "make_critic", lambda d, a: oracle)
    monkeypatch.setattr(fc.envs, "make", lambda *a, **k: rec.append(_Recorder(real_make(*a, **k))) or rec[-1])
    monkeypatch.setattr(fc, "weighted_ppo_loss", lambda lr, adv, w, c: pg_calls.append((adv, w)) or real_pg(lr, adv, w, c))
    fc.train(tiny_args(tmp_path, num_envs=N, num_steps=T, num_minibatches=4, update_epochs=2, gamma=gamma,
                        gae_lambda=lam, cov_alpha=alpha, norm_obs=False, scale_rewards=False, total_timesteps=N * T),
             quiet=True)
    env = rec[0]
    S = [env.first] + [st[0] for st in env.steps]
    assert any(st[3].any() for st in env.steps), "the test needs a time limit inside the rollout"
    adv, tgt = np.zeros((T, N)), np.zeros((T, N, 2))
    for n in range(N):
        a_next, t_next = 0.0, np.zeros(2)
        for t in reversed(range(T)):
            s = S[t][n : n + 1]
            r, term, trunc = (x[n] for x in env.steps[t][1:4])
            final = env.steps[t][4][n : n + 1]
            nxt = final if (trunc and not term) else S[t + 1][n : n + 1]
            v, b, _ = oracle.of(s)
            v2, b2, _ = oracle.of(nxt)
            not_term, not_done = 1.0 - float(term), 1.0 - float(term or trunc)
            a_next = float(r) + gamma * not_term * float(v2) - float(v) + gamma * lam * not_done * a_next
            t_next = float(r) + gamma * not_term * b2[0].numpy() - b[0].numpy() + gamma * lam * not_done * t_next
            adv[t, n], tgt[t, n] = a_next, t_next + b[0].numpy()
    kappa = np.array([[float(oracle.of(S[t][n : n + 1])[2]) for n in range(N)] for t in range(T)])
    w = np.exp(-alpha * kappa)
    w *= w.size / w.sum()
    assert len(oracle.calls) == len(pg_calls) == 8
    for (obs, target), (mb_adv, mb_w) in zip(oracle.calls, pg_calls):
        idx = [next((t, n) for t in range(T) for n in range(N) if torch.equal(S[t][n], o)) for o in obs]
        a = np.array([adv[i] for i in idx])
        np.testing.assert_allclose(target.numpy(), np.array([tgt[i] for i in idx]), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(mb_w.numpy(), np.array([w[i] for i in idx]), rtol=1e-5)
        np.testing.assert_allclose(mb_adv.numpy(), (a - a.mean()) / (a.std(ddof=1) + 1e-8), rtol=1e-3, atol=1e-4)


def test_critic_warmup_keeps_the_actor_while_the_critic_learns(tmp_path):
    runs = {"w1": dict(critic_warmup=1, total_timesteps=128), "w2": dict(critic_warmup=2, total_timesteps=256),
            "w0": dict(critic_warmup=0, total_timesteps=256)}
    ck = {}
    for name, kw in runs.items():
        fc.train(tiny_args(tmp_path / name, **kw), quiet=True)
        ck[name] = torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)
    same = lambda a, b, part: all(torch.equal(a[part][k], b[part][k]) for k in a[part])
    assert same(ck["w1"], ck["w2"], "actor")  # frozen through both iterations: still the initial actor
    assert same(ck["w1"], ck["w2"], "obs_norm") and not same(ck["w2"], ck["w0"], "obs_norm")  # and its normaliser
    assert not same(ck["w1"], ck["w2"], "cobs_norm")  # the critic's normaliser learns with it
    assert not same(ck["w2"], ck["w0"], "actor")  # without warm-up the same run moves it
    assert not same(ck["w1"], ck["w2"], "critic")  # the critic learned in the second iteration


def test_init_from_starts_as_the_source_policy(tmp_path):
    """--init-from: a checkpoint gives actor, critic and normalisers; an exported policy the actor mean and
    normaliser; extra (history) observation columns start with zero weight, so the policy is the source's."""
    fc.train(tiny_args(tmp_path / "src", total_timesteps=256), quiet=True)
    ckpt, x = torch.load(tmp_path / "src" / "checkpoint.pt", weights_only=True), torch.randn(5, 11) * 3
    src_actor, src_norm = fc.Actor(11, 3, (16, 16)), fc.Normalizer(11)
    src_actor.load_state_dict(ckpt["actor"])
    src_norm.load_state_dict(ckpt["obs_norm"])
    assert not torch.allclose(src_norm.mean, torch.zeros(11))  # the check below is not vacuous
    for path in (tmp_path / "src" / "checkpoint.pt", tmp_path / "src" / "policy.pt"):
        src = fc.load_init(str(path))
        assert src["critic_kind"] == ("flow" if path.name == "checkpoint.pt" else None)
        for k in (1, 3):
            actor, norm = fc.Actor(11 * k, 3, (16, 16), init_std=0.3), fc.Normalizer(11 * k)
            fc.init_actor(src, actor, norm)
            older = torch.randn(5, 11 * (k - 1)) * 3  # other values in the older frames change nothing
            with torch.no_grad():
                torch.testing.assert_close(actor.mean(norm(torch.cat([x, older], 1))), src_actor.mean(src_norm(x)))
            torch.testing.assert_close(actor.logstd.exp(), torch.full((3,), 0.3))
    with pytest.raises(ValueError, match="widths must match"):
        fc.init_actor(src, fc.Actor(11, 3, (32, 16)), fc.Normalizer(11))
    with pytest.raises(ValueError, match="copies"):
        fc.init_actor(src, fc.Actor(12, 3, (16, 16)), fc.Normalizer(12))
    s = fc.train(tiny_args(tmp_path / "ft", init_from=str(tmp_path / "src" / "checkpoint.pt"), total_timesteps=128),
                 quiet=True)  # the whole path; the new run starts at step 0
    assert s["global_step"] == 128
    ft = torch.load(tmp_path / "ft" / "checkpoint.pt", weights_only=True)
    # the critic came with the reward scale its values are in: the new run's statistics continue the source's
    assert ft["reward_scaler"]["count"] == ckpt["reward_scaler"]["count"] + 128


@pytest.mark.parametrize("symmetry, epochs, seeds, bound", [
    ({"mirror_coef": 100.0}, 10, (1,), 0.6),  # measured: 0.64-0.68 against 1.55
    # a weaker pull, through the advantages, that varies by seed (0.62-0.97 of plain on seeds 1-20, mean 0.77, AMD
    # EPYC): the mean of three seeds, whose spread (~0.05) puts 0.9 ~2.6 spreads away on a CPU whose other float
    # rounding draws other trajectories
    ({"mirror_augment": True}, 30, (1, 2, 3), 0.9)])
def test_mirror_loss_and_augmentation_make_the_actor_symmetric(tmp_path, symmetry, epochs, seeds, bound):
    env = envs.make("Go2", num_envs=64, seed=3, history=2)
    index, sign, a_index, a_sign = (torch.as_tensor(m) for m in env.mirror_maps())
    obs = env.reset()
    for _ in range(5):
        obs, *_ = env.step(torch.randn(64, 12) * 0.3)
    asym = {"plain": 0.0, "symmetric": 0.0}  # mean |mu(M s) - M mu(s)| / mean |mu(s)| on states no run trained on
    for seed in seeds:
        for name, kw in (("plain", {}), ("symmetric", symmetry)):
            run = tmp_path / f"{name}{seed}"
            fc.train(tiny_args(run, env="Go2", env_kwargs='{"history": 2}', num_envs=8, num_steps=16, seed=seed,
                                update_epochs=epochs, learning_rate=3e-3, max_grad_norm=100.0, **kw), quiet=True)
            policy = torch.jit.load(str(run / "policy.pt"))
            with torch.no_grad():
                mu = policy(obs)
                asym[name] += ((policy(obs[:, index] * sign.float()) - mu[:, a_index] * a_sign.float()).abs().mean()
                               / mu.abs().mean()).item() / len(seeds)
    assert asym["symmetric"] < bound * asym["plain"], asym


def test_task_metrics_are_logged_and_printed(tmp_path, capsys):
    fc.train(tiny_args(tmp_path, env="Go2Stairs", num_envs=2, num_steps=8, total_timesteps=32))
    line = [s for s in capsys.readouterr().out.splitlines() if s.startswith("iter 2/2")][0]
    assert " terrain_level " in line and " stairs_rise " in line
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    levels = [e.value for e in events.Scalars("env/terrain_level")]
    assert len(levels) == 2 and all(0 <= v <= envs.STAIRS_LEVELS - 1 for v in levels)


def test_flowcritic_improves_return_on_hopper(tmp_path):
    # ~30 s: 41k steps of Hopper at the cpu preset. The untrained mean action falls within ~130 reward
    # (evaluation) and training episodes of the random policy end at ~20.
    p = _run("--env", "Hopper", "--total-timesteps", "40960", "--eval-every", "20480", "--threads", "1",
             "--run-dir", str(tmp_path))
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.strip().splitlines()
    early = np.nanmean([float(l.split(" return ")[1].split()[0]) for l in lines[:8]
                        if " return " in l and " return - " not in l])
    summary = json.loads(lines[-1])
    assert summary["episodic_return"] > 2 * early, (early, summary)
    (s0, first), (s1, final) = summary["eval_curve"][0], summary["eval_curve"][-1]
    assert (s0, s1) == (0, 40960) and final > 1.5 * first, summary["eval_curve"]


# ---------------------------------------------------------------- runs: resume, signals, divergence, a full disk

def _assert_policy_is_the_checkpoints_actor(path, ckpt, hidden):
    """An exported Hopper policy (11 observations, 3 actions) computes the checkpoint's actor mean; its metadata."""
    policy, meta = fc.load_policy(str(path))
    actor, norm = fc.Actor(11, 3, hidden), fc.Normalizer(11)
    actor.load_state_dict(ckpt["actor"])
    norm.load_state_dict(ckpt["obs_norm"])
    obs = torch.randn(4, 11) * 3
    with torch.no_grad():
        torch.testing.assert_close(policy(obs), actor.mean(norm(obs)))
    return meta


def test_every_critic_starts_from_the_same_actor_whatever_bf16_auto_measures(tmp_path):
    # --bf16 auto times the return sampling on random data at start-up; its draws must not come from the run's
    # generator, or a FlowCritic and a PPO run of one seed would start from different actors.
    first = {}
    for critic, bf16 in (("flow", "auto"), ("flow", "off"), ("mse", "auto"), ("qd", "off")):
        # --critic-warmup 1: the actor does not move in the one iteration, so the checkpoint holds the initial one
        fc.train(tiny_args(tmp_path / f"{critic}_{bf16}", critic=critic, bf16=bf16, total_timesteps=128,
                           critic_warmup=1), quiet=True)
        first[critic, bf16] = torch.load(tmp_path / f"{critic}_{bf16}" / "checkpoint.pt", weights_only=True)["actor"]
    ref = first["mse", "auto"]
    for key, actor in first.items():
        assert all(torch.equal(actor[k], ref[k]) for k in ref), key


def test_two_go2_runs_of_one_command_and_seed_give_the_same_checkpoint(tmp_path):
    # randomisation draws, clutter layout, history, mirror augmentation: one generator per task, seeded
    kw = dict(env="Go2Clutter", num_envs=8, num_steps=16, total_timesteps=256, env_kwargs='{"history": 3}',
              mirror_augment=True)
    for name in ("a", "b"):
        fc.train(tiny_args(tmp_path / name, **kw), quiet=True)
    a, b = (torch.load(tmp_path / n / "checkpoint.pt", weights_only=False) for n in ("a", "b"))

    def same(x, y, where):
        if isinstance(x, dict):
            assert x.keys() == y.keys(), where
            return all(same(x[k], y[k], f"{where}/{k}") for k in x)
        if isinstance(x, (list, tuple)):
            return len(x) == len(y) and all(same(u, v, f"{where}[{i}]") for i, (u, v) in enumerate(zip(x, y)))
        assert torch.equal(x, y) if torch.is_tensor(x) else x == y, where
        return True

    for part in ("actor", "critic", "obs_norm", "cobs_norm", "actor_opt", "critic_opt", "reward_scaler", "torch_rng",
                 "history", "env_curriculum"):
        same(a[part], b[part], part)


def test_a_resume_that_changes_the_length_re_bases_the_annealed_learning_rate(tmp_path):
    lr = lambda: torch.load(tmp_path / "checkpoint.pt", weights_only=True)["actor_opt"]["param_groups"][0]["lr"]
    fc.train(tiny_args(tmp_path, anneal_lr=True, learning_rate=1e-3, total_timesteps=256), quiet=True)
    assert abs(lr() - 1e-3 * (1 - 1 / 2)) < 1e-12  # iteration 2 of 2: CleanRL's line
    # 2 iterations more: from 5e-4 at iteration 2 to 0 after iteration 4, not back up to 1e-3 * (1 - 2/4)
    s = fc.train(fc.parse_args(["--resume", str(tmp_path / "checkpoint.pt"), "--total-timesteps", "512"]), quiet=True)
    assert s["global_step"] == 512 and abs(lr() - 5e-4 * 1 / 3) < 1e-12, lr()
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert ckpt["lr_rebase"] == (2, 5e-4) and s["resumed"] is True and "commit" in s and "clean" in s
    # the same length again: the re-based line goes on (the checkpoint keeps it), no jump either
    fc.train(fc.parse_args(["--resume", str(tmp_path / "checkpoint.pt"), "--total-timesteps", "768"]), quiet=True)
    assert abs(lr() - 5e-4 / 3 * 1 / 3) < 1e-12, lr()


def test_resume_continues_and_export_matches_actor(tmp_path):
    p = _run(*tiny_cli(total_timesteps=256, run_dir=tmp_path))
    assert p.returncode == 0, p.stderr[-2000:]
    p = _run("--resume", str(tmp_path / "checkpoint.pt"), "--total-timesteps", "512")
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout.strip().splitlines()[-1])["global_step"] == 512
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert ckpt["global_step"] == 512
    meta = _assert_policy_is_the_checkpoints_actor(tmp_path / "policy.pt", ckpt, (16, 16))
    assert meta["format"] == "flowcritic-policy/1" and meta["obs_dim"] == 11 and meta["act_dim"] == 3


def test_export_survives_an_edit_of_flowcritic_py_under_a_running_training(tmp_path):
    # TorchScript reads a class's source from the file at its first compile (without the early compile, lines added
    # above the class after the import make the export fail); a training compiles the export at its start
    src = (ROOT / "flowcritic.py").read_text()
    path = tmp_path / "flowcritic_copy.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    actor, norm = mod.Actor(11, 3, (16, 16)), mod.Normalizer(11)
    mod.script_policy(actor, norm)  # as a run does at its start
    for lines in (2, 5, 40):  # every edit moves the class: TorchScript would read other lines as its source
        path.write_text("# an edit\n" * lines + src)
        with torch.no_grad():
            actor.mean[0].weight.add_(0.1)  # the export holds the weights of its own moment
        norm.update(torch.randn(64, 11) * lines)
        mod.export_policy(str(tmp_path / f"p{lines}.pt"), actor, norm, {"format": "flowcritic-policy/1"})
        policy, _ = fc.load_policy(str(tmp_path / f"p{lines}.pt"))
        obs = torch.randn(4, 11)
        with torch.no_grad():
            torch.testing.assert_close(policy(obs), actor.mean(norm(obs)))


def test_corrupt_resume_file_is_refused(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    p = _run("--resume", str(bad), timeout=60)
    assert p.returncode != 0 and "Traceback" not in p.stderr
    assert "is not a checkpoint written by flowcritic.py" in p.stderr


def test_fresh_run_refuses_a_folder_that_holds_a_run(tmp_path):
    assert _run(*tiny_cli(total_timesteps=128, run_dir=tmp_path)).returncode == 0
    before = _files(tmp_path)
    p = _run(*tiny_cli(total_timesteps=128, run_dir=tmp_path, seed=2))
    assert p.returncode != 0 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "already holds a run" in p.stderr and "--resume" in p.stderr
    assert _files(tmp_path) == before
    dead = tmp_path / "dead"  # a run stopped before its first checkpoint: only its TensorBoard log
    dead.mkdir()
    (dead / "events.out.tfevents.1.vm.1.0").write_bytes(b"a log")
    p = _run(*tiny_cli(total_timesteps=128, run_dir=dead))
    assert p.returncode != 0 and p.stderr.startswith("error: ") and "left no checkpoint.pt" in p.stderr, p.stderr
    assert _files(dead) == {"events.out.tfevents.1.vm.1.0": b"a log"}


def test_resume_continues_in_the_checkpoints_own_folder(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert _run(*tiny_cli(total_timesteps=128, eval_every=128, run_dir=a)).returncode == 0
    before = _files(a)
    b.mkdir()
    (b / "checkpoint.pt").write_bytes((a / "checkpoint.pt").read_bytes())
    # a copied checkpoint continues where it now lies; the other spelling of the flag counts too
    p = _run("--resume", str(b / "checkpoint.pt"), "--total_timesteps", "256", "--checkpoint-every", "1")
    assert p.returncode == 0, p.stderr[-2000:]
    assert _files(a) == before
    summary = json.load(open(b / "summary.json"))
    assert summary["global_step"] == 256 and summary["run_dir"] == str(b)
    assert [s for s, _ in summary["eval_curve"]] == [0, 128, 256]  # the first run's evaluations are kept
    assert torch.load(b / "checkpoint.pt", weights_only=True)["global_step"] == 256


def test_keep_every_keeps_numbered_snapshots_that_resume_only_in_a_new_folder(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    # 4 iterations of 128 steps; checkpoints every 3, kept every 2: checkpoint.pt at 3 and 4, kept at 2 and 4
    p = _run(*tiny_cli(checkpoint_every=3, keep_every=2, run_dir=a))
    assert p.returncode == 0, p.stderr[-2000:]
    assert sorted(f for f in os.listdir(a) if f.endswith(".pt")) == [
        "checkpoint.pt", "checkpoint_2.pt", "checkpoint_4.pt", "policy.pt", "policy_2.pt", "policy_4.pt"]
    kept = torch.load(a / "checkpoint_2.pt", weights_only=True)
    assert (kept["iteration"], kept["global_step"]) == (2, 256)
    assert (a / "checkpoint_4.pt").read_bytes() == (a / "checkpoint.pt").read_bytes()
    assert _assert_policy_is_the_checkpoints_actor(a / "policy_2.pt", kept, (16, 16))["global_step"] == 256
    # continued in its own folder it would overwrite the run's later checkpoint.pt: refused, nothing written
    before = _files(a)
    p = _run("--resume", str(a / "checkpoint_2.pt"), "--total-timesteps", "768")
    assert p.returncode != 0 and len(p.stderr.strip().splitlines()) == 1 and "--run-dir" in p.stderr, p.stderr
    assert _files(a) == before
    # in a new folder it continues from iteration 2, keeping on the run's own --keep-every
    p = _run("--resume", str(a / "checkpoint_2.pt"), "--total-timesteps", "768", "--run-dir", str(b))
    assert p.returncode == 0, p.stderr[-2000:]
    assert _files(a) == before
    assert sorted(f for f in os.listdir(b) if f.startswith("checkpoint")) == [
        "checkpoint.pt", "checkpoint_4.pt", "checkpoint_6.pt"]
    assert torch.load(b / "checkpoint.pt", weights_only=True)["global_step"] == 768


@pytest.mark.parametrize("flag", [["--learning-rate", "1e-3"], ["--env", "Walker2d"], ["--critic", "mse"],
                                  ["--num-envs", "8"], ["--preset", "paper"], ["--no-vclip"]])
def test_resume_refuses_flags_that_change_the_run(tmp_path, flag):
    assert _run(*tiny_cli(total_timesteps=128, run_dir=tmp_path)).returncode == 0
    before = _files(tmp_path)
    p = _run("--resume", str(tmp_path / "checkpoint.pt"), "--total-timesteps", "256", *flag)
    assert p.returncode != 0 and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr, p.stderr
    assert "start a new run" in p.stderr
    assert _files(tmp_path) == before


@pytest.mark.parametrize("argv", [["--preset", "paper"], ["--preset=paper"], ["--preset", "cpu", "--preset=paper"]])
def test_preset_is_read_in_either_spelling(argv):
    args, table1 = fc.parse_args([*argv, "--env", "Hopper"]), fc.Args()  # the paper preset is Args' defaults
    assert args.preset == "paper" and all(getattr(args, k) == getattr(table1, k) for k in fc.PRESETS["cpu"])
    assert fc.parse_args(["--preset=paper", "--num-envs", "8"]).num_envs == 8  # explicit flags still win


def test_resume_keeps_the_curriculum_levels(tmp_path):
    go2 = tiny_cli(env="Go2Clutter", env_kwargs='{"clutter_levels": 10}', num_steps=8, total_timesteps=32,
                   run_dir=tmp_path)
    assert _run(*go2).returncode == 0
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert ckpt["env_curriculum"]["level"].tolist() and ckpt["env_curriculum"]["level"].max() <= 3  # init levels
    ckpt["env_curriculum"]["level"][:] = 9
    torch.save(ckpt, tmp_path / "checkpoint.pt")
    p = _run("--resume", str(tmp_path / "checkpoint.pt"), "--total-timesteps", "64")
    assert p.returncode == 0, p.stderr[-2000:]
    levels = [float(l.split("clutter_level ")[1].split()[0]) for l in p.stdout.splitlines() if l.startswith("iter")]
    assert levels and levels[0] > 8  # where the run left off (a fall moves one env down one level)


def test_resuming_a_finished_run_rewrites_nothing(tmp_path):
    assert _run(*tiny_cli(total_timesteps=128, run_dir=tmp_path)).returncode == 0
    before = _files(tmp_path)
    p = _run("--resume", str(tmp_path / "checkpoint.pt"))
    assert p.returncode == 0 and "nothing to do" in p.stdout, p.stderr
    assert _files(tmp_path) == before


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_signal_writes_a_checkpoint_and_exits_cleanly(tmp_path, sig):
    p = subprocess.Popen([sys.executable, str(ROOT / "flowcritic.py"),
                          *tiny_cli(total_timesteps=10_000_000, checkpoint_every=100_000, run_dir=tmp_path)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    while not p.stdout.readline().startswith("iter 2/"):
        assert p.poll() is None, p.stderr.read()
    p.send_signal(getattr(signal, sig))
    out, err = p.communicate(timeout=60)
    assert p.returncode == 128 + getattr(signal, sig), err
    assert "Traceback" not in err and "resume with" in out
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert ckpt["global_step"] >= 256 and not list(tmp_path.glob("*.tmp"))  # no temporary file left
    assert not (tmp_path / "summary.json").exists()  # a stopped run is not a finished one
    p = _run("--resume", str(tmp_path / "checkpoint.pt"), "--total-timesteps", str(ckpt["global_step"] + 128))
    assert p.returncode == 0 and json.loads(p.stdout.splitlines()[-1])["global_step"] == ckpt["global_step"] + 128


def test_a_run_folder_in_use_is_refused_in_one_line_and_free_again_once_released(tmp_path):
    """Each run holds an exclusive flock on RUN_DIR/.lock from its start: a second process on the folder, a fresh
    run or a resume, is refused before it writes anything; once the holder is gone the same command runs."""
    refused = f"error: {tmp_path} is in use by another running flowcritic.py; choose another --run-dir\n"
    cmd = tiny_cli(total_timesteps=128, run_dir=tmp_path)
    with open(tmp_path / ".lock", "a") as lock:  # as a running flowcritic.py holds it
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        p = _run(*cmd)
        assert p.returncode != 0 and "Traceback" not in p.stderr and p.stdout == "", p.stderr
        assert len(p.stderr.splitlines()) == 1 and "in use by another" in p.stderr and p.stderr == refused, p.stderr
        assert os.listdir(tmp_path) == [".lock"]
    p = _run(*cmd)  # released: the same command runs
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout.splitlines()[-1])["global_step"] == 128
    before = _files(tmp_path)
    with open(tmp_path / ".lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        p = _run("--resume", str(tmp_path / "checkpoint.pt"), "--total-timesteps", "256")
        assert p.returncode != 0 and p.stderr == refused and p.stdout == "", p.stderr
        assert _files(tmp_path) == before


def test_full_disk_ends_in_one_line_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    """A write that finds the disk full (ENOSPC half way through iteration 3's checkpoint.pt) stops the run with one
    line naming the kept checkpoint, that of iteration 2, intact; no temporary file is left; it resumes later."""
    real_open, writes = open, []

    class FullDisk:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def write(self, data):
            self.f.write(data[:len(data) // 2])
            self.f.flush()
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def filling_open(path, mode="r", *a, **kw):  # write_atomic's temporary files: checkpoint.pt, policy.pt, ...
        f = real_open(path, mode, *a, **kw)
        if str(path).endswith(".tmp"):
            writes.append(os.path.basename(path))
            if len(writes) == 5:
                return FullDisk(f)
        return f

    monkeypatch.setattr(fc, "open", filling_open, raising=False)  # flowcritic's own calls to open()
    monkeypatch.setattr(sys, "argv", ["flowcritic.py", *tiny_cli(checkpoint_every=1, run_dir=tmp_path)])
    with pytest.raises(SystemExit) as stop:
        fc.main()
    assert writes[4].startswith(f"checkpoint.pt.{os.getpid()}.") and len(writes) == 5  # and nothing after it
    message, ckpt_path = stop.value.code, tmp_path / "checkpoint.pt"
    assert isinstance(message, str) and "\n" not in message, message  # the interpreter prints it, exits with 1
    assert message.startswith("error: ") and "No space left on device" in message, message
    assert message.endswith(f"the last good checkpoint is kept: {ckpt_path}"), message
    assert "Traceback" not in capsys.readouterr().err
    ckpt = torch.load(ckpt_path, weights_only=True)
    assert (ckpt["iteration"], ckpt["global_step"]) == (2, 256)
    _assert_policy_is_the_checkpoints_actor(tmp_path / "policy.pt", ckpt, (16, 16))
    assert not list(tmp_path.glob("*.tmp")) and not (tmp_path / "summary.json").exists()
    # Room again: the run continues from iteration 2, in this process too (the stopped run released its lock,
    # though its traceback still holds the Runner).
    monkeypatch.delattr(fc, "open")
    assert fc.train(fc.parse_args(["--resume", str(ckpt_path)]), quiet=True)["global_step"] == 512


def test_a_full_disk_under_tensorboard_ends_in_one_line_naming_the_log(tmp_path, monkeypatch, capsys):
    """TensorBoard's writer thread finds the disk full: the run stops at its next write with one line naming the
    log and the kept checkpoint, without the thread's traceback (before: a traceback, then an error line that
    named no file)."""
    from tensorboard.summary.writer import record_writer

    real, records = record_writer.RecordWriter.write, []

    def filling(self, data):
        records.append(len(data))
        if len(records) > 60:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(self, data)

    monkeypatch.setattr(record_writer.RecordWriter, "write", filling)
    monkeypatch.setattr(sys, "argv", ["flowcritic.py", *tiny_cli(checkpoint_every=1, total_timesteps=128 * 100,
                                                                 run_dir=tmp_path)])
    with pytest.raises(SystemExit) as stop:
        fc.main()
    message = stop.value.code
    assert isinstance(message, str) and "\n" not in message, message
    assert message.startswith(f"error: cannot write the TensorBoard log in {tmp_path}: [Errno 28]"), message
    assert message.endswith(f"the last good checkpoint is kept: {tmp_path / 'checkpoint.pt'}"), message
    assert "Traceback" not in capsys.readouterr().err
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["iteration"] < 100


def test_resume_of_a_finished_run_writes_a_policy_or_summary_that_did_not_land(tmp_path):
    """A full disk (or a signal) at the last iteration can leave a finished checkpoint without policy.pt or
    summary.json; a resume then writes what is missing instead of saying there is nothing to do."""
    p = _run(*tiny_cli(run_dir=tmp_path))
    assert p.returncode == 0, p.stderr[-2000:]
    summary = json.load(open(tmp_path / "summary.json"))
    for missing in ("policy.pt", "summary.json"):
        (tmp_path / missing).unlink()
        p = _run("--resume", str(tmp_path / "checkpoint.pt"))
        assert p.returncode == 0 and "nothing to do" not in p.stdout, p.stdout + p.stderr[-2000:]
        assert (tmp_path / "policy.pt").exists() and (tmp_path / "summary.json").exists()
        again = json.load(open(tmp_path / "summary.json"))
        assert {k: again[k] for k in ("global_step", "eval_return", "episodic_return")} == \
            {k: summary[k] for k in ("global_step", "eval_return", "episodic_return")}
        ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
        _assert_policy_is_the_checkpoints_actor(tmp_path / "policy.pt", ckpt, (16, 16))
    p = _run("--resume", str(tmp_path / "checkpoint.pt"))  # now complete: nothing runs, nothing is rewritten
    assert p.returncode == 0 and p.stdout.startswith("nothing to do"), p.stdout


def test_divergence_stops_with_one_line_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    calls, real = [], fc.weighted_ppo_loss

    def poisoned(*a):
        calls.append(1)
        return real(*a) * (float("nan") if len(calls) > 4 else 1.0)  # 2 minibatches per iteration: NaN in iteration 3

    monkeypatch.setattr(fc, "weighted_ppo_loss", poisoned)
    with pytest.raises(fc.Diverged, match=r"^diverged at iteration 3: non-finite policy loss; the last good checkpoint"):
        fc.train(tiny_args(tmp_path, checkpoint_every=1), quiet=True)
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert ckpt["iteration"] == 2 and all(torch.isfinite(v).all() for v in ckpt["actor"].values())
    # from the command line: one line, no tensor dump
    p = _run(*tiny_cli(learning_rate=1e6, total_timesteps=1280, run_dir=tmp_path / "cli"))
    assert p.returncode == 1 and p.stderr.startswith("error: diverged at iteration ") and len(p.stderr.splitlines()) == 1


def test_reward_scaler_running_return_is_checkpointed(tmp_path):
    fc.train(tiny_args(tmp_path, total_timesteps=256), quiet=True)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["reward_scaler"]
    assert state["ret"].abs().sum() > 0  # mid-episode discounted returns, not zeros
    scaler = fc.RewardScaler(4, 0.99, "cpu")
    scaler.load_state_dict(dict(state))
    torch.testing.assert_close(scaler.ret, state["ret"])
    torch.testing.assert_close(scaler.stats.var, state["var"])


def test_a_signal_during_the_first_evaluation_leaves_a_checkpoint_to_resume(tmp_path, monkeypatch):
    """Ctrl-C while the step-0 evaluation runs: the run stops at step 0 with a checkpoint and a policy, so the
    resume command it prints works (before, no checkpoint: the folder then refused both a resume and a new run)."""
    real = fc.evaluate_policy

    def interrupted(*a):
        os.kill(os.getpid(), signal.SIGINT)  # the Runner's handler notes it; the evaluation finishes
        return real(*a)

    monkeypatch.setattr(fc, "evaluate_policy", interrupted)
    s = fc.train(tiny_args(tmp_path, eval_every=128), quiet=True)
    assert s["stopped_by"] == "SIGINT" and s["global_step"] == 0 and not (tmp_path / "summary.json").exists()
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert (ckpt["iteration"], ckpt["global_step"], len(ckpt["eval_history"])) == (0, 0, 1)
    monkeypatch.setattr(fc, "evaluate_policy", real)
    s = fc.train(fc.parse_args(["--resume", str(tmp_path / "checkpoint.pt")]), quiet=True)
    assert s["global_step"] == 512 and [step for step, _ in s["eval_curve"]] == [0, 128, 256, 384, 512]


def test_init_from_another_tasks_actor_of_the_same_widths_warns_in_one_line(tmp_path):
    # HalfCheetah and Walker2d both observe 17 numbers and take 6 actions: the widths fit, the task does not.
    assert _run(*tiny_cli(env="HalfCheetah", total_timesteps=128, run_dir=tmp_path / "src")).returncode == 0
    for source in ("checkpoint.pt", "policy.pt"):
        p = _run(*tiny_cli(env="Walker2d", total_timesteps=128, init_from=tmp_path / "src" / source,
                           run_dir=tmp_path / source))
        assert p.returncode == 0, p.stderr[-2000:]
        warnings = [l for l in p.stderr.splitlines() if l.startswith("warning: ")]
        assert warnings == [f"warning: --init-from {tmp_path / 'src' / source} was trained on HalfCheetah, "
                            f"this run is Walker2d"], p.stderr
    p = _run(*tiny_cli(env="HalfCheetah", total_timesteps=128, init_from=tmp_path / "src" / "policy.pt",
                       run_dir=tmp_path / "same"))
    assert p.returncode == 0 and "warning: " not in p.stderr, p.stderr


def test_mistyped_flags_and_envs_get_the_nearest_name():
    p = _run("--total-timestep", "2048")
    assert p.stderr == "error: unrecognized option --total-timestep (did you mean --total-timesteps?)\n", p.stderr
    p = _run("--env", "HalfCheeta")
    assert p.stderr.startswith("error: unknown env 'HalfCheeta' (did you mean HalfCheetah?); valid: "), p.stderr


# ---------------------------------------------------------------- torchrun: data-parallel training

# One update's worth of state, built the same in every process; rank r holds rows [r B/R, (r+1) B/R) of the
# batch. The flow's per-sample noise is made a function of the sample (its target), so that a sample draws the
# same noise on a rank as in one process; each rank's permutations come from a seed of its own, and the one
# process takes each minibatch as the union of the ranks' (DataParallel.permutation is the seam).
_DP_WORKER = r'''
import os, sys
import torch
sys.path.insert(0, sys.argv[2])
import flowcritic as fc

torch.randn_like = lambda z: torch.sin(z * 91.7 + 0.3) * 1.7  # the flow loss's eps and t, per sample
torch.rand_like = lambda z: torch.sigmoid(torch.cos(z * 37.1) * 3.0)
R, B, OBS, ACT = 2, 64, 5, 3
args = fc.Args(env="Hopper", critic="flow", num_minibatches=4, update_epochs=2, actor_hidden=(16, 16),
               critic_hidden=(16, 16), cov_alpha=30.0, n_samples=4, trunc_m=1, flow_scale=True, threads=1)
g = torch.Generator().manual_seed(0)
data = dict(raw_obs=torch.randn(B, OBS, generator=g), cobs=torch.randn(B, OBS, generator=g),
            act=torch.randn(B, ACT, generator=g), logp=-torch.rand(B, generator=g) * 3,
            adv=torch.randn(B, generator=g) * 2 + 0.5, tgt=torch.randn(B, 1, generator=g) * 0.1 + 1.0)
kappa, values = torch.rand(B, generator=g) * 0.2, torch.randn(B, generator=g) * 0.1 + 1.0
rewards = torch.randn(6, 8, generator=g)  # 6 steps of 8 envs for the reward scale


class Ranks(fc.DataParallel):
    calls = 0

    def perms(self, n):  # rank r's permutation of its n samples in update call k
        Ranks.calls += 1
        return [torch.randperm(n, generator=torch.Generator().manual_seed(100 * Ranks.calls + r)) for r in range(R)]

    def permutation(self, n, device):
        return self.perms(n)[self.rank]


class Union(Ranks):  # one process: each minibatch is the union of the ranks' minibatches
    def permutation(self, n, device):
        m = n // R // args.num_minibatches
        perms = [p + r * (n // R) for r, p in enumerate(self.perms(n // R))]
        return torch.cat([p[i * m:(i + 1) * m] for i in range(args.num_minibatches) for p in perms])


dp = Ranks() if "WORLD_SIZE" in os.environ else Union(environ={})
world, rank = (R, dp.rank) if dp.world > 1 else (1, 0)
rows = slice(rank * B // world, (rank + 1) * B // world)
torch.manual_seed(1)
actor, critic = fc.Actor(OBS, ACT, args.actor_hidden, 1.0), fc.make_critic(OBS, args)
obs_norm = fc.Normalizer(OBS)
actor_opt = torch.optim.Adam(actor.parameters(), lr=3e-3, eps=1e-5)
critic_opt = torch.optim.Adam(critic.parameters(), lr=3e-3, eps=1e-5)
scaler = fc.RewardScaler(8 // world, 0.99, "cpu", dp.cat)
for r in rewards:
    scaler(r[rank * 8 // world:(rank + 1) * 8 // world].double(), torch.zeros(8 // world, dtype=torch.bool))
obs_norm.update(dp.cat(data["raw_obs"][rows]))
critic.update_scale(dp.cat(data["tgt"][rows, 0]), dp.cat(values[rows]))
weights = fc.cov_weights(kappa[rows], args.cov_alpha, dp)
b = {k: v[rows] for k, v in data.items()}
b["obs"] = obs_norm(b["raw_obs"])
fc.update(actor, critic, actor_opt, critic_opt, b, weights, 1, args, obs_norm, None, dp)
torch.save(dict(actor=actor.state_dict(), critic=critic.state_dict(), obs_norm=obs_norm.state_dict(),
                scale=scaler.stats.state_dict(), weights=dp.cat(weights)), os.path.join(sys.argv[1], f"{world}_{rank}.pt"))
dp.close()  # as train() ends: a process group left to the interpreter's exit can abort in gloo's threads
'''


def test_two_torchrun_ranks_update_as_one_process_whose_minibatches_are_their_union(tmp_path):
    worker = tmp_path / "worker.py"
    worker.write_text(_DP_WORKER)
    subprocess.run([sys.executable, str(worker), str(tmp_path), str(ROOT)], check=True, capture_output=True)
    p = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                        str(worker), str(tmp_path), str(ROOT)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:]
    one, r0, r1 = (torch.load(tmp_path / f"{n}.pt") for n in ("1_0", "2_0", "2_1"))
    ref = torch.load(tmp_path / "1_0.pt")
    for part in ("actor", "critic", "obs_norm", "scale"):
        for k, v in one[part].items():
            assert torch.equal(r0[part][k], r1[part][k]), (part, k)  # the ranks agree exactly
            assert torch.allclose(r0[part][k].double(), v.double(), rtol=1e-4, atol=1e-5), (part, k)
    assert torch.allclose(r0["weights"], one["weights"], rtol=1e-5) and abs(one["weights"].mean() - 1) < 1e-5
    moved = [k for k, v in one["actor"].items() if not torch.equal(v, fc.Actor(5, 3, (16, 16), 1.0).state_dict()[k])]
    assert moved and ref["weights"].std() > 0.05  # the update moved the actor; the weights weight (alpha 30)


def test_torchrun_trains_logs_and_checkpoints_once_and_resumes(tmp_path):
    run = tmp_path / "run"
    launch = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
              str(ROOT / "flowcritic.py")]
    p = subprocess.run(launch + tiny_cli(env="HalfCheetah", eval_every=256, total_timesteps=512) + ["--run-dir", str(run)],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.count("iter 4/4 step 512") == 1 and p.stdout.count('"global_step": 512') == 1, p.stdout
    assert len(list(run.glob("events.out.tfevents.*"))) == 1 and not list(run.glob("*.tmp*"))
    assert json.loads((run / "summary.json").read_text())["global_step"] == 512
    p = subprocess.run(launch + ["--resume", str(run / "checkpoint.pt"), "--total-timesteps", "1024"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads((run / "summary.json").read_text())
    assert s["global_step"] == 1024 and s["resumed"] and [x for x, _ in s["eval_curve"]] == [0, 256, 512, 768, 1024]
    p = subprocess.run(launch + tiny_cli(num_envs=3) + ["--run-dir", str(tmp_path / "odd")], capture_output=True, text=True)
    assert p.returncode != 0 and p.stderr.count("--num-envs 3 over 2 torchrun processes") == 1  # said once, by rank 0
    assert not (tmp_path / "odd").exists()
    with open(run / ".lock", "a") as held:  # another process holds the folder: rank 0 alone finds out
        fcntl.flock(held, fcntl.LOCK_EX)
        p = subprocess.run(launch + ["--resume", str(run / "checkpoint.pt"), "--total-timesteps", "2048"],
                           capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert p.returncode != 0 and p.stderr.count("is in use by another running flowcritic.py") == 1, p.stderr[-3000:]
    assert "Traceback" not in p.stderr.split("elastic/multiprocessing/api.py")[0]  # the ranks' own: no traceback


def test_a_signal_after_the_ranks_agree_waits_for_the_next_agreement(tmp_path, monkeypatch):
    """The loop, the checkpoint and the summary act only on the stop every rank agreed on. A signal that lands
    just after an agreement (on one rank of torchrun, that rank alone would leave the loop while the other waits
    in the next iteration's collectives) stops the run one iteration later, at the next agreement."""
    real = fc.Runner.agree_stop

    def late(self):
        real(self)
        if self.iteration == 2 and not self.signals:
            os.kill(os.getpid(), signal.SIGTERM)  # noted by the handler, after this iteration's agreement

    monkeypatch.setattr(fc.Runner, "agree_stop", late)
    s = fc.train(tiny_args(tmp_path, total_timesteps=128 * 6), quiet=True)
    assert s["stopped_by"] == "SIGTERM" and s["global_step"] == 3 * 128
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=False)["iteration"] == 3


def test_a_signal_to_torchrun_stops_every_rank_with_one_checkpoint(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(ROOT / "flowcritic.py"), *tiny_cli(env="HalfCheetah", total_timesteps=10_000_000), "--run-dir", str(run)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
                         start_new_session=True)
    lines, deadline = [], time.time() + 120
    while time.time() < deadline:
        lines.append(p.stdout.readline())
        if lines[-1].startswith("iter 3/"):
            break
    p.send_signal(signal.SIGTERM)  # as a scheduler stops a job: to the launcher, which passes it on
    out = "".join(lines) + p.communicate(timeout=120)[0]
    assert out.count("stopped by SIGTERM") == 1, out[-3000:]
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ckpt["iteration"] >= 3 and not (run / "summary.json").exists()  # stopped: not finished
    assert subprocess.run(["pgrep", "-f", str(run)], capture_output=True).stdout == b""  # no rank left behind


# ---------------------------------------------------------------- evaluation protocol

def test_evaluation_uses_the_mean_action_and_a_frozen_normaliser():
    torch.manual_seed(0)
    env, ref = envs.make("Hopper", 3, seed=5), envs.make("Hopper", 3, seed=5)
    actor, norm = fc.Actor(11, 3, (16, 16)), fc.Normalizer(11)
    norm.update(torch.randn(100, 11) * 2 + 1)
    stats, rng = {k: v.clone() for k, v in norm.state_dict().items()}, torch.get_rng_state()
    got = fc.evaluate_policy(env, actor, norm, env.action_low, env.action_high)
    assert torch.equal(torch.get_rng_state(), rng)  # no random draws: training's stream is untouched
    assert all(torch.equal(v, stats[k]) for k, v in norm.state_dict().items())
    # brute force: each env's first episode under a = clip(mu(normalise(o)))
    obs, total, alive = ref.reset(), np.zeros(3), np.ones(3, bool)
    while alive.any():
        with torch.no_grad():
            a = torch.clamp(actor.mean(norm(obs)), ref.action_low, ref.action_high)
        obs, r, term, trunc, _ = ref.step(a)
        total += np.where(alive, r.numpy(), 0.0)
        alive &= ~(term | trunc).numpy()
    assert got == pytest.approx(total.mean(), rel=1e-6)


def test_evaluation_does_not_change_training(tmp_path):
    fc.train(tiny_args(tmp_path / "a", eval_every=0), quiet=True)
    s = fc.train(tiny_args(tmp_path / "b", eval_every=128, eval_episodes=2), quiet=True)
    assert [st for st, _ in s["eval_curve"]] == [0, 128, 256, 384, 512]
    a, b = (torch.load(tmp_path / d / "checkpoint.pt", weights_only=True) for d in "ab")
    for k in a["actor"]:
        torch.testing.assert_close(a["actor"][k], b["actor"][k], rtol=0, atol=0)
    assert s["eval_return"] == pytest.approx(np.mean([r for st, r in s["eval_curve"] if st >= 0.9 * 512]))


# ===================================================================== envs.py: the Gymnasium tasks against Gymnasium

@pytest.mark.parametrize("task", ["Ant", "Humanoid", "HalfCheetah", "Hopper", "Walker2d"])
def test_envs_parity_with_gymnasium_v5(task):
    """Same state and actions in envs.py and Gymnasium's <task>-v5: same obs, reward, terminated, truncated."""
    n, seed, limit, steps = 2, 3, 120, 260
    env = envs.make(task, n, seed=seed)
    env.max_episode_steps = limit  # exercises truncation and its auto-reset within the test
    refs = [gym.make(f"{task}-v5", max_episode_steps=limit) for _ in range(n)]
    obs = env.reset().numpy()
    ref_obs = np.stack([g.reset(seed=seed + i)[0] for i, g in enumerate(refs)])
    np.testing.assert_allclose(obs, ref_obs, rtol=1e-6, atol=1e-6)  # same reset noise as Gymnasium's seeding

    rng = np.random.default_rng(0)
    qpos = env.init_qpos + rng.uniform(-0.05, 0.05, (n, env.model.nq))
    qvel = rng.normal(0.0, 0.2, (n, env.model.nv))
    for i, g in enumerate(refs):
        g.unwrapped.set_state(qpos[i], qvel[i])
    obs = env.set_state(torch.tensor(qpos), torch.tensor(qvel)).numpy()
    np.testing.assert_allclose(obs, np.stack([g.unwrapped._get_obs() for g in refs]), rtol=1e-6, atol=1e-6)

    low, high = env.action_low.numpy().astype(np.float64), env.action_high.numpy().astype(np.float64)
    ends = {"terminated": 0, "truncated": 0}
    for _ in range(steps):
        action = rng.uniform(1.3 * low, 1.3 * high, (n, env.act_dim))  # beyond the bounds: the env clips
        obs, reward, terminated, truncated, info = env.step(torch.tensor(action))
        for i, g in enumerate(refs):
            ref = g.step(np.clip(action[i], low, high))
            scale = 1.0 + np.abs(ref[0])
            np.testing.assert_allclose(info["final_obs"][i].numpy() / scale, ref[0] / scale, rtol=0, atol=1e-5)
            assert abs(reward[i].item() - ref[1]) <= 1e-5 * (1 + abs(ref[1]))
            assert (bool(terminated[i]), bool(truncated[i])) == (ref[2], ref[3])
            if ref[2] or ref[3]:
                ends["terminated"] += ref[2]
                ends["truncated"] += ref[3]
                # Auto-reset row: a new episode drawn from the same seeded stream as Gymnasium's reset.
                np.testing.assert_allclose(obs[i].numpy(), g.reset()[0], rtol=1e-6, atol=1e-6)
                g.unwrapped.set_state(env.qpos[i].copy(), env.qvel[i].copy())
    assert ends["truncated" if task == "HalfCheetah" else "terminated"] > 0


def test_envs_final_obs_and_autoreset():
    env = envs.make("Hopper", 4, seed=0)
    env.max_episode_steps = 15
    obs = env.reset()
    torch.manual_seed(0)
    returns, lengths, seen_end = torch.zeros(4), torch.zeros(4), 0
    for _ in range(40):
        prev_qpos = env.qpos.copy()
        obs, reward, terminated, truncated, info = env.step(torch.rand(4, 3) * 2 - 1)
        returns += reward
        lengths += 1
        done = terminated | truncated
        assert info["episode_return"].shape == (int(done.sum()),)
        torch.testing.assert_close(info["final_obs"][~done], obs[~done])
        if done.any():
            seen_end += 1
            torch.testing.assert_close(info["episode_return"], returns[done])
            torch.testing.assert_close(info["episode_length"], lengths[done])
            assert (env.ep_length[done.numpy()] == 0).all()
            # The last observation belongs to the old episode (continues from before the step); the
            # returned one is a fresh reset-noise draw around the initial pose.
            assert not torch.allclose(info["final_obs"][done], obs[done])
            assert np.abs(env.qpos[done.numpy()] - env.init_qpos).max() <= env.reset_noise_scale
            assert np.abs(info["final_obs"][done, 0].numpy() - prev_qpos[done.numpy(), 1]).max() < 0.5
            returns[done], lengths[done] = 0, 0
    assert seen_end > 0
    torch.testing.assert_close(env.critic_obs(), obs)
    assert env.critic_obs_dim == env.obs_dim and env.export_metadata() == {}


def test_envs_same_seed_same_trajectories():
    def rollout(seed):
        env = envs.make("Walker2d", 3, seed=seed)
        out = [env.reset()]
        g = torch.Generator().manual_seed(1)
        for _ in range(60):
            o, r, te, tr, _ = env.step(torch.rand(3, 6, generator=g) * 2 - 1)
            out += [o, r[:, None], te[:, None].float()]
        return torch.cat(out, 1)

    torch.testing.assert_close(rollout(5), rollout(5), rtol=0, atol=0)
    assert not torch.allclose(rollout(5), rollout(6))


def test_envs_xml_option_takes_the_same_robot_and_names_the_first_joint_that_differs(tmp_path):
    text = open(envs.Hopper.xml).read()
    (tmp_path / "same.xml").write_text(text.replace('rgba="0.8 0.6 0.4 1"', 'rgba="0.1 0.6 0.4 1"'))
    (tmp_path / "renamed.xml").write_text(text.replace('"leg_joint"', '"knee"'))  # the joint and its motor
    assert envs.check_make("Hopper", 2, xml=str(tmp_path / "same.xml")) is None
    with pytest.raises(ValueError, match="another robot: joint 'knee' where the task has 'leg_joint'"):
        envs.check_make("Hopper", 2, xml=str(tmp_path / "renamed.xml"))


def test_envs_make_takes_task_settings_as_options():
    env = envs.make("Hopper", 2, ctrl_cost_weight=0, healthy_z_range=[0.5, 3], max_episode_steps=7)
    assert (env.ctrl_cost_weight, env.healthy_z_range, env.max_episode_steps) == (0.0, (0.5, 3.0), 7)
    assert envs.Hopper.ctrl_cost_weight == 1e-3  # an option sets the instance, not the class
    env.reset()
    for _ in range(7):
        *_, truncated, info = env.step(torch.ones(2, 3))
    assert truncated.all() and info["reward_terms"]["ctrl_cost"] == 0


@pytest.mark.parametrize("name", ["Hopper", "Go2", "InvertedPendulum-v5"])
def test_envs_use_after_close_raises_instead_of_crashing(name):
    env = envs.make(name, 2)
    builtin = not name.endswith("-v5")
    state = [env.qpos.copy(), env.qvel.copy()] if builtin else [np.zeros((2, 2))] * 2
    env.reset()
    env.close()
    env.close()  # twice is fine
    calls = [env.reset, env.critic_obs, lambda: env.step(torch.zeros(2, env.act_dim)), lambda: env.set_state(*state)]
    if builtin:  # the batch's views and everything that reads them: MuJoCo's memory is gone
        calls += [lambda: env.qpos, lambda: env.qvel[0], env.observation, env.critic_observation,
                  lambda: env.batch.step(1), env.batch.forward]
    if name == "Go2":
        calls += [lambda: env.base_quat, lambda: env.geom_friction, lambda: env.opt_cone, lambda: env.foot_contacts]
    for call in calls:
        with pytest.raises(RuntimeError, match="closed"):
            call()


def test_envs_unstable_simulation_is_reset_and_counted():
    env = envs.make("Hopper", 2)
    last = env.reset()
    env.qvel[0, 3] = 1e12  # beyond MuJoCo's mjMAXVAL: the next step finds the simulation diverged
    obs, reward, terminated, truncated, info = env.step(torch.zeros(2, 3))
    assert info["unstable"] == 1 and truncated[0] and not terminated[0] and not truncated[1]
    assert torch.isfinite(obs).all() and torch.isfinite(info["final_obs"]).all() and reward[0] == 0
    torch.testing.assert_close(info["final_obs"][0], last[0])
    assert env.ep_length.tolist() == [0, 1]
    qvel = torch.zeros(2, env.model.nv)
    qvel[1, 0] = float("nan")
    with pytest.raises(ValueError, match="diverged"):
        env.set_state(torch.tensor(np.stack([env.init_qpos] * 2)), qvel)


def test_envs_gymnasium_fallback():
    env = envs.make("InvertedPendulum-v5", 3, seed=0)
    obs = env.reset()
    assert obs.shape == (3, env.obs_dim) and env.act_dim == 1 and env.max_episode_steps == 1000
    ended = 0
    for _ in range(60):
        obs, reward, terminated, truncated, info = env.step(torch.ones(3, 1) * 5)  # clipped to +3
        done = terminated | truncated
        ended += int(done.sum())
        assert info["episode_length"].shape == (int(done.sum()),)
        torch.testing.assert_close(info["final_obs"][~done], obs[~done])
        if done.any():
            assert (info["final_obs"][done][:, 1].abs() > 0.2).all()  # pole fell: the true last obs
    assert ended > 0
    qpos = torch.zeros(3, 2)
    torch.testing.assert_close(env.set_state(qpos, torch.zeros(3, 2)), torch.zeros(3, 4))
    pusher = envs.make("Pusher-v5", 2)
    assert pusher.step(torch.zeros(2, pusher.act_dim))[0].shape == (2, pusher.obs_dim)


@pytest.mark.parametrize("name", ["HalfCheetah", "Pusher-v5"])
def test_envs_refuse_complex_and_non_numeric_actions(name):
    """A complex action lost its imaginary part in the cast to float (numpy only warns); a bool or string array
    is no torque either. Integer actions are numbers and step."""
    env = envs.make(name, 2, **({"num_threads": 1} if name in envs.TASKS else {}))
    env.reset()
    for bad in (torch.zeros(2, env.act_dim, dtype=torch.complex64), np.full((2, env.act_dim), 0.5 + 0.5j),
                np.zeros((2, env.act_dim), dtype=bool), np.full((2, env.act_dim), "0.1"),
                np.zeros((2, env.act_dim), dtype=object)):
        with pytest.raises(ValueError, match=r"actions must be real numbers .*got dtype"):
            env.step(bad)
    assert env.step(torch.zeros(2, env.act_dim, dtype=torch.int64))[0].shape == (2, env.obs_dim)


def test_envs_models_load_as_mujoco_compiles_them_without_the_settotalmass_warning(tmp_path):
    """envs.load_mjcf gives every task's model field for field as mujoco.MjModel.from_xml_path does (HalfCheetah's
    <compiler settotalmass> applied by mj_setTotalmass, the compiler's mean mass and inertia kept), and a run leaves
    no MuJoCo message and no MUJOCO_LOG.TXT behind: not the deprecation warning (HalfCheetah printed it twice per
    run) nor a diverging env's (MuJoCo's default handler prints it to stdout and appends it to the log)."""
    def fields(obj):
        out = {}
        for k in dir(obj):
            v = getattr(obj, k) if not k.startswith("_") else None
            if isinstance(v, (np.ndarray, int, float)) and not isinstance(v, bool):
                out[k] = np.asarray(v)
        return out

    for xml in sorted({task.xml for task in envs.TASKS.values()}):
        ours, ref = envs.load_mjcf(xml), mujoco.MjModel.from_xml_path(xml)
        for part in ("", "opt", "stat"):
            a, b = (fields(getattr(m, part) if part else m) for m in (ref, ours))
            assert a.keys() == b.keys()
            differ = [k for k in a if a[k].shape != b[k].shape or a[k].tobytes() != b[k].tobytes()]
            assert not differ, (os.path.basename(xml), part, differ)
    assert "settotalmass" in open(envs.HalfCheetah.xml).read()  # the attribute is still there to be handled
    code = ("import sys, torch; sys.path.insert(0, sys.argv[1]); import envs\n"
            "env = envs.make('HalfCheetah', 2, num_threads=1); env.reset(); env.qvel[0] = 1e30\n"
            "print(env.step(torch.zeros(2, 6))[4]['unstable'])")
    p = subprocess.run([sys.executable, "-c", code, str(ROOT)], cwd=tmp_path, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0 and p.stdout == "1\n", (p.stdout, p.stderr)
    assert "settotalmass" not in p.stderr and list(tmp_path.iterdir()) == []
    assert p.stderr.count("MuJoCo warning: Nan, Inf or huge value in QVEL") == 1, p.stderr  # one line, on stderr


def test_envs_batch_larger_than_memory_is_refused_before_it_is_allocated(monkeypatch):
    """The estimate (mjData's buffer and state row per env) against available memory, in check_make, make and
    Batch alike; within memory nothing changes."""
    per_env = envs._mujoco_env_bytes(envs.load_mjcf(envs.Hopper.xml))
    monkeypatch.setattr(envs, "available_memory", lambda: 100 * per_env)
    envs.check_make("Hopper", 100)
    with pytest.raises(ValueError, match=r"Hopper: 101 envs need at least .* more than the .* available"):
        envs.make("Hopper", 101)
    with pytest.raises(ValueError, match="MuJoCo batch: 101 envs need at least"):
        envs.Batch(envs.load_mjcf(envs.Hopper.xml), 101, 1)
    monkeypatch.setattr(envs, "available_memory", lambda: None)  # unknown: nothing refused on memory
    with pytest.raises(ValueError, match=r"num_envs must be at most 2147483647"):  # MuJoCo's C int
        envs.check_make("Hopper", 2**31)


# ===================================================================== envs.py: Go2

def _go2_make(name="Go2", n=4, **kw):
    """A Go2 task without sensor noise or randomisation unless kw turns them on."""
    return envs.make(name, n, seed=0, **{"noise": False, "randomize": False, **kw})


def test_go2_model_matches_facts():
    m = mujoco.MjModel.from_xml_path(str(GO2_DIR / "scene.xml"))
    assert m.opt.timestep == 0.005 and m.nq == 19 and m.nu == 12
    assert abs(m.body_subtreemass[m.body("base").id] - 15.206) < 0.01  # Menagerie link masses
    joints = [f"{l}_{p}_joint" for l in GO2_LEGS for p in ("hip", "thigh", "calf")]
    assert [m.joint(i + 1).name for i in range(12)] == joints == envs.GO2_JOINTS
    assert [m.actuator(i).name for i in range(12)] == [j[:-6] for j in joints]
    assert all(m.actuator(i).trnid[0] == m.joint(joints[i]).id for i in range(12))
    ranges = {"hip": (-1.0472, 1.0472), "front_thigh": (-1.5708, 3.4907), "rear_thigh": (-0.5236, 4.5379),
              "calf": (-2.7227, -0.83776)}
    for j in joints:
        kind = "calf" if "calf" in j else "hip" if "hip" in j else ("front_thigh" if j[0] == "F" else "rear_thigh")
        np.testing.assert_allclose(m.joint(j).range, ranges[kind])
        axis = [1, 0, 0] if kind == "hip" else [0, 1, 0]
        np.testing.assert_allclose(m.joint(j).axis, axis)
    np.testing.assert_allclose(m.actuator_ctrlrange[:3, 1], [23.7, 23.7, 35.55])  # unitree_rl_gym URDF efforts
    for s in ("imu_gyro", "imu_quat"):
        assert m.sensor(s).objid[0] == m.site("imu").id
    np.testing.assert_allclose(m.site("imu").pos, [-0.02557, 0, 0.04232])
    np.testing.assert_allclose(m.key("home").qpos[7:], envs.GO2_DEFAULT_Q)
    assert not any(m.geom(i).type == mujoco.mjtGeom.mjGEOM_MESH for i in range(m.ngeom))


def test_go2_stands_at_home_with_pd():
    # The deploy loop's law on the bare model: torque motors, numpy PD at 200 Hz holding the default pose.
    m = mujoco.MjModel.from_xml_path(str(GO2_DIR / "scene.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    limit, z = m.actuator_ctrlrange[:, 1], []
    for _ in range(400):
        d.ctrl[:] = np.clip(20.0 * (envs.GO2_DEFAULT_Q - d.qpos[7:]) - 0.5 * d.qvel[6:], -limit, limit)
        mujoco.mj_step(m, d)
        z.append(d.qpos[2])
    z = np.array(z)
    # kp 20 lets the knees give 0.3 rad under the robot's weight, so the base sinks ~7 cm in the first
    # 0.3 s (as in unitree_rl_gym); from 1 s on it must hold its height, upright, on its feet only.
    assert z.min() > 0.22 and np.ptp(z[200:]) < 0.02
    assert d.qpos[3] > 0.999
    touching = {m.geom(c.geom2).name for c in d.contact[:d.ncon]} | {m.geom(c.geom1).name for c in d.contact[:d.ncon]}
    assert touching == {"floor"} | {f"{l}_foot" for l in GO2_LEGS}


def test_go2_pd_is_the_training_law():
    env = _go2_make(randomize=True, frame_skip=1)
    env.reset()
    rng = np.random.default_rng(0)
    qpos, qvel = env.qpos.copy(), np.zeros((4, 18))
    qpos[:, 7:] += rng.normal(0, 0.5, (4, 12))
    qvel[:, 6:] = rng.normal(0, 3, (4, 12))
    env.set_state(qpos, qvel)
    action = rng.normal(0, 5, (4, 12))
    env.params["latency"][:] = [0.0, 0.2, 0.7, 1.0]  # one substep: the new target waits it out from 0.5 on
    env.physics_step(action)
    target = envs.GO2_DEFAULT_Q + 0.25 * action
    target[2:] = envs.GO2_DEFAULT_Q  # still the target of the reset
    p = {k: v[:, None] for k, v in env.params.items()}
    tau = p["motor_strength"] * (20.0 * p["kp_factor"] * (target - qpos[:, 7:]) - 0.5 * p["kd_factor"] * qvel[:, 6:])
    np.testing.assert_allclose(env.tau, np.clip(tau, -env.torque_limits, env.torque_limits), atol=1e-9)
    assert (np.abs(env.tau) == env.torque_limits).any()  # clipping exercised
    assert min(np.ptp(env.params[k]) for k in ("motor_strength", "kp_factor", "kd_factor")) > 0.01
    np.testing.assert_array_equal(env.target, envs.GO2_DEFAULT_Q + 0.25 * action)  # in force from the next step


def test_go2_dims_and_metadata():
    env = _go2_make()
    assert (env.obs_dim, env.act_dim, env.critic_obs_dim) == (45, 12, 45 + 3 + 4 + len(envs.GO2_RANDOMIZATION))
    assert env.max_episode_steps == 1000 and env.dt == 0.02
    assert torch.all(env.action_low == -100) and torch.all(env.action_high == 100)
    obs = env.reset()
    assert obs.shape == (4, 45) and env.critic_obs().shape == (4, env.critic_obs_dim)
    meta = json.loads(json.dumps(env.export_metadata()))
    assert meta["joint_names"] == envs.GO2_JOINTS and meta["robot"] == "go2"
    assert [t["name"] for t in meta["obs_terms"]] == ["base_ang_vel", "projected_gravity", "command",
                                                      "joint_pos", "joint_vel", "last_action"]
    assert sum(t["dim"] for t in meta["obs_terms"]) == 45
    assert (meta["kp"], meta["kd"], meta["action_scale"], meta["control_dt"], meta["sim_dt"]) == (20, 0.5, 0.25, 0.02, 0.005)
    # Layout: standing still at the home pose reads gravity (0, 0, -1), zero joint offsets, scaled command.
    home = env.model.key("home").qpos
    env.set_state(np.tile(home, (4, 1)), np.zeros((4, 18)))
    o = env.observation()
    np.testing.assert_allclose(o[:, 3:6], [[0, 0, -1]] * 4, atol=1e-6)
    np.testing.assert_allclose(o[:, 6:9], env.commands * [2.0, 2.0, 0.25])
    np.testing.assert_allclose(o[:, 9:21], 0, atol=1e-9)
    np.testing.assert_allclose(o, env.critic_observation()[:, :45])


def test_go2_rewards_finite_and_termination():
    env = _go2_make("Go2", 8, randomize=True, noise=True)
    env.reset()
    for _ in range(30):
        obs, r, term, trunc, info = env.step(torch.randn(8, 12))
        assert torch.isfinite(obs).all() and torch.isfinite(r).all() and (r >= 0).all()
        assert all(np.isfinite(v) for v in info["reward_terms"].values())
    assert set(env.reward_scales) < set(info["reward_terms"])
    # an option dict replaces the scales it names and keeps the others
    tuned = _go2_make("Go2", 2, reward_scales={"tracking_lin_vel": 2.0})
    assert tuned.reward_scales == {**env.reward_scales, "tracking_lin_vel": 2.0}
    # tracking_sigma sets the width of both tracking kernels: exp(-|cmd - v|^2 / sigma) * scale * dt
    sharp = _go2_make("Go2", 2, tracking_sigma=0.1)
    sharp.reset()
    sharp.step(torch.zeros(2, 12))
    sharp.commands[:] = [[0.5, 0.2, 0.3], [-0.4, 0.0, -1.0]]
    terms = sharp.reward_terms(sharp.pre_step(), np.zeros((2, 12)))
    err_v = np.sum((sharp.commands[:, :2] - sharp.base_lin_vel[:, :2]) ** 2, 1)
    err_w = (sharp.commands[:, 2] - sharp.base_ang_vel[:, 2]) ** 2
    np.testing.assert_allclose(terms["tracking_lin_vel"], np.exp(-err_v / 0.1) * 1.0 * 0.02)
    np.testing.assert_allclose(terms["tracking_ang_vel"], np.exp(-err_w / 0.1) * 0.5 * 0.02)
    upside_down = np.tile(env.model.key("home").qpos, (8, 1))
    upside_down[:, 3:7] = [0, 1, 0, 0]
    env.set_state(upside_down, np.zeros((8, 18)))
    assert env.terminated().all()


def _go2_model_with(params, xml=str(GO2_DIR / "scene.xml")):
    """A plain MjModel carrying one env's GO2_RANDOMIZATION draw, written by hand from the table's meaning."""
    m = mujoco.MjModel.from_xml_path(xml)
    base = m.body("base").id
    m.dof_damping[6:], m.dof_frictionloss[6:], m.dof_armature[6:] = (params[k] for k in
                                                                     ("joint_damping", "joint_friction", "armature"))
    m.geom_friction[:, 0] = params["friction"]
    m.body_mass[base] += params["added_mass"]
    m.body_ipos[base] += [params["com_x"], params["com_y"], params["com_z"]]
    m.opt.impratio = 10 ** params["log10_impratio"]
    m.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC if params["elliptic_cone"] > 0.5 else mujoco.mjtCone.mjCONE_PYRAMIDAL
    s = params["contact_softness"]  # from the default solimp (0.9, 0.95, 0.001) to Menagerie's feet' (0.015, 1, 0.022)
    m.geom_solimp[:, :3] = [0.9 - 0.885 * s, 0.95 + 0.05 * s, 0.001 + 0.021 * s]
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return m


def _go2_step_matches(env, models):
    """One physics substep of every env equals mj_step on models[i] from the same state and torques."""
    before = [(env.qpos[i].copy(), env.qvel[i].copy()) for i in range(env.num_envs)]
    env.step(torch.randn(env.num_envs, 12))
    for i, m in enumerate(models):
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:], d.ctrl[:] = *before[i], env.tau[i]
        mujoco.mj_step(m, d)
        np.testing.assert_allclose(env.qpos[i], d.qpos, rtol=0, atol=1e-12)


def test_go2_randomisation_changes_the_simulated_model_within_its_ranges():
    rand = _go2_make("Go2", 16, randomize=True, noise=True, frame_skip=1)
    rand.reset()
    first = {k: v.copy() for k, v in rand.params.items()}
    for k, (low, high) in envs.GO2_RANDOMIZATION.items():
        v = rand.params[k]
        assert np.all((v >= low) & (v <= high)) and np.ptp(v) > 0.3 * (high - low), k
    assert 0 < np.mean(rand.opt_cone == mujoco.mjtCone.mjCONE_ELLIPTIC) < 1
    assert rand.opt_impratio.min() < 3 and rand.opt_impratio.max() > 30
    # The batch simulates each env with its own draw: the same substep as a model carrying that draw.
    _go2_step_matches(rand, [_go2_model_with({k: v[i] for k, v in first.items()}) for i in range(16)])
    np.testing.assert_allclose(rand.critic_observation()[:, -len(first):], np.stack(list(first.values()), 1))
    rand.reset()  # drawn again every episode
    assert all(not np.allclose(rand.params[k], first[k]) for k in first)
    assert not np.allclose(rand.observation(), rand.observation())  # fresh noise on every read
    # Off: the model's own values, the plain model's physics, no noise, the gains as trained.
    plain = _go2_make("Go2", 4, frame_skip=1)
    plain.reset()
    np.testing.assert_array_equal(plain.observation(), plain.observation())
    m = plain.model
    nominal = {"joint_damping": 0.01, "joint_friction": 0.0, "armature": 0.01, "friction": 1.0, "kp_factor": 1.0,
               "kd_factor": 1.0, "motor_strength": 1.0, "log10_impratio": 1.0, "elliptic_cone": 0.0,
               "contact_softness": 0.0}
    assert all(np.all(plain.params[k] == nominal.get(k, 0.0)) for k in envs.GO2_RANDOMIZATION)
    assert not hasattr(plain, "dof_damping") and (m.opt.impratio, m.opt.cone) == (10, mujoco.mjtCone.mjCONE_PYRAMIDAL)
    _go2_step_matches(plain, [mujoco.MjModel.from_xml_path(plain.xml)] * 4)
    pushed = _go2_make("Go2", 4, randomize=True, push_interval_steps=2)
    pushed.reset()
    pushed.step(torch.zeros(4, 12))
    v = pushed.qvel[:, :2].copy()
    pushed.step(torch.zeros(4, 12))
    assert np.abs(pushed.qvel[:, :2] - v).max() > 0.1


def test_go2_corner_draws_put_every_quantity_at_an_end_of_its_range():
    ranges = envs.GO2_RANDOMIZATION
    at_end = lambda env, k: np.isin(env.params[k], ranges[k])  # noqa: E731
    corners = _go2_make("Go2", 64, randomize=True, randomize_corner_prob=1.0, frame_skip=1)
    corners.reset()
    for k in ranges:  # every env at a corner, both ends of every range drawn
        assert at_end(corners, k).all() and len(np.unique(corners.params[k])) == 2, k
    np.testing.assert_array_equal(corners.dof_damping[:, 6], corners.params["joint_damping"])  # and simulated
    half = _go2_make("Go2", 400, randomize=True, randomize_corner_prob=0.5, frame_skip=1)
    half.reset()
    corner = np.all([at_end(half, k) for k in ranges], 0)
    assert 0.4 < corner.mean() < 0.6 and not np.any([at_end(half, k)[~corner] for k in ranges])
    # Off by default: the same uniform draws as before the option (same generator stream).
    default, off = (_go2_make("Go2", 8, randomize=True, **kw) for kw in ({}, {"randomize_corner_prob": 0.0}))
    default.reset(), off.reset()
    assert all(np.array_equal(default.params[k], off.params[k]) and not at_end(off, k).any() for k in ranges)
    with pytest.raises(ValueError, match="randomize_corner_prob must be in"):
        _go2_make("Go2", 2, randomize_corner_prob=1.5)


def test_go2_history_frames_are_the_observations_the_policy_saw():
    env = envs.make("Go2", num_envs=6, seed=0, history=3, max_episode_steps=4)  # noise on, resets at step 4
    obs = env.reset().numpy()
    assert obs.shape == (6, 135) and env.export_metadata()["obs_history"] == 3
    np.testing.assert_array_equal(obs[:, 45:90], obs[:, :45])  # a new episode repeats its first frame
    np.testing.assert_array_equal(obs[:, 90:], obs[:, :45])
    frames = [obs[:, :45]]  # what the policy saw this episode
    for t in range(1, 7):
        obs, _, _, truncated, info = env.step(torch.zeros(6, 12))
        obs, final = obs.numpy(), info["final_obs"].numpy()
        np.testing.assert_array_equal(final[:, 45:], np.concatenate([frames[-1], frames[max(len(frames) - 2, 0)]], 1))
        if t == 4:
            assert truncated.all()
            np.testing.assert_array_equal(obs[:, 45:], np.tile(obs[:, :45], 2))  # the new episode starts afresh
            frames = [obs[:, :45]]
        else:
            np.testing.assert_array_equal(obs, final)
            frames.append(obs[:, :45])
    env.close()


def test_go2_mirror_maps_are_the_mirrored_robots_observation_and_action():
    # gait clock at 1 Hz: half a cycle is 25 control steps, so the mirrored robot's clock can be set exactly
    env = envs.make("Go2", num_envs=2, seed=0, randomize=False, noise=False, history=3, gait_frequency=1.0)
    env.reset()
    index, sign, a_index, a_sign = env.mirror_maps()
    assert sorted(index) == list(range(env.obs_dim)) and sorted(a_index) == list(range(12))
    x = np.random.default_rng(0).normal(size=env.obs_dim)
    np.testing.assert_array_equal((x[index] * sign)[index] * sign, x)  # an involution
    rng = np.random.default_rng(1)
    q, v = env.qpos.copy(), env.qvel.copy()
    quat = rng.normal(size=4) + [3, 0, 0, 0]
    q[0, :7] = [0.3, 0.2, 0.3, *(quat / np.linalg.norm(quat))]
    q[0, 7:], v[0] = envs.GO2_DEFAULT_Q + rng.normal(0, 0.2, 12), rng.normal(0, 0.5, 18)
    # the mirror image by hand: y -> -y, the quaternion's x and z flip, the legs swap with the hips negated
    swap = lambda j: j[[3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8]] * np.tile([-1, 1, 1], 4)
    q[1, :7] = q[0, :7] * [1, -1, 1, 1, -1, 1, -1]
    q[1, 7:], v[1, :6], v[1, 6:] = swap(q[0, 7:]), v[0, :6] * [1, -1, 1, -1, 1, -1], swap(v[0, 6:])
    env.set_state(q, v)
    env.commands[:] = [[0.5, 0.3, 0.4], [0.5, -0.3, -0.4]]
    env.last_action[0] = rng.normal(size=12)
    env.last_action[1] = swap(env.last_action[0])
    env.gait_tick[:] = [7, 32]
    o = env.clean_observation()
    np.testing.assert_allclose(o[1], o[0][index[:env.frame_dim]] * sign[:env.frame_dim], atol=1e-12)
    action = rng.normal(0, 0.5, 12)  # the mirrored action keeps the two mirror images (the model is symmetric)
    for _ in range(10):
        obs, *_ = env.step(torch.tensor(np.stack([action, action[a_index] * a_sign]), dtype=torch.float32))
    obs = obs.numpy()
    np.testing.assert_allclose(obs[1], obs[0][index] * sign, atol=5e-3)
    assert np.abs(obs[1] - obs[0]).max() > 0.1  # not trivially: the two robots do differ
    env.close()


def test_go2_feet_air_time_pays_air_time_past_its_target_at_each_touchdown():
    for target in (0.5, 0.1):  # legged_gym's default, mujoco_playground's
        env = _go2_make("Go2", 8, randomize=True, feet_air_time_target=target)
        env.reset()
        env.commands[:4] = [0.5, 0.0, 0.0]  # moving: paid
        env.commands[4:] = 0.0  # standing: never paid
        touchdowns = 0
        for _ in range(60):
            before = env.pre_step()
            env.step(torch.randn(8, 12) * 0.5)
            term = env.reward_terms(before, env.last_action)["feet_air_time"]
            kept = env.ep_length > 0
            brute = [sum(env.air_time_at_touchdown[i, f] - target for f in range(4) if env.first_contact[i, f])
                     * (np.hypot(*env.commands[i, :2]) > 0.1) for i in range(8)]
            np.testing.assert_allclose(term[kept], (1.0 * np.array(brute) * env.dt)[kept])
            touchdowns += env.first_contact[:4].sum()
        assert touchdowns > 0
    with pytest.raises(ValueError, match="feet_air_time_target must be a finite number > 0"):
        _go2_make("Go2", 2, feet_air_time_target=0.0)


@pytest.mark.parametrize("hold", [0.0, 0.5])
def test_go2_gait_clock_is_observed_and_scores_the_feet_against_its_trot(hold):
    f, apex = 2.5, 0.12
    env = _go2_make("Go2Stairs", 6, randomize=True, gait_frequency=f, foot_height_target=apex, history=2,
                    gait_swing_hold=hold, reward_scales={"gait_contact": 0.3, "gait_swing_height": -20.0})
    assert env.frame_dim == 47 and env.obs_dim == 2 * 47
    assert [t["name"] for t in env.export_metadata()["obs_terms"]][-1] == "gait_clock"
    assert env.export_metadata()["gait_frequency"] == f
    obs = env.reset().numpy()
    np.testing.assert_allclose(obs[:, 45:47], [[0.0, 1.0]] * 6)  # phase 0 at the episode start
    env.commands[:3], env.commands[3:] = [0.5, 0.0, 0.0], 0.0  # moving: scored; standing: never
    env.steering[:] = False  # the commands stay as set
    scored = np.zeros(2)
    for _ in range(30):
        before = env.pre_step()
        obs, *_ = env.step(torch.randn(6, 12) * 0.5)
        kept = env.ep_length > 0
        terms = env.reward_terms(before, env.last_action)
        for i in np.flatnonzero(kept):  # brute force, foot by foot: FL and RR in phase, FR and RL half a cycle on
            phase = (env.ep_length[i] * f * env.dt) % 1
            np.testing.assert_allclose(obs[i, 45:47].numpy(), [np.sin(2 * np.pi * phase), np.cos(2 * np.pi * phase)],
                                       atol=1e-6)
            contact, height = env.foot_contacts[i], env.foot_height[i]
            # a foot's height: its sphere's lowest point above the step under it; in contact, on the ground
            feet = np.stack([env.sensor(f"{leg}_foot_pos")[i] for leg in GO2_LEGS])
            np.testing.assert_allclose(height, feet[:, 2] - env.foot_radius - env.terrain_height(feet[:, :2]))
            assert np.all(height[contact] < 0.01)
            match, cost = 0.0, 0.0
            for foot, offset in enumerate((0.0, 0.5, 0.5, 0.0)):
                p = (phase + offset) % 1
                stance = p < 0.5
                match += contact[foot] == stance
                if not stance:
                    tent = 1 - abs(2 * (2 * p - 1) - 1)  # 0 at lift-off and touchdown, 1 at mid-swing
                    ref = apex * min(1.0, tent / (1 - hold))  # hold > 0: the apex over that share of the swing
                    cost += (height[foot] - ref) ** 2
            moving = i < 3
            np.testing.assert_allclose(terms["gait_contact"][i], 0.3 * match / 4 * moving * env.dt, atol=1e-12)
            np.testing.assert_allclose(terms["gait_swing_height"][i], -20.0 * cost * moving * env.dt, rtol=1e-9,
                                       atol=1e-15)
            scored += [terms["gait_contact"][i] != 0, terms["gait_swing_height"][i] != 0]
    assert scored.min() > 0
    past = env.step(torch.zeros(6, 12))[0].numpy()  # the frame before is the observation of the step before
    kept = env.ep_length > 1
    assert kept.any()
    np.testing.assert_allclose(past[kept, 47 + 45:], obs[kept, 45:47].numpy(), atol=1e-6)
    assert _go2_make("Go2", 2).frame_dim == 45  # off by default: the 45-dim frame
    with pytest.raises(ValueError, match="gait_frequency must be a finite number >= 0"):
        _go2_make("Go2", 2, gait_frequency=-1.0)


def test_go2_forward_commands_never_walk_backward():
    both = _go2_make("Go2", 2000, zero_command_prob=0.0)
    both.reset()
    fwd = _go2_make("Go2", 2000, zero_command_prob=0.0, forward_commands=True)
    fwd.reset()
    assert (both.commands[:, 0] < -0.2).mean() > 0.3  # off: ~40 % walk backward faster than 0.2
    assert (fwd.commands[:, 0] >= 0).all() and (fwd.commands[:, 0] > 0.5).mean() > 0.4  # on: the same draws, |vx|
    np.testing.assert_array_equal(np.abs(fwd.commands[:, 1:]), np.abs(both.commands[:, 1:]))
    assert (both.commands[:, 2] != 0).all()  # each axis keeps its draw: only a whole or tiny xy command is zero


def test_go2_heading_command_steers_to_the_drawn_heading():
    env = _go2_make("Go2", 64, heading_command=True, zero_command_prob=0.3, command_resample_steps=3)
    env.reset()
    for _ in range(5):  # across a resample
        env.step(torch.randn(64, 12) * 0.3)
        R = np.zeros((64, 9))
        for i, q in enumerate(env.base_quat):
            mujoco.mju_quat2Mat(R[i], q)
        yaw = np.arctan2(R[:, 3], R[:, 0])  # heading of the body x axis in the world
        error = np.angle(np.exp(1j * (env.heading - yaw)))
        s = env.steering
        assert 0 < s.sum() < 64
        np.testing.assert_allclose(env.commands[s, 2], np.clip(0.5 * error[s], -1, 1), atol=1e-9)
        assert np.all(env.commands[~s] == 0)  # a zero command is not steered: stand
        np.testing.assert_allclose(env.observation()[:, 6:9], env.commands * [2.0, 2.0, 0.25])
    # Off (the default), the drawn yaw rate holds until the next resample.
    off = _go2_make("Go2", 8)
    off.reset()
    drawn = off.commands.copy()
    for _ in range(5):
        off.step(torch.randn(8, 12) * 0.3)
    np.testing.assert_array_equal(off.commands, drawn)


def test_go2_curriculum_state_resumes_the_levels_and_ignores_other_keys():
    env = _go2_make("Go2Stairs", 8, init_max_level=9)
    state = env.curriculum_state()
    assert list(state) == ["level"] and _go2_make("Go2", 2).curriculum_state() == {}
    resumed = _go2_make("Go2Stairs", 8, init_max_level=0)
    # an older checkpoint's keys (a randomisation ramp's env_steps) and a batch of another size are ignored
    resumed.load_curriculum_state({**state, "env_steps": torch.tensor([123.0])})
    np.testing.assert_array_equal(resumed.level, env.level)
    other = _go2_make("Go2Stairs", 4, init_max_level=0)
    other.load_curriculum_state(state)
    assert not other.level.any()
    _go2_make("Go2", 2).load_curriculum_state({"env_steps": torch.tensor([1.0])})


def test_go2_stairs_builds_and_steps():
    with open(str(GO2_DIR / "scene_stairs.xml")) as f:
        assert f.read() == envs.go2_stairs_xml()
    env = _go2_make("Go2Stairs", 4, randomize=True, noise=True)
    assert env.obs_dim == 45 and env.critic_obs_dim == 45 + 7 + len(envs.GO2_RANDOMIZATION) + 35
    env.reset()
    np.testing.assert_allclose(env.qpos[:, 0], env.level * envs.STAIRS_TILE)
    assert np.all(_go2_make("Go2Stairs", 4, init_max_level=0).level == 0)
    high = _go2_make("Go2Stairs", 64, init_min_level=6, init_max_level=9).level
    assert high.min() == 6 and high.max() == 9
    for _ in range(10):
        obs, r, term, trunc, info = env.step(torch.randn(4, 12) * 0.3)
        assert torch.isfinite(env.critic_obs()).all()
    # The rasterised height map agrees with ray casts down onto the generated boxes.
    m, d = env.model, mujoco.MjData(env.model)
    mujoco.mj_forward(m, d)
    for x, y in np.random.default_rng(0).uniform([-3, -8], [57, 8], (200, 2)):
        dist = mujoco.mj_ray(m, d, np.array([x, y, 3.0]), np.array([0, 0, -1.0]), None, 1, -1, np.zeros(1, np.int32))
        assert abs(3.0 - dist - env.terrain_height(np.array([x, y]))) < 1e-6
    # Curriculum: walking out of the pit moves an env up a level.
    level = env.level.copy()
    env.qpos[:, 0] += 3.0
    env.ep_length[:] = 500
    env._reset_rows(np.arange(4))
    assert np.all((env.level == level + 1) | (level == envs.STAIRS_LEVELS - 1))
    # Without it (legged_gym terrain.curriculum False) every env stays on the level it was drawn on.
    fixed = _go2_make("Go2Stairs", 64, curriculum=False, init_max_level=9)
    level = fixed.level.copy()
    assert level.min() == 0 and level.max() == 9
    for moved in (3.0, 0.0):  # out of the pit (up, with the curriculum), and standing (down)
        fixed.qpos[:, 0] = level * envs.STAIRS_TILE + moved
        fixed.ep_length[:] = 500
        fixed._reset_rows(np.arange(64))
        np.testing.assert_array_equal(fixed.level, level)
    assert env.metrics() == {"terrain_level": env.level.mean(), "stairs_rise": envs.STAIRS_RISE[env.level].mean()}
    assert env.step(torch.zeros(4, 12))[-1]["metrics"]["terrain_level"] == env.level.mean()


def test_go2_clutter_builds_steps_and_its_heights_are_the_obstacles():
    env = _go2_make("Go2Clutter", 4, randomize=True, noise=True)
    n_obst = sum(count for _, count, *_ in envs.GO2_CLUTTER)
    assert env.obs_dim == 45 and env.critic_obs_dim == 45 + 7 + len(envs.GO2_RANDOMIZATION) + 35
    assert 2 * env.obstacle_radius.max() <= 0.04 + 1e-9 and len(env.obstacle_mocap) == n_obst
    env.reset()
    xy = env.obstacles_xy().copy()
    dist = np.linalg.norm(xy - env.qpos[:, None, :2], axis=-1)
    assert dist.min() >= env.clutter_clear and dist.max() <= env.clutter_radius  # none under the robot at spawn
    for _ in range(10):
        env.step(torch.randn(4, 12) * 0.3)
        assert torch.isfinite(env.critic_obs()).all()
    # One that is far behind is placed again in the ring around the robot; a new episode scatters all of them.
    env.mocap_pos[0, env.obstacle_mocap[0], :2] = env.qpos[0, :2] + [10.0, 0.0]
    env.step(torch.zeros(4, 12))
    assert np.linalg.norm(env.obstacles_xy() - env.qpos[:, None, :2], axis=-1).max() <= env.clutter_radius
    env._reset_rows(np.arange(4))
    assert not np.allclose(env.obstacles_xy(), xy)
    # Heights equal ray casts onto the obstacles; near the robot (the critic's grid) the 12 nearest suffice.
    m, d, rng = env.model, mujoco.MjData(env.model), np.random.default_rng(0)
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = env.qpos[0], env.mocap_pos[0], env.mocap_quat[0]
    d.qpos[2] = 5.0  # the robot out of the rays' way
    mujoco.mj_forward(m, d)
    pts = env.obstacles_xy()[0][rng.integers(0, n_obst, 200)] + rng.normal(0, 0.02, (200, 2))
    h = env.terrain_height(np.broadcast_to(pts, (4,) + pts.shape).copy(), nearest=n_obst)[0]
    gid = np.zeros(1, np.int32)
    for (x, y), height in zip(pts, h):
        ray = mujoco.mj_ray(m, d, np.array([x, y, 1.0]), np.array([0, 0, -1.0]), None, 1, -1, gid)
        assert abs(1.0 - ray - height) < 1e-9
    assert (h > 0).sum() > 50 and h.max() <= 0.04 + 1e-9
    near = env.qpos[:, None, :2] + rng.uniform(-0.9, 0.9, (4, 500, 2))
    np.testing.assert_array_equal(env.terrain_height(near), env.terrain_height(near, nearest=n_obst))


def test_go2_clutter_curriculum_sinks_obstacles_by_level_and_moves_levels_by_the_path_covered():
    env = _go2_make("Go2Clutter", 4, clutter_levels=4, init_max_level=1)
    assert set(env.level) <= {0, 1} and _go2_make("Go2Clutter", 2).metrics() == {}
    env.level[:] = [0, 1, 2, 3]
    env.reset()
    r, z = env.obstacle_radius, env.mocap_pos[:, env.obstacle_mocap, 2]
    np.testing.assert_allclose(z + r, 2 * r * (env.level[:, None] + 1) / 4)  # tops at (level + 1) / 4 of 2 r
    # Heights equal ray casts onto the floor and the sunk obstacles (level 0: a quarter of each stands out).
    m, d, rng = env.model, mujoco.MjData(env.model), np.random.default_rng(1)
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = env.qpos[0], env.mocap_pos[0], env.mocap_quat[0]
    d.qpos[2] = 5.0
    mujoco.mj_forward(m, d)
    pts = env.obstacles_xy()[0][rng.integers(0, len(r), 200)] + rng.normal(0, 0.02, (200, 2))
    h = env.terrain_height(np.broadcast_to(pts, (4,) + pts.shape).copy(), nearest=len(r))[0]
    for (x, y), height in zip(pts, h):
        ray = mujoco.mj_ray(m, d, np.array([x, y, 1.0]), np.array([0, 0, -1.0]), None, 1, -1, np.zeros(1, np.int32))
        assert abs(1.0 - ray - height) < 1e-9
    assert (h > 0).sum() > 30 and h.max() <= 0.25 * 0.04 + 1e-9
    # Up past 60 % of a whole episode's commanded path, down below 30 %, from above the top to a random level.
    env.ep_length[:], env.asked[:], env.walked[:] = 500, 5.0, [7.0, 2.0, 5.0, 8.0]  # 10 m asked per episode
    env._reset_rows(np.arange(4))
    assert env.level[:3].tolist() == [1, 0, 2] and 0 <= env.level[3] < 4
    assert not env.walked.any() and not env.asked.any()
    level = env.level.copy()
    env.ep_length[:], env.asked[:] = 1000, 0.5  # commands that asked for less than 1 m: no change
    env._reset_rows(np.arange(4))
    assert np.array_equal(env.level, level) and env.metrics() == {"clutter_level": level.mean()}
    for _ in range(3):
        env.step(torch.zeros(4, 12))
    np.testing.assert_allclose(env.asked, 3 * env.dt * np.linalg.norm(env.commands[:, :2], axis=1))


# ===================================================================== go2_deploy.py

@functools.cache
def _go2_export_metadata():
    """The Go2 task's export metadata, as JSON (each caller decodes its own copy)."""
    return json.dumps(envs.make("Go2", num_envs=1, seed=0).export_metadata())


def _go2_metadata(obs_dim=45, history=1):
    return {"format": "flowcritic-policy/1", "env": "Go2", "critic": "flow", "obs_dim": obs_dim, "act_dim": 12,
            "action_low": [-100.0] * 12, "action_high": [100.0] * 12, "global_step": 0,
            **json.loads(_go2_export_metadata()), "obs_history": history}


def _untrained_policy(path, net_obs_dim=45, meta_obs_dim=45, out_gain=1.0, history=1, **meta):
    """An exported policy as flowcritic.py writes it; out_gain scales the last layer (1: near-zero actions);
    meta overrides metadata fields."""
    torch.manual_seed(0)
    actor = fc.Actor(net_obs_dim, 12, (64, 64))
    with torch.no_grad():
        actor.mean[-1].weight.mul_(out_gain)
    fc.export_policy(str(path), actor, fc.Normalizer(net_obs_dim), {**_go2_metadata(meta_obs_dim, history), **meta})
    return str(path)


def _random_go2_state(model, rng):
    """A tilted, yawed, moving Go2: any frame or ordering mix-up shows in the observation."""
    qpos, qvel = model.qpos0.copy(), rng.normal(size=model.nv)
    yaw, tilt = rng.uniform(-np.pi, np.pi), np.array([1.0, 0.15, -0.1, 0.0]) / np.linalg.norm([1.0, 0.15, -0.1])
    mujoco.mju_mulQuat(qpos[3:7], np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]), tilt)
    qpos[2] = 0.3
    qpos[7:] = np.array(_go2_metadata()["default_joint_pos"]) + rng.normal(size=12) * 0.2
    return qpos, qvel


def _deploy_obs(model, qpos, qvel, meta, command, last_action, t=0.0):
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = qpos, qvel
    mujoco.mj_forward(model, data)
    robot = go2_deploy.Go2(model, meta["torque_limits"])
    gyro, quat = robot.imu(data)
    q, qdot = robot.encoders(data)
    return go2_deploy.observation(meta, gyro, quat, command, q, qdot, last_action, t)


@pytest.mark.parametrize("name,clock", [("Go2", 0.0), ("Go2Clutter", 0.0), ("Go2Stairs", 0.0), ("Go2Stairs", 2.5)])
def test_deploy_observation_equals_training_env_observation(name, clock):
    env = _go2_make(name, 1, randomize=True, gait_frequency=clock)
    meta = {**_go2_metadata(45 + 2 * bool(clock)), **env.export_metadata()}
    go2_deploy.check_metadata(meta)
    rng = np.random.default_rng(0)
    env.reset()
    for _ in range(5):
        qpos, qvel = _random_go2_state(env.model, rng)
        command, last_action = np.array([0.7, -0.4, 0.6]), rng.normal(size=12)
        env.commands[:] = command
        env.last_action[:] = last_action
        tick = rng.integers(0, 1000)  # the env's clock after tick steps; go2_deploy's at tick x control_dt
        env.gait_tick[:] = tick
        obs_env = env.set_state(qpos[None], qvel[None])[0].numpy()
        obs_deploy = _deploy_obs(env.model, qpos, qvel, meta, command, last_action, tick * env.dt)
        assert obs_deploy.shape == obs_env.shape == (45 + 2 * bool(clock),)
        np.testing.assert_allclose(obs_deploy, obs_env, atol=1e-5)


@pytest.mark.parametrize("history,clock", [(1, 0.0), (3, 0.0), (3, 2.0)])
def test_deploy_loop_at_training_rate_reproduces_env_rollout(tmp_path, monkeypatch, history, clock):
    """Same policy, start state and command: go2_deploy at the training physics rate (its own sensors,
    observation, frame history, gait clock and PD) follows the training env's rollout (PD inside MuJoCo's
    actuators), and its clock reads as the env's at every control tick."""
    env = envs.make("Go2", num_envs=1, seed=0, noise=False, randomize=False, history=history, gait_frequency=clock)
    dim = env.frame_dim * history  # actions of ~0.1-1 below: it moves
    layout = {k: v for k, v in env.export_metadata().items() if k in ("obs_terms", "gait_frequency")}
    policy_path = _untrained_policy(tmp_path / "policy.pt", dim, dim, out_gain=10.0, history=history, **layout)
    frames, observation = [], go2_deploy.observation
    monkeypatch.setattr(go2_deploy, "observation", lambda *a: frames.append(observation(*a)) or frames[-1])
    meta = _go2_metadata()
    ticks, cmd = 100, (0.5, 0.0, 0.0)
    result = go2_deploy.run(go2_deploy.Args(policy=policy_path, xml=env.xml, cmd=cmd, duration=ticks * 0.02,
                                            physics_hz=round(1 / env.model.opt.timestep)))
    assert not result["fell"]
    model = mujoco.MjModel.from_xml_path(env.xml)
    data = mujoco.MjData(model)
    go2_deploy.Go2(model, meta["torque_limits"]).stand(model, data, np.array(meta["default_joint_pos"]))
    env.reset()
    env.commands[:], env.last_action[:] = cmd, 0.0
    obs, policy, vel = env.set_state(data.qpos[None].copy(), data.qvel[None].copy()), torch.jit.load(policy_path), []
    truth = go2_deploy.Go2(env.model, meta["torque_limits"])
    env_frames = [obs[0, :env.frame_dim].numpy()]
    for _ in range(ticks - 1):
        with torch.no_grad():
            obs, _, terminated, truncated, _ = env.step(policy(obs))
        assert not (terminated | truncated).any()
        env_frames.append(obs[0, :env.frame_dim].numpy())
        data.qpos[:], data.qvel[:] = env.qpos[0], env.qvel[0]
        vel.append(truth.base_velocity(data))
    skip = round(go2_deploy.TRANSIENT_S / 0.02)
    np.testing.assert_allclose(result["segments"][0]["vel"], np.mean(vel[skip - 1:], 0), atol=2e-3)
    assert abs(result["segments"][0]["vel"][0]) > 0.01  # the check is not vacuous
    assert len(frames) == ticks
    np.testing.assert_allclose(np.array(frames)[:, 45:], np.array(env_frames)[:, 45:], atol=1e-6)  # the clock


def test_deploy_heading_hold_closes_a_heading_loop_on_the_yaw_rate_command(tmp_path, monkeypatch):
    """--heading-hold: the command the policy sees has yaw rate wz + 0.5 x (held heading - heading), clipped to
    +-1 rad/s (legged_gym's heading command, as Go2Stairs trains, with the commanded rate fed forward); the held
    heading is the IMU's (quaternion) at the first tick, advanced by wz x dt each tick."""
    seen, observation = [], go2_deploy.observation
    monkeypatch.setattr(go2_deploy, "observation",
                        lambda meta, gyro, quat, command, *a: seen.append((np.array(quat), np.array(command)))
                        or observation(meta, gyro, quat, command, *a))
    policy = _untrained_policy(tmp_path / "policy.pt", 45, 45, out_gain=10.0)  # actions of ~0.1-1: it turns
    for wz in (0.0, 0.3):
        seen.clear()
        result = go2_deploy.run(go2_deploy.Args(policy=policy, cmd=(0.3, 0.1, wz), duration=2.0, heading_hold=True))
        assert result["heading_hold"] and result["segments"][0]["cmd"] == [0.3, 0.1, wz]  # scored against the command
        quat = np.array([q for q, _ in seen])
        yaw = np.arctan2(2 * (quat[:, 0] * quat[:, 3] + quat[:, 1] * quat[:, 2]),
                         1 - 2 * (quat[:, 2] ** 2 + quat[:, 3] ** 2))
        held = yaw[0] + wz * 0.02 * np.arange(len(seen))  # 50 Hz
        error = (held - yaw + np.pi) % (2 * np.pi) - np.pi
        commands = np.array([c for _, c in seen])
        np.testing.assert_allclose(commands[:, 2], np.clip(wz + 0.5 * error, -1, 1), atol=1e-9)
        np.testing.assert_array_equal(commands[:, :2], [[0.3, 0.1]] * len(seen))
        assert np.abs(commands[:, 2] - wz).max() > 1e-4  # it turned off the held heading (~2.5e-3 at wz 0), and was steered
    seen.clear()
    go2_deploy.run(go2_deploy.Args(policy=policy, cmd=(0.3, 0.1, 0.0), duration=0.2))
    assert np.all(np.array([c for _, c in seen]) == [0.3, 0.1, 0.0])  # off by default


def test_deploy_maps_actuators_and_imu_by_name_not_index(tmp_path):
    """Reversed actuator order and no IMU sensors (free-joint fallback): same torques, same observation."""
    src = (GO2_DIR / "go2.xml").read_text()
    lines = src.splitlines(keepends=True)
    motors = [i for i, line in enumerate(lines) if line.lstrip().startswith("<motor name=")]
    for i, j in zip(motors, reversed(motors)):
        lines[i] = src.splitlines(keepends=True)[j]
    text = "".join(lines)
    text = text[:text.index("<sensor>")] + text[text.index("</sensor>") + len("</sensor>"):]
    (tmp_path / "go2.xml").write_text(text)
    (tmp_path / "scene.xml").write_text((GO2_DIR / "scene.xml").read_text())
    ref = mujoco.MjModel.from_xml_path(str(GO2_DIR / "scene.xml"))
    shuffled = mujoco.MjModel.from_xml_path(str(tmp_path / "scene.xml"))
    assert shuffled.nsensor == 0 and shuffled.actuator(0).name == ref.actuator(ref.nu - 1).name
    meta, rng = _go2_metadata(), np.random.default_rng(1)
    qpos, qvel = _random_go2_state(ref, rng)
    command, last_action = np.array([0.5, 0.2, -0.3]), rng.normal(size=12)
    np.testing.assert_allclose(_deploy_obs(shuffled, qpos, qvel, meta, command, last_action),
                               _deploy_obs(ref, qpos, qvel, meta, command, last_action), atol=1e-6)
    robot, data = go2_deploy.Go2(shuffled, meta["torque_limits"]), mujoco.MjData(shuffled)
    tau = np.linspace(-5, 5, 12)
    robot.set_torques(data, tau)
    mujoco.mj_forward(shuffled, data)
    np.testing.assert_allclose(data.qfrc_actuator[robot.dadr], tau, atol=1e-9)


def test_deploy_two_second_run_emits_json():
    policy = str(GO2_DIR / "policy.pt")
    p = _python(DEPLOY, "--policy", policy, "--duration", "2")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert set(out) == {"fell", "sim_s", "terrain", "segments", "inference_ms_p50", "inference_ms_p99", "overruns",
                        "torque_peak", "torque_at_limit"}
    assert 0 < out["torque_peak"] and 0 <= out["torque_at_limit"] <= 1  # after the first second of the two
    assert out["terrain"] == "flat"
    assert not out["fell"] and abs(out["sim_s"] - 2.0) < 1e-6 and out["overruns"] == 0
    assert [s["cmd"] for s in out["segments"]] == [list(go2_deploy.DEFAULT_SCRIPT[0][0])]
    assert all(len(s["vel"]) == 3 and len(s["abs_err"]) == 3 for s in out["segments"])
    assert 0 < out["inference_ms_p50"] <= out["inference_ms_p99"]


def _deploy_args(tmp_path, **kw):
    return go2_deploy.Args(policy=_untrained_policy(tmp_path / "policy.pt"), **kw)


def test_deploy_terrains_build_and_step(tmp_path):
    flat = mujoco.MjModel.from_xml_path(str(GO2_DIR / "scene.xml"))
    for terrain, extra in (("clutter", None), ("stairs", 6)):
        rise = {"rise": 0.12} if terrain == "stairs" else {}  # --rise is refused off the stairs
        args = _deploy_args(tmp_path, terrain=terrain, cmd=(0.5, 0.0, 0.0), duration=0.5, **rise)
        model, step_under = go2_deploy.build_scene(args, seed=1)
        added = [g for g in range(model.ngeom) if model.geom_bodyid[g] == 0][1:]  # after the floor
        if terrain == "clutter":  # the training task's obstacles: same kinds, sizes and density
            assert [k[:4] for k in go2_deploy.CLUTTER] == [k[:4] for k in envs.GO2_CLUTTER]
            assert 100 < len(added) < 160 and 2 * model.geom_rbound[added].min() >= 0.02
            tops = model.geom_pos[added, 2] + model.geom_size[added, 0]
            assert tops.max() <= 0.04 + 1e-9 and np.all(np.linalg.norm(model.geom_pos[added, :2], axis=1) > 0.5)
            assert not np.allclose(go2_deploy.build_scene(args, seed=2)[0].geom_pos[added], model.geom_pos[added])
        else:
            assert len(added) == extra and np.isclose(model.geom_pos[added, 2] + model.geom_size[added, 2],
                                                      0.12 * np.arange(1, 7)).all()
            first = model.geom_pos[added[0], 0] - model.geom_size[added[0], 0]
            assert (step_under(first - 0.01, 0), step_under(first + 0.01, 0), step_under(first + 5, 0)) == (0, 1, 6)
        assert model.nq == flat.nq and model.nu == flat.nu
        result = go2_deploy.run(args)
        assert result["terrain"] == terrain and ("steps_climbed" in result) == (terrain == "stairs")
        assert result["sim_s"] == pytest.approx(0.5)


def test_deploy_stairs_fall_height_is_measured_from_the_lowest_tread_under_the_hips(tmp_path):
    """The fall check's base height on stairs: above the lowest tread under the four hips, not the tread under
    the base's centre, which with the centre just past a riser reads a walking robot as fallen."""
    args = _deploy_args(tmp_path, terrain="stairs", rise=0.15, cmd=(0.5, 0.0, 0.0), duration=0.5)
    model, step_under = go2_deploy.build_scene(args, seed=1)
    robot, data = go2_deploy.Go2(model, [23.7, 23.7, 35.55] * 4), mujoco.MjData(model)
    first = [g for g in range(model.ngeom) if model.geom_bodyid[g] == 0][1]  # the first step, after the floor
    riser = model.geom_pos[first, 0] - model.geom_size[first, 0]
    heights = []
    for x, yaw in ((riser + 5 * go2_deploy.STAIRS_TREAD + 0.05, 0.0),  # centre over the platform, hind hips tread 5
                   (riser + 5 * go2_deploy.STAIRS_TREAD + 0.05, np.pi),  # the same facing back: front hips behind
                   (riser + 5 * go2_deploy.STAIRS_TREAD + 1.0, 0.3),  # all four over the platform
                   (riser - 0.5, 0.0)):  # before the stairs
        data.qpos[robot.base_qadr:robot.base_qadr + 7] = [x, 0.0, 1.0, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        mujoco.mj_forward(model, data)
        heights.append((step_under(x, 0.0), go2_deploy.height_on_stairs(robot, data, step_under, 0.15)))
    np.testing.assert_allclose(heights, [(6, 1.0 - 5 * 0.15), (6, 1.0 - 5 * 0.15), (6, 1.0 - 6 * 0.15), (0, 1.0)])


@pytest.mark.parametrize("name", ["policy", "policy_stairs"])
def test_shipped_checkpoints_hold_the_shipped_policies(name):
    ckpt = fc.load_checkpoint(str(ROOT / "assets" / "go2" / (name.replace("policy", "checkpoint") + ".pt")))
    policy, meta = fc.load_policy(str(ROOT / "assets" / "go2" / f"{name}.pt"))
    sd = policy.state_dict()
    for k, v in ckpt["actor"].items():
        if k.startswith("mean."):
            assert torch.equal(v, sd["actor_mean." + k[5:]]), k
    assert all(torch.equal(ckpt["obs_norm"][k], sd["obs_norm." + k]) for k in ("mean", "var", "count"))
    assert ckpt["args"]["env"] == meta["env"] and ckpt["critic"] and ckpt["critic_opt"]["state"]  # a trained critic


def test_a_shipped_checkpoint_continues_its_chain_into_a_new_folder(tmp_path):
    assets = _files(ROOT / "assets" / "go2")
    ckpt = str(ROOT / "assets" / "go2" / "checkpoint.pt")
    step = torch.load(ckpt, weights_only=False)["global_step"]
    s = fc.train(fc.parse_args(["--resume", ckpt, "--total-timesteps", str(step + 512 * 16), "--run-dir",
                                str(tmp_path / "run"), "--eval-every", "0"]), quiet=True)
    assert s["global_step"] == step + 512 * 16 and s["resumed"]
    assert (tmp_path / "run" / "policy.pt").is_file() and _files(ROOT / "assets" / "go2") == assets


@pytest.mark.parametrize("name", ["policy", "policy_stairs"])
def test_shipped_onnx_policies_act_as_their_torchscript_ones(name):
    script, meta = go2_deploy.load_policy(str(ROOT / "assets" / "go2" / f"{name}.pt"))
    onnx_policy, onnx_meta = go2_deploy.load_policy(str(ROOT / "assets" / "go2" / f"{name}.onnx"))
    assert onnx_meta == meta
    obs = torch.randn(512, meta["obs_dim"], generator=torch.Generator().manual_seed(1)) * 3  # the clamp binds too
    with torch.inference_mode():
        a, b = script(obs), onnx_policy(obs)
    assert a.shape == b.shape == (512, 12) and (a - b).abs().max() < 1e-4, (a - b).abs().max()


def test_export_onnx_converts_a_policy_that_then_deploys_and_refuses_to_overwrite(tmp_path):
    src = _untrained_policy(tmp_path / "p.pt", out_gain=30.0)  # actions large enough to differ
    dst = tmp_path / "p.onnx"
    p = _python(DEPLOY, "--policy", src, "--export-onnx", str(dst))
    assert p.returncode == 0 and p.stdout.startswith(f"wrote {dst}") and p.stderr == "", p.stdout + p.stderr
    (script, _), (onnx_policy, meta) = go2_deploy.load_policy(src), go2_deploy.load_policy(str(dst))
    obs = torch.randn(64, 45, generator=torch.Generator().manual_seed(2))
    assert meta == _go2_metadata() and (script(obs) - onnx_policy(obs)).abs().max() < 1e-4
    runs = [json.loads(_python(DEPLOY, "--policy", f, "--duration", "1").stdout.splitlines()[-1]) for f in (src, str(dst))]
    assert runs[0]["fell"] == runs[1]["fell"] and np.allclose(runs[0]["segments"][0]["vel"], runs[1]["segments"][0]["vel"],
                                                              atol=0.02), runs
    before = dst.read_bytes()
    for argv, msg in ((["--policy", src, "--export-onnx", str(dst)], "exists; it is not overwritten"),
                      (["--policy", str(dst), "--export-onnx", str(tmp_path / "q.onnx")], "ONNX already")):
        p = _python(DEPLOY, *argv)
        assert p.returncode != 0 and msg in p.stderr and len(p.stderr.splitlines()) == 1, p.stderr
    assert dst.read_bytes() == before and not (tmp_path / "q.onnx").exists()
    (tmp_path / "garbage.onnx").write_bytes(b"\x00not a model" * 100)
    with pytest.raises(go2_deploy.DeployError, match="not an ONNX model"):
        go2_deploy.load_policy(str(tmp_path / "garbage.onnx"))


def test_deploy_refuses_bad_policy_without_traceback(tmp_path):
    _untrained_policy(tmp_path / "obs48.pt", net_obs_dim=48)  # metadata says 45, the network wants 48
    _untrained_policy(tmp_path / "meta48.pt", net_obs_dim=48, meta_obs_dim=48)  # obs_dim != sum of obs_terms
    (tmp_path / "garbage.pt").write_bytes(b"\x00not a policy" * 100)
    torch.jit.save(torch.jit.script(torch.nn.Linear(45, 12)), str(tmp_path / "nometa.pt"))
    ant_meta = {"format": "flowcritic-policy/1", "env": "Ant", "obs_dim": 105, "act_dim": 8}
    fc.export_policy(str(tmp_path / "ant.pt"), fc.Actor(105, 8, (8,)), fc.Normalizer(105), ant_meta)
    clock_terms = _go2_metadata()["obs_terms"] + [{"name": "gait_clock", "dim": 2, "scale": [1.0, 1.0]}]
    _untrained_policy(tmp_path / "noclock.pt", 47, 47, obs_terms=clock_terms)  # a clock without its frequency
    for name, msg in [("obs48.pt", "does not accept observations of size 45"), ("meta48.pt", "obs_dim 48 != 45"),
                      ("noclock.pt", "gait_clock needs a gait_frequency > 0"),
                      ("garbage.pt", "not a TorchScript file"), ("nometa.pt", "no readable metadata"),
                      ("missing.pt", "not found"), ("ant.pt", "trained on 'Ant', not on a Go2 task")]:
        with pytest.raises(go2_deploy.DeployError, match=msg):
            go2_deploy.load_policy(str(tmp_path / name))
    p = _python(DEPLOY, "--policy", str(tmp_path / "obs48.pt"))
    assert p.returncode != 0 and p.stdout == "", p.stdout
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert p.stderr.startswith("error: policy")


def test_deploy_refuses_bad_mjcf(tmp_path):
    policy = _untrained_policy(tmp_path / "policy.pt")
    (tmp_path / "broken.xml").write_text("<mujoco><worldbody><geom")
    (tmp_path / "nojoints.xml").write_text('<mujoco><worldbody><body><freejoint/><geom size="0.1"/></body>'
                                           '</worldbody></mujoco>')
    servo = (GO2_DIR / "go2.xml").read_text().replace("<motor name=", '<position kp="20" name=')
    (tmp_path / "go2.xml").write_text(servo)
    (tmp_path / "scene.xml").write_text((GO2_DIR / "scene.xml").read_text())
    for xml, msg in [("broken.xml", "cannot load MJCF"), ("nojoints.xml", "no joint FL_hip_joint"),
                     ("missing.xml", "cannot load MJCF"), ("scene.xml", "not a torque motor")]:
        with pytest.raises(go2_deploy.DeployError, match=msg):
            go2_deploy.run(go2_deploy.Args(policy=policy, xml=str(tmp_path / xml), duration=0.1))
    p = _python(DEPLOY, "--policy", policy, "--xml", str(tmp_path / "broken.xml"))
    assert p.returncode != 0 and "Traceback" not in p.stderr
    assert p.stderr.startswith("error: cannot load MJCF")


def test_deploy_refuses_metadata_it_cannot_run_and_a_scene_without_ground(tmp_path):
    """control_dt 0 ended in a ZeroDivisionError while the error message was built; a negative gain ran; a scene
    with no floor (or one the feet pass through, or one far below) ran and reported "fell": true, as if the policy
    had failed. Each is one line on stderr, a nonzero exit and nothing on stdout, before the loop starts."""
    _untrained_policy(tmp_path / "dt0.pt", control_dt=0)
    _untrained_policy(tmp_path / "kp.pt", kp=-20.0)
    _untrained_policy(tmp_path / "torque.pt", torque_limits=[0.0] * 12)
    policy = _untrained_policy(tmp_path / "policy.pt")
    (tmp_path / "go2.xml").write_text((GO2_DIR / "go2.xml").read_text())
    scene = (GO2_DIR / "scene.xml").read_text()
    floor = '<geom name="floor" size="0 0 0.05" type="plane"'
    assert scene.count(floor) == 1
    start = scene.index(floor)
    (tmp_path / "nofloor.xml").write_text(scene[:start] + scene[scene.index("/>", start) + 2:])
    (tmp_path / "visual.xml").write_text(scene.replace('contype="1" conaffinity="1"', 'contype="0" conaffinity="0"'))
    (tmp_path / "low.xml").write_text(scene.replace(floor, floor.replace("type=", 'pos="0 0 -1" type=')))
    (tmp_path / "same.xml").write_text(scene)  # the shipped scene, from another folder: runs
    cases = [(["--policy", str(tmp_path / "dt0.pt")], "metadata control_dt must be a finite number of seconds > 0"),
             (["--policy", str(tmp_path / "kp.pt")], "metadata kp must be a finite number > 0, got -20.0"),
             (["--policy", str(tmp_path / "torque.pt")], "metadata torque_limits must be 12 numbers > 0")] + [
        (["--policy", policy, "--xml", str(tmp_path / xml)], "the scene has no ground under the robot")
        for xml in ("nofloor.xml", "visual.xml", "low.xml")]
    runs = _run_forked([(DEPLOY, argv + ["--duration", "0.1"], tmp_path, os.environ) for argv, _ in cases]
                       + [(DEPLOY, ["--policy", policy, "--xml", str(tmp_path / "same.xml"), "--duration", "0.1"],
                           tmp_path, os.environ)])
    for (argv, msg), p in zip(cases, runs):
        assert p.returncode != 0 and p.stdout == "", (argv, p.stdout)
        assert len(p.stderr.splitlines()) == 1 and p.stderr.startswith("error: ") and msg in p.stderr, (argv, p.stderr)
    assert runs[-1].returncode == 0 and json.loads(runs[-1].stdout.splitlines()[-1])["fell"] is False, runs[-1].stderr


# ===================================================================== results/go2_eval.py

def _eval_args(tmp_path, **kw):
    return go2_eval.Args(policy=_untrained_policy(tmp_path / "policy.pt"), **kw)


def _strip_timing(result):
    return {k: v for k, v in result.items() if not k.startswith("inference")}


def test_eval_takes_every_deploy_flag_and_runs_the_same_loop(tmp_path, capsys):
    """results/go2_eval.py: go2_deploy's flags with the same defaults, plus its own (which go2_deploy refuses in one
    line that names the harness); with none of its own, a run prints what go2_deploy prints."""
    deploy, harness = ([(f.name, f.default) for f in cls.__dataclass_fields__.values()]
                       for cls in (go2_deploy.Args, go2_eval.Args))
    assert harness[:len(deploy)] == deploy
    assert sorted("--" + name.replace("_", "-") for name, _ in harness[len(deploy):]) == sorted(go2_deploy.EVAL_FLAGS)
    for flag in go2_deploy.EVAL_FLAGS:
        with pytest.raises(go2_deploy.DeployError, match=f"^{flag} is .*results/go2_eval.py"):
            go2_deploy.parse_args([flag, "1"])
        with pytest.raises(go2_deploy.DeployError, match=f"^{flag} is .*results/go2_eval.py"):
            go2_deploy.parse_args([f"{flag}=1"])
    with pytest.raises(go2_deploy.DeployError, match="Unrecognized options: --nope") as unknown:
        go2_deploy.parse_args(["--nope"])
    assert "go2_eval" not in str(unknown.value)  # a typo is a typo, not a harness flag
    kw = dict(terrain="stairs", rise=0.12, seed=4, cmd=(0.4, 0.0, 0.2), duration=1.5, heading_hold=True,
              clamp_targets=True, physics_hz=500)
    policy = _untrained_policy(tmp_path / "policy.pt", out_gain=10.0)  # actions of ~0.1-1: it moves
    runs = []
    for module in (go2_deploy, go2_eval):
        result = module.run(module.Args(policy=policy, **kw))
        runs.append((_strip_timing(result), [line for line in capsys.readouterr().out.splitlines()
                                              if not line.startswith(("policy inference", "simulated", "{"))]))
    assert runs[0] == runs[1] and runs[0][0]["steps_climbed"] >= 0 and len(runs[0][1]) > 8


def test_deploy_sensor_noise_is_the_training_envs_and_repeats_by_seed(tmp_path):
    for options in ({}, {"gait_frequency": 2.0}):  # the clock's columns are noise-free in both
        env = envs.make("Go2", num_envs=1, **options)
        meta = {**_go2_metadata(), **env.export_metadata()}
        np.testing.assert_allclose(go2_eval.sensor_noise_scale(meta), env.obs_noise, rtol=0, atol=1e-12)
        env.close()
    policy = str(GO2_DIR / "policy.pt")  # a walking policy, so that the noise changes its path
    run = lambda **kw: go2_eval.run(go2_eval.Args(policy=policy, cmd=(0.5, 0.0, 0.0), duration=2.0, **kw))
    a, b, again = (_strip_timing(run(sensor_noise=True, seed=s)) for s in (1, 2, 1))
    clean = _strip_timing(run())
    assert a == again and a != b and a != clean and clean["segments"] and not a["fell"]
    assert clean == _strip_timing(go2_deploy.run(go2_deploy.Args(policy=policy, cmd=(0.5, 0.0, 0.0), duration=2.0)))
    with pytest.raises(go2_deploy.DeployError, match="--sensor-noise"):
        go2_eval.run(go2_eval.Args(policy=policy, seed=3))  # flat and noise-free: a seed draws nothing
    with pytest.raises(go2_deploy.DeployError, match="flat ground has none"):
        go2_deploy.run(go2_deploy.Args(policy=policy, seed=3))


def test_adaptation_screens_append_one_row_each_and_resume(tmp_path, monkeypatch):
    """results/go2_adapt.py: one CSV row per (policy, screen), its falls and cells as go2_eval counts them; a
    second call skips what the CSV holds; an unknown screen is one error before any run; --plot draws the rows."""
    monkeypatch.setattr(go2_adapt, "CSV", str(tmp_path / "screens.csv"))
    monkeypatch.setitem(go2_adapt.SCREENS, "short", ["--variants", "--cmd", "0.5", "0", "0", "--duration", "2"])
    policy = str(GO2_DIR / "policy.pt")
    for _ in range(2):
        go2_adapt.main(["--screens", "short", policy])
    with open(tmp_path / "screens.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1 and rows[0]["policy"] == policy and rows[0]["history"] == "5"
    assert (rows[0]["runs"], rows[0]["falls"], rows[0]["cells_total"]) == ("6", "0", "6")
    assert 4 <= int(rows[0]["cells_met"]) <= 6  # the shipped policy tracks vx = 0.5 on the variants (deploy.md: 6)
    with pytest.raises(go2_eval.DeployError, match="--screens takes"):
        go2_adapt.main(["--screens", "bogus", policy])
    with pytest.raises(go2_eval.DeployError, match="not found"):  # a missing policy stops it before any screen
        go2_adapt.main(["--screens", "script", str(GO2_DIR / "policy_nominal.pt"), str(tmp_path / "none.pt")])
    with pytest.raises(go2_eval.DeployError, match="usage"):
        go2_adapt.main([])
    assert len(list(csv.DictReader(open(tmp_path / "screens.csv")))) == 1
    with open(tmp_path / "screens.csv", "a") as f:
        f.write(f"runs/x/policy_20.pt,5,163840,script,6,0,12,18\n{policy},5,0,script,6,0,15,18\n")
    go2_adapt.main(["--plot", str(tmp_path / "p.png")])
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_eval_variants_edit_the_model_and_load_in_the_loop(tmp_path, capsys):
    base = go2_deploy.build_scene(_deploy_args(tmp_path), 0)[0]
    robot = go2_deploy.Go2(base, [23.7, 23.7, 35.55] * 4)
    assert len(robot.feet) == 4 and {base.geom(g).name for g in robot.feet} == {f"{l}_foot" for l in GO2_LEGS}
    men = go2_deploy.build_scene(_deploy_args(tmp_path), 0)[0]
    go2_eval.apply_variant(men, robot, go2_eval.VARIANTS["menagerie"])  # Menagerie go2.xml's values
    assert (men.opt.cone, men.opt.impratio) == (mujoco.mjtCone.mjCONE_ELLIPTIC, 100)
    np.testing.assert_allclose(men.dof_damping[robot.dadr], 2.0)
    np.testing.assert_allclose(men.dof_frictionloss[robot.dadr], 0.2)
    assert np.all(men.geom_condim[robot.feet] == 6) and np.all(men.geom_priority[robot.feet] == 1)
    np.testing.assert_allclose(men.geom_friction[robot.feet], [[0.8, 0.02, 0.01]] * 4)
    np.testing.assert_allclose(men.geom_solimp[robot.feet, :3], [envs.GO2_SOLIMP[1]] * 4)  # contact_softness 1
    # Every variant's parameters lie inside the training ranges, and every variant runs in the deploy loop.
    ranges = envs.GO2_RANDOMIZATION
    for name, v in go2_eval.VARIANTS.items():
        for key, table in (("damping", "joint_damping"), ("frictionloss", "joint_friction"), ("armature", "armature"),
                           ("friction", "friction"), ("added_mass", "added_mass"), ("kp", "kp_factor"),
                           ("kd", "kd_factor"), ("strength", "motor_strength"), ("latency", "latency")):
            if key in v:
                assert ranges[table][0] <= v[key] <= ranges[table][1], (name, key)
        assert all(abs(c) <= ranges["com_x"][1] for c in v.get("com", ()))
        assert 1 <= v.get("impratio", 10) <= 100
    results = go2_eval.run(_eval_args(tmp_path, variants=True, duration=0.3))
    assert [r["variant"] for r in results] == list(go2_eval.VARIANTS) and all(r["sim_s"] > 0 for r in results)
    table = capsys.readouterr().out
    assert all(name in table for name in go2_eval.VARIANTS) and "falls" in table
    # A variant written as JSON edits runs exactly as the same named entry does.
    as_json = go2_eval.run(_eval_args(tmp_path, variant=json.dumps(go2_eval.VARIANTS["menagerie"]), duration=0.3))
    named = go2_eval.run(_eval_args(tmp_path, variant="menagerie", duration=0.3))
    assert _strip_timing(as_json) == _strip_timing(named) and as_json["segments"]


def test_eval_counts_the_segments_tracked_within_the_bars():
    seg = lambda cmd, err: {"cmd": cmd, "abs_err": err}  # noqa: E731
    script = [seg([0.5, 0, 0], [0.09, 0.5, 0.5]), seg([0, 0.4, 0], [0.5, 0.11, 0.5]), seg([0, 0, 0.8], [0.5, 0.5, 0.15]),
              seg([0, 0, 0], [0, 0, 0]), seg([0.5, 0.4, 0], [0, 0, 0])]  # stand and a mixed command: not counted
    walked = {"fell": False, "segments": script}
    fell_late = {"fell": True, "segments": script[:3]}  # fell in the third segment: none of its segments counts
    assert go2_eval.cells_within_bars([walked]) == (2, 3)  # vx 0.09 <= 0.1, vy 0.11 > 0.1, wz 0.15 <= 0.15
    assert go2_eval.cells_within_bars([walked, fell_late, {"fell": True, "segments": script[:1]}]) == (2, 9)


def test_eval_record_touches_nothing_without_a_renderer(tmp_path, monkeypatch):
    def no_opengl(*args, **kwargs):
        raise RuntimeError("no OpenGL context")

    monkeypatch.setattr(go2_eval.mujoco, "Renderer", no_opengl)
    model = mujoco.MjModel.from_xml_path(str(GO2_DIR / "scene.xml"))
    with pytest.raises(go2_deploy.DeployError, match="needs an OpenGL backend"):
        go2_eval.open_recorder(model, str(tmp_path / "run.mp4"), fps=25)
    assert list(tmp_path.iterdir()) == []
    # The JSON summary stays JSON when the simulation diverged: NaN and inf become null.
    assert go2_deploy.json_safe({"vel": [float("nan"), 0.5], "p99": float("inf"), "fell": True}) == \
        {"vel": [None, 0.5], "p99": None, "fell": True}


# ===================================================================== toy.py

def test_toy_quick_run_reports_what_it_computes_and_shows_the_known_structure(tmp_path):
    proc = _python(str(ROOT / "toy.py"), "--quick", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "toy.png").stat().st_size > 10_000
    result = json.loads(proc.stdout.strip().splitlines()[-1])

    # The same run in-process (same seeds, one thread, so the same numbers), every estimator per state.
    args = toy.parse_args(["--quick", "--out", str(tmp_path / "unused")])
    assert (args.seeds, args.grid) == (2, 21)
    assert toy.parse_args(["--quick", "--seeds", "3", "--out", str(tmp_path / "unused")]).seeds == 3  # given flags win
    _, states = toy.eval_grid(args.grid)
    masks, truth = toy.regions(states), toy.v_star(states)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        est = [toy.evaluate(args, *toy.train(args, seed), states) for seed in (1, 2)]
    finally:
        torch.set_num_threads(threads)

    def region_means(value):  # mean over each region's states, then over the seeds, as the JSON
        return {r: float(np.mean([value(e)[m].mean() for e in est])) for r, m in masks.items()}

    def region_medians(value):  # median over each region's states, then the mean over the seeds
        return {r: float(np.mean([value(e)[m].median() for e in est])) for r, m in masks.items()}

    def err(key):
        return region_means(lambda e: (e[key] - truth).abs())

    assert result == {"err_point": pytest.approx(err("point"), rel=1e-4),
                      "err_flow": pytest.approx(err("flow n=10 m=1"), rel=1e-4),
                      "cov_median": pytest.approx(region_medians(lambda e: e["flow cov n=10"]), rel=1e-4)}
    # Known structure (6 pairs of seeds gave: std ratio 6-8, median/MSE 0.24-0.51, errors/baseline <= 0.38):
    std, median = region_means(lambda e: e["flow std n=10"]), err("flow median n=10")
    assert std["noisy"] > 3 * std["quiet"]  # the flow puts its spread where the reward noise is (3.65 vs 0.01)
    assert median["noisy"] < 0.75 * result["err_point"]["noisy"]  # its median resists the tail MSE averages in
    baseline = float(truth[masks["quiet"]].abs().mean())  # the error of predicting 0
    assert max(result["err_point"]["quiet"], median["quiet"]) < 0.6 * baseline  # both learned V*
    exact = 0.01 * math.sqrt(2 / math.pi / 10)  # E|mean of 10 N(0, 0.01^2)|: the oracle rows' quiet error
    assert abs(err("oracle n=10 m=0")["quiet"] - exact) < 0.3 * exact


def test_toy_reward_distribution():
    torch.manual_seed(0)
    s = torch.tensor([[0.3, -0.2], [1.5, 1.5], [2.5, -2.9]])
    r = toy.sample_reward(s, 200_000)
    v = toy.v_star(s)
    assert torch.allclose(r.mean(1), v, atol=0.05)
    std = r.std(1)
    assert abs(std[0] - math.sqrt(0.8 * 0.05**2 + 0.2 * 10.0**2)) < 0.05
    assert torch.allclose(std[1:], torch.full((2,), 0.01), atol=1e-3)
    assert abs(toy.v_star(torch.tensor([[0.8, 0.8]]))[0] - 1.5) < 1e-2
    m = toy.regions(s)
    assert m["noisy"].tolist() == [True, False, False] and m["quiet"].tolist() == [False, True, False]
    assert m["ood"].tolist() == [False, False, True]


# ===================================================================== results/grid.py

_GRID_EXTRA = tiny_cli(env=None, total_timesteps=None, eval_every=128)  # grid.py gives the task and the steps


def _grid(tmp_path, *extra):
    return subprocess.run([sys.executable, str(ROOT / "results" / "grid.py"), "--out", str(tmp_path / "out"),
                    "--runs-dir", str(tmp_path / "runs"), "--readme", "", "--only", "main", "--tasks", "Hopper",
                    "--seeds", "1", "--steps", "256", "--jobs", "2", "--extra", " ".join(_GRID_EXTRA), *extra],
                   capture_output=True, text=True, timeout=300, cwd=ROOT)


def test_grid_driver_resumes_interrupted_runs_and_skips_finished_ones(tmp_path):
    (tmp_path / "out").mkdir()
    interrupted = tmp_path / "runs" / "cpu" / "Hopper_flow_s1"
    assert _run(*tiny_cli(seed=1, total_timesteps=128, eval_every=128, checkpoint_every=10, exp_name="cpu",
                          critic="flow", run_dir=interrupted)).returncode == 0
    (interrupted / "summary.json").unlink()  # as a stop leaves it: a checkpoint, no summary
    p = _grid(tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "--resume" in (interrupted / "stdout.log").read_text()
    rows = list(csv.DictReader(open(tmp_path / "out" / "runs.csv")))
    assert sorted((r["critic"], r["steps"]) for r in rows) == [("flow", "256"), ("mse", "256")]
    curves = list(csv.DictReader(open(tmp_path / "out" / "curves.csv")))
    assert sorted({(r["critic"], r["step"]) for r in curves}) == [(c, s) for c in ("flow", "mse") for s in ("0", "128", "256")]
    p = _grid(tmp_path)
    assert "2 of 2 runs done" in p.stdout and len(list(csv.DictReader(open(tmp_path / "out" / "runs.csv")))) == 2
    assert (tmp_path / "out" / "curves.png").exists()


def test_grid_lists_pending_runs_as_commands_that_run_at_once_and_append_under_a_lock(tmp_path):
    (tmp_path / "out").mkdir()
    p = _grid(tmp_path, "--list")
    cmds = p.stdout.splitlines()
    assert p.returncode == 0 and len(cmds) == 2 and all(" --run Hopper " in c for c in cmds), p.stdout + p.stderr
    procs = [subprocess.Popen(shlex.split(c), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for c in cmds]
    outs = [pr.communicate(timeout=300)[0] for pr in procs]  # two scheduler tasks at once
    assert all(pr.returncode == 0 for pr in procs), outs
    rows = grid.read_csv(str(tmp_path / "out" / "runs.csv"), grid.RUN_COLUMNS)  # valid: one header, whole rows
    assert sorted(r["critic"] for r in rows) == ["flow", "mse"]
    assert len(grid.read_csv(str(tmp_path / "out" / "curves.csv"), grid.CURVE_COLUMNS)) == 6
    assert _grid(tmp_path, "--list").stdout == ""  # nothing pending; a finished run asked again runs nothing
    again = subprocess.run(shlex.split(cmds[0]), capture_output=True, text=True)
    assert again.returncode == 0 and "1 of 1 runs done" in again.stdout
    assert len(grid.read_csv(str(tmp_path / "out" / "runs.csv"), grid.RUN_COLUMNS)) == 2


def test_grid_run_that_fails_exits_non_zero_for_the_scheduler(tmp_path):
    (tmp_path / "out").mkdir()
    p = subprocess.run([sys.executable, str(ROOT / "results" / "grid.py"), "--run", "Hopper", "mse", "cpu", "1", "--out",
                        str(tmp_path / "out"), "--runs-dir", str(tmp_path / "runs"), "--steps", "256", "--extra",
                        "--no-such-flag 1"], capture_output=True, text=True, timeout=120)
    assert p.returncode != 0 and "FAILED Hopper mse cpu 1" in p.stdout and "1 of 1 runs failed" in p.stderr, p.stdout + p.stderr
    assert not (tmp_path / "out" / "runs.csv").exists()


def test_grid_driver_stopped_by_a_signal_keeps_its_runs_and_starts_nothing(tmp_path):
    cmd = [sys.executable, str(ROOT / "results" / "grid.py"), "--out", str(tmp_path / "out"), "--runs-dir",
           str(tmp_path / "runs"), "--readme", "", "--only", "main", "--tasks", "Hopper", "--seeds", "2",
           "--steps", "100000", "--jobs", "2", "--extra", " ".join(_GRID_EXTRA)]
    (tmp_path / "out").mkdir()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    logs = [tmp_path / "runs" / "cpu" / f"Hopper_{c}_s1" / "stdout.log" for c in ("flow", "mse")]
    deadline = time.time() + 120
    while not all(l.exists() and "iter " in l.read_text() for l in logs) and time.time() < deadline:
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    out = p.communicate(timeout=120)[0]
    assert p.returncode == 128 + signal.SIGTERM, out
    assert out.count("start ") == 2 and out.count("stopped ") == 2 and "FAILED" not in out, out
    assert all((l.parent / "checkpoint.pt").exists() for l in logs)  # each run resumes where it stopped
    assert not (tmp_path / "out" / "runs.csv").exists()


def test_grid_output_into_a_closed_pipe_leaves_the_driver_supervising(monkeypatch):
    # `grid.py | head -1`: the driver must outlive its reader, or its runs would go on unsupervised
    read, write = os.pipe()
    os.close(read)
    out = os.fdopen(write, "w")
    monkeypatch.setattr(sys, "stdout", out)
    grid.say("start ...")
    grid.say("done ...")  # and after it, quietly
    out.close()  # what was left in the buffer goes nowhere, without an error


def test_grid_order_flow_and_mse_first_then_baselines_on_four_tasks_and_the_fifth_last():
    jobs = grid.grid(grid.TASKS, range(1, 6), range(1, 4))
    assert len(jobs) == len(set(jobs))
    kinds = [("main" if c in ("flow", "mse") and v == "cpu" and s <= 5 else "base" if c in ("avc", "cve", "qd") else
              "variant" if v in grid.SWEEP + grid.VARIANT_GRID or s == 6 else "other") for _, c, v, s in jobs]
    assert [k for k in kinds if k in ("main", "base")] == ["main"] * 50 + ["base"] * 45
    base = [t for (t, c, _, _), k in zip(jobs, kinds) if k == "base"]
    assert set(base[:36]) == set(grid.TASKS[:4]) and set(base[36:]) == {grid.TASKS[4]}
    after_main = max(i for i, k in enumerate(kinds) if k == "main") + 1
    n_var = len(set(jobs) & {j for j in jobs if j[2] in grid.SWEEP + grid.VARIANT_GRID or j[3] == 6})
    assert n_var == 3 * len(grid.SWEEP) + 5 + 25 * len(grid.VARIANT_GRID) - 3 * len(set(grid.SWEEP) & set(grid.VARIANT_GRID))
    assert kinds[after_main + 36:] == ["other"] * (len(jobs) - after_main - 45 - n_var) + ["base"] * 9 + ["variant"] * n_var
    sweep = grid.grid(grid.TASKS, range(1, 6), range(1, 4), ("sweep", "variants"))
    assert sweep[:9] == [(grid.ABLATION_TASK, "flow", v, s) for s in (1, 2, 3) for v in grid.SWEEP]  # the sweep first
    variants = [j for j in sweep[9:] if j[3] != 6]  # seed by seed: every variant on every task at seed s first
    assert [s for _, _, _, s in variants] == sorted(s for _, _, _, s in variants)
    assert grid.grid(grid.TASKS, range(1, 6), range(1, 4), ("baselines",)) == [j for j, k in zip(jobs, kinds)
                                                                               if k == "base"]


def _synthetic_rows():
    rows = [dict(env="Hopper", critic=c, variant="cpu", seed=s, eval_return=v)
            for c, vals in (("flow", [10, 11, 12]), ("mse", [1, 2, 3]), ("qd", [5, 5, 6])) for s, v in enumerate(vals)]
    rows += [dict(env="Ant", critic=c, variant="cpu", seed=s, eval_return=v)
             for c, vals in (("flow", [1, 5, 9]), ("mse", [2, 6, 8])) for s, v in enumerate(vals)]
    rows += [dict(env="Ant", critic="mse", variant="no_vclip", seed=9, eval_return=1e6)]  # not the cpu variant
    rows += [dict(env="Ant", critic="avc", variant="cpu", seed=1, eval_return=3.4)]  # one seed: no std
    return rows


def test_results_table_from_a_synthetic_csv():
    rows = _synthetic_rows()
    md = grid.table(rows).splitlines()
    hopper, ant = next(l for l in md if l.startswith("| Hopper")), next(l for l in md if l.startswith("| Ant"))
    assert "**11 ± 1 (3)**" in hopper and "| 2 ± 1 (3) |" in hopper
    assert "**5 ± 3 (3)**" in ant.split("|")[3] and "| 5 ± 4 (3) |" in ant  # sample std (ddof 1): 3.06 and 4
    assert ant.split("|")[4].strip() == "3 (1)"
    tests = grid.comparisons(rows)
    assert len(tests) == 3  # Hopper flow - mse and - qd, Ant flow - mse; one avc seed: no test
    vs = grid.versus(rows, tests).splitlines()  # FlowCritic - PPO, PPO_AVC, PPO_CVE, PPO_QD
    hopper, ant = next(l for l in vs if l.startswith("| Hopper")), next(l for l in vs if l.startswith("| Ant"))
    cells = [c.strip() for c in hopper.split("|")[2:6]]
    assert cells[0].startswith("+9 [") and cells[0].endswith("wins") and cells[1:3] == ["–", "–"]
    assert cells[3].startswith("+6 [") and cells[3].endswith("wins")  # flow 10-12 vs qd 5-6, after Holm
    assert ant.split("|")[2].strip().endswith("n.s.") and ant.split("|")[3].strip() == "–"
    assert not any(l.startswith("| Humanoid") for l in vs)


def test_grid_welch_and_holm_against_scipy_and_brute_force():
    from scipy import stats

    rng = np.random.default_rng(3)
    for na, nb in ((5, 5), (5, 3), (3, 3), (10, 5)):
        a, b = rng.normal(1, 2, na), rng.normal(0, 1, nb)
        d, lo, hi, p = grid.welch(a, b)
        va, vb = a.var(ddof=1) / na, b.var(ddof=1) / nb  # Welch-Satterthwaite by hand
        df = (va + vb) ** 2 / (va ** 2 / (na - 1) + vb ** 2 / (nb - 1))
        half = stats.t.ppf(0.975, df) * math.sqrt(va + vb)
        assert d == pytest.approx(a.mean() - b.mean()) and (lo, hi) == pytest.approx((d - half, d + half))
        assert p == pytest.approx(stats.ttest_ind(a, b, equal_var=False).pvalue)
        assert p == pytest.approx(2 * stats.t.sf(abs(d) / math.sqrt(va + vb), df))
    for m in (1, 2, 5, 19):
        for _ in range(50):
            p = rng.uniform(0, 0.2, m) ** rng.uniform(0.5, 3)
            adj = grid.holm(p)
            order = sorted(range(m), key=lambda i: p[i])
            for alpha in (0.01, 0.05, 0.1):  # Holm's step-down: reject the k-th smallest while p <= alpha / (m - k)
                reject = set()
                for k, i in enumerate(order):
                    if p[i] > alpha / (m - k):
                        break
                    reject.add(i)
                assert {i for i in range(m) if adj[i] <= alpha} == reject
            brute = [max(min(1, (m - k) * p[order[k]]) for k in range(r + 1)) for r in range(m)]
            assert [adj[i] for i in order] == pytest.approx(brute)


def test_grid_iqm_and_probability_of_improvement_against_direct_formulas():
    rng = np.random.default_rng(4)
    x = rng.normal(size=23)
    s = np.sort(x)[23 // 4: 23 - 23 // 4]  # rliable's IQM: scipy's trim_mean, int(n / 4) cut at each end
    assert grid.iqm(x) == pytest.approx(s.mean())
    a, b = np.array([1.0, 2, 3, 3]), np.array([3.0, 0, 5])
    direct = np.mean([1.0 if u > v else 0.5 if u == v else 0.0 for u in a for v in b])  # Mann-Whitney U / (n m)
    assert grid.improvement(a, b) == pytest.approx(direct) and grid.improvement(a, a) == 0.5
    # stratified: each task's runs are resampled within the task, normalised by PPO's mean and the random return
    rows = [dict(env=t, critic=c, variant=var, seed=s, eval_return=v) for t, c, var, vals in (
        ("Hopper", "mse", "cpu", [116.7, 216.7]), ("Hopper", "flow", "cpu", [316.7, 416.7, 366.7]),
        ("Ant", "mse", "cpu", [52.0, 52.0]), ("Ant", "flow", "cpu", [152.0, 52.0]),
        ("Hopper", "flow", "calibrated", [316.7, 116.7]), ("Ant", "flow", "calibrated", [52.0, 252.0]))
        for s, v in enumerate(vals)]
    agg = grid.aggregate(rows, reps=2000)
    assert list(agg) == ["FlowCritic", "FlowCritic calibrated"] and agg["FlowCritic"]["tasks"] == ["Hopper", "Ant"]
    # a variant against the paper's FlowCritic too: Hopper 0.5 / 6 (one tie), Ant (0 + 0.5 + 1 + 1) / 4
    assert "p_vs_flowcritic" not in agg["FlowCritic"]
    point, lo, hi = agg["FlowCritic calibrated"]["p_vs_flowcritic"]
    assert point == pytest.approx((0.5 / 6 + 2.5 / 4) / 2, abs=1e-4) and lo <= point <= hi
    assert "| FlowCritic | 2 |" in grid.aggregate_table(agg) and grid.aggregate_table(agg).splitlines()[2].endswith("| – |")
    hop = (np.array([316.7, 416.7, 366.7]) - 16.7) / (166.7 - 16.7)  # 2, 2.67, 2.33; Ant: (x + 48) / 100 = 2, 1
    assert agg["FlowCritic"]["iqm"][0] == pytest.approx(grid.iqm(np.r_[hop, 2.0, 1.0]), abs=1e-4)
    assert agg["FlowCritic"]["p_improvement"][0] == pytest.approx((1 + 0.75) / 2)  # Hopper all above; Ant 3 of 4
    for stat in ("iqm", "ppo_iqm", "p_improvement"):
        point, lo, hi = agg["FlowCritic"][stat]
        assert lo <= point <= hi
    assert agg["FlowCritic"]["p_improvement"][2] == 1.0 and agg["FlowCritic"]["p_improvement"][1] >= 0.5


def test_grid_records_the_weights_spread_merges_another_folder_and_tables_the_variants(tmp_path):
    mine, theirs = tmp_path / "mine", tmp_path / "theirs"
    for folder in (mine, theirs):
        folder.mkdir()
    stats = {k: {"mean": 0.5 + i / 10, "last_tenth": 0.9} for i, k in enumerate(grid.WEIGHT_STATS)}
    for job, folder in ((("Hopper", "flow", "cpu", 1), mine), (("Hopper", "mse", "cpu", 1), mine),
                        (("Hopper", "mse", "cpu", 2), mine), (("Hopper", "flow", "cpu", 2), theirs),
                        (("Hopper", "flow", "calibrated", 1), theirs), (("Hopper", "flow", "calibrated", 2), theirs)):
        run = tmp_path / "runs" / "_".join(map(str, job))
        run.mkdir(parents=True)
        (run / "summary.json").write_text(json.dumps(dict(
            global_step=256, eval_return=10.0 * job[3] + (job[1] == "flow"), episodic_return=1.0, wall_s=1.0, sps=256,
            cpu="x", bf16=False, eval_curve=[[0, 1.0], [256, 2.0]], commit="abc", clean=True, resumed=False,
            weights=stats if job[1] == "flow" else {k: {"mean": None, "last_tenth": None} for k in grid.WEIGHT_STATS})))
        grid.record(job, str(run), str(folder))
        grid.record(job, str(run), str(folder))  # recorded twice: kept once
    weights = grid.read_csv(str(theirs / "weights.csv"), grid.WEIGHT_COLUMNS)
    assert len(weights) == 3 and float(weights[0]["p5_all"]) == 0.5 and float(weights[0]["cov_p95_last"]) == 0.9
    assert len(grid.read_csv(str(mine / "weights.csv"), grid.WEIGHT_COLUMNS)) == 1  # PPO has no weights
    merge = [sys.executable, str(ROOT / "results" / "grid.py"), "--merge", str(theirs), "--out", str(mine), "--readme", ""]
    p = subprocess.run(merge, capture_output=True, text=True, cwd=tmp_path)  # runs of 256 steps, the grid's 1M
    assert p.returncode != 0 and "has 256 steps, this grid's runs 1,000,000" in p.stderr and len(p.stderr.splitlines()) == 1
    p = subprocess.run(merge + ["--steps", "256"], capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0 and p.stdout.startswith(f"merged 3 runs from {theirs}"), p.stdout + p.stderr
    rows = grid.read_csv(str(mine / "runs.csv"), grid.RUN_COLUMNS)
    assert len(rows) == 6 and len(grid.read_csv(str(mine / "curves.csv"), grid.CURVE_COLUMNS)) == 12
    md = grid.variants_table(rows, grid.comparisons(rows), grid.read_csv(str(mine / "weights.csv"), grid.WEIGHT_COLUMNS))
    cal = next(l for l in md.splitlines() if "| calibrated |" in l).split("|")
    assert cal[3].strip() == "16 ± 7 (2)" and cal[4].strip().startswith("+1 [") and cal[5].strip().startswith("+0 [")
    assert cal[6].strip() == "0.500–0.700, 100 %" and cal[7].strip() == "0.900–0.900, 90 %"
    assert "| calibrated |" not in grid.versus(rows, grid.comparisons(rows))  # the paper's table stays the paper's
    tests = grid.comparisons(rows)  # two Holm families: a variant added does not move the paper's p
    paper = tests[("versus", "Hopper", ("flow", "cpu"), ("mse", "cpu"))]
    assert paper["family"] == 1 and paper["p_holm"] == paper["p"]
    assert tests[("versus", "Hopper", ("flow", "calibrated"), ("mse", "cpu"))]["family"] == 2
    again = subprocess.run(merge + ["--steps", "256"], capture_output=True, text=True, cwd=tmp_path)
    assert "merged 0 runs" in again.stdout and len(grid.read_csv(str(mine / "runs.csv"), grid.RUN_COLUMNS)) == 6


def test_grid_report_writes_aggregate_json_and_the_readme_block(tmp_path):
    rows = [dict(_GOOD_RUN, env=t, critic=c, seed=str(s), eval_return=str(v + 100 * s + (2000 if c == "flow" else 0)))
            for t in ("Hopper", "Ant") for c in ("flow", "mse") for s in range(5) for v in [1000]]
    rows += [dict(_GOOD_RUN, env="Hopper", variant="calibrated", seed=str(s), eval_return=str(3000 + 100 * s)) for s in (0, 1)]
    with open(tmp_path / "runs.csv", "w", newline="") as f:
        w = csv.DictWriter(f, grid.RUN_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    (tmp_path / "README.md").write_text(f"intro\n{grid.BEGIN}\n{grid.END}\nafter\n")
    (tmp_path / "benchmarks.md").write_text(f"notes\n{grid.VBEGIN}\nold\n{grid.VEND}\nmore\n")
    p = subprocess.run([sys.executable, str(ROOT / "results" / "grid.py"), "--report", "--out", str(tmp_path),
                        "--readme", str(tmp_path / "README.md")], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    agg = json.loads((tmp_path / "aggregate.json").read_text())
    assert agg["random_returns"] == grid.RANDOM_RETURNS and set(agg["ppo_mean"]) == {"Hopper", "Ant"}
    flow = agg["vs_ppo"]["FlowCritic"]
    assert flow["tasks"] == ["Hopper", "Ant"] and flow["seeds"] == [5, 5] and flow["p_improvement"][:2] == [1.0, 1.0]
    assert flow["iqm"][1] > flow["ppo_iqm"][2]  # +2,000 on every seed: the intervals part
    text = (tmp_path / "README.md").read_text()
    assert text.startswith("intro\n") and text.endswith("after\n") and "(2 tests)" in text
    assert text.count(" wins |") == 2 and "| FlowCritic | 2 |" in text  # a +2,000 gap survives Holm on both tasks
    short = next(l for l in text.splitlines() if l.startswith("| Hopper | –; – |"))  # no weights.csv: no weights
    assert short.split("|")[3].strip().startswith("3050 ± 71 (2); -150, ") and short.endswith("n.s.; – |")
    bench = (tmp_path / "benchmarks.md").read_text()  # the variants' full rows, between its own markers
    assert bench.startswith("notes\n") and bench.endswith("more\n") and "old" not in bench
    assert "| Hopper | calibrated | 3050 ± 71 (2) |" in bench and "| Hopper | FlowCritic | 3200 ± 158 (5) |" in bench
    assert (tmp_path / "variants.png").exists()  # the variant has a task with PPO: its figure is drawn


def test_grid_report_into_another_folder_leaves_the_readme_alone(tmp_path):
    readme = (ROOT / "README.md").read_bytes()
    (tmp_path / "runs.csv").write_bytes((ROOT / "results" / "runs.csv").read_bytes())
    p = subprocess.run([sys.executable, str(ROOT / "results" / "grid.py"), "--report", "--out", str(tmp_path)],
                capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert (ROOT / "README.md").read_bytes() == readme


def _refused(p, *words):
    """p ended before any work: nonzero, one line 'error: ...' naming each of words, nothing on stdout."""
    assert p.returncode != 0 and p.stdout == "", p.stdout
    assert len(p.stderr.splitlines()) == 1 and p.stderr.startswith("error: "), p.stderr
    assert all(w in p.stderr for w in words), (words, p.stderr)


def _readme_runs(path):
    """How many runs a README's results block reports."""
    text = path.read_text()
    a, b = grid.block_span(text)
    return grid.runs_in(text[a:b])


def test_grid_report_never_rewrites_the_readme_with_fewer_runs_unasked(tmp_path):
    """A README copy in a temporary --out: runs.csv missing, then truncated, must leave it as it was (the old
    report rewrote its tables empty, exit 0); --fewer-runs rewrites it; a missing curves.csv is said."""
    runs = (ROOT / "results" / "runs.csv").read_text().splitlines(keepends=True)
    outs = {k: tmp_path / k for k in ("missing", "truncated", "asked", "no_curves")}
    for k, out in outs.items():
        out.mkdir()
        (out / "README.md").write_bytes((ROOT / "README.md").read_bytes())
        if k != "missing":
            (out / "runs.csv").write_text("".join(runs[:41] if k in ("truncated", "asked") else runs))
    before = _snapshot(tmp_path)
    argv = lambda k: ["--report", "--out", str(outs[k]), "--readme", str(outs[k] / "README.md")]
    missing, truncated, asked, no_curves = _run_forked(
        [(ROOT / "results" / "grid.py", argv(k) + ["--fewer-runs"] * (k == "asked"), tmp_path, os.environ)
         for k in outs])
    _refused(missing, "no runs in", "runs.csv")
    _refused(truncated, f"reports {_readme_runs(ROOT / 'README.md')}", "--fewer-runs")
    kept = [p for p in before if p.parent.name in ("missing", "truncated")]
    assert all(before[p] == (p.stat().st_mtime_ns, p.read_bytes()) for p in kept)
    assert {p.name for p in outs["missing"].iterdir()} == {"README.md"}  # no figure either
    assert asked.returncode == 0, asked.stderr
    assert 0 < _readme_runs(outs["asked"] / "README.md") < _readme_runs(ROOT / "README.md")
    assert no_curves.returncode == 0 and no_curves.stderr.startswith("warning: ") and "curves.csv" in no_curves.stderr
    assert len(no_curves.stderr.splitlines()) == 1 and not (outs["no_curves"] / "curves.png").exists()


_GOOD_RUN = dict(env="Hopper", critic="flow", variant="cpu", seed="1", steps="256", eval_return="1.5",
                 train_return="", wall_s="3.0", sps="90", commit="abc1234", cpu="x", bf16="", clean="True",
                 resumed="False")
BAD_CSV = [  # (file, its third line (the header, a good row, then this one), words the refusal names)
    ("runs.csv", ",".join(list(_GOOD_RUN.values())[:6]), ["column train_return: missing"]),  # a cut row
    ("runs.csv", ",".join({**_GOOD_RUN, "eval_return": "1.2.3"}.values()), ["column eval_return", "not a number"]),
    ("runs.csv", ",".join({**_GOOD_RUN, "eval_return": "nan"}.values()), ["column eval_return", "finite"]),
    ("runs.csv", ",".join({**_GOOD_RUN, "seed": "2.0"}.values()), ["column seed", "not an integer"]),
    ("runs.csv", ",".join({**_GOOD_RUN, "steps": "0"}.values()), ["column steps"]),
    ("runs.csv", ",".join({**_GOOD_RUN, "wall_s": "-1"}.values()), ["column wall_s"]),
    ("runs.csv", ",".join({**_GOOD_RUN, "env": "Hoper"}.values()), ["column env", "'Hoper'"]),
    ("runs.csv", ",".join({**_GOOD_RUN, "critic": "ppo"}.values()), ["column critic"]),
    ("runs.csv", ",".join({**_GOOD_RUN, "variant": "fast"}.values()), ["column variant"]),
    ("runs.csv", ",".join({**_GOOD_RUN, "bf16": "yes"}.values()), ["column bf16"]),
    ("runs.csv", ",".join(_GOOD_RUN.values()) + ",extra", [f"{len(_GOOD_RUN) + 1} values"]),
    ("runs.csv", ",".join(_GOOD_RUN.values()), ["repeats the run of line 2"]),  # one run counted twice
    ("curves.csv", "Hopper,flow,cpu,1,1e3x,2.0", ["column step"]),
    ("curves.csv", "Hopper,flow,cpu,1,128,", ["column eval_return"]),  # an evaluation point without a value
]


@pytest.mark.parametrize("mode", ["report", "driver"])
def test_grid_refuses_a_bad_csv_row_naming_file_line_and_column(tmp_path, mode):
    """Every row is checked before it counts, in --report and before the driver takes its lock or starts a run:
    one line (file, line 3, column), nothing written. The old code raised a traceback or counted the row."""
    cases = []
    for i, (name, bad, words) in enumerate(BAD_CSV):
        out = tmp_path / str(i)
        out.mkdir()
        good = ",".join(_GOOD_RUN.values()) if name == "runs.csv" else "Hopper,flow,cpu,1,0,1.0"
        columns = grid.RUN_COLUMNS if name == "runs.csv" else grid.CURVE_COLUMNS
        (out / name).write_text(",".join(columns) + "\n" + good + "\n" + bad + "\n")
        if name == "curves.csv":  # a report needs a run
            (out / "runs.csv").write_text(",".join(grid.RUN_COLUMNS) + "\n" + ",".join(_GOOD_RUN.values()) + "\n")
        argv = (["--report"] if mode == "report" else ["--only", "main", "--tasks", "Hopper", "--seeds", "1",
                "--steps", "256", "--extra", " ".join(_GRID_EXTRA), "--runs-dir", str(out / "runs")])
        cases.append((ROOT / "results" / "grid.py", [*argv, "--out", str(out), "--readme", ""], out, os.environ))
    before = _snapshot(tmp_path)
    for p, (name, _, words) in zip(_run_forked(cases), BAD_CSV):
        _refused(p, f"{name} line 3", *words)
    assert _snapshot(tmp_path) == before


# ===================================================================== results/bench.py

def test_bench_runs_on_a_task_whose_critic_sees_more_than_the_actor():
    # Go2's critic observation (privileged terms) is longer than the policy's: the sampled states
    # must all be critic observations (the first batch was once the policy's, a size mismatch).
    p = _python("results/bench.py", "--env", "Go2", "--num-envs", "4", "--num-steps", "4", "--num-minibatches", "1",
                "--update-epochs", "1", "--actor-hidden", "16", "--critic-hidden", "16", "16", "--threads", "1")
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert "return sampling fp32: 20 states" in p.stdout and "flow / mse iteration time" in p.stdout, p.stdout
    per_iter = [float(l.split()[1]) for l in p.stdout.splitlines() if l.startswith(("mse:", "flow:"))]
    assert len(per_iter) == 2 and all(t > 0 for t in per_iter), p.stdout  # read back from the runs' own logs


def test_bench_resume_refuses_a_checkpoint_without_a_flow_field(tmp_path):
    assert _run(*tiny_cli(critic="mse", total_timesteps=128, run_dir=tmp_path)).returncode == 0
    p = _python("results/bench.py", "--resume", str(tmp_path / "checkpoint.pt"))
    assert p.returncode != 0 and p.stderr.startswith("error: --resume compares a trained flow field") and p.stdout == "", p.stderr
    assert len(p.stderr.splitlines()) == 1


# ===================================================================== results/env_bench.py

def test_envs_bench_counts_its_steps_and_its_limit_runs_the_same_physics():
    rows = env_bench.bench("Hopper", 8, steps=4, gym_envs=2, threads=2, rounds=2)
    assert [(r["envs"], r["env_steps"]) for r in rows] == [(8, 32), (8, 32), (2, 8)]  # 4 batched steps of 8 envs
    # The rollout "limit" is only a limit if it runs the same physics: same states, step by step.
    env = envs.make("Ant", 4, seed=0, num_threads=1)
    env.reset()
    step, pool = env_bench.rollout_limit(env, threads=2)
    rng = np.random.default_rng(0)
    for _ in range(5):
        ctrl = rng.uniform(*env.model.actuator_ctrlrange.T, (4, env.model.nu))
        limit = step(ctrl).copy()
        env.physics_step(ctrl)
        np.testing.assert_allclose(env_bench.rollout_state(env), limit, rtol=0, atol=1e-12)
    pool.close()


# ===================================================================== results/tb_curves.py

def test_tb_curves_plots_a_runs_log_and_keeps_an_existing_figure(tmp_path):
    run = tmp_path / "run"
    assert _run(*tiny_cli(total_timesteps=384, eval_every=128, run_dir=run)).returncode == 0
    out, script = tmp_path / "curves.png", str(ROOT / "results" / "tb_curves.py")
    argv = [sys.executable, script, str(run), "--labels", "tiny", "--out", str(out)]
    first = subprocess.run(argv, capture_output=True, text=True)
    assert first.returncode == 0 and out.read_bytes()[:4] == b"\x89PNG", first.stderr
    before = out.read_bytes()
    second = subprocess.run(argv, capture_output=True, text=True)
    assert second.returncode == 1 and second.stderr.startswith("error: ") and out.read_bytes() == before
    typo = subprocess.run([*argv[:-1], str(tmp_path / "other.png"), "--tags", "charts/SPSS"], capture_output=True,
                          text=True)
    assert typo.returncode == 1 and typo.stderr.startswith("error: ") and not (tmp_path / "other.png").exists()
    # --out without an extension is the .png that matplotlib writes: curves.png is kept (the old code overwrote
    # it and printed "wrote .../curves"), and a new one is reported by its real name
    bare, fresh = _run_forked([(script, [str(run), "--out", str(tmp_path / name)], tmp_path, os.environ)
                               for name in ("curves", "fresh")])
    _refused(bare, "curves.png exists")
    assert out.read_bytes() == before
    assert fresh.returncode == 0 and fresh.stdout.strip() == f"wrote {tmp_path / 'fresh.png'}", fresh.stderr


def test_tb_curves_warns_of_a_cut_or_corrupt_event_file(tmp_path):
    """TensorBoard's reader stops at a partial or corrupt record without a word: each such file gets a warning
    line, and the figure of what comes before it is still drawn."""
    run = tmp_path / "run"
    assert _run(*tiny_cli(total_timesteps=384, eval_every=128, run_dir=run)).returncode == 0
    events = sorted(run.glob("events.out.tfevents.*"), key=lambda p: p.stat().st_size)
    cases = []
    for kind in ("cut", "corrupt"):
        (tmp_path / kind).mkdir()
        for e in events:
            data = bytearray(e.read_bytes())
            if e == events[-1] and kind == "cut":
                data = data[:-3]  # the last record's checksum half written
            elif e == events[-1]:
                data[-10] ^= 0xFF  # a flipped byte in the last record's payload
            (tmp_path / kind / e.name).write_bytes(data)
        cases.append((ROOT / "results" / "tb_curves.py", [str(tmp_path / kind), "--out", str(tmp_path / f"{kind}.png")],
                      tmp_path, os.environ))
    for p, why in zip(_run_forked(cases), ("cut short", "corrupt")):
        assert p.returncode == 0 and p.stdout.startswith("wrote "), p.stderr
        assert len(p.stderr.splitlines()) == 1 and p.stderr.startswith("warning: ") and why in p.stderr, p.stderr
        assert events[-1].name in p.stderr
    assert (tmp_path / "cut.png").exists() and (tmp_path / "corrupt.png").exists()


# ===================================================================== results/distribution.py

def test_mixture_moments_match_the_mixture_targets_own_draws():
    """distribution.mixture_moments (closed form) against fc.mixture_target drawn 400k times on one rollout
    with an episode end at step 5, Gaussian bootstraps of known mean and variance per step."""
    K, S, gamma, lam = 8, 400_000, 0.9, 0.7
    g = torch.Generator().manual_seed(0)
    rewards, m, v = torch.rand(K, 1, generator=g), torch.randn(K, 1, generator=g), torch.rand(K, 1, generator=g)
    term = torch.zeros(K, 1, dtype=torch.bool)
    term[5] = True
    alive = torch.cumsum(term.long(), 0) == 0  # lives on after step k
    torch.manual_seed(1)
    boots = m[..., None].double() + v[..., None].sqrt().double() * torch.randn(K, 1, S, dtype=torch.float64)
    z0 = fc.mixture_target(rewards.double(), boots, term, term, gamma, lam)[0, 0]
    m1, m2 = distribution.mixture_moments(rewards.double(), alive, m.double(), v.double(), gamma, lam)
    assert float(m1) == pytest.approx(float(z0.mean()), abs=3e-3)
    assert float(m2 - m1**2) == pytest.approx(float(z0.var()), rel=1e-2)


def test_distribution_script_builds_the_task_with_the_runs_env_kwargs(tmp_path, monkeypatch):
    run = tmp_path / "run"
    assert _run(*tiny_cli(env_kwargs='{"frame_skip": 2, "healthy_reward": 0.5}', total_timesteps=128,
                          run_dir=run)).returncode == 0
    made, make = [], distribution.envs.make
    monkeypatch.setattr(distribution.envs, "make", lambda *a, **kw: made.append(kw) or make(*a, **kw))
    monkeypatch.setattr(sys, "argv", ["distribution.py", "--ckpt", str(run / "checkpoint.pt"), "--states", "2",
                                       "--rollouts", "2", "--horizon", "4", "--samples", "8", "--out", str(tmp_path)])
    monkeypatch.setenv("MPLBACKEND", "Agg")
    distribution.main()
    assert made and all((kw["frame_skip"], kw["healthy_reward"]) == (2, 0.5) for kw in made), made


def test_distribution_script_runs_and_keeps_its_outputs(tmp_path):
    """results/distribution.py end to end on a tiny flow run: one JSON line with the comparison, the figure
    and JSON written; a second run into the same folder is refused (one line) and leaves both untouched."""
    run = tmp_path / "run"
    assert _run(*tiny_cli(total_timesteps=256, run_dir=run)).returncode == 0
    cmd = [str(ROOT / "results" / "distribution.py"), "--ckpt", str(run / "checkpoint.pt"),
           "--states", "4", "--rollouts", "2", "--horizon", "8", "--samples", "16", "--out", str(tmp_path)]
    p = _python(*cmd, env={**os.environ, "MPLBACKEND": "Agg"})
    assert p.returncode == 0, p.stderr[-2000:]
    outputs = [tmp_path / f"distribution_Hopper.{ext}" for ext in ("png", "json")]
    printed, saved = json.loads(p.stdout.strip().splitlines()[-1]), json.loads(outputs[1].read_text())
    assert printed.keys() == saved.keys() and (saved["env"], saved["states"], saved["samples"]) == ("Hopper", 4, 16)
    assert outputs[0].stat().st_size > 10_000
    before = [f.read_bytes() for f in outputs]
    again = _python(*cmd)
    assert again.returncode == 1 and again.stderr.startswith("error: ") and len(again.stderr.splitlines()) == 1
    assert "--overwrite" in again.stderr and [f.read_bytes() for f in outputs] == before


def test_distribution_script_refuses_a_checkpoint_whose_args_do_not_fit_or_whose_task_is_gone(tmp_path):
    """Saved args that do not fit the weights (another critic width), and an --env-kwargs xml deleted since the
    run: one line each, nothing written (the old code raised a size-mismatch or a ValueError traceback)."""
    run = tmp_path / "run"
    assert _run(*tiny_cli(total_timesteps=128, run_dir=run)).returncode == 0
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    edits = {"mismatch": {"critic_hidden": (32, 32)},
             "gone": {"env_kwargs": json.dumps({"xml": str(tmp_path / "gone.xml")})}}
    (tmp_path / "out").mkdir()
    for name, edit in edits.items():
        torch.save({**ckpt, "args": {**ckpt["args"], **edit}}, tmp_path / f"{name}.pt")
    small = ["--states", "2", "--rollouts", "2", "--horizon", "4", "--samples", "8", "--out", str(tmp_path / "out")]
    cases = [(ROOT / "results" / "distribution.py", ["--ckpt", str(tmp_path / f"{name}.pt"), *small], tmp_path,
              os.environ) for name in edits]
    mismatch, gone = _run_forked(cases)
    _refused(mismatch, "mismatch.pt", "saved args and weights disagree", "size mismatch")
    _refused(gone, "gone.pt", "no longer builds", "gone.xml")
    assert not any((tmp_path / "out").iterdir())


def test_go2_tracking_script_runs_the_policy_in_the_training_env_and_refuses_bad_input():
    script = str(ROOT / "results" / "go2_tracking.py")
    run = lambda *a: _python(script, *a)
    ok = run("--envs", "4", "--steps", "150", "--cmd", "0.5", "0", "0", "--split", "contact_softness",
             "--action-noise", "0.24")  # the exploration noise of its training
    assert ok.returncode == 0, ok.stderr
    out = json.loads(ok.stdout.strip().splitlines()[-1])
    assert out["cmd"] == [0.5, 0, 0] and out["envs"] == 4 and len(out["vel"]) == 3 and out["action_noise"] == 0.24
    assert 0.2 < out["vel"][0] < 0.8  # the shipped policy walks forward when asked, in its own training env
    assert 0.005 < out["swing_peak_m"] < 0.3 and out["touchdowns_per_s"] > 1  # it steps, lifting its feet
    split = out["fell_low_contact_softness"] + out["fell_high_contact_softness"]
    assert split == out["robots_fell"] <= min(out["falls"], 4)
    stand = run("--envs", "4", "--steps", "150", "--cmd", "0.5", "0", "0", "--shown-cmd", "0", "0", "0",
                "--env-kwargs", '{"randomize": false}')
    assert stand.returncode == 0 and "Warning" not in stand.stderr, stand.stderr
    stand = json.loads(stand.stdout.strip().splitlines()[-1])
    assert stand["shown_cmd"] == [0, 0, 0] and abs(stand["vel"][0]) < 0.1  # shown no command, it stands
    assert stand["vy_low_joint_damping"] is None  # randomisation off: one model, nothing to split
    # the reward scores the true command: standing earns less of the tracking term than walking
    assert stand["reward_terms"]["tracking_lin_vel"] < 0.7 * out["reward_terms"]["tracking_lin_vel"]
    # --objective: PPO's objective under training's commands; the policy beats itself with a large action noise
    goal = [json.loads(run("--objective", "--envs", "6", "--steps", "620", "--action-noise", noise,
                             "--seed", "3").stdout.strip().splitlines()[-1]) for noise in ("0", "1.5")]
    assert all(g["objective"] and g["envs"] == 6 and g["return_se"] >= 0 for g in goal)
    assert goal[0]["return"] > 0.5 and goal[1]["return"] < 0.7 * goal[0]["return"], goal
    assert goal[1]["falls_per_1000_steps"] > goal[0]["falls_per_1000_steps"]
    # the mirror loss of the shipped one-sided policy (README, "Left-right symmetry": ~10), against its action size
    assert 1.0 < goal[0]["mirror_loss"] < 100 * goal[0]["mean_abs_action"] ** 2, goal[0]
    for bad in (["--split", "nope"], ["--steps", "50"], ["--policy", __file__], ["--action-noise", "-1"],
                ["--env-kwargs", "[1]"], ["--env-kwargs", '{"nope": 1}'], ["--objective", "--cmd", "0", "0", "0"],
                ["--objective", "--steps", "600"]):
        proc = run(*bad)
        assert proc.returncode != 0 and "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


# ===================================================================== bad input, every program

_GYM_ANT_XML = os.path.join(envs.GYM_ASSETS, "ant.xml")


# (program, argv): each must fail before any work. {tmp} is the run's own folder (its cwd, holding
# existing.mp4 and toy.png from an "earlier run"), {inputs} a shared folder of bad input files.
BAD_CLI = [
    ("results/env_bench.py", ["--num-envs", "0"]),
    ("results/env_bench.py", ["--env", "Pusher-v5"]),  # the benchmark needs a built-in task
    ("results/env_bench.py", ["--steps", "2", "--rounds", "3"]),
    ("results/env_bench.py", ["--bench", "--rounds", "0"]),  # envs.py's old --bench is accepted, and checked alike
    ("results/env_bench.py", ["--threads", "two"]),
    ("results/env_bench.py", ["--num-envs", "99999999999"]),  # more than memory: refused by its estimate
    ("results/env_bench.py", ["--bench", "--num-envs", "99999999999"]),
    ("results/env_bench.py", ["--gym-envs", "99999999999"]),  # Gymnasium's SyncVectorEnv, the same
    ("go2_deploy.py", ["--duration", "nan"]),
    ("go2_deploy.py", ["--duration", "0.001"]),  # shorter than one 20 ms control period
    ("go2_deploy.py", ["--cmd", "0.5", "0", "inf"]),
    ("go2_deploy.py", ["--cmd", "0.5", "0"]),
    ("go2_deploy.py", ["--physics-hz", "0"]),
    ("go2_deploy.py", ["--physics-hz", "333"]),  # not a multiple of the policy's 50 Hz
    ("go2_deploy.py", ["--policy", "{inputs}/garbage.pt"]),
    ("go2_deploy.py", ["--policy", "{inputs}/garbage.onnx"]),
    ("go2_deploy.py", ["--export-onnx", "{tmp}/no/such/folder/p.onnx"]),
    ("go2_deploy.py", ["--export-onnx", "{tmp}/p.bin"]),  # --policy would not know it for ONNX
    ("results/go2_eval.py", ["--export-onnx", "{tmp}/p.onnx"]),  # the converter is go2_deploy.py's
    ("go2_deploy.py", ["--policy", "{inputs}/ant.pt"]),  # ours, but for another task
    ("go2_deploy.py", ["--xml", _GYM_ANT_XML]),  # an MJCF that is not a Go2
    ("go2_deploy.py", ["--viewer"]),  # run without a display
    ("go2_deploy.py", ["--terrain", "mud"]),
    ("go2_deploy.py", ["--terrain", "stairs", "--rise", "0"]),
    ("go2_deploy.py", ["--rise", "nan"]),
    ("go2_deploy.py", ["--rise", "0.15"]),  # not on stairs
    ("go2_deploy.py", ["--physics-hz", "1000000000"]),
    ("go2_deploy.py", ["--seed", "-1"]),
    ("go2_deploy.py", ["--seed", "3"]),  # flat ground: nothing to draw
    ("go2_deploy.py", ["--variants"]),  # the harness's flags: results/go2_eval.py
    ("go2_deploy.py", ["--terrain", "clutter", "--trials", "3"]),
    ("go2_deploy.py", ["--sensor-noise"]),
    ("go2_deploy.py", ["--record", "{tmp}/v.mp4"]),
    ("results/go2_eval.py", ["--physics-hz", "333"]),  # go2_deploy's flags, checked as there
    ("results/go2_eval.py", ["--viewer"]),
    ("results/go2_eval.py", ["--record", "{tmp}/existing.mp4"]),  # never overwritten
    ("results/go2_eval.py", ["--record", "{tmp}/video.avi"]),
    ("results/go2_eval.py", ["--record", "{tmp}/no/such/folder/video.mp4"]),
    ("results/go2_eval.py", ["--terrain", "clutter", "--trials", "0"]),
    ("results/go2_eval.py", ["--trials", "2"]),  # flat ground: two identical runs
    ("results/go2_eval.py", ["--variant", "no_such_robot"]),
    ("results/go2_eval.py", ["--variants", "--variant", "menagerie"]),
    ("results/go2_eval.py", ["--variant", '{"dampng": 2.0}']),  # JSON edits: unknown key
    ("results/go2_eval.py", ["--variant", '{"com": [0.01, 0.02]}']),
    ("results/go2_eval.py", ["--variant", '{"foot": {"condim": "6"}}']),
    ("results/go2_eval.py", ["--variant", '{"foot": {"condim": 5}}']),  # not a MuJoCo contact dimension
    ("results/go2_eval.py", ["--variant", '{"foot": {"solref": [0.02, 1, 3]}}']),  # solref has 2 numbers
    ("results/go2_eval.py", ["--variant", '{"added_mass": -100}']),  # more than the base weighs
    ("results/go2_eval.py", ["--variants", "--record", "{tmp}/v.mp4"]),  # one run to film, not a table
    ("toy.py", ["--seeds", "0"]),
    ("toy.py", ["--hidden"]),
    ("toy.py", ["--trunc-m", "10"]),
    ("toy.py", ["--learning-rate", "nan"]),
    ("toy.py", ["--grid", "4"]),  # no grid state in the noisy disc
    ("toy.py", ["--grid", "100000"]),  # 10^10 states
    ("toy.py", ["--threads", "100000"]),
    ("toy.py", ["--quick", "--out", "{tmp}"]),  # holds toy.png
    ("toy.py", ["--quick", "--out", "{inputs}", "--overwrite"]),  # its toy.png is a folder
    ("toy.py", ["--out", "{inputs}/notes.txt/figures"]),
    ("toy.py", ["--steps", "many"]),
    ("toy.py", ["--out", "/proc/nope"]),  # writable by os.access as root, yet nothing can be created there
    ("toy.py", ["--out", ""]),
    ("toy.py", ["--hidden", "100000", "100000"]),  # ~330 GB of weights and Adam state: refused by its estimate
    ("flowcritic.py", ["--env", "NoSuchEnv"]),
    ("flowcritic.py", ["--critic", "nope"]),
    ("flowcritic.py", ["--n-samples", "1"]),
    ("flowcritic.py", ["--trunc-m", "10"]),
    ("flowcritic.py", ["--num-envs", "0"]),
    ("flowcritic.py", ["--keep-every", "-1"]),
    ("flowcritic.py", ["--num-envs", "3", "--num-steps", "3"]),  # a batch that the minibatches cannot split
    ("flowcritic.py", ["--resume", "/nonexistent.pt"]),
    ("flowcritic.py", ["--num-envs", "abc"]),
    ("flowcritic.py", ["--learning-rate", "nan"]),
    ("flowcritic.py", ["--gamma", "1.5"]),
    ("flowcritic.py", ["--gae-lambda", "-0.1"]),
    ("flowcritic.py", ["--actor-hidden"]),  # no widths
    ("flowcritic.py", ["--critic-hidden", "64", "0"]),
    ("flowcritic.py", ["--update-epochs", "0"]),
    ("flowcritic.py", ["--total-timesteps", "100"]),  # less than one batch
    ("flowcritic.py", ["--eval-episodes", "0"]),
    ("flowcritic.py", ["--vclip-delta", "0"]),
    ("flowcritic.py", ["--cov-alpha", "-1"]),
    ("flowcritic.py", ["--threads", "-1"]),
    ("flowcritic.py", ["--critic-warmup", "-1"]),
    ("flowcritic.py", ["--preset", "gpu"]),
    ("flowcritic.py", ["--bf16", "maybe"]),
    ("flowcritic.py", ["--unknown-flag", "1"]),
    ("flowcritic.py", ["--env-kwargs", "[1, 2]"]),
    ("flowcritic.py", ["--env-kwargs", '{"no_such_option": 1}']),
    ("flowcritic.py", ["--env", "Go2", "--env-kwargs", '{"randomize": "false"}']),  # a string is not a bool
    ("flowcritic.py", ["--run-dir", "{inputs}/notes.txt/run"]),
    ("flowcritic.py", ["--track"]),  # wandb is not installed
    ("flowcritic.py", ["--resume", "{inputs}/garbage.pt"]),
    ("flowcritic.py", ["--resume", "{root}/assets/go2/checkpoint.pt"]),  # in place: it would write into assets/
    ("flowcritic.py", ["--resume", "{inputs}/ant.pt"]),  # a policy, not a checkpoint
    ("flowcritic.py", ["--init-from", "{inputs}/garbage.pt"]),
    ("flowcritic.py", ["--resume", ""]),  # an empty $CKPT: not a fresh run in the current folder
    ("flowcritic.py", ["--resume", "{inputs}/partial.pt"]),  # the format's mark, nothing else
    ("flowcritic.py", ["--init-from", "{inputs}/partial.pt"]),
    ("flowcritic.py", ["--env", "Hopper", "--init-from", "{inputs}/ant.pt"]),  # another task's actor
    ("flowcritic.py", ["--init-std", "0"]),
    ("flowcritic.py", ["--mirror-coef", "-1"]),
    ("flowcritic.py", ["--mirror-coef", "0.1"]),  # Hopper has no left-right mirror
    ("flowcritic.py", ["--mirror-augment"]),
    ("flowcritic.py", ["--env", "CartPole-v1"]),  # discrete actions
    ("flowcritic.py", ["--num-envs", "2", "--num-steps", "16"]),  # the cpu preset's 32 minibatches of 1 sample
    ("flowcritic.py", ["--seed", "18446744073709551617"]),
    ("flowcritic.py", ["--seed", "-1"]),
    ("flowcritic.py", ["--exp-name", "a/../../x"]),  # a name, not a path out of runs/
    ("flowcritic.py", ["--run-dir", "/proc/nope"]),  # os.access says yes to root there
    ("flowcritic.py", ["--resume", "{inputs}/mismatch.pt"]),  # saved settings and weights disagree
    ("flowcritic.py", ["--resume", "{inputs}/unknown_key.pt"]),  # a setting this version does not have
    ("results/grid.py", ["--tasks", "Nope"]),
    ("results/grid.py", ["--jobs", "two"]),
    ("results/grid.py", ["--run", "Hopper", "flow", "nope", "1", "--out", "{tmp}"]),  # an unknown variant
    ("results/grid.py", ["--run", "Hopper", "flow", "cpu", "0", "--out", "{tmp}"]),
    ("results/grid.py", ["--list", "--report", "--out", "{tmp}"]),  # two modes at once
    ("results/grid.py", ["--merge", "{tmp}/nope", "--out", "{tmp}"]),  # no runs.csv there
    ("results/grid.py", ["--steps", "16"]),  # a quick grid into the repository's results/ and runs/grid/
    ("results/grid.py", ["--extra", "--num-envs 2", "--out", "{tmp}"]),  # its runs still in runs/grid/
    ("results/grid.py", ["--extra", '--env "unclosed', "--out", "{tmp}", "--runs-dir", "{tmp}/runs"]),  # shlex's error
    ("results/grid.py", ["--report", "--out", "{tmp}"]),  # no runs.csv, no curves.csv: nothing to report
    ("results/grid.py", ["--report", "--out", "{tmp}", "--readme", "{tmp}/README.md"]),  # no such README
    ("results/go2_tracking.py", ["--cmd", "0.5", "0"]),
    ("results/go2_tracking.py", ["--cmd", "nan", "0", "0"]),
    ("results/go2_tracking.py", ["--env-kwargs", '{"history": 3}']),  # the policy's own history is used
    ("results/go2_tracking.py", ["--env-kwargs", '{"kp": -20}']),  # envs.make's check, in one line
    ("results/distribution.py", ["--ckpt", "{inputs}/garbage.pt"]),
    ("results/tb_curves.py", ["{tmp}", "--out", "{tmp}/curves.png"]),  # no TensorBoard log in the folder
    ("results/tb_curves.py", ["{tmp}", "--out", "{tmp}/toy.png"]),  # an earlier figure
    ("results/tb_curves.py", ["{tmp}"]),  # no --out
    ("results/tb_curves.py", ["{tmp}", "--out", "{tmp}/no/such/folder.png"]),
    ("results/tb_curves.py", ["{tmp}", "--out", "{tmp}/toy"]),  # savefig would write toy.png, an earlier figure
    ("results/tb_curves.py", ["{tmp}", "--out", "{tmp}/curves.v2"]),  # not a format matplotlib writes
]


@pytest.fixture(scope="module")
def _bad_inputs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad_inputs")
    (folder / "garbage.pt").write_bytes(b"\x00not a policy" * 100)
    (folder / "garbage.onnx").write_bytes(b"\x00not a model" * 100)
    (folder / "notes.txt").write_text("a file, not a folder\n")
    torch.save({"format": fc.CHECKPOINT_FORMAT}, folder / "partial.pt")
    fc.train(tiny_args(folder / "run", total_timesteps=128), quiet=True)
    ckpt = torch.load(folder / "run" / "checkpoint.pt", weights_only=True)
    torch.save({**ckpt, "args": {**ckpt["args"], "critic_hidden": [24, 24]}}, folder / "mismatch.pt")
    torch.save({**ckpt, "args": {**ckpt["args"], "no_such_setting": 1}}, folder / "unknown_key.pt")
    (folder / "toy.png").mkdir()
    ant_meta = {"format": "flowcritic-policy/1", "env": "Ant", "obs_dim": 105, "act_dim": 8}
    fc.export_policy(str(folder / "ant.pt"), fc.Actor(105, 8, (8,)), fc.Normalizer(105), ant_meta)
    return folder


def _snapshot(*folders):
    return {p: (p.stat().st_mtime_ns, p.read_bytes()) for f in folders for p in f.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def _bad_cli_runs(tmp_path_factory, _bad_inputs):
    """Every BAD_CLI case, each in its own folder, all at once (_run_forked). -> for each case (its folder, the
    folder's files before, the finished process), and whether the shared inputs and assets/ were left untouched
    by all of them."""
    assets = ROOT / "assets"
    shared = lambda: (_snapshot(_bad_inputs), {p: p.stat().st_mtime_ns for p in assets.rglob("*")})
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    folders, cases = [], []
    for program, argv in BAD_CLI:
        tmp = tmp_path_factory.mktemp("bad_cli")
        (tmp / "existing.mp4").write_bytes(b"an earlier recording")
        (tmp / "toy.png").write_bytes(b"an earlier figure")
        argv = [a.replace("{tmp}", str(tmp)).replace("{inputs}", str(_bad_inputs)).replace("{root}", str(ROOT)) for a in argv]
        folders.append((tmp, _snapshot(tmp)))
        cases.append((ROOT / program, argv, tmp, env))
    shared_before = shared()
    runs = [(tmp, before, p) for (tmp, before), p in zip(folders, _run_forked(cases))]
    return runs, shared() == shared_before


@pytest.mark.parametrize("case", range(len(BAD_CLI)), ids=[f"{p} {' '.join(a)}" for p, a in BAD_CLI])
def test_bad_cli_input_is_refused(case, _bad_cli_runs):
    runs, shared_untouched = _bad_cli_runs
    tmp, before, p = runs[case]
    assert p.returncode != 0
    assert len(p.stderr.splitlines()) == 1 and p.stderr.startswith("error: "), p.stderr
    assert "Traceback" not in p.stderr and p.stdout == "", p.stdout
    assert _snapshot(tmp) == before  # nothing written or overwritten in the run's folder
    assert shared_untouched  # nor in the inputs or assets/ (checked once, after every case has run)


@pytest.mark.parametrize("program, argv", [
    ("flowcritic.py", ["--help"]), ("toy.py", ["--help"]), ("go2_deploy.py", ["--help"]),
    ("results/env_bench.py", ["--bench", "--env", "Hopper", "--num-envs", "2", "--steps", "2", "--gym-envs", "1",
                              "--rounds", "1", "--threads", "1"])])
def test_output_into_a_closed_pipe_ends_without_a_traceback(program, argv):
    """`python X --help | head -1`: the reader gone before the output is written ends the program quietly
    (SIGPIPE, as Unix tools), not with a BrokenPipeError traceback."""
    read, write = os.pipe()
    os.close(read)  # the reader is gone before the program writes: every write fails
    try:
        p = subprocess.run([sys.executable, str(ROOT / program), *argv], stdout=write, stderr=subprocess.PIPE,
                           text=True, timeout=120)
    finally:
        os.close(write)
    assert "Traceback" not in p.stderr and "BrokenPipeError" not in p.stderr, p.stderr[-2000:]


def test_envs_bad_input():
    with pytest.raises(ValueError, match="Ant"):
        envs.make("NoSuchEnv-v0", 2)
    env = envs.make("HalfCheetah", 2)
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(3, env.act_dim))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(torch.tensor([[0.0] * 5 + [float("nan")], [0.0] * 6]))
    qpos, qvel = env.qpos.copy(), env.qvel.copy()
    for bad in (qpos.ravel(), qpos.T, qpos[:1]):  # same number of values, or too few: never reshaped
        with pytest.raises(ValueError, match=r"qpos must have shape \(2, 9\)"):
            env.set_state(bad, qvel)
    pendulum = envs.make("InvertedPendulum-v5", 2)
    with pytest.raises(ValueError, match=r"qvel must have shape \(2, 2\)"):
        pendulum.set_state(np.zeros((2, 2)), np.zeros(4))


BAD_MAKE = [  # (env, num_envs, keyword arguments, the error)
    ("Go2", 2, {"noise": "false"}, "noise must be true or false, got 'false'"),
    ("Go2", 2, {"randomize": 1}, "randomize must be true or false"),
    ("Go2", 2, {"nosie": False}, "unknown option nosie; valid: .*noise"),
    ("Go2", 2, {"kp": "20"}, "kp must be a number"),
    ("Go2", 2, {"kd": float("nan")}, "kd must be a number"),
    ("Go2", 2, {"frame_skip": 0}, "frame_skip must be >= 1"),
    ("Go2", 2, {"push_interval_steps": 2.5}, "push_interval_steps must be an integer"),
    ("Go2", 2, {"command_range": [1.0, 0.5]}, "command_range must be 3 numbers"),
    ("Go2", 2, {"reward_scales": {"speed": 1.0}}, "reward_scales must be a dict of numbers with keys from"),
    ("Go2", 2, {"tracking_sigma": 0}, "tracking_sigma must be a finite number > 0, got 0.0"),
    ("Go2", 2, {"tracking_sigma": float("inf")}, "tracking_sigma must be a finite number > 0, got inf"),
    ("Go2", 2, {"foot_height_target": -0.1}, "foot_height_target must be a finite number > 0, got -0.1"),
    ("Go2", 2, {"gait_swing_hold": 1.0}, r"gait_swing_hold must be in \[0, 1\), got 1.0"),
    ("Go2", 2, {"randomize_corner_prob": 1.5}, r"randomize_corner_prob must be in \[0, 1\], got 1.5"),
    ("Go2", 2, {"history": 0}, "history must be >= 1, got 0"),
    ("Go2", 2, {"command_nonzero_prob": [1.0, 1.0, 1.0]}, "unknown option command_nonzero_prob"),  # removed knobs
    ("Go2", 2, {"randomize_ramp": 1000}, "unknown option randomize_ramp"),
    ("Go2", 2, {"reward_scales": {"feet_height": -1.0}}, "reward_scales must be a dict of numbers with keys from"),
    ("Go2", 2, {"reward_scales": {"feet_clearance": -1.0}}, "reward_scales must be a dict of numbers with keys from"),
    ("Go2Clutter", 2, {"init_max_level": -1}, "init_max_level must be >= 0, got -1"),
    ("Go2Clutter", 2, {"clutter_levels": 0}, "clutter_levels must be >= 1, got 0"),
    ("Go2Stairs", 2, {"init_max_level": 10}, r"init_max_level must be in \[0, 9\]"),
    ("Go2Stairs", 2, {"init_min_level": 4}, r"init_min_level must be in \[0, init_max_level\]"),
    ("Hopper", 2, {"healthy_z_range": [0.7]}, "healthy_z_range must be 2 numbers"),
    ("Hopper", 2, {"step": 1}, "unknown option step"),  # a method is not an option
    ("Hopper", 2, {"xml": "/nonexistent.xml"}, "is not a file"),
    ("Hopper", 2, {"xml": str(ROOT / "README.md")}, "xml .* does not load: XML parse error"),
    ("Go2", 2, {"xml": os.path.join(envs.GYM_ASSETS, "ant.xml")}, "another robot: 8 joints and 8 actuators, the task's 12 and 12"),
    ("Hopper", 2, {"xml": os.path.join(envs.GYM_ASSETS, "walker2d_v5.xml")}, "another robot: 9 joints"),
    ("Pusher-v5", 2, {"frame_skip": 0}, "Gymnasium refuses .*ZeroDivisionError"),
    ("Pusher-v5", 2, {"reward_dist_weight": "abc"}, "Gymnasium refuses .*TypeError"),  # fails at the first step
    ("Pusher-v5", 2, {"render_mode": "human"}, "render_mode is not for training"),
    ("Hopper", 0, {}, "num_envs must be an integer >= 1, got 0"),
    ("Hopper", 2.0, {}, "num_envs must be an integer"),
    ("Hopper", True, {}, "num_envs must be an integer"),
    ("Hopper", 2, {"seed": -1}, "seed must be an integer >= 0"),
    ("Hopper", 2, {"device": "gpu0"}, "'gpu0' is not a torch device"),
    ("InvertedPendulum-v5", 2, {"reset_noise": 0.1}, "unknown keyword reset_noise; valid: .*reset_noise_scale"),
    ("Ant-v5", 2, {"terminate_when_unhealthy": "false"}, "terminate_when_unhealthy must be true or false"),
    ("NoSuchEnv-v0", 2, {}, "unknown env 'NoSuchEnv-v0'"),
    # gains and scales where only a positive one is a controller (GO2_LIMITS)
    ("Go2", 2, {"kp": -20}, "kp must be a finite number > 0, got -20.0"),
    ("Go2", 2, {"kd": -0.5}, "kd must be a finite number >= 0, got -0.5"),
    ("Go2", 2, {"action_scale": 0}, "action_scale must be a finite number > 0, got 0.0"),
    ("Go2", 2, {"action_clip": -1}, "action_clip must be a number > 0, got -1.0"),
    ("Go2", 2, {"spawn_height": 0}, "spawn_height must be a finite number > 0"),
    ("Go2", 2, {"command_range": [1.0, -0.6, 1.0]}, "command_range must be 3 finite numbers >= 0"),
    ("Go2", 2, {"zero_command_prob": 1.5}, r"zero_command_prob must be in \[0, 1\], got 1.5"),
    ("Go2Stairs", 2, {"height_map_res": 0}, "height_map_res must be a finite number > 0, got 0.0"),
    ("Go2Clutter", 2, {"clutter_radius": -2.5}, "clutter_radius must be a finite number > 0"),
    # a batch larger than memory, refused by its estimate before anything is allocated (was mjb_makeBatch:
    # std::bad_alloc, and for a Gymnasium id an endless SyncVectorEnv)
    ("Hopper", 99999999999, {}, r"99999999999 envs need at least [\d,.]+ GB \(\d+ kB each: MuJoCo's per-env data\), "
                                r"more than the [\d,.]+ [GM]B of memory available"),
    ("Go2", 99999999999, {}, "99999999999 envs need at least"),
    ("Pusher-v5", 99999999999, {}, "99999999999 envs need at least .* each env's MjModel and MjData"),
]


@pytest.mark.parametrize("name, num_envs, kwargs, match", BAD_MAKE)
def test_envs_make_refuses_bad_arguments(name, num_envs, kwargs, match):
    with pytest.raises(ValueError, match=match) as e:
        envs.check_make(name, num_envs, **kwargs)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match=match):
        envs.make(name, num_envs, **kwargs)


def test_the_readme_stays_a_readme():
    """The brief's limit: README.md <= 20 KB, generated tables included (a grid merge can push it over)."""
    assert len((ROOT / "README.md").read_bytes()) <= 20_000
