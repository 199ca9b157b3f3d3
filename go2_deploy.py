"""Sim-to-sim deploy of an exported Go2 policy: the robot's control loop, run in MuJoCo.

    python go2_deploy.py                                 # shipped policy, flat scene, default command script
    python go2_deploy.py --cmd 0.5 0 0 --duration 20     # one constant (vx, vy, wz) command
    python go2_deploy.py --viewer                        # watch it, paced to the wall clock
    MUJOCO_GL=egl python go2_deploy.py --record go2.mp4  # offscreen video (needs imageio-ffmpeg)
    python go2_deploy.py --terrain clutter --seed 3      # sticks and balls (<= 4 cm) strewn on the floor
    python go2_deploy.py --policy assets/go2/policy_stairs.pt --terrain stairs --rise 0.15 --cmd 0.5 0 0 \
        --duration 10 --heading-hold                     # 6 steps up, the heading held from the IMU
    python go2_deploy.py --variants                      # one table: the script on every held-out model variant
    python go2_deploy.py --terrain clutter --cmd 0.5 0 0 --trials 20   # one table: 20 clutter layouts
    python go2_deploy.py --variants --sensor-noise --trials 10         # each variant 10 times, noisy sensors

The loop uses only what the robot's own controller has: the IMU (gyro, orientation), the joint encoders, the
policy file and its metadata (observation layout and scales, default pose, PD gains, action scale, control
rate). It imports nothing from the training code, and it maps joints and actuators by their Menagerie names,
so any Go2 MJCF with torque (`motor`) actuators works. Physics and PD run at PHYSICS_HZ, the policy at the
rate it was trained for. The base velocity in the summary is read from the simulator, for evaluation only.
Terrain (--terrain) is added to the --xml scene on the fly; a model variant (--variant, --variants) edits the
loaded model (VARIANTS) and the motors (torque strength, gain errors, actuation latency).
Sensor noise is off unless --sensor-noise (the training env's IMU and encoder noise, drawn from --seed).
Not modelled: motor dynamics beyond those; the fall check ignores the clutter's height.
"""
import contextlib
import io
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import mujoco
import mujoco.viewer
import numpy as np
import torch
import tyro

PHYSICS_HZ = 1000  # physics and PD rate; the policy rate is 1 / control_dt from the policy metadata
ROLL_LIMIT = 0.8  # rad; beyond this, or PITCH_LIMIT, or below MIN_BASE_HEIGHT: damping mode (a fall),
PITCH_LIMIT = 1.0  # the training env's termination limits (unitree_rl_gym)
MIN_BASE_HEIGHT = 0.15  # m above the floor; on stairs above the lowest tread under the hips (height_on_stairs)
DAMPING_KD = 1.0  # N*m*s/rad; damping mode is kp = 0 with this kd, as in Unitree's damping mode
FALL_HOLD_S = 1.0  # keep simulating this long in damping mode after a fall, then stop
TRANSIENT_S = 1.0  # left out of each command segment's statistics
# The README's transfer bars: a segment commanding one axis (vx, vy, wz) tracks it if that axis's mean |error|
# stays within its bar (m/s, m/s, rad/s) and the run did not fall.
BARS = (0.1, 0.1, 0.15)
HEADING_HOLD_GAIN, HEADING_HOLD_MAX = 0.5, 1.0  # --heading-hold: legged_gym's heading command; Go2's yaw range
DEFAULT_SCRIPT = (  # ((vx, vy, wz), seconds): walk forward, sideways, turn, stop
    ((0.5, 0.0, 0.0), 6.0),
    ((0.0, 0.4, 0.0), 5.0),
    ((0.0, 0.0, 0.8), 5.0),
    ((0.0, 0.0, 0.0), 4.0),
)
GO2_JOINTS = [f"{leg}_{part}_joint" for leg in ("FL", "FR", "RL", "RR") for part in ("hip", "thigh", "calf")]
OBS_TERM_DIMS = {"base_ang_vel": 3, "projected_gravity": 3, "command": 3,
                 "joint_pos": 12, "joint_vel": 12, "last_action": 12,
                 "gait_clock": 2}  # the controller's own clock: sin, cos of 2 pi gait_frequency t
REPO = Path(__file__).resolve().parent
# --sensor-noise: legged_gym's noise_scales, uniform in +-this (raw units) times the term's obs scale, as the
# training env draws it (envs.GO2_OBS_NOISE; a test checks they agree); the other terms are noise-free.
SENSOR_NOISE = {"base_ang_vel": 0.2, "projected_gravity": 0.05, "joint_pos": 0.01, "joint_vel": 1.5}

# --terrain clutter: the training task's obstacles (envs.GO2_CLUTTER, same sizes and density), fixed to the
# floor over a disk around the start, none within CLUTTER_CLEAR of it; the layout is drawn from --seed.
CLUTTER = [("stick", 14, (0.010, 0.020), (0.10, 0.30)), ("ball", 10, (0.010, 0.020), (0.0, 0.0))]
CLUTTER_DENSITY, CLUTTER_RADIUS, CLUTTER_CLEAR = 24 / (math.pi * 2.5**2), 6.0, 0.5  # per m^2, m, m
# --terrain stairs: STAIRS_STEPS solid steps of --rise up, straight ahead (+x) of the start, then a platform;
# the first step's edge is 0.6-1.0 m ahead (drawn from --seed). steps_climbed = the highest step under the base.
# The platform is long enough that a robot which climbs at 0.5 m/s does not walk off its far edge within 10 s.
STAIRS_STEPS, STAIRS_TREAD, STAIRS_WIDTH, STAIRS_PLATFORM = 6, 0.3, 3.0, 4.0  # -, m, m, m

