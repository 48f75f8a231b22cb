"""From an SDF to a triangle mesh: marching cubes on a grid, evaluated coarse to fine.

Evaluation needs a mesh (paper Sec. 4: marching cubes at 256^3 on the predicted SDF) and so do
the figures. Evaluating a neural SDF at every point of a 256^3 grid is 17 million decoder
calls, almost all of them far from the surface, where only the sign matters. The authors'
code refines instead: evaluate a coarse grid (16^3), and at each finer level (32^3, 64^3,
..., doubling) evaluate only the points of the cells that may hold the surface; everywhere
else the fine values are the trilinear interpolation of the coarse ones, which keeps their
sign. Then ``skimage.measure.marching_cubes`` at level 0.

Which cells may hold the surface: if |grad f| <= L everywhere (L = 1 for an exact distance
function, about 1 for a network trained with the Eikonal term), a surface point inside a cell
is within one cell diagonal d of each corner, so every corner has |f| <= L d. A cell is
refined when one of its corners has |f| < L d, or when its corners change sign.

Grid: cubic voxels. ``resolution`` is the number of cells along the longest side of
``bounds``; the other sides get as many cells as they need (a standing body is a tall box,
so this wastes no points on empty air). The grid is centred on ``bounds`` and covers it.
Coordinates are world coordinates, metres.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from skimage.measure import marching_cubes

__all__ = ["Grid", "make_grid", "extract_mesh", "dense_grid_mesh", "CountedSDF"]

SdfFn = Callable[[torch.Tensor], torch.Tensor]


class CountedSDF:
    """An SDF of (N, 3) points that counts the points it is asked for: ``calls``, the number
    of evaluations, by which `extract_mesh` and `dense_grid_mesh` are compared."""

    def __init__(self, fn: SdfFn):
        self.fn, self.calls = fn, 0

    def __call__(self, q: torch.Tensor) -> torch.Tensor:
        self.calls += len(q)
        return self.fn(q)


class Grid:
    """An axis-aligned grid of points with cubic voxels.

    origin: (3,) metres, the corner point of index (0, 0, 0).
    voxel: edge length of a cell, metres.
    cells: (3,) cells per axis (the grid has ``cells + 1`` points per axis).
    """

    def __init__(self, origin: np.ndarray, voxel: float, cells: tuple[int, int, int]):
        self.origin = np.asarray(origin, dtype=np.float64)
        self.voxel = float(voxel)
        self.cells = tuple(int(c) for c in cells)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Points per axis."""
        return tuple(c + 1 for c in self.cells)

    def points(self, index: torch.Tensor) -> torch.Tensor:
        """(N, 3) float32 world coordinates of (N, 3) integer point indices."""
        origin = torch.as_tensor(self.origin, dtype=torch.float64)
        return (origin + self.voxel * index.double()).float()

    def refined(self) -> Grid:
        """The grid with half the voxel, whose even-index points are this grid's points."""
        return Grid(self.origin, self.voxel / 2, tuple(2 * c for c in self.cells))


def _check_sdf_fn(sdf_fn) -> None:
    if not callable(sdf_fn):
        raise TypeError(
            f"sdf_fn must be a function of (N, 3) points returning (N,) values, "
            f"got {type(sdf_fn).__name__}."
        )


