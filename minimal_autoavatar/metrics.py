"""The surface-position metric of the paper (Sec. 4.1) and its rollout protocol.

Scan-to-prediction distance: the mean distance from each point of a raw scan to the
closest point of the predicted surface (the marching-cubes mesh of the predicted SDF), in
millimetres. The paper uses the vertices of a decimated scan (about 10k) with the points
farther than 10 cm from the body removed; here the scan's stored surface samples
(``Sequence.scan_points``, a few thousand uniform samples of the raw scan) play that role,
with the same 10 cm cut. Distances are exact point-to-triangle distances (trimesh).

The noise floor: the same distance from the scan to the *true* surface. No model can be
expected to get much below it, because the scan itself is noisy (depth noise, outliers,
normals estimated from depth).

Protocol (Sec. 4.1): on each clip of an evaluation split, a rollout starts every 20 frames
(the 20th frame of the clip, the 40th, ...), with the ground-truth heights only before its
first frame; the error after k rollout steps is that of the k-th predicted frame, averaged
over the rollouts. `minimal_autoavatar.evaluate` runs it for every predictor side by side.

Volume change (Sec. 4.1, Table 1 (b)): the local occupied volume at a vertex is the fraction
of ``VOLUME_SAMPLES`` points, uniform in a cube of side ``VOLUME_CUBE`` centred at the vertex,
that lie inside the surface (`volume_descriptor`); its change between adjacent frames is a
dynamic measure of the local volume (`volume_change`); the metric is the mean squared
difference of that change between the reference and the prediction (`volume_change_error`).
The authors' released code has no implementation of it, so these choices are ours:

* the vertices: the paper's are DFaust's registrations, which this dataset does not need;
  the *true* surface in template topology plays them (`Dataset.true_surface`: the same
  vertex follows the same piece of skin in every frame), without the head, hands and feet
  (`model.FROZEN_PARTS`, the paper's "high noise levels");
* the sample points: one set of offsets per vertex (`cube_offsets`, drawn once from
  ``VOLUME_SEED``, the cube's edges along the world axes), used in every frame and for the
  reference and every prediction alike, so that a change of the descriptor is a change of
  the surface, never a new draw of the points;
* inside: for a prediction, where its SDF is negative (a learned model) or inside its closed
  mesh (Template, Hold: `inside_closed_mesh`); for the reference, inside the true surface,
  a closed mesh, exactly (`inside_closed_mesh`), and inside the raw scan, which has holes,
  where its generalized winding number is at least 1/2 (`winding_numbers`, Jacobson et al.
  2013). The paper's reference is the scan; `evaluate` reports both, so that what the scan's
  holes and noise do to the metric is measured.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

__all__ = [
    "MAX_BODY_DISTANCE",
    "scan_points_near_body",
    "scan_to_mesh_distance",
    "rollout_starts",
    "VOLUME_CUBE",
    "VOLUME_SAMPLES",
    "VOLUME_SEED",
    "cube_offsets",
    "inside_closed_mesh",
    "winding_numbers",
    "volume_descriptor",
    "volume_change",
    "volume_change_error",
]

MAX_BODY_DISTANCE = 0.1  # metres: scan points farther from the body are not evaluated
VOLUME_CUBE = 0.05  # metres: the side of the cube around each vertex (the paper's 5 cm)
VOLUME_SAMPLES = 10  # points per cube (the paper's 10)
VOLUME_SEED = 0  # of `cube_offsets`


def scan_points_near_body(
    points, body_verts, max_distance: float = MAX_BODY_DISTANCE
) -> np.ndarray:
    """The scan points (P, 3) within ``max_distance`` metres of a body vertex (V, 3)."""
    p = np.asarray(points, dtype=np.float64)
    d, _ = cKDTree(np.asarray(body_verts, dtype=np.float64)).query(p)
    return p[d <= max_distance]


def scan_to_mesh_distance(points, mesh_verts, mesh_faces) -> np.ndarray:
    """(P,) metres: the distance from each point (P, 3) to the closest point of the mesh."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {p.shape}.")
    mesh = trimesh.Trimesh(
        np.asarray(mesh_verts, np.float64), np.asarray(mesh_faces), process=False
    )
    if len(mesh.faces) == 0:
        raise ValueError("the mesh has no faces; nothing to measure a distance to.")
    _, dist, _ = trimesh.proximity.closest_point(mesh, p)
    return dist


def rollout_starts(clip_start: int, clip_stop: int, steps: int, every: int = 20) -> list[int]:
    """First frames of the rollouts on a clip: every ``every`` frames from the clip's
    ``every``-th frame, as long as ``steps`` predicted frames fit in the clip."""
    return list(range(clip_start + every, clip_stop - steps + 1, every))


# --------------------------------------------------------------------------- volume change