# Held-out Go2 models (--variants): edits of the loaded model and of its motors, inside and at the edges of the
# training ranges (envs.GO2_RANDOMIZATION), and two written from other published Go2 MJCFs (source keys of
# shared/go2_facts.md). damping, frictionloss, armature: every leg joint; friction: every geom's sliding
# friction; foot / body: the feet (spheres of the calves) / the robot's other geoms; added_mass (kg), com (m):
# the base; strength, kp, kd: factors on the motors' torque and the PD gains they realise; latency: control
# periods before a new joint target acts.
VARIANTS = {
    "as_loaded": {},
    "menagerie": dict(damping=2.0, armature=0.01, frictionloss=0.2, cone="elliptic", impratio=100.0,  # MEN go2.xml
                      foot=dict(condim=6, friction=(0.8, 0.02, 0.01), priority=1, solimp=(0.015, 1, 0.022)),
                      body=dict(condim=1, friction=(0.6, 0.005, 0.0001))),
    "unitree_rl_gym": dict(damping=0.001, armature=0.01, frictionloss=0.1, cone="pyramidal", impratio=1.0,
                           friction=1.0),  # RLG-62 go2.xml: no <option>, default geoms (condim 3, friction 1)
    "middle": dict(damping=1.5, frictionloss=0.2, armature=0.0125, friction=0.8, added_mass=0.5, com=(0.02, -0.02, 0.0),
                   latency=0.5, cone="elliptic", impratio=10.0),
    "edge_stiff_slippery": dict(damping=3.0, frictionloss=0.4, armature=0.02, friction=0.4, added_mass=1.0,
                                com=(0.05, 0.05, -0.05), strength=0.9, kp=0.8, kd=1.2, latency=1.0,
                                cone="elliptic", impratio=100.0),
    "edge_free_light": dict(damping=0.0, frictionloss=0.0, armature=0.005, friction=1.25, added_mass=-1.0,
                            com=(-0.05, -0.05, 0.05), strength=1.1, kp=1.2, kd=0.8, latency=0.0,
                            cone="pyramidal", impratio=1.0),
}


@dataclass
class Args:
    policy: str = str(REPO / "assets/go2/policy.pt")
    """exported policy (TorchScript with metadata.json, format flowcritic-policy/1)"""
    xml: str = str(REPO / "assets/go2/scene.xml")
    """MuJoCo scene with a Go2 using Menagerie joint names and motor actuators"""
    cmd: tuple[float, float, float] | None = None
    """constant command VX VY WZ (m/s, m/s, rad/s); default: the built-in command script"""
    duration: float | None = None
    """seconds of simulated time; default: the script's length, or 20 s with --cmd"""
    clamp_targets: bool = False
    """clamp joint targets to the MJCF joint ranges (always, if the policy's metadata sets
    clamp_targets_to_joint_range): training applies the PD to the unclamped target, and a clamp the
    policy never saw weakens the hip torque it uses near the abduction limits (halving lateral speed)"""
    realtime: bool = False
    """pace the loop to the wall clock and count overruns (always on with --viewer)"""
    viewer: bool = False
    """open the passive MuJoCo viewer"""
    record: str | None = None
    """write an mp4 of the run to this new file (needs imageio-ffmpeg and an OpenGL backend, e.g. MUJOCO_GL=egl)"""
    physics_hz: int = PHYSICS_HZ
    """physics and PD rate; a multiple of the policy's control rate"""
    terrain: Literal["flat", "clutter", "stairs"] = "flat"
    """added to the --xml scene: nothing, sticks and balls up to 4 cm high, or 6 steps up (see --rise)"""
    rise: float = 0.10
    """stairs: height of each step (m)"""
    seed: int = 0
    """terrain draw: the clutter layout, the distance to the stairs; with --sensor-noise, the noise too"""
    trials: int = 1
    """runs with seeds --seed .. --seed + trials - 1, summarised in one table"""
    variant: str | None = None
    """run on this held-out model variant (VARIANTS in go2_deploy.py) of --xml, or on edits given as a JSON
    object with VARIANTS' keys, e.g. '{"damping": 2.0, "foot": {"condim": 6}}'"""
    variants: bool = False
    """run on every held-out model variant and print one table"""
    sensor_noise: bool = False
    """add the training env's IMU and encoder noise to every observation frame (SENSOR_NOISE), drawn from --seed:
    on flat ground, --trials then repeats a run of one model with other noise (without it a flat run is
    deterministic)"""
    heading_hold: bool = False
    """close a heading loop around the policy from the IMU: the heading to hold starts at the first tick's and
    advances with the commanded yaw rate, and the yaw-rate command the policy sees is the commanded one plus
    0.5 x the heading error, clipped to +-HEADING_HOLD_MAX rad/s (legged_gym's heading command, as Go2Stairs
    trains, with the commanded rate fed forward); the statistics keep scoring the commanded rate"""


def lock_memory():
    """mlockall, as real-time control loops do: pages of a process that sleeps between periods may
    otherwise be reclaimed and fault back in mid-period. Best effort (needs the privilege)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).mlockall(1 | 2)  # MCL_CURRENT | MCL_FUTURE
    except (OSError, AttributeError):
        pass


class DeployError(Exception):
    """Bad input: reported as one line on stderr, exit status 1."""


def parse_args(argv=None):
    """tyro's parser, with a parse error as one line (a DeployError) instead of tyro's box of help text."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = tyro.cli(Args, args=argv)
    except SystemExit as e:
        if e.code in (0, None):  # --help
            raise
        lines = [line.strip(" │╭╮╰╯─") for line in err.getvalue().splitlines()[1:]]
        message = (" ".join(lines[:lines.index("")] if "" in lines else lines) or "bad command line").removeprefix(
            "Error parsing ")
        if message.startswith("--cmd: no type matching"):  # tyro names the tuple type, not what to type
            message = "--cmd takes three numbers: VX VY WZ (m/s, m/s, rad/s)"
        elif message.startswith("--duration: no type matching"):
            message = "--duration takes a number of seconds"
        raise DeployError(message)
    sys.stderr.write(err.getvalue())
    return args


