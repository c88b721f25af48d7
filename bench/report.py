"""Shared output of the benchmark programs: print the summary and write it as JSON."""

from __future__ import annotations

import json
from pathlib import Path


def emit(result: dict, path: Path | None) -> None:
    """Print ``result`` and, when ``path`` is given, write it there as JSON."""
    text = json.dumps(result, indent=2)
    print(text)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