def _points(name: str, x) -> np.ndarray:
    p = np.asarray(x, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.isfinite(p).all():
        raise ValueError(f"{name} must be finite and have shape (P, 3), got {p.shape}.")
    return p


def _mesh(verts, faces) -> tuple[np.ndarray, np.ndarray]:
    v = _points("verts", verts)
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {f.shape}.")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces must index verts (0 .. {len(v) - 1}), got {f.min()} .. {f.max()}.")
    return v, f.astype(np.int64)


def cube_offsets(
    n_vertices: int,
    samples: int = VOLUME_SAMPLES,
    side: float = VOLUME_CUBE,
    seed: int = VOLUME_SEED,
) -> np.ndarray:
    """(n_vertices, samples, 3) metres: for each vertex, ``samples`` offsets uniform in the
    axis-aligned cube of side ``side`` centred at 0, drawn once from ``seed``. A vertex's
    sample points in a frame are its position there plus its offsets."""
    if int(n_vertices) != n_vertices or n_vertices < 1 or int(samples) != samples or samples < 1:
        raise ValueError(
            f"n_vertices and samples must be positive integers, got {n_vertices}, {samples}."
        )
    if not side > 0:
        raise ValueError(f"side must be a positive length in metres, got {side}.")
    rng = np.random.default_rng(seed)
    return rng.uniform(-side / 2, side / 2, size=(int(n_vertices), int(samples), 3))


def inside_closed_mesh(points, verts, faces) -> np.ndarray:
    """(P,) bool: whether each point (P, 3) lies inside the closed triangle mesh (verts, faces)
    (trimesh's ray parity; exact for a watertight mesh, meaningless for one with holes:
    `winding_numbers`)."""
    p = _points("points", points)
    v, f = _mesh(verts, faces)
    return trimesh.Trimesh(v, f, process=False).contains(p)


_NEAR = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)


def _solid_angles(ra: torch.Tensor, rb: torch.Tensor, rc: torch.Tensor) -> torch.Tensor:
    """(n,) signed solid angles of the triangles whose corners, relative to the point, are
    ra, rb, rc (n, 3) (Van Oosterom and Strackee 1983); positive seen from the back of a
    counter-clockwise triangle, i.e. from inside a surface whose normals point outwards."""
    la, lb, lc = ra.norm(dim=1), rb.norm(dim=1), rc.norm(dim=1)
    det = (ra * torch.linalg.cross(rb, rc)).sum(1)
    den = la * lb * lc + (ra * rb).sum(1) * lc + (rb * rc).sum(1) * la + (rc * ra).sum(1) * lb
    return 2.0 * torch.atan2(det, den)


def _ranges(owner: torch.Tensor, starts: torch.Tensor, counts: torch.Tensor):
    """For each item i (owner[i] a group), the pairs (i, j), j in [starts, starts + counts)
    of its group: returns (items (n,), js (n,))."""
    n = counts[owner]
    item = torch.repeat_interleave(torch.arange(len(owner)), n)
    first = torch.cumsum(n, 0) - n
    return item, starts[owner][item] + torch.arange(len(item)) - first[item]


