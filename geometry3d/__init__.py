"""Rotations and mesh basics: the layer under both the world and the method.

``data_synth`` (the world: body model, soft tissue, scanner, dataset) and
``minimal_autoavatar`` (the method) both build on this package, which imports neither:
quaternion algebra, vertex normals, shape checks, and ray casting against triangle
meshes (`geometry3d.raycast`).

Conventions, used everywhere in the package:

* quaternions are ``(w, x, y, z)``, unit norm, Hamilton product, and rotate a
  vector as ``v' = q v q^-1`` (active rotation, right-handed);
* ``quat_mul(a, b)`` is the rotation "first ``b``, then ``a``", like the matrix
  product ``R(a) @ R(b)``;
* axis-angle vectors are ``axis * angle`` in radians;
* lengths are metres.

All functions take torch tensors with arbitrary leading batch dimensions.
"""

from __future__ import annotations

import torch

__all__ = [
    "check_shape",
    "quat_mul",
    "quat_conjugate",
    "quat_normalize",
    "quat_rotate",
    "quat_from_axis_angle",
    "quat_to_axis_angle",
    "quat_to_matrix",
    "quat_from_matrix",
    "quat_identity",
    "vertex_normals",
]


def check_shape(name: str, x: torch.Tensor, last: tuple[int, ...], hint: str = "") -> None:
    """Raise a ValueError naming ``name`` unless ``x`` is a tensor ending in ``last``.

    ``last`` may hold ``-1`` for "any size".
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}. {hint}".strip())
    ok = x.dim() >= len(last) and all(
        want in (-1, got) for want, got in zip(last, x.shape[x.dim() - len(last) :], strict=True)
    )
    if not ok:
        want = "(..., " + ", ".join("*" if s == -1 else str(s) for s in last) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}. {hint}".strip())


def quat_identity(*batch: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Identity rotations, shape ``(*batch, 4)``."""
    q = torch.zeros(*batch, 4, dtype=dtype, device=device)
    q[..., 0] = 1.0
    return q


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b``: rotate by ``b`` first, then by ``a``.

    a, b: (..., 4) quaternions (w, x, y, z), broadcastable. Returns (..., 4).
    """
    check_shape("a", a, (4,))
    check_shape("b", b, (4,))
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    """Conjugate ``(w, -x, -y, -z)``, the inverse of a unit quaternion. q: (..., 4)."""
    check_shape("q", q, (4,))
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Scale to unit norm and pick the hemisphere ``w >= 0`` (q and -q are the same rotation).

    q: (..., 4), not all zero. Returns (..., 4).
    """
    check_shape("q", q, (4,))
    n = q.norm(dim=-1, keepdim=True)
    if bool((n <= eps).any()):
        raise ValueError("q contains zero quaternions, which are no rotation; check its source.")
    q = q / n
    return torch.where(q[..., :1] < 0, -q, q)


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4), broadcastable."""
    check_shape("q", q, (4,))
    check_shape("v", v, (3,))
    shape = torch.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    q, v = q.expand(*shape, 4), v.expand(*shape, 3)
    w, u = q[..., :1], q[..., 1:]
    # v' = v + 2 w (u x v) + 2 u x (u x v), the expanded form of q v q^-1.
    uv = torch.cross(u, v, dim=-1)
    return v + 2.0 * (w * uv + torch.cross(u, uv, dim=-1))


def quat_from_axis_angle(aa: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors (..., 3), radians, to unit quaternions (..., 4)."""
    check_shape("aa", aa, (3,))
    angle = aa.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    # sin(half)/angle -> 1/2 as angle -> 0; the series keeps gradients finite at zero.
    small = angle < 1e-6
    safe = torch.where(small, torch.ones_like(angle), angle)
    k = torch.where(small, 0.5 - angle**2 / 48.0, torch.sin(half) / safe)
    return torch.cat((torch.cos(half), aa * k), dim=-1)


def quat_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (..., 4) to axis-angle vectors (..., 3), angle in [0, pi]."""
    check_shape("q", q, (4,))
    q = torch.where(q[..., :1] < 0, -q, q)
    s = q[..., 1:].norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, q[..., :1])
    small = s < 1e-6
    safe = torch.where(small, torch.ones_like(s), s)
    k = torch.where(small, 2.0 + angle**2 / 12.0, angle / safe)
    return q[..., 1:] * k


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (..., 4) to rotation matrices (..., 3, 3)."""
    check_shape("q", q, (4,))
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        (
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ),
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def quat_from_matrix(m: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) to unit quaternions (..., 4) with w >= 0.

    Uses the largest of the four candidate denominators (Shepperd's method), so it is
    accurate for every rotation, including half turns.
    """
    check_shape("m", m, (3, 3))
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    cand = torch.stack(
        (
            torch.stack(
                (
                    1 + m00 + m11 + m22,
                    m[..., 2, 1] - m[..., 1, 2],
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] - m[..., 0, 1],
                ),
                -1,
            ),
            torch.stack(
                (
                    m[..., 2, 1] - m[..., 1, 2],
                    1 + m00 - m11 - m22,
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                ),
                -1,
            ),
            torch.stack(
                (
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m00 + m11 - m22,
                    m[..., 1, 2] + m[..., 2, 1],
                ),
                -1,
            ),
            torch.stack(
                (
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m00 - m11 + m22,
                ),
                -1,
            ),
        ),
        dim=-2,
    )  # (..., 4 candidates, 4); candidate i has component i equal to 4 q_i^2
    diag = torch.stack(
        (1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22), -1
    )
    best = diag.argmax(dim=-1, keepdim=True)
    q = torch.gather(cand, -2, best[..., None].expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    return quat_normalize(q)


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals.

    verts: (..., V, 3) float, metres. faces: (F, 3) long, counter-clockwise seen from
    outside. Returns (..., V, 3), pointing outwards for a consistently oriented mesh.
    """
    check_shape("verts", verts, (-1, 3))
    check_shape("faces", faces, (-1, 3))
    v0, v1, v2 = (verts[..., faces[:, i], :] for i in range(3))
    fn = torch.cross(v1 - v0, v2 - v0, dim=-1)  # length = 2 * area: area weighting for free
    n = torch.zeros_like(verts)
    for i in range(3):
        n.index_add_(-2, faces[:, i], fn)
    return torch.nn.functional.normalize(n, dim=-1, eps=1e-12)
