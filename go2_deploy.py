"""Sim-to-sim deploy of an exported Go2 policy: the robot's control loop, run in MuJoCo.

    python go2_deploy.py                                 # shipped policy, flat scene, default command script
    python go2_deploy.py --cmd 0.5 0 0 --duration 20     # one constant (vx, vy, wz) command
    python go2_deploy.py --viewer                        # watch it, paced to the wall clock
    python go2_deploy.py --terrain clutter --seed 3      # sticks and balls (<= 4 cm) strewn on the floor
    python go2_deploy.py --policy assets/go2/policy_stairs.pt --terrain stairs --rise 0.15 --cmd 0.5 0 0 \
        --duration 10 --heading-hold                     # 6 steps up, the heading held from the IMU
    python go2_deploy.py --policy assets/go2/policy.onnx # the same policy as ONNX (onnxruntime)
    python go2_deploy.py --policy runs/RUN/policy.pt --export-onnx runs/RUN/policy.onnx   # convert, then exit

Each control period: read the sensors (IMU, joint encoders) -> build the observation -> run the policy ->
joint targets; then the PD turns targets into torques at PHYSICS_HZ until the next period (the policy's rate,
from its metadata). The loop uses only what the robot's own controller has: those sensors, the policy file and
its metadata (observation layout and scales, default pose, PD gains, action scale, control rate). It imports
nothing from the training code, and it maps joints and actuators by their Menagerie names, so any Go2 MJCF with
torque (`motor`) actuators works. Terrain (--terrain) is added to the --xml scene on the fly. The base velocity
in the summary is read from the simulator, for evaluation only. It ends with one JSON line, the run's summary.
Not here: held-out model variants, repeated trials, sensor noise and video (results/go2_eval.py, which runs
this loop); motor dynamics; the fall check ignores the clutter's height.
"""
import contextlib
import io
import json
import logging
import math
import os
import signal
import sys
import time
import warnings
from dataclasses import dataclass, field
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
GROUND_GAP = 0.05  # m: the scene's ground must lie within this below the robot's start (check_ground)
FALL_HOLD_S = 1.0  # keep simulating this long in damping mode after a fall, then stop
TRANSIENT_S = 1.0  # left out of each command segment's statistics
HEADING_HOLD_GAIN, HEADING_HOLD_MAX = 0.5, 1.0  # --heading-hold: legged_gym's heading command; Go2's yaw range
# ((vx, vy, wz), seconds): walk forward, sideways, turn, stop
DEFAULT_SCRIPT = (((0.5, 0.0, 0.0), 6.0), ((0.0, 0.4, 0.0), 5.0), ((0.0, 0.0, 0.8), 5.0), ((0.0, 0.0, 0.0), 4.0))
GO2_JOINTS = [f"{leg}_{part}_joint" for leg in ("FL", "FR", "RL", "RR") for part in ("hip", "thigh", "calf")]
OBS_TERM_DIMS = {"base_ang_vel": 3, "projected_gravity": 3, "command": 3,
                 "joint_pos": 12, "joint_vel": 12, "last_action": 12,
                 "gait_clock": 2}  # the controller's own clock: sin, cos of 2 pi gait_frequency t
REPO = Path(__file__).resolve().parent
EVAL_FLAGS = ("--variant", "--variants", "--trials", "--sensor-noise", "--record")  # results/go2_eval.py's own

# --terrain clutter: the training task's obstacles (envs.GO2_CLUTTER, same sizes and density), fixed to the
# floor over a disk around the start, none within CLUTTER_CLEAR of it; the layout is drawn from --seed.
CLUTTER = [("stick", 14, (0.010, 0.020), (0.10, 0.30)), ("ball", 10, (0.010, 0.020), (0.0, 0.0))]
CLUTTER_DENSITY, CLUTTER_RADIUS, CLUTTER_CLEAR = 24 / (math.pi * 2.5**2), 6.0, 0.5  # per m^2, m, m
# --terrain stairs: STAIRS_STEPS solid steps of --rise up, straight ahead (+x) of the start, then a platform;
# the first step's edge is 0.6-1.0 m ahead (drawn from --seed). steps_climbed = the highest step under the base.
# The platform is long enough that a robot which climbs at 0.5 m/s does not walk off its far edge within 10 s.
STAIRS_STEPS, STAIRS_TREAD, STAIRS_WIDTH, STAIRS_PLATFORM = 6, 0.3, 3.0, 4.0  # -, m, m, m