def _check_levels(resolution: int, coarse: int) -> int:
    """The number of refinements from ``coarse`` to ``resolution``."""
    for name, value in (("resolution", resolution), ("coarse", coarse)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 2:
            raise ValueError(f"{name} must be an integer >= 2 (cells per side), got {value!r}.")
    levels = round(math.log2(resolution / coarse)) if resolution >= coarse else -1
    if levels < 0 or coarse * 2**levels != resolution:
        raise ValueError(
            f"resolution must be coarse x a power of 2 (each level doubles the grid), got "
            f"resolution={resolution}, coarse={coarse}: use e.g. resolution=128 with coarse=16."
        )
    return levels


def make_grid(bounds, resolution: int, multiple: int = 1) -> Grid:
    """The grid of ``resolution`` cubic cells along the longest side of ``bounds``.

    bounds: (min (3,), max (3,)) metres, or a (2, 3) array; min < max on every axis.
    multiple: every side's cell count is rounded up to a multiple of it, so that the grid
        refines a grid ``multiple`` times coarser (:func:`extract_mesh` needs that).
    The grid is centred on ``bounds`` and covers it.
    """
    b = np.asarray([np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64)])
    if b.shape != (2, 3) or not np.isfinite(b).all() or not (b[1] > b[0]).all():
        raise ValueError(
            f"bounds must be (min (3,), max (3,)) in metres with min < max on every axis, "
            f"got {b.tolist() if b.size == 6 else bounds!r}."
        )
    extent = b[1] - b[0]
    voxel = extent.max() / resolution
    blocks = np.maximum(np.ceil(extent / (voxel * multiple) - 1e-9), 1).astype(int)
    cells = blocks * multiple
    origin = (b[0] + b[1]) / 2 - cells * voxel / 2
    return Grid(origin, voxel, tuple(cells))


def _all_indices(shape) -> torch.Tensor:
    axes = [torch.arange(n) for n in shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)


@torch.no_grad()
def _evaluate(sdf_fn: SdfFn, points: torch.Tensor, chunk: int) -> torch.Tensor:
    """sdf_fn over (N, 3) points in chunks; (N,) float32 values."""
    out = [torch.zeros(0)]
    for start in range(0, len(points), chunk):
        q = points[start : start + chunk]
        f = sdf_fn(q)
        if not isinstance(f, torch.Tensor) or f.shape != q.shape[:1]:
            got = tuple(f.shape) if isinstance(f, torch.Tensor) else type(f).__name__
            raise ValueError(
                f"sdf_fn must map ({len(q)}, 3) points to ({len(q)},) values, got {got}."
            )
        out.append(f.detach().float().cpu())
    values = torch.cat(out)
    if not torch.isfinite(values).all():
        raise ValueError("sdf_fn returned NaN or inf values; check the network or its inputs.")
    return values


def _cell_corners(v: torch.Tensor) -> torch.Tensor:
    """(8, nx, ny, nz) the corner values of every cell of a (nx+1, ny+1, nz+1) grid."""
    nx, ny, nz = (s - 1 for s in v.shape)
    return torch.stack(
        [v[a : a + nx, b : b + ny, c : c + nz] for a in (0, 1) for b in (0, 1) for c in (0, 1)]
    )


def _refine_mask(values: torch.Tensor, band: float) -> torch.Tensor:
    """(2nx+1, 2ny+1, 2nz+1) bool: the fine points of the cells that may hold the surface."""
    corners = _cell_corners(values)
    near = (corners.abs() < band).all(dim=0)
    crossing = (corners.amin(dim=0) <= 0) & (corners.amax(dim=0) >= 0)
    active = near | crossing  # (nx, ny, nz) coarse cells
    fine_cells = active.repeat_interleave(2, 0).repeat_interleave(2, 1).repeat_interleave(2, 2)
    mask = torch.zeros(tuple(2 * s + 1 for s in active.shape), dtype=torch.bool)
    n = fine_cells.shape
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):  # a fine point belongs to the (up to 8) fine cells around it
                mask[a : a + n[0], b : b + n[1], c : c + n[2]] |= fine_cells
    return mask


def _upsample(values: torch.Tensor) -> torch.Tensor:
    """Trilinear interpolation onto the refined grid (exact at the shared points)."""
    size = tuple(2 * s - 1 for s in values.shape)
    return F.interpolate(values[None, None], size=size, mode="trilinear", align_corners=True)[0, 0]


