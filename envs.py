"""Batched MuJoCo environments with Gymnasium v5 task definitions, stepped in C on every core.

    envs = make("Ant", num_envs=1024, seed=0)   # built-in: Ant, Humanoid, HalfCheetah, Hopper, Walker2d
    envs = make("Pusher-v5", num_envs=8)        # any other Gymnasium id runs through Gymnasium's vector env
    envs = make("Go2", 64, randomize=False)     # a task's settings as options; bad ones raise ValueError first
    envs = make("Go2Clutter", 512)              # also Go2Stairs: the Go2 tasks, domain randomisation on

The built-in tasks reproduce Gymnasium's <Name>-v5 at default arguments (same XML from the installed
gymnasium package, observation, reward, termination, reset noise, frame skip, 1000-step limit);
test_flowcritic.py checks this step by step against Gymnasium. CPU only, no rendering. The throughput
benchmark is results/env_bench.py.
"""
import ctypes
import glob
import inspect
import numbers
import os
import sys

import gymnasium as gym
import mujoco
import numpy as np
import torch

GYM_ASSETS = os.path.join(os.path.dirname(gym.__file__), "envs", "mujoco", "assets")

_WARNED = set()


def _mujoco_warning(message):
    """MuJoCo's warnings to stderr, each text once per process (its "Time = ..." aside): MuJoCo's default
    handler prints them to stdout (into go2_deploy's JSON) and appends them to a MUJOCO_LOG.TXT in the working
    directory, one per env and episode that diverges (the envs count those in info["unstable"])."""
    key = message.split(" Time = ")[0]
    if key not in _WARNED:
        _WARNED.add(key)
        sys.stderr.write(f"MuJoCo warning: {message}\n")


if mujoco.get_mju_user_warning() is None:  # a handler the user installed stays
    mujoco.set_mju_user_warning(_mujoco_warning)


def load_mjcf(path):
    """The MjModel mujoco.MjModel.from_xml_path(path) compiles, field for field, without MuJoCo's deprecation
    warning for <compiler settotalmass> (Gymnasium's half_cheetah.xml has it), which printed twice per run and
    appended to a MUJOCO_LOG.TXT in the working directory. As the warning suggests, the model compiles without
    the attribute and mj_setTotalmass and mj_setConst then scale it; the compiler's mean mass and inertia
    (stat.meanmass, stat.meaninertia: the solver's scale) are the scaled model's, computed here as the compiler
    does. test_flowcritic.py checks every model field against from_xml_path."""
    try:
        spec = mujoco.MjSpec.from_file(path)
        total = spec.compiler.settotalmass
        if total <= 0:
            return spec.compile()
        spec.compiler.settotalmass = -1
        model = spec.compile()
    except ValueError:
        return mujoco.MjModel.from_xml_path(path)  # raises MuJoCo's own message (a parse error names its line)
    mujoco.mj_setTotalmass(model, total)
    data = mujoco.MjData(model)
    mujoco.mj_setConst(model, data)
    mujoco.mj_forward(model, data)  # the mass matrix at qpos0
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    inertia, mass = 0.0, 0.0
    for i in range(model.nv):  # summed in order, as the compiler's loops
        inertia += full[i, i]
    for b in range(1, model.nbody):
        mass += model.body_mass[b]
    model.stat.meaninertia = inertia / model.nv if model.nv else 1.0
    model.stat.meanmass = mass / (model.nbody - 1) if model.nbody > 1 else 1.0
    return model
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
    `expand(name)` gives per-env model parameters (domain randomisation), writable. The batch steps
    its own copy of the model: later edits of the MjModel passed in do not reach it.
    """

    lib = None

    def __init__(self, model, num_envs, nthread):
        if Batch.lib is None:
            Batch.lib = _libmujoco()
        self.model, self.num_envs = model, num_envs
        check_memory("MuJoCo batch", num_envs, _mujoco_env_bytes(model), "MuJoCo's per-env data")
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

    def owns(self, x):
        """Whether x is a view of this batch's memory (which close() frees)."""
        while isinstance(x, np.ndarray):
            x = x.base
        return getattr(x, "owner", None) is self

    @property
    def closed(self):
        return not getattr(self, "_b", None)

    @property
    def handle(self):
        # The C API on a deleted batch kills the process: refuse here instead.
        if self.closed:
            raise RuntimeError("MuJoCo batch is closed")
        return self._b

    def bind(self, name):
        """A state field as a writable (N, ...) view of the state rows, else a read-only derived field."""
        shape = np.shape(getattr(self._data, name))
        if name in ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "qfrc_applied", "xfrc_applied", "time"):
            size, component = ctypes.c_int(), getattr(mujoco.mjtState, f"mjSTATE_{name.upper()}")
            ptr = self.lib.mjb_stateComponent(self.handle, int(component), ctypes.byref(size))
            offset = (ptr - self.lib.mjb_state(self.handle)) // 8
            return self.state[:, offset:offset + size.value].reshape((self.num_envs,) + shape)
        size, elem = ctypes.c_int(), ctypes.c_int()
        ptr = self.lib.mjb_output(self.handle, name.encode(), ctypes.byref(size), ctypes.byref(elem))
        if not ptr:
            raise ValueError(f"{name} is not an mjData field the batch can output")
        out = self._array(ptr, np.asarray(getattr(self._data, name)).dtype, (self.num_envs,) + shape)
        out.flags.writeable = False
        return out

    def expand(self, name):
        """Per-env values of an MjModel field, (N, ...), writable; MjOption fields as "opt.<name>", (N,).
        Call set_const() after mass/inertia edits."""
        size, elem = ctypes.c_int(), ctypes.c_int()
        ptr = self.lib.mjb_expand(self.handle, name.encode(), ctypes.byref(size), ctypes.byref(elem))
        if not ptr:
            raise ValueError(f"{name} is not an MjModel field the batch can expand")
        if name.startswith("opt."):  # stored as mjtNum or int
            dtype = np.float64 if isinstance(getattr(self.model.opt, name[4:]), float) else np.int32
            return self._array(ptr, dtype, (self.num_envs,))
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
            message = self.lib.mjb_error(self.handle, int(bad[0])).decode()
            raise RuntimeError(f"MuJoCo failed in envs {bad[:10].tolist()}: {message}")

    def step(self, nstep, ids=None):
        """nstep mj_step calls per env; returns the number of envs MuJoCo raised an error in (see status)."""
        if nstep < 1:
            raise ValueError("nstep must be positive")
        ptr, n, _keep = self._ids(ids)
        return self.lib.mjb_step(self.handle, ptr, n, nstep, int(mujoco.mjtStage.mjSTAGE_NONE))

    def rne_post_constraint(self, ids=None):
        ptr, n, _keep = self._ids(ids)
        self._check(self.lib.mjb_apply(self.handle, ptr, n, self._rne_post, None, 0))
        # A call with no stages only copies the derived fields out, which mjb_apply does not.
        self._check(self.lib.mjb_forward(self.handle, ptr, n, int(mujoco.mjtStage.mjSTAGE_NONE)))

    def forward(self, ids=None):
        ptr, n, _keep = self._ids(ids)
        self._check(self.lib.mjb_forward(self.handle, ptr, n, int(mujoco.mjtStage.mjSTAGE_ACC)))

    def reset(self, ids=None):
        """mj_resetData, without mj_forward: the caller writes the new state, then calls forward()."""
        ptr, n, _keep = self._ids(ids)
        self._check(self.lib.mjb_reset(self.handle, ptr, n, None, int(mujoco.mjtStage.mjSTAGE_NONE)))

    def set_const(self, ids=None):
        ptr, n, _keep = self._ids(ids)
        self._check(self.lib.mjb_setConst(self.handle, ptr, n))

    def close(self):
        if not self.closed:
            for name in ("state", "warning", "status"):  # views of the memory freed below
                self.__dict__.pop(name, None)
            self.lib.mjb_deleteBatch(self._b)
            self._b = None

    __del__ = close


# ---------------------------------------------------------------- argument checks (ValueError, one line)
def _number(v, integer=False):
    return isinstance(v, numbers.Integral if integer else numbers.Real) and not isinstance(v, bool) and v == v


def _check_common(where, num_envs, seed, device):
    for name, value, low in (("num_envs", num_envs, 1), ("seed", seed, 0)):
        if not (_number(value, integer=True) and value >= low):
            raise ValueError(f"{where}: {name} must be an integer >= {low}, got {value!r}")
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"{where}: {device!r} is not a torch device") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{where}: device {device} requested, but CUDA is not available")


def available_memory():
    """Bytes this process can still allocate: /proc/meminfo's MemAvailable, or less where a cgroup (a container's
    memory limit) leaves less; None where neither can be read (then nothing is refused on memory)."""
    free = []
    try:
        with open("/proc/meminfo") as f:
            free += [int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:")]
    except (OSError, ValueError, IndexError):
        pass
    try:
        with open("/sys/fs/cgroup/memory.max") as f, open("/sys/fs/cgroup/memory.current") as g:
            limit = f.read().strip()
            if limit != "max":
                free.append(int(limit) - int(g.read()))
    except (OSError, ValueError):
        pass
    return min(free) if free else None


def _gb(n):
    return f"{n / 1e9:,.1f} GB" if n >= 1e8 else f"{n / 1e6:,.1f} MB"


MAX_ENVS = 2**31 - 1  # MuJoCo's batch counts its envs in a C int


def check_memory(where, num_envs, per_env, what):
    """ValueError (one line) if num_envs copies of per_env bytes cannot fit in available_memory(), before anything
    is allocated: what a batch that large ended in was MuJoCo's `mjb_makeBatch: std::bad_alloc`, or the OOM killer.
    per_env is a lower bound (what `what` names), so a batch refused here could never have run."""
    need, free = num_envs * per_env, available_memory()
    if free is not None and need > free:
        raise ValueError(f"{where}: {num_envs} envs need at least {_gb(need)} ({per_env / 1e3:,.0f} kB each: {what}), "
                         f"more than the {_gb(free)} of memory available")
    if num_envs > MAX_ENVS:
        raise ValueError(f"{where}: num_envs must be at most {MAX_ENVS} (MuJoCo counts envs in a C int), "
                         f"got {num_envs}")


def _mujoco_env_bytes(model):
    """A lower bound on one batched env's memory: its mjData's buffer (model-sized arrays; the arena for contacts
    and constraints comes on top) and its row of the batch's state."""
    return mujoco.MjData(model).nbuffer + 8 * mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION)


