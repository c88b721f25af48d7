"""The camera sensor model: what the real camera makes of the ideal render (issue 13).

Pure numpy/OpenCV, no PyBullet: ``services.sim.node`` feeds it the pinhole render
(3.1)-(3.5) of ``services.sim.camera`` and the camera's motion. In the order light
takes through the camera:

1. **motion blur** (:func:`motion_blur`): the global shutter (Sec. 2.1.4) integrates
   the scene over the exposure time T_e while the eye-in-hand camera moves. The image
   motion of a point at normalised image coordinates (x, y) and depth Z under the
   camera twist (v, omega) is the interaction matrix of the pinhole model (the
   derivative of (3.1)-(3.3) for a static point)

       x' = -v_x / Z + x v_z / Z + x y w_x - (1 + x^2) w_y + y w_z
       y' = -v_y / Z + y v_z / Z + (1 + y^2) w_x - x y w_y - x w_z,

   times (fx, fy) T_e in pixels. Per tile (``tiles`` x ``tiles``) one linear kernel of
   that length and direction, centred (the render is the mid-exposure image), is
   convolved with the tile; Z is one representative depth (the object's). The scene's
   own motion (the object) is not modelled: in the grasping task it is static.
2. **lens distortion** (:class:`Distortion`): the Brown-Conrady model of OpenCV with
   (k1, k2, p1, p2, k3) on the normalised image plane. The render is the undistorted
   image; the true image at distorted pixel u_d shows what the pinhole image shows at
   undistort(u_d). The remap is computed once per intrinsics and coefficients.
   Blur before distortion is exact for a fixed map (averaging and remapping commute).
3. **lighting and noise** (:func:`expose`): the render's 8-bit value p is the nominal
   irradiance; the pixel collects mu = g p / 255 * N_fw electrons (g the episode's
   lighting gain, N_fw the full well that maps to 255 DN at 0 dB gain), shot noise
   (Poisson; for mu >= 30 e- its Gaussian approximation N(mu, mu), drawn together
   with the read noise N(0, sigma_r^2) [e-] as one Gaussian, 5x faster), clipped to [0, N_fw]
   (saturation) and quantised to 8 bit. The thesis' camera is a colour camera (the
   "c" of avA1000-100gc): every photosite sits under one filter of a Bayer mosaic
   (:func:`bayer_mosaic`, R G / G B from the top-left pixel) and collects one value,
   so the noise is drawn per photosite, once per pixel, and the colour image is
   demosaiced from it (:func:`demosaic`, OpenCV's bilinear demosaicing, which keeps
   each photosite's own value inside the image; its one-pixel border copies the next
   row or column): the interpolated channels carry spatially correlated
   noise, as a real colour camera's do. One draw per pixel instead of three also
   makes the noise, the largest cost of the sensor model, three times cheaper.
   Without noise (lighting alone) the gain is applied to the colour image.

Each effect follows its switch of :class:`models.realism.CameraRealism`; with all off
:meth:`CameraSensor.apply` returns its input unchanged. The frame generator
(:func:`frame_rng`) is seeded with the episode seed and the frame's step index, so a
run is reproducible frame by frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from models.params import CameraIntrinsics
from models.realism import CameraRealism

__all__ = ["CameraMotion", "CameraSensor", "Distortion", "bayer_mosaic", "blur_kernel",
           "camera_twist", "demosaic", "expose", "frame_rng", "image_motion_px", "motion_blur"]

FloatArray = NDArray[np.float64]
#: salt of the per-frame noise generator
FRAME_SALT = 0xF4A3
#: below this mean [e-] shot noise is drawn exactly (Poisson), above as N(mu, mu)
POISSON_EXACT_BELOW = 30.0
#: image motion [px] below which a tile is left unblurred
MIN_BLUR_PX = 1e-3


def frame_rng(episode_seed: int, frame_index: int) -> np.random.Generator:
    """The generator of one frame's noise: seeded by the episode seed and frame index."""
    return np.random.default_rng(np.random.SeedSequence(
        [FRAME_SALT, int(episode_seed), int(frame_index)]))


