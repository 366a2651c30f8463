"""Output paths checked before any work is done (`check_output_file`, `check_output_dir`): the public name.

They are defined in `fmus.paths` because the FMU builder, on the ground floor, checks its output folder too.
"""
from fmus.paths import check_output_dir, check_output_file

__all__ = ["check_output_dir", "check_output_file"]
