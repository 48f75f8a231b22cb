"""Exercise checks used by the notebooks: ``check_<name>(your_function)``.

Each check compares a learner's function with the reference on randomised and edge
cases and explains the first disagreement (see :mod:`._harness`). The checks of
notebook NN live in ``nbNN.py``.
"""

from . import nb00, nb01, nb02, nb03, nb04, nb05
from ._harness import Case, ExerciseFailed, run_cases
from .nb00 import *  # noqa: F403
from .nb01 import *  # noqa: F403
from .nb02 import *  # noqa: F403
from .nb03 import *  # noqa: F403
from .nb04 import *  # noqa: F403
from .nb05 import *  # noqa: F403

CHECKS: list[str] = [
    name for module in (nb00, nb01, nb02, nb03, nb04, nb05) for name in module.__all__
]
__all__ = ["Case", "ExerciseFailed", "run_cases", "CHECKS", *CHECKS]
