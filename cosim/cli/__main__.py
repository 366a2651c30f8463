"""`python -m cosim.cli` runs the `cosim` command, as `python -m cosim` does."""
import sys

from cosim.cli import main

if __name__ == "__main__":  # not on import (tests/test_docstrings.py imports every module)
    sys.exit(main())