AT_LEAST_1 = (lambda v: v >= 1, ">= 1")  # a limit (MujocoVecEnv.limits)


def _option(where, key, value, default):
    """value as the task stores it, if it is of the default's kind (a bool only a bool, numbers not NaN)."""
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        kind = "true or false"
    elif isinstance(default, int):
        if _number(value, integer=True):
            return int(value)
        kind = "an integer"
    elif isinstance(default, float):
        if _number(value):
            return float(value)
        kind = "a number"
    elif isinstance(default, str):
        if isinstance(value, str):
            return value
        kind = "a string"
    elif isinstance(default, dict):
        if isinstance(value, dict) and set(value) <= set(default) and all(map(_number, value.values())):
            return {**default, **{k: float(v) for k, v in value.items()}}  # the given keys replace the default's
        kind = f"a dict of numbers with keys from {', '.join(default)}"
    else:  # a tuple or 1-D array of numbers
        if isinstance(value, (tuple, list, np.ndarray)) and len(value) == len(default) and all(map(_number, value)):
            return tuple(map(float, value)) if isinstance(default, tuple) else np.array(value, dtype=float)
        kind = f"{len(default)} numbers"
    raise ValueError(f"{where}: {key} must be {kind}, got {value!r}")


def _state_rows(where, name, x, shape):
    """x (tensor or array) as float64 numpy of exactly `shape`: a wrong shape is an error, not reshaped."""
    x = np.asarray(torch.as_tensor(x).cpu(), dtype=np.float64)
    if x.shape != tuple(shape):
        raise ValueError(f"{where}: {name} must have shape {tuple(shape)}, got {x.shape}")
    return x


def _action_rows(where, actions, shape):
    """actions (tensor or array) as float64 numpy of exactly `shape`. Real numbers only: a complex action would
    lose its imaginary part in the cast (numpy only warns), a bool or string array is no torque."""
    a = actions.detach().cpu().numpy() if isinstance(actions, torch.Tensor) else np.asarray(actions)
    if a.dtype.kind not in "iuf":
        raise ValueError(f"{where}: actions must be real numbers (a float or integer array), got dtype {a.dtype}")
    if a.shape != tuple(shape):
        raise ValueError(f"{where}: actions must have shape {tuple(shape)}, got {a.shape}")
    return a.astype(np.float64)


# ---------------------------------------------------------------- batched env base
class MujocoVecEnv:
    """N copies of one MuJoCo model stepped as a Batch, with Gymnasium's MujocoEnv semantics per env.

    The task reads batched arrays named like MjData's: `self.qpos` [N, nq], `self.qvel`, `self.ctrl`
    (state, writable) and the derived fields listed in `fields` (`self.xpos` [N, nbody, 3],
    `self.cfrc_ext` [N, nbody, 6], ...), and computes observation, reward terms and termination on
    them, vectorised over the batch.

    A task subclass sets `xml` (or overrides `load_model`), `frame_skip`, `fields` and defines
    `observation`, `reward_terms`, `terminated` and `reset_state`; it may override `pre_step`
    (quantities needed from before the physics step), `physics_step` (e.g. a PD loop at the physics
    rate: set self.ctrl from self.qpos/self.qvel, then self.batch.step(1), repeated), `_reset_rows`,
    `critic_observation` (privileged critic input) and `export_metadata`. Per-env model parameters
    (domain randomisation) are `self.batch.expand("geom_friction")` and the like. Rows that go
    unstable (MuJoCo's divergence warnings, non-finite values) end as truncated with their last valid
    observation as final_obs and zero reward, start a new episode, and are counted in info["unstable"].

    Every public setting of a task (a class attribute: frame_skip, reset_noise_scale, ...; a task may
    override `default_config` instead) is also a keyword option, checked against the default's type and
    `limits`. A task that needs state sized by its options or model builds it in `setup`. After close()
    every method and state view raises RuntimeError.
    """

    xml: str = ""
    frame_skip: int = 1
    max_episode_steps: int = 1000
    fields: tuple = ()  # derived mjData fields the task reads, beyond the state (qpos, qvel, ctrl)
    post_constraint: bool = False  # mj_rnePostConstraint after each step (cfrc_ext), as Gymnasium does
    num_threads: int = os.cpu_count() or 1
    # option: (test, what the error says it must be), checked after the type
    limits = {"frame_skip": AT_LEAST_1, "max_episode_steps": AT_LEAST_1, "num_threads": AT_LEAST_1}

    @classmethod
    def default_config(cls):
        """Every option and its default: the task's public settings."""
        return {k: getattr(cls, k) for k in dir(cls) if not k.startswith("_") and k not in ("fields", "limits")
                and not callable(getattr(cls, k)) and not isinstance(getattr(cls, k), property)}

    @classmethod
    def check_args(cls, num_envs, seed=0, device="cpu", **options):
        """The options as the task stores them; ValueError (one line) on anything it cannot run with."""
        where, defaults = cls.__name__, cls.default_config()
        _check_common(where, num_envs, seed, device)
        unknown = sorted(set(options) - set(defaults))
        if unknown:
            raise ValueError(f"{where}: unknown option {', '.join(unknown)}; valid: {', '.join(sorted(defaults))}")
        options = {k: _option(where, k, v, defaults[k]) for k, v in options.items()}
        for k, (ok, must) in cls.limits.items():
            if not ok(options.get(k, defaults[k])):
                raise ValueError(f"{where}: {k} must be {must}, got {options[k]}")
        if "xml" in options:
            cls._check_xml(where, options["xml"])
        xml = options.get("xml", cls.xml)
        if xml:  # Batch checks again with the task's own model (its additions, e.g. obstacles, come on top)
            check_memory(where, num_envs, _mujoco_env_bytes(load_mjcf(xml)), "MuJoCo's per-env data")
        return options

    @classmethod
    def _check_xml(cls, where, xml):
        """Another MJCF of the same robot: it must compile and have the task's joints and actuators."""
        if not os.path.isfile(xml):
            raise ValueError(f"{where}: xml {xml!r} is not a file")
        try:
            model = load_mjcf(xml)
        except ValueError as e:
            raise ValueError(f"{where}: xml {xml!r} does not load: {' '.join(str(e).split())}") from None
        names = lambda m: ([m.joint(j).name for j in range(m.njnt) if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE],
                           m.nu)
        (joints, nu), (want, want_nu) = names(model), names(load_mjcf(cls.xml))
        if (len(joints), nu) != (len(want), want_nu):
            raise ValueError(f"{where}: xml {xml!r} is another robot: {len(joints)} joints and {nu} actuators, "
                             f"the task's {len(want)} and {want_nu}")
        if joints != want:
            got, name = next((g, w) for g, w in zip(joints, want) if g != w)
            raise ValueError(f"{where}: xml {xml!r} is another robot: joint {got!r} where the task has {name!r}")

    def __init__(self, num_envs, seed=0, device="cpu", **options):
        for k, v in {**self.default_config(), **self.check_args(num_envs, seed, device, **options)}.items():
            setattr(self, k, v)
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
        self.setup(seed)
        self.obs_dim, self.critic_obs_dim = (o.shape[1] for o in self._observe())

    def load_model(self):
        return load_mjcf(self.xml)

    def setup(self, seed):
        """The task's own state (buffers, generators), once the options and the batch are in place."""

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

    reset_noise_scale = 0.0
    reset_qvel_normal = False  # Ant and HalfCheetah v5 draw the qvel noise from N(0, scale^2)

    def reset_state(self, rng):
        """qpos [nq], qvel [nv] of a new episode, drawn with this env's generator. Default: Gymnasium
        v5's noise of +-reset_noise_scale, uniform on qpos, uniform or normal on qvel."""
        s = self.reset_noise_scale
        qpos = self.init_qpos + rng.uniform(-s, s, self.model.nq)
        noise = s * rng.standard_normal(self.model.nv) if self.reset_qvel_normal else rng.uniform(-s, s, self.model.nv)
        return qpos, self.init_qvel + noise

    def pre_step(self):
        return None

    def export_metadata(self):
        return {}

    _curriculum = ()  # names of the arrays a curriculum keeps (its per-env levels)

    def curriculum_state(self):
        """A curriculum's per-env state, kept in a run's checkpoint so that a resumed run goes on from it."""
        return {k: torch.as_tensor(getattr(self, k)).clone() for k in self._curriculum}

    def load_curriculum_state(self, state):
        """Restore what curriculum_state() kept; other keys (a past version's) and other sizes are ignored."""
        for k in self._curriculum:
            if k in state and tuple(state[k].shape) == getattr(self, k).shape:
                getattr(self, k)[:] = state[k].numpy()

    # ------------------------------------------------------------------ physics
    def physics_step(self, action):
        """Advance every env by one control step; returns the ids of envs MuJoCo raised an error in."""
        self.ctrl[:] = action
        failed = self.batch.step(self.frame_skip)
        if self.post_constraint:
            self.batch.rne_post_constraint()
        return np.flatnonzero(self.batch.status) if failed else np.zeros(0, dtype=np.int64)

    def _reset_rows(self, rows):
        """Start new episodes in envs `rows` (sorted ids); a task may extend it (e.g. resample commands)."""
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

    def _check_open(self):
        if self.batch.closed:
            raise RuntimeError(f"{self.name} is closed")

    def __getattr__(self, name):
        # Only reached for missing attributes: the state views that close() dropped with the memory.
        if name in self.__dict__.get("_dropped", ()):
            raise RuntimeError(f"{self.__dict__['name']} is closed")
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def reset(self):
        self._check_open()
        self._reset_rows(np.arange(self.num_envs))
        return self._t(self._observe()[0])

    def critic_obs(self):
        self._check_open()
        return self._t(self._critic_obs)

    def set_state(self, qpos, qvel):
        """Like Gymnasium's MujocoEnv.set_state for every env (qpos [N, nq], qvel [N, nv], then mj_forward)."""
        self._check_open()
        self.qpos[:] = _state_rows(self.name, "qpos", qpos, self.qpos.shape)
        self.qvel[:] = _state_rows(self.name, "qvel", qvel, self.qvel.shape)
        self.batch.warning[:] = 0
        self.batch.forward()
        bad = np.flatnonzero(self.batch.warning[:, UNSTABLE_WARNINGS].any(1))
        if len(bad):
            raise ValueError(f"{self.name}: MuJoCo rejected the state of envs {bad[:10].tolist()} as diverged")
        return self._t(self._observe()[0])

    def _check_action(self, actions):
        a = _action_rows(self.name, actions, (self.num_envs, self.act_dim))
        if not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
            raise ValueError(f"{self.name}: non-finite actions in rows {bad[:10].tolist()}")
        return a

    def step(self, actions):
        self._check_open()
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
        unstable |= ~(np.isfinite(obs).all(1) & np.isfinite(critic_obs).all(1) & np.isfinite(reward))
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
                "unstable": int(unstable.sum()), "reward_terms": {k: float(np.mean(v)) for k, v in terms.items()},
                "metrics": self.metrics()}
        info["final_obs"] = self._t(obs)
        info["final_critic_obs"] = info["final_obs"] if critic_obs is obs else self._t(critic_obs)
        if len(done):
            self._reset_rows(done)
            obs, critic_obs = self._observe()
        return self._t(obs), self._t(reward), self._t(terminated, torch.bool), self._t(truncated, torch.bool), info

    def metrics(self):
        """Task statistics worth a curve (e.g. a curriculum's level), batch means, logged as env/<name>."""
        return {}

    def close(self):
        if "batch" in vars(self) and not self.batch.closed:
            self._dropped = [k for k, v in vars(self).items() if self.batch.owns(v)]
            for k in self._dropped:
                delattr(self, k)
            self.batch.close()


