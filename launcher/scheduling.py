"""Process priorities and CPU affinity of the services (issue 15, item 3).

In ``--mode realtime`` the 1 kHz loop (the sim and the controller) must not wait behind
vision, the planner's solves or the plots. :func:`realtime_policy` raises the loop's
priority (niceness ``LOOP_NICE``); ``--pin SERVICE=CPU[+CPU...]`` adds CPU affinity. On
Linux both are properties of each thread, so :func:`apply` sets them on every thread of
the process (``/proc/<pid>/task``) and the supervisor applies them again at each poll,
for the threads a service starts later (its Zenoh runtime). A child process inherits
them at its start: the sim's render worker puts itself back to normal priority on any
CPU (``services.sim.render_worker``), since it is no part of the loop. Where the OS
refuses (raising priority needs root or ``CAP_SYS_NICE``; a CPU that does not exist) the
service runs as it is and the outcome says so.

Where the kernel groups processes by session for scheduling (``CONFIG_SCHED_AUTOGROUP``,
``/proc/sys/kernel/sched_autogroup_enabled`` = 1, as on this machine), a thread's
niceness only weighs against the threads of its own session, and every service is a
session of its own (the supervisor starts each with a new one): the loop's niceness then
did nothing against vision, the planner or another shell's benchmark. So the niceness is
also written to the session's autogroup (``/proc/<pid>/autogroup``), which weighs the
session against the others.

:class:`Applied` carries ``ok`` and a message that the launcher logs, writes into
result.json (``scheduling``) and, when it failed, names on the summary's first line.
Nothing else changes: the services behave the same at any priority.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Applied", "LOOP_NICE", "LOOP_SERVICES", "SERVICES", "SchedulingPolicy", "apply",
           "autogroup_nice", "autogroups_enabled", "parse_pins", "realtime_policy",
           "thread_ids"]

#: niceness of the loop's processes in realtime (-20 highest, 0 normal)
LOOP_NICE = -10
#: the processes of the 1 kHz loop
LOOP_SERVICES = ("sim", "controller")
#: raised with the loop: the offline plan must arrive within the plan lead, and at
#: normal weight beside a raised loop (autogroups) it arrived 1.4-3.3 s of sim time
#: after its start in 3 of 3 realtime episodes (docs/benchmarks.md)
RAISED_WITH_THE_LOOP = ("planner",)
#: the services a --pin may name (launcher.processes' table)
SERVICES = ("sim", "vision", "estimator", "planner", "controller")


class SchedulingError(ValueError):
    """A --pin argument that cannot be read."""


@dataclass(frozen=True)
class SchedulingPolicy:
    """Niceness and CPU sets per service (a service not named is left as it is)."""

    nice: dict[str, int] = field(default_factory=dict)
    cpus: dict[str, tuple[int, ...]] = field(default_factory=dict)

    def wants(self, service: str) -> bool:
        return service in self.nice or service in self.cpus


@dataclass
class Applied:
    """What :func:`apply` did for one service: the requested and the observed values."""

    nice: int | None = None  # requested
    cpus: tuple[int, ...] | None = None  # requested
    nice_observed: int | None = None  # of the main thread, read back
    cpus_observed: tuple[int, ...] | None = None
    autogroup_nice_observed: int | None = None  # None: no autogroup (or not readable)
    ok: bool = True
    message: str = ""

    def as_dict(self) -> dict:
        return {"nice": self.nice, "nice_observed": self.nice_observed,
                "cpus": list(self.cpus) if self.cpus is not None else None,
                "cpus_observed": (list(self.cpus_observed) if self.cpus_observed is not None
                                  else None),
                "autogroup_nice_observed": self.autogroup_nice_observed,
                "ok": self.ok, "message": self.message}


def realtime_policy(pins: dict[str, tuple[int, ...]] | None = None,
                    raise_priority: bool = True) -> SchedulingPolicy:
    """The loop's processes and the planner at ``LOOP_NICE`` (unless ``raise_priority``
    is off), and the CPU sets of ``pins``."""
    nice = (dict.fromkeys((*LOOP_SERVICES, *RAISED_WITH_THE_LOOP), LOOP_NICE)
            if raise_priority else {})
    return SchedulingPolicy(nice=nice, cpus=dict(pins or {}))


def parse_pins(text: str | None) -> dict[str, tuple[int, ...]]:
    """``"sim=1,controller=1+0"`` -> {"sim": (1,), "controller": (0, 1)}."""
    out: dict[str, tuple[int, ...]] = {}
    if not text:
        return out
    for item in text.split(","):
        name, sep, cpus = item.partition("=")
        try:
            values = tuple(sorted({int(c) for c in cpus.split("+")}))
        except ValueError:
            values = ()
        name = name.strip()
        if not sep or not name or not values or min(values) < 0:
            raise SchedulingError(f"--pin takes SERVICE=CPU[+CPU...],..., got {item!r}")
        if name not in SERVICES:
            raise SchedulingError(f"--pin: no service {name!r} (services: "
                                  f"{', '.join(SERVICES)})")
        out[name] = values
    return out


def autogroup_nice(pid: int) -> int | None:
    """The niceness of ``pid``'s session autogroup (``/proc/<pid>/autogroup`` reads
    ``/autogroup-<id> nice <n>``), None without autogroups."""
    try:
        text = Path(f"/proc/{pid}/autogroup").read_text()
    except OSError:
        return None
    parts = text.split()
    return int(parts[-1]) if len(parts) >= 3 and parts[-2] == "nice" else None


def _set_autogroup_nice(pid: int, nice: int, current: int | None) -> str:
    """Write ``nice`` to ``pid``'s autogroup (now at ``current``, None: none); '' when
    done or when there is nothing to do, else what went wrong."""
    if current in (None, nice) or not autogroups_enabled():
        return ""
    try:
        Path(f"/proc/{pid}/autogroup").write_text(str(nice))
    except PermissionError:
        return (f"autogroup niceness {nice} refused (needs root or CAP_SYS_NICE): the "
                "session weighs as any other")
    except OSError as exc:
        return f"autogroup niceness {nice}: {exc}"
    return ""


def autogroups_enabled() -> bool:
    """Whether the kernel schedules by session autogroup."""
    try:
        return Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        return False


def thread_ids(pid: int) -> list[int]:
    """The thread ids of ``pid`` ([pid] where /proc cannot be read)."""
    try:
        return sorted(int(t) for t in os.listdir(f"/proc/{pid}/task"))
    except (OSError, ValueError):
        return [pid]


def apply(pid: int, service: str, policy: SchedulingPolicy) -> Applied:
    """Set the policy's niceness and CPU set on every thread of ``pid`` (module
    docstring); never raises: a refusal is in the result."""
    nice, cpus = policy.nice.get(service), policy.cpus.get(service)
    out = Applied(nice=nice, cpus=cpus)
    problems = []
    for tid in thread_ids(pid):
        try:
            if nice is not None and os.getpriority(os.PRIO_PROCESS, tid) != nice:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
        except PermissionError:
            problems.append(f"niceness {nice} refused (raising a priority needs root or "
                            "CAP_SYS_NICE): normal priority")
            break
        except ProcessLookupError:
            continue
        except OSError as exc:
            problems.append(f"niceness {nice}: {exc}")
            break
    for tid in thread_ids(pid):
        try:
            if cpus is not None and tuple(sorted(os.sched_getaffinity(tid))) != cpus:
                os.sched_setaffinity(tid, cpus)
        except ProcessLookupError:
            continue
        except (OSError, AttributeError) as exc:  # a CPU that does not exist; not Linux
            problems.append(f"CPUs {list(cpus or ())}: {exc}: any CPU")
            break
    group = autogroup_nice(pid)
    if nice is not None:
        problem = _set_autogroup_nice(pid, nice, group)
        if problem:
            problems.append(problem)
        elif group not in (None, nice) and autogroups_enabled():
            group = nice  # written
    out.autogroup_nice_observed = group
    try:
        out.nice_observed = os.getpriority(os.PRIO_PROCESS, pid)
        out.cpus_observed = tuple(sorted(os.sched_getaffinity(pid)))
    except (OSError, AttributeError):
        pass
    if problems:
        out.ok = False
        out.message = f"{service}: " + "; ".join(dict.fromkeys(problems))
    return out