def winding_numbers(points, verts, faces, cell: float = 0.05, chunk: int = 1 << 20) -> np.ndarray:
    """(P,) the generalized winding number of each point (P, 3) with respect to the
    triangles (verts, faces) (Jacobson et al. 2013): the signed solid angle the triangles
    subtend, over 4 pi. 1 inside a closed surface with outward normals, 0 outside; on a
    surface with holes it falls smoothly from 1 to 0 across each hole, so "inside" is
    w >= 1/2 (a hole is closed by the least surprising patch).

    The triangles, split until no edge is longer than ``cell`` / 2, are binned in cubic cells
    of side ``cell`` (metres) by their centroids; those in the 27 cells around a point's own
    are summed exactly, every farther cell as one dipole, its triangles'
    summed area-weighted normal at their area-weighted centroid (the first-order far field of
    Barill et al. 2018). On the tutorial's bodies and scans the approximation is within a few
    hundredths of the exact sum (tests/test_volume_change.py). ``chunk``: the most
    point-triangle or point-cell pairs held in memory at once.
    """
    q = torch.from_numpy(_points("points", points))
    v, f = _mesh(verts, faces)
    if not cell > 0:
        raise ValueError(f"cell must be a positive length in metres, got {cell}.")
    # A cell's dipole stands for triangles that lie in it: split the long ones (exactly: the
    # four halves of a triangle subtend its solid angle).
    v, f = trimesh.remesh.subdivide_to_size(v, f, max_edge=cell / 2)
    v, f = torch.from_numpy(np.asarray(v, np.float64)), torch.from_numpy(np.asarray(f, np.int64))
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    normal = 0.5 * torch.linalg.cross(b - a, c - a)  # area-weighted
    area = normal.norm(dim=1)
    centroid = (a + b + c) / 3
    origin = torch.minimum(centroid.min(0).values, q.min(0).values) - 2 * cell
    grid_f = ((centroid - origin) / cell).floor().long()
    grid_q = ((q - origin) / cell).floor().long()
    dims = torch.maximum(grid_f.max(0).values, grid_q.max(0).values) + 3

    def key(g):
        return (g[..., 0] * dims[1] + g[..., 1]) * dims[2] + g[..., 2]

    order = torch.argsort(key(grid_f))
    a, b, c, normal, area, centroid = (x[order] for x in (a, b, c, normal, area, centroid))
    cells, counts = torch.unique_consecutive(key(grid_f)[order], return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    owner = torch.repeat_interleave(torch.arange(len(cells)), counts)
    dipole = torch.zeros(len(cells), 3, dtype=q.dtype).index_add_(0, owner, normal)
    weight = torch.zeros(len(cells), dtype=q.dtype).index_add_(0, owner, area)
    center = torch.zeros(len(cells), 3, dtype=q.dtype).index_add_(
        0, owner, area[:, None] * centroid
    )
    center /= weight.clamp_min(1e-300)[:, None]

    def dipoles(d: torch.Tensor, n: torch.Tensor) -> torch.Tensor:  # d: cell centre - point
        return (d * n).sum(-1) / (d * d).sum(-1).clamp_min(1e-300) ** 1.5

    # Every cell as a dipole (point x cell, by matrix products), ...
    total = torch.empty(len(q), dtype=q.dtype)
    cn, cc = (center * dipole).sum(1), (center * center).sum(1)
    rows = max(1, chunk // len(cells))
    for i in range(0, len(q), rows):
        qi = q[i : i + rows]
        r2 = (cc + (qi * qi).sum(1, keepdim=True) - 2 * qi @ center.T).clamp_min(1e-300)
        total[i : i + rows] = ((cn - qi @ dipole.T) / r2**1.5).sum(1)
    # ... less the dipoles of the 27 cells around the point, whose triangles count exactly.
    near = key(grid_q[:, None] + torch.from_numpy(_NEAR))
    pos = torch.searchsorted(cells, near).clamp_max(len(cells) - 1)
    point, slot = (cells[pos] == near).nonzero(as_tuple=True)
    cell_of = pos[point, slot]
    total.index_add_(0, point, -dipoles(center[cell_of] - q[point], dipole[cell_of]))
    pairs = torch.cumsum(counts[cell_of], 0)
    # (corners relative to a nearby point lose nothing in single precision, at half the cost)
    q32, a32, b32, c32 = (x.float() for x in (q, a, b, c))
    lo = 0
    while lo < len(point):
        hi = max(lo + 1, int(torch.searchsorted(pairs, pairs[lo] - counts[cell_of[lo]] + chunk)))
        i, j = _ranges(torch.arange(hi - lo), starts[cell_of[lo:hi]], counts[cell_of[lo:hi]])
        p, t = point[lo:hi][i], j
        qp = q32[p]
        angles = _solid_angles(a32[t] - qp, b32[t] - qp, c32[t] - qp)
        total.index_add_(0, p, angles.double())
        lo = hi
    return (total / (4 * math.pi)).numpy()


def volume_descriptor(inside) -> np.ndarray:
    """(..., V) the fraction of each vertex's sample points that lie inside: ``inside`` is
    (..., V, S) bool (`cube_offsets` placed at the vertices, tested against a surface)."""
    x = np.asarray(inside)
    if x.dtype != bool or x.ndim < 2:
        raise ValueError(
            f"inside must be a bool array of shape (..., V, S), got {x.dtype} {x.shape}."
        )
    return x.mean(-1)


def volume_change(descriptors) -> np.ndarray:
    """(K - 1, V): the descriptor's change between adjacent frames, from the descriptors
    (K, V) of K consecutive frames (K >= 2)."""
    d = np.asarray(descriptors, dtype=np.float64)
    if d.ndim != 2 or len(d) < 2:
        raise ValueError(f"descriptors must have shape (K, V) with K >= 2, got {d.shape}.")
    return d[1:] - d[:-1]


def volume_change_error(reference, prediction, vertices=None) -> np.ndarray:
    """(K - 1,): per pair of adjacent frames, the mean over the vertices of the squared
    difference between the reference's and the prediction's volume change.

    reference, prediction: (K, V) the descriptors of the same K frames (`volume_descriptor`,
    the same sample points). vertices: (V,) bool, the vertices averaged over (default all).
    """
    r, p = np.asarray(reference, np.float64), np.asarray(prediction, np.float64)
    if r.shape != p.shape:
        raise ValueError(
            "reference and prediction must have the same shape (K, V), "
            f"got {r.shape} and {p.shape}."
        )
    err = (volume_change(r) - volume_change(p)) ** 2
    if vertices is not None:
        m = np.asarray(vertices)
        if m.dtype != bool or m.shape != (r.shape[1],):
            raise ValueError(
                f"vertices must be a ({r.shape[1]},) bool mask, got {m.dtype} {m.shape}."
            )
        err = err[:, m]
    return err.mean(1)
