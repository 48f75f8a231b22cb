"""Exercise checks used by the notebooks: ``check_<name>(your_function)``.

Each check compares a learner's function with the reference on randomised and edge
cases and explains the first disagreement (see :mod:`._harness`).
"""

from ._harness import Case, ExerciseFailed, run_cases
from .nb00 import check_quat_mul

__all__ = ["Case", "ExerciseFailed", "run_cases", "check_quat_mul"]