@dataclass
class Args:
    policy: str = str(REPO / "assets/go2/policy.pt")
    """exported policy (format flowcritic-policy/1): TorchScript with metadata.json, or .onnx with the same
    metadata (run with onnxruntime)"""
    export_onnx: str | None = None
    """write --policy (TorchScript) as ONNX to this new file, normaliser inside and the same metadata, then exit"""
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
    physics_hz: int = PHYSICS_HZ
    """physics and PD rate; a multiple of the policy's control rate"""
    terrain: Literal["flat", "clutter", "stairs"] = "flat"
    """added to the --xml scene: nothing, sticks and balls up to 4 cm high, or 6 steps up (see --rise)"""
    rise: float = 0.10
    """stairs: height of each step (m)"""
    seed: int = 0
    """terrain draw: the clutter layout, the distance to the stairs"""
    heading_hold: bool = False
    """close a heading loop around the policy from the IMU: the heading to hold starts at the first tick's and
    advances with the commanded yaw rate, and the yaw-rate command the policy sees is the commanded one plus
    0.5 x the heading error, clipped to +-HEADING_HOLD_MAX rad/s (legged_gym's heading command, as Go2Stairs
    trains, with the commanded rate fed forward); the statistics keep scoring the commanded rate"""


class DeployError(Exception):
    """Bad input: reported as one line on stderr, exit status 1."""


