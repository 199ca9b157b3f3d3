"""Batched MuJoCo environments with Gymnasium v5 task definitions, stepped in C on every core.

    envs = make("Ant", num_envs=1024, seed=0)   # built-in: Ant, Humanoid, HalfCheetah, Hopper, Walker2d
    envs = make("Pusher-v5", num_envs=8)        # any other Gymnasium id runs through Gymnasium's vector env
    python envs.py --bench --env Ant --num-envs 1024

The built-in tasks reproduce Gymnasium's <Name>-v5 at default arguments (same XML from the installed
gymnasium package, observation, reward, termination, reset noise, frame skip, 1000-step limit);
test_flowcritic.py checks this step by step against Gymnasium. CPU only, no rendering.
"""
import argparse
import ctypes
import glob
import os
import time

import gymnasium as gym
import mujoco
import numpy as np
import torch

GYM_ASSETS = os.path.join(os.path.dirname(gym.__file__), "envs", "mujoco", "assets")
# MuJoCo's own divergence checks; on any of these it has already reset the mjData behind our back.
UNSTABLE_WARNINGS = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                       mujoco.mjtWarning.mjWARN_BADQACC)]


# ---------------------------------------------------------------- MuJoCo's C batch API (mjbatch.h)
class _BatchConfig(ctypes.Structure):
    _fields_ = [("nthread", ctypes.c_int), ("persistent", ctypes.c_ubyte)]


def _libmujoco():
    """The libmujoco the mujoco package itself loaded, with the mjb_* signatures declared."""
    pkg = os.path.dirname(mujoco.__file__)
    path = (glob.glob(os.path.join(pkg, "libmujoco.so*")) + glob.glob(os.path.join(pkg, "libmujoco*.dylib"))
            + glob.glob(os.path.join(pkg, "mujoco.dll")))[0]
    lib = ctypes.CDLL(path)
    P, I = ctypes.c_void_p, ctypes.c_int
    IP = ctypes.POINTER(ctypes.c_int)
    for name, res, args in [
        ("mjb_defaultConfig", None, [ctypes.POINTER(_BatchConfig)]),
        ("mjb_makeBatch", P, [P, I, ctypes.POINTER(_BatchConfig), ctypes.c_char_p, I]),
        ("mjb_deleteBatch", None, [P]), ("mjb_nstate", I, [P]), ("mjb_state", P, [P]),
        ("mjb_stateComponent", P, [P, I, IP]), ("mjb_warning", P, [P]), ("mjb_status", P, [P]),
        ("mjb_error", ctypes.c_char_p, [P, I]), ("mjb_step", I, [P, P, I, I, I]), ("mjb_forward", I, [P, P, I, I]),
        ("mjb_reset", I, [P, P, I, P, I]), ("mjb_output", P, [P, ctypes.c_char_p, IP, IP]),
        ("mjb_expand", P, [P, ctypes.c_char_p, IP, IP]), ("mjb_setConst", I, [P, P, I]),
        ("mjb_apply", I, [P, P, I, P, P, I]),
    ]:
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    return lib


