"""Injected faults: one grammar for ``launch.py --inject`` and the services' ``--fault``.

A fault is ``KIND[:ARG]@T0[-T1]`` with T0, T1 episode sim times [s]:

=====================  ========  =======================================================
spec                   service   effect
=====================  ========  =======================================================
``kill:<svc>@t``       launch    SIGKILL the service's process group at t (restarted)
``term:<svc>@t``       launch    SIGTERM it at t (restarted)
``drop[:p]@t0-t1``     sim       drop a fraction p (default 0.5) of the camera frames
``occlude@t0-t1``      sim       paint over the object in the image (markers hidden)
``false[:p]@t0-t1``    vision    replace a fraction p (default 0.5) of the detections by
                                 false ones, 5-50 cm away from the measured pose
``update_fail@t0-t1``  planner   every online update fails (IK/QP): the last plan stays
``update_stale@t0-t1``  planner  also send each update again with an old base revision
``update_reorder@t0-t1`` planner send updates pairwise in swapped order
``update_duplicate@t0-t1`` planner send every update twice
=====================  ========  =======================================================

A window without T1 is open-ended (``drop@2`` drops from t = 2 s on). The services
take their own kinds from a repeated ``--fault SPEC`` argument and ask
:func:`active` at each event whether a fault applies.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from common.errors import FaultSpecError

__all__ = ["KINDS", "SERVICES", "Fault", "FaultSpecError", "FractionPicker", "active",
           "add_fault_argument", "for_service", "parse_fault"]

SERVICES = ("sim", "vision", "estimator", "planner", "controller")

#: kind -> (service that carries it out, takes an argument, default argument)
KINDS: dict[str, tuple[str, bool, float | None]] = {
    "kill": ("launch", True, None),
    "term": ("launch", True, None),
    "drop": ("sim", True, 0.5),
    "occlude": ("sim", False, None),
    "false": ("vision", True, 0.5),
    "update_fail": ("planner", False, None),
    "update_stale": ("planner", False, None),
    "update_reorder": ("planner", False, None),
    "update_duplicate": ("planner", False, None),
}


@dataclass(frozen=True)
class Fault:
    """One injected fault, active for episode sim times t0 <= t < t1."""

    kind: str
    t0: float  # [s sim]
    t1: float = math.inf  # [s sim]
    target: str | None = None  # kill/term: the service to signal
    fraction: float | None = None  # drop/false: fraction of frames affected

    @property
    def service(self) -> str:
        """Who carries the fault out ("launch" for kill/term)."""
        return KINDS[self.kind][0]

    def active(self, t: float) -> bool:
        """Whether the fault applies at sim time t [s]."""
        return self.t0 <= t < self.t1

    def spec(self) -> str:
        """The spec text this fault parses from (round trip of :func:`parse_fault`)."""
        head = self.kind
        if self.target is not None:
            head += f":{self.target}"
        elif self.fraction is not None:
            head += f":{self.fraction:g}"
        window = f"{self.t0:g}" if math.isinf(self.t1) else f"{self.t0:g}-{self.t1:g}"
        return f"{head}@{window}"


def parse_fault(text: str) -> Fault:
    """``KIND[:ARG]@T0[-T1]`` -> Fault; raises FaultSpecError with the reason."""
    if "@" not in text:
        raise FaultSpecError(f"fault {text!r} needs KIND[:ARG]@T0[-T1] (e.g. kill:vision@4.0)")
    head, window = text.rsplit("@", 1)
    kind, _, arg = head.partition(":")
    if kind not in KINDS:
        raise FaultSpecError(f"fault kind must be one of {sorted(KINDS)}, got {kind!r}")
    _, takes_arg, default = KINDS[kind]
    if arg and not takes_arg:
        raise FaultSpecError(f"fault {kind!r} takes no argument, got {arg!r}")
    try:
        t0_text, _, t1_text = window.partition("-")
        t0 = float(t0_text)
        t1 = float(t1_text) if t1_text else math.inf
    except ValueError:
        raise FaultSpecError(f"fault window must be T0 or T0-T1 in sim seconds, "
                             f"got {window!r}") from None
    if not (math.isfinite(t0) and t0 >= 0.0 and t1 > t0):
        raise FaultSpecError(f"fault window needs 0 <= T0 < T1, got {window!r}")
    target: str | None = None
    fraction: float | None = None
    if kind in ("kill", "term"):
        if arg not in SERVICES:
            raise FaultSpecError(f"fault {kind!r} needs a service of {SERVICES}, got {arg!r}")
        target = arg
    elif takes_arg:
        try:
            fraction = float(arg) if arg else default
        except ValueError:
            raise FaultSpecError(f"fault {kind!r} argument must be a fraction, "
                                 f"got {arg!r}") from None
        if fraction is None or not 0.0 < fraction <= 1.0:
            raise FaultSpecError(f"fault {kind!r} fraction must be in (0, 1], got {arg!r}")
    return Fault(kind, t0, t1, target, fraction)


def for_service(faults: list[Fault], service: str) -> list[Fault]:
    """The faults a service carries out itself."""
    return [f for f in faults if f.service == service]


def active(faults: list[Fault], kind: str, t: float) -> Fault | None:
    """The first fault of ``kind`` active at sim time t [s], or None."""
    return next((f for f in faults if f.kind == kind and f.active(t)), None)


class FractionPicker:
    """Picks a fraction p of the events deterministically (an accumulator: p = 0.5 hits
    every second event, the same in every run)."""

    def __init__(self) -> None:
        self.acc = 0.0

    def reset(self) -> None:
        """Start over (a new episode)."""
        self.acc = 0.0

    def hit(self, fraction: float | None, default: float = 0.5) -> bool:
        """Whether this event is one of the fraction picked."""
        self.acc += default if fraction is None else fraction
        if self.acc < 1.0 - 1e-9:
            return False
        self.acc -= 1.0
        return True


def add_fault_argument(parser: argparse.ArgumentParser) -> None:
    """The services' repeated ``--fault SPEC`` argument (list of Fault, default [])."""

    def _parse(text: str) -> Fault:
        try:
            return parse_fault(text)
        except FaultSpecError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parser.add_argument("--fault", type=_parse, action="append", default=[], metavar="SPEC",
                        help="injected fault, KIND[:ARG]@T0[-T1] (see common/faults.py)")
