"""Deterministic lockstep (issue 19): the stages tied to sim time by their progress.

In lockstep the sim waits for the controller's torque of every step, but vision, the
estimator, the planner and the launcher used to run on wall time beside it: how many
images were processed before a plan or an update depended on the machine's load. With
``--sync`` (on in lockstep, docs/determinism.md) every stage's output is tied to sim
time as in conservative discrete-event simulation:

* an output decided on an input stamped s [s sim] takes effect downstream at
  s + a lookahead > 0, never at the wall time it happens to arrive;
* a consumer advances to sim time t only when every producer it depends on has
  reported *progress* >= t - lookahead (a :class:`~schemas.system.SyncProgress`, the
  null message: "everything I will ever publish from inputs up to this stamp is out");
* a gate that waits longer than :attr:`SyncConfig.timeout` [s wall] goes on and counts
  it (``sync_timeouts``): the run is then no longer deterministic, and says so.

The lookaheads (sim time, so the same on every machine):

* :data:`VISION_LATENCY`: a camera frame's measurement enters the estimator this long
  after the frame's release (vision's processing, modelled);
* :data:`HANDLE_LOOKAHEAD`: the controller takes a plan or update decided on an estimate
  stamped s at the step of s + this (the online update is valid from s + dt' >= this,
  an offline plan starts at s + the plan lead >= this).

This module holds the pure parts: the settings, the progress gate and the schedule of
due frames.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from dataclasses import dataclass, field

from common.errors import CommonError

__all__ = ["FrameSchedule", "HANDLE_LOOKAHEAD", "ProgressGate", "SIM_START_EPISODE",
           "SYNC_TIMEOUT", "SyncConfig", "SyncError", "VISION_LATENCY", "after_first_reset"]

#: [s sim] a frame's measurement enters the estimator this long after its release: an
#: upper bound of vision's processing, which measured 3.5 ms median, 6.8 ms p95 per
#: 1024^2 frame (docs/benchmarks.md, bench.perception), with room for a loaded machine;
#: the thesis' camera loop ran at a ~161 ms cycle (Sec. 6.1).
VISION_LATENCY = 0.05
#: [s sim] the controller takes a plan or update stamped s at sim time s + this
HANDLE_LOOKAHEAD = 0.05
#: [s wall] a gate waits at most this long (an offline plan on a slow machine included)
SYNC_TIMEOUT = 180.0

#: the sim's episode before the first reset request (its core resets once when built):
#: nothing in it waits for the launcher, which decides only after a reset it asked for
SIM_START_EPISODE = 1

_EPS = 1e-9  # [s] stamps on the 1 ms grid compare with this slack


def after_first_reset(episode: int) -> bool:
    """Whether ``episode`` began with a reset request (the launcher decides in it)."""
    return episode > SIM_START_EPISODE


class SyncError(CommonError):
    """A deterministic-lockstep setting or message that cannot be used."""


@dataclass(frozen=True)
class SyncConfig:
    """Whether a stage runs in the deterministic lockstep, and how long a gate waits."""

    enabled: bool = False
    timeout: float = SYNC_TIMEOUT  # [s wall]

    def __post_init__(self) -> None:
        if not self.timeout > 0:
            raise SyncError(f"sync timeout must be > 0 s, got {self.timeout}")


@dataclass
class ProgressGate:
    """The progress of one producer: the newest (episode, stamp) it reported.

    ``advance`` is called from the producer's messages (any thread), ``wait`` by the
    consumer before it goes to a sim time. A producer in a later episode than the
    consumer is past everything of the consumer's episode; a report of an earlier
    episode than the one held is stale and only counted.
    """

    episode: int = -1
    stamp: float = -math.inf  # [s sim]
    final: bool = False
    counters: dict[str, int] = field(default_factory=lambda: {
        "sync_waits": 0, "sync_wait_us": 0, "sync_timeouts": 0, "sync_stale_progress": 0})
    _cv: threading.Condition = field(default_factory=threading.Condition, repr=False)

    def advance(self, episode: int, stamp: float, final: bool = False) -> None:
        """The producer reported progress ``stamp`` [s sim] in ``episode``."""
        with self._cv:
            if episode > self.episode:
                self.episode, self.stamp, self.final = episode, stamp, final
            elif episode == self.episode:
                self.stamp = max(self.stamp, stamp)
                self.final = self.final or final
            else:
                self.counters["sync_stale_progress"] += 1
                return
            self._cv.notify_all()

    def reached(self, episode: int, stamp: float) -> bool:
        """Whether the producer is at or past ``stamp`` [s sim] of ``episode``."""
        with self._cv:
            return self._reached(episode, stamp)

    def _reached(self, episode: int, stamp: float) -> bool:
        if self.episode != episode:
            return self.episode > episode
        return self.final or self.stamp >= stamp - _EPS

    def wait(self, episode: int, stamp: float, timeout: float,
             stop: threading.Event | None = None) -> bool:
        """Block until the producer reached ``stamp`` of ``episode`` (True), or
        ``timeout`` [s wall] passed or ``stop`` was set (False; a timeout is counted)."""
        with self._cv:
            if self._reached(episode, stamp):
                return True
            self.counters["sync_waits"] += 1
            t0 = time.monotonic()
            deadline = t0 + timeout
            while not self._reached(episode, stamp):
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    self.counters["sync_wait_us"] += int((time.monotonic() - t0) * 1e6)
                    if left <= 0:
                        self.counters["sync_timeouts"] += 1
                    return False
                self._cv.wait(min(left, 0.2))
            self.counters["sync_wait_us"] += int((time.monotonic() - t0) * 1e6)
            return True

    def wake(self) -> None:
        """Let waiters look at their stop event now."""
        with self._cv:
            self._cv.notify_all()


class FrameSchedule:
    """When each camera frame of an episode was released and when its measurement is
    due, from the joint states' ``frames_released`` counts (estimator side).

    Frame i (1, 2, ...) counts as released at the stamp of the first joint state whose
    count reaches i; its measurement is due at that stamp + ``latency`` [s sim].
    """

    def __init__(self, latency: float = VISION_LATENCY) -> None:
        if not latency > 0:
            raise SyncError(f"the vision latency must be > 0 s, got {latency}")
        self.latency = latency
        self.episode = -1
        self._release: list[float] = []  # [s sim] of frames 1, 2, ...

    def on_joint_state(self, episode: int, stamp: float, frames_released: int) -> None:
        """Note a joint state: a new episode starts afresh; new frames are released."""
        if episode != self.episode:
            self.episode, self._release = episode, []
        while len(self._release) < frames_released:
            self._release.append(stamp)

    def due(self, frame_index: int) -> float | None:
        """[s sim] when frame ``frame_index``'s measurement is due (None: not released)."""
        if not 1 <= frame_index <= len(self._release):
            return None
        return self._release[frame_index - 1] + self.latency

    def due_by(self, stamp: float) -> int:
        """How many frames (1..n) have their measurement due at or before ``stamp``."""
        return bisect.bisect_right(self._release, stamp - self.latency + _EPS)
