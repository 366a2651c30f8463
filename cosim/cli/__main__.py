"""`python -m cosim.cli` runs the `cosim` command, as `python -m cosim` does."""
import sys

from cosim.cli import main

sys.exit(main())
