"""Camera images: a small typed JSON header plus raw pixel bytes (never JSON arrays)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field, FiniteFloat, model_validator

from schemas.types import PosFloat, WireModel

#: Channels implied by each supported encoding.
ENCODING_CHANNELS: dict[str, int] = {"bgr8": 3, "rgb8": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}


class ImageHeader(WireModel):
    """Header of a raw 8-bit image: size, pixel encoding, exposure stamp, pinhole intrinsics.

    Pixels are row-major (H, W, C) uint8, ``width * height * channels`` bytes, carried
    after the JSON header in the binary frame (see :mod:`schemas.wire`). Intrinsics are
    in pixels for the OpenCV camera frame (x right, y down, z forward).
    """

    width: int = Field(ge=1, le=16384)  # [px]
    height: int = Field(ge=1, le=16384)  # [px]
    channels: int = Field(ge=1, le=4)
    encoding: Literal["bgr8", "rgb8", "mono8", "rgba8", "bgra8"]
    exposure_stamp: FiniteFloat  # [s] sim time of exposure
    fx: PosFloat  # [px]
    fy: PosFloat  # [px]
    cx: FiniteFloat  # [px]
    cy: FiniteFloat  # [px]
    frame_id: Literal["opencv"] = "opencv"
    #: issue 19: the episode, the frame's number in it (1, 2, ...; 0 unknown) and the sim
    #: time it was released at (after exposure, readout and delivery)
    episode: int = Field(default=0, ge=0)
    frame_index: int = Field(default=0, ge=0)
    release_stamp: FiniteFloat | None = None  # [s sim]

    @model_validator(mode="after")
    def _channels_match(self) -> ImageHeader:
        if ENCODING_CHANNELS[self.encoding] != self.channels:
            raise ValueError(
                f"encoding {self.encoding!r} has {ENCODING_CHANNELS[self.encoding]} channels, "
                f"header says {self.channels}"
            )
        return self

    @property
    def nbytes(self) -> int:
        """Number of pixel bytes the header announces."""
        return self.width * self.height * self.channels


@dataclass(frozen=True, eq=False)
class CameraImage:
    """An image: its header and an (H, W, C) uint8 pixel array.

    A decoded image's ``pixels`` is a read-only view into the received buffer (no copy).
    """

    header: ImageHeader
    pixels: np.ndarray

    def __post_init__(self) -> None:
        h = self.header
        p = self.pixels
        if not isinstance(p, np.ndarray) or p.dtype != np.uint8:
            raise ValueError("pixels must be a numpy uint8 array")
        if p.shape != (h.height, h.width, h.channels):
            raise ValueError(
                f"pixels shape {p.shape} != header (H, W, C) = {(h.height, h.width, h.channels)}"
            )

    @classmethod
    def from_array(
        cls,
        pixels: np.ndarray,
        *,
        encoding: str,
        exposure_stamp: float,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        episode: int = 0,
        frame_index: int = 0,
        release_stamp: float | None = None,
    ) -> CameraImage:
        """Build an image from an (H, W, C) or (H, W) uint8 array."""
        arr = np.asarray(pixels)
        if arr.ndim == 2:
            arr = arr[:, :, None]
        if arr.ndim != 3:
            raise ValueError(f"pixels must be (H, W, C) or (H, W), got shape {arr.shape}")
        header = ImageHeader(
            width=arr.shape[1],
            height=arr.shape[0],
            channels=arr.shape[2],
            encoding=encoding,
            exposure_stamp=float(exposure_stamp),
            fx=float(fx),
            fy=float(fy),
            cx=float(cx),
            cy=float(cy),
            episode=int(episode),
            frame_index=int(frame_index),
            release_stamp=None if release_stamp is None else float(release_stamp),
        )
        return cls(header=header, pixels=arr)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraImage):
            return NotImplemented
        return self.header == other.header and np.array_equal(self.pixels, other.pixels)

    __hash__ = None  # type: ignore[assignment]
