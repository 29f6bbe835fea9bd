"""``python -m rm_sim``: the simulator node (same as the ``rm_sim`` console script)."""

import sys

from rm_sim.node import main

sys.exit(main())
