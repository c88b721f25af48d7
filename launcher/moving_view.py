"""Observation moves for an object that may move (issue 17 on top of issue 14).

The view search of issue 14 assumes a still object: a rough pose is where the object
is, and a view that saw nothing proves the object is not in the part of the region it
covers. Neither holds for a moving one, which is how the conveyor task fails to find
its object (bench.dynamic, linear 5 cm/s, seeds 6 and 13: one marker seen at the edge
of the start view, a view chosen for that rough pose 3.2 s of move later looked where
the object had been, and the search then declared the whole region covered). With
motion tracking on (``launcher.processes.track_motion``):

- the rough poses of the current look are kept (:class:`RoughTrack`); once they span
  :data:`MIN_TRACK_SPAN_S`, their least-squares velocity predicts the rough pose to
  when the camera will look from the new view (:func:`arrival_lead`), and the view is
  chosen for that pose;
- a view taken more than :data:`VIEW_MEMORY_S` ago no longer counts as covering the
  region for the search (:func:`recent_views`): the object may have moved into it.

Pure (no bus): the two launch loops (``launcher.episode``, ``launcher.sync_episode``)
call it.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

import numpy as np

from common.convert import matrix_from_pose
from models.motion import MAX_SPEED

__all__ = ["MIN_TRACK_SAMPLES", "MIN_TRACK_SPAN_S", "TYPICAL_VIEW_MOVE_S", "VIEW_MEMORY_S",
           "Looks", "RoughTrack", "arrival_lead", "recent_views"]

#: [s] the rough poses must span this long before their velocity is used. CHOSEN: at
#: 5 cm/s the object moves 2.5 cm in 0.5 s, several times the spread of a single-marker
#: position at 0.6-0.8 m
MIN_TRACK_SPAN_S = 0.5
MIN_TRACK_SAMPLES = 3
#: [s sim] the duration of an observation move (4.46) assumed when predicting where the
#: object is once the view is reached. CHOSEN from the moves of bench.dynamic's linear
#: 5 cm/s runs at 2ff5749: 1.74 and 3.17 s
TYPICAL_VIEW_MOVE_S = 2.5
#: [s sim] how long a view that saw nothing still counts as covering a moving object's
#: region. CHOSEN: 20 cm at 5 cm/s, about half of a view's footprint at 0.7 m
VIEW_MEMORY_S = 4.0


@dataclass
class RoughTrack:
    """The rough poses of one look: (image stamp [s sim], position [m, base])."""

    stamps: list[float] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)

    def clear(self) -> None:
        """Forget the look (a new view starts a new one)."""
        self.stamps.clear()
        self.positions.clear()

    def add(self, image_stamp: float, transform_object_to_base: np.ndarray) -> None:
        """One rough pose; the same image again (the estimator repeats its rough pose
        on every tick) is ignored, as is a finite check failure (never stored)."""
        p = np.asarray(transform_object_to_base, dtype=float)[:3, 3]
        if not np.all(np.isfinite(p)) or not np.isfinite(image_stamp):
            return
        if self.stamps and image_stamp <= self.stamps[-1]:
            return
        self.stamps.append(float(image_stamp))
        self.positions.append(p.copy())

    def velocity(self) -> np.ndarray | None:
        """[m/s] least-squares velocity of the positions in the base plane (v_z = 0: the
        support moves in it), at most ``models.motion.MAX_SPEED`` (a single-marker pose
        may jump between markers); None: fewer than :data:`MIN_TRACK_SAMPLES` or
        spanning less than :data:`MIN_TRACK_SPAN_S`."""
        if len(self.stamps) < MIN_TRACK_SAMPLES:
            return None
        t = np.asarray(self.stamps)
        if t[-1] - t[0] < MIN_TRACK_SPAN_S:
            return None
        dt = t - t.mean()
        P = np.asarray(self.positions)
        v = (dt @ (P - P.mean(axis=0))) / float(dt @ dt)
        v[2] = 0.0  # the tasks' support moves in the base plane (as --planar-motion)
        speed = float(np.linalg.norm(v))
        return v if speed <= MAX_SPEED else v * (MAX_SPEED / speed)

    def predicted(self, transform_object_to_base: np.ndarray, image_stamp: float,
                  t: float) -> np.ndarray:
        """The rough pose H_0^o of the image at ``image_stamp`` moved on to sim time t
        [s] at the track's velocity (unchanged without one; translation only: a rough
        pose's orientation is not tracked)."""
        H = np.array(transform_object_to_base, dtype=float)
        v = self.velocity()
        if v is not None and t > image_stamp:
            H[:3, 3] += v * (t - image_stamp)
        return H


def arrival_lead(args: argparse.Namespace) -> float:
    """[s sim] from a move's request until the middle of the look from its view: the
    plan lead, a typical move, the settling time and half of the look window."""
    return float(args.plan_lead + TYPICAL_VIEW_MOVE_S + args.settle + 0.5 * args.look_after)


def recent_views(taken: list[np.ndarray], taken_at: list[float], now: float,
                 memory: float = VIEW_MEMORY_S) -> list[np.ndarray]:
    """The views (joints) taken within ``memory`` [s sim] of ``now`` (``taken_at``: when
    each was reached); the current view, the last one, always counts."""
    if len(taken) != len(taken_at):
        raise ValueError(f"{len(taken)} views but {len(taken_at)} times")
    keep = [q for q, t in zip(taken, taken_at, strict=True) if now - t <= memory]
    if taken and (not keep or keep[-1] is not taken[-1]):
        keep.append(taken[-1])
    return keep


@dataclass
class Looks:
    """The views of one episode's observation (issue 14) and, for an object that may
    move, what :mod:`launcher.moving_view` adds: the rough track of the current look and
    views that are forgotten by the search after :data:`VIEW_MEMORY_S`."""

    moving: bool
    taken: list[np.ndarray] = field(default_factory=list)  # joints [rad] of each view
    taken_at: list[float] = field(default_factory=list)  # [s sim] each view reached
    track: RoughTrack = field(default_factory=RoughTrack)

    def start(self, q: np.ndarray, t: float) -> None:
        """The start view (joints q [rad]) at sim time t [s], if none yet."""
        if not self.taken:
            self.taken.append(np.asarray(q, dtype=float))
            self.taken_at.append(float(t))

    def note(self, est: object, after: float) -> None:
        """An estimate: a moving object's rough pose from an image exposed after
        ``after`` [s sim] (the current look's start) is tracked."""
        image = getattr(est, "measurement_stamp", None)
        if (self.moving and getattr(est, "rough", False) and image is not None
                and image > after):
            self.track.add(float(image), matrix_from_pose(est.pose_obj_in_base))

    def request(self, pose: np.ndarray | None, rough: bool, image_stamp: float | None,
                now: float, args: argparse.Namespace
                ) -> tuple[np.ndarray | None, list[np.ndarray]]:
        """What a view request sends: the pose (a moving object's rough pose predicted
        to ``now`` + :func:`arrival_lead`) and the views the search counts as taken."""
        if not self.moving:
            return pose, list(self.taken)
        if pose is not None and rough and image_stamp is not None:
            pose = self.track.predicted(pose, image_stamp, now + arrival_lead(args))
        return pose, recent_views(self.taken, self.taken_at, now)

    def moved(self, q_goal: np.ndarray, t_reached: float) -> None:
        """A view was reached: it is taken, and a new look (and rough track) begins."""
        self.taken.append(np.asarray(q_goal, dtype=float))
        self.taken_at.append(float(t_reached))
        self.track.clear()
