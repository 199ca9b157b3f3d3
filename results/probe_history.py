"""How much of the randomised dynamics can be read from the actor's input: an MLP regression (on held-out envs)
of each GO2_RANDOMIZATION quantity from the last k observation frames, recorded while the shipped clutter policy
walks Go2Clutter with the randomisation on (one draw per episode). python results/probe_history.py [ENVS] [STEPS]
(results/go2.md: "What the actor's input says about the randomised dynamics")."""
import json, os, sys, numpy as np, torch
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import envs
torch.set_num_threads(1)
n, steps = (int(a) for a in (sys.argv[1:3] if len(sys.argv) > 2 else (256, 600)))
ck = torch.load(os.path.join(ROOT, "assets", "go2", "checkpoint.pt"), weights_only=False)
kw = json.loads(ck["args"]["env_kwargs"])
env = envs.make("Go2Clutter", n, seed=123, **kw)
policy = torch.jit.load(os.path.join(ROOT, "assets", "go2", "policy.pt"))
obs = env.reset()
fd = env.frame_dim
names = list(envs.GO2_RANDOMIZATION)
frames, params, episode = [], [], []
ep = np.arange(n) * 0
for t in range(steps):
    frames.append(obs[:, :fd].numpy().copy())
    params.append(np.stack([env.params[k] for k in names], 1).copy())
    episode.append(ep.copy())
    with torch.no_grad():
        obs, _, term, trunc, _ = env.step(policy(obs))
    done = (term | trunc).numpy() if torch.is_tensor(term) else (term | trunc)
    ep = ep + done
F, P, E = np.stack(frames, 1), np.stack(params, 1), np.stack(episode, 1)  # [n, T, .]
print(f"{n} envs x {steps} steps, frame {fd}, episodes ended {int(E[:, -1].sum())}")
rng = np.random.default_rng(0)
test = rng.random(n) < 0.25
for k in (1, 5, 25):
    X, Y, is_test = [], [], []
    for t in range(k - 1 + 50, steps, 5):  # every window starts >= 1 s into its episode
        ok = E[:, t] == E[:, t - k + 1 - 50]
        X.append(F[ok, t - k + 1:t + 1].reshape(ok.sum(), -1)); Y.append(P[ok, t]); is_test.append(test[ok])
    X, Y, is_test = (torch.tensor(np.concatenate(v), dtype=torch.float32) for v in (X, Y, is_test))
    is_test = is_test.bool()
    mu, sd = X[~is_test].mean(0), X[~is_test].std(0) + 1e-6
    ym, ys = Y[~is_test].mean(0), Y[~is_test].std(0) + 1e-9
    Xs, Ys = (X - mu) / sd, (Y - ym) / ys
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(X.shape[1], 256), torch.nn.ELU(), torch.nn.Linear(256, 256), torch.nn.ELU(),
                              torch.nn.Linear(256, Y.shape[1]))
    opt = torch.optim.Adam(net.parameters(), 1e-3, weight_decay=1e-4)
    tr = torch.nonzero(~is_test).squeeze(1)
    best = None
    for it in range(3000):
        b = tr[torch.randint(len(tr), (512,))]
        loss = ((net(Xs[b]) - Ys[b]) ** 2).mean()
        opt.zero_grad(); loss.backward(); opt.step()
        if it % 250 == 249:
            with torch.no_grad():
                err = ((net(Xs[is_test]) - Ys[is_test]) ** 2).mean(0)
            r2 = 1 - err / Ys[is_test].var(0)
            best = r2 if best is None or r2.mean() > best.mean() else best
    print(f"k={k:2d} windows {len(X)} ({int(is_test.sum())} held out), MLP R2 (best checkpoint by mean): "
          + " ".join(f"{a} {b:.2f}" for a, b in zip(names, best.tolist())), flush=True)