def parse_args(argv=None, cls=Args):
    """tyro's parser, with a parse error as one line (a DeployError) instead of tyro's box of help text."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = tyro.cli(cls, args=argv)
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
        elif cls is Args and (moved := [f for a in (sys.argv[1:] if argv is None else argv)
                                        if (f := a.split("=")[0].replace("_", "-")) in EVAL_FLAGS]):
            message = f"{moved[0]} is the evaluation harness's: run python results/go2_eval.py with the same flags"
        raise DeployError(message)
    sys.stderr.write(err.getvalue())
    return args


def check_numbers(args):
    """The numbers on the command line against their meaning."""
    if args.duration is not None and not 0 < args.duration <= 3600:
        raise DeployError(f"--duration must be in (0, 3600] seconds, got {args.duration}")
    if args.cmd is not None and not all(map(math.isfinite, args.cmd)):
        raise DeployError(f"--cmd must be three finite numbers (vx vy wz), got {' '.join(map(str, args.cmd))}")
    if not 1 <= args.physics_hz <= 20000:
        raise DeployError(f"--physics-hz must be a rate in [1, 20000] Hz, got {args.physics_hz}")
    if not (math.isfinite(args.rise) and 0 < args.rise <= 0.3):
        raise DeployError(f"--rise must be a step height in (0, 0.3] m, got {args.rise}")
    if not 0 <= args.seed < 2**31:
        raise DeployError(f"--seed must be in [0, 2^31), got {args.seed}")
    if args.terrain != "stairs" and args.rise != Args.rise:
        raise DeployError(f"--rise is the stairs' step height; add --terrain stairs (got --terrain {args.terrain})")


def check_files(args):
    """The policy and the scene exist; a window can open."""
    if not Path(args.policy).is_file():
        raise DeployError(f"policy file not found: {args.policy}")
    if not Path(args.xml).is_file():
        raise DeployError(f"cannot load MJCF {args.xml}: no such file")
    headless = sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if args.viewer and headless:
        raise DeployError("--viewer needs a display (DISPLAY or WAYLAND_DISPLAY); headless, use results/go2_eval.py "
                          "--record")


def check_args(args):
    """The command line against its meaning, before anything is loaded or opened."""
    check_numbers(args)
    if args.terrain == "flat" and args.seed != Args.seed:
        raise DeployError("--seed draws the clutter layout or the stairs' distance: flat ground has none "
                          "(the run is deterministic); add --terrain clutter or stairs")
    check_files(args)


# ----------------------------------------------------------------------------- the policy and its metadata
def load_torchscript(path):
    extra = {"metadata.json": ""}
    try:
        policy = torch.jit.load(path, map_location="cpu", _extra_files=extra)
    except Exception as e:
        raise DeployError(f"cannot load policy {path}: not a TorchScript file ({str(e).split('.')[0]})")
    try:
        policy = torch.jit.optimize_for_inference(torch.jit.freeze(policy.eval()))
    except Exception:
        pass  # an unfreezable module still runs, only a little slower
    return policy, extra["metadata.json"]


class OnnxPolicy:
    """An ONNX policy in onnxruntime, called as the TorchScript one is: a tensor [B, obs_dim] in, one out."""

    def __init__(self, path):
        try:
            import onnxruntime
        except ImportError:
            raise DeployError(f"--policy {path} is ONNX, which needs onnxruntime (pip install -r requirements.txt)")
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1  # as torch's 1 thread (run())
        try:
            self.session = onnxruntime.InferenceSession(path, options, providers=["CPUExecutionProvider"])
        except Exception as e:
            raise DeployError(f"cannot load policy {path}: not an ONNX model ({str(e).splitlines()[0][:200]})")
        self.input = self.session.get_inputs()[0].name
        self.metadata = self.session.get_modelmeta().custom_metadata_map.get("metadata.json", "")

    def __call__(self, obs):
        return torch.from_numpy(self.session.run(None, {self.input: obs.numpy()})[0])


def load_policy(path):
    """The policy (TorchScript or ONNX) and its metadata, checked against each other; the JIT warmed up."""
    if not Path(path).is_file():
        raise DeployError(f"policy file not found: {path}")
    if str(path).endswith(".onnx"):
        policy = OnnxPolicy(path)
        extra = {"metadata.json": policy.metadata}
    else:
        policy, text = load_torchscript(path)
        extra = {"metadata.json": text}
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


METADATA_LIMITS = {  # metadata field: (test, what the error says it must be), as envs.GO2_LIMITS for the same fields
    "kp": (lambda v: 0 < v < math.inf, "a finite number > 0"),
    "kd": (lambda v: 0 <= v < math.inf, "a finite number >= 0"),
    "action_scale": (lambda v: 0 < v < math.inf, "a finite number > 0"),
    "action_clip": (lambda v: v > 0, "a number > 0"),
    "control_dt": (lambda v: 0 < v < math.inf, "a finite number of seconds > 0"),
}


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
    # The PD law and the control rate: 1 / control_dt is the policy rate, a gain or scale of 0 or less no controller.
    for key, (ok, must) in METADATA_LIMITS.items():
        if not ok(float(meta[key])):  # float(): TypeError or ValueError on a non-number
            raise ValueError(f"{key} must be {must}, got {meta[key]!r}")
    if not np.all(np.isfinite(np.asarray(meta["default_joint_pos"], dtype=np.float64))):
        raise ValueError("default_joint_pos must be 12 finite numbers")
    if not np.all(np.asarray(meta["torque_limits"], dtype=np.float64) > 0):
        raise ValueError("torque_limits must be 12 numbers > 0 (N m)")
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


# ----------------------------------------------------------------------------- the robot, found by name
class Go2:
    """The robot as its controller sees it: joint encoders, IMU, joint torques, all found by name; and the
    simulator's ground truth (base height, base velocity) for the safety check and the summary."""

    def __init__(self, model, torque_limits):
        joints = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in GO2_JOINTS]
        if missing := [n for n, j in zip(GO2_JOINTS, joints) if j < 0]:
            raise DeployError(f"MJCF has no joint {', '.join(missing)} (a Go2 with Menagerie joint names is needed)")
        if any(model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE for j in joints):
            raise DeployError("MJCF: the Go2 leg joints must be hinge joints")
        self.qadr, self.dadr = model.jnt_qposadr[joints], model.jnt_dofadr[joints]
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

        # Actuators by the joint they drive (actuator_trnid), so their order in the MJCF does not matter; each
        # joint's torque limit is the lowest of the metadata's and the MJCF's (ctrlrange, forcerange, actfrcrange).
        by_joint = {}
        for a in range(model.nu):
            if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
                by_joint.setdefault(int(model.actuator_trnid[a, 0]), []).append(a)
        self.act, limits = [], np.array(torque_limits, dtype=np.float64)
        for i, (name, j) in enumerate(zip(GO2_JOINTS, joints)):
            if len(acts := by_joint.get(j, [])) != 1:
                raise DeployError(f"MJCF: joint {name} has {len(acts)} actuators, needs exactly one")
            a = acts[0]
            if (model.actuator_dyntype[a] != mujoco.mjtDyn.mjDYN_NONE
                    or model.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED
                    or model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE):
                raise DeployError(f"MJCF: actuator {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a)} on "
                                  f"{name} is not a torque motor (it is a position/velocity servo or has dynamics); "
                                  "the PD runs here, so <motor> actuators are needed")
            self.act.append(a)
            if model.actuator_ctrllimited[a]:
                lo, hi = model.actuator_gear[a, 0] * model.actuator_gainprm[a, 0] * model.actuator_ctrlrange[a]
                limits[i] = min(limits[i], hi, -lo)
            if model.actuator_forcelimited[a]:
                limits[i] = min(limits[i], model.actuator_gear[a, 0] * model.actuator_forcerange[a, 1])
            if model.jnt_actfrclimited[j]:
                limits[i] = min(limits[i], model.jnt_actfrcrange[j, 1])
        self.act, self.torque_limits = np.array(self.act), limits
        self.torque_to_ctrl = 1.0 / (model.actuator_gear[self.act, 0] * model.actuator_gainprm[self.act, 0])

        # IMU: the gyro and orientation sensors if the model has them, else the free joint (same rigid body).
        def sensor(name, kind):
            s = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
            return model.sensor_adr[s] if s >= 0 and model.sensor_type[s] == kind else None

        self.gyro_adr = sensor("imu_gyro", mujoco.mjtSensor.mjSENS_GYRO)
        self.quat_adr = sensor("imu_quat", mujoco.mjtSensor.mjSENS_FRAMEQUAT)
        self.has_imu = self.gyro_adr is not None and self.quat_adr is not None
        self.imu_source = "sensors imu_gyro/imu_quat" if self.has_imu else "free joint (no imu_gyro/imu_quat sensors)"

        def on_robot(body):
            while body != 0 and body != self.base:
                body = model.body_parentid[body]
            return body == self.base

        self.collision_geoms = [g for g in range(model.ngeom) if on_robot(model.geom_bodyid[g])
                                and (model.geom_contype[g] or model.geom_conaffinity[g])]
        self.hips = [model.jnt_bodyid[j] for name, j in zip(GO2_JOINTS, joints) if "hip" in name]
        calves = {model.jnt_bodyid[j] for name, j in zip(GO2_JOINTS, joints) if "calf" in name}
        self.feet = [g for g in self.collision_geoms if model.geom_bodyid[g] in calves
                     and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE]

    def encoders(self, data):
        return data.qpos[self.qadr], data.qvel[self.dadr]

    def imu(self, data):
        """Angular velocity in the IMU (body) frame and orientation quaternion (w, x, y, z); without IMU sensors
        the free joint's (its angular velocity is in the body frame already)."""
        if self.has_imu:
            return data.sensordata[self.gyro_adr:self.gyro_adr + 3], data.sensordata[self.quat_adr:self.quat_adr + 4]
        return data.qvel[self.base_dadr + 3:self.base_dadr + 6], data.qpos[self.base_qadr + 3:self.base_qadr + 7]

    def set_torques(self, data, tau):
        data.ctrl[self.act] = tau * self.torque_to_ctrl

    def base_height(self, data):
        return data.qpos[self.base_qadr + 2]

    def base_velocity(self, data):
        """Ground truth (vx, vy, wz) in the body frame; the free joint's linear velocity is in the world frame."""
        v_body = np.zeros(3)
        mujoco.mju_rotVecQuat(v_body, data.qvel[self.base_dadr:self.base_dadr + 3],
                              inverse_quat(data.qpos[self.base_qadr + 3:self.base_qadr + 7]))
        return np.array([v_body[0], v_body[1], data.qvel[self.base_dadr + 5]])

    def stand(self, model, data, default_q):
        """Home keyframe if any, joints at the default pose, at rest, lowest collision geom on the floor (z = 0)."""
        key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
        mujoco.mj_resetDataKeyframe(model, data, key) if key >= 0 else mujoco.mj_resetData(model, data)
        data.qpos[self.qadr], data.qvel[:] = default_q, 0
        mujoco.mj_forward(model, data)
        g = self.collision_geoms
        data.qpos[self.base_qadr + 2] -= np.min(data.geom_xpos[g, 2] - model.geom_rbound[g]) - 0.001
        mujoco.mj_forward(model, data)


