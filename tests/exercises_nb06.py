"""Reference solution and plausible mistakes for the checks of notebook 06 (merged into
tests/test_exercises.py)."""

from __future__ import annotations

import numpy as np
import torch

from minimal_autoavatar.metrics import volume_change_error


def _inside_fraction(sdf, verts, offsets):
    points = (verts[:, None, :] + offsets).reshape(-1, 3)
    return (sdf(points) < 0).reshape(offsets.shape[:2]).double().mean(1)


def _fraction_outside(sdf, verts, offsets):  # the sign read the other way
    points = (verts[:, None, :] + offsets).reshape(-1, 3)
    return (sdf(points) > 0).reshape(offsets.shape[:2]).double().mean(1)


def _cubes_at_origin(sdf, verts, offsets):  # the offsets never placed at the vertices
    return (sdf(offsets.reshape(-1, 3)) < 0).reshape(offsets.shape[:2]).double().mean(1)


def _first_vertex_offsets(sdf, verts, offsets):  # one cube's offsets for every vertex
    points = (verts[:, None, :] + offsets[:1]).reshape(-1, 3)
    return (sdf(points) < 0).reshape(offsets.shape[:2]).double().mean(1)


def _mean_over_vertices(sdf, verts, offsets):  # (S,): averaged along the wrong axis
    points = (verts[:, None, :] + offsets).reshape(-1, 3)
    return (sdf(points) < 0).reshape(offsets.shape[:2]).double().mean(0)


def _counts(sdf, verts, offsets):  # how many points, not what fraction
    points = (verts[:, None, :] + offsets).reshape(-1, 3)
    return (sdf(points) < 0).reshape(offsets.shape[:2]).double().sum(1)


def _fresh_points(sdf, verts, offsets):  # new random points: the change is then partly noise
    g = torch.Generator().manual_seed(123)
    side = 2 * float(offsets.abs().max())
    fresh = side * (torch.rand(offsets.shape, generator=g) - 0.5)
    points = (verts[:, None, :] + fresh).reshape(-1, 3)
    return (sdf(points) < 0).reshape(offsets.shape[:2]).double().mean(1)


def _mirrored_offsets(sdf, verts, offsets):  # verts - offsets: another cube's points
    points = (verts[:, None, :] - offsets).reshape(-1, 3)
    return (sdf(points) < 0).reshape(offsets.shape[:2]).double().mean(1)


def _vertex_only(sdf, verts, offsets):  # the vertex's own sign for its whole cube
    return (sdf(verts) < 0).double()


CASES = {
    "check_inside_fraction": (
        _inside_fraction,
        [_fraction_outside, _cubes_at_origin, _first_vertex_offsets, _mean_over_vertices,
         _counts, _fresh_points, _mirrored_offsets, _vertex_only],
    ),
}  # fmt: skip


def _masked(err, vertices):
    return err if vertices is None else err[:, vertices]


def _static_error(reference, prediction, vertices=None):  # the descriptors, not their changes
    err = (reference[1:] - prediction[1:]) ** 2
    return _masked(err, vertices).mean(1)


def _absolute(reference, prediction, vertices=None):  # |.| in place of the square
    err = np.abs(np.diff(reference, axis=0) - np.diff(prediction, axis=0))
    return _masked(err, vertices).mean(1)


def _mask_ignored(reference, prediction, vertices=None):  # every vertex averaged
    return volume_change_error(reference, prediction)


def _change_from_first(reference, prediction, vertices=None):  # d[k] - d[0], not d[k] - d[k-1]
    err = ((reference[1:] - reference[0]) - (prediction[1:] - prediction[0])) ** 2
    return _masked(err, vertices).mean(1)


def _summed(reference, prediction, vertices=None):  # a sum over the vertices
    err = (np.diff(reference, axis=0) - np.diff(prediction, axis=0)) ** 2
    return _masked(err, vertices).sum(1)


def _one_number(reference, prediction, vertices=None):  # averaged over the frames as well
    return float(volume_change_error(reference, prediction, vertices).mean())


def _change_of_sum(reference, prediction, vertices=None):  # one change flipped in sign
    err = (np.diff(reference, axis=0) + np.diff(prediction, axis=0)) ** 2
    return _masked(err, vertices).mean(1)


def _squared_changes_apart(reference, prediction, vertices=None):  # d_r'^2 - d_p'^2
    err = np.abs(np.diff(reference, axis=0) ** 2 - np.diff(prediction, axis=0) ** 2)
    return _masked(err, vertices).mean(1)


CASES["check_volume_change_error"] = (
    volume_change_error,
    [_static_error, _absolute, _mask_ignored, _change_from_first, _summed, _one_number,
     _change_of_sum, _squared_changes_apart],
)  # fmt: skip
