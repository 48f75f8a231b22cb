"""Exercise checks used by the notebooks: ``check_<name>(your_function)``.

Each check compares a learner's function with the reference on randomised and edge
cases and explains the first disagreement (see :mod:`._harness`). The checks of
notebook NN live in ``nbNN.py``.
"""

from . import nb00, nb01, nb02, nb03, nb04, nb05, nb06, nb07
from ._harness import Case, ExerciseFailed, run_cases, yours_or_reference
from .nb00 import *  # noqa: F403
from .nb01 import *  # noqa: F403
from .nb02 import *  # noqa: F403
from .nb03 import *  # noqa: F403
from .nb04 import *  # noqa: F403
from .nb05 import *  # noqa: F403
from .nb06 import *  # noqa: F403
from .nb07 import *  # noqa: F403

CHECKS: list[str] = [
    name for module in (nb00, nb01, nb02, nb03, nb04, nb05, nb06, nb07) for name in module.__all__
]

# Points of each exercise, by its number in the notebooks (``# EXERCISE 1.2: ...``): what
# ``python -m minimal_autoavatar.course grade`` awards for a passing check. One line: a
# formula; two or three: a loop, a gather or a case that is easy to miss; more: several
# steps that have to agree. tests/test_grading.py fails when an exercise has no points or
# points name no exercise.
POINTS: dict[str, int] = {
    "0.1": 2,  # quat_mul
    "0.2": 3,  # oscillator_step
    "0.3": 3,  # tissue_forcing
    "1.1": 3,  # bracket_first_crossing
    "1.2": 3,  # refine_bracket
    "2.1": 2,  # pose_derivative
    "2.2": 2,  # joint_association_matrix
    "2.3": 3,  # splat_face
    "3.1": 3,  # neighbour_features
    "3.2": 4,  # decode
    "4.1": 2,  # sdf_and_gradient
    "4.2": 3,  # igr_terms
    "5.1": 2,  # rollout_step
    "5.2": 2,  # target_frames
    "6.1": 2,  # inside_fraction
    "6.2": 2,  # volume_change_error
    "7.1": 2,  # full_model_inputs
    "7.2": 2,  # ranking
}
__all__ = ["Case", "ExerciseFailed", "run_cases", "yours_or_reference", "CHECKS", "POINTS", *CHECKS]