# ----------------------------------------------------------------------------- the observation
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


class HeadingHold:
    """--heading-hold: the yaw-rate command plus HEADING_HOLD_GAIN x the heading error, clipped; the heading to
    hold starts at the first tick's yaw and advances with the commanded rate."""

    def __init__(self, control_dt):
        self.control_dt, self.heading = control_dt, None

    def __call__(self, command, quat):
        w, qx, qy, qz = quat
        yaw = math.atan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
        self.heading = yaw if self.heading is None else self.heading
        error = (self.heading - yaw + math.pi) % (2 * math.pi) - math.pi
        self.heading += command[2] * self.control_dt  # the next tick's
        command[2] = np.clip(command[2] + HEADING_HOLD_GAIN * error, -HEADING_HOLD_MAX, HEADING_HOLD_MAX)


# ----------------------------------------------------------------------------- the scene and the command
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


def check_ground(args, model, robot, default_q):
    """DeployError unless something the robot's feet collide with lies under it where it starts: robot.stand puts
    its lowest point 1 mm above z = 0, where the scene's floor is. A scene without one ran, the robot fell through
    the world and the run reported a fall, as if the policy had failed."""
    data = mujoco.MjData(model)
    robot.stand(model, data, default_q)
    g = robot.collision_geoms
    bottom = np.min(data.geom_xpos[g, 2] - model.geom_rbound[g])  # below every robot geom: the ray misses them
    start = np.array([*data.xpos[robot.base, :2], bottom])
    hit = np.array([-1], dtype=np.int32)
    dist = mujoco.mj_ray(model, data, start, np.array([0.0, 0.0, -1.0]), None, 1, -1, hit)
    feet = robot.feet or g
    h = int(hit[0])
    collides = h >= 0 and any(model.geom_contype[h] & model.geom_conaffinity[f]
                              or model.geom_contype[f] & model.geom_conaffinity[h] for f in feet)
    if not (collides and 0 <= dist <= GROUND_GAP):
        raise DeployError(f"MJCF {args.xml}: the scene has no ground under the robot (nothing its feet collide with "
                          f"within {GROUND_GAP * 100:g} cm below where it starts, at z = 0; add a floor)")