class Batch:
    """N simulations of one model, one mjData each, stepped by MuJoCo's C batch API on its own threads.

    mujoco.batch.Batch wraps the same C API, but cannot run mj_rnePostConstraint after a step, which
    Gymnasium's MujocoEnv does (cfrc_ext in Ant's and Humanoid's observations); mjb_apply can, so the
    few calls used here are bound directly. Results are bit-identical to mj_step on one MjData per env.
    `bind(name)` gives state fields (qpos, qvel, ctrl, ...) as writable (N, ...) views of the state
    rows and derived fields (xpos, sensordata, ...) as read-only views, refreshed after every call;
    `expand(name)` gives per-env model parameters (domain randomisation), writable.
    """

    lib = None

    def __init__(self, model, num_envs, nthread):
        if Batch.lib is None:
            Batch.lib = _libmujoco()
        self.model, self.num_envs = model, num_envs
        config = _BatchConfig()
        self.lib.mjb_defaultConfig(ctypes.byref(config))
        config.nthread, config.persistent = nthread, 1
        error = ctypes.create_string_buffer(1000)
        self._b = self.lib.mjb_makeBatch(model._address, num_envs, ctypes.byref(config), error, len(error))
        if not self._b:
            raise RuntimeError(f"mjb_makeBatch: {error.value.decode()}")
        self._data = mujoco.MjData(model)  # shapes and dtypes of the fields
        nstate = self.lib.mjb_nstate(self._b)
        self.state = self._array(self.lib.mjb_state(self._b), np.float64, (num_envs, nstate))
        nwarning = len(self._data.warning.number)
        self.warning = self._array(self.lib.mjb_warning(self._b), np.int32, (num_envs, nwarning, 2))[..., 1]
        self.status = self._array(self.lib.mjb_status(self._b), np.int32, (num_envs,))
        # Gymnasium's do_simulation calls mj_rnePostConstraint(m, d) after mj_step; mjb_apply passes
        # (m, d, sim, arg), and the two extra register arguments are ignored by the callee.
        self._rne_post = ctypes.cast(self.lib.mj_rnePostConstraint, ctypes.c_void_p)

    def _array(self, ptr, dtype, shape):
        buf = (ctypes.c_char * (int(np.prod(shape)) * np.dtype(dtype).itemsize)).from_address(ptr)
        buf.owner = self  # the batch owns the memory: keep it alive while any view is
        return np.frombuffer(buf, dtype=dtype).reshape(shape)

    def bind(self, name):
        """A state field as a writable (N, ...) view of the state rows, else a read-only derived field."""
        shape = np.shape(getattr(self._data, name))
        components = {"qpos": mujoco.mjtState.mjSTATE_QPOS, "qvel": mujoco.mjtState.mjSTATE_QVEL,
                      "act": mujoco.mjtState.mjSTATE_ACT, "ctrl": mujoco.mjtState.mjSTATE_CTRL,
                      "qfrc_applied": mujoco.mjtState.mjSTATE_QFRC_APPLIED,
                      "xfrc_applied": mujoco.mjtState.mjSTATE_XFRC_APPLIED, "time": mujoco.mjtState.mjSTATE_TIME}
        if name in components:
            size = ctypes.c_int()
            ptr = self.lib.mjb_stateComponent(self._b, int(components[name]), ctypes.byref(size))
            offset = (ptr - self.lib.mjb_state(self._b)) // 8
            return self.state[:, offset:offset + size.value].reshape((self.num_envs,) + shape)
        size, elem = ctypes.c_int(), ctypes.c_int()
        ptr = self.lib.mjb_output(self._b, name.encode(), ctypes.byref(size), ctypes.byref(elem))
        if not ptr:
            raise ValueError(f"{name} is not an mjData field the batch can output")
        out = self._array(ptr, np.asarray(getattr(self._data, name)).dtype, (self.num_envs,) + shape)
        out.flags.writeable = False
        return out

    def expand(self, name):
        """Per-env values of an MjModel field, (N, ...), writable; call set_const() after mass/inertia edits."""
        size, elem = ctypes.c_int(), ctypes.c_int()
        ptr = self.lib.mjb_expand(self._b, name.encode(), ctypes.byref(size), ctypes.byref(elem))
        if not ptr:
            raise ValueError(f"{name} is not an MjModel field the batch can expand")
        template = np.asarray(getattr(self.model, name))
        return self._array(ptr, template.dtype, (self.num_envs,) + template.shape)

    def _ids(self, ids):
        if ids is None:
            return None, 0, None
        ids = np.ascontiguousarray(ids, dtype=np.int32)
        # The C API aborts the process on bad ids, so check here: sorted, unique, in range.
        if ids.ndim != 1 or (len(ids) and (ids[0] < 0 or ids[-1] >= self.num_envs or (np.diff(ids) <= 0).any())):
            raise ValueError(f"env ids must be sorted, unique and in [0, {self.num_envs}), got {ids}")
        return ids.ctypes.data, len(ids), ids

    def _check(self, nfail):
        if nfail:
            bad = np.flatnonzero(self.status)
            raise RuntimeError(f"MuJoCo failed in envs {bad[:10].tolist()}: {self.lib.mjb_error(self._b, int(bad[0])).decode()}")

    def step(self, nstep, ids=None):
        """nstep mj_step calls per env; returns the number of envs MuJoCo raised an error in (see status)."""
        if nstep < 1:
            raise ValueError("nstep must be positive")
        ptr, n, _keep = self._ids(ids)
        return self.lib.mjb_step(self._b, ptr, n, nstep, int(mujoco.mjtStage.mjSTAGE_NONE))

    def rne_post_constraint(self, ids=None):
        ptr, n, _keep = self._ids(ids)
        self._check(self.lib.mjb_apply(self._b, ptr, n, self._rne_post, None, 0))
        # A call with no stages only copies the derived fields out, which mjb_apply does not.
        self._check(self.lib.mjb_forward(self._b, ptr, n, int(mujoco.mjtStage.mjSTAGE_NONE)))

    def forward(self, ids=None):
        ptr, n, _keep = self._ids(ids)
        self._check(self.lib.mjb_forward(self._b, ptr, n, int(mujoco.mjtStage.mjSTAGE_ACC)))

    def reset(self, ids=None):
        """mj_resetData, without mj_forward: the caller writes the new state, then calls forward()."""
        ptr, n, _keep = self._ids(ids)
        self._check(self.lib.mjb_reset(self._b, ptr, n, None, int(mujoco.mjtStage.mjSTAGE_NONE)))

    def set_const(self, ids=None):
        ptr, n, _keep = self._ids(ids)
        self._check(self.lib.mjb_setConst(self._b, ptr, n))

    def close(self):
        if getattr(self, "_b", None):
            self.lib.mjb_deleteBatch(self._b)
            self._b = None

    __del__ = close