def _marching_cubes(values: torch.Tensor, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    v = values.numpy()
    if not (v.min() < 0 < v.max()):
        raise ValueError(
            f"the SDF has no zero crossing inside the grid (values in [{v.min():.4g}, "
            f"{v.max():.4g}] m): nothing to mesh. Enlarge bounds to contain the surface, or "
            "check the SDF (a network early in training can be positive everywhere)."
        )
    # With f < 0 inside, skimage's default gradient_direction ("descent") winds the triangles
    # counter-clockwise seen from outside: the normals point outwards (tests/test_meshing.py).
    verts, faces, _, _ = marching_cubes(v, level=0.0, spacing=(grid.voxel,) * 3)
    return (verts + grid.origin).astype(np.float32), faces.astype(np.int64)


def extract_mesh(
    sdf_fn: SdfFn,
    bounds,
    resolution: int = 128,
    coarse: int = 16,
    chunk: int = 65536,
    lipschitz: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The zero level set of ``sdf_fn`` by coarse-to-fine evaluation and marching cubes.

    sdf_fn: maps (N, 3) float32 points (metres, torch) to (N,) SDF values (metres, < 0
        inside); called under ``torch.no_grad()`` on at most ``chunk`` points at a time.
    bounds: (min (3,), max (3,)) metres, a box around the surface (e.g. the fitted body's
        box grown by 10 cm); see :func:`make_grid` for the grid it gets.
    resolution: cells along the longest side at the finest level; ``coarse`` x a power of 2.
    coarse: cells along the longest side at the first level (authors' code: 16).
    lipschitz: an upper bound of |grad f|, which sets the band of refined cells (module
        docstring); raise it for a field that is steeper than a distance function.
    Returns (verts (M, 3) float32 metres, faces (K, 3) int64), faces wound so that their
    normals point outwards. Raises ValueError when the field has no zero crossing in the grid
    (e.g. positive everywhere): there is no empty mesh to return.
    """
    _check_sdf_fn(sdf_fn)
    levels = _check_levels(resolution, coarse)
    if not lipschitz > 0:
        raise ValueError(f"lipschitz must be > 0 (1 for a distance function), got {lipschitz!r}.")
    fine = make_grid(bounds, resolution, 2**levels)
    grid = Grid(fine.origin, fine.voxel * 2**levels, tuple(c // 2**levels for c in fine.cells))

    values = _evaluate(sdf_fn, grid.points(_all_indices(grid.shape)), chunk).reshape(grid.shape)
    evaluated = torch.ones(grid.shape, dtype=torch.bool)  # False where values are interpolated
    for _ in range(levels):
        band = lipschitz * grid.voxel * math.sqrt(3.0)  # the coarse cell's diagonal
        mask = _refine_mask(values, band)
        grid = grid.refined()
        values = _upsample(values)
        # The even-index points are the coarse points: evaluate only those not evaluated yet.
        was_evaluated = torch.zeros_like(mask)
        was_evaluated[::2, ::2, ::2] = evaluated
        index = torch.nonzero(mask & ~was_evaluated)
        values[tuple(index.T)] = _evaluate(sdf_fn, grid.points(index), chunk)
        evaluated = was_evaluated | mask
    return _marching_cubes(values, grid)


def dense_grid_mesh(
    sdf_fn: SdfFn, bounds, resolution: int = 128, coarse: int = 16, chunk: int = 65536
) -> tuple[np.ndarray, np.ndarray]:
    """The baseline of :func:`extract_mesh`: evaluate every point of the grid, then marching
    cubes. Same arguments (``coarse`` only lays out the same grid, so the two meshes can be
    compared) and result; every grid point is evaluated instead of a thin shell."""
    _check_sdf_fn(sdf_fn)
    levels = _check_levels(resolution, coarse)
    grid = make_grid(bounds, resolution, 2**levels)
    values = _evaluate(sdf_fn, grid.points(_all_indices(grid.shape)), chunk).reshape(grid.shape)
    return _marching_cubes(values, grid)