def check_args(args):
    """The command line against its meaning, before anything is loaded, opened or written."""
    if args.duration is not None and not 0 < args.duration <= 3600:
        raise DeployError(f"--duration must be in (0, 3600] seconds, got {args.duration}")
    if args.cmd is not None and not all(map(math.isfinite, args.cmd)):
        raise DeployError(f"--cmd must be three finite numbers (vx vy wz), got {' '.join(map(str, args.cmd))}")
    if not 1 <= args.physics_hz <= 20000:
        raise DeployError(f"--physics-hz must be a rate in [1, 20000] Hz, got {args.physics_hz}")
    if not (math.isfinite(args.rise) and 0 < args.rise <= 0.3):
        raise DeployError(f"--rise must be a step height in (0, 0.3] m, got {args.rise}")
    if not 0 <= args.seed < 2**31 or not 1 <= args.trials <= 10000:
        raise DeployError(f"--seed must be in [0, 2^31) and --trials in [1, 10000], got {args.seed} and {args.trials}")
    if args.terrain != "stairs" and args.rise != Args.rise:
        raise DeployError(f"--rise is the stairs' step height; add --terrain stairs (got --terrain {args.terrain})")
    if args.terrain == "flat" and not args.sensor_noise and (args.seed != Args.seed or args.trials > 1):
        raise DeployError("--seed and --trials draw clutter layouts and stairs distances: flat ground has none "
                          "(the run is deterministic); add --terrain clutter or stairs, or --sensor-noise")
    if args.variant is not None:
        variant_edits(args.variant)
    if args.variants and args.variant is not None:
        raise DeployError("--variants runs every variant; leave out --variant")
    if (args.variants or args.trials > 1) and (args.viewer or args.record):
        raise DeployError("--viewer and --record show one run; leave out --variants and --trials")
    if not Path(args.policy).is_file():
        raise DeployError(f"policy file not found: {args.policy}")
    if not Path(args.xml).is_file():
        raise DeployError(f"cannot load MJCF {args.xml}: no such file")
    headless = sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if args.viewer and headless:
        raise DeployError("--viewer needs a display (DISPLAY or WAYLAND_DISPLAY); headless, use --record")
    if args.record:
        path = Path(args.record)
        if path.suffix.lower() != ".mp4":
            raise DeployError(f"--record writes an mp4 video: name the file *.mp4, got {args.record}")
        if path.exists():
            raise DeployError(f"--record {args.record} already exists and is not overwritten; choose another name")
        if not path.parent.is_dir() or not os.access(path.parent, os.W_OK):
            raise DeployError(f"--record {args.record}: folder {path.parent} does not exist or is not writable")
        try:
            import imageio_ffmpeg  # noqa: F401  (imageio's mp4 writer)
        except ImportError:
            raise DeployError("--record needs imageio-ffmpeg for mp4 (pip install imageio-ffmpeg)") from None


# JSON edits (--variant '{...}'): key -> (numbers it takes, lowest, highest); "cone", "foot" and "body" apart.
VARIANT_NUMBERS = {"damping": (1, 0, 100), "frictionloss": (1, 0, 100), "armature": (1, 0, 10),
                   "impratio": (1, 1e-3, 1e4), "friction": (1, 0, 10), "added_mass": (1, -5, 20), "com": (3, -0.5, 0.5),
                   "strength": (1, 0.05, 10), "kp": (1, 0.05, 10), "kd": (1, 0, 10), "latency": (1, 0, 1)}
# per geom attribute: how many numbers (1: one number; k > 1: a list of 1..k), lowest, highest; condim and
# priority are integers, condim one of MuJoCo's 1, 3, 4, 6
VARIANT_GEOM = {"condim": (1, 1, 6), "priority": (1, -10, 10), "margin": (1, 0, 1), "friction": (3, 0, 10),
                "solref": (2, -1e4, 1e4), "solimp": (5, 0, 1e3)}


def variant_edits(name):
    """A VARIANTS entry by name, or edits written as a JSON object with the same keys (checked here)."""
    if name in VARIANTS:
        return VARIANTS[name]
    try:
        edits = json.loads(name)
    except json.JSONDecodeError:
        edits = None
    if not isinstance(edits, dict):
        raise DeployError(f"--variant {name!r} is neither one of {', '.join(VARIANTS)} nor a JSON object of edits")

    def fits(value, n, lo, hi):
        number = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool) and lo <= x <= hi
        if n == 1:
            return number(value)
        return isinstance(value, list) and 1 <= len(value) <= n and all(map(number, value))

    def span(n, lo, hi):
        return f"a number in [{lo:g}, {hi:g}]" if n == 1 else f"a list of up to {n} numbers in [{lo:g}, {hi:g}]"

    for key, value in edits.items():
        if key in VARIANT_NUMBERS:
            n, lo, hi = VARIANT_NUMBERS[key]
            ok, what = fits(value, n, lo, hi) and (n == 1 or len(value) == n), span(n, lo, hi).replace("up to ", "")
        elif key == "cone":
            ok, what = value in ("elliptic", "pyramidal"), '"elliptic" or "pyramidal"'
        elif key in ("foot", "body"):
            if not isinstance(value, dict) or not set(value) <= set(VARIANT_GEOM):
                raise DeployError(f"--variant: {key} must be an object with keys from {', '.join(VARIANT_GEOM)}, "
                                  f"got {json.dumps(value)}")
            for attr, v in value.items():
                ok = fits(v, *VARIANT_GEOM[attr]) and (attr not in ("condim", "priority") or isinstance(v, int))
                if attr == "condim":
                    ok = ok and v in (1, 3, 4, 6)
                if not ok:
                    what = "one of 1, 3, 4, 6" if attr == "condim" else "an integer" if attr == "priority" \
                        else span(*VARIANT_GEOM[attr])
                    raise DeployError(f"--variant: {key}.{attr} must be {what}, got {json.dumps(v)}")
            continue
        else:
            raise DeployError(f"--variant: unknown edit {key!r}; known: {', '.join([*VARIANT_NUMBERS, 'cone', 'foot', 'body'])}")
        if not ok:
            raise DeployError(f"--variant: {key} must be {what}, got {json.dumps(value)}")
    return edits


