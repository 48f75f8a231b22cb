"""The template's UV map: per-vertex inputs become images for the UNet (paper Sec. 3.2).

"We map H_t, {dH_k}, L(p_{t+1}) and {L(dp_k)} to UV space using barycentric
interpolation. The concatenated features are fed into a UNet to generate a feature map
Z_uv. We then resample Z_uv on the UV coordinates corresponding to SMPL vertices to obtain
the per-vertex dynamic latent embeddings Z."

Both directions are fixed linear maps, so they are precomputed once per template and
resolution (`UVRasterizer`):

* **splat** (vertices -> map): every texel centre inside a UV triangle gets
  sum_k b_k x_{v_k}, the barycentric interpolation of the face's three vertex values;
* **resample** (map -> vertices): bilinear sampling at each UV copy of a vertex; a seam
  vertex has several copies (one per chart) and gets their mean.

Conventions:

* a map has shape (..., C, R, R); its column index j runs with u (to the right), its row
  index i against v (v up): row 0 is the top of the atlas, v near 1. So
  ``plt.imshow(map[c], origin="upper", extent=(0, 1, 0, 1))`` shows the atlas the right way
  up with u and v on the axes, as UV editors draw it;
* texel (i, j) has its centre at u = (j + 0.5) / R, v = 1 - (i + 0.5) / R (`texel_centres`);
  a texel is 1 / R wide;
* ``grid_sample(..., align_corners=False)`` puts pixel centres at the same places, with
  x = 2 u - 1 and y = 1 - 2 v.

Dilation. Texel centres are points: a vertex on a chart's border lies between a texel
inside the chart and one outside, and bilinear sampling there reads both. So texels whose
centre lies within `dilation` texels (Euclidean, default 1.5) of a chart also get a value:
that of the closest point of the nearest UV triangle (clamped barycentric coordinates, so
the values stay within those of the face's vertices). With dilation >= sqrt(2), every texel
that bilinear sampling at any point of a chart reads has a value. Charts closer than
2 * dilation texels share the texels between them (each goes to the nearer chart), so
sampling near such a border mixes in a little of the neighbouring chart; the template's
atlas leaves 4 texels between charts at R = 256 (2 at R = 128). The UNet's convolutions
mix neighbouring charts anyway, as with SMPL's atlas in the paper. Texels farther from
every chart are empty: 0 in every splatted map, False in `UVRasterizer.mask`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from geometry3d import check_shape

__all__ = ["barycentric", "texel_centres", "UVRasterizer"]


def barycentric(tri: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Barycentric coordinates of 2D points in 2D triangles.

    tri: (..., 3, 2) triangle corners a, b, c (any orientation, non-degenerate).
    points: (..., 2), broadcastable against tri's batch dimensions.
    Returns (..., 3) coordinates (b_a, b_b, b_c), summing to 1, all >= 0 exactly when the
    point is inside or on the triangle: b_a is the area of the triangle (p, b, c) over that
    of (a, b, c), both signed, so the orientation cancels.
    """
    check_shape("tri", tri, (3, 2), "Pass triangles as (..., 3, 2) corner coordinates.")
    check_shape("points", points, (2,), "Pass points as (..., 2).")
    a, b, c = tri.unbind(-2)

    def cross(o, p, q):  # twice the signed area of the triangle (o, p, q)
        return (p[..., 0] - o[..., 0]) * (q[..., 1] - o[..., 1]) - (p[..., 1] - o[..., 1]) * (
            q[..., 0] - o[..., 0]
        )

    area = cross(a, b, c)
    return (
        torch.stack((cross(points, b, c), cross(a, points, c), cross(a, b, points)), -1)
        / (area[..., None])
    )


def texel_centres(resolution: int) -> torch.Tensor:
    """(R, R, 2) float32 UV coordinates (u, v) of the texel centres of an R x R map.

    Entry [i, j] is (u, v) = ((j + 0.5) / R, 1 - (i + 0.5) / R): row 0 is the top (v near 1).
    """
    R = _check_resolution(resolution)
    c = (torch.arange(R, dtype=torch.float32) + 0.5) / R
    return torch.stack((c[None, :].expand(R, R), (1.0 - c)[:, None].expand(R, R)), -1)


def _check_resolution(resolution: int) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < 2:
        raise ValueError(f"resolution must be an int >= 2 (texels per side), got {resolution!r}.")
    return resolution


