"""Every exercise check passes the reference solution and rejects plausible mistakes
with a message that names the exercise and the failing case."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

import geometry3d as geometry
import minimal_autoavatar.course.exercises as ex


def _quat_mul_swapped(a, b):  # b * a: the rotations applied in the wrong order
    return geometry.quat_mul(b, a)


def _quat_mul_cross_sign(a, b):  # the cross product with the wrong sign
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    w = aw * bw - (av * bv).sum(-1, keepdim=True)
    v = aw * bv + bw * av - torch.cross(av.expand_as(bv), bv, dim=-1)
    return torch.cat((w, v), -1)


def _quat_mul_plus_dot(a, b):  # w = aw bw + av.bv
    q = geometry.quat_mul(a, b)
    return torch.cat((q[..., :1] + 2 * (a[..., 1:] * b[..., 1:]).sum(-1, keepdim=True),
                      q[..., 1:]), -1)  # fmt: skip


def _quat_mul_normalised(a, b):  # normalising changes the bilinear product of non-unit inputs
    q = geometry.quat_mul(a, b)
    return q / q.norm(dim=-1, keepdim=True)


def _quat_mul_flat(a, b):  # forgets the batch dimensions
    return geometry.quat_mul(a.reshape(-1, 4), b.reshape(-1, 4))


# check function -> (reference solution, plausible wrong answers); the checks of notebook
# NN are listed in tests/exercises_nbNN.py, merged here.
CASES = {
    "check_quat_mul": (
        geometry.quat_mul,
        [_quat_mul_swapped, _quat_mul_cross_sign, _quat_mul_plus_dot, _quat_mul_normalised,
         _quat_mul_flat],
    ),
}  # fmt: skip
for _path in sorted(Path(__file__).parent.glob("exercises_nb*.py")):
    _spec = importlib.util.spec_from_file_location(_path.stem, _path)
    _module = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_module)
    assert not set(_module.CASES) & set(CASES), f"{_path.name} repeats a check"
    CASES.update(_module.CASES)


def test_every_check_is_covered():
    checks = set(ex.CHECKS)
    assert checks == set(CASES), f"add the missing checks to CASES: {checks ^ set(CASES)}"


@pytest.mark.parametrize("name", sorted(CASES))
def test_reference_passes(name, capsys):
    reference, _ = CASES[name]
    getattr(ex, name)(reference)
    assert "pass" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("name", "wrong"),
    [(name, w) for name, (_, wrongs) in sorted(CASES.items()) for w in wrongs],
    ids=lambda v: getattr(v, "__name__", v),
)
def test_wrong_answers_are_rejected(name, wrong):
    assert len(CASES[name][1]) >= 3
    with pytest.raises(ex.ExerciseFailed) as info:
        getattr(ex, name)(wrong)
    msg = str(info.value)
    assert "Exercise" in msg and "case '" in msg and ("expected" in msg or "raised" in msg)


@pytest.mark.parametrize("name", sorted(CASES))
def test_stub_error_passes_through(name):
    def stub(*args, **kwargs):
        raise NotImplementedError("Exercise x.y: implement me")

    with pytest.raises(NotImplementedError, match="Exercise x.y"):
        getattr(ex, name)(stub)


def test_crash_is_reported_with_the_case():
    def crashes(a, b):
        return a @ b

    with pytest.raises(ex.ExerciseFailed, match=r"raised RuntimeError on the case"):
        ex.check_quat_mul(crashes)


@pytest.mark.parametrize(
    "name",
    [
        "check_oscillator_step",
        "check_tissue_forcing",
        "check_joint_association_matrix",
        "check_neighbour_features",
        "check_decode",
        "check_sdf_and_gradient",
        "check_igr_terms",
        "check_inside_fraction",
        "check_rollout_step",
        "check_volume_change_error",
    ],
)
def test_the_cells_after_an_exercise_use_the_learners_function_only_once_it_is_right(name, capsys):
    check = getattr(ex, name)
    solved, wrongs = CASES[name]

    def stub(*args, **kwargs):
        raise NotImplementedError("Exercise x.y: implement me")

    assert ex.yours_or_reference(solved, check) is solved
    assert "use your" in capsys.readouterr().out
    assert ex.yours_or_reference(stub, check) is check.reference
    assert "still a stub" in capsys.readouterr().out
    assert ex.yours_or_reference(wrongs[0], check) is check.reference
    assert "does not pass" in capsys.readouterr().out
    with pytest.raises(ValueError, match="no reference"):
        ex.yours_or_reference(solved, ex.check_quat_mul)