def height_on_stairs(robot, data, step_under, rise):
    """The base's height above the lowest tread under its four hips, for the fall check. Not the tread under
    the base's centre: walking up, with the centre just past a riser's edge and the hind hips still behind
    it, the base stands only (standing height - rise) above that tread, 0.10-0.15 m at a 15 cm rise."""
    return robot.base_height(data) - rise * min(step_under(x, y) for x, y in data.xpos[robot.hips, :2])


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


# ----------------------------------------------------------------------------- the control loop
class Extras:
    """What an evaluation (results/go2_eval.py) changes in a run; here nothing: the model as loaded, ideal
    motors, exact sensors, no video."""
    name = None  # the model variant, shown in the header
    kp = kd = strength = 1.0  # factors on the PD gains, and on the torque the motors realise of the PD's
    latency = 0.0  # control periods before a new joint target acts

    def edit_model(self, model, robot):
        pass

    def sense(self, frame):  # an observation frame as the sensors deliver it
        return frame

    def start(self, model, robot, on_stairs, control_dt):
        pass

    def after_tick(self, data, tick):
        pass

    def close(self):
        pass


class Controller:
    """The robot's controller: sensors -> observation (with its frame history) at the control rate; the
    policy's action -> joint targets; the PD from targets to torques at the physics rate."""

    def __init__(self, args, meta, robot, extras, decimation):
        self.meta, self.robot, self.sense = meta, robot, extras.sense
        self.control_dt = float(meta["control_dt"])
        self.kp, self.kd = float(meta["kp"]) * extras.kp, float(meta["kd"]) * extras.kd
        self.strength, self.delay = extras.strength, round(extras.latency * decimation)  # delay: physics steps
        self.default_q = np.asarray(meta["default_joint_pos"], dtype=np.float64)
        self.action_scale, self.action_clip = float(meta["action_scale"]), float(meta["action_clip"])
        self.clamp_targets = args.clamp_targets or bool(meta.get("clamp_targets_to_joint_range", False))
        self.heading_hold = HeadingHold(self.control_dt) if args.heading_hold else None
        self.q_target = self.q_target_prev = self.default_q.copy()
        self.last_action = np.zeros(len(GO2_JOINTS))
        self.past = None  # the previous observation frames, newest first (metadata obs_history - 1 of them)

    def observe(self, tick, gyro, quat, command, q, qdot):
        """The policy's input: this tick's frame (--heading-hold steering its yaw-rate command), then the past ones."""
        if self.heading_hold:
            self.heading_hold(command, quat)
        frame = self.sense(observation(self.meta, gyro, quat, command, q, qdot, self.last_action,
                                       tick * self.control_dt))
        self.past = [frame] * (self.meta.get("obs_history", 1) - 1) if self.past is None else self.past
        obs = np.concatenate([frame, *self.past])
        self.past = [frame, *self.past[:-1]] if self.past else self.past
        return obs

    def set_targets(self, action):
        """Joint targets from the policy's action; False (the targets kept) if it is not finite."""
        if not np.all(np.isfinite(action)):
            return False
        self.last_action = np.clip(action, -self.action_clip, self.action_clip)
        self.q_target_prev, self.q_target = self.q_target, self.default_q + self.action_scale * self.last_action
        if self.clamp_targets:
            self.q_target = np.clip(self.q_target, self.robot.q_low, self.robot.q_high)
        return True

    def pd(self, q, qdot, sub):
        """The torque at physics step `sub` of the control period; a latency keeps the previous target a while."""
        target = self.q_target_prev if sub < self.delay else self.q_target
        return self.strength * (self.kp * (target - q) - self.kd * qdot)


