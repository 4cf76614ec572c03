"""`python -m daemon` is the `sepa` command."""

import sys

from daemon.cli import main

sys.exit(main())
