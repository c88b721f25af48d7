"""The online update loop of the planner process (Sec. 4.5) on the Zenoh bus.

After a plan is made (``PlannerNode.handle``), ``OnlineUpdateLoop.start`` arms the
schedule. Every valid ``ObjectPoseEstimate`` (topics.OBJECT_POSE, sim-time stamp
t_act) that differs from the pose the current reference was made for triggers, on a
worker thread (the offline queryable stays responsive):

- while t_act < 0.9 T1: an update of segment 1 from t_act + dt' (``update_approach``);
- then, once: segments 2 and 3 for the pose of the final segment 1
  (``update_grasp_retreat``), retried on later estimates until the grasp starts.

Each update is verified (joint, velocity, full-RNEA torque and image limits) before it
is published as ``TrajectoryUpdate`` on topics.UPDATE with base_revision = the
revision it modifies and a new revision from the node's counter; a failed IK, QP or
verification keeps the previous reference and is counted. Only the newest estimate is
processed (older ones are skipped and counted).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np
import pinocchio as pin

from common.bus import Bus
from schemas import topics
from schemas.envelope import Envelope
from schemas.perception import ObjectPoseEstimate
from schemas.planning import Plan
from services.planner.messages import pose_to_matrix
from services.planner.online import OnlineUpdater

__all__ = ["OnlineUpdateLoop"]

log = logging.getLogger(__name__)


def pose_change(H_a: np.ndarray, H_b: np.ndarray) -> tuple[float, float]:
    """(|d_a - d_b| [m], |log3(R_a R_b')| [rad])."""
    return (float(np.linalg.norm(H_a[:3, 3] - H_b[:3, 3])),
            float(np.linalg.norm(pin.log3(H_a[:3, :3] @ H_b[:3, :3].T))))


class OnlineUpdateLoop:
    """Streams trajectory updates for the newest plan while the estimate moves.

    Args:
        bus: the planner's bus.
        next_revision: returns a fresh revision number (shared with the plans).
        updater: the pure update computation (built here when None; the QPs are set
            up once).
        min_change: (position [m], rotation [rad]) below which an estimate is taken
            as unchanged (EKF jitter must not stream updates).
    """

    def __init__(self, bus: Bus, next_revision: Callable[[], int],
                 updater: OnlineUpdater | None = None,
                 min_change: tuple[float, float] = (2e-4, np.deg2rad(0.05))) -> None:
        self.updater = updater or OnlineUpdater()
        self.next_revision = next_revision
        self.min_change = min_change
        self.counters = {"updates_published": 0, "updates_failed_ik": 0,
                         "updates_failed_qp": 0, "updates_failed_verify": 0,
                         "updates_failed_horizon": 0, "estimates_skipped": 0,
                         "update_ms_max": 0}
        self.last_update_ms: list[float] = []
        self._pub = bus.publisher(topics.UPDATE)
        self._cv = threading.Condition()
        self._latest: tuple[float, np.ndarray] | None = None
        self._active = False
        self._base_revision = 0
        self._stop = False
        self._sub = bus.subscribe(topics.OBJECT_POSE, self._on_pose)
        self._thread = threading.Thread(target=self._run, daemon=True, name="online-update")
        self._thread.start()

    # ------------------------------------------------------------------ inputs
    def start(self, plan: Plan, transform_object_to_base: np.ndarray) -> None:
        """Arm the schedule for a new plan made for H_0^o (replaces any previous)."""
        with self._cv:
            self.updater.reset(plan, transform_object_to_base)
            self._base_revision = plan.revision
            self._latest = None
            self._active = True

    def _on_pose(self, env: Envelope, msg: ObjectPoseEstimate) -> None:
        if not env.valid:
            return
        H = pose_to_matrix(msg.pose_obj_in_base)
        with self._cv:
            if self._latest is not None:
                self.counters["estimates_skipped"] += 1
            self._latest = (env.stamp, H)
            self._cv.notify()

    # ------------------------------------------------------------------ worker
    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._stop and (self._latest is None or not self._active):
                    self._cv.wait(0.5)
                if self._stop:
                    return
                t_act, H = self._latest
                self._latest = None
                try:
                    self._step(t_act, H)
                except Exception:  # the loop must survive a bug in one update
                    log.exception("online update raised")

    def _step(self, t_act: float, H: np.ndarray) -> None:
        """One pass of the schedule of Sec. 4.5 (called with the lock held)."""
        up = self.updater
        if up.approach_open(t_act):
            dp, dr = pose_change(H, up.pose_approach)
            if dp < self.min_change[0] and dr < self.min_change[1]:
                return
            out = up.update_approach(H, t_act)
        elif up.grasp_pending:
            out = up.update_grasp_retreat(t_act)
            if not out.ok and out.failure == "horizon":
                self._active = False
        else:
            self._active = False
            return
        if not out.ok:
            self.counters[f"updates_failed_{out.failure}"] += 1
            log.info("online update (%s) failed: %s", out.kind, out.reason)
            return
        if not all(np.all(np.isfinite(s.spline.control_points)) for s in out.segments.values()):
            self.counters["updates_failed_verify"] += 1
            return
        rev = self.next_revision()
        msg = self.updater.message(out, self._base_revision, rev)
        self._pub.put(msg, stamp=t_act)
        up.commit(out)
        self._base_revision = rev
        self.counters["updates_published"] += 1
        ms = out.timings_ms.get("update", 0.0)
        self.last_update_ms.append(ms)
        self.counters["update_ms_max"] = max(self.counters["update_ms_max"], int(ms))

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._active = False
            self._cv.notify()
        self._thread.join(timeout=2.0)
