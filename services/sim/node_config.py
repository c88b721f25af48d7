"""Timing of the sim node (``services.sim.node``): lockstep or real time, the rates of
its outputs, the render worker and the deterministic lockstep's waits."""

from __future__ import annotations

from dataclasses import dataclass

from common.sync import after_first_reset
from models.params import TIME_STEP
from services.sim.core import SimError

__all__ = ["REPUBLISH_S", "NodeConfig", "every"]


@dataclass
class NodeConfig:
    """Timing of the node."""

    mode: str = "lockstep"  # "lockstep" | "realtime"
    lockstep_deadline: float = 0.05  # [s wall] wait for the step's torque, then miss
    camera_rate: float = 10.0  # [Hz sim time]; 0 disables the camera
    truth_rate: float = 100.0  # [Hz sim time]
    #: [Hz sim time] the joint state on the bus (the router) when a control link carries
    #: the control path (the estimator's and the launcher's copy); without a link every
    #: step's state goes on the bus, for it is the controller's
    bus_state_rate: float = 1000.0
    clock_rate: float = 100.0  # [Hz sim time]
    status_period: float = 0.5  # [s wall]
    realtime_max_lag_steps: int = 50  # realtime: oldest command step still accepted
    record_rate: float = 50.0  # [Hz sim time] joint transforms into the Rerun recording
    max_steps: int | None = None  # run() ends after this many steps (None: on stop())
    render_worker: bool = False  # frames from a render process (EGL backend only)
    # (the service's --render-worker auto turns it on in realtime, off in lockstep)
    # [s wall] a frame not there after this (lockstep's wait, or the worker's oldest
    # job in realtime): the worker is replaced and the frame rendered here
    render_timeout: float = 30.0
    #: deterministic lockstep (issue 19, common/sync.py): the stages wait for each other
    #: in sim time, so the wait for a step's torque lasts up to ``sync_timeout`` plus a
    #: margin (the controller's own gate gives up first, counted) instead of
    #: ``lockstep_deadline``: a plan being solved is waited for, not missed
    sync: bool = False
    sync_timeout: float = 180.0  # [s wall]

    def __post_init__(self) -> None:
        if self.mode not in ("lockstep", "realtime"):
            raise SimError(f"mode must be 'lockstep' or 'realtime', got {self.mode!r}")
        if self.sync and self.mode != "lockstep":
            raise SimError("the deterministic sync is a lockstep mode")

    def torque_deadline(self, episode: int) -> float:
        """[s wall] how long lockstep waits for a step's torque before it misses it: in
        the sync of an episode after a reset long (module docstring), else
        ``lockstep_deadline`` (before the first reset no stage waits for the launcher)."""
        return (self.sync_timeout + 30.0 if self.sync and after_first_reset(episode)
                else self.lockstep_deadline)


#: [s wall] sync: a step's joint state goes out again after this long without its torque
REPUBLISH_S = 2.0


def every(rate: float) -> int:
    """Steps between two publications at ``rate`` [Hz] (0: never)."""
    return 0 if rate <= 0 else max(1, int(round(1.0 / (rate * TIME_STEP))))
