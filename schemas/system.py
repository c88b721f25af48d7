"""Service heartbeats and the episode reset query."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, FiniteFloat, model_validator

from schemas.types import NonNegInt, Pose, Vec7, WireModel


class Status(WireModel):
    """Heartbeat of one service."""

    service: str = Field(min_length=1)
    state: Literal["starting", "ok", "degraded", "error", "stopping"]
    message: str = ""
    counters: dict[str, int] = Field(default_factory=dict)


class EpisodeResetRequest(WireModel):
    """Reset the simulation: a named start state or explicit ``q0`` (exactly one).

    The object is placed at ``pose_obj_in_base`` when given, else from ``seed``.
    """

    start_state: Literal["a", "b"] | None = None
    q0: Vec7 | None = None  # [rad]
    pose_obj_in_base: Pose | None = None
    seed: int | None = None

    @model_validator(mode="after")
    def _one_start(self) -> EpisodeResetRequest:
        if (self.start_state is None) == (self.q0 is None):
            raise ValueError("give exactly one of start_state and q0")
        return self


class EpisodeResetReply(WireModel):
    """Answer of the sim to a reset request."""

    ok: bool
    message: str = ""
    episode: NonNegInt = 0  # the sim's episode count after the reset (UnsafeEvent.episode)


class SyncProgress(WireModel):
    """Progress of one stage of a deterministic lockstep (issue 19, docs/determinism.md).

    Everything the stage will ever publish because of its inputs stamped up to
    ``stamp`` [s sim] of ``episode`` has been published before this message (a null
    message of conservative discrete-event simulation). ``final``: the stage makes no
    more decisions this episode (``stamp`` is then where it stopped).
    """

    service: str = Field(min_length=1)
    episode: NonNegInt
    stamp: FiniteFloat  # [s sim]
    final: bool = False


class SimHalt(WireModel):
    """Deterministic lockstep (issue 19): the sim stops stepping at ``t_halt`` [s sim] of
    ``episode`` (until the next reset), so that every service's figures of the episode
    stand still and are the same in every run."""

    episode: NonNegInt
    t_halt: FiniteFloat  # [s sim]
