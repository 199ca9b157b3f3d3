"""Tests for FlowCritic: each equation against a brute-force version, env semantics against
Gymnasium itself, the Go2 model and deploy loop, and end-to-end smoke runs.

Run: python -m pytest -q test_flowcritic.py
"""
import numpy as np
import pytest
import torch

# ===================================================================== flowcritic.py (core)
import json as _json
import os as _os
import subprocess as _sp
import sys as _sys

import flowcritic as fc

ROOT = _os.path.dirname(_os.path.abspath(__file__))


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
        rho = float(np.exp(lr[i]))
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
    f = fc.VelocityField(1, (64, 64))
    opt = torch.optim.Adam(f.parameters(), lr=3e-3)

    def sample_truth(n):
        return torch.where(torch.rand(n) < 0.5, torch.randn(n) * 0.3 - 2.0, torch.randn(n) * 0.3 + 2.0)

    obs = torch.ones(512, 1)
    for _ in range(1500):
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
    assert w1_flow < 0.2, w1_flow
    assert w1_flow < 0.4 * w1_gauss, (w1_flow, w1_gauss)
    # bf16 sampling keeps V_trunc and CoV close to fp32 on this trained field
    import copy

    with torch.no_grad():
        obs, eps = torch.ones(64, 1), torch.randn(64, 10)
        z32 = fc.sample_returns(f, obs, eps)
        z16 = fc.sample_returns(copy.deepcopy(f).to(torch.bfloat16), obs, eps)
    assert (fc.truncated_mean(z32, 1) - fc.truncated_mean(z16, 1)).abs().max() < 0.05
    assert (fc.coefficient_of_variation(z32) - fc.coefficient_of_variation(z16)).abs().max() < 0.05


def _run(*argv, timeout=300):
    return _sp.run([_sys.executable, _os.path.join(ROOT, "flowcritic.py"), *argv], capture_output=True,
                   text=True, timeout=timeout, cwd=ROOT)


@pytest.mark.parametrize("argv", [
    ["--env", "NoSuchEnv"], ["--critic", "nope"], ["--n-samples", "1"], ["--trunc-m", "10"],
    ["--num-envs", "0"], ["--num-envs", "3", "--num-steps", "3"], ["--resume", "/nonexistent.pt"],
])
def test_bad_input_fails_fast_with_one_line(argv):
    p = _run(*argv, timeout=60)
    assert p.returncode != 0
    assert "Traceback" not in p.stderr and p.stderr.strip().startswith("error:"), p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_corrupt_resume_file_is_refused(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    p = _run("--resume", str(bad), timeout=60)
    assert p.returncode != 0 and "Traceback" not in p.stderr and "cannot read checkpoint" in p.stderr


SMALL = ["--num-envs", "16", "--num-steps", "8", "--actor-hidden", "32", "32", "--critic-hidden", "32", "32",
         "--checkpoint-every", "2"]


@pytest.mark.parametrize("critic", ["flow", "mse", "avc", "cve", "qd"])
def test_every_critic_runs_end_to_end(critic, tmp_path):
    p = _run("--env", "Hopper", "--critic", critic, "--total-timesteps", "512", *SMALL, "--run-dir", str(tmp_path))
    assert p.returncode == 0, p.stderr[-2000:]
    summary = _json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["critic"] == critic and summary["global_step"] == 512
    assert _json.load(open(tmp_path / "summary.json")) == summary
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "policy.pt").exists()


def test_resume_continues_and_export_matches_actor(tmp_path):
    p = _run("--env", "Hopper", "--total-timesteps", "256", *SMALL, "--run-dir", str(tmp_path))
    assert p.returncode == 0, p.stderr[-2000:]
    p = _run("--resume", str(tmp_path / "checkpoint.pt"), "--total-timesteps", "512")
    assert p.returncode == 0, p.stderr[-2000:]
    assert _json.loads(p.stdout.strip().splitlines()[-1])["global_step"] == 512
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert ckpt["global_step"] == 512
    policy, meta = fc.load_policy(str(tmp_path / "policy.pt"))
    assert meta["format"] == "flowcritic-policy/1" and meta["obs_dim"] == 11 and meta["act_dim"] == 3
    actor, norm = fc.Actor(11, 3, (32, 32)), fc.Normalizer(11)
    actor.load_state_dict(ckpt["actor"])
    norm.load_state_dict(ckpt["obs_norm"])
    obs = torch.randn(4, 11) * 3
    with torch.no_grad():
        torch.testing.assert_close(policy(obs), actor.mean(norm(obs)))

# ===================================================================== envs.py (benchmarks)

# ===================================================================== envs.py (Go2)

# ===================================================================== go2_deploy.py

# ===================================================================== toy.py
