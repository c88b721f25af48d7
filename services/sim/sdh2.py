"""Emulation of the SDH2's internal velocity controller (Sec. 5.2, mode 2).

The real hand takes a velocity set-point per finger joint and reaches it with a
constant maximum acceleration (Table A.8), never exceeding the velocity limits. It
accepts a new set-point at most every 20 ms. This module is the pure state machine;
the simulation turns its output velocity into a PyBullet velocity motor with a bounded
torque, so a finger that meets the object stalls and squeezes with that bound.

Finger 2 (q_h4, q_h5) stays parked at (90, 60) deg and q_h1 at 90 deg (Sec. 2.1.2):
set-points for those joints are ignored (and counted).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models.params import HAND, HAND_CONTROL, LIMITS

N_FINGER_JOINTS = 7
PARKED_JOINTS = (0, 3, 4)  # q_h1, q_h4, q_h5 (0-based)
ACTIVE_JOINTS = (1, 2, 5, 6)  # q_h2, q_h3, q_h6, q_h7
PARKED_POSITIONS = np.asarray(HAND.q_h0)  # [rad] (q_h1 = 90, q_h4 = 90, q_h5 = 60 deg)
# CHOSEN: torque bound of the finger motors [N m] (proximal, distal). With the
# proximal link of 86.5 mm this gives a fingertip force of roughly 10 N, of the order
# of the SDH2's rated grip force.
MAX_TORQUE = np.array([1.5, 1.2, 0.8, 1.2, 0.8, 1.2, 0.8])


class SDH2Error(ValueError):
    """Bad finger set-point (wrong length, not finite)."""


@dataclass
class SDH2VelocityController:
    """Velocity set-points -> joint velocities with bounded acceleration (Sec. 5.2).

    Call ``command`` whenever a set-point arrives and ``step(dt)`` every physics step;
    ``velocity`` is the joint velocity the hand's motors are driven at [rad/s].
    """

    period: float = HAND_CONTROL.period  # [s] minimum time between accepted set-points
    qd_max: np.ndarray = field(default_factory=lambda: np.asarray(LIMITS.qd_h_max))
    qdd_max: np.ndarray = field(default_factory=lambda: np.asarray(LIMITS.qdd_h_max))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(N_FINGER_JOINTS))
    setpoint: np.ndarray = field(default_factory=lambda: np.zeros(N_FINGER_JOINTS))
    time: float = 0.0  # [s] internal clock
    last_accept_time: float = -np.inf  # [s]
    pending: np.ndarray | None = None
    counters: dict[str, int] = field(default_factory=lambda: {
        "accepted": 0, "overwritten": 0, "clipped": 0, "parked_ignored": 0})

    def reset(self) -> None:
        """Zero velocities and set-points, forget pending commands."""
        self.velocity = np.zeros(N_FINGER_JOINTS)
        self.setpoint = np.zeros(N_FINGER_JOINTS)
        self.pending = None
        self.time = 0.0
        self.last_accept_time = -np.inf

    def command(self, qd_h_setpoint: np.ndarray | list[float]) -> None:
        """Take a velocity set-point [rad/s]; it takes effect at the next 20 ms slot."""
        v = np.asarray(qd_h_setpoint, dtype=float)
        if v.shape != (N_FINGER_JOINTS,) or not np.all(np.isfinite(v)):
            raise SDH2Error(f"finger set-point must be 7 finite values, got {v!r}")
        if self.pending is not None:  # the previous one never reached its slot
            self.counters["overwritten"] += 1
        self.pending = v.copy()

    def _accept_pending(self) -> None:
        if self.pending is None or self.time - self.last_accept_time < self.period - 1e-9:
            return
        v = self.pending
        self.pending = None
        if np.any(v[list(PARKED_JOINTS)] != 0.0):
            self.counters["parked_ignored"] += 1
        v = v.copy()
        v[list(PARKED_JOINTS)] = 0.0
        clipped = np.clip(v, -self.qd_max, self.qd_max)
        if np.any(clipped != v):
            self.counters["clipped"] += 1
        self.setpoint = clipped
        self.last_accept_time = self.time
        self.counters["accepted"] += 1

    def step(self, dt: float) -> np.ndarray:
        """Advance by ``dt`` [s]: accept a due set-point, ramp the velocity towards it."""
        if not dt > 0.0 or not np.isfinite(dt):
            raise SDH2Error(f"time step must be positive and finite, got {dt}")
        self._accept_pending()
        dv = np.clip(self.setpoint - self.velocity, -self.qdd_max * dt, self.qdd_max * dt)
        self.velocity = self.velocity + dv
        self.time += dt
        return self.velocity
