"""Start and supervise the dyngrasp stack, run one grasp, evaluate it, write the result.

``python launch.py [--q0 a|b] [--seed N] [--object x,y,z,alpha,beta,gamma]
[--mode lockstep|realtime] [--camera-scale S] [--result PATH] [--rrd PATH] [--viewer]
[--inject FAULT@T ...] [--ideal | --realism] [--realism-off EFFECT ...]
[--no-online-updates] [--sync auto|on|off] [--motion SPEC] [--track-motion auto|on|off]``

The command line of :func:`launcher.run.run`. Exit code 0 only if the grasp succeeded:
at the end of segment 3 the object is held between the fingers (contacts on both
fingertips) and lifted at least 5 cm above its support (``launcher.evaluation``).

The realism profile (issue 13, :mod:`models.realism`): ``--ideal`` runs the world before
issue 13 (every effect off), ``--realism`` the full profile; without either,
``DEFAULT_PROFILE`` decides. ``--realism-off EFFECT ...`` then turns single effects
off (names of ``Realism.switches()``), ``--no-online-updates`` is
``--realism-off object.online_updates``. Every service gets the resulting profile
(``--realism JSON``) and ``result.json`` reports it (``realism`` block).

A moving object (issue 17, :mod:`models.motion`): ``--motion linear:0.05[:HEADING_DEG]``,
``circular:0.03``, ``sinusoid:0.01``, ``vary:0.05-0.03``, ``turntable:0.10`` (speeds in
m/s; the heading, when not given, drawn from the seed); the support carries the object
along it. ``--track-motion`` (auto: on when the object moves) runs the estimator's
constant-velocity filter and the planner's moving-target problems.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

import numpy as np

from common.faults import KINDS, Fault, FaultSpecError, parse_fault
from launcher.evaluation import write_result
from launcher.processes import TRACK_MODELS
from launcher.profile import parse_effect, realism_profile
from launcher.run import run
from launcher.scheduling import parse_pins
from launcher.summary import summary
from models import grasp_object
from models.motion import MotionError, parse_motion
from models.realism import Realism

#: the profile of a run without --ideal / --realism: "ideal" or "realism". The realism
#: profile of issue 13 (measured in docs/benchmarks.md); --ideal gives the world before.
DEFAULT_PROFILE = "realism"


def parse_inject(text: str) -> Fault:
    """One ``--inject`` spec (grammar of common/faults.py) -> Fault."""
    try:
        return parse_fault(text)
    except FaultSpecError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parse_motion_spec(text: str) -> str:
    """A ``--motion`` spec, checked by ``models.motion.parse_motion``."""
    try:
        parse_motion(text)
    except MotionError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def parse_object(text: str) -> np.ndarray:
    """'x,y,z,alpha,beta,gamma' (m, deg as in (6.3)) -> H_0^o."""
    vals = [float(v) for v in text.split(",")]
    if len(vals) != 6:
        raise argparse.ArgumentTypeError("--object needs x,y,z,alpha,beta,gamma")
    a, b, g = np.deg2rad(vals[3:])
    return grasp_object.transform_object_to_base(vals[:3], a, b, g)


def build_parser() -> argparse.ArgumentParser:
    """The options of ``python launch.py``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--q0", choices=("a", "b"), default="a", help="start state (6.1a)/(6.1b)")
    p.add_argument("--seed", type=int, default=0,
                   help="episode seed: the object pose (6.3) and the realism profile's "
                        "per-episode draw (with --object only the latter)")
    p.add_argument("--object", type=parse_object, default=None,
                   help="x,y,z [m],alpha,beta,gamma [deg] as in (6.3)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--camera-scale", type=float, default=1.0)
    p.add_argument("--camera-rate", type=float, default=10.0, help="[Hz sim time]")
    p.add_argument("--priority", choices=("auto", "off"), default="auto",
                   help="realtime: run the sim, the controller and the planner at a higher "
                        "priority, their sessions' autogroups too (needs root or "
                        "CAP_SYS_NICE; said in the result when refused)")
    p.add_argument("--pin", type=parse_pins, default=None, metavar="SERVICE=CPU[+CPU],...",
                   help="CPU affinity per service, e.g. sim=1,controller=1")
    p.add_argument("--render-worker", choices=("auto", "on", "off"), default="auto",
                   help="the camera's frames from a render process beside the sim's loop; "
                        "auto: on in realtime, off in lockstep")
    p.add_argument("--control-link", choices=("auto", "on", "off"), default="auto",
                   help="the sim and the controller on a direct access-controlled link "
                        "(Unix socket) instead of two router hops per tick; auto: on in "
                        "realtime (docs/deployment.md)")
    p.add_argument("--sync", choices=("auto", "on", "off"), default="auto",
                   help="deterministic lockstep: every stage tied to sim time, the same "
                        "seed gives the same result (issue 19, docs/determinism.md); "
                        "auto: on in lockstep unless a process is killed (--inject kill/term)")
    p.add_argument("--no-message-log", action="store_true",
                   help="do not record the run's messages (runs/<id>/messages.dgrec)")
    p.add_argument("--record-images", action="store_true",
                   help="record the camera images too (3 MB per 1024^2 frame; without: "
                        "every other message only)")
    p.add_argument("--out", default="runs", help="folder of the run folders")
    p.add_argument("--result", default=None, help="result file (default runs/<id>/result.json)")
    p.add_argument("--startup-timeout", type=float, default=120.0, help="[s wall]")
    p.add_argument("--observe-timeout", type=float, default=60.0, help="[s wall]")
    p.add_argument("--plan-timeout", type=float, default=60.0, help="[s wall]")
    p.add_argument("--execute-timeout", type=float, default=300.0, help="[s wall]")
    p.add_argument("--no-rrd", action="store_true", help="do not write a Rerun recording")
    p.add_argument("--rrd", default=None, help="the merged recording (default "
                   "runs/<id>/run.rrd)")
    p.add_argument("--viewer", action="store_true",
                   help="stream the recording live to a Rerun viewer (spawned; headless "
                        "machines get a gRPC server to `rerun --connect` to)")
    p.add_argument("--plan-lead", type=float, default=None,
                   help="[s sim] the plan starts this long after it was requested (default: "
                        "0.5 in the deterministic lockstep, where the sim waits for the "
                        "solve; 3.0 otherwise, where it runs on meanwhile)")
    p.add_argument("--look-after", type=float, default=2.0,
                   help="[s sim] without a valid estimate by then (from the start or the "
                        "last view), move to a view the planner chooses")
    p.add_argument("--max-views", type=int, default=3,
                   help="observation moves before 'object not found' (issue 14)")
    p.add_argument("--no-observation-move", action="store_true",
                   help="fail instead of moving to an observation view (thesis behaviour)")
    p.add_argument("--settle", type=float, default=0.5, help="[s sim] after the plan's end")
    p.add_argument("--inject", nargs="+", type=parse_inject, default=[], metavar="FAULT@T",
                   help="faults at episode sim times, KIND[:ARG]@T0[-T1], e.g. "
                        "kill:vision@4.0 drop:0.5@3-6 (kinds: "
                        f"{', '.join(KINDS)}; see common/faults.py)")
    realism = p.add_mutually_exclusive_group()
    realism.add_argument("--ideal", dest="profile", action="store_const", const="ideal",
                         help="the world before issue 13: every realism effect off"
                              f"{' (the default)' if DEFAULT_PROFILE == 'ideal' else ''}")
    realism.add_argument("--realism", dest="profile", action="store_const",
                         const="realism",
                         help="the full realism profile (docs/models.md)"
                              f"{' (the default)' if DEFAULT_PROFILE == 'realism' else ''}")
    p.add_argument("--realism-off", nargs="+", type=parse_effect, default=[],
                   metavar="EFFECT", help="turn these effects off: "
                   + ", ".join(Realism.switches()))
    p.add_argument("--no-online-updates", action="store_true",
                   help="offline plan only: the planner publishes no online updates "
                        "(= --realism-off object.online_updates)")
    p.add_argument("--motion", type=parse_motion_spec, default="still", metavar="SPEC",
                   help="the object's motion (issue 17): still, linear:V[:HEADING_DEG], "
                        "circular:V, sinusoid:V, vary:V0-V1, turntable:V (V in m/s)")
    p.add_argument("--track-motion", choices=("auto", "on", "off"), default="auto",
                   help="the estimator's velocity state and the planner's moving target; "
                        "auto: on when --motion is not still")
    p.add_argument("--motion-model", choices=TRACK_MODELS, default=TRACK_MODELS[0],
                   help="the estimator's process model when tracking: constant_turn (the "
                        "velocity turns at an estimated rate about z: arcs, turntables) "
                        "or constant_velocity (docs/estimator.md)")
    p.add_argument("--swing-updates", choices=("on", "off"), default="off",
                   help="a tracked moving object: also update segment 2 while the "
                        "fingers close (services.planner.online.swing; off: the thesis' "
                        "schedule, measured no better in docs/benchmarks.md)")
    p.add_argument("--replan", choices=("on", "off"), default="on",
                   help="a tracked moving object: once, late in the plan lead, re-plan "
                        "from rest when the grasp-time aim moved (launcher.replan)")
    p.set_defaults(profile=DEFAULT_PROFILE)
    return p


def _interrupt(*_: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    """Parse the options, run one grasp, write the result file, print the summary.

    Returns the exit code: 0 if the grasp succeeded, 1 if not, 130 if interrupted."""
    args = build_parser().parse_args(argv)
    args.realism = realism_profile(args)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s launch %(message)s")
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        result = run(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    path = Path(args.result) if args.result else Path(args.out) / result["run_id"] / "result.json"
    write_result(path, result)
    print(summary(result, path))
    return 0 if result.get("success") else 1