@dataclass
class Log:
    """What a run records for its summary."""
    fall: str | None = None  # why the robot counts as fallen (damping mode from then on)
    fall_tick: int | None = None
    steps_climbed: int = 0
    ticks: list = field(default_factory=list)  # control ticks, and the base velocity (ground truth) at each
    vel: list = field(default_factory=list)
    torque_peak: float = 0.0  # |PD torque| / limit before the clip, after TRANSIENT_S and until a fall
    torque_at_limit: int = 0
    torque_steps: int = 0
    inference_ms: list = field(default_factory=list)
    tick_ms: list = field(default_factory=list)
    overruns: int = 0
    sim_s: float = 0.0
    wall_s: float = 0.0

    def check_fall(self, data, quat, height, tick):
        roll, pitch = roll_pitch(quat)
        if data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number:
            self.fall = "the simulation became unstable"
        elif abs(roll) > ROLL_LIMIT or abs(pitch) > PITCH_LIMIT:
            self.fall = f"roll {roll:+.2f} / pitch {pitch:+.2f} rad beyond limits"
        elif height < MIN_BASE_HEIGHT:
            self.fall = f"base height {height:.3f} m < {MIN_BASE_HEIGHT} m"
        self.fall_tick = tick if self.fall else None

    def add_torque(self, tau, limits):
        ratio = float(np.max(np.abs(tau) / limits))
        self.torque_peak = max(self.torque_peak, ratio)
        self.torque_at_limit += ratio >= 1
        self.torque_steps += 1


def simulate(args, policy, meta, seed=0, quiet=False, extras=None):
    """One run of the control loop on the --xml scene with --terrain (drawn from seed); the summary dict."""
    extras = extras or Extras()
    model, step_under = build_scene(args, seed)
    robot = Go2(model, meta["torque_limits"])
    extras.edit_model(model, robot)
    data = mujoco.MjData(model)
    check_ground(args, model, robot, np.asarray(meta["default_joint_pos"], dtype=np.float64))
    control_dt = float(meta["control_dt"])
    decimation = round(control_dt * args.physics_hz)
    if decimation < 1 or abs(decimation / args.physics_hz - control_dt) > 1e-9:
        raise DeployError(f"--physics-hz {args.physics_hz} is not a multiple of the policy rate {1 / control_dt:g} Hz")
    model.opt.timestep = 1.0 / args.physics_hz
    segments = command_schedule(args, control_dt)
    ctrl, log = Controller(args, meta, robot, extras, decimation), Log()
    realtime = args.realtime or args.viewer
    viewer = open_viewer(model, data) if args.viewer else None
    extras.start(model, robot, step_under is not None, control_dt)
    if not quiet:
        print_header(args, meta, robot, extras.name, ctrl, realtime)
    robot.stand(model, data, ctrl.default_q)
    if realtime:
        lock_memory()
    t_start = t_period0 = time.perf_counter()
    try:
        for tick in range(segments[-1][2]):
            t_tick = time.perf_counter()
            command = np.array(next(cmd for cmd, _, end in segments if tick < end), dtype=np.float64)
            for sub in range(decimation):
                mujoco.mj_step1(model, data)  # kinematics and sensors of the current state
                q, qdot = robot.encoders(data)
                if sub == 0:  # control tick: IMU + encoders -> observation -> policy -> joint targets
                    gyro, quat = robot.imu(data)
                    x, y = data.qpos[robot.base_qadr:robot.base_qadr + 2]
                    height = (height_on_stairs(robot, data, step_under, args.rise) if step_under
                              else robot.base_height(data))
                    if log.fall is None:
                        log.check_fall(data, quat, height, tick)
                    if log.fall is None:
                        log.steps_climbed = max(log.steps_climbed, step_under(x, y) if step_under else 0)
                        obs = ctrl.observe(tick, gyro, quat, command, q, qdot)
                        t0 = time.perf_counter()
                        with torch.inference_mode():
                            action = policy(torch.from_numpy(obs).unsqueeze(0))[0].numpy()
                        log.inference_ms.append(1e3 * (time.perf_counter() - t0))
                        if not ctrl.set_targets(action):
                            log.fall, log.fall_tick = "policy output is not finite", tick
                    log.ticks.append(tick)
                    log.vel.append(robot.base_velocity(data))
                if log.fall is None:
                    tau = ctrl.pd(q, qdot, sub)
                    if tick * control_dt >= TRANSIENT_S:  # after the start-up transient
                        log.add_torque(tau, robot.torque_limits)
                else:  # damping mode
                    tau = -DAMPING_KD * qdot
                robot.set_torques(data, np.clip(tau, -robot.torque_limits, robot.torque_limits))
                mujoco.mj_step2(model, data)

            extras.after_tick(data, tick)
            if viewer is not None:
                if not viewer.is_running():
                    break
                viewer.sync()
            log.tick_ms.append(1e3 * (time.perf_counter() - t_tick))
            if realtime:  # sleep to the period's end; after an overrun the next period starts now, not rushed
                slack = t_period0 + (tick + 1) * control_dt - time.perf_counter()
                if slack > 0:
                    time.sleep(slack)
                else:
                    log.overruns += 1
                    t_period0 -= slack
            if log.fall_tick is not None and tick - log.fall_tick >= round(FALL_HOLD_S / control_dt):
                break
    except KeyboardInterrupt:
        print("interrupted")
    finally:
        extras.close()
        if viewer is not None:
            viewer.close()
    log.sim_s, log.wall_s = float(data.time), time.perf_counter() - t_start
    return summarise(args, log, segments, control_dt, step_under is not None, realtime, quiet)


