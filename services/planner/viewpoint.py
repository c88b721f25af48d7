"""Where to look from: the camera pose of an observation move (issue 14).

The thesis assumes the object in view from the start state. When it is not, or when
the fingers hide all but one marker, the planner chooses a camera pose here and the
arm moves there with a (4.46) move before observing again.

**Candidates.** A view looks at a target point (the centroid of the markers) from a
distance r, an elevation (the angle of the target-to-camera ray above the horizontal)
and an azimuth about the vertical through the target (0: from the side of the robot's
base, as (6.1a) does), rolled about the ray. The camera is turned so that the target
appears at image row ``target_row`` (a fraction of the height), above the fingers,
which cover the lower part of every image (``models.visibility.HandOcclusion``), and
with the image's "down" towards the robot (as at (6.1a)). Each candidate camera pose
H_0^c goes through the closed-form inverse kinematics (``models.ik``, frame c) nearest
the arm's current joints, within the joint limits by ``ik_margin``.

**Checks.** For the object pose the view is chosen for (and, for a rough pose, for the
same pose shifted by +-``pose_uncertainty_m`` along the base's x and y), at least
``min_markers`` markers must be seen (``MarkerView.seen``: in the image by a margin, not
covered by the hand, tilted at most ``max_tilt``, big enough), and the predicted PnP
1-sigma from their corners (``models.camera.pose_std``) must stay within
``max_translation_std`` / ``max_rotation_std``: half of what vision accepts for several
markers (``services/vision/detector/config.py``), so noise and blur leave a margin.

**Moves.** A move to a view (the (4.46) joint move without the lift (4.45)) must keep
the hand's frame and fingertips ``clearance_m`` above the target (``clear_of_target``),
|q6| within ``q6_max_deg`` (or the start's own |q6|; links 5 and 7 of the model touch
beyond, a self-collision), and for a pose, the target in the image once it is in it
(``keeps_in_view``). A view itself has |q6| <= ``q6_max_deg``.

**Choice.** Of the views that pass, the one the arm reaches first: the smallest
max_i |q_i - q_now,i| / qd_max,i (the lower bound of the move's duration, Table A.8),
then the smallest predicted translation 1-sigma.

**Search** (no pose at all): hypotheses of the object pose cover the (6.3) region (a
grid of positions and yaw angles beta); a view covers a hypothesis when at least two
markers would be seen. The views already taken (the start state included) cover some;
the next view is the one covering most of the rest, then the quickest; none covers any
rest: the object is not in the region (``ViewError``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from models import grasp_object as obj
from models import ik
from models.camera import pose_std, project
from models.params import LIMITS, SCENARIO, WRIST_FOLD_MAX_DEG, CameraIntrinsics
from models.robot import Robot
from models.robot_description import FINGERTIP_LINKS
from models.visibility import HandOcclusion, MarkerView, marker_views
from services.planner.errors import PlannerError

__all__ = ["View", "ViewConfig", "ViewError", "ViewPlanner", "camera_pose_looking_at",
           "search_hypotheses"]

QD_MAX = np.asarray(LIMITS.qd_max)  # [rad/s]
PATH_SAMPLES = 25  # samples of a move checked (move_problem)
#: the markers' centroid in the object frame [m]
MARKER_CENTROID_OBJECT = np.mean(np.concatenate(list(obj.marker_corners_object().values())),
                                 axis=0)


class ViewError(PlannerError):
    """No view satisfies the checks (module docstring)."""


@dataclass(frozen=True)
class ViewConfig:
    """Candidate grid and checks of the view choice (module docstring)."""

    distances_m: tuple[float, ...] = (0.45, 0.55, 0.65)  # [m] camera to target
    elevations_deg: tuple[float, ...] = (55.0, 65.0, 75.0)  # [deg] above the horizontal
    azimuths_deg: tuple[float, ...] = (-40.0, -20.0, 0.0, 20.0, 40.0)  # [deg] 0: robot side
    rolls_deg: tuple[float, ...] = (-20.0, 0.0, 20.0)  # [deg] about the viewing ray
    target_row: float = 0.35  # [-] image row of the target, as a fraction of the height
    min_markers: int = 3  # markers a chosen view must see
    image_margin: float = 0.04  # [-] of the image width: corners this far inside
    max_tilt_deg: float = 60.0  # [deg] marker normal to viewing ray
    min_side: float = 0.02  # [-] of the image width: shortest projected marker side
    corner_noise_px: float = 0.4  # [px at 1024 px width] as vision's covariance assumes
    #: half of vision's multi-marker acceptance (max_translation_std_multi 5 mm,
    #: max_rotation_std_multi 3 deg, services/vision/detector/config.py)
    max_translation_std: float = 0.0025  # [m]
    max_rotation_std_deg: float = 1.5  # [deg]
    ik_margin: float = 0.05  # [-] of each joint range kept inside the limits
    pose_uncertainty_m: float = 0.02  # [m] shift a rough pose is checked with
    clearance_m: float = 0.15  # [m] the hand above the target along a move
    #: [deg] largest |q6| of a view and of a move to it (beyond the start's own):
    #: ``models.params.WRIST_FOLD_MAX_DEG``. A bench.e2e search move to q6 = 114 deg
    #: brushed links 5 and 7 (docs/benchmarks.md).
    q6_max_deg: float = WRIST_FOLD_MAX_DEG
    #: search: hypotheses over the (6.3) region
    search_grid: tuple[int, int] = (3, 5)  # positions along x and y
    search_betas_deg: tuple[float, ...] = (-15.0, 0.0, 15.0)
    search_distances_m: tuple[float, ...] = (0.6, 0.7, 0.8)
    search_min_markers: int = 2


@dataclass(frozen=True)
class View:
    """A chosen view: joints, camera pose and what it is expected to see."""

    q: np.ndarray  # [rad] (7,)
    transform_camera_to_base: np.ndarray  # H_0^c, 4x4
    target_in_base: np.ndarray  # [m] the point looked at
    markers_seen: tuple[int, ...]  # for the pose it was chosen for
    translation_std: float  # [m] predicted PnP 1-sigma from those markers
    rotation_std: float  # [rad]
    move_time_s: float  # [s] lower bound of the move's duration
    source: str  # "pose" (from an estimate) or "search"
    covers: int = 0  # search: hypotheses newly covered
    params: dict = field(default_factory=dict)  # distance, elevation, azimuth, roll


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    a = _unit(np.asarray(axis, dtype=float))
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def camera_pose_looking_at(target: np.ndarray, distance: float, elevation: float,
                           azimuth: float, roll: float, intrinsics: CameraIntrinsics,
                           target_row: float) -> np.ndarray:
    """H_0^c of a camera at ``distance`` [m] from ``target`` [m, base], on the ray of
    ``elevation`` above the horizontal and ``azimuth`` [rad] about the vertical from the
    direction target -> base origin, with image "down" towards the robot, the target at
    row ``target_row`` x height (centre column), then rolled by ``roll`` [rad] about the
    ray to the target."""
    target = np.asarray(target, dtype=float)
    towards_base = -target[:2] / max(np.linalg.norm(target[:2]), 1e-9)
    c, s = math.cos(azimuth), math.sin(azimuth)
    horizontal = np.array([c * towards_base[0] - s * towards_base[1],
                           s * towards_base[0] + c * towards_base[1], 0.0])
    up = np.array([0.0, 0.0, 1.0])
    position = target + distance * (math.cos(elevation) * horizontal + math.sin(elevation) * up)
    ray = _unit(target - position)  # camera -> target, base frame
    y_hint = horizontal - (horizontal @ ray) * ray  # image down: towards the robot
    if np.linalg.norm(y_hint) < 1e-6:  # looking straight down
        y_hint = np.array([-1.0, 0.0, 0.0]) - ray[0] * ray
    y_axis = _unit(y_hint)
    x_axis = np.cross(y_axis, ray)
    R_centred = np.column_stack([x_axis, y_axis, ray])  # target on the optical axis
    # the target at row v_t: R = R_centred Rx(alpha), alpha = atan((v_t - cy) / fy)
    alpha = math.atan((target_row * intrinsics.height - intrinsics.cy) / intrinsics.fy)
    ca, sa = math.cos(alpha), math.sin(alpha)
    R = R_centred @ np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    R = _rotation_about(ray, roll) @ R
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = R, position
    return H


def search_hypotheses(config: ViewConfig) -> list[np.ndarray]:
    """Object poses H_0^o covering the (6.3) region: a grid of positions at the
    region's mid height, each at the yaw angles ``search_betas_deg``."""
    lo, hi = np.asarray(SCENARIO.object_xyz_min), np.asarray(SCENARIO.object_xyz_max)
    nx, ny = config.search_grid
    z = 0.5 * (lo[2] + hi[2])
    return [obj.transform_object_to_base([x, y, z], 0.0, math.radians(b), 0.0)
            for x in np.linspace(lo[0], hi[0], nx) for y in np.linspace(lo[1], hi[1], ny)
            for b in config.search_betas_deg]


