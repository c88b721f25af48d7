"""Reusable validated field types: finite floats and fixed-length vectors.

Every vector is a plain ``list[float]`` on the wire (compact JSON array). Inputs may be
lists, tuples or numpy arrays; NaN and infinities are rejected everywhere.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, FiniteFloat

#: Tolerance on the norm of a unit quaternion, ``| |q| - 1 |``.
UNIT_QUATERNION_TOL = 1e-5


def _as_list(value: Any) -> Any:
    """Turn numpy arrays and tuples into lists; leave anything else to the validator."""
    tolist = getattr(value, "tolist", None)
    if tolist is not None and not isinstance(value, list):
        return tolist()
    if isinstance(value, tuple):
        return list(value)
    return value


def _vec(n: int) -> Any:
    return Annotated[
        list[FiniteFloat], BeforeValidator(_as_list), Field(min_length=n, max_length=n)
    ]


def _check_unit(q: list[float]) -> list[float]:
    norm = math.sqrt(sum(c * c for c in q))
    if abs(norm - 1.0) > UNIT_QUATERNION_TOL:
        raise ValueError(f"quaternion must have unit norm, got |q| = {norm:.6g}")
    return q


Vec3 = _vec(3)
Vec4 = _vec(4)
Vec6 = _vec(6)
Vec7 = _vec(7)
#: Variable-length finite vector.
VecN = Annotated[list[FiniteFloat], BeforeValidator(_as_list)]
#: Unit quaternion, Hamilton convention, scalar first: [w, x, y, z].
QuatWXYZ = Annotated[Vec4, AfterValidator(_check_unit)]
NonNegFloat = Annotated[FiniteFloat, Field(ge=0.0)]
PosFloat = Annotated[FiniteFloat, Field(gt=0.0)]
NonNegInt = Annotated[int, Field(ge=0)]


class WireModel(BaseModel):
    """Base of every JSON-carried model: strict, closed, finite."""

    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)


class Pose(WireModel):
    """A rigid transform: position [m] and unit quaternion [w, x, y, z] (Hamilton).

    The frames are named by the field that holds the pose, e.g. ``pose_obj_in_base``
    maps object coordinates to base coordinates: ``p_base = R(quat_wxyz) p_obj + position``.
    """

    position: Vec3
    quat_wxyz: QuatWXYZ