# ---------------------------------------------------------------- Gymnasium v5 tasks
class Ant(MujocoVecEnv):
    """gymnasium/envs/mujoco/ant_v5.py at default arguments."""

    reset_qvel_normal = True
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


class HalfCheetah(MujocoVecEnv):
    """gymnasium/envs/mujoco/half_cheetah_v5.py at default arguments (never terminates)."""

    reset_qvel_normal = True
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

    @staticmethod
    def check_args(name, num_envs, seed=0, device="cpu", **kwargs):
        """kwargs, if the env's constructor (or gymnasium.make) takes them; bool parameters only as bools."""
        _check_common(name, num_envs, seed, device)
        entry = gym.spec(name).entry_point
        try:
            creator = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
        except Exception as e:  # e.g. Box2D not installed
            raise ValueError(f"{name}: {type(e).__name__}: {' '.join(str(e).split())}") from None
        params, takes_any = {"max_episode_steps": None, "disable_env_checker": None}, True  # gymnasium.make's
        for init in [c.__init__ for c in creator.__mro__] if isinstance(creator, type) else [creator]:
            sig = inspect.signature(init).parameters.values()  # **kwargs go on to the base class's __init__
            params.update({p.name: p.default for p in sig if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
                           and p.name not in params and p.name != "self"})
            takes_any = any(p.kind == p.VAR_KEYWORD for p in sig)
            if not takes_any:
                break
        unknown = sorted(set(kwargs) - set(params))
        if unknown and not takes_any:
            raise ValueError(f"{name}: unknown keyword {', '.join(unknown)}; valid: {', '.join(sorted(params))}")
        for k, v in kwargs.items():
            if isinstance(params.get(k), bool):
                _option(name, k, v, params[k])
        if kwargs.get("render_mode") is not None:  # a window or frames at every step: not for a batch of envs
            raise ValueError(f"{name}: render_mode is not for training; leave it out (go2_deploy.py --viewer shows a policy)")
        try:  # one env made, reset and stepped: what Gymnasium itself refuses, as one line
            with gym.make(name, **kwargs) as probe:
                spaces = (probe.observation_space, probe.action_space)
                if all(isinstance(space, gym.spaces.Box) for space in spaces):
                    probe.reset(seed=seed)
                    probe.step(probe.action_space.sample())
                model = getattr(probe.unwrapped, "model", None)
                per_env = model.nbuffer + mujoco.MjData(model).nbuffer if isinstance(model, mujoco.MjModel) else 0
        except Exception as e:
            raise ValueError(f"{name}: Gymnasium refuses {kwargs or 'it'}: {type(e).__name__}: "
                             f"{' '.join(str(e).split())}") from None
        if not all(isinstance(space, gym.spaces.Box) for space in spaces):
            raise ValueError(f"{name}: only Box observation and action spaces are supported")
        if per_env:  # every env of Gymnasium's vector env holds its own MjModel and MjData
            check_memory(name, num_envs, per_env, "each env's MjModel and MjData")
        return kwargs

    def __init__(self, name, num_envs, seed=0, device="cpu", **kwargs):
        self.check_args(name, num_envs, seed, device, **kwargs)
        self.name, self.num_envs, self.device = name, num_envs, torch.device(device)
        self.envs = gym.vector.SyncVectorEnv([lambda: gym.make(name, **kwargs) for _ in range(num_envs)],
                                             autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        obs_space, act_space = self.envs.single_observation_space, self.envs.single_action_space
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

    def _check_open(self):
        if self.envs.closed:
            raise RuntimeError(f"{self.name} is closed")

    def reset(self):
        self._check_open()
        obs, _ = self.envs.reset(seed=None if self._seeded else self.seed)
        self._seeded = True
        self.ep_return[:] = 0.0
        self.ep_length[:] = 0
        self._obs = self._t(obs.reshape(self.num_envs, -1))
        return self._obs

    def critic_obs(self):
        self._check_open()
        return self._obs

    def set_state(self, qpos, qvel):
        self._check_open()
        model = getattr(self.envs.envs[0].unwrapped, "model", None)
        if not isinstance(model, mujoco.MjModel):
            raise ValueError(f"{self.name}: set_state needs a MuJoCo env")
        qpos = _state_rows(self.name, "qpos", qpos, (self.num_envs, model.nq))
        qvel = _state_rows(self.name, "qvel", qvel, (self.num_envs, model.nv))
        obs = []
        for i, env in enumerate(self.envs.envs):
            env.unwrapped.set_state(qpos[i], qvel[i])
            obs.append(env.unwrapped._get_obs())
        self._obs = self._t(np.stack(obs))
        return self._obs

    def step(self, actions):
        self._check_open()
        a = _action_rows(self.name, actions, (self.num_envs, self.act_dim))
        if not np.isfinite(a).all():
            raise ValueError(f"{self.name}: non-finite actions")
        a = np.clip(a, self._low, self._high).astype(self.envs.single_action_space.dtype)
        if not self._seeded:  # Gymnasium refuses to step before a reset; the built-in tasks start at qpos0
            self.reset()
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

    def curriculum_state(self):
        return {}

    def load_curriculum_state(self, state):
        pass

    def close(self):
        if not self.envs.closed:
            self.envs.close()


# Built-in tasks by name; later sections add theirs (TASKS["Go2..."] = ...).
TASKS = {"Ant": Ant, "Humanoid": Humanoid, "HalfCheetah": HalfCheetah, "Hopper": Hopper, "Walker2d": Walker2d}


def _unknown_env(name):
    return ValueError(f"unknown env {name!r}; valid names: built-in {sorted(TASKS)} "
                      f"or any registered Gymnasium id, e.g. 'InvertedPendulum-v5', 'Pusher-v5'")


def make(name, num_envs, seed=0, device="cpu", **kwargs):
    """Batched env: a built-in task from TASKS, or any registered Gymnasium id through Gymnasium's vector env.

    kwargs go to the task class (its options), or to gymnasium.make for a Gymnasium id. "Ant-v5" (not
    "Ant") is Gymnasium's own implementation, for comparisons. Bad arguments raise ValueError first.
    """
    if isinstance(name, str) and name in TASKS:
        return TASKS[name](num_envs, seed=seed, device=device, **kwargs)
    if isinstance(name, str) and name in gym.registry:
        return GymnasiumVecEnv(name, num_envs, seed=seed, device=device, **kwargs)
    raise _unknown_env(name)


def check_make(name, num_envs, seed=0, device="cpu", **kwargs):
    """The checks make() starts with, without building anything: ValueError (one line) on bad arguments."""
    if isinstance(name, str) and name in TASKS:
        TASKS[name].check_args(num_envs, seed, device, **kwargs)
    elif isinstance(name, str) and name in gym.registry:
        GymnasiumVecEnv.check_args(name, num_envs, seed, device, **kwargs)
    else:
        raise _unknown_env(name)


# ---------------------------------------------------------------- Go2 locomotion
# Unitree Go2 velocity tracking after legged_gym / unitree_rl_gym (Go2RoughCfg): 200 Hz physics, 50 Hz
# policy, PD (kp 20, kd 0.5) at the physics rate, target = default + 0.25 * action, torques clipped to the
# URDF limits, 20 s episodes. The policy sees only what the robot measures (no base linear velocity);
# the critic also gets base velocity, foot contacts, the randomised model parameters and, on stairs and
# clutter, terrain heights.
GO2_ASSETS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "go2")
GO2_JOINTS = [f"{leg}_{part}_joint" for leg in ("FL", "FR", "RL", "RR") for part in ("hip", "thigh", "calf")]
GO2_DEFAULT_Q = np.array([0.1, 0.8, -1.5, -0.1, 0.8, -1.5, 0.1, 1.0, -1.5, -0.1, 1.0, -1.5])
GO2_OBS_SCALES = {"base_ang_vel": [0.25] * 3, "projected_gravity": [1.0] * 3, "command": [2.0, 2.0, 0.25],
                  "joint_pos": [1.0] * 12, "joint_vel": [0.05] * 12, "last_action": [1.0] * 12}
