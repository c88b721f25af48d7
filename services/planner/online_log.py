"""The online updates in the run's Rerun recording (Sec. 4.5, issue 7): each update's
joint curves from its valid-from time, the update events, and re-selected grasp angles."""

from __future__ import annotations

import logging

import numpy as np

from common.recording import Recorder
from services.planner.online import UpdateOutcome

__all__ = ["log_regrasp", "log_update_curves", "record_update"]

log = logging.getLogger(__name__)


def record_update(rec: Recorder | None, out: UpdateOutcome, revision: int,
                  t_act: float) -> None:
    """Each update's joint curves into the Rerun recording (when recording); a failure
    to log is logged, never raised (it must not break the online loop)."""
    if rec is None or not rec.enabled:
        return
    try:
        log_update_curves(rec, out, revision, t_act)
    except Exception:
        log.exception("recording the update failed")


def log_update_curves(rec: Recorder, out: UpdateOutcome, revision: int, t_act: float,
                      rate_hz: float = 50.0) -> None:
    """The changed segments of one update as joint curves q_i(t) [rad] (4.63a) at
    ``rate_hz`` from valid-from on, under ``plots/update/<segment>/q<i>``, one series
    per revision (``rev<r>``) so that successive updates can be compared."""
    import rerun as rr

    for name in out.changed:
        seg = out.segments[name]
        a = max(out.valid_from, seg.t_start)
        n = max(int(np.ceil((seg.t_end - a) * rate_hz)) + 1, 2)
        t = np.linspace(a, seg.t_end, n)
        q, _, _ = seg.sample(t)
        for i in range(q.shape[0]):  # one batch per curve (not one log call per sample)
            rr.send_columns(f"plots/update/{name}/q{i + 1}/rev{revision}",
                            indexes=[rr.TimeColumn("sim_time", duration=t)],
                            columns=rr.Scalars.columns(scalars=q[i]), recording=rec.stream)
    rec.time(float(t_act))
    rec.log("plots/update/events", rr.TextLog(
        f"update rev {revision} ({out.kind}) valid from {out.valid_from:.3f} s, "
        f"{out.timings_ms.get('update', float('nan')):.2f} ms"))
    if out.regrasped:
        log_regrasp(rec, out, revision, t_act)


def log_regrasp(rec: Recorder, out: UpdateOutcome, revision: int, t_act: float) -> None:
    """A re-selected grasp angle: the scalar ``plots/planner/regrasp_phi_g`` [deg] at
    t_act and a warning event in ``plots/update/events`` with the reason."""
    import rerun as rr

    rec.time(float(t_act))
    rec.scalars("plots/planner/regrasp_phi_g", float(np.degrees(out.phi_g)))
    rec.log("plots/update/events", rr.TextLog(
        f"update rev {revision}: grasp angle re-selected, phi_g = "
        f"{np.degrees(out.phi_g):.2f} deg (moved grasp pose out of reach: {out.ik_reason})",
        level=rr.TextLogLevel.WARN))
