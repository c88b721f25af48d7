"""The envelope every message carries."""

from __future__ import annotations

from pydantic import Field, FiniteFloat

from schemas.types import NonNegInt, WireModel

#: Version of the message contract. Bump on any incompatible change of a message.
SCHEMA_VERSION = 3  # 2: "rough" measurements and estimates, view requests (issue 14);
# 3: episodes, frame numbers and sync progress of the deterministic lockstep (issue 19)


class Envelope(WireModel):
    """Metadata carried by every message.

    ``stamp`` is simulation time [s] (the sim owns the clock); ``seq`` counts messages
    per publisher from 0, so receivers can detect gaps; ``valid`` is False when the
    sender knows the content is not usable (e.g. an estimator not yet converged).
    """

    schema_version: int = SCHEMA_VERSION
    stamp: FiniteFloat  # [s] sim time
    seq: NonNegInt
    source: str = Field(min_length=1, max_length=128)
    valid: bool = True
