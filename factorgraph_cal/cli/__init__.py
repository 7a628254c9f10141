"""The ``fgcal`` command line: one module per command group, the parser in :mod:`.main`."""

from factorgraph_cal.cli.main import main

__all__ = ["main"]