def json_safe(x):
    """NaN and inf as null: json.dumps would write NaN, which is not JSON."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    return x


def load_policy(path):
    """The TorchScript policy and its metadata, checked against each other; the JIT warmed up."""
    if not Path(path).is_file():
        raise DeployError(f"policy file not found: {path}")
    extra = {"metadata.json": ""}
    try:
        policy = torch.jit.load(path, map_location="cpu", _extra_files=extra)
    except Exception as e:
        raise DeployError(f"cannot load policy {path}: not a TorchScript file ({str(e).split('.')[0]})")
    try:
        meta = json.loads(extra["metadata.json"])
    except ValueError:
        raise DeployError(f"policy {path} has no readable metadata.json (not an exported FlowCritic policy)")
    if not isinstance(meta, dict) or meta.get("format") != "flowcritic-policy/1":
        raise DeployError(f"policy {path}: metadata format is not flowcritic-policy/1")
    if meta.get("robot") != "go2":
        raise DeployError(f"policy {path} was trained on {meta.get('env')!r}, not on a Go2 task")
    try:
        check_metadata(meta)
    except KeyError as e:
        raise DeployError(f"policy {path}: metadata lacks {e}")
    except (TypeError, ValueError) as e:
        raise DeployError(f"policy {path}: metadata {e}")
    try:
        policy = torch.jit.optimize_for_inference(torch.jit.freeze(policy.eval()))
    except Exception:
        pass  # an unfreezable module still runs, only a little slower
    try:
        with torch.inference_mode():
            for _ in range(20):  # the profiling executor optimises the graph over the first calls
                out = policy(torch.zeros(1, meta["obs_dim"]))
    except Exception as e:
        raise DeployError(f"policy {path} does not accept observations of size {meta['obs_dim']} "
                          f"({str(e).strip().splitlines()[-1]})")
    if not isinstance(out, torch.Tensor) or tuple(out.shape) != (1, meta["act_dim"]):
        shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise DeployError(f"policy {path} returns {shape} for one observation, metadata says (1, {meta['act_dim']})")
    return policy, meta


def check_metadata(meta):
    """Raise KeyError (a missing field) or ValueError on metadata that go2_deploy cannot run with."""
    for key in ("obs_dim", "act_dim", "joint_names", "default_joint_pos", "kp", "kd", "torque_limits",
                "action_scale", "action_clip", "control_dt", "obs_terms"):
        if key not in meta:
            raise KeyError(key)
    if meta["joint_names"] != GO2_JOINTS:
        raise ValueError("joint_names are not the 12 Go2 joints in the order FL, FR, RL, RR x hip, thigh, calf")
    if meta["act_dim"] != 12 or any(np.shape(meta[k]) != (12,) for k in ("default_joint_pos", "torque_limits")):
        raise ValueError("act_dim, default_joint_pos and torque_limits must all have 12 entries")
    [float(meta[k]) for k in ("kp", "kd", "action_scale", "action_clip", "control_dt")]
    np.asarray(meta["default_joint_pos"] + meta["torque_limits"], dtype=np.float64)
    for term in meta["obs_terms"]:
        if term["name"] not in OBS_TERM_DIMS:
            raise ValueError(f"observation term {term['name']!r} is not available on the robot "
                             f"(available: {', '.join(OBS_TERM_DIMS)})")
        if term["dim"] != OBS_TERM_DIMS[term["name"]] or np.shape(term["scale"]) != (term["dim"],):
            raise ValueError(f"observation term {term['name']!r} has the wrong size")
        np.asarray(term["scale"], dtype=np.float64)
    if any(term["name"] == "gait_clock" for term in meta["obs_terms"]):
        f = meta.get("gait_frequency")
        if not isinstance(f, (int, float)) or not 0 < f < math.inf:
            raise ValueError(f"gait_clock needs a gait_frequency > 0 (Hz), got {f!r}")
    history = meta.get("obs_history", 1)
    if not isinstance(history, int) or history < 1:
        raise ValueError(f"obs_history must be an integer >= 1, got {history!r}")
    obs_dim = history * sum(term["dim"] for term in meta["obs_terms"])
    if obs_dim != meta["obs_dim"]:
        raise ValueError(f"obs_dim {meta['obs_dim']} != {obs_dim}, obs_history x the sum of its obs_terms")


class Go2:
    """The robot as its controller sees it: joint encoders, IMU, joint torques, all found by name.

    Also the simulator's ground truth (base height, base velocity) for the safety check and the summary.
    """

    def __init__(self, model, torque_limits):
        def joint_id(name):
            return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)

        missing = [n for n in GO2_JOINTS if joint_id(n) < 0]
        if missing:
            raise DeployError(f"MJCF has no joint {', '.join(missing)} (a Go2 with Menagerie joint names is needed)")
        joints = [joint_id(n) for n in GO2_JOINTS]
        if any(model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE for j in joints):
            raise DeployError("MJCF: the Go2 leg joints must be hinge joints")
        self.qadr = model.jnt_qposadr[joints]
        self.dadr = model.jnt_dofadr[joints]
        self.q_low = np.where(model.jnt_limited[joints], model.jnt_range[joints, 0], -np.inf)
        self.q_high = np.where(model.jnt_limited[joints], model.jnt_range[joints, 1], np.inf)

        # The floating base: the free joint of the root body above the legs.
        self.base = model.jnt_bodyid[joints[0]]
        while model.body_parentid[self.base] != 0:
            self.base = model.body_parentid[self.base]
        free = [j for j in range(model.njnt) if model.jnt_bodyid[j] == self.base
                and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        if not free:
            raise DeployError("MJCF: the Go2 base has no free joint")
        self.base_qadr, self.base_dadr = model.jnt_qposadr[free[0]], model.jnt_dofadr[free[0]]

        # Actuators by the joint they drive (actuator_trnid), so their order in the MJCF does not matter.
        by_joint = {}
        for a in range(model.nu):
            if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
                by_joint.setdefault(int(model.actuator_trnid[a, 0]), []).append(a)
        self.act, limits = [], np.array(torque_limits, dtype=np.float64)
        for i, (name, j) in enumerate(zip(GO2_JOINTS, joints)):
            acts = by_joint.get(j, [])
            if len(acts) != 1:
                raise DeployError(f"MJCF: joint {name} has {len(acts)} actuators, needs exactly one")
            a = acts[0]
            aname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
            if (model.actuator_dyntype[a] != mujoco.mjtDyn.mjDYN_NONE
                    or model.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED
                    or model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE):
                raise DeployError(f"MJCF: actuator {aname} on {name} is not a torque motor (it is a position/"
                                  f"velocity servo or has dynamics); the PD runs here, so <motor> actuators are needed")
            self.act.append(a)
            gain = model.actuator_gear[a, 0] * model.actuator_gainprm[a, 0]
            if model.actuator_ctrllimited[a]:
                lo, hi = gain * model.actuator_ctrlrange[a]
                limits[i] = min(limits[i], hi, -lo)
            if model.actuator_forcelimited[a]:
                limits[i] = min(limits[i], model.actuator_gear[a, 0] * model.actuator_forcerange[a, 1])
            if model.jnt_actfrclimited[j]:
                limits[i] = min(limits[i], model.jnt_actfrcrange[j, 1])
        self.act = np.array(self.act)
        self.torque_to_ctrl = 1.0 / (model.actuator_gear[self.act, 0] * model.actuator_gainprm[self.act, 0])
        self.torque_limits = limits

        # IMU: the gyro and orientation sensors if the model has them, else the free joint (same rigid body).
        def sensor(name, kind):
            s = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
            return model.sensor_adr[s] if s >= 0 and model.sensor_type[s] == kind else None

        self.gyro_adr = sensor("imu_gyro", mujoco.mjtSensor.mjSENS_GYRO)
        self.quat_adr = sensor("imu_quat", mujoco.mjtSensor.mjSENS_FRAMEQUAT)
        self.imu_source = ("sensors imu_gyro/imu_quat" if self.gyro_adr is not None and self.quat_adr is not None
                           else "free joint (no imu_gyro/imu_quat sensors)")

        self.collision_geoms = [g for g in range(model.ngeom) if self._on_robot(model, model.geom_bodyid[g])
                                and (model.geom_contype[g] or model.geom_conaffinity[g])]
        self.hips = [model.jnt_bodyid[j] for name, j in zip(GO2_JOINTS, joints) if "hip" in name]
        calves = {model.jnt_bodyid[j] for name, j in zip(GO2_JOINTS, joints) if "calf" in name}
        self.feet = [g for g in self.collision_geoms if model.geom_bodyid[g] in calves
                     and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE]

    def _on_robot(self, model, body):
        while body != 0 and body != self.base:
            body = model.body_parentid[body]
        return body == self.base

    def encoders(self, data):
        return data.qpos[self.qadr], data.qvel[self.dadr]

    def imu(self, data):
        """Angular velocity in the IMU (body) frame and orientation quaternion (w, x, y, z)."""
        if self.gyro_adr is not None and self.quat_adr is not None:
            return data.sensordata[self.gyro_adr:self.gyro_adr + 3], data.sensordata[self.quat_adr:self.quat_adr + 4]
        # MuJoCo's free-joint angular velocity is in the body frame already.
        return (data.qvel[self.base_dadr + 3:self.base_dadr + 6], data.qpos[self.base_qadr + 3:self.base_qadr + 7])

    def set_torques(self, data, tau):
        data.ctrl[self.act] = tau * self.torque_to_ctrl

    def base_height(self, data):
        return data.qpos[self.base_qadr + 2]

    def base_velocity(self, data):
        """Ground truth (vx, vy, wz) in the body frame; the free joint's linear velocity is in the world frame."""
        v_body = np.zeros(3)
        mujoco.mju_rotVecQuat(v_body, data.qvel[self.base_dadr:self.base_dadr + 3], inverse_quat(self.base_quat(data)))
        return np.array([v_body[0], v_body[1], data.qvel[self.base_dadr + 5]])

    def base_quat(self, data):
        return data.qpos[self.base_qadr + 3:self.base_qadr + 7]

    def stand(self, model, data, default_q):
        """Home keyframe if any, joints at the default pose, at rest, lowest collision geom on the floor (z = 0)."""
        key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
        if key >= 0:
            mujoco.mj_resetDataKeyframe(model, data, key)
        else:
            mujoco.mj_resetData(model, data)
        data.qpos[self.qadr] = default_q
        data.qvel[:] = 0
        mujoco.mj_forward(model, data)
        g = self.collision_geoms
        data.qpos[self.base_qadr + 2] -= np.min(data.geom_xpos[g, 2] - model.geom_rbound[g]) - 0.001
        mujoco.mj_forward(model, data)


