"""``python -m schemas --export DIR``: write one JSON Schema per message."""

from __future__ import annotations

import argparse
from pathlib import Path

from schemas.export import export


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m schemas", description=__doc__)
    parser.add_argument("--export", type=Path, required=True, metavar="DIR",
                        help="directory to write <Message>.schema.json files into")
    args = parser.parse_args(argv)
    for path in export(args.export):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
