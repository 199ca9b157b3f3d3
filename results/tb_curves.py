"""Training curves of a few runs from their TensorBoard logs, against env steps and against wall-clock minutes.

    python results/tb_curves.py runs/go2c_eq_flow runs/go2c_eq_mse --labels FlowCritic PPO \
        --out results/go2_flow_vs_ppo.png

One column per tag (--tags; by default the evaluation return and the Go2 tasks' tracking terms and clutter level,
those of them that the runs log), two rows: against env steps, then against minutes since the run's first logged
point (TensorBoard's wall time of each point; a resumed run's pause shows as a jump). Needs tensorboard and
matplotlib (requirements.txt).

--out is the file written: without an extension it gets matplotlib's (.png), and an existing one is never
overwritten. An event file that ends in a partial record or holds a damaged one (TensorBoard reads up to it
without a word) gets a warning line: the figure then lacks that file's later points.
"""
import argparse
import glob
import os
import sys

from grid import OneLineParser  # one-line errors without importing torch or mujoco

TAGS = ("eval/episodic_return", "rewards/tracking_lin_vel", "rewards/tracking_ang_vel", "env/clutter_level")


def damage(path):
    """Why TensorBoard's reader stops before the end of an event file (a partial or corrupt record), or None."""
    from tensorboard.compat.tensorflow_stub import errors
    from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import PyRecordReader_New
    reader, n = PyRecordReader_New(path), 0
    while True:
        try:
            reader.GetNext()  # checks each record's length and both checksums, as the accumulator's reader
        except errors.OutOfRangeError:  # the end, at a record boundary
            return None
        except errors.DataLossError as e:
            return f"record {n + 1} is {'cut short' if 'truncated' in e.message else 'corrupt (checksum)'}"
        n += 1


def scalars(run, tags):
    """{tag: (steps, minutes, values)} from every event file in the run folder, in step order; a warning line
    for each file that cannot be read to its end."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    points = {t: {} for t in tags}
    for path in sorted(glob.glob(os.path.join(run, "events.out.tfevents.*"))):
        why = damage(path)
        if why:
            print(f"warning: {path}: {why}; its points after that are not drawn", file=sys.stderr)
        acc = EventAccumulator(path, size_guidance={"scalars": 0})
        acc.Reload()
        for t in tags:
            if t in acc.Tags()["scalars"]:
                points[t].update({e.step: (e.wall_time, e.value) for e in acc.Scalars(t)})
    t0 = min((w for p in points.values() for w, _ in p.values()), default=0.0)
    return {t: (sorted(p), [(p[s][0] - t0) / 60 for s in sorted(p)], [p[s][1] for s in sorted(p)])
            for t, p in points.items() if p}


def main():
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run folders (each holding events.out.tfevents.*)")
    p.add_argument("--labels", nargs="+", help="one per run (default: the folder names)")
    p.add_argument("--tags", nargs="+", help=f"TensorBoard scalars to draw (default: those of {', '.join(TAGS)} "
                                            "that the runs log)")
    p.add_argument("--out", required=True, help="the figure (.png); an existing file is not overwritten")
    args = p.parse_args()
    labels = args.labels or [os.path.basename(os.path.normpath(r)) for r in args.runs]
    missing = [r for r in args.runs if not glob.glob(os.path.join(r, "events.out.tfevents.*"))]
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.backend_bases import FigureCanvasBase
    ext = os.path.splitext(args.out)[1][1:].lower()
    if not ext:  # savefig would add its default extension: check and report that file
        args.out += "." + matplotlib.rcParams["savefig.format"]
    elif ext not in FigureCanvasBase.get_supported_filetypes():
        sys.exit(f"error: --out {args.out}: matplotlib cannot write .{ext} "
                 f"(it writes {', '.join(sorted(FigureCanvasBase.get_supported_filetypes()))})")
    if os.path.exists(args.out):
        sys.exit(f"error: {args.out} exists; name another --out")
    if not os.path.isdir(os.path.dirname(os.path.abspath(args.out))):
        sys.exit(f"error: no folder for {args.out}")
    if missing:
        sys.exit(f"error: no TensorBoard log in {missing[0]}")
    if len(labels) != len(args.runs):
        sys.exit(f"error: {len(labels)} labels for {len(args.runs)} runs")
    data = [scalars(r, args.tags or TAGS) for r in args.runs]
    absent = [t for t in args.tags or () if not any(t in d for d in data)]
    if absent:
        sys.exit(f"error: no run logs the tag {absent[0]!r}")
    args.tags = [t for t in args.tags or TAGS if any(t in d for d in data)]
    if not args.tags:
        sys.exit(f"error: the runs log none of {', '.join(TAGS)}; name some with --tags")
    fig, axes = plt.subplots(2, len(args.tags), figsize=(4 * len(args.tags), 6), squeeze=False)
    for j, tag in enumerate(args.tags):
        for label, d in zip(labels, data):
            if tag in d:
                steps, minutes, values = d[tag]
                axes[0][j].plot([s / 1e6 for s in steps], values, label=label)
                axes[1][j].plot(minutes, values, label=label)
        axes[0][j].set_title(tag, fontsize=9)
        axes[0][j].set_xlabel("env steps (M)")
        axes[1][j].set_xlabel("wall-clock minutes")
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
