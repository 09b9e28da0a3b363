"""`python -m rnd3qn.cli <command> ...`: the console script, for the tests and the supervisor."""

import sys

from rnd3qn.cli import main

sys.exit(main())