# legged_gym noise_scales (uniform, in raw units; multiplied by the obs scale like legged_gym does).
GO2_OBS_NOISE = {"base_ang_vel": 0.2, "projected_gravity": 0.05, "command": 0.0, "joint_pos": 0.01,
                 "joint_vel": 1.5, "last_action": 0.0}
# A trot: the feet's offsets in the gait cycle (FL, FR, RL, RR), the diagonal pairs half a cycle apart; a foot
# is in stance over the first half of its cycle (walk-these-ways' trot, duty factor 0.5).
GO2_TROT_OFFSETS = np.array([0.0, 0.5, 0.5, 0.0])
# The left-right mirror through the trunk's sagittal plane (y -> -y), per observation term as a signed permutation
# (index, sign): mirrored[i] = sign[i] * x[index[i]]. Vectors flip their y, angular velocities (pseudo-vectors)
# their x and z, the command its vy and yaw rate; the legs swap FL <-> FR and RL <-> RR with the hip (abduction)
# angle negated, which maps offsets from GO2_DEFAULT_Q alike (its hips are +-0.1); the gait clock moves half a
# cycle (the mirrored trot is the other diagonal's, GO2_TROT_OFFSETS + 0.5). The action maps as the joints do.
GO2_MIRROR_LEGS = (np.array([3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8]), np.tile([-1.0, 1.0, 1.0], 4))
GO2_MIRROR = {"base_ang_vel": ([0, 1, 2], [-1.0, 1.0, -1.0]), "projected_gravity": ([0, 1, 2], [1.0, -1.0, 1.0]),
              "command": ([0, 1, 2], [1.0, -1.0, -1.0]), "joint_pos": GO2_MIRROR_LEGS, "joint_vel": GO2_MIRROR_LEGS,
              "last_action": GO2_MIRROR_LEGS, "gait_clock": ([0, 1], [-1.0, -1.0])}


def go2_default_config():
    """Every Go2 option and its default; envs.make("Go2", n, **options) sets any of them (checked against the
    default's type and GO2_LIMITS). Rough terrain is another task (Go2Stairs, Go2Clutter) with its own additions."""
    return dict(
        kp=20.0, kd=0.5, action_scale=0.25, action_clip=100.0,  # legged_gym's PD: target = default + 0.25 action
        noise=True,  # GO2_OBS_NOISE on the policy observation
        randomize=True,  # a draw of GO2_RANDOMIZATION at every episode start, and pushes
        # The chance that a draw is a corner of the GO2_RANDOMIZATION box (every quantity at one end of its range,
        # each end with chance 1/2): uniform draws come near a corner almost never (all 15 within 10 % of an end:
        # 0.2^15 ~ 3e-11), yet a real robot can sit at several edges at once.
        randomize_corner_prob=0.0,
        push_interval_steps=750, push_velocity=1.0,  # legged_gym: the base's xy velocity set at random every 15 s
        # legged_gym convention: each term is scale * term * dt, the sum clipped at 0
        reward_scales=dict(
            tracking_lin_vel=1.0, tracking_ang_vel=0.5, lin_vel_z=-2.0, ang_vel_xy=-0.05, orientation=-5.0,
            torques=-2e-4, dof_acc=-2.5e-7, action_rate=-0.01, feet_air_time=1.0, collision=-1.0,
            dof_pos_limits=-10.0, stand_still=-0.1, gait_contact=0.0, gait_swing_height=0.0,
            base_height=-20.0,  # legged_gym's term (its Go2 scale is 0): without it PPO settles in a 0.14 m crouch
        ),
        tracking_sigma=0.25,  # legged_gym rewards.tracking_sigma: tracking terms are exp(-error^2 / sigma)
        feet_air_time_target=0.5,  # s, feet_air_time pays (air time - this) at each touchdown; playground Go1: 0.1
        # A gait clock (walk-these-ways, unitree_rl_gym's humanoids): a phase running at this many cycles per second
        # from 0 at each episode start, shown to the policy as (sin, cos) of 2 pi phase after its other terms; the
        # gait_* rewards score the feet against its trot. 0: no clock (the 45-dim frame).
        gait_frequency=0.0,
        foot_height_target=0.1,  # m, gait_swing_height's apex
        # The share of each swing that gait_swing_height's reference holds at the apex (0: walk-these-ways' triangle,
        # which lets a swing cross a riser on its way down).
        gait_swing_hold=0.0,
        command_range=np.array([1.0, 0.6, 1.0]),  # |vx|, |vy| m/s, |yaw rate| rad/s
        command_resample_steps=250,  # every 5 s
        zero_command_prob=0.1,  # whole command zero: learn to stand
        # legged_gym commands.heading_command: draw a heading in [-pi, pi] instead of a yaw rate; the yaw-rate
        # command then steers to it (0.5 x heading error, clipped to the range), so episodes walk straight lines,
        # which a terrain curriculum that counts distance needs. The policy sees a yaw-rate command either way.
        heading_command=False,
        forward_commands=False,  # vx drawn from [0, command_range[0]] (forward only, as the parkour recipes)
        spawn_height=0.36,  # legged_gym's 0.42 lands more robots kneeling at kp 20
        max_roll=0.8, max_pitch=1.0,  # rad: beyond either the episode ends, as on base contact
        # Policy observation frames: the current one, then the history - 1 before it (what the policy saw, noise
        # included; at an episode start the current frame repeated). With joint damping 0-3 a single frame cannot
        # tell a stiff joint from a free one; a few frames of action and response can (RMA, HIMLoco).
        history=1,
        # the critic's terrain heights on stairs and clutter: a yaw-aligned grid around the base, m
        height_points_x=np.linspace(-0.4, 0.8, 7), height_points_y=np.linspace(-0.3, 0.3, 5),
    )


FINITE_POSITIVE = (lambda v: 0 < v < np.inf, "a finite number > 0")
FINITE_NON_NEGATIVE = (lambda v: 0 <= v < np.inf, "a finite number >= 0")
PROBABILITY = (lambda v: 0 <= v <= 1, "in [0, 1]")
GO2_LIMITS = {  # option: (test, what the error says it must be), beyond the default's type
    # the PD law and the action's map: a gain of 0 or less, or a non-positive scale or clip, is no controller
    "kp": FINITE_POSITIVE, "kd": FINITE_NON_NEGATIVE, "action_scale": FINITE_POSITIVE,
    "action_clip": (lambda v: v > 0, "a number > 0"),
    "push_velocity": FINITE_NON_NEGATIVE, "spawn_height": FINITE_POSITIVE,
    "max_roll": (lambda v: v > 0, "a number > 0"), "max_pitch": (lambda v: v > 0, "a number > 0"),
    "command_range": (lambda v: bool(np.all((0 <= v) & (v < np.inf))),
                      "3 finite numbers >= 0 (|vx|, |vy|, |yaw rate|)"),
    "zero_command_prob": PROBABILITY,
    "command_resample_steps": AT_LEAST_1, "push_interval_steps": AT_LEAST_1, "history": AT_LEAST_1,
    "tracking_sigma": FINITE_POSITIVE, "foot_height_target": FINITE_POSITIVE, "feet_air_time_target": FINITE_POSITIVE,
    "gait_frequency": (lambda v: 0 <= v < np.inf, "a finite number >= 0 (0: no clock)"),
    "gait_swing_hold": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "randomize_corner_prob": PROBABILITY,
}


# Domain randomisation: what differs between published Go2 models and the real robot, drawn uniformly per env
# at every episode start (randomize=True; IMU and encoder noise is GO2_OBS_NOISE, switched by noise=True).
# Source keys as in shared/go2_facts.md: MEN Menagerie go2.xml, RLG unitree_rl_gym training, RLG-62 its PR #62
# MuJoCo go2.xml, UROS unitree_ros, PG mujoco_playground Go1 randomize.py. MuJoCo's batch keeps per-env copies
# of model *and* option fields (mjb_expand "opt.cone"), so even the contact solver settings vary per env.
GO2_RANDOMIZATION = {  # name: (low, high)
    "joint_damping": (0.0, 3.0),  # N*m*s/rad, leg joints: RLG-62 0.001, UROS 0.01, MEN 2; ~2-3 on the real joints
    "joint_friction": (0.0, 0.4),  # N*m frictionloss: RLG 0, RLG-62 0.1, MEN and UROS 0.2, PG Go1 0.3 (hip, thigh)
    "armature": (0.005, 0.02),  # kg*m^2: PG Go1 0.005, MEN and RLG-62 0.01 (below 0.005 the 200 Hz PD is unstable)
    "kp_factor": (0.8, 1.2),  # x kp 20 (RLG): +-20 %
    "kd_factor": (0.8, 1.2),  # x kd 0.5 (RLG): +-20 %
    "motor_strength": (0.9, 1.1),  # x torque: legged_gym-style motor strength
    "friction": (0.4, 1.25),  # foot/ground sliding friction: PG Go1 floor 0.4-1.0, RLG 0.5-1.25
    "added_mass": (-1.0, 1.0),  # kg on the base: RLG (off there) and PG Go1 torso +-1
    "com_x": (-0.05, 0.05), "com_y": (-0.05, 0.05), "com_z": (-0.05, 0.05),  # m, base COM offset: PG Go1 +-0.05
    "latency": (0.0, 1.0),  # control periods before a new joint target acts (in physics substeps)
    "log10_impratio": (0.0, 2.0),  # impratio 1 (MuJoCo default, RLG-62) .. 100 (MEN); ours 10
    "elliptic_cone": (0.0, 1.0),  # > 0.5: elliptic (MEN), else pyramidal (MuJoCo default, RLG-62, MEN-MJX)
    "contact_softness": (0.0, 1.0),  # contact solimp, GO2_SOLIMP's 0 (MuJoCo default: ours, RLG-62) .. 1 (MEN feet)
}
# solimp (dmin, dmax, width) at contact_softness 0 and 1: MuJoCo's default, and Menagerie go2.xml's foot class
# (priority 1 there, so its foot contacts take the foot's solimp). It is written into every geom, so every
# contact, whatever the pair, has the drawn value. Standing, MEN's feet sink 9 mm into the floor (ours: none).
GO2_SOLIMP = np.array([[0.9, 0.95, 0.001], [0.015, 1.0, 0.022]])


