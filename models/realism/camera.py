"""Camera part of the realism profile (issue 13, item 1).

Owner: the camera sensor model (``services.sim.camera_sensor``, applied by the sim node)
and the vision service's calibration. Values are of the class of the thesis' camera
(Basler avA1000-100gc, 1024 x 1024, global shutter, GigE, Sec. 2.1.4; its sensor is the
Kodak / ON Semiconductor KAI-01050 interline CCD); each field's source or reason is in
docs/models.md ("Realism profile: camera").

Truth and calibration: the sim renders with the *true* pinhole (Table A.4, the image
header's intrinsics) and the true distortion ``distortion_coeffs``. The vision service
works with :meth:`CameraRealism.calibration_result` - what a chessboard calibration in the lab
would have given (A.1.4): the truth perturbed by a calibration error drawn from the
service's ``--calibration-seed``. With ``calibration`` off it gets the exact values.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

#: salt of the calibration generator (its stream differs from every episode draw)
CALIBRATION_SALT = 0xCA1B
#: the image width [px] the pixel-valued calibration errors refer to (Table A.4)
FULL_WIDTH = 1024


@dataclass(frozen=True)
class CameraDraw:
    """Per-episode camera values."""

    lighting_gain: float = 1.0  # [-] scene brightness relative to nominal


@dataclass(frozen=True)
class CameraCalibration:
    """What the vision service believes about the camera (a calibration result).

    Relative focal factors, principal point offsets [px of the 1024^2 image] and the
    OpenCV distortion coefficients (k1, k2, p1, p2, k3) of the normalised image plane
    (so they hold for a scaled image too).
    """

    fx_factor: float = 1.0  # [-] calibrated fx / true fx
    fy_factor: float = 1.0  # [-]
    cx_offset_px: float = 0.0  # [px at 1024 wide] calibrated cx - true cx
    cy_offset_px: float = 0.0  # [px at 1024 wide]
    distortion_coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def intrinsics(self, fx: float, fy: float, cx: float, cy: float,
                   width: int) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) [px] the calibration gives for an image ``width`` px wide
        whose true pinhole (3.4) is (fx, fy, cx, cy)."""
        s = width / FULL_WIDTH
        return (fx * self.fx_factor, fy * self.fy_factor, cx + s * self.cx_offset_px,
                cy + s * self.cy_offset_px)

    @property
    def exact(self) -> bool:
        """Whether this is the truth of an ideal pinhole (no distortion, no error)."""
        return self == CameraCalibration()


@dataclass(frozen=True)
class CameraRealism:
    """Switches and values of the camera effects."""

    SWITCHES: ClassVar[tuple[str, ...]] = ("noise", "blur", "latency", "distortion",
                                           "calibration", "lighting")

    noise: bool = True  # shot + read noise
    blur: bool = True  # motion blur from the camera's motion during the exposure
    latency: bool = True  # delivery latency after the exposure
    distortion: bool = True  # lens distortion in the rendered image
    calibration: bool = True  # vision works with calibrated (not true) intrinsics
    lighting: bool = True  # per-episode lighting

    lighting_range: tuple[float, float] = (0.8, 1.2)  # [-] uniform gain range
    # --- sensor (KAI-01050 class CCD), shot + read noise
    full_well_e: float = 20000.0  # [e-] electrons that map to 255 DN (0 dB gain)
    read_noise_e: float = 12.0  # [e- rms] read noise
    # --- exposure and delivery
    exposure_time: float = 0.004  # [s] global shutter; the image stamp is mid-exposure
    delivery_latency: float = 0.020  # [s] exposure end -> image on the bus
    blur_tiles: int = 4  # [-] tiles per side with their own blur kernel
    # --- lens: true Brown-Conrady coefficients (OpenCV order k1, k2, p1, p2, k3)
    distortion_coeffs: tuple[float, float, float, float, float] = (
        -0.012, 0.002, 0.0002, -0.0001, 0.0)
    # --- calibration error (1 sigma, Gaussian, drawn per run from --calibration-seed)
    calib_focal_rel_std: float = 0.002  # [-] relative focal error
    calib_principal_std_px: float = 1.0  # [px at 1024 wide]
    calib_distortion_rel_std: float = 0.03  # [-] relative error of each coefficient

    def draw(self, rng: np.random.Generator) -> CameraDraw:
        """This episode's camera values (neutral for the effects that are off)."""
        gain = float(rng.uniform(*self.lighting_range))
        return CameraDraw(lighting_gain=gain if self.lighting else 1.0)

    # ------------------------------------------------------------------ truth
    def true_distortion(self) -> tuple[float, float, float, float, float]:
        """The lens' coefficients the sim distorts with (zeros with ``distortion`` off)."""
        return tuple(self.distortion_coeffs) if self.distortion else (0.0,) * 5

    @property
    def sensor_on(self) -> bool:
        """Whether any effect of the sim's image path (all but calibration) is on."""
        return any((self.noise, self.blur, self.latency, self.distortion, self.lighting))

    # ------------------------------------------------------------- calibration
    def calibration_result(self, seed: int = 0) -> CameraCalibration:
        """The calibration result the vision service works with, drawn for ``seed``.

        With ``calibration`` off: the exact values (true distortion, no error). The
        stream depends on ``seed`` only, so a run and a test with the same seed agree.
        """
        true = self.true_distortion()
        if not self.calibration:
            return CameraCalibration(distortion_coeffs=true)
        rng = np.random.default_rng(np.random.SeedSequence([CALIBRATION_SALT, int(seed)]))
        f = rng.normal(0.0, self.calib_focal_rel_std, 2)
        c = rng.normal(0.0, self.calib_principal_std_px, 2)
        d = rng.normal(0.0, self.calib_distortion_rel_std, 5)
        dist = tuple(float(k * (1.0 + e)) for k, e in zip(true, d, strict=True))
        return CameraCalibration(fx_factor=float(1.0 + f[0]), fy_factor=float(1.0 + f[1]),
                                 cx_offset_px=float(c[0]), cy_offset_px=float(c[1]),
                                 distortion_coeffs=dist)
