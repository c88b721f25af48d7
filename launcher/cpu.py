"""CPU time per service (issue 15: "measure where the time goes, per process").

On Linux ``/proc/<pid>/stat`` holds a process's user and system time in clock ticks
(fields 14, 15; fields 16, 17 for its waited-for children). The supervisor samples its
services once a second (``Supervisor.cpu_period``), before it kills one, and at the
end, each with its live descendants (the sim's render worker is its child,
``/proc/<pid>/task/<tid>/children``); :class:`CpuMeter` keeps the newest sample of each
incarnation and adds up the incarnations of a restarted service (one that ended by
itself keeps its last sample, at most one sample period short). Where ``/proc`` is
missing (not Linux) the figures are None, never a guess.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

try:
    CLOCK_TICKS = os.sysconf("SC_CLK_TCK")  # [ticks/s]
except (AttributeError, ValueError, OSError):  # pragma: no cover - not POSIX
    CLOCK_TICKS = 100


def cpu_seconds_from_stat(text: str, clock_ticks: int = CLOCK_TICKS) -> float:
    """User + system CPU [s] of a process and its waited-for children, from the text of
    its ``/proc/<pid>/stat`` (the command name, field 2, may hold spaces and brackets:
    the fields are counted after its last ``)``)."""
    fields = text[text.rindex(")") + 2:].split()
    # fields[0] is field 3 (state): utime, stime, cutime, cstime are fields 14-17
    utime, stime, cutime, cstime = (int(v) for v in fields[11:15])
    return (utime + stime + cutime + cstime) / float(clock_ticks)


def _own_cpu_seconds(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return cpu_seconds_from_stat(f.read())
    except (OSError, ValueError, IndexError):
        return None


def child_pids(pid: int) -> list[int]:
    """The live children of ``pid`` (of all its threads); [] where it cannot be read."""
    out: list[int] = []
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                out += [int(c) for c in f.read().split()]
        except (OSError, ValueError):
            continue
    return out


def process_cpu_seconds(pid: int) -> float | None:
    """CPU [s] of ``pid`` and its live descendants so far (an ended, waited-for child
    is in the parent's own figure), or None when ``pid`` cannot be read (gone, not
    Linux)."""
    own = _own_cpu_seconds(pid)
    if own is None:
        return None
    return own + sum(process_cpu_seconds(c) or 0.0 for c in child_pids(pid))


@dataclass
class CpuMeter:
    """CPU seconds per service over its incarnations."""

    _ended: dict[str, float] = field(default_factory=dict)  # [s] of ended incarnations
    _current: dict[str, float] = field(default_factory=dict)  # [s] newest sample
    _readable: bool = False

    def sample(self, name: str, pid: int) -> None:
        """Take the current incarnation's CPU time (kept if it cannot be read)."""
        value = process_cpu_seconds(pid)
        if value is not None:
            self._readable = True
            self._current[name] = max(value, self._current.get(name, 0.0))

    def restarted(self, name: str) -> None:
        """The incarnation ended: its last sample counts, the next one starts at 0."""
        self._ended[name] = self._ended.get(name, 0.0) + self._current.pop(name, 0.0)

    def seconds(self) -> dict[str, float] | None:
        """[s] per service so far, or None if no process could be read."""
        if not self._readable:
            return None
        names = set(self._ended) | set(self._current)
        return {n: self._ended.get(n, 0.0) + self._current.get(n, 0.0) for n in sorted(names)}