def inverse_quat(quat):
    inv = np.zeros(4)
    mujoco.mju_negQuat(inv, quat)
    return inv


def projected_gravity(quat):
    """The unit gravity vector (0, 0, -1) in the IMU frame."""
    g = np.zeros(3)
    mujoco.mju_rotVecQuat(g, np.array([0.0, 0.0, -1.0]), inverse_quat(quat))
    return g


def roll_pitch(quat):
    w, x, y, z = quat
    return math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)), math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))


def observation(meta, gyro, quat, command, q, qdot, last_action, t=0.0):
    """The policy observation: each term of meta["obs_terms"] in its order, raw value times its scale;
    t is the time since the controller started (s), for the gait clock."""
    phase = 2 * math.pi * ((meta.get("gait_frequency", 0.0) * t) % 1)
    raw = {"base_ang_vel": gyro, "projected_gravity": projected_gravity(quat), "command": command,
           "joint_pos": q - np.asarray(meta["default_joint_pos"]), "joint_vel": qdot, "last_action": last_action,
           "gait_clock": [math.sin(phase), math.cos(phase)]}
    return np.concatenate([np.asarray(raw[t["name"]]) * np.asarray(t["scale"]) for t in meta["obs_terms"]]
                          ).astype(np.float32)


def sensor_noise_scale(meta):
    """Per observation column of one frame: the half-width of its uniform noise (SENSOR_NOISE x the term's scale)."""
    return np.concatenate([SENSOR_NOISE.get(t["name"], 0.0) * np.asarray(t["scale"], dtype=np.float64)
                           for t in meta["obs_terms"]])


def command_schedule(args, control_dt):
    """[(cmd, start_tick, end_tick)] covering the run."""
    if args.cmd is not None:
        script = [(tuple(args.cmd), 20.0 if args.duration is None else args.duration)]
    else:
        script = list(DEFAULT_SCRIPT)
    duration = sum(s for _, s in script) if args.duration is None else args.duration
    segments, t = [], 0.0
    for i, (cmd, seconds) in enumerate(script):
        end = duration if i == len(script) - 1 else min(t + seconds, duration)
        segments.append((cmd, round(t / control_dt), round(end / control_dt)))
        t = end
        if t >= duration:
            break
    segments = [s for s in segments if s[2] > s[1]]
    if not segments:
        raise DeployError(f"--duration {duration:g} s is shorter than one control period ({control_dt:g} s)")
    return segments


def height_on_stairs(robot, data, step_under, rise):
    """The base's height above the lowest tread under its four hips, for the fall check. Not the tread under
    the base's centre: walking up, with the centre just past a riser's edge and the hind hips still behind
    it, the base stands only (standing height - rise) above that tread, 0.10-0.15 m at a 15 cm rise."""
    return robot.base_height(data) - rise * min(step_under(x, y) for x, y in data.xpos[robot.hips, :2])


def open_recorder(model, path, fps):
    """The renderer first: if none can be created, nothing has been written (check_args vetted the path)."""
    try:
        renderer = mujoco.Renderer(model, height=480, width=640)
    except Exception as e:
        raise DeployError(f"--record needs an OpenGL backend and none could be created ({str(e).splitlines()[0]}); "
                          "headless, set MUJOCO_GL=egl or MUJOCO_GL=osmesa")
    try:
        import imageio.v2 as imageio
        writer = imageio.get_writer(path, fps=fps, macro_block_size=1)
    except Exception as e:
        renderer.close()
        Path(path).unlink(missing_ok=True)  # did not exist before (check_args): ours
        raise DeployError(f"cannot write video {path}: {str(e).splitlines()[0]}")
    return writer, renderer


