"""The process table: which services a run starts, and their command lines."""

from __future__ import annotations

import argparse
import socket

from common.bus import ControlLink, stack_deployment
from common.faults import Fault, for_service
from launcher.profile import realism_profile
from launcher.supervisor import ServiceSpec

#: the services of the stack, one OS process each
SERVICES = ("sim", "vision", "estimator", "planner", "controller")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_table(run_id: str, port: int, args: argparse.Namespace) -> list[ServiceSpec]:
    """The services of one run, as data.

    Secured unless ``args.access_control`` is false: the launcher's session is the Zenoh
    router that enforces ``deploy/access_control.json5`` and every service is a client of
    it, authenticated with its own per-run credentials (``common.bus.stack_deployment``,
    docs/deployment.md). Unsecured, every service is a peer that also listens on an
    OS-chosen loopback port, so that gossip connects the peers directly (one hop).

    With :func:`control_link_on` the sim and the controller also get ``--control-link``
    (the direct link of :mod:`common.bus.control_link`).

    Every service gets the run's realism profile as ``--realism JSON``
    (:func:`launcher.profile.realism_profile`), and ``--sync`` in a deterministic
    lockstep (:func:`sync_on`); a moving object (issue 17): the sim its ``--motion``, and
    with :func:`track_motion` the estimator ``--motion-model`` (:func:`motion_model`) and the
    planner ``--moving-target``.
    """
    deployment = stack_deployment(run_id) if getattr(args, "access_control", True) else None
    link = (ControlLink.of_deployment(deployment.credentials).cli_args()
            if deployment is not None and control_link_on(args) else ())

    realism = ("--realism", realism_profile(args).to_json())
    sync = ("--sync",) if sync_on(args) else ()

    def common_for(service: str) -> tuple[str, ...]:
        head = ("--run-id", run_id, "--connect", f"tcp/127.0.0.1:{port}", *realism, *sync)
        if deployment is None:
            return (*head, "--listen", "tcp/127.0.0.1:0")
        return (*head, *deployment.cli_args(service))

    rrd: tuple[str, ...] = ()
    if args.rrd_dir is not None:  # every service logs into the run's recording
        rrd = ("--rrd-dir", str(args.rrd_dir), "--recording-id", run_id)
        if getattr(args, "viewer_url", None):
            rrd = (*rrd, "--viewer", args.viewer_url)
    motion = getattr(args, "motion", "still")
    # realtime: thinned to spare the CPU; lockstep keeps every state, so that a link
    # changes nothing the stages compute (the same seed, the same result)
    bus_state = (("--bus-state-rate", str(LINK_BUS_STATE_RATE))
                 if link and args.mode == "realtime" else ())
    sim = (*common_for("sim"), *link, *bus_state, "--mode", args.mode,
           "--camera-scale", str(args.camera_scale),
           "--camera-rate", str(args.camera_rate), *rrd,
           "--render-worker", getattr(args, "render_worker", "auto"),
           *(("--motion", motion) if motion != "still" else ()))
    tracking = track_motion(args)
    injected = list(getattr(args, "inject", None) or [])
    return [
        ServiceSpec("sim", "services.sim", (*sim, *fault_args(injected, "sim"))),
        ServiceSpec("vision", "services.vision",
                    (*common_for("vision"), "--calibration-seed", str(calibration_seed(args)),
                     *rrd, *fault_args(injected, "vision"))),
        ServiceSpec("estimator", "services.estimator",
                    (*common_for("estimator"), *rrd,
                     *(("--motion-model", motion_model(args), "--planar-motion",
                        "--q-linear-acceleration", str(TRACK_Q_LINEAR_ACCELERATION))
                       if tracking else ()))),
        ServiceSpec("planner", "services.planner",
                    (*common_for("planner"), *rrd, *fault_args(injected, "planner"),
                     *(("--moving-target",) if tracking else ()),
                     *(("--swing-updates",) if tracking and getattr(
                         args, "swing_updates", "off") == "on" else ()))),
        ServiceSpec("controller", "services.controller",
                    (*common_for("controller"), *link, *rrd)),
    ]


#: [Hz sim] the joint state on the router in realtime when the control link carries the
#: controller's: the estimator's camera input and the launcher's plots (every 5 ms; at
#: 1 kHz they and the router took ~0.2 of a core more, docs/benchmarks.md)
LINK_BUS_STATE_RATE = 200.0