def domain_randomize(rng, n, corner_prob=0.0):
    """n draws of GO2_RANDOMIZATION, {name: [n]}: uniform over each range, except that with chance corner_prob a
    draw is a corner of the table's box (every quantity at one end of its range, each end with chance 1/2)."""
    draw = {k: rng.uniform(low, high, n) for k, (low, high) in GO2_RANDOMIZATION.items()}
    if corner_prob > 0:
        corner = rng.random(n) < corner_prob
        for k, (low, high) in GO2_RANDOMIZATION.items():
            draw[k][corner] = np.where(rng.random(corner.sum()) < 0.5, low, high)
    return draw


def quat_rotate_inverse(q, v):
    """Rotate world vectors v [N, 3] into the frames of unit quaternions q [N, 4] (w, x, y, z)."""
    w, u = q[:, :1], q[:, 1:]
    return v * (2 * w**2 - 1) - 2 * w * np.cross(u, v) + 2 * u * np.sum(u * v, 1, keepdims=True)


def yaw_of(q):
    """Heading [N] of unit quaternions q [N, 4] (w, x, y, z)."""
    return np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))


# Reward terms (legged_gym names and definitions; orientation and stand_still from mujoco_playground Go1).
def reward_tracking_lin_vel(cmd, lin_vel, sigma=0.25):
    return np.exp(-np.sum((cmd[:, :2] - lin_vel[:, :2]) ** 2, 1) / sigma)


def reward_tracking_ang_vel(cmd, ang_vel, sigma=0.25):
    return np.exp(-((cmd[:, 2] - ang_vel[:, 2]) ** 2) / sigma)


def reward_lin_vel_z(lin_vel):
    return lin_vel[:, 2] ** 2


def reward_ang_vel_xy(ang_vel):
    return np.sum(ang_vel[:, :2] ** 2, 1)


def reward_orientation(gravity):
    return np.sum(gravity[:, :2] ** 2, 1)


def reward_torques(tau):
    return np.sum(tau**2, 1)


def reward_dof_acc(qd, qd_prev, dt):
    return np.sum(((qd_prev - qd) / dt) ** 2, 1)


def reward_action_rate(action, action_prev):
    return np.sum((action - action_prev) ** 2, 1)


def reward_feet_air_time(air_time, first_contact, cmd, target=0.5):
    moving = np.linalg.norm(cmd[:, :2], axis=1) > 0.1
    return np.sum((air_time - target) * first_contact, 1) * moving


def gait_feet_phase(phase):
    """[N, 4]: each foot's own trot phase in [0, 1) (stance in the first half), at gait phase [N] in [0, 1)."""
    return (phase[:, None] + GO2_TROT_OFFSETS) % 1


def gait_stance(phase):
    """[N, 4]: whether each foot's trot phase is in its stance half, at gait phase [N] in [0, 1)."""
    return gait_feet_phase(phase) < 0.5


def gait_swing_height(phase, apex, hold=0.0):
    """[N, 4]: each foot's swing-height reference, 0 in stance: walk-these-ways' triangle (0 at lift-off and
    touchdown, apex at mid-swing), or with hold > 0 a trapezoid that holds the apex over that share of the swing
    around its middle (the foot carried high while it travels forward, as over a riser)."""
    s = np.clip(gait_feet_phase(phase) * 2 - 1, 0, 1)  # swing progress 0..1 (0 in stance)
    return apex * np.minimum(1, (1 - np.abs(2 * s - 1)) / (1 - hold)) * (s > 0)


def reward_gait_contact(contact, phase, cmd):
    # unitree_rl_gym's humanoid "contact" term: the share of feet whose contact matches the clock's stance, while
    # a command is given (standing is stand_still's).
    return np.mean(contact == gait_stance(phase), 1) * (np.linalg.norm(cmd, axis=1) >= 0.01)


def reward_gait_swing_height(foot_height, phase, cmd, apex, hold=0.0):
    # walk-these-ways feet_clearance_cmd_linear: (reference - foot height)^2 over the feet the clock has in swing.
    cost = np.sum((foot_height - gait_swing_height(phase, apex, hold)) ** 2 * ~gait_stance(phase), 1)
    return cost * (np.linalg.norm(cmd, axis=1) >= 0.01)


def reward_collision(leg_contacts):
    return np.sum(leg_contacts, 1)


def reward_dof_pos_limits(q, soft_low, soft_high):
    return np.sum(np.clip(soft_low - q, 0, None) + np.clip(q - soft_high, 0, None), 1)


def reward_stand_still(q, default_q, cmd):
    return np.sum(np.abs(q - default_q), 1) * (np.linalg.norm(cmd, axis=1) < 0.01)


def reward_base_height(height, target=0.28):
    return (height - target) ** 2


