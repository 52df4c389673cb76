"""`python -m testudo ...`: the `testudo` command (testudo.frontend.cli), as the launcher and
the bench start the roles of a run."""

import sys

from testudo.frontend.cli import FAST_EXIT, exit_now, main

status = main()
if sys.argv[1:2] and sys.argv[1] in FAST_EXIT:
    exit_now(status)
sys.exit(status)