def lock_memory():
    """mlockall, as real-time control loops do: pages of a process that sleeps between periods may
    otherwise be reclaimed and fault back in mid-period. Best effort (needs the privilege)."""
    import ctypes
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).mlockall(1 | 2)  # MCL_CURRENT | MCL_FUTURE


def open_viewer(model, data):
    try:
        return mujoco.viewer.launch_passive(model, data)
    except Exception as e:
        raise DeployError(f"--viewer cannot open a window: {str(e).splitlines()[0]}")


# ----------------------------------------------------------------------------- the summary
def print_header(args, meta, robot, variant, ctrl, realtime):
    print(f"policy  {args.policy}  (env {meta.get('env')}, critic {meta.get('critic')}, "
          f"step {meta.get('global_step')}, obs {meta['obs_dim']}, act {meta['act_dim']})")
    print(f"model   {args.xml}  (IMU from {robot.imu_source}); terrain {args.terrain}"
          + (f", rise {args.rise:g} m" if args.terrain == "stairs" else "")
          + (f"; variant {variant}" if variant else ""))
    print(f"rates   physics/PD {args.physics_hz} Hz, policy {1 / ctrl.control_dt:g} Hz; "
          f"kp {ctrl.kp:g}, kd {ctrl.kd:g}, "
          f"action scale {ctrl.action_scale:g}; {'real time' if realtime else 'as fast as possible'}"
          + ("; heading loop on the yaw rate" if args.heading_hold else ""))
    print(f"limits  torque hip/thigh/calf {'/'.join(f'{t:g}' for t in robot.torque_limits[:3])} N*m; "
          f"fall at |roll| > {ROLL_LIMIT:g} or |pitch| > {PITCH_LIMIT:g} rad or base < {MIN_BASE_HEIGHT:g} m")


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


def summarise(args, log, segments, control_dt, on_stairs, realtime, quiet):
    """The run's summary dict (the JSON line); printed as text unless quiet."""
    p50, p99 = np.percentile(log.inference_ms, [50, 99]) if log.inference_ms else (None, None)
    rows = segment_stats(segments, np.array(log.ticks), np.array(log.vel).reshape(-1, 3), control_dt)
    if not quiet:
        print_table(rows)
        fall = "no" if log.fall is None else f"yes at {log.fall_tick * control_dt:.2f} s, {log.fall}; then damping mode"
        print(f"fall: {fall}")
        if on_stairs:
            print(f"stairs: climbed {log.steps_climbed} of {STAIRS_STEPS} steps of {args.rise:g} m")
        if log.torque_steps:
            print(f"torques after the first {TRANSIENT_S:g} s: peak {log.torque_peak:.2f} of the limit "
                  f"(before the clip); at the limit in {log.torque_at_limit / log.torque_steps:.1%} of physics steps")
        if log.inference_ms:
            print(f"policy inference: p50 {p50:.3f} ms, p99 {p99:.3f} ms over {len(log.inference_ms)} calls")
        print(f"simulated {log.sim_s:.2f} s in {log.wall_s:.2f} s wall"
              + (f"; {log.overruns} overruns of the {1e3 * control_dt:g} ms control period" if realtime
                 else " (not paced)")
              + f"; work per control period p50 {np.median(log.tick_ms):.2f} ms, max {np.max(log.tick_ms):.2f} ms")
    measured = log.torque_steps > 0  # else nothing after the transient: None
    result = {"fell": log.fall is not None, "sim_s": round(log.sim_s, 4), "terrain": args.terrain,
              "segments": [{k: r[k] for k in ("cmd", "vel", "abs_err")} for r in rows],
              "inference_ms_p50": None if p50 is None else round(float(p50), 4),
              "inference_ms_p99": None if p99 is None else round(float(p99), 4), "overruns": log.overruns,
              "torque_peak": round(log.torque_peak, 4) if measured else None,
              "torque_at_limit": round(log.torque_at_limit / log.torque_steps, 4) if measured else None}
    if on_stairs:
        result["steps_climbed"] = log.steps_climbed
    if args.heading_hold:
        result["heading_hold"] = True
    return json_safe(result)


