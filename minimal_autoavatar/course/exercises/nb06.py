"""Checks for notebook 06, the metrics."""

from __future__ import annotations

import numpy as np
import torch

from minimal_autoavatar.metrics import volume_change_error, volume_descriptor

from ._harness import Case, run_cases

__all__ = ["check_inside_fraction", "check_volume_change_error"]


def _reference_inside_fraction(sdf, verts, offsets):
    points = (verts[:, None, :] + offsets).reshape(-1, 3)
    with torch.no_grad():
        inside = (sdf(points) < 0).reshape(offsets.shape[:2])
    return volume_descriptor(inside.numpy())


def _sphere(radius: float, centre=(0.0, 0.0, 0.0)):
    c = torch.tensor(centre)
    return lambda x: (x - c).norm(dim=-1) - radius


def _slab(height: float):
    """Inside below the plane z = height (a ground half-space), leaning a little so that
    no sample point lies exactly on it."""
    return lambda x: x[:, 2] - height + 0.1 * x[:, 0]


def _cubes(n_vertices: int, samples: int, side: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return side * (torch.rand(n_vertices, samples, 3, generator=g) - 0.5)


def check_inside_fraction(func) -> None:
    """Exercise 6.1: the volume descriptor of an SDF, (V,) fractions."""
    g = torch.Generator().manual_seed(6)
    on_sphere = torch.nn.functional.normalize(torch.randn(40, 3, generator=g), dim=1) * 0.1
    cases = [
        Case("a sphere of radius 10 cm, vertices on it, 5 cm cubes of 10 points",
             (_sphere(0.1), on_sphere, _cubes(40, 10, 0.05, 0))),
        Case("vertices deep inside and far outside the sphere",
             (_sphere(0.1), torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]]),
              _cubes(2, 10, 0.05, 1))),
        Case("a tilted ground plane, vertices at several heights",
             (_slab(0.0), torch.stack([torch.zeros(7), torch.zeros(7),
                                       torch.linspace(-0.03, 0.03, 7)], 1),
              _cubes(7, 25, 0.05, 2))),
        Case("the same cubes around vertices that moved up 1 cm (the surface did not)",
             (_slab(0.0), torch.tensor([[0.0, 0.0, 0.01], [0.02, 0.0, 0.01]]),
              _cubes(2, 25, 0.05, 2))),
        Case("a sphere off the origin, one sample point per cube",
             (_sphere(0.05, (0.3, 1.0, 0.0)), torch.tensor([[0.3, 1.05, 0.0], [0.3, 1.0, 0.05]]),
              _cubes(2, 1, 0.05, 3))),
        Case("three vertices, 4 points each (not as many as the vertices)",
             (_slab(0.01), torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [-0.1, 0.0, 0.0]]),
              _cubes(3, 4, 0.05, 4))),
    ]  # fmt: skip
    run_cases(
        "Exercise 6.1 (inside_fraction)",
        func,
        _reference_inside_fraction,
        cases,
        atol=1e-6,
        hint="vertex i's sample points are verts[i] + offsets[i, s] (the same offsets in "
        "every frame and for every surface); a point is inside where sdf(point) < 0; average "
        "over the S points of each vertex, not over the vertices.",
    )


check_inside_fraction.reference = _reference_inside_fraction  # `yours_or_reference`


def _descriptors(seed: int, frames: int, vertices: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 11, size=(frames, vertices)) / 10.0


def check_volume_change_error(func) -> None:
    """Exercise 6.2: the error of Table 1 (b), (K - 1,) per pair of adjacent frames."""
    ref = _descriptors(0, 5, 30)
    wobble = np.clip(ref + _descriptors(1, 5, 30) / 5 - 0.1, 0, 1)
    mask = np.arange(30) % 3 != 0
    cases = [
        Case("random descriptors, 5 frames, every vertex", (ref, _descriptors(2, 5, 30), None)),
        Case("a prediction that wobbles around the reference, a vertex mask",
             (ref, wobble, mask)),
        Case("a prediction off by a constant 0.2: the same changes", (ref, ref + 0.2, None)),
        Case("a prediction that never moves (Hold)", (ref, np.repeat(ref[:1], 5, 0), mask)),
        Case("two frames", (ref[:2], wobble[:2], None)),
        Case("the prediction late by one frame", (ref[1:], ref[:-1], mask)),
    ]  # fmt: skip
    run_cases(
        "Exercise 6.2 (volume_change_error)",
        func,
        volume_change_error,
        cases,
        atol=1e-9,
        hint="the metric compares changes, not descriptors: d[k] - d[k-1] for each surface, "
        "then the squared difference of the two changes, averaged over the vertices that "
        "the mask keeps (all of them when vertices is None), one value per pair of frames.",
    )


check_volume_change_error.reference = volume_change_error  # `yours_or_reference`
