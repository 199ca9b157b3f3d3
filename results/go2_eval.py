"""Evaluation harness around go2_deploy.py's control loop: held-out model variants, trials, sensor noise, video.

    python results/go2_eval.py --variants                      # one table: the script on every held-out model variant
    python results/go2_eval.py --terrain clutter --cmd 0.5 0 0 --trials 20   # one table: 20 clutter layouts
    python results/go2_eval.py --variants --sensor-noise --trials 10         # each variant 10 times, noisy sensors
    python results/go2_eval.py --variant middle                # one run on one variant, as go2_deploy.py prints it
    MUJOCO_GL=egl python results/go2_eval.py --record go2.mp4  # offscreen video (needs imageio-ffmpeg)

It takes every go2_deploy.py flag, with the same meaning, and runs go2_deploy.simulate. A model variant
(--variant, --variants) edits the loaded model (VARIANTS) and the motors (torque strength, gain errors,
actuation latency). Sensor noise is off unless --sensor-noise (the training env's IMU and encoder noise, drawn
from --seed). One run prints as go2_deploy.py does; several (--variants, --trials > 1) print one table, a row
per run with its torque peak and mean |error| per command segment, the one-axis segments tracked within BARS,
and one JSON line, the list of the runs' summaries. Not modelled: motor dynamics beyond those.
"""
import json
import os
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import go2_deploy  # noqa: E402
from go2_deploy import STAIRS_STEPS, TRANSIENT_S, DeployError  # noqa: E402

# The README's transfer bars: a segment commanding one axis (vx, vy, wz) tracks it if that axis's mean |error|
# stays within its bar (m/s, m/s, rad/s) and the run did not fall.
BARS = (0.1, 0.1, 0.15)
# --sensor-noise: legged_gym's noise_scales, uniform in +-this (raw units) times the term's obs scale, as the
# training env draws it (envs.GO2_OBS_NOISE; a test checks they agree); the other terms are noise-free.
SENSOR_NOISE = {"base_ang_vel": 0.2, "projected_gravity": 0.05, "joint_pos": 0.01, "joint_vel": 1.5}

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
# JSON edits (--variant '{...}'): key -> (numbers it takes, lowest, highest); "cone", "foot" and "body" apart.
VARIANT_NUMBERS = {"damping": (1, 0, 100), "frictionloss": (1, 0, 100), "armature": (1, 0, 10),
                   "impratio": (1, 1e-3, 1e4), "friction": (1, 0, 10), "added_mass": (1, -5, 20), "com": (3, -0.5, 0.5),
                   "strength": (1, 0.05, 10), "kp": (1, 0.05, 10), "kd": (1, 0, 10), "latency": (1, 0, 1)}
# per geom attribute: how many numbers (1: one number; k > 1: a list of 1..k), lowest, highest; condim and
# priority are integers, condim one of MuJoCo's 1, 3, 4, 6
VARIANT_GEOM = {"condim": (1, 1, 6), "priority": (1, -10, 10), "margin": (1, 0, 1), "friction": (3, 0, 10),
                "solref": (2, -1e4, 1e4), "solimp": (5, 0, 1e3)}


@dataclass
class Args(go2_deploy.Args):
    seed: int = 0
    """terrain draw: the clutter layout, the distance to the stairs; with --sensor-noise, the noise too"""
    trials: int = 1
    """runs with seeds --seed .. --seed + trials - 1, summarised in one table"""
    variant: str | None = None
    """run on this held-out model variant (VARIANTS in results/go2_eval.py) of --xml, or on edits given as a JSON
    object with VARIANTS' keys, e.g. '{"damping": 2.0, "foot": {"condim": 6}}'"""
    variants: bool = False
    """run on every held-out model variant and print one table"""
    sensor_noise: bool = False
    """add the training env's IMU and encoder noise to every observation frame (SENSOR_NOISE), drawn from --seed:
    on flat ground, --trials then repeats a run of one model with other noise (without it a flat run is
    deterministic)"""
    record: str | None = None
    """write an mp4 of the run to this new file (needs imageio-ffmpeg and an OpenGL backend, e.g. MUJOCO_GL=egl)"""


