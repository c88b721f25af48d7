"""What a run shows: the plan and its updates in the Rerun recording, PNG plots, and the
merged recording of every process.

The launcher observes the bus: the offline plan and every online update (joint curves
and the 3D hand path), estimates and measurements, torque commands, and the timeline of
Kalman and trajectory updates (as Fig. 6.13). Plots follow the thesis' figures: joint
position / velocity / acceleration per segment (Figs. 6.2-6.4, 6.7-6.12, offline vs
updated), finger joints (Figs. 6.5-6.6), update timeline (6.13), and the estimate error
against the sim's truth over time (``launcher.estimate_plot``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import rerun as rr  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from common.recording import Recorder, merge_recordings, verify_recording  # noqa: E402
from launcher.estimate_plot import (  # noqa: E402
    estimate_error_series_of,
    log_estimate_errors,
    write_estimate_error_plot,
)
from launcher.observer import Observer  # noqa: E402
from models.robot import Robot  # noqa: E402
from models.trajectory import Segment  # noqa: E402
from schemas.planning import BSplineSegment  # noqa: E402

log = logging.getLogger(__name__)

ROBOT_SEGMENTS = ("approach", "grasp", "retreat")


def sample_segments(segments: list[BSplineSegment], period: float = 0.01
                    ) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """name -> (t, position, velocity, acceleration) sampled every ``period`` [s], each
    value array (len(t), channels) (vectorised: ``Segment.sample``)."""
    out = {}
    for seg in segments:
        poly = Segment.from_message(seg)
        ts = np.arange(poly.t_start, poly.t_end + 1e-9, period)
        out[seg.name] = (ts, *(np.asarray(v).T for v in poly.sample(ts)))
    return out


def log_trajectory(rec: Recorder, robot: Robot, segments: list[BSplineSegment],
                   label: str) -> None:
    """Joint curves and the 3D hand path of a plan or update under ``plan/<label>``."""
    if not rec.enabled:
        return
    sampled = sample_segments(segments, 0.02)
    path = []
    for name in ROBOT_SEGMENTS:
        if name not in sampled:
            continue
        ts, q, _, _ = sampled[name]
        for t, qk in zip(ts, q, strict=True):
            rec.time(float(t))
            rec.scalars(f"plots/plan/{label}/q", qk)
            path.append(robot.fk(qk, "hand")[:3, 3])
    if "fingers" in sampled:
        ts, qh, _, _ = sampled["fingers"]
        for t, qk in zip(ts, qh, strict=True):
            rec.time(float(t))
            rec.scalars(f"plots/plan/{label}/q_h", qk)
    if path:
        rec.log(f"world/plan/{label}/hand_path", rr.LineStrips3D([np.array(path)]), static=True)


def write_plots(out_dir: Path, plans: list[tuple[str, list[BSplineSegment]]],
                events: dict[str, list[float]]) -> list[Path]:
    """PNG plots of the run; ``plans`` is [(label, segments)], offline first."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    sampled = [(label, sample_segments(segs)) for label, segs in plans]
    n_updates = sum(label != "offline" for label, _ in sampled)
    colours = plt.get_cmap("viridis")(np.linspace(0.0, 0.9, max(n_updates, 1)))
    for k, (what, unit) in enumerate((("position", "rad"), ("velocity", "rad/s"),
                                      ("acceleration", "rad/s^2"))):
        fig, axes = plt.subplots(7, 1, figsize=(9, 12), sharex=True)
        for j, ax in enumerate(axes):
            # one artist per plan kind and axis (a run has ~50 updates): the offline
            # plan solid, the updates dashed, coloured early (dark) to late (yellow)
            offline, updates, update_colours = [], [], []
            n_seen = 0  # updates so far, for their colour
            for label, data in sampled:
                for name in ROBOT_SEGMENTS:
                    if name in data:
                        t, *vals = data[name]
                        line = np.column_stack([t, vals[k][:, j]])
                        if label == "offline":
                            offline.append(line)
                        else:
                            updates.append(line)
                            update_colours.append(colours[n_seen])
                n_seen += label != "offline"
            if updates:
                ax.add_collection(LineCollection(
                    updates, linestyles="--", linewidths=1.0, colors=update_colours,
                    label=f"online updates ({n_updates})" if j == 0 else None))
            if offline:
                ax.add_collection(LineCollection(offline, colors="k", linewidths=1.2,
                                                 label="offline" if j == 0 else None))
            ax.autoscale_view()
            ax.set_ylabel(f"q{j + 1} [{unit}]" if k == 0 else f"{j + 1} [{unit}]")
            ax.grid(alpha=0.3)
        axes[0].legend(loc="upper right", fontsize=7)
        axes[-1].set_xlabel("sim time [s]")
        fig.suptitle(f"robot joint {what}: offline plan (solid) and online updates (dashed)")
        fig.tight_layout()
        path = out_dir / f"joint_{what}.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        written.append(path)
    if sampled and "fingers" in sampled[0][1]:
        t, q, _, _ = sampled[0][1]["fingers"]
        fig, ax = plt.subplots(figsize=(8, 4))
        for j in (1, 2, 5, 6):
            ax.plot(t, np.rad2deg(q[:, j]), label=f"q_h{j + 1}")
        ax.set_xlabel("sim time [s]")
        ax.set_ylabel("finger joint [deg]")
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = out_dir / "fingers.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        written.append(path)
    fig, ax = plt.subplots(figsize=(8, 2.5))
    for row, (name, stamps) in enumerate(events.items()):
        ax.plot(stamps, np.full(len(stamps), row), "|", ms=12, label=f"{name} ({len(stamps)})")
    ax.set_yticks(range(len(events)), list(events))
    ax.set_xlabel("sim time [s]")
    ax.set_title("Kalman measurement updates and trajectory updates (cf. Fig. 6.13)")
    fig.tight_layout()
    path = out_dir / "update_timeline.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    written.append(path)
    return written