def segment_stats(segments, log_tick, log_vel, control_dt):
    """Mean achieved velocity and mean |error| per command segment, after its first TRANSIENT_S."""
    rows, skip = [], round(TRANSIENT_S / control_dt)
    for cmd, start, end in segments:
        sel = (log_tick >= start + min(skip, (end - start) // 2)) & (log_tick < end)
        if sel.any():
            vel, abs_err = log_vel[sel].mean(0), np.abs(log_vel[sel] - np.array(cmd)).mean(0)
            rows.append({"cmd": [float(c) for c in cmd], "vel": [round(float(v), 4) for v in vel],
                         "abs_err": [round(float(e), 4) for e in abs_err],
                         "span": f"{start * control_dt:.1f}-{(log_tick[sel][-1] + 1) * control_dt:.1f}"})
    return rows


def print_table(rows):
    print(f"\n{'segment':>11} | {'command':^20} | {'achieved':^20} | {'mean abs error':^20}")
    print(f"{'s':>11} | " + " | ".join(f"{'vx':>6} {'vy':>6} {'wz':>6}" for _ in range(3)))
    for r in rows:
        print(f"{r['span']:>11} | " + " | ".join(" ".join(f"{v:{fmt}}" for v in r[k]) for k, fmt in
                                                  (("cmd", "+6.2f"), ("vel", "+6.2f"), ("abs_err", "6.2f"))))
    print(f"(body frame; vx, vy in m/s, wz in rad/s; the first {TRANSIENT_S:g} s of each segment, half of a "
          "shorter one, is left out as the transient)")


def build_scene(args, seed):
    """The --xml scene with --terrain added; returns the model and the stairs' step index under (x, y)."""
    try:
        spec = mujoco.MjSpec.from_file(args.xml)
    except Exception as e:
        raise DeployError(f"cannot load MJCF {args.xml}: {' '.join(str(e).split())}")
    rng, world = np.random.default_rng(seed), spec.worldbody
    ground = dict(contype=1, conaffinity=1, condim=3, friction=[1.0, 0.005, 0.0001], rgba=[0.6, 0.45, 0.3, 1])
    step_under = None
    if args.terrain == "clutter":
        area = math.pi * (CLUTTER_RADIUS**2 - CLUTTER_CLEAR**2)
        total = sum(count for _, count, *_ in CLUTTER)
        for kind, count, (r0, r1), (l0, l1) in CLUTTER:
            for _ in range(round(count / total * CLUTTER_DENSITY * area)):
                r, half = rng.uniform(r0, r1), rng.uniform(l0, l1)
                dist = np.sqrt(rng.uniform(CLUTTER_CLEAR**2, CLUTTER_RADIUS**2))
                phi, yaw = rng.uniform(-np.pi, np.pi, 2)
                c = dist * np.array([np.cos(phi), np.sin(phi), 0]) + [0, 0, r]  # lying on the floor
                u = np.array([np.cos(yaw), np.sin(yaw), 0])
                if half > 0:
                    world.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[r, 0, 0],
                                   fromto=np.concatenate([c - half * u, c + half * u]), **ground)
                else:
                    world.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r, 0, 0], pos=c, **ground)
    elif args.terrain == "stairs":
        x0 = rng.uniform(0.6, 1.0)
        for k in range(1, STAIRS_STEPS + 1):
            length = STAIRS_TREAD + (STAIRS_PLATFORM if k == STAIRS_STEPS else 0.0)
            world.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[length / 2, STAIRS_WIDTH / 2, k * args.rise / 2],
                           pos=[x0 + (k - 1) * STAIRS_TREAD + length / 2, 0, k * args.rise / 2], **ground)

        def step_under(x, y):
            k = math.floor((x - x0) / STAIRS_TREAD) + 1
            return min(max(k, 0), STAIRS_STEPS) if abs(y) < STAIRS_WIDTH / 2 else 0
    try:
        return spec.compile(), step_under
    except Exception as e:
        raise DeployError(f"cannot load MJCF {args.xml}: {' '.join(str(e).split())}")


def apply_variant(model, robot, variant):
    """Edit the model to a VARIANTS entry (its motor factors act in the loop)."""
    for key in ("damping", "frictionloss", "armature"):
        if key in variant:
            getattr(model, f"dof_{key}")[robot.dadr] = variant[key]
    if "cone" in variant:
        model.opt.cone = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}[
            variant["cone"]]
    if "impratio" in variant:
        model.opt.impratio = variant["impratio"]
    if "friction" in variant:
        model.geom_friction[:, 0] = variant["friction"]
    others = [g for g in robot.collision_geoms if g not in robot.feet]
    for key, geoms in (("foot", robot.feet), ("body", others)):
        for attr, value in variant.get(key, {}).items():
            field = getattr(model, f"geom_{attr}")
            if np.ndim(value):
                field[geoms, :len(value)] = value
            else:
                field[geoms] = value
    model.body_mass[robot.base] += variant.get("added_mass", 0.0)
    model.body_ipos[robot.base] += variant.get("com", (0.0, 0.0, 0.0))
    mujoco.mj_setConst(model, mujoco.MjData(model))


