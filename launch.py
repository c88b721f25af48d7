"""``python launch.py ...`` (and ``make run``): start and supervise the dyngrasp stack,
run one grasp, evaluate it, write the result. The launcher is the package ``launcher``;
the options are in :mod:`launcher.cli` (``python launch.py --help``)."""

from __future__ import annotations

import sys

from launcher.cli import main

if __name__ == "__main__":
    sys.exit(main())