class Go2(MujocoVecEnv):
    """Go2 velocity tracking on flat ground; options: go2_default_config(). envs.make("Go2", n, noise=False,
    randomize=False) gives deterministic tests and deploy parity. Critic observation: the noise-free policy
    observation, then base linear velocity (body frame, x2), foot contacts (4) and the GO2_RANDOMIZATION
    parameters of the episode (the model's own values with randomize=False)."""

    xml = os.path.join(GO2_ASSETS, "scene.xml")
    frame_skip = 4  # 4 x 0.005 s physics steps per 0.02 s policy step
    fields = ("sensordata",)
    limits = {**MujocoVecEnv.limits, **GO2_LIMITS}

    @classmethod
    def default_config(cls):
        return {**super().default_config(), **go2_default_config()}

    def setup(self, seed):
        n, m = self.num_envs, self.model
        self.rng = np.random.default_rng(seed)  # legged_gym's batched draws: one generator for every env
        self.obs_scales = dict(GO2_OBS_SCALES, **({"gait_clock": [1.0, 1.0]} if self.gait_frequency else {}))
        self.frame_dim = sum(len(s) for s in self.obs_scales.values())
        self.obs_noise = np.concatenate([GO2_OBS_NOISE.get(k, 0.0) * np.array(s) for k, s in self.obs_scales.items()])
        self.past = np.zeros((n, self.history - 1, self.frame_dim))  # the frames before the current one, newest first
        self.fresh = np.ones(n, dtype=bool)  # episode just started: no frames before the current one
        self.gait_tick = np.zeros(n, dtype=np.int64)  # control steps since the episode start
        self.commands, self.origin = np.zeros((n, 3)), np.zeros((n, 3))
        self.heading, self.steering = np.zeros(n), np.zeros(n, dtype=bool)
        self.last_action, self.tau = np.zeros((n, 12)), np.zeros((n, 12))
        self.air_time, self.last_contact = np.zeros((n, 4)), np.zeros((n, 4), dtype=bool)
        self.first_contact, self.air_time_at_touchdown = np.zeros((n, 4), dtype=bool), np.zeros((n, 4))
        self.torque_limits = m.actuator_ctrlrange[:, 1].copy()
        self._low, self._high = np.full(12, -self.action_clip), np.full(12, self.action_clip)
        self.action_low, self.action_high = self._t(self._low), self._t(self._high)
        lo, hi = m.jnt_range[1:, 0], m.jnt_range[1:, 1]
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        self.soft_low, self.soft_high = mid - 0.9 * half, mid + 0.9 * half
        self.target = np.tile(GO2_DEFAULT_Q, (n, 1))  # the joint target in force (latency delays a new one)
        self.base_id = m.body("base").id
        self.foot_radius = m.geom_size[m.geom("FL_foot").id, 0]
        own = {"joint_damping": m.dof_damping[6], "joint_friction": m.dof_frictionloss[6],
               "armature": m.dof_armature[6], "friction": m.geom_friction[:, 0].max(),
               "kp_factor": 1.0, "kd_factor": 1.0, "motor_strength": 1.0, "log10_impratio": np.log10(m.opt.impratio),
               "elliptic_cone": float(m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC)}
        # this episode's draw per env: the model's own values until randomize draws new ones
        self.params = {k: np.full(n, float(own.get(k, 0.0))) for k in GO2_RANDOMIZATION}
        if self.randomize:  # per-env copies of the model and option fields a draw is written into
            for k in ("dof_damping", "dof_frictionloss", "dof_armature", "geom_friction", "geom_solimp", "body_mass",
                      "body_ipos", "opt.impratio", "opt.cone"):
                setattr(self, k.replace(".", "_"), self.batch.expand(k))  # views: close() drops them

    # ------------------------------------------------------------------ state
    def sensor(self, name):
        adr, dim = self.model.sensor(name).adr[0], self.model.sensor(name).dim[0]
        return self.sensordata[:, adr:adr + dim]

    def contacts(self, names):
        return np.concatenate([self.sensor(f"{n}_contact") for n in names], 1) > 0

    base_quat = property(lambda self: self.qpos[:, 3:7])
    base_lin_vel = property(lambda self: quat_rotate_inverse(self.base_quat, self.qvel[:, 0:3]))  # body frame
    base_ang_vel = property(lambda self: self.sensor("imu_gyro"))  # body frame
    projected_gravity = property(lambda self: quat_rotate_inverse(self.sensor("imu_quat"),
                                                                  np.tile([0.0, 0.0, -1.0], (self.num_envs, 1))))
    # [N] in [0, 1): the gait clock's phase, as go2_deploy's controller counts it
    gait_phase = property(lambda self: (self.gait_tick * self.dt * self.gait_frequency) % 1)
    joint_pos = property(lambda self: self.qpos[:, 7:])
    joint_vel = property(lambda self: self.qvel[:, 6:])
    foot_contacts = property(lambda self: self.contacts(["FL_foot", "FR_foot", "RL_foot", "RR_foot"]))
    # [N, 4, 3]: world positions of the foot spheres' centres
    foot_pos = property(lambda self: np.stack([self.sensor(f"{f}_foot_pos") for f in ("FL", "FR", "RL", "RR")], 1))

    @property
    def foot_height(self):  # [N, 4]: the lowest point of each foot sphere above the terrain under it
        pos = self.foot_pos
        return pos[..., 2] - self.foot_radius - self.terrain_height(pos[..., :2])

    def terrain_height(self, xy):
        """Terrain height under world points xy [N, ..., 2], the first axis the envs."""
        return np.zeros(xy.shape[:-1])

    def height_samples(self):
        """A yaw-aligned grid of terrain heights around each robot, as base height above them (the
        privileged terrain input of Go2Stairs and Go2Clutter)."""
        px, py = np.meshgrid(self.height_points_x, self.height_points_y, indexing="ij")
        yaw = yaw_of(self.base_quat)
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        px, py = px.ravel()[None], py.ravel()[None]
        xy = self.qpos[:, None, :2] + np.stack([c * px - s * py, s * px + c * py], -1)
        return np.clip(self.qpos[:, 2:3] - 0.3 - self.terrain_height(xy), -1, 1)

    # ------------------------------------------------------------------ observations
    def obs_terms(self):
        terms = {"base_ang_vel": self.base_ang_vel, "projected_gravity": self.projected_gravity,
                 "command": self.commands, "joint_pos": self.joint_pos - GO2_DEFAULT_Q,
                 "joint_vel": self.joint_vel, "last_action": self.last_action}
        if self.gait_frequency:
            angle = 2 * np.pi * self.gait_phase
            terms["gait_clock"] = np.stack([np.sin(angle), np.cos(angle)], 1)
        return terms

    def clean_observation(self):
        return np.concatenate([v * np.array(self.obs_scales[k]) for k, v in self.obs_terms().items()], 1)

    def observation(self):
        obs = self.clean_observation()
        if self.noise:
            obs = obs + self.rng.uniform(-1, 1, obs.shape) * self.obs_noise
        if self.history == 1:
            return obs
        self.past[self.fresh] = obs[self.fresh, None]
        self.fresh[:] = False
        return np.concatenate([obs, self.past.reshape(len(obs), -1)], 1)

    def set_state(self, qpos, qvel):
        self.fresh[:] = True  # a new state: the frames before it are not its history
        return super().set_state(qpos, qvel)

    def privileged(self):
        return [self.base_lin_vel * 2.0, self.foot_contacts.astype(float), np.stack(list(self.params.values()), 1)]

    def critic_observation(self):
        return np.concatenate([self.clean_observation()] + self.privileged(), 1)

    def mirror_maps(self):
        """(obs index, obs sign, action index, action sign): GO2_MIRROR over the policy observation's frames."""
        index, sign, start = [], [], 0
        for k, scale in self.obs_scales.items():
            index.append(start + np.asarray(GO2_MIRROR[k][0]))
            sign.append(GO2_MIRROR[k][1])
            start += len(scale)
        index, sign = np.concatenate(index), np.concatenate(sign)
        frames = np.arange(self.history)[:, None] * self.frame_dim  # the newest frame first, as observation() stacks
        return (index + frames).ravel(), np.tile(sign, self.history), *GO2_MIRROR_LEGS

    # ------------------------------------------------------------------ physics
    def pre_step(self):
        if self.history > 1:  # the frame the policy acts on becomes the newest past one
            self.past = np.concatenate([self._obs[:, None, :self.frame_dim], self.past[:, :-1]], 1)
        return {"qd": self.joint_vel.copy(), "action": self.last_action.copy()}

    def physics_step(self, action):
        # legged_gym's PD at the physics rate; self.tau keeps the last substep's torques, as legged_gym does.
        # With latency, the previous target stays in force for the first round(latency * frame_skip) substeps.
        self.last_action = action
        p = {k: v[:, None] for k, v in self.params.items()}
        new_target = GO2_DEFAULT_Q + self.action_scale * action
        kp, kd = self.kp * p["kp_factor"], self.kd * p["kd_factor"]
        delay = np.round(p["latency"] * self.frame_skip)
        failed = np.zeros(self.num_envs, dtype=bool)
        for sub in range(self.frame_skip):
            target = np.where(sub < delay, self.target, new_target)
            tau = p["motor_strength"] * (kp * (target - self.joint_pos) - kd * self.joint_vel)
            self.tau = np.clip(tau, -self.torque_limits, self.torque_limits)
            self.ctrl[:] = self.tau
            if self.batch.step(1):
                failed |= self.batch.status != 0
        self.target = new_target
        self._post_physics()
        return np.flatnonzero(failed)

    def _post_physics(self):
        # legged_gym feet air time: a touchdown is contact now or on the previous step.
        contact = self.foot_contacts
        filt = contact | self.last_contact
        self.last_contact = contact
        self.first_contact = (self.air_time > 0) & filt
        self.gait_tick += 1
        self.air_time += self.dt
        self.air_time_at_touchdown = self.air_time.copy()
        self.air_time *= ~filt
        t = self.ep_length + 1
        resample = np.flatnonzero(t % self.command_resample_steps == 0)
        if len(resample):
            self._resample_commands(resample)
        if self.heading_command:
            self._steer(self.steering)
        if self.randomize:
            push = np.flatnonzero(t % self.push_interval_steps == 0)
            self.qvel[push, 0:2] = self.rng.uniform(-1, 1, (len(push), 2)) * self.push_velocity

    # ------------------------------------------------------------------ commands
    def _resample_commands(self, rows):
        n = len(rows)
        cmd = self.rng.uniform(-1, 1, (n, 3)) * self.command_range
        if self.forward_commands:
            cmd[:, 0] = np.abs(cmd[:, 0])
        cmd[np.linalg.norm(cmd[:, :2], axis=1) < 0.2, :2] = 0.0  # legged_gym: tiny xy commands are zero
        cmd[self.rng.random(n) < self.zero_command_prob] = 0.0
        self.commands[rows] = cmd
        if self.heading_command:  # a zero command stays zero: stand
            self.heading[rows] = self.rng.uniform(-np.pi, np.pi, n)
            self.steering[rows] = cmd.any(1)
            self._steer(rows[self.steering[rows]])

    def _steer(self, rows):
        error = (self.heading[rows] - yaw_of(self.base_quat[rows]) + np.pi) % (2 * np.pi) - np.pi
        self.commands[rows, 2] = np.clip(0.5 * error, -self.command_range[2], self.command_range[2])

    # ------------------------------------------------------------------ task
    def reward_terms(self, before, action):
        cmd, v, w, q = self.commands, self.base_lin_vel, self.base_ang_vel, self.joint_pos
        raw = {
            "tracking_lin_vel": reward_tracking_lin_vel(cmd, v, self.tracking_sigma),
            "tracking_ang_vel": reward_tracking_ang_vel(cmd, w, self.tracking_sigma),
            "lin_vel_z": reward_lin_vel_z(v),
            "ang_vel_xy": reward_ang_vel_xy(w),
            "orientation": reward_orientation(self.projected_gravity),
            "torques": reward_torques(self.tau),
            "dof_acc": reward_dof_acc(self.joint_vel, before["qd"], self.dt),
            "action_rate": reward_action_rate(action, before["action"]),
            "feet_air_time": reward_feet_air_time(self.air_time_at_touchdown, self.first_contact, cmd,
                                                  self.feet_air_time_target),
            "collision": reward_collision(self.contacts([f"{l}_{p}" for p in ("thigh", "calf")
                                                         for l in ("FL", "FR", "RL", "RR")])),
            "dof_pos_limits": reward_dof_pos_limits(q, self.soft_low, self.soft_high),
            "stand_still": reward_stand_still(q, GO2_DEFAULT_Q, cmd),
            "gait_contact": reward_gait_contact(self.foot_contacts, self.gait_phase, cmd),
            # the foot heights cost terrain lookups (on clutter): only when scored
            "gait_swing_height": 0.0 if not self.reward_scales["gait_swing_height"] else reward_gait_swing_height(
                self.foot_height, self.gait_phase, cmd, self.foot_height_target, self.gait_swing_hold),
            "base_height": reward_base_height(self.qpos[:, 2] - self.terrain_height(self.qpos[:, :2])),
        }
        terms = {k: self.reward_scales[k] * raw[k] * self.dt for k in self.reward_scales}
        # legged_gym only_positive_rewards, as a term so the base sum stays a plain sum.
        terms["clip_to_positive"] = np.clip(-sum(terms.values()), 0, None)
        return terms

    def terminated(self):
        g = self.projected_gravity
        pitch, roll = np.arcsin(np.clip(g[:, 0], -1, 1)), np.arctan2(-g[:, 1], -g[:, 2])
        base_contact = self.contacts(["base"])[:, 0]
        return base_contact | (np.abs(roll) > self.max_roll) | (np.abs(pitch) > self.max_pitch)

    # ------------------------------------------------------------------ episodes
    def spawn_origin(self, rows):
        return np.zeros((len(rows), 3))

    def _write_model(self, rows):
        """This episode's params of envs `rows` into their copies of the model."""
        p, m, b = {k: v[rows] for k, v in self.params.items()}, self.model, self.base_id
        self.dof_damping[rows, 6:] = p["joint_damping"][:, None]  # leg joints (dofs 0-5: the free base)
        self.dof_frictionloss[rows, 6:] = p["joint_friction"][:, None]
        self.dof_armature[rows, 6:] = p["armature"][:, None]
        self.geom_friction[rows, :, 0] = p["friction"][:, None]  # every geom: a contact takes the larger
        s = p["contact_softness"][:, None]
        self.geom_solimp[rows, :, :3] = ((1 - s) * GO2_SOLIMP[0] + s * GO2_SOLIMP[1])[:, None]
        self.body_mass[rows, b] = m.body_mass[b] + p["added_mass"]
        self.body_ipos[rows, b] = m.body_ipos[b] + np.stack([p["com_x"], p["com_y"], p["com_z"]], 1)
        self.opt_impratio[rows] = 10.0 ** p["log10_impratio"]
        self.opt_cone[rows] = np.where(p["elliptic_cone"] > 0.5, mujoco.mjtCone.mjCONE_ELLIPTIC,
                                       mujoco.mjtCone.mjCONE_PYRAMIDAL)
        self.batch.set_const(rows)  # inertia-derived constants follow the new mass, COM and armature

    def _reset_rows(self, rows):
        # legged_gym reset_idx: batched draws from one generator, written into the batch's state rows.
        n = len(rows)
        if self.randomize:
            for k, v in domain_randomize(self.rng, n, self.randomize_corner_prob).items():
                self.params[k][rows] = v
            self._write_model(rows)
        self.origin[rows] = self.spawn_origin(rows)
        yaw = self.rng.uniform(-np.pi, np.pi, n)
        self.batch.reset(rows)
        self.qpos[rows, :3] = self.origin[rows] + [0.0, 0.0, self.spawn_height]
        self.qpos[rows, 3:7] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1)
        self.qpos[rows, 7:] = GO2_DEFAULT_Q * self.rng.uniform(0.5, 1.5, (n, 12))
        self.qvel[rows, :6] = self.rng.uniform(-0.5, 0.5, (n, 6))
        self.batch.forward(rows)
        self._resample_commands(rows)
        self.last_action[rows], self.target[rows] = 0.0, GO2_DEFAULT_Q
        self.air_time[rows], self.last_contact[rows], self.gait_tick[rows] = 0.0, False, 0
        self.fresh[rows] = True
        self.ep_return[rows] = 0.0
        self.ep_length[rows] = 0

    def export_metadata(self):
        return {"robot": "go2", "joint_names": GO2_JOINTS, "default_joint_pos": GO2_DEFAULT_Q.tolist(),
                "kp": self.kp, "kd": self.kd, "torque_limits": self.torque_limits.tolist(),
                "action_scale": self.action_scale, "action_clip": self.action_clip,
                "clamp_targets_to_joint_range": False,  # the PD acts on the unclamped target, as in legged_gym
                "control_dt": self.dt, "sim_dt": float(self.model.opt.timestep),
                "obs_terms": [{"name": k, "dim": len(s), "scale": list(s)} for k, s in self.obs_scales.items()],
                "obs_history": self.history, **({"gait_frequency": self.gait_frequency} if self.gait_frequency else {})}