# ---------------------------------------------------------------------- distortion
class Distortion:
    """The true lens distortion as a remap of the pinhole render (computed once).

    ``coeffs`` (k1, k2, p1, p2, k3) of OpenCV's model; all zero: the identity (the
    image is returned as it is).
    """

    def __init__(self, intrinsics: CameraIntrinsics, coeffs) -> None:
        self.intrinsics = intrinsics
        self.coeffs = np.asarray(coeffs, dtype=np.float64).reshape(5)
        self.identity = not np.any(self.coeffs)
        self.map_x: NDArray[np.float32] | None = None
        self.map_y: NDArray[np.float32] | None = None
        if not self.identity:
            self.map_x, self.map_y = self._maps()

    def _maps(self) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """For each distorted pixel (u_d, v_d), the pinhole pixel it shows."""
        K = self.intrinsics.matrix()
        w, h = self.intrinsics.width, self.intrinsics.height
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
        ideal = cv2.undistortPoints(pts, K, self.coeffs, None, None, K, crit).reshape(h, w, 2)
        return (np.ascontiguousarray(ideal[..., 0], dtype=np.float32),
                np.ascontiguousarray(ideal[..., 1], dtype=np.float32))

    def apply(self, image: np.ndarray) -> np.ndarray:
        """The distorted image (bilinear; outside the render the border is repeated)."""
        if self.identity:
            return image
        return cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)


# ------------------------------------------------------------------------- blur
def camera_twist(transform_camera_to_base_a: np.ndarray, transform_camera_to_base_b: np.ndarray,
                 dt: float) -> tuple[FloatArray, FloatArray]:
    """(v [m/s], omega [rad/s]) of the camera in its own frame, from its poses H_0^c at
    two instants dt [s] apart (first-order: the relative motion H_a^-1 H_b / dt)."""
    D = np.linalg.inv(transform_camera_to_base_a) @ transform_camera_to_base_b
    omega = Rotation.from_matrix(D[:3, :3]).as_rotvec() / dt
    return D[:3, 3] / dt, omega


def image_motion_px(v: np.ndarray, omega: np.ndarray, depth: float,
                    intrinsics: CameraIntrinsics, u: float, v_px: float,
                    duration: float) -> tuple[float, float]:
    """Image motion (du, dv) [px] over ``duration`` [s] of a static point seen at pixel
    (u, v_px) at ``depth`` [m], camera twist (v, omega) in the camera frame (module
    docstring: the interaction matrix of (3.1)-(3.3))."""
    K = intrinsics
    x, y = (u - K.cx) / K.fx, (v_px - K.cy) / K.fy
    vx, vy, vz = (float(a) for a in v)
    wx, wy, wz = (float(a) for a in omega)
    xd = (-vx + x * vz) / depth + x * y * wx - (1 + x * x) * wy + y * wz
    yd = (-vy + y * vz) / depth + (1 + y * y) * wx - x * y * wy - x * wz
    return K.fx * xd * duration, K.fy * yd * duration


def blur_kernel(du: float, dv: float) -> NDArray[np.float32] | None:
    """Linear motion-blur kernel for an image motion (du, dv) [px] centred on the
    kernel's middle pixel (uniform over the segment, bilinear splats); sums to 1.
    None for a motion below ``MIN_BLUR_PX`` (no blur)."""
    length = math.hypot(du, dv)
    if length < MIN_BLUR_PX:
        return None
    half = int(math.ceil(max(abs(du), abs(dv)) / 2.0)) + 1
    size = 2 * half + 1
    k = np.zeros((size, size), dtype=np.float64)
    n = max(2, int(math.ceil(length * 4)))
    s = (np.arange(n) + 0.5) / n - 0.5  # uniform over [-1/2, 1/2]
    xs, ys = half + s * du, half + s * dv
    x0, y0 = np.floor(xs).astype(int), np.floor(ys).astype(int)
    fx, fy = xs - x0, ys - y0
    for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                        (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (y0 + dy, x0 + dx), wgt)
    return (k / k.sum()).astype(np.float32)


def motion_blur(image: np.ndarray, v: np.ndarray, omega: np.ndarray, depth: float,
                intrinsics: CameraIntrinsics, exposure_time: float,
                tiles: int = 4) -> np.ndarray:
    """The image blurred by the camera motion during the exposure, one kernel per tile
    (evaluated at the tile's centre); the input when nothing moves."""
    h, w = image.shape[:2]
    out = None
    ys = [round(i * h / tiles) for i in range(tiles + 1)]
    xs = [round(i * w / tiles) for i in range(tiles + 1)]
    for y0, y1 in zip(ys[:-1], ys[1:], strict=True):
        for x0, x1 in zip(xs[:-1], xs[1:], strict=True):
            du, dv = image_motion_px(v, omega, depth, intrinsics, (x0 + x1 - 1) / 2,
                                     (y0 + y1 - 1) / 2, exposure_time)
            kernel = blur_kernel(du, dv)
            if kernel is None:
                continue
            if out is None:
                out = image.copy()
            r = kernel.shape[0] // 2
            a0, a1, b0, b1 = max(y0 - r, 0), min(y1 + r, h), max(x0 - r, 0), min(x1 + r, w)
            patch = cv2.filter2D(image[a0:a1, b0:b1], -1, kernel,
                                 borderType=cv2.BORDER_REPLICATE)
            out[y0:y1, x0:x1] = patch[y0 - a0:y1 - a0, x0 - b0:x1 - b0]
    return image if out is None else out