def json_safe(x):
    """NaN and inf as null: json.dumps would write NaN, which is not JSON."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    return x


class EagerPolicy(torch.nn.Module):
    """A TorchScript policy rebuilt from its tensors as plain torch modules, for torch.onnx's exporter (which takes
    no TorchScript): clamp((obs - mean) / sqrt(var + 1e-8), -clip, clip), then the Tanh MLP of the actor's mean."""

    def __init__(self, scripted):
        super().__init__()
        sd = {k: v.detach().clone() for k, v in scripted.state_dict().items()}
        self.register_buffer("mean", sd["obs_norm.mean"])
        self.register_buffer("var", sd["obs_norm.var"])
        self.clip = float(scripted.obs_norm.clip)
        n = len([k for k in sd if k.startswith("actor_mean.") and k.endswith(".weight")])
        layers = []
        for i in range(n):
            w, b = sd[f"actor_mean.{2 * i}.weight"], sd[f"actor_mean.{2 * i}.bias"]
            lin = torch.nn.Linear(w.shape[1], w.shape[0])
            lin.weight.data, lin.bias.data = w, b
            layers += [lin] + ([torch.nn.Tanh()] if i < n - 1 else [])
        self.net = torch.nn.Sequential(*layers)

    def forward(self, obs):
        return self.net(torch.clamp((obs - self.mean) / torch.sqrt(self.var + 1e-8), -self.clip, self.clip))


def export_onnx(src, dst):
    """--export-onnx: --policy as ONNX (opset 18, dynamic batch), its metadata.json in the model's metadata;
    refused if the rebuilt module does not reproduce the TorchScript one's actions, or if dst exists."""
    if not str(dst).endswith(".onnx"):
        raise DeployError(f"--export-onnx {dst}: name it *.onnx (--policy tells the formats apart by that)")
    if os.path.exists(dst):
        raise DeployError(f"--export-onnx {dst} exists; it is not overwritten")
    if str(src).endswith(".onnx"):
        raise DeployError("--export-onnx converts a TorchScript --policy; this one is ONNX already")
    folder = os.path.dirname(os.path.abspath(dst))
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        raise DeployError(f"--export-onnx {dst}: {folder} is not a writable folder")
    policy, meta = load_policy(src)
    scripted = torch.jit.load(src, map_location="cpu")
    try:
        eager = EagerPolicy(scripted).eval()
    except (KeyError, AttributeError) as e:
        raise DeployError(f"policy {src} is not the normaliser + Tanh MLP that --export-onnx rebuilds (no {e})")
    x = torch.randn(256, meta["obs_dim"], generator=torch.Generator().manual_seed(0)) * 2
    with torch.inference_mode():
        gap = (eager(x) - scripted(x)).abs().max().item()
    if not gap <= 1e-5:
        raise DeployError(f"policy {src}: the rebuilt module is {gap:.2g} off the TorchScript one; not exported")
    import onnx

    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # its notes on optional torchvision ops
        program = torch.onnx.export(eager, (x[:1],), dynamo=True, opset_version=18, input_names=["obs"],
                                    output_names=["action"], dynamic_shapes={"obs": {0: torch.export.Dim("batch")}})
    model = program.model_proto
    onnx.helper.set_model_props(model, {"metadata.json": json.dumps(meta)})
    tmp = f"{dst}.tmp{os.getpid()}"
    try:
        onnx.save(model, tmp)
        os.replace(tmp, dst)  # a whole file or none
    except OSError as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise DeployError(f"--export-onnx {dst}: {e.strerror or e}")
    onnx_actions = OnnxPolicy(dst)(x)
    print(f"wrote {dst}: ONNX opset 18, max |action - TorchScript's| {(onnx_actions - scripted(x)).abs().max().item():.2g} "
          f"over 256 observations")


def run(args):
    if args.export_onnx is not None:
        return export_onnx(args.policy, args.export_onnx)
    check_args(args)
    torch.set_num_threads(1)
    policy, meta = load_policy(args.policy)
    result = simulate(args, policy, meta, args.seed)
    print(json.dumps(result, allow_nan=False))
    return result


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # piped into `head`: end quietly, as Unix tools do
    try:
        run(parse_args())
    except DeployError as e:
        sys.exit(f"error: {e}")