def check_args(args):
    """go2_deploy's checks, and the harness's, before anything is loaded, opened or written."""
    go2_deploy.check_numbers(args)
    if args.export_onnx is not None:
        raise DeployError("--export-onnx is go2_deploy.py's: python go2_deploy.py --policy P --export-onnx OUT")
    if not 1 <= args.trials <= 10000:
        raise DeployError(f"--trials must be in [1, 10000], got {args.trials}")
    if args.terrain == "flat" and not args.sensor_noise and (args.seed != Args.seed or args.trials > 1):
        raise DeployError("--seed and --trials draw clutter layouts and stairs distances: flat ground has none "
                          "(the run is deterministic); add --terrain clutter or stairs, or --sensor-noise")
    if args.variant is not None:
        variant_edits(args.variant)
    if args.variants and args.variant is not None:
        raise DeployError("--variants runs every variant; leave out --variant")
    if (args.variants or args.trials > 1) and (args.viewer or args.record):
        raise DeployError("--viewer and --record show one run; leave out --variants and --trials")
    go2_deploy.check_files(args)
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


# ----------------------------------------------------------------------------- held-out model variants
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


def apply_variant(model, robot, variant):
    """Edit the model to a VARIANTS entry (its motor factors act in the loop, through Evaluation)."""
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


def sensor_noise_scale(meta):
    """Per observation column of one frame: the half-width of its uniform noise (SENSOR_NOISE x the term's scale)."""
    return np.concatenate([SENSOR_NOISE.get(t["name"], 0.0) * np.asarray(t["scale"], dtype=np.float64)
                           for t in meta["obs_terms"]])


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


class Evaluation(go2_deploy.Extras):
    """One run's changes to the loop: a model variant (the model and the motors), sensor noise, a video."""

    def __init__(self, args, meta, variant_name, seed):
        self.name, self.variant = variant_name, variant_edits(variant_name) if variant_name else {}
        self.kp, self.kd = self.variant.get("kp", 1.0), self.variant.get("kd", 1.0)
        self.strength, self.latency = self.variant.get("strength", 1.0), self.variant.get("latency", 0.0)
        self.noise = sensor_noise_scale(meta) if args.sensor_noise else None
        self.noise_rng = np.random.default_rng([seed, 1])  # its own stream: the terrain's draws stay as without noise
        self.record, self.writer = args.record, None

    def edit_model(self, model, robot):
        apply_variant(model, robot, self.variant)

    def sense(self, frame):
        if self.noise is None:
            return frame
        return (frame + self.noise_rng.uniform(-1, 1, frame.shape) * self.noise).astype(frame.dtype)

    def start(self, model, robot, on_stairs, control_dt):
        if not self.record:
            return
        self.frame_every = max(1, round(1 / (30 * control_dt)))
        self.writer, self.renderer = open_recorder(model, self.record, fps=1 / (self.frame_every * control_dt))
        self.camera = mujoco.MjvCamera()
        self.camera.type, self.camera.trackbodyid = mujoco.mjtCamera.mjCAMERA_TRACKING, robot.base
        # from behind and above; on stairs from the side, where the feet meet the risers
        self.camera.distance, self.camera.elevation, self.camera.azimuth = \
            (1.3, -5.0, 90.0) if on_stairs else (1.6, -20.0, 135.0)

    def after_tick(self, data, tick):
        if self.writer is not None and tick % self.frame_every == 0:
            self.renderer.update_scene(data, self.camera)
            self.writer.append_data(self.renderer.render())

    def close(self):
        if self.writer is not None:
            self.writer.close()
            self.renderer.close()


# ----------------------------------------------------------------------------- the table of runs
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
    policy, meta = go2_deploy.load_policy(args.policy)
    names = list(VARIANTS) if args.variants else [args.variant]
    seeds = range(args.seed, args.seed + args.trials)
    simulate = lambda name, seed, quiet: go2_deploy.simulate(  # noqa: E731
        args, policy, meta, seed, quiet, Evaluation(args, meta, name, seed))
    if len(names) == 1 and len(seeds) == 1:
        result = simulate(names[0], args.seed, quiet=False)
        print(json.dumps(result, allow_nan=False))
        return result
    runs = [(name or "as_loaded", seed, simulate(name, seed, quiet=True)) for name in names for seed in seeds]
    print(f"policy  {args.policy}  (step {meta.get('global_step')}); model {args.xml}")
    print_runs_table([(name if name in VARIANTS else "custom", seed, r) for name, seed, r in runs], args)
    results = [{"variant": name, "seed": seed, **r} for name, seed, r in runs]
    print(json.dumps(results, allow_nan=False))
    return results


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # piped into `head`: end quietly, as Unix tools do
    try:
        run(go2_deploy.parse_args(cls=Args))
    except DeployError as e:
        sys.exit(f"error: {e}")
