"""Object motions of a dynamic-grasping task (issue 17): the planar motion of the support
that carries the object, as in the field's dynamic-grasping benchmark (Akinola et al.,
IROS 2021: the object rides a 1 m path; linear at 1 / 3 / 5 cm/s in a random direction,
linear with the speed stepping from 5 to 3 cm/s, circular at 3 cm/s, sinusoidal at
1 cm/s), plus a turntable.

A :class:`MotionTask` gives the support's displacement from where it starts, in the
base's x-y plane, at any time t [s] (:meth:`MotionTask.offset`) and its rate
(:meth:`MotionTask.velocity`); the object, carried by the support, moves with it rigidly:
``transform_object_to_base(t) = D(t) @ transform_object_to_base(0)`` with
:meth:`MotionTask.displacement`. The path is measured by its arc length s(t) [m], which
stops at :data:`PATH_LENGTH` (the support stops: the end of the path). Pure: no I/O.

Placement: an episode's reset pose (the Monte-Carlo region (6.3)) is where the object
is at the meeting time, when the robot grasps; :meth:`MotionTask.start_transform` gives
the start H(0) of the path that brings it there at the arc length
min(:data:`MEET_ARC_MAX_M`, s(:data:`T_MEET_S`)).

Shapes (our readings where the benchmark gives none; docs/models.md):

- ``still``: no motion (the thesis' task);
- ``linear``: a straight line in direction ``heading``;
- ``vary``: the same line, the speed stepping from ``speed`` to ``speed_end`` at
  :data:`VARY_STEP_S` (in the approach, where a grasp must follow it);
- ``circular``: an arc of radius :data:`CIRCLE_RADIUS_M` turning left from ``heading``,
  the support translated along it (its orientation kept);
- ``sinusoid``: a line in direction ``heading`` with a lateral sine of amplitude
  :data:`SINE_AMPLITUDE_M` and wavelength :data:`SINE_WAVELENGTH_M`; ``speed`` is the
  speed along the line;
- ``turntable``: a plate turning about a centre :data:`TURNTABLE_RADIUS_M` to the left
  of the start (direction ``heading`` + 90 deg) at ``speed`` / radius [rad/s]: position
  and orientation turn together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models.errors import ModelError

__all__ = ["CIRCLE_RADIUS_M", "HEADING_DRAWS", "KINDS", "MAX_SPEED", "MEET_ARC_MAX_M",
           "MIN_BASE_DISTANCE_M", "PATH_LENGTH", "SINE_AMPLITUDE_M", "SINE_WAVELENGTH_M",
           "TURNTABLE_RADIUS_M", "T_MEET_S", "VARY_STEP_S", "MotionError", "MotionTask",
           "episode_task", "parse_motion"]

KINDS = ("still", "linear", "vary", "circular", "sinusoid", "turntable")
PATH_LENGTH = 1.0  # [m] the benchmark's path
CIRCLE_RADIUS_M = 0.25  # [m] circular: a 1 m arc turns 229 deg
SINE_AMPLITUDE_M = 0.05  # [m] sinusoid: lateral amplitude
SINE_WAVELENGTH_M = 0.5  # [m] sinusoid: two periods over the path
TURNTABLE_RADIUS_M = 0.15  # [m] turntable: the object's distance from the axis
MAX_SPEED = 1.0  # [m/s] refused above (a typo, not a task)
#: [s] sim time at which the object is at the episode's reset pose (the still-object
#: pipeline plans at ~3.8 s and grasps ~T1 later: docs/models.md, "Object motions")
T_MEET_S = 6.0
MEET_ARC_MAX_M = 0.5  # [m] the meeting point is at most mid-path
#: salts the heading's random stream: the object's pose (6.3) draws from the plain seed,
#: and the same stream would tie the heading to the object's x
MOTION_SALT = 0xD1A6
#: [m] the whole path keeps the object origin this far from the base's z axis (the
#: benchmark's paths run 0.3-0.7 m from the robot base; measured here: at 10 cm/s a
#: path drawn without it started inside the base, support_collision at t = 0)
MIN_BASE_DISTANCE_M = 0.3
HEADING_DRAWS = 64  # headings drawn at most for that clearance (``episode_task``)
#: [s] vary: the time of the speed step. CHOSEN inside the approach of our pipeline (the
#: plan is asked at ~3-4 s, the grasp follows at ~8 s: docs/benchmarks.md): at half
#: the path (10 s at 5 cm/s, the earlier reading) the step came after every grasp, and
#: the task was the line's bit for bit
VARY_STEP_S = 5.0


class MotionError(ModelError):
    """A motion task that cannot be: an unknown kind, a speed out of range."""


@dataclass(frozen=True)
class MotionTask:
    """One seeded motion of the support (module docstring)."""

    kind: str = "still"
    speed: float = 0.0  # [m/s] along the path (turntable: of the object on the plate)
    speed_end: float | None = None  # [m/s] vary: after the step at VARY_STEP_S
    heading: float = 0.0  # [rad] direction of the path at its start, about the base z

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise MotionError(f"unknown motion {self.kind!r}; known: {', '.join(KINDS)}")
        speeds = [self.speed] + ([] if self.speed_end is None else [self.speed_end])
        if not all(math.isfinite(v) and 0.0 <= v <= MAX_SPEED for v in speeds):
            raise MotionError(f"speeds must be in [0, {MAX_SPEED}] m/s, got {speeds}")
        if not math.isfinite(self.heading):
            raise MotionError(f"heading must be finite, got {self.heading}")
        if (self.kind == "vary") != (self.speed_end is not None):
            raise MotionError("speed_end goes with vary, and only with it")
        if self.kind != "still" and self.speed <= 0.0:
            raise MotionError(f"{self.kind} needs a speed above 0")

    # ------------------------------------------------------------------ arc length
    def arc_length(self, t: float) -> float:
        """s(t) [m]: the path travelled by time t (0 before t = 0, at most PATH_LENGTH)."""
        if self.kind == "still" or t <= 0.0:
            return 0.0
        if self.kind == "vary":
            t_step, s_step = self._step()
            s = (self.speed * t if t <= t_step
                 else s_step + self.speed_end * (t - t_step))  # type: ignore[operator]
        else:
            s = self.speed * t
        return min(s, PATH_LENGTH)

    def path_speed(self, t: float) -> float:
        """ds/dt [m/s] at t (0 once the path has ended)."""
        if self.kind == "still" or t < 0.0 or self.arc_length(t) >= PATH_LENGTH:
            return 0.0
        if self.kind == "vary" and t >= self._step()[0]:
            return float(self.speed_end)  # type: ignore[arg-type]
        return self.speed

    def time_at_arc(self, s: float) -> float:
        """The inverse of :meth:`arc_length`: the first time [s] the support has travelled
        s [m] (0 for s <= 0 or when still; s is capped at PATH_LENGTH; inf if never)."""
        if self.kind == "still" or s <= 0.0:
            return 0.0
        s = min(s, PATH_LENGTH)
        if self.kind == "vary" and s > self._step()[1]:
            if not self.speed_end:
                return math.inf
            t_step, s_step = self._step()
            return t_step + (s - s_step) / self.speed_end
        return s / self.speed

    def meeting_time(self) -> float:
        """t_m [s]: when the object is at the episode's reset pose, the time at which the
        arc length reaches min(MEET_ARC_MAX_M, s(T_MEET_S)) (0 when still)."""
        return self.time_at_arc(min(MEET_ARC_MAX_M, self.arc_length(T_MEET_S)))

    def end_time(self) -> float:
        """[s] when the support reaches the end of its path (inf when still)."""
        if self.kind == "still":
            return math.inf
        if self.kind == "vary":
            t_step, s_step = self._step()
            if s_step >= PATH_LENGTH:
                return PATH_LENGTH / self.speed
            return t_step + ((PATH_LENGTH - s_step) / self.speed_end  # type: ignore[operator]
                             if self.speed_end else math.inf)
        return PATH_LENGTH / self.speed

    def _step(self) -> tuple[float, float]:
        """vary: (the time [s], the arc length [m]) of the speed step: VARY_STEP_S, or the
        end of the path if that comes first."""
        s_step = min(self.speed * VARY_STEP_S, PATH_LENGTH)
        return s_step / self.speed, s_step

    # ------------------------------------------------------------------ the motion
    def _local(self, s: float) -> tuple[np.ndarray, float, np.ndarray, float]:
        """At arc length s, in the path's frame (x along ``heading``): the offset [m], the
        turn [rad] and their derivatives with respect to s."""
        if self.kind in ("still", "linear", "vary"):
            return np.array([s, 0.0]), 0.0, np.array([1.0, 0.0]), 0.0
        if self.kind == "circular":
            r, a = CIRCLE_RADIUS_M, s / CIRCLE_RADIUS_M
            return (np.array([r * math.sin(a), r * (1.0 - math.cos(a))]), 0.0,
                    np.array([math.cos(a), math.sin(a)]), 0.0)
        if self.kind == "sinusoid":
            k = 2.0 * math.pi / SINE_WAVELENGTH_M
            return (np.array([s, SINE_AMPLITUDE_M * math.sin(k * s)]), 0.0,
                    np.array([1.0, SINE_AMPLITUDE_M * k * math.cos(k * s)]), 0.0)
        # turntable: the start lies TURNTABLE_RADIUS_M to the right of the axis
        r, a = TURNTABLE_RADIUS_M, s / TURNTABLE_RADIUS_M
        return (np.array([r * math.sin(a), r * (1.0 - math.cos(a))]), a,
                np.array([math.cos(a), math.sin(a)]), 1.0 / r)

    def _rotate(self, v: np.ndarray) -> np.ndarray:
        c, s = math.cos(self.heading), math.sin(self.heading)
        return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])

    def offset(self, t: float) -> tuple[np.ndarray, float]:
        """The support's displacement at t from its start: ([dx, dy] [m] in the base
        frame, the turn about z [rad])."""
        d, yaw, _, _ = self._local(self.arc_length(t))
        return self._rotate(d), yaw

    def velocity(self, t: float) -> tuple[np.ndarray, float]:
        """The rate of :meth:`offset` at t: ([vx, vy] [m/s], yaw rate [rad/s])."""
        v = self.path_speed(t)
        _, _, dd, dyaw = self._local(self.arc_length(t))
        return self._rotate(dd) * v, dyaw * v

    def displacement(self, t: float, start_xy: np.ndarray) -> np.ndarray:
        """D(t), 4 x 4: the base-frame motion of the support since t = 0 for a point that
        started at ``start_xy`` [m] (the turn is about that point's start): a body at
        ``H(0)`` on the support is at ``D(t) @ H(0)``."""
        d, yaw = self.offset(t)
        c, s = math.cos(yaw), math.sin(yaw)
        D = np.eye(4)
        D[:2, :2] = [[c, -s], [s, c]]
        p0 = np.asarray(start_xy, dtype=float)[:2]
        D[:2, 3] = p0 + d - D[:2, :2] @ p0
        return D

    def start_transform(self, transform_meet: np.ndarray) -> np.ndarray:
        """H(0), 4 x 4: where the object starts so that, carried by the support, it is at
        ``transform_meet`` (H_0^o at the meeting time, :meth:`meeting_time`):
        ``displacement(t_m, H(0)[:2, 3]) @ H(0) == transform_meet``. The still task
        returns a copy of ``transform_meet``."""
        H_m = np.asarray(transform_meet, dtype=float)
        if H_m.shape != (4, 4) or not np.all(np.isfinite(H_m)):
            raise MotionError(f"transform_meet must be a finite 4 x 4, got {H_m.shape}")
        if self.kind == "still":
            return H_m.copy()
        t_m = self.meeting_time()
        # the start point moves by offset(t_m)[0] (the turn is about it)
        p0 = H_m[:2, 3] - self.offset(t_m)[0]
        return np.linalg.solve(self.displacement(t_m, p0), H_m)


def _path_clearance(task: MotionTask, transform_meet: np.ndarray) -> float:
    """[m] the least distance of the object origin from the base's z axis over the whole
    path (sampled every 1 cm of arc) when it is placed to meet ``transform_meet``."""
    H0 = task.start_transform(transform_meet)
    s = np.linspace(0.0, PATH_LENGTH, int(PATH_LENGTH / 0.01) + 1)
    times = [task.time_at_arc(x) for x in s]  # inf: an arc never reached (vary to 0)
    return min(float(np.hypot(*(task.displacement(t, H0[:2, 3]) @ H0)[:2, 3]))
               for t in times if math.isfinite(t))


def episode_task(spec: str, seed: int, transform_meet: np.ndarray) -> MotionTask:
    """The episode's task: :func:`parse_motion`'s, with a drawn heading drawn again
    from the same seeded stream (at most :data:`HEADING_DRAWS` headings) until the
    whole path, placed to meet ``transform_meet`` (H_0^o at the meeting time), keeps
    :data:`MIN_BASE_DISTANCE_M` from the base's axis; if no draw does, the one with the
    largest clearance. A heading given in the spec, and the still task, are kept. The
    sim and the launcher's evaluation both call this, so they agree on the task."""
    task = parse_motion(spec, seed)
    if task.kind == "still" or len(spec.split(":")) > 2:
        return task
    best, best_clearance = task, -math.inf
    for heading in _headings(seed, HEADING_DRAWS):
        cand = MotionTask(task.kind, task.speed, task.speed_end, heading)
        clearance = _path_clearance(cand, transform_meet)
        if clearance >= MIN_BASE_DISTANCE_M:
            return cand
        if clearance > best_clearance:
            best, best_clearance = cand, clearance
    return best


def _headings(seed: int, n: int) -> list[float]:
    """The first n headings [rad] of the seed's salted stream (the first is
    :func:`parse_motion`'s)."""
    rng = np.random.default_rng(np.random.SeedSequence([MOTION_SALT, int(seed)]))
    return [float(rng.uniform(0.0, 2.0 * math.pi)) for _ in range(n)]


def parse_motion(spec: str, seed: int = 0) -> MotionTask:
    """A task from launch.py's ``--motion``: ``still``, ``linear:V[:HEADING_DEG]``,
    ``circular:V``, ``sinusoid:V``, ``vary:V0-V1``, ``turntable:V`` (V in m/s); the
    heading, when not given, drawn uniformly from ``seed``."""
    kind, _, rest = spec.partition(":")
    parts = rest.split(":") if rest else []
    heading = (math.radians(float(parts[1])) if len(parts) > 1 else _headings(seed, 1)[0])
    try:
        if kind == "still":
            return MotionTask()
        if not parts:
            raise MotionError(f"--motion {spec!r}: give a speed, e.g. {kind}:0.05")
        if kind == "vary":
            v0, _, v1 = parts[0].partition("-")
            return MotionTask("vary", float(v0), float(v1), heading)
        return MotionTask(kind, float(parts[0]), None, heading)
    except MotionError:
        raise
    except ValueError as exc:  # a speed that is not a number
        raise MotionError(f"--motion {spec!r}: {exc}") from exc
