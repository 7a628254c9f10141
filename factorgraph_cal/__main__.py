"""`python -m factorgraph_cal` is the `fgcal` command."""

import sys

from factorgraph_cal.cli import main

sys.exit(main())