# ---------------------------------------------------------------- batched env base
class MujocoVecEnv:
    """N copies of one MuJoCo model stepped as a Batch, with Gymnasium's MujocoEnv semantics per env.

    The task reads batched arrays named like MjData's: `self.qpos` [N, nq], `self.qvel`, `self.ctrl`
    (state, writable) and the derived fields listed in `fields` (`self.xpos` [N, nbody, 3],
    `self.cfrc_ext` [N, nbody, 6], ...), and computes observation, reward terms and termination on
    them, vectorised over the batch.

    A task subclass sets `xml`, `frame_skip`, `fields` and defines `observation`, `reward_terms`,
    `terminated` and `reset_state`; it may override `pre_step` (quantities needed from before the
    physics step), `physics_step` (e.g. a PD loop at the physics rate: set self.ctrl, then
    self.batch.step(1), repeated), `critic_observation` and `export_metadata`. Per-env model
    parameters (friction, masses) are `self.batch.expand("geom_friction")` and the like.
    """

    xml: str = ""
    frame_skip: int = 1
    max_episode_steps: int = 1000
    fields: tuple = ()  # derived mjData fields the task reads, beyond the state (qpos, qvel, ctrl)
    post_constraint: bool = False  # mj_rnePostConstraint after each step (cfrc_ext), as Gymnasium does
    num_threads: int = os.cpu_count() or 1

    def __init__(self, num_envs, seed=0, device="cpu"):
        self.name = type(self).__name__
        self.num_envs, self.device = num_envs, torch.device(device)
        self.model = self.load_model()
        self.batch = Batch(self.model, num_envs, self.num_threads)
        self.dt = self.model.opt.timestep * self.frame_skip
        self.init_qpos = self.model.qpos0.copy()
        self.init_qvel = np.zeros(self.model.nv)
        # One generator per env seeded seed+i, like Gymnasium's vector envs: env i's resets equal
        # gymnasium.make(...).reset(seed=seed+i) followed by unseeded resets.
        self.rngs = [np.random.default_rng(seed + i) for i in range(num_envs)]
        for name in ("qpos", "qvel", "ctrl") + tuple(self.fields):
            setattr(self, name, self.batch.bind(name))

        ctrlrange = self.model.actuator_ctrlrange
        self._low, self._high = ctrlrange[:, 0].copy(), ctrlrange[:, 1].copy()
        self.act_dim = self.model.nu
        self.action_low = torch.tensor(self._low, dtype=torch.float32, device=self.device)
        self.action_high = torch.tensor(self._high, dtype=torch.float32, device=self.device)
        self.ep_return = np.zeros(num_envs)
        self.ep_length = np.zeros(num_envs, dtype=np.int64)
        self.batch.reset()  # a valid state for the sizes below; reset() draws the first episodes
        self.batch.forward()
        self.obs_dim, self.critic_obs_dim = (o.shape[1] for o in self._observe())

    def load_model(self):
        return mujoco.MjModel.from_xml_path(self.xml)

    # ------------------------------------------------------------------ task interface
    def observation(self):
        raise NotImplementedError

    def critic_observation(self):
        return self.observation()

    def reward_terms(self, before, action):
        """Dict of named reward terms [N] (signed); the reward is their sum."""
        raise NotImplementedError

    def terminated(self):
        return np.zeros(self.num_envs, dtype=bool)

    def reset_state(self, rng):
        """qpos [nq], qvel [nv] of a new episode, drawn with this env's generator."""
        raise NotImplementedError

    def pre_step(self):
        return None

    def export_metadata(self):
        return {}

    # ------------------------------------------------------------------ physics
    def physics_step(self, action):
        """Advance every env by one control step; returns the ids of envs MuJoCo raised an error in."""
        self.ctrl[:] = action
        failed = self.batch.step(self.frame_skip)
        if self.post_constraint:
            self.batch.rne_post_constraint()
        return np.flatnonzero(self.batch.status) if failed else np.zeros(0, dtype=np.int64)

    def _reset_rows(self, rows):
        # Same sequence as Gymnasium's MujocoEnv.reset: mj_resetData, then set_state (mj_forward).
        self.batch.reset(rows)
        for i in rows:
            self.qpos[i], self.qvel[i] = self.reset_state(self.rngs[i])
        self.batch.forward(rows)
        self.ep_return[rows] = 0.0
        self.ep_length[rows] = 0

    # ------------------------------------------------------------------ batched API (torch)
    def _t(self, x, dtype=torch.float32):
        x = np.ascontiguousarray(x, dtype=np.float32 if dtype == torch.float32 else bool)
        return torch.from_numpy(x).to(self.device)

    def _observe(self):
        self._obs = self.observation()
        shared = type(self).critic_observation is MujocoVecEnv.critic_observation
        self._critic_obs = self._obs if shared else self.critic_observation()
        return self._obs, self._critic_obs

    def reset(self):
        self._reset_rows(np.arange(self.num_envs))
        return self._t(self._observe()[0])

    def critic_obs(self):
        return self._t(self._critic_obs)

    def set_state(self, qpos, qvel):
        self.qpos[:] = np.asarray(torch.as_tensor(qpos).cpu(), dtype=np.float64).reshape(self.qpos.shape)
        self.qvel[:] = np.asarray(torch.as_tensor(qvel).cpu(), dtype=np.float64).reshape(self.qvel.shape)
        self.batch.warning[:] = 0
        self.batch.forward()
        bad = np.flatnonzero(self.batch.warning[:, UNSTABLE_WARNINGS].any(1))
        if len(bad):
            raise ValueError(f"{self.name}: MuJoCo rejected the state of envs {bad[:10].tolist()} as diverged")
        return self._t(self._observe()[0])

    def _check_action(self, actions):
        a = actions.detach().cpu().numpy() if isinstance(actions, torch.Tensor) else np.asarray(actions)
        if a.shape != (self.num_envs, self.act_dim):
            raise ValueError(f"{self.name}: actions must have shape ({self.num_envs}, {self.act_dim}), got {a.shape}")
        a = a.astype(np.float64)
        if not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
            raise ValueError(f"{self.name}: non-finite actions in rows {bad[:10].tolist()}")
        return a

    def step(self, actions):
        action = np.clip(self._check_action(actions), self._low, self._high)
        last_obs, last_critic_obs = self._obs, self._critic_obs
        before = self.pre_step()
        self.batch.warning[:] = 0

        failed = self.physics_step(action)

        unstable = self.batch.warning[:, UNSTABLE_WARNINGS].any(1)
        unstable |= ~(np.isfinite(self.qpos).all(1) & np.isfinite(self.qvel).all(1))
        unstable[failed] = True
        terms = self.reward_terms(before, action)
        reward = sum(terms.values())
        terminated = self.terminated()
        obs, critic_obs = self._observe()
        if unstable.any():
            # The last valid observation stands in for the diverged one; the episode ends as truncated.
            reward = np.where(unstable, 0.0, reward)
            terminated &= ~unstable
            obs[unstable] = last_obs[unstable]
            if critic_obs is not obs:
                critic_obs[unstable] = last_critic_obs[unstable]
        self.ep_return += reward
        self.ep_length += 1
        truncated = (self.ep_length >= self.max_episode_steps) | unstable
        done = np.flatnonzero(terminated | truncated)
        info = {"episode_return": self._t(self.ep_return[done]), "episode_length": self._t(self.ep_length[done]),
                "unstable": int(unstable.sum()), "reward_terms": {k: float(np.mean(v)) for k, v in terms.items()}}
        info["final_obs"] = self._t(obs)
        info["final_critic_obs"] = info["final_obs"] if critic_obs is obs else self._t(critic_obs)
        if len(done):
            self._reset_rows(done)
            obs, critic_obs = self._observe()
        return self._t(obs), self._t(reward), self._t(terminated, torch.bool), self._t(truncated, torch.bool), info

    def close(self):
        self.batch.close()


