"""What the sim logs into the run's Rerun recording: the robot model (URDF), the
object's shape and the camera's pinhole once; the joint transforms and joint plots at
the record rate; each camera frame with the camera pose at its exposure time."""

from __future__ import annotations

import numpy as np
import rerun as rr

from common.recording import Recorder
from models import grasp_object
from models.robot_description import finger_joint_values
from models.urdf import urdf_path
from services.sim.core import SimCore

__all__ = ["SimSceneLog"]


class SimSceneLog:
    """The sim's part of the recording (module docstring)."""

    def __init__(self, rec: Recorder, core: SimCore, record_every: int) -> None:
        self.rec, self.core, self.record_every = rec, core, record_every
        self._urdf_joints: list = []

    def log_static(self) -> None:
        """The robot model (URDF), the object's shape and the camera's pinhole, once."""
        tree = rr.urdf.UrdfTree.from_file_path(str(urdf_path()), entity_path_prefix="world/robot")
        tree.log_urdf_to_recording(recording=self.rec.stream)
        self._urdf_joints = [j for j in tree.joints() if j.joint_type == "revolute"]
        parts = grasp_object.BOX_PARTS
        self.rec.log("world/object_truth/shape", rr.Boxes3D(
            half_sizes=[p.half_extents for p in parts], centers=[p.centre for p in parts],
            colors=[(190, 190, 200)] * len(parts)), static=True)
        intr = self.core.config.intrinsics()
        self.rec.log("world/camera/image", rr.Pinhole(
            image_from_camera=intr.matrix(), resolution=[intr.width, intr.height],
            camera_xyz=rr.ViewCoordinates.RDF), static=True)

    def record_step(self) -> None:
        """The sim time of this step; every ``record_every`` steps the joints."""
        core, k, rec = self.core, self.core.step_index, self.rec
        rec.time(core.time)
        if self.record_every and k % self.record_every == 0:
            s = core.arm_state()
            values = dict(zip([f"iiwa_joint_{i + 1}" for i in range(7)], s.q, strict=True))
            values.update(finger_joint_values(s.q_h))
            for joint in self._urdf_joints:
                if joint.name in values:
                    rec.log(f"tf/{joint.name}", joint.compute_transform(float(values[joint.name]),
                                                                        clamp=False))
            rec.scalars("plots/sim/q", s.q)
            rec.scalars("plots/sim/tau_measured", s.tau_measured)
            rec.scalars("plots/sim/q_h", s.q_h)

    def record_frame(self, t_exposure: float, transform_camera_to_base: np.ndarray,
                     image: np.ndarray) -> None:
        """The camera pose and the frame at its exposure time [s sim]."""
        self.rec.time(t_exposure)
        self.rec.transform("world/camera", transform_camera_to_base)
        self.rec.image_bgr("world/camera/image", image)