class ViewPlanner:
    """The view choice of the module docstring for one camera."""

    def __init__(self, intrinsics: CameraIntrinsics, config: ViewConfig | None = None,
                 robot: Robot | None = None) -> None:
        self.intrinsics = intrinsics
        self.config = cfg = config or ViewConfig()
        self.robot = robot or Robot()
        self.occlusion = HandOcclusion(intrinsics)
        w = float(intrinsics.width)
        self._margin_px = cfg.image_margin * w
        self._min_side_px = cfg.min_side * w
        self._noise_px = cfg.corner_noise_px * w / 1024.0
        self._max_tilt = math.radians(cfg.max_tilt_deg)
        self._corners = obj.marker_corners_object()
        model = self.robot.model
        self._data = model.createData()
        #: frames that must stay clear above the target: h and the fingertips' links
        self._clearance_frames = [model.getFrameId(n) for n in ("hand", *FINGERTIP_LINKS)]

    # ------------------------------------------------------------ evaluation
    def seen_markers(self, transform_camera_to_base: np.ndarray,
                     transform_object_to_base: np.ndarray) -> tuple[int, ...]:
        """The markers a camera at H_0^c would see of an object at H_0^o."""
        H_co = np.linalg.solve(transform_camera_to_base, transform_object_to_base)
        views = marker_views(H_co, self.intrinsics, self.occlusion)
        return tuple(m for m, v in sorted(views.items()) if self._seen(v))

    def _seen(self, view: MarkerView) -> bool:
        return view.seen(self._margin_px, self._max_tilt, self._min_side_px)

    def predicted_std(self, transform_camera_to_base: np.ndarray,
                      transform_object_to_base: np.ndarray,
                      markers: Sequence[int]) -> tuple[float, float]:
        """Predicted PnP 1-sigma [m], [rad] from the corners of ``markers``."""
        if not markers:
            return math.inf, math.inf
        H_co = np.linalg.solve(transform_camera_to_base, transform_object_to_base)
        pts = np.concatenate([self._corners[m] for m in markers])
        return pose_std(pts, H_co, self.intrinsics.matrix(), self._noise_px)

    def _joints(self, H_cam: np.ndarray, q_now: np.ndarray) -> np.ndarray | None:
        try:
            q = ik.solve(H_cam, frame="camera", q_ref=q_now, margin=self.config.ik_margin)
        except ik.IKError:
            return None
        return q if abs(q[5]) <= math.radians(self.config.q6_max_deg) else None

    @staticmethod
    def move_time(q_from: np.ndarray, q_to: np.ndarray) -> float:
        """Lower bound [s] of a move's duration: the slowest joint at its qd_max."""
        return float(np.max(np.abs(np.asarray(q_to) - np.asarray(q_from)) / QD_MAX))

    def _candidates(self, target: np.ndarray, distances: Sequence[float]):
        cfg = self.config
        for r in distances:
            for el in cfg.elevations_deg:
                for az in cfg.azimuths_deg:
                    for roll in cfg.rolls_deg:
                        params = {"distance_m": r, "elevation_deg": el, "azimuth_deg": az,
                                  "roll_deg": roll}
                        yield params, camera_pose_looking_at(
                            target, r, math.radians(el), math.radians(az),
                            math.radians(roll), self.intrinsics, cfg.target_row)

    # ------------------------------------------------------------ choice
    def view_for_pose(self, q_now: np.ndarray, transform_object_to_base: np.ndarray,
                      rough: bool = False) -> View:
        """The quickest view that sees ``min_markers`` markers of the object at H_0^o
        well conditioned (module docstring); ``rough``: also for the pose shifted by
        +-``pose_uncertainty_m`` along base x and y. Raises ``ViewError``."""
        return self.views_for_pose(q_now, transform_object_to_base, rough, limit=1)[0]

    def views_for_pose(self, q_now: np.ndarray, transform_object_to_base: np.ndarray,
                       rough: bool = False, limit: int = 5) -> list[View]:
        """The ``limit`` quickest views of ``view_for_pose``, quickest first (the next
        ones for when the move to the first loses the object, ``keeps_in_view``)."""
        cfg = self.config
        H_o = np.asarray(transform_object_to_base, dtype=float)
        q_now = np.asarray(q_now, dtype=float)
        poses = [H_o]
        if rough:
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                H = H_o.copy()
                H[:2, 3] += cfg.pose_uncertainty_m * np.array([dx, dy])
                poses.append(H)
        target = H_o[:3, :3] @ MARKER_CENTROID_OBJECT + H_o[:3, 3]
        found: list[View] = []
        for params, H_cam in self._candidates(target, cfg.distances_m):
            q = self._joints(H_cam, q_now)
            if q is None:
                continue
            t_move = self.move_time(q_now, q)
            if len(found) >= limit and t_move > found[-1].move_time_s + 1e-9:
                continue
            seen = self.seen_markers(H_cam, H_o)
            if len(seen) < cfg.min_markers or any(
                    len(self.seen_markers(H_cam, H)) < cfg.min_markers for H in poses[1:]):
                continue
            std_t, std_r = self.predicted_std(H_cam, H_o, seen)
            if std_t > cfg.max_translation_std or std_r > math.radians(cfg.max_rotation_std_deg):
                continue
            found.append(View(q, H_cam, target, seen, std_t, std_r, t_move, "pose",
                              params=params))
            found.sort(key=lambda v: (v.move_time_s, v.translation_std))
            del found[limit:]
        if not found:
            raise ViewError("no view within the joint limits sees "
                            f"{cfg.min_markers} markers of the object well conditioned")
        return found

    def move_problem(self, spline, view: View, for_pose: bool) -> str | None:
        """Why the move ``spline`` (a (4.46) move's 21-channel spline, joints first) to
        ``view`` is refused, or None: the hand too low (``clear_of_target``), or, for a
        pose, the target lost from the image (``keeps_in_view``), at ``PATH_SAMPLES``."""
        path = spline.evaluate(np.linspace(*spline.domain, PATH_SAMPLES))[:, :7]
        q6_bound = max(math.radians(self.config.q6_max_deg), abs(path[0, 5]))
        if np.any(np.abs(path[:, 5]) > q6_bound + 1e-9):
            return "every move to a view folds the wrist into link 5 (|q6| too large)"
        if not self.clear_of_target(path, view.target_in_base):
            return "every move to a view brings the hand too close to the object"
        if for_pose and not self.keeps_in_view(path, view.target_in_base):
            return "every move to a view loses the object from the image"
        return None

    def clear_of_target(self, q_path: np.ndarray, target_in_base: np.ndarray) -> bool:
        """Whether the fingertips (and the hand's frame h) stay ``clearance_m`` above the
        point looked at along the joint vectors ``q_path`` (N, 7): a move without the
        lift (4.45) may go down, and nothing else keeps it off the object and its
        support (the candidate views themselves are 0.37 m or more above the target)."""
        floor = float(np.asarray(target_in_base, dtype=float)[2]) + self.config.clearance_m
        model, data = self.robot.model, self._data
        for q in np.asarray(q_path, dtype=float):
            pin.framesForwardKinematics(model, data, q)
            if min(data.oMf[i].translation[2] for i in self._clearance_frames) < floor:
                return False
        return True

    def keeps_in_view(self, q_path: np.ndarray, target_in_base: np.ndarray,
                      margin_px: float = 0.0) -> bool:
        """Whether the point ``target_in_base`` [m], once it projects into the image (by
        ``margin_px``) along the joint vectors ``q_path`` (N, 7), stays there to the end
        (issue 14: a move that keeps a rough estimate in view; the markers' centroid of
        a pose seen by one marker can start just outside the image)."""
        target = np.append(np.asarray(target_in_base, dtype=float), 1.0)
        hi = np.array([self.intrinsics.width - 1.0, self.intrinsics.height - 1.0]) - margin_px
        seen = False
        for q in np.asarray(q_path, dtype=float):
            uv = project(np.linalg.solve(self.robot.fk(q, "camera"), target)[:3],
                         self.intrinsics)  # NaN behind the camera
            inside = bool(np.all(uv >= margin_px) and np.all(uv <= hi))
            if seen and not inside:
                return False
            seen = seen or inside
        return seen

    def covered(self, transform_camera_to_base: np.ndarray,
                hypotheses: Sequence[np.ndarray]) -> np.ndarray:
        """Per hypothesis H_0^o, whether a camera at H_0^c would see at least
        ``search_min_markers`` markers of it."""
        need = self.config.search_min_markers
        return np.array([len(self.seen_markers(transform_camera_to_base, H)) >= need
                         for H in hypotheses])

    def search_view(self, q_now: np.ndarray, q_taken: Sequence[np.ndarray],
                    hypotheses: Sequence[np.ndarray] | None = None) -> View:
        """The next view of the search over the (6.3) region (module docstring), given
        the joint vectors of the views already taken (the current one included).
        Raises ``ViewError`` when no view covers a hypothesis the taken ones miss."""
        cfg = self.config
        hyps = list(search_hypotheses(cfg) if hypotheses is None else hypotheses)
        q_now = np.asarray(q_now, dtype=float)
        done = np.zeros(len(hyps), dtype=bool)
        for q in q_taken:
            done |= self.covered(self.robot.fk(np.asarray(q, dtype=float), "camera"), hyps)
        rest = [h for h, d in zip(hyps, done, strict=True) if not d]
        if not rest:
            raise ViewError(f"the views taken cover all {len(hyps)} poses of the region")
        targets = np.array([h[:3, :3] @ MARKER_CENTROID_OBJECT + h[:3, 3] for h in rest])
        target = targets.mean(axis=0)
        best: View | None = None
        for params, H_cam in self._candidates(target, cfg.search_distances_m):
            q = self._joints(H_cam, q_now)
            if q is None:
                continue
            gain = int(self.covered(H_cam, rest).sum())
            if gain == 0:
                continue
            t_move = self.move_time(q_now, q)
            if best is None or (-gain, t_move) < (-best.covers, best.move_time_s):
                best = View(q, H_cam, target, (), math.inf, math.inf, t_move, "search",
                            covers=gain, params=params)
        if best is None:
            raise ViewError(f"no view within the joint limits sees any of the {len(rest)} "
                            "poses of the region the views taken miss")
        return best
