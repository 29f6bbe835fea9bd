"""``python -m rm_discriminator [--ros-args ...]``: the learner node (same as the ``rm_discriminator`` script)."""

from rm_discriminator.node.learner_node import main

raise SystemExit(main())