def simulate(args, policy, meta, variant_name=None, seed=0, quiet=False):
    """One run of the control loop on the --xml scene (with --terrain and a variant); the summary dict."""
    say = (lambda *a: None) if quiet else print
    model, step_under = build_scene(args, seed)
    robot = Go2(model, meta["torque_limits"])
    variant = variant_edits(variant_name) if variant_name else {}
    apply_variant(model, robot, variant)
    data = mujoco.MjData(model)

    control_dt = float(meta["control_dt"])
    decimation = round(control_dt * args.physics_hz)
    if decimation < 1 or abs(decimation / args.physics_hz - control_dt) > 1e-9:
        raise DeployError(f"--physics-hz {args.physics_hz} is not a multiple of the policy rate {1 / control_dt:g} Hz")
    model.opt.timestep = 1.0 / args.physics_hz
    segments = command_schedule(args, control_dt)
    n_ticks = segments[-1][2]

    default_q = np.asarray(meta["default_joint_pos"], dtype=np.float64)
    kp, kd = float(meta["kp"]) * variant.get("kp", 1.0), float(meta["kd"]) * variant.get("kd", 1.0)
    strength, delay = variant.get("strength", 1.0), round(variant.get("latency", 0.0) * decimation)
    action_scale, action_clip = float(meta["action_scale"]), float(meta["action_clip"])
    clamp_targets = args.clamp_targets or bool(meta.get("clamp_targets_to_joint_range", False))
    realtime = args.realtime or args.viewer

    viewer = writer = renderer = None
    if args.viewer:
        try:
            viewer = mujoco.viewer.launch_passive(model, data)
        except Exception as e:
            raise DeployError(f"--viewer cannot open a window: {str(e).splitlines()[0]}")
    if args.record:
        frame_every = max(1, round(1 / (30 * control_dt)))
        writer, renderer = open_recorder(model, args.record, fps=1 / (frame_every * control_dt))
        camera = mujoco.MjvCamera()
        camera.type, camera.trackbodyid = mujoco.mjtCamera.mjCAMERA_TRACKING, robot.base
        # from behind and above; on stairs from the side, where the feet meet the risers
        camera.distance, camera.elevation, camera.azimuth = (1.3, -5.0, 90.0) if step_under else (1.6, -20.0, 135.0)

    say(f"policy  {args.policy}  (env {meta.get('env')}, critic {meta.get('critic')}, "
        f"step {meta.get('global_step')}, obs {meta['obs_dim']}, act {meta['act_dim']})")
    say(f"model   {args.xml}  (IMU from {robot.imu_source}); terrain {args.terrain}"
        + (f", rise {args.rise:g} m" if args.terrain == "stairs" else "")
        + (f"; variant {variant_name}" if variant_name else ""))
    say(f"rates   physics/PD {args.physics_hz} Hz, policy {1 / control_dt:g} Hz; kp {kp:g}, kd {kd:g}, "
        f"action scale {action_scale:g}; {'real time' if realtime else 'as fast as possible'}"
        + ("; heading loop on the yaw rate" if args.heading_hold else ""))
    say(f"limits  torque hip/thigh/calf {'/'.join(f'{t:g}' for t in robot.torque_limits[:3])} N*m; "
        f"fall at |roll| > {ROLL_LIMIT:g} or |pitch| > {PITCH_LIMIT:g} rad or base < {MIN_BASE_HEIGHT:g} m")

    robot.stand(model, data, default_q)
    q_target = q_target_prev = default_q.copy()
    last_action = np.zeros(len(GO2_JOINTS))
    past = None  # the policy's previous observation frames, newest first (metadata obs_history - 1 of them)
    noise = sensor_noise_scale(meta) if args.sensor_noise else None
    noise_rng = np.random.default_rng([seed, 1])  # its own stream: the terrain's draws stay as without noise
    fall, fall_tick, steps_climbed = None, None, 0
    heading = None  # --heading-hold: the heading to hold, the IMU's at the first tick, then + commanded rate x dt
    log_tick, log_vel = [], []
    torque_peak, torque_at_limit, torque_steps = 0.0, 0, 0  # |PD torque| / limit before the clip, until a fall
    inference_ms, tick_ms, overruns = [], [], 0
    if realtime:
        lock_memory()
    t_start = t_period0 = time.perf_counter()
    seg = 0
    try:
        for tick in range(n_ticks):
            t_tick = time.perf_counter()
            while tick >= segments[seg][2]:
                seg += 1
            command = np.array(segments[seg][0], dtype=np.float64)
            for sub in range(decimation):
                mujoco.mj_step1(model, data)  # kinematics and sensors of the current state
                q, qdot = robot.encoders(data)
                if sub == 0:  # control tick: IMU + encoders -> observation -> policy -> joint targets
                    gyro, quat = robot.imu(data)
                    roll, pitch = roll_pitch(quat)
                    if args.heading_hold:
                        w, qx, qy, qz = quat
                        yaw = math.atan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
                        heading = yaw if heading is None else heading
                        error = (heading - yaw + math.pi) % (2 * math.pi) - math.pi
                        heading += command[2] * control_dt  # the next tick's
                        command[2] = np.clip(command[2] + HEADING_HOLD_GAIN * error, -HEADING_HOLD_MAX, HEADING_HOLD_MAX)
                    x, y = data.qpos[robot.base_qadr:robot.base_qadr + 2]
                    step = step_under(x, y) if step_under else 0
                    height = height_on_stairs(robot, data, step_under, args.rise) if step_under else robot.base_height(data)
                    if fall is None and data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number:
                        fall, fall_tick = "the simulation became unstable", tick
                    elif fall is None and (abs(roll) > ROLL_LIMIT or abs(pitch) > PITCH_LIMIT):
                        fall, fall_tick = f"roll {roll:+.2f} / pitch {pitch:+.2f} rad beyond limits", tick
                    elif fall is None and height < MIN_BASE_HEIGHT:
                        fall, fall_tick = f"base height {height:.3f} m < {MIN_BASE_HEIGHT} m", tick
                    if fall is None:
                        steps_climbed = max(steps_climbed, step)
                        frame = observation(meta, gyro, quat, command, q, qdot, last_action, tick * control_dt)
                        if noise is not None:
                            frame = (frame + noise_rng.uniform(-1, 1, frame.shape) * noise).astype(frame.dtype)
                        past = [frame] * (meta.get("obs_history", 1) - 1) if past is None else past
                        obs = np.concatenate([frame, *past])
                        past = [frame, *past[:-1]] if past else past
                        t0 = time.perf_counter()
                        with torch.inference_mode():
                            action = policy(torch.from_numpy(obs).unsqueeze(0))[0].numpy()
                        inference_ms.append(1e3 * (time.perf_counter() - t0))
                        if not np.all(np.isfinite(action)):
                            fall, fall_tick = "policy output is not finite", tick
                        else:
                            last_action = np.clip(action, -action_clip, action_clip)
                            q_target_prev, q_target = q_target, default_q + action_scale * last_action
                            if clamp_targets:
                                q_target = np.clip(q_target, robot.q_low, robot.q_high)
                    log_tick.append(tick)
                    log_vel.append(robot.base_velocity(data))
                if fall is None:  # a variant's latency: the previous target acts for the first `delay` substeps
                    tau = strength * (kp * ((q_target_prev if sub < delay else q_target) - q) - kd * qdot)
                    if tick * control_dt >= TRANSIENT_S:  # after the start-up transient
                        ratio = float(np.max(np.abs(tau) / robot.torque_limits))
                        torque_peak = max(torque_peak, ratio)
                        torque_at_limit += ratio >= 1
                        torque_steps += 1
                else:  # damping mode
                    tau = -DAMPING_KD * qdot
                robot.set_torques(data, np.clip(tau, -robot.torque_limits, robot.torque_limits))
                mujoco.mj_step2(model, data)

            if writer is not None and tick % frame_every == 0:
                renderer.update_scene(data, camera)
                writer.append_data(renderer.render())
            if viewer is not None:
                if not viewer.is_running():
                    break
                viewer.sync()
            tick_ms.append(1e3 * (time.perf_counter() - t_tick))
            if realtime:
                deadline = t_period0 + (tick + 1) * control_dt
                slack = deadline - time.perf_counter()
                if slack > 0:
                    time.sleep(slack)
                else:
                    overruns += 1
                    t_period0 -= slack  # start the next period now instead of rushing to catch up
            if fall_tick is not None and tick - fall_tick >= round(FALL_HOLD_S / control_dt):
                break
    except KeyboardInterrupt:
        print("interrupted")
    finally:
        if writer is not None:
            writer.close()
            renderer.close()
        if viewer is not None:
            viewer.close()
    p50, p99 = np.percentile(inference_ms, [50, 99]) if inference_ms else (None, None)
    rows = segment_stats(segments, np.array(log_tick), np.array(log_vel).reshape(-1, 3), control_dt)
    if not quiet:
        print_table(rows)
    say(f"fall: {'no' if fall is None else f'yes at {fall_tick * control_dt:.2f} s, {fall}; then damping mode'}")
    if step_under:
        say(f"stairs: climbed {steps_climbed} of {STAIRS_STEPS} steps of {args.rise:g} m")
    if torque_steps:
        say(f"torques after the first {TRANSIENT_S:g} s: peak {torque_peak:.2f} of the limit (before the clip); at the limit in "
            f"{torque_at_limit / torque_steps:.1%} of physics steps")
    if inference_ms:
        say(f"policy inference: p50 {p50:.3f} ms, p99 {p99:.3f} ms over {len(inference_ms)} calls")
    say(f"simulated {data.time:.2f} s in {time.perf_counter() - t_start:.2f} s wall"
        + (f"; {overruns} overruns of the {1e3 * control_dt:g} ms control period" if realtime else " (not paced)")
        + f"; work per control period p50 {np.median(tick_ms):.2f} ms, max {np.max(tick_ms):.2f} ms")
    result = {"fell": fall is not None, "sim_s": round(float(data.time), 4), "terrain": args.terrain,
              "segments": [{k: r[k] for k in ("cmd", "vel", "abs_err")} for r in rows],
              "inference_ms_p50": None if p50 is None else round(float(p50), 4),
              "inference_ms_p99": None if p99 is None else round(float(p99), 4), "overruns": overruns,
              "torque_peak": round(torque_peak, 4) if torque_steps else None,  # None: nothing after the transient
              "torque_at_limit": round(torque_at_limit / torque_steps, 4) if torque_steps else None}
    if step_under:
        result["steps_climbed"] = steps_climbed
    if args.heading_hold:
        result["heading_hold"] = True
    return json_safe(result)


