"""``python -m rm_policy [--ros-args ...]``: the policy node (same as the ``rm_policy`` console script).

With ``-p mode:=deploy`` it runs the deployed policy on a camera topic instead (rm_policy.deploy, the
``rm_deploy`` console script).
"""

import sys

from rm_policy.deploy import wants_deploy

if wants_deploy(sys.argv[1:]):
    from rm_policy.deploy import main
else:
    from rm_policy.node import main

raise SystemExit(main())