# ----------------------------------------------------------------- light and noise
def bayer_mosaic(image: np.ndarray) -> np.ndarray:
    """The photosites' values (H, W) uint8 of a BGR image under an R G / G B mosaic
    (top-left pixel red; module docstring item 3)."""
    raw = np.empty(image.shape[:2], dtype=np.uint8)
    raw[0::2, 0::2] = image[0::2, 0::2, 2]  # red
    raw[0::2, 1::2] = image[0::2, 1::2, 1]  # green
    raw[1::2, 0::2] = image[1::2, 0::2, 1]  # green
    raw[1::2, 1::2] = image[1::2, 1::2, 0]  # blue
    return raw


def demosaic(raw: np.ndarray) -> np.ndarray:
    """The BGR image (H, W, 3) of :func:`bayer_mosaic`'s photosites (bilinear; OpenCV
    names this top-left-red layout ``BayerBG``)."""
    return cv2.cvtColor(raw, cv2.COLOR_BayerBG2BGR)


def expose(image: np.ndarray, gain: float, rng: np.random.Generator | None,
           full_well_e: float, read_noise_e: float) -> np.ndarray:
    """8-bit image (any shape: the photosites, or a colour image without noise) after
    lighting gain, shot + read noise [e-] and quantisation.

    ``rng`` None: no noise (only the gain, saturating at 255).
    """
    scale = full_well_e / 255.0  # [e- / DN]
    mu = image.astype(np.float32)
    mu *= np.float32(gain * scale)  # [e-]
    if rng is None:
        e = mu
    else:
        # shot N(mu, mu) and read N(0, sigma_r^2) are independent: one Gaussian draw
        sigma = mu + np.float32(read_noise_e**2)
        np.sqrt(sigma, out=sigma)
        e = rng.standard_normal(mu.shape, dtype=np.float32)
        e *= sigma
        e += mu
        low = mu < POISSON_EXACT_BELOW
        if np.any(low):
            n = int(np.count_nonzero(low))
            e[low] = (rng.poisson(mu[low]).astype(np.float32)
                      + np.float32(read_noise_e) * rng.standard_normal(n, dtype=np.float32))
    np.clip(e, 0.0, full_well_e, out=e)
    # e >= 0 now, so the absolute value is a no-op; rounds to nearest, saturates at 255
    return cv2.convertScaleAbs(e, alpha=1.0 / scale)


# ------------------------------------------------------------------------ sensor
@dataclass(frozen=True)
class CameraMotion:
    """The camera's motion during one exposure: twist in the camera frame, depth."""

    v: FloatArray  # [m/s]
    omega: FloatArray  # [rad/s]
    depth: float  # [m] representative depth of the scene (the object's)


class CameraSensor:
    """The whole sensor path of :class:`~models.realism.CameraRealism` (see module)."""

    def __init__(self, camera: CameraRealism) -> None:
        self.camera = camera
        self._distortion: Distortion | None = None

    def distortion(self, intrinsics: CameraIntrinsics) -> Distortion:
        """The remap for ``intrinsics`` (cached until the intrinsics change)."""
        d = self._distortion
        if d is None or d.intrinsics != intrinsics:
            d = self._distortion = Distortion(intrinsics, self.camera.true_distortion())
        return d

    def apply(self, image: np.ndarray, intrinsics: CameraIntrinsics, *,
              lighting_gain: float = 1.0, motion: CameraMotion | None = None,
              rng: np.random.Generator | None = None) -> np.ndarray:
        """The camera's image of the pinhole render ``image`` (BGR uint8)."""
        cam = self.camera
        out = image
        if cam.blur and motion is not None:
            out = motion_blur(out, motion.v, motion.omega, motion.depth, intrinsics,
                              cam.exposure_time, cam.blur_tiles)
        if cam.distortion:
            out = self.distortion(intrinsics).apply(out)
        gain = lighting_gain if cam.lighting else 1.0
        if cam.noise:
            raw = expose(bayer_mosaic(out), gain, rng, cam.full_well_e, cam.read_noise_e)
            out = demosaic(raw)
        elif gain != 1.0:
            out = expose(out, gain, None, cam.full_well_e, cam.read_noise_e)
        return out
