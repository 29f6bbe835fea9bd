"""``python -m rm_policy [--ros-args ...]``: the policy node (same as the ``rm_policy`` console script)."""

from rm_policy.node import main

raise SystemExit(main())