STAIRS_LEVELS, STAIRS_TILE, STAIRS_PLATFORM, STAIRS_TREAD, STAIRS_STEPS, STAIRS_WIDTH = 10, 6.0, 1.0, 0.3, 6, 16.0
STAIRS_RISE = np.linspace(0.02, 0.15, STAIRS_LEVELS)


def go2_stairs_xml():
    """Scene text of assets/go2/scene_stairs.xml: a row of pit stairs (legged_gym's "stairs up"), one
    tile per curriculum level along x. Tile l is centred at (l * 6 m, 0): a 2 m square platform at floor
    height, then 6 steps of 0.3 m tread and rise STAIRS_RISE[l] in every direction, the last one a wide
    rim (to the tile edge in x, 8 m out in y)."""
    boxes = []
    for l, rise in enumerate(STAIRS_RISE):
        cx = l * STAIRS_TILE
        for k in range(1, STAIRS_STEPS + 1):
            r_in = STAIRS_PLATFORM + (k - 1) * STAIRS_TREAD
            last = k == STAIRS_STEPS
            r_x = STAIRS_TILE / 2 if last else r_in + STAIRS_TREAD
            r_y = STAIRS_WIDTH / 2 if last else r_in + STAIRS_TREAD
            h = k * rise / 2
            for s in (-1, 1):
                boxes.append((cx + s * (r_in + r_x) / 2, 0.0, h, (r_x - r_in) / 2, r_in, h))
                boxes.append((cx, s * (r_in + r_y) / 2, h, r_x, (r_y - r_in) / 2, h))
    geoms = "\n".join(
        f'    <geom name="stair_{i}" type="box" pos="{x:.4f} {y:.4f} {z:.4f}" size="{a:.4f} {b:.4f} {c:.4f}" '
        f'material="stairs"/>' for i, (x, y, z, a, b, c) in enumerate(boxes))
    return f"""<mujoco model="go2 stairs scene">
  <!-- Generated by envs.go2_stairs_xml() (the Go2Stairs task); edit that function, not this file.
       {STAIRS_LEVELS} pit-stair tiles along x, tile l centred at (l * {STAIRS_TILE:g} m, 0),
       rise {STAIRS_RISE[0]:.2f} m (l = 0) to {STAIRS_RISE[-1]:.2f} m (l = {STAIRS_LEVELS - 1}),
       tread {STAIRS_TREAD:g} m. -->
  <include file="go2.xml"/>

  <option timestep="0.005" impratio="10"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="-130" elevation="-20" offwidth="1280" offheight="720"/>
  </visual>

  <asset>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4"
             rgb2="0.1 0.2 0.3" markrgb="0.8 0.8 0.8" width="100" height="100"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="5 5" reflectance="0.2"/>
    <material name="stairs" rgba="0.55 0.5 0.45 1"/>
  </asset>

  <default>
    <geom contype="1" conaffinity="1" condim="3" friction="1.0"/>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" size="0 0 0.05" type="plane" material="groundplane"/>
{geoms}
  </worldbody>
</mujoco>
"""