# ---------------------------------------------------------------- Gymnasium v5 tasks
class Ant(MujocoVecEnv):
    """gymnasium/envs/mujoco/ant_v5.py at default arguments."""

    xml = os.path.join(GYM_ASSETS, "ant.xml")
    frame_skip = 5
    fields = ("xpos", "cfrc_ext")
    post_constraint = True
    forward_reward_weight, ctrl_cost_weight, contact_cost_weight, healthy_reward = 1.0, 0.5, 5e-4, 1.0
    healthy_z_range, contact_force_range, reset_noise_scale = (0.2, 1.0), (-1.0, 1.0), 0.1

    def contact_forces(self):
        return np.clip(self.cfrc_ext, *self.contact_force_range)

    def healthy(self):
        finite = np.isfinite(self.qpos).all(1) & np.isfinite(self.qvel).all(1)
        z = self.qpos[:, 2]
        return finite & (self.healthy_z_range[0] <= z) & (z <= self.healthy_z_range[1])

    def observation(self):
        return np.concatenate([self.qpos[:, 2:], self.qvel, self.contact_forces()[:, 1:].reshape(self.num_envs, -1)], 1)

    def pre_step(self):
        return self.xpos[:, 1, :2].copy()  # main body (torso) position

    def reward_terms(self, before, action):
        x_velocity = (self.xpos[:, 1, 0] - before[:, 0]) / self.dt
        return {
            "forward": self.forward_reward_weight * x_velocity,
            "healthy": self.healthy_reward * self.healthy(),
            "ctrl_cost": -self.ctrl_cost_weight * np.square(action).sum(1),
            "contact_cost": -self.contact_cost_weight * np.square(self.contact_forces()).sum((1, 2)),
        }

    def terminated(self):
        return ~self.healthy()

    def reset_state(self, rng):
        s = self.reset_noise_scale
        qpos = self.init_qpos + rng.uniform(-s, s, self.model.nq)
        return qpos, self.init_qvel + s * rng.standard_normal(self.model.nv)


