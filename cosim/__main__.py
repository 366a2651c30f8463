"""`python -m cosim` runs the `cosim` command."""
import sys

from cosim.cli import main

sys.exit(main())