class Go2Stairs(Go2):
    """Go2 on pit stairs with legged_gym's terrain curriculum: an env starts its episodes on the platform
    of its level's tile; it moves up a level after leaving the pit (walking past the first step ring's
    outer edge, 2.5 m) and down after covering less than half its commanded distance. The critic also
    sees a 7 x 5 grid of terrain heights around the robot (x -0.4..0.8 m, y -0.3..0.3 m, yaw-aligned)."""

    xml = os.path.join(GO2_ASSETS, "scene_stairs.xml")
    limits = {**Go2.limits, "height_map_res": FINITE_POSITIVE}
    _curriculum = ("level",)

    @classmethod
    def default_config(cls):
        return {**super().default_config(),
                "heading_command": True,  # as legged_gym on rough terrain: a yaw-rate command walks circles in the pit
                "init_min_level": 0, "init_max_level": 3,  # each env's first level: uniform in min .. max
                # legged_gym terrain.curriculum; False keeps every env on its first level, so the hard rises stay
                # in the batch instead of the robots that fail them moving down to the easy ones
                "curriculum": True,
                "height_map_res": 0.02}  # m, the rasterised terrain's cell

    @classmethod
    def check_args(cls, num_envs, seed=0, device="cpu", **options):
        options = super().check_args(num_envs, seed, device, **options)
        low, high = ({**cls.default_config(), **options}[k] for k in ("init_min_level", "init_max_level"))
        if not 0 <= high < STAIRS_LEVELS:
            raise ValueError(f"Go2Stairs: init_max_level must be in [0, {STAIRS_LEVELS - 1}], got {high}")
        if not 0 <= low <= high:
            raise ValueError(f"Go2Stairs: init_min_level must be in [0, init_max_level], got {low}")
        return options

    def load_model(self):
        model = super().load_model()
        self._build_height_map(model)
        return model

    def setup(self, seed):
        super().setup(seed)
        self.level = np.random.default_rng(seed + 1).integers(self.init_min_level, self.init_max_level + 1,
                                                              self.num_envs)

    def _build_height_map(self, m):
        # Rasterise the static boxes once; heights under the robot are then array lookups.
        res = self.height_map_res
        boxes = [g for g in range(m.ngeom) if m.geom_bodyid[g] == 0 and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
        lo = np.min([m.geom_pos[g, :2] - m.geom_size[g, :2] for g in boxes], 0) - 1.0
        hi = np.max([m.geom_pos[g, :2] + m.geom_size[g, :2] for g in boxes], 0) + 1.0
        self.hmap_origin = lo
        self.hmap = np.zeros(np.ceil((hi - lo) / res).astype(int) + 1)
        for g in boxes:
            (x0, y0), (x1, y1) = ((m.geom_pos[g, :2] + s * m.geom_size[g, :2] - lo) / res for s in (-1, 1))
            top = m.geom_pos[g, 2] + m.geom_size[g, 2]
            sl = np.s_[int(round(x0)):int(round(x1)), int(round(y0)):int(round(y1))]
            self.hmap[sl] = np.maximum(self.hmap[sl], top)

    def terrain_height(self, xy):
        """Terrain height under world points xy [..., 2] (0 outside the terrain)."""
        idx = np.floor((xy - self.hmap_origin) / self.height_map_res).astype(int)
        inside = np.all((idx >= 0) & (idx < self.hmap.shape), -1)
        idx = np.where(inside[..., None], idx, 0)
        return np.where(inside, self.hmap[idx[..., 0], idx[..., 1]], 0.0)

    def privileged(self):
        return super().privileged() + [self.height_samples()]

    def metrics(self):
        return {"terrain_level": float(self.level.mean()), "stairs_rise": float(STAIRS_RISE[self.level].mean())}

    def _reset_rows(self, rows):
        ended = rows[self.ep_length[rows] > 0] if self.curriculum else rows[:0]
        dist = np.linalg.norm(self.qpos[ended, :2] - self.origin[ended, :2], axis=1)
        cmd_dist = np.linalg.norm(self.commands[ended, :2], axis=1) * self.max_episode_steps * self.dt
        up = dist > STAIRS_PLATFORM + STAIRS_TREAD * (STAIRS_STEPS - 1)
        down = ~up & (dist < 0.5 * cmd_dist)
        level = self.level[ended] + up - down
        top = level >= STAIRS_LEVELS  # solved the hardest tile: continue on a random one
        level[top] = self.rng.integers(0, STAIRS_LEVELS, top.sum())
        self.level[ended] = np.clip(level, 0, STAIRS_LEVELS - 1)
        super()._reset_rows(rows)

    def spawn_origin(self, rows):
        origin = np.zeros((len(rows), 3))
        origin[:, 0] = self.level[rows] * STAIRS_TILE
        return origin


# Cluttered floor, the paper's first scenario ("wooden sticks, balls"): (kind, count, radius m, half-length m).
# Sticks lie flat, balls sit on the floor; both at most 4 cm high. Sizes are spread evenly over
# the ranges; positions and stick directions are drawn again at every episode start.
GO2_CLUTTER = [
    ("stick", 14, (0.010, 0.020), (0.10, 0.30)),  # 2-4 cm thick, 0.2-0.6 m long
    ("ball", 10, (0.010, 0.020), (0.0, 0.0)),  # 2-4 cm across
]


class Go2Clutter(Go2):
    """Go2 on flat ground strewn with GO2_CLUTTER, which is static (mocap bodies: sticks do not roll). At
    each episode start the obstacles are scattered over a disk of clutter_radius around the robot (none
    within clutter_clear of it); an obstacle that falls more than clutter_radius away is placed again in
    the ring clutter_clear..clutter_radius around the robot, so it walks in clutter of the same density all
    episode. The critic also sees the 7 x 5 grid of terrain heights (Go2.height_samples).

    clutter_levels > 1 adds a terrain curriculum in legged_gym's manner: at level l (0 .. clutter_levels - 1)
    every obstacle is sunk into the floor so that (l + 1) / clutter_levels of its height stands out. An
    env starts on a level up to init_max_level; at each episode's end it moves up a level if the robot
    covered more than 60 % of the path its commands asked for over a whole episode (an early fall covers
    less), down if less than 30 %, and from above the top level to a random one. Episodes whose commands
    asked for less than 1 m leave the level as it is. clutter_levels = 1: every obstacle at full height."""

    fields = Go2.fields + ("mocap_pos", "mocap_quat")  # the obstacles' poses, per env
    limits = {**Go2.limits, "clutter_levels": AT_LEAST_1, "init_max_level": (lambda v: v >= 0, ">= 0"),
              "clutter_radius": FINITE_POSITIVE, "clutter_clear": FINITE_NON_NEGATIVE}
    _curriculum = ("level",)

    @classmethod
    def default_config(cls):
        return {**super().default_config(),
                "clutter_radius": 2.5, "clutter_clear": 1.0,  # m; 24 obstacles on the 2.5 m disk: ~1.2 per m^2
                "clutter_levels": 1, "init_max_level": 3}

    def load_model(self):
        spec = mujoco.MjSpec.from_file(self.xml)
        sizes, rng = [], np.random.default_rng(0)  # fixed sizes: the model is the same for every seed
        for kind, count, (r0, r1), (l0, l1) in GO2_CLUTTER:
            for i, (r, half) in enumerate(zip(np.linspace(r0, r1, count), rng.permutation(np.linspace(l0, l1, count)))):
                body = spec.worldbody.add_body(name=f"{kind}_{i}", mocap=True, pos=[0, 0, -1])
                geom = dict(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[r, half, 0], fromto=[-half, 0, 0, half, 0, 0]) \
                    if half > 0 else dict(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r, 0, 0])
                body.add_geom(name=f"{kind}_{i}", rgba=[0.6, 0.45, 0.3, 1], friction=[1.0, 0.005, 0.0001], **geom)
                sizes.append((r, half))
        model = spec.compile()
        self.obstacle_radius, self.obstacle_half = np.array(sizes).T
        self.obstacle_mocap = np.array([model.body_mocapid[model.body(f"{k}_{i}").id]
                                        for k, count, *_ in GO2_CLUTTER for i in range(count)])
        return model

    def setup(self, seed):
        super().setup(seed)
        self.obstacle_yaw = np.zeros((self.num_envs, len(self.obstacle_mocap)))
        self.walked, self.asked = np.zeros(self.num_envs), np.zeros(self.num_envs)  # this episode's paths, m
        top = min(self.init_max_level, self.clutter_levels - 1)
        self.level = np.random.default_rng(seed + 1).integers(0, top + 1, self.num_envs)

    def _place(self, rows, cols, r_min):
        """Obstacles cols[i] of envs rows[i] at random in the ring r_min..clutter_radius around the robot."""
        n = len(rows)
        r = np.sqrt(self.rng.uniform(r_min**2, self.clutter_radius**2, n))
        phi, yaw = self.rng.uniform(-np.pi, np.pi, (2, n))
        m = self.obstacle_mocap[cols]
        self.mocap_pos[rows, m, :2] = self.qpos[rows, :2] + r[:, None] * np.stack([np.cos(phi), np.sin(phi)], 1)
        # a centre at r (2 f - 1) leaves the top f = (level + 1) / clutter_levels of the obstacle's 2 r standing
        self.mocap_pos[rows, m, 2] = self.obstacle_radius[cols] * (2 * (self.level[rows] + 1) / self.clutter_levels - 1)
        self.mocap_quat[rows, m] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1)
        self.obstacle_yaw[rows, cols] = yaw

    def _reset_rows(self, rows):
        ended = rows[self.ep_length[rows] > 0]
        if self.clutter_levels > 1 and len(ended):
            asked = self.asked[ended] / self.ep_length[ended] * self.max_episode_steps  # a whole episode's worth
            covered = self.walked[ended] / np.maximum(asked, 1e-9)
            level = self.level[ended] + ((asked > 1) & (covered > 0.6)) - ((asked > 1) & (covered < 0.3))
            top = level >= self.clutter_levels  # solved the hardest level: continue on a random one
            level[top] = self.rng.integers(0, self.clutter_levels, top.sum())
            self.level[ended] = np.maximum(level, 0)
        self.walked[rows] = self.asked[rows] = 0.0
        super()._reset_rows(rows)
        k = len(self.obstacle_mocap)
        self._place(np.repeat(rows, k), np.tile(np.arange(k), len(rows)), self.clutter_clear)
        self.batch.forward(rows)

    def _post_physics(self):
        super()._post_physics()
        self.walked += np.linalg.norm(self.qvel[:, :2], axis=1) * self.dt
        self.asked += np.linalg.norm(self.commands[:, :2], axis=1) * self.dt
        far = np.linalg.norm(self.obstacles_xy() - self.qpos[:, None, :2], axis=-1) > self.clutter_radius
        self._place(*np.nonzero(far), self.clutter_clear)  # takes effect at the next step's kinematics

    def obstacles_xy(self):
        return self.mocap_pos[:, self.obstacle_mocap, :2]

    def terrain_height(self, xy, nearest=12):
        """Height of the clutter under world points xy [N, ..., 2] near the robots: the top of the highest
        capsule or ball there, from the `nearest` obstacles to each robot (~5 lie within 1.2 m)."""
        shape, p = xy.shape[:-1], xy.reshape(len(xy), -1, 1, 2)  # [N, P, 1, 2]
        c = self.obstacles_xy()
        k = np.argpartition(np.sum((c - self.qpos[:, None, :2]) ** 2, -1), nearest - 1, 1)[:, :nearest]
        c, yaw = np.take_along_axis(c, k[..., None], 1)[:, None], np.take_along_axis(self.obstacle_yaw, k, 1)[:, None]
        z = np.take_along_axis(self.mocap_pos[:, self.obstacle_mocap, 2], k, 1)[:, None]  # centres [N, 1, k]
        r, half = self.obstacle_radius[k][:, None], self.obstacle_half[k][:, None]  # [N, 1, k]
        d = p - c  # [N, P, k, 2], then in each obstacle's frame: along its axis and across it
        ux, uy = np.cos(yaw), np.sin(yaw)
        along, across = d[..., 0] * ux + d[..., 1] * uy, d[..., 0] * uy - d[..., 1] * ux
        off = along - np.clip(along, -half, half)  # beyond the axis' ends
        gap = r**2 - off**2 - across**2  # r^2 - squared distance to the axis
        h = np.where(gap > 0, z + np.sqrt(np.maximum(gap, 0)), 0.0)
        return np.maximum(h.max(-1), 0.0).reshape(shape)  # a sunk obstacle's edge lies below the floor

    def privileged(self):
        return super().privileged() + [self.height_samples()]

    def metrics(self):
        return {"clutter_level": float(self.level.mean())} if self.clutter_levels > 1 else {}



TASKS["Go2"], TASKS["Go2Stairs"], TASKS["Go2Clutter"] = Go2, Go2Stairs, Go2Clutter
