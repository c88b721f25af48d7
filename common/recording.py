"""Rerun logging shared by the services: one recording per run, one file per process.

Every process opens a ``Recorder`` with the run's recording id (launch.py hands it
down), writes ``<dir>/<service>.rrd`` and, with ``viewer``, streams to a live viewer
too; ``merge_recordings`` joins the files into the run's ``run.rrd`` (the Rerun viewer
shows them as one recording because they share the application and recording id).
Entity paths mirror the topics: ``world/...`` in the base frame, ``plots/...`` for
curves; the timeline is ``sim_time`` [s]. A disabled recorder (no directory) does
nothing, so the services can call it unconditionally.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from models.rotations import quat_from_matrix

APPLICATION_ID = "dyngrasp"


class Recorder:
    """A Rerun recording stream for one service (no-op when ``directory`` is None)."""

    def __init__(self, service: str, directory: Path | str | None, recording_id: str,
                 viewer: str | None = None) -> None:
        self.enabled = directory is not None
        self.service = service
        self.stream: rr.RecordingStream | None = None
        if not self.enabled:
            return
        path = Path(directory) / f"{service}.rrd"
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.stream = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        sinks: list = [rr.FileSink(str(path))]
        if viewer:
            sinks.append(rr.GrpcSink(viewer))
        self.stream.set_sinks(*sinks)

    # ----------------------------------------------------------------- basics
    def time(self, t: float) -> None:
        """Set the ``sim_time`` timeline [s] for what follows."""
        if self.stream is not None:
            self.stream.set_time("sim_time", duration=float(t))

    def log(self, entity: str, archetype: object, static: bool = False) -> None:
        """Log any Rerun archetype."""
        if self.stream is not None:
            self.stream.log(entity, archetype, static=static)

    def transform(self, entity: str, H: np.ndarray) -> None:
        """A 4x4 pose H (2.2) of ``entity`` in its parent entity."""
        if self.stream is None:
            return
        q = quat_from_matrix(H[:3, :3])  # [w, x, y, z]
        self.stream.log(entity, rr.Transform3D(
            translation=H[:3, 3], quaternion=rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]])))

    def scalars(self, entity: str, values: np.ndarray | list[float] | float) -> None:
        """Scalar curve(s) at the current time."""
        if self.stream is not None:
            self.stream.log(entity, rr.Scalars(np.atleast_1d(np.asarray(values, dtype=float))))

    def image_bgr(self, entity: str, image: np.ndarray, max_width: int = 512,
                  jpeg_quality: int = 85) -> None:
        """A camera image, downscaled to ``max_width`` and JPEG-encoded to keep files small."""
        if self.stream is None:
            return
        h, w = image.shape[:2]
        if w > max_width:
            image = cv2.resize(image, (max_width, int(round(h * max_width / w))),
                               interpolation=cv2.INTER_AREA)
        ok, jpg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        if ok:
            self.stream.log(entity, rr.EncodedImage(contents=jpg.tobytes(),
                                                    media_type="image/jpeg"))

    def close(self) -> None:
        """Flush and close the file."""
        if self.stream is not None:
            self.stream.flush()
            self.stream.disconnect()
            self.stream = None


def merge_recordings(parts: list[Path], out: Path) -> bool:
    """``rerun rrd merge`` the per-service files into ``out``; True on success."""
    parts = [p for p in parts if p.exists() and p.stat().st_size > 0]
    if not parts:
        return False
    rerun = Path(sys.executable).with_name("rerun")
    cmd = [str(rerun), "rrd", "merge", *map(str, parts), "-o", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    return proc.returncode == 0 and out.exists()


def verify_recording(path: Path) -> bool:
    """``rerun rrd verify``: the file loads and is correctly interpreted.

    The command also exits with 0 for an empty or non-Rerun file, reporting "0 files
    verified": the file counts as verified only when the command says it verified it."""
    rerun = Path(sys.executable).with_name("rerun")
    proc = subprocess.run([str(rerun), "rrd", "verify", str(path)], capture_output=True,
                          text=True, timeout=120)
    found = re.search(r"(\d+) files? verified without error", proc.stdout + proc.stderr)
    return proc.returncode == 0 and found is not None and int(found.group(1)) == 1