def control_link_on(args: argparse.Namespace) -> bool:
    """Whether the sim and the controller share the direct control link
    (:mod:`common.bus.control_link`; secured runs only, the unsecured peer mesh links them
    directly anyway): ``--control-link on``, or ``auto`` in realtime, where the router's
    two hops per tick delay the torque; the lockstep keeps every message on the router."""
    choice = getattr(args, "control_link", "auto")
    return choice == "on" or (choice == "auto" and args.mode == "realtime")


#: injected faults that restart a process: its restart happens at a wall-clock moment,
#: so the run cannot be deterministic, and a stage would wait for what the dead process
#: never sends (``--sync auto`` is then off)
RESTART_FAULTS = ("kill", "term")


def sync_on(args: argparse.Namespace) -> bool:
    """Whether the run is a deterministic lockstep (issue 19): ``--sync on``, or
    ``auto`` in lockstep without an injected process restart (:data:`RESTART_FAULTS`);
    never in realtime, where the wall clock paces the loop."""
    choice = getattr(args, "sync", "auto")
    if args.mode != "lockstep":
        return False
    restarts = any(f.kind in RESTART_FAULTS for f in getattr(args, "inject", None) or [])
    return choice == "on" or (choice == "auto" and not restarts)


#: [s sim] the plan lead where the sim runs on while the plan is solved (realtime, and
#: the lockstep without sync, which steps while no plan is there): room for the solve,
#: ~1-2 s wall here (offline plan 1.0-2.1 s in launch.py's summaries), with margin for a
#: loaded machine
PLAN_LEAD_S = 3.0
#: [s sim] the plan lead of the deterministic lockstep: the sim waits while the plan is
#: solved (the solve takes no sim time), so the lead only has to cover the stages'
#: hand-off (at least 2 x common.sync.HANDLE_LOOKAHEAD = 0.1 s); CHOSEN with room for it
SYNC_PLAN_LEAD_S = 0.5


def plan_lead(args: argparse.Namespace) -> float:
    """[s sim] ``--plan-lead`` if given, else the mode's default: :data:`SYNC_PLAN_LEAD_S`
    in the deterministic lockstep, :data:`PLAN_LEAD_S` otherwise."""
    given = getattr(args, "plan_lead", None)
    if given is not None:
        return float(given)
    return SYNC_PLAN_LEAD_S if sync_on(args) else PLAN_LEAD_S


def track_motion(args: argparse.Namespace) -> bool:
    """Whether the estimator tracks the object's velocity and the planner aims at its
    predicted pose (issue 17): ``--track-motion on``, or ``auto`` with a ``--motion``
    other than still."""
    choice = getattr(args, "track_motion", "auto")
    return choice == "on" or (choice == "auto" and getattr(args, "motion", "still") != "still")


#: the estimator's process models when it tracks a moving object (the first: the
#: default; measured against each other in docs/estimator.md, "The constant-turn model")
TRACK_MODELS = ("constant_turn", "constant_velocity")


#: [(m/s^2)^2 per 1 ms step] the tracking estimator's white acceleration noise of the
#: object's velocity (the service's default is 1e-2, docs/estimator.md). CHOSEN for the
#: service's R (Table A.5, ~10x the realised noise), which makes the filter follow a
#: velocity step slowly: the constant-turn filter's 1 s prediction, median of 5 seeds
#: (``python -m bench.turn_model --n 5 --seed 0 --duration 10 --tasks linear:0.05
#: circular:0.03 vary:0.05-0.03 [--turn-args "--q-linear-acceleration 0.05"]``), vary
#: 10.04 -> 2.67 mm, the line 0.96 -> 1.07 mm, the circle 1.07 -> 1.32 mm
#: (docs/estimator.md, "The velocities' noise")
TRACK_Q_LINEAR_ACCELERATION = 5e-2


def motion_model(args: argparse.Namespace) -> str:
    """The estimator's ``--motion-model`` when it tracks: ``--motion-model`` of launch.py
    (default :data:`TRACK_MODELS`[0])."""
    return getattr(args, "motion_model", None) or TRACK_MODELS[0]


def calibration_seed(args: argparse.Namespace) -> int:
    """Seed of the camera calibration vision works with (realism ``camera.calibration``):
    the run's seed, so that one run is one calibrated camera, repeatably."""
    return int(getattr(args, "seed", 0) or 0)


def fault_args(injected: list[Fault], service: str) -> tuple[str, ...]:
    """``--fault SPEC`` arguments of the faults a service carries out itself."""
    return tuple(a for f in for_service(injected, service) for a in ("--fault", f.spec()))
