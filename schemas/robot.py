"""Robot state, commands and the simulation clock."""

from __future__ import annotations

from typing import Literal

from pydantic import FiniteFloat

from schemas.types import NonNegInt, Vec7, WireModel


class JointState(WireModel):
    """Measured state of the iiwa arm (7 joints) and the SDH2 hand (7 finger joints)."""

    q: Vec7  # [rad] arm joint positions
    qd: Vec7  # [rad/s] arm joint velocities
    tau_measured: Vec7  # [N m] arm joint torques
    q_h: Vec7  # [rad] hand joint positions
    qd_h: Vec7  # [rad/s] hand joint velocities
    episode: NonNegInt = 0  # the sim's episode (resets so far)
    #: camera frames the sim has released this episode up to this step (issue 19: the
    #: estimator of a deterministic lockstep knows which measurements are due)
    frames_released: NonNegInt = 0


class JointTorqueCommand(WireModel):
    """Arm joint torques for one simulation step."""

    tau: Vec7  # [N m]
    step: NonNegInt  # the sim step this command is meant for
    #: [rad/s] the hand's velocity set-point sent at this step (also on
    #: controller/finger_velocity): one message, so the sim of a deterministic lockstep
    #: applies both at the same step (issue 19)
    qd_h: Vec7 | None = None


class FingerVelocityCommand(WireModel):
    """Hand joint velocity set-points."""

    qd_h: Vec7  # [rad/s]


class Clock(WireModel):
    """Simulation time, published by the sim, which owns the clock."""

    t: FiniteFloat  # [s] sim time
    step: NonNegInt  # physics step index
    mode: Literal["lockstep", "realtime"]
    episode: NonNegInt = 0  # the sim's episode (resets so far)