def write_report(run_dir: Path, obs: Observer, rec: Recorder, robot: Robot, result: dict,
                 rrd_path: str | None = None) -> None:
    """The run's plots (with the estimate error over time), the plan and the estimate
    error in the recording, and the merged, verified ``run.rrd`` (at ``rrd_path``,
    default ``run_dir/run.rrd``); their paths go into ``result``."""
    with obs.lock:
        plans = list(obs.plans)
        updates = list(obs.traj_updates)
        events = {"Kalman measurement": list(obs.measurements),
                  "trajectory update": [u.valid_from for _, u in updates]}
    grasp_plans = [p for p in plans if any(s.name == "approach" for s in p.segments)]
    labelled = [("offline", grasp_plans[0].segments)] if grasp_plans else []
    labelled += [(f"update_{u.revision}", u.segments) for _, u in updates]
    try:
        result["plots"] = [str(p) for p in write_plots(run_dir / "plots", labelled, events)]
    except Exception as exc:  # plots must not spoil the result of a run
        log.warning("plots failed: %s", exc)
    errors = estimate_error_series_of(obs, grasp_plans[0] if grasp_plans else None)
    if errors.message:
        log.info("estimate error: %s", errors.message)
    try:
        path = write_estimate_error_plot(run_dir / "plots", errors)
        result["plots"] = [*result.get("plots", []), str(path)]
    except Exception as exc:
        log.warning("estimate error plot failed: %s", exc)
    if not rec.enabled:
        return
    for label, segs in labelled:
        log_trajectory(rec, robot, segs, label)
    try:
        log_estimate_errors(rec, errors)
    except Exception as exc:  # nor must the recording of the error
        log.warning("recording the estimate error failed: %s", exc)
    rec.close()
    parts = sorted((run_dir / "rrd").glob("*.rrd"))
    out = Path(rrd_path) if rrd_path else run_dir / "run.rrd"
    out.parent.mkdir(parents=True, exist_ok=True)
    if merge_recordings(parts, out):
        result["rrd"] = str(out)
        result["rrd_verified"] = verify_recording(out)