def _closest_on_triangle(tri: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from p (N, 2) to the boundary of tri (N, 3, 2) and the barycentric
    coordinates (N, 3) of the closest boundary point (the closest point of the triangle for
    points outside it)."""
    best_d = np.full(len(p), np.inf)
    best_b = np.zeros((len(p), 3))
    for k in range(3):
        a, b = tri[:, k], tri[:, (k + 1) % 3]
        ab = b - a
        t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-30), 0.0, 1.0)
        d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
        closer = d < best_d
        best_d[closer] = d[closer]
        bk = np.zeros((int(closer.sum()), 3))
        bk[:, k], bk[:, (k + 1) % 3] = 1.0 - t[closer], t[closer]
        best_b[closer] = bk
    return best_d, best_b


@dataclass(frozen=True)
class UVRasterizer:
    """The precomputed splat and resample maps of one mesh's UV atlas at resolution R.

    Build it with `UVRasterizer.from_mesh` or `UVRasterizer.from_template`. N is the number
    of non-empty texels (inside a chart or within the dilation of one), U the number of UV
    copies, V the number of vertices.

    resolution: R. dilation: texels, see the module docstring. num_verts: V.
    texel: (N,) long, flat index i * R + j of each non-empty texel, increasing.
    texel_face: (N,) long, the face whose values the texel holds.
    texel_verts: (N, 3) long, that face's vertices. texel_bary: (N, 3) float32, >= 0, sum 1.
    texel_inside: (N,) bool, True where the texel centre lies in the face (False: dilation).
    mask: (R, R) bool, the non-empty texels.
    grid: (U, 2) float32, the grid_sample coordinates (2u - 1, 1 - 2v) of every UV copy.
    uv_to_vert: (U,) long, the vertex of each UV copy. copies: (V,) float32, copies per vertex.
    """

    resolution: int
    dilation: float
    num_verts: int
    texel: torch.Tensor
    texel_face: torch.Tensor
    texel_verts: torch.Tensor
    texel_bary: torch.Tensor
    texel_inside: torch.Tensor
    mask: torch.Tensor
    grid: torch.Tensor
    uv_to_vert: torch.Tensor
    copies: torch.Tensor

    @classmethod
    def from_template(cls, template, resolution: int, dilation: float = 1.5) -> UVRasterizer:
        """The rasterizer of a template body (`data_synth.body.Template`, or any object with
        ``uv``, ``uv_faces``, ``uv_to_vert`` and ``num_verts``) at R = `resolution`."""
        return cls.from_mesh(
            template.uv, template.uv_faces, template.uv_to_vert, resolution, dilation,
            num_verts=template.num_verts,
        )  # fmt: skip

    @classmethod
    def from_mesh(
        cls,
        uv: torch.Tensor,
        uv_faces: torch.Tensor,
        uv_to_vert: torch.Tensor,
        resolution: int,
        dilation: float = 1.5,
        num_verts: int | None = None,
    ) -> UVRasterizer:
        """Rasterise every UV triangle of a mesh with per-corner UVs into an R x R map.

        uv: (U, 2) float in [0, 1]^2, the UV copies; charts must not overlap.
        uv_faces: (F, 3) long, each face's corners in ``uv``.
        uv_to_vert: (U,) long, the vertex of each UV copy (``uv_to_vert[uv_faces]`` are the
            mesh faces).
        resolution: R, texels per side. dilation: texels, >= 0 (module docstring).
        num_verts: V, default ``uv_to_vert.max() + 1``.
        """
        R = _check_resolution(resolution)
        check_shape("uv", uv, (2,), "Pass the (U, 2) UV copies of the atlas.")
        check_shape("uv_faces", uv_faces, (3,), "Pass (F, 3) indices into uv.")
        check_shape("uv_to_vert", uv_to_vert, (), "Pass (U,) vertex indices.")
        if uv.dim() != 2 or uv_faces.dim() != 2 or uv_to_vert.shape != (uv.shape[0],):
            raise ValueError(
                f"uv must be (U, 2), uv_faces (F, 3) and uv_to_vert (U,), got "
                f"{tuple(uv.shape)}, {tuple(uv_faces.shape)}, {tuple(uv_to_vert.shape)}."
            )
        U = uv.shape[0]
        if not bool(((uv >= -1e-6) & (uv <= 1 + 1e-6)).all()):
            raise ValueError("uv must lie in [0, 1]^2; rescale the atlas into the unit square.")
        if uv_faces.numel() and (int(uv_faces.min()) < 0 or int(uv_faces.max()) >= U):
            raise ValueError(f"uv_faces must index uv, i.e. lie in [0, {U}).")
        V = int(uv_to_vert.max()) + 1 if num_verts is None else int(num_verts)
        if U and (int(uv_to_vert.min()) < 0 or int(uv_to_vert.max()) >= V):
            raise ValueError(f"uv_to_vert must hold vertex indices in [0, {V}) (num_verts).")
        if not (isinstance(dilation, int | float) and 0 <= dilation <= R):
            raise ValueError(f"dilation must be a number of texels in [0, R], got {dilation!r}.")

        # Texel space: x = u R - 0.5, y = (1 - v) R - 0.5, so texel (i, j) sits at (x, y) = (j, i).
        uv64 = uv.detach().double().numpy()
        P = np.stack((uv64[:, 0] * R - 0.5, (1.0 - uv64[:, 1]) * R - 0.5), axis=1)
        tri = P[uv_faces.numpy()]  # (F, 3, 2)
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        twice_area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        faces = np.flatnonzero(twice_area > 1e-12)  # zero-area faces own no texel
        tri = tri[faces]

        # Every face tests the texels of its bounding box grown by the dilation: the
        # candidates of all faces are laid out flat, so the whole atlas is one array pass.
        grow = math.ceil(dilation)
        lo = np.clip(np.ceil(tri.min(1) - grow - 1e-9), 0, R - 1).astype(np.int64)
        hi = np.clip(np.floor(tri.max(1) + grow + 1e-9), 0, R - 1).astype(np.int64)
        nx, ny = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
        counts = nx * ny
        cand = np.repeat(np.arange(len(faces)), counts)
        k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        col, row = lo[cand, 0] + k % nx[cand], lo[cand, 1] + k // nx[cand]
        p = np.stack((col, row), axis=1).astype(np.float64)
        bary = barycentric(torch.from_numpy(tri[cand]), torch.from_numpy(p)).numpy()
        inside = (bary >= -1e-9).all(1)
        dist = np.zeros(len(p))
        out = ~inside
        dist[out], bary[out] = _closest_on_triangle(tri[cand[out]], p[out])
        keep = dist <= dilation
        flat, cand, bary, dist, inside = (
            (row * R + col)[keep], cand[keep], bary[keep], dist[keep], inside[keep]
        )  # fmt: skip

        # One face per texel: the nearest (a texel inside a face has distance 0; one on an
        # edge shared by two faces of a chart gets the same value from either).
        order = np.lexsort((dist, flat))
        flat, first = np.unique(flat[order], return_index=True)
        sel = order[first]
        bary = np.clip(bary[sel], 0.0, None)
        bary /= bary.sum(1, keepdims=True)
        face = faces[cand[sel]]
        mask = np.zeros(R * R, dtype=bool)
        mask[flat] = True

        uv_to_vert = uv_to_vert.long()
        grid = torch.stack((2.0 * uv[:, 0] - 1.0, 1.0 - 2.0 * uv[:, 1]), -1).float()
        copies = torch.bincount(uv_to_vert, minlength=V).float()
        if bool((copies == 0).any()):
            raise ValueError(
                f"{int((copies == 0).sum())} of the {V} vertices have no UV copy: every vertex "
                "needs one to be resampled; drop unreferenced vertices or fix num_verts."
            )
        return cls(
            resolution=R,
            dilation=float(dilation),
            num_verts=V,
            texel=torch.from_numpy(flat),
            texel_face=torch.from_numpy(face),
            texel_verts=uv_to_vert[uv_faces.long()[torch.from_numpy(face)]],
            texel_bary=torch.from_numpy(bary).float(),
            texel_inside=torch.from_numpy(inside[sel]),
            mask=torch.from_numpy(mask.reshape(R, R)),
            grid=grid,
            uv_to_vert=uv_to_vert,
            copies=copies,
        )

    def splat(self, feats: torch.Tensor) -> torch.Tensor:
        """Per-vertex features to a UV map by barycentric interpolation (Sec. 3.2).

        feats: (..., V, C) float. Returns (..., C, R, R) of the same dtype; empty texels
        (``~mask``) are 0. Linear in feats, so gradients flow back to the vertices.
        """
        V, R = self.num_verts, self.resolution
        check_shape("feats", feats, (V, -1), f"Pass per-vertex features (..., {V}, C).")
        batch, C = feats.shape[:-2], feats.shape[-1]
        # Each texel's value is the sum of its face's three corner values, weighted by the
        # barycentric coordinates: one weighted embedding bag per texel over the (V, B * C)
        # table of all batch elements (several times faster than gathering (N, 3, C) corners).
        table = feats.movedim(-2, 0).reshape(V, -1)
        vals = F.embedding_bag(
            self.texel_verts.to(feats.device),
            table,
            per_sample_weights=self.texel_bary.to(feats),
            mode="sum",
        )  # (N, B * C)
        out = feats.new_zeros(R * R, table.shape[1])
        out[self.texel.to(feats.device)] = vals
        return out.reshape(R * R, *batch, C).movedim(0, -1).unflatten(-1, (R, R)).contiguous()

    def resample(self, uv_map: torch.Tensor) -> torch.Tensor:
        """A UV map back to the vertices: bilinear sampling at every UV copy, copies averaged.

        uv_map: (..., C, R, R) float. Returns (..., V, C), same dtype. A vertex on a seam has
        one UV copy per chart; its value is their mean.
        """
        R = self.resolution
        check_shape("uv_map", uv_map, (-1, R, R), f"Pass a (..., C, {R}, {R}) UV map.")
        C, U = uv_map.shape[-3], self.grid.shape[0]
        x = uv_map.reshape(-1, C, R, R)
        grid = self.grid.to(x)[None, None].expand(x.shape[0], 1, U, 2)
        # align_corners=False: pixel centres at x = 2u - 1, as for the texel centres here.
        s = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
        s = s[:, :, 0].transpose(1, 2)  # (B, U, C)
        z = s.new_zeros(x.shape[0], self.num_verts, C).index_add_(1, self.uv_to_vert, s)
        z = z / self.copies.to(z)[:, None]
        return z.reshape(*uv_map.shape[:-3], self.num_verts, C)
