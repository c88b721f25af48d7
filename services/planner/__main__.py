"""``python -m services.planner``: run the planner node."""

from services.planner.node import main

raise SystemExit(main())