def cells_within_bars(results):
    """(met, of): the script's segments commanding one axis, in every run of one script (a run that fell has
    fewer segments; its missing ones count as missed), and those tracked within BARS."""
    one_axis = lambda s: [i for i, c in enumerate(s["cmd"]) if c]  # noqa: E731
    script = max((r["segments"] for r in results), key=len)
    met = sum(not r["fell"] and len(a := one_axis(s)) == 1 and s["abs_err"][a[0]] <= BARS[a[0]]
              for r in results for s in r["segments"])
    return met, len(results) * sum(len(one_axis(s)) == 1 for s in script)


def print_runs_table(runs, args):
    """One row per run (variant, seed): fall or not, then mean |error| (vx vy wz) per command segment."""
    segs = max((r["segments"] for _, _, r in runs), key=len)  # a run that fell has fewer
    head = " | ".join(f"{'cmd ' + ' '.join(f'{c:g}' for c in s['cmd']):^20}" for s in segs)
    stairs = args.terrain == "stairs"
    print(f"\n{'variant':>20} {'seed':>4} | {'fell':^4} | {'torque':^6} |" + (f" {'steps':^5} |" if stairs else "")
          + f" {head}")
    print(f"{'':>20} {'':>4} | {'':4} | {'peak':^6} |" + (f" {'':5} |" if stairs else "")
          + " " + " | ".join(f"{'vx':>6} {'vy':>6} {'wz':>6}" for _ in segs))
    for name, seed, r in runs:
        errs = " | ".join(" ".join(f"{e:6.2f}" if e is not None else f"{'-':>6}" for e in s["abs_err"])
                          for s in r["segments"])
        peak = f"{r['torque_peak']:6.2f}" if r["torque_peak"] is not None else f"{'-':>6}"
        print(f"{name:>20} {seed:>4} | {'yes' if r['fell'] else 'no':^4} | {peak} |"
              + (f" {r['steps_climbed']:^5} |" if stairs else "") + f" {errs}")
    falls = sum(r["fell"] for *_, r in runs)
    print(f"(torque peak: the largest |PD torque| / torque limit before the clip, after the first "
          f"{TRANSIENT_S:g} s and until a fall, > 1 = clipped; "
          f"mean |error| over each command segment after its first {TRANSIENT_S:g} s (half of a shorter one), "
          f"body frame, m/s and rad/s; "
          f"terrain {args.terrain}" + (f", rise {args.rise:g} m" if stairs else "") + f"); falls {falls}/{len(runs)}")
    met, total = cells_within_bars([r for *_, r in runs])
    print(f"one-axis segments tracked within the bars (vx, vy {BARS[0]:g} m/s, wz {BARS[2]:g} rad/s; none in a run "
          f"that fell): {met} of {total}")
    if stairs:
        climbed = [r["steps_climbed"] for *_, r in runs]
        print(f"steps climbed: mean {np.mean(climbed):.1f} of {STAIRS_STEPS}; "
              f">= 5 in {np.mean(np.array(climbed) >= 5):.0%}, >= 3 in {np.mean(np.array(climbed) >= 3):.0%} of runs")


def run(args):
    check_args(args)
    torch.set_num_threads(1)
    policy, meta = load_policy(args.policy)
    names = list(VARIANTS) if args.variants else [args.variant]
    seeds = range(args.seed, args.seed + args.trials)
    if len(names) == 1 and len(seeds) == 1:
        result = simulate(args, policy, meta, names[0], args.seed)
        print(json.dumps(result, allow_nan=False))
        return result
    runs = [(name or "as_loaded", seed, simulate(args, policy, meta, name, seed, quiet=True))
            for name in names for seed in seeds]
    print(f"policy  {args.policy}  (step {meta.get('global_step')}); model {args.xml}")
    print_runs_table([(name if name in VARIANTS else "custom", seed, r) for name, seed, r in runs], args)
    results = [{"variant": name, "seed": seed, **r} for name, seed, r in runs]
    print(json.dumps(results, allow_nan=False))
    return results


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # piped into `head`: end quietly, as Unix tools do
    try:
        run(parse_args())
    except DeployError as e:
        sys.exit(f"error: {e}")
