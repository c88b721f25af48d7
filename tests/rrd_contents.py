"""What an .rrd file holds, read back with ``rerun rrd print`` (the installed rerun-sdk has
no dataframe API): its entity paths with their row counts, and its recording ids."""

from __future__ import annotations

import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

RERUN = Path(sys.executable).with_name("rerun")
_CHUNK = re.compile(r"with (\d+) rows .*?\) - (/\S+) - data columns")


def rrd_print(path: Path) -> str:
    """The text ``rerun rrd print`` gives for ``path``."""
    return subprocess.run([str(RERUN), "rrd", "print", str(path)], capture_output=True,
                          text=True, timeout=120, check=True).stdout


def rrd_rows(path: Path) -> Counter:
    """Rows logged per entity path of an .rrd file (all its chunks, static ones too)."""
    rows: Counter = Counter()
    for n, entity in _CHUNK.findall(rrd_print(path)):
        rows[entity] += int(n)
    return rows


def rrd_contents(path: Path) -> tuple[set[str], set[str]]:
    """(entity paths, recording ids) of an .rrd file."""
    out = rrd_print(path)
    entities = set(re.findall(r"\) - (/\S+) - data columns", out))
    ids = set(re.findall(r'Recording,\s*"[^"]*",\s*"([^"]+)"', out))
    return entities, ids
