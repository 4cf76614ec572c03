"""`python -m sepa.cli` is the `sepa` command."""

import sys

from sepa.cli import main

sys.exit(main())