class Humanoid(MujocoVecEnv):
    """gymnasium/envs/mujoco/humanoid_v5.py at default arguments."""

    xml = os.path.join(GYM_ASSETS, "humanoid.xml")
    frame_skip = 5
    fields = ("xipos", "cinert", "cvel", "qfrc_actuator", "cfrc_ext")
    post_constraint = True
    forward_reward_weight, ctrl_cost_weight, contact_cost_weight, healthy_reward = 1.25, 0.1, 5e-7, 5.0
    contact_cost_max, healthy_z_range, reset_noise_scale = 10.0, (1.0, 2.0), 1e-2

    def mass_center(self):
        mass = self.model.body_mass
        return np.einsum("b,nbj->nj", mass, self.xipos)[:, :2] / mass.sum()

    def healthy(self):
        z = self.qpos[:, 2]
        return (self.healthy_z_range[0] < z) & (z < self.healthy_z_range[1])

    def observation(self):
        n = self.num_envs
        return np.concatenate([self.qpos[:, 2:], self.qvel, self.cinert[:, 1:].reshape(n, -1),
                               self.cvel[:, 1:].reshape(n, -1), self.qfrc_actuator[:, 6:],
                               self.cfrc_ext[:, 1:].reshape(n, -1)], 1)

    def pre_step(self):
        return self.mass_center()

    def reward_terms(self, before, action):
        x_velocity = (self.mass_center()[:, 0] - before[:, 0]) / self.dt
        contact_cost = self.contact_cost_weight * np.square(self.cfrc_ext).sum((1, 2))
        return {
            "forward": self.forward_reward_weight * x_velocity,
            "healthy": self.healthy_reward * self.healthy(),
            "ctrl_cost": -self.ctrl_cost_weight * np.square(action).sum(1),
            "contact_cost": -np.minimum(contact_cost, self.contact_cost_max),
        }

    def terminated(self):
        return ~self.healthy()

    def reset_state(self, rng):
        s = self.reset_noise_scale
        qpos = self.init_qpos + rng.uniform(-s, s, self.model.nq)
        return qpos, self.init_qvel + rng.uniform(-s, s, self.model.nv)


