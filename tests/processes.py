"""Helpers for tests that run services as OS processes."""

from __future__ import annotations

import subprocess


def stop_process(proc: subprocess.Popen, timeout: float = 15.0) -> None:
    """SIGTERM a test's service process, SIGKILL it if it does not exit in time."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def render_frame_from_b(scale: float, seed: int = 1):
    """One sim frame of the object (pose seed of (6.3)) from the start state (6.1b) at
    ``scale`` x 1024^2, and its truth H_c^o: (BGR image, 4x4)."""
    import numpy as np

    from models import grasp_object
    from models.params import CAMERA, HAND, SCENARIO
    from services.sim.world import World

    world = World()
    try:
        world.reset(np.asarray(SCENARIO.q0_b), np.asarray(HAND.q_h0),
                    grasp_object.random_object_pose(seed))
        image = world.render(CAMERA.scaled(scale))
        truth = (np.linalg.inv(world.transform_camera_to_base())
                 @ world.transform_object_to_base())
    finally:
        world.close()
    return image, truth