class HalfCheetah(MujocoVecEnv):
    """gymnasium/envs/mujoco/half_cheetah_v5.py at default arguments (never terminates)."""

    xml = os.path.join(GYM_ASSETS, "half_cheetah.xml")
    frame_skip = 5
    forward_reward_weight, ctrl_cost_weight, reset_noise_scale = 1.0, 0.1, 0.1

    def observation(self):
        return np.concatenate([self.qpos[:, 1:], self.qvel], 1)

    def pre_step(self):
        return self.qpos[:, 0].copy()

    def reward_terms(self, before, action):
        return {
            "forward": self.forward_reward_weight * (self.qpos[:, 0] - before) / self.dt,
            "ctrl_cost": -self.ctrl_cost_weight * np.square(action).sum(1),
        }

    def reset_state(self, rng):
        s = self.reset_noise_scale
        qpos = self.init_qpos + rng.uniform(-s, s, self.model.nq)
        return qpos, self.init_qvel + s * rng.standard_normal(self.model.nv)


class Hopper(MujocoVecEnv):
    """gymnasium/envs/mujoco/hopper_v5.py at default arguments."""

    xml = os.path.join(GYM_ASSETS, "hopper.xml")
    frame_skip = 4
    forward_reward_weight, ctrl_cost_weight, healthy_reward, reset_noise_scale = 1.0, 1e-3, 1.0, 5e-3
    healthy_state_range, healthy_z_range, healthy_angle_range = (-100.0, 100.0), (0.7, float("inf")), (-0.2, 0.2)

    def healthy(self):
        state = np.concatenate([self.qpos, self.qvel], 1)[:, 2:]
        z, angle = self.qpos[:, 1], self.qpos[:, 2]
        lo, hi = self.healthy_state_range
        return (((lo < state) & (state < hi)).all(1)
                & (self.healthy_z_range[0] < z) & (z < self.healthy_z_range[1])
                & (self.healthy_angle_range[0] < angle) & (angle < self.healthy_angle_range[1]))

    def observation(self):
        return np.concatenate([self.qpos[:, 1:], np.clip(self.qvel, -10, 10)], 1)

    def pre_step(self):
        return self.qpos[:, 0].copy()

    def reward_terms(self, before, action):
        return {
            "forward": self.forward_reward_weight * (self.qpos[:, 0] - before) / self.dt,
            "healthy": self.healthy_reward * self.healthy(),
            "ctrl_cost": -self.ctrl_cost_weight * np.square(action).sum(1),
        }

    def terminated(self):
        return ~self.healthy()

    def reset_state(self, rng):
        s = self.reset_noise_scale
        qpos = self.init_qpos + rng.uniform(-s, s, self.model.nq)
        return qpos, self.init_qvel + rng.uniform(-s, s, self.model.nv)


class Walker2d(Hopper):
    """gymnasium/envs/mujoco/walker2d_v5.py at default arguments."""

    xml = os.path.join(GYM_ASSETS, "walker2d_v5.xml")
    healthy_z_range, healthy_angle_range = (0.8, 2.0), (-1.0, 1.0)

    def healthy(self):
        z, angle = self.qpos[:, 1], self.qpos[:, 2]
        return ((self.healthy_z_range[0] < z) & (z < self.healthy_z_range[1])
                & (self.healthy_angle_range[0] < angle) & (angle < self.healthy_angle_range[1]))


# ---------------------------------------------------------------- any other Gymnasium id
class GymnasiumVecEnv:
    """Any registered Gymnasium id behind the same batched torch interface (SyncVectorEnv, same-step reset)."""

    def __init__(self, name, num_envs, seed=0, device="cpu", **kwargs):
        self.name, self.num_envs, self.device = name, num_envs, torch.device(device)
        self.envs = gym.vector.SyncVectorEnv([lambda: gym.make(name, **kwargs) for _ in range(num_envs)],
                                             autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        obs_space, act_space = self.envs.single_observation_space, self.envs.single_action_space
        if not isinstance(obs_space, gym.spaces.Box) or not isinstance(act_space, gym.spaces.Box):
            raise ValueError(f"{name}: only Box observation and action spaces are supported")
        self.obs_dim = self.critic_obs_dim = int(np.prod(obs_space.shape))
        self.act_dim = int(np.prod(act_space.shape))
        self._low, self._high = act_space.low.astype(np.float64), act_space.high.astype(np.float64)
        self.action_low = torch.tensor(self._low, dtype=torch.float32, device=self.device)
        self.action_high = torch.tensor(self._high, dtype=torch.float32, device=self.device)
        self.max_episode_steps = self.envs.envs[0].spec.max_episode_steps
        self.seed, self._seeded = seed, False
        self.ep_return = np.zeros(num_envs)
        self.ep_length = np.zeros(num_envs, dtype=np.int64)
        self._obs = torch.zeros(num_envs, self.obs_dim, device=self.device)  # reset() draws the first episodes

    def _t(self, x, dtype=torch.float32):
        return torch.as_tensor(np.asarray(x), dtype=dtype, device=self.device)

    def reset(self):
        obs, _ = self.envs.reset(seed=None if self._seeded else self.seed)
        self._seeded = True
        self.ep_return[:] = 0.0
        self.ep_length[:] = 0
        self._obs = self._t(obs.reshape(self.num_envs, -1))
        return self._obs

    def critic_obs(self):
        return self._obs

    def set_state(self, qpos, qvel):
        qpos, qvel = np.asarray(torch.as_tensor(qpos).cpu()), np.asarray(torch.as_tensor(qvel).cpu())
        obs = []
        for i, env in enumerate(self.envs.envs):
            env.unwrapped.set_state(qpos[i].astype(np.float64), qvel[i].astype(np.float64))
            obs.append(env.unwrapped._get_obs())
        self._obs = self._t(np.stack(obs))
        return self._obs

    def step(self, actions):
        a = actions.detach().cpu().numpy() if isinstance(actions, torch.Tensor) else np.asarray(actions)
        if a.shape != (self.num_envs, self.act_dim):
            raise ValueError(f"{self.name}: actions must have shape ({self.num_envs}, {self.act_dim}), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"{self.name}: non-finite actions")
        a = np.clip(a.astype(np.float64), self._low, self._high).astype(self.envs.single_action_space.dtype)
        obs, reward, terminated, truncated, infos = self.envs.step(a)
        final_obs = np.array(obs, dtype=np.float64).reshape(self.num_envs, -1)
        if "final_obs" in infos:
            for i in np.flatnonzero(infos["_final_obs"]):
                final_obs[i] = np.asarray(infos["final_obs"][i]).reshape(-1)
        self.ep_return += reward
        self.ep_length += 1
        done = np.flatnonzero(terminated | truncated)
        info = {"episode_return": self._t(self.ep_return[done]), "episode_length": self._t(self.ep_length[done]),
                "unstable": 0, "final_obs": self._t(final_obs)}
        info["final_critic_obs"] = info["final_obs"]
        self.ep_return[done] = 0.0
        self.ep_length[done] = 0
        self._obs = self._t(obs.reshape(self.num_envs, -1))
        return (self._obs, self._t(reward), self._t(terminated, torch.bool), self._t(truncated, torch.bool), info)

    def export_metadata(self):
        return {}

    def close(self):
        self.envs.close()


# Built-in tasks by name; later sections add theirs (TASKS["Go2..."] = ...).
TASKS = {"Ant": Ant, "Humanoid": Humanoid, "HalfCheetah": HalfCheetah, "Hopper": Hopper, "Walker2d": Walker2d}


def make(name, num_envs, seed=0, device="cpu", **kwargs):
    """Batched env: a built-in task from TASKS, or any registered Gymnasium id through Gymnasium's vector env.

    kwargs go to the task class, or to gymnasium.make for a Gymnasium id. "Ant-v5" (not "Ant") is
    Gymnasium's own implementation, for comparisons.
    """
    if name in TASKS:
        return TASKS[name](num_envs, seed=seed, device=device, **kwargs)
    if name in gym.registry:
        return GymnasiumVecEnv(name, num_envs, seed=seed, device=device, **kwargs)
    raise ValueError(f"unknown env {name!r}; valid names: built-in {sorted(TASKS)} "
                     f"or any registered Gymnasium id, e.g. 'InvertedPendulum-v5', 'Pusher-v5'")


# ---------------------------------------------------------------- benchmark
def bench(env_name, num_envs, steps, gym_envs, threads, rounds=5):
    """Steps/s of this module vs bare mujoco.rollout (the C limit) vs Gymnasium's SyncVectorEnv.

    The three run in interleaved rounds of steps // rounds batched steps, so load from other processes
    hits all of them alike; each figure is the total env steps over the total time of its rounds.
    """
    from mujoco import rollout

    env = make(env_name, num_envs)
    env.reset()
    lo, hi = env.action_low, env.action_high

    def run_envs(n):
        for _ in range(n):
            env.step(lo + (hi - lo) * torch.rand(num_envs, env.act_dim))

    model, fs = env.model, env.frame_skip
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(model, spec)
    state = np.empty((num_envs, nstate))
    scratch = mujoco.MjData(model)
    for i in range(num_envs):
        mujoco.mj_setState(model, scratch, env.batch.state[i], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_getState(model, scratch, state[i], spec)
    pool = rollout.Rollout(nthread=threads)
    datas, models = [mujoco.MjData(model) for _ in range(threads)], [model] * num_envs
    out, sens = np.empty((num_envs, fs, nstate)), np.empty((num_envs, fs, model.nsensordata))
    rng, (ctrl_lo, ctrl_hi) = np.random.default_rng(0), model.actuator_ctrlrange.T

    def run_rollout(n):
        for _ in range(n):
            ctrl = np.repeat(rng.uniform(ctrl_lo, ctrl_hi, (num_envs, 1, model.nu)), fs, axis=1)
            pool.rollout(models, datas, state, ctrl, nstep=fs, state=out, sensordata=sens, skip_checks=True,
                         initial_warmstart=None, chunk_size=max(1, num_envs // (threads * 10)))
            state[:] = out[:, -1]

    genv = gym.make_vec(f"{env_name}-v5", num_envs=gym_envs, vectorization_mode="sync")
    genv.reset(seed=0)
    gym_steps = max(1, steps * num_envs // (4 * gym_envs))  # roughly a quarter of the others' time

    def run_gym(n):
        for _ in range(n):
            genv.step(genv.action_space.sample())

    runs = [("envs.py (this module)", num_envs, run_envs, steps), (f"bare mujoco.rollout, {threads} threads", num_envs,
            run_rollout, steps), ("gymnasium SyncVectorEnv", gym_envs, run_gym, gym_steps)]
    elapsed = [0.0] * len(runs)
    for _, _, fn, n in runs:
        fn(max(1, n // (2 * rounds)))  # warm-up
    for _ in range(rounds):
        for k, (_, _, fn, n) in enumerate(runs):
            t0 = time.perf_counter()
            fn(n // rounds)
            elapsed[k] += time.perf_counter() - t0
    sps = [n_envs * (n // rounds) * rounds / t for (_, n_envs, _, n), t in zip(runs, elapsed)]
    env.close(), pool.close(), genv.close()

    print(f"\n{env_name}: {num_envs} envs, frame_skip {fs}, {threads} threads, {rounds} interleaved rounds\n")
    print("| implementation | envs | steps/s | vs rollout limit | vs SyncVectorEnv |")
    print("|---|---:|---:|---:|---:|")
    for (label, n_envs, _, _), s in zip(runs, sps):
        print(f"| {label} | {n_envs} | {s:,.0f} | {s / sps[1]:.2f}x | {s / sps[2]:.2f}x |")
    return sps


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bench", action="store_true", help="run the throughput benchmark")
    p.add_argument("--env", default="Ant", help="built-in task name")
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--steps", type=int, default=50, help="batched steps timed per implementation")
    p.add_argument("--gym-envs", type=int, default=16, help="envs in Gymnasium's SyncVectorEnv")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="threads for the rollout limit")
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    if args.bench:
        bench(args.env, args.num_envs, args.steps, args.gym_envs, args.threads, args.rounds)
    else:
        p.print_help()


# ---------------------------------------------------------------- Go2 locomotion


if __name__ == "__main__":  # last, so that every section's tasks are registered
    main()
