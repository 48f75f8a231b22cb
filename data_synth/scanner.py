"""The raw 4D scanner: virtual depth cameras that ray-cast the true surface (the DFaust analogue).

AutoAvatar learns straight from raw scans (Sec. 3.3 of the paper): the IGR losses L_s and L_n
only need points on "the surface of the input raw scans" and the normals there, never a
watertight mesh or correspondences across frames. This module produces such scans from any
triangle mesh, with the defects a real multi-view depth rig has:

* depth noise along each ray that grows with depth, sigma(z) = a + b z^2 (active stereo and
  structured light triangulate, so the depth error grows quadratically with depth);
* grazing-angle dropout: a ray that meets the surface almost tangentially returns nothing;
* holes: a few blobs per camera image with no depth (specularities, hair, occluded patterns);
* outliers ("flying pixels"): a few points pushed along their ray by up to ~15 cm;
* fresh sampling every frame: the pixel grid and the camera positions jitter, so no scan point
  corresponds to a point of another frame, exactly as with DFaust's raw scans.

Each camera's depth map is triangulated with pixel-grid connectivity (triangles across depth
jumps are rejected) and normals are estimated from the depth map, never copied from the true
surface. The scan is the union of all cameras, like a raw DFaust mesh made of per-view patches.

Frame: metres, +y up, +z the body's front (as in ``skeleton.py``). Angles in radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

from geometry3d import raycast

__all__ = [
    "ScannerConfig",
    "Scan",
    "scan_mesh",
    "sample_scan_surface",
    "scan_to_trimesh",
    "expected_depth_sigma",
    "grazing_keep_probability",
    "pixel_footprint",
    "camera_directions",
]


@dataclass(frozen=True)
class ScannerConfig:
    """Virtual depth-camera rig and its noise model. Lengths in metres, angles in radians.

    Rig: ``cameras_per_ring`` cameras on each ring of ``ring_elevations`` (elevation of the
    camera above the subject's centre, seen from the centre), the rings rotated against each
    other by half a step so that together they see the subject from 2 x ``cameras_per_ring``
    azimuths; ``top_camera`` adds one camera straight above. Every camera looks at the centre
    from ``distance``, moved back further when the mesh's bounding box would not fit in its
    image with ``fit_margin`` to spare.
    """

    cameras_per_ring: int = 4
    ring_elevations: tuple[float, ...] = (math.radians(-10.0), math.radians(25.0))
    top_camera: bool = False
    distance: float = 2.5
    fov_y: float = math.radians(45.0)  # vertical field of view; pixels are square
    # (height, width) in pixels. 96 x 72 (the tutorial's): a pixel is about 2 cm on the body,
    # some 5000 scan points a frame; the cost of a frame grows with the pixels.
    image_size: tuple[int, int] = (96, 72)
    fit_margin: float = 0.05  # fraction of the half image kept free around the bounding box
    # Fresh sampling: uniform sub-pixel offset of each camera's whole pixel grid (pixels, max)
    # and Gaussian jitter of each camera position (metres, std per axis), drawn every frame.
    pixel_jitter: float = 0.5
    position_jitter: float = 0.005
    # Depth noise sigma(z) = depth_noise_a + depth_noise_b * z^2, z the depth along the optical
    # axis: 0.5 mm + 1.56 mm = 2.1 mm at 2.5 m.
    depth_noise_a: float = 0.0005
    depth_noise_b: float = 0.00025
    # Grazing-angle dropout: keep probability 1 below grazing_start, 0 beyond grazing_max, a
    # smoothstep ramp in between (incidence = angle between surface normal and ray).
    grazing_start: float = math.radians(65.0)
    grazing_max: float = math.radians(80.0)
    hole_fraction: float = 0.05  # of the pixels of each camera that hit the surface
    holes_per_camera: int = 3
    outlier_fraction: float = 0.002
    outlier_max_offset: float = 0.15  # outliers move along their ray by U(-max, max)
    # A triangle (or a normal-estimation neighbour) is rejected when the depths it joins differ
    # by more than this many pixel footprints per pixel step: 4 footprints is the depth step of
    # a surface seen at 76 degrees, so real surfaces stay connected and silhouettes do not.
    max_jump_pixels: float = 4.0
    normal_radius: int = 2  # normals from a plane fit to the (2r+1) x (2r+1) depth window

    def __post_init__(self) -> None:
        checks = (
            ("cameras_per_ring", _int_at_least(self.cameras_per_ring, 0), "an integer >= 0"),
            (
                "ring_elevations",
                all(abs(e) < math.pi / 2 for e in self.ring_elevations),
                "a tuple of elevations in (-pi/2, pi/2) radians",
            ),
            (
                "cameras_per_ring",
                1 <= self.num_cameras <= 127,
                "such that the rig has 1 to 127 cameras (Scan.camera is int8); with no ring "
                "camera set top_camera=True",
            ),
            ("distance", self.distance > 0, "> 0 metres"),
            ("fov_y", 0 < self.fov_y < math.radians(150), "in (0, 150 degrees), in radians"),
            (
                "image_size",
                len(self.image_size) == 2 and all(_int_at_least(s, 2) for s in self.image_size),
                "(height, width), integers >= 2",
            ),
            ("fit_margin", 0 <= self.fit_margin < 1, "in [0, 1)"),
            ("pixel_jitter", 0 <= self.pixel_jitter <= 0.5, "in [0, 0.5] pixels"),
            ("position_jitter", self.position_jitter >= 0, ">= 0 metres"),
            ("depth_noise_a", self.depth_noise_a >= 0, ">= 0 metres"),
            ("depth_noise_b", self.depth_noise_b >= 0, ">= 0 metres per metre^2"),
            ("grazing_max", 0 < self.grazing_max <= math.pi / 2, "in (0, pi/2] radians"),
            (
                "grazing_start",
                0 <= self.grazing_start < self.grazing_max,
                "in [0, grazing_max) radians",
            ),
            ("hole_fraction", 0 <= self.hole_fraction < 1, "in [0, 1)"),
            ("holes_per_camera", _int_at_least(self.holes_per_camera, 1), "an integer >= 1"),
            ("outlier_fraction", 0 <= self.outlier_fraction < 1, "in [0, 1)"),
            ("outlier_max_offset", self.outlier_max_offset >= 0, ">= 0 metres"),
            ("max_jump_pixels", self.max_jump_pixels > 0, "> 0"),
            ("normal_radius", _int_at_least(self.normal_radius, 1), "an integer >= 1"),
        )
        for name, ok, what in checks:
            if not ok:
                raise ValueError(
                    f"ScannerConfig.{name} must be {what}, got {getattr(self, name)!r}."
                )

    @property
    def num_cameras(self) -> int:
        return self.cameras_per_ring * len(self.ring_elevations) + int(self.top_camera)


@dataclass
class Scan:
    """One raw scan: the union of every camera's triangulated depth map.

    points: (P, 3) float32, metres, the scan vertices (one per valid depth pixel).
    normals: (P, 3) float32, unit, estimated from the depth maps, facing the camera that saw
        the point (outwards for a closed surface); an outlier keeps the normal of its pixel.
    faces: (Fs, 3) int32 into ``points``, each triangle within one camera's pixel grid,
        counter-clockwise seen from that camera.
    camera: (P,) int8, index of the camera that measured each point.
    camera_centers: (C, 3) float32, metres, where each camera was this frame.
    camera_forward: (C, 3) float32, unit optical axes; the depth of point p seen by camera c is
        ``(p - camera_centers[c]) . camera_forward[c]``.
    """

    points: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    camera: np.ndarray
    camera_centers: np.ndarray
    camera_forward: np.ndarray


def _int_at_least(x, lo: int) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x >= lo


def _check_rng(rng) -> None:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(
            f"rng must be a numpy.random.Generator, got {type(rng).__name__}; "
            "create one with numpy.random.default_rng(seed)."
        )


def _check_config(config) -> None:
    if not isinstance(config, ScannerConfig):
        raise TypeError(f"config must be a ScannerConfig, got {type(config).__name__}.")


def expected_depth_sigma(depth: np.ndarray, config: ScannerConfig) -> np.ndarray:
    """Configured std of the depth noise, metres, at ``depth`` (any shape, metres along the
    optical axis): sigma = a + b * depth^2."""
    depth = np.asarray(depth, dtype=np.float64)
    return config.depth_noise_a + config.depth_noise_b * depth**2


def grazing_keep_probability(incidence: np.ndarray, config: ScannerConfig) -> np.ndarray:
    """Probability that a ray meeting the surface at ``incidence`` (any shape, radians between
    the surface normal and the reversed ray) returns a depth: 1 up to ``grazing_start``, a
    smoothstep down to 0 at ``grazing_max``, 0 beyond."""
    s = (np.asarray(incidence, dtype=np.float64) - config.grazing_start) / (
        config.grazing_max - config.grazing_start
    )
    s = np.clip(s, 0.0, 1.0)
    return 1.0 - s * s * (3.0 - 2.0 * s)


def pixel_footprint(depth: np.ndarray, config: ScannerConfig) -> np.ndarray:
    """Side, metres, of one pixel seen at ``depth`` (any shape, metres along the optical axis)."""
    height = config.image_size[0]
    return np.asarray(depth, dtype=np.float64) * (2.0 * math.tan(config.fov_y / 2) / height)


def camera_directions(config: ScannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Nominal rig layout, before fitting and jitter.

    Returns (dirs (C, 3), right (C, 3)): unit vectors from the subject's centre to each camera
    and each camera's image x axis. Ring cameras come first, ring by ring; the top camera last.
    """
    azimuths, elevations = [], []
    step = 2.0 * math.pi / max(config.cameras_per_ring, 1)
    for k, elevation in enumerate(config.ring_elevations):
        for i in range(config.cameras_per_ring):
            # Alternate rings are rotated by half a step: they fill each other's azimuth gaps.
            azimuths.append((i + 0.5 * (k % 2)) * step)
            elevations.append(elevation)
    if config.top_camera:
        azimuths.append(0.0)
        elevations.append(math.pi / 2)
    az, el = np.array(azimuths), np.array(elevations)
    dirs = np.stack((np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)), axis=-1)
    # The image x axis stays horizontal (cameras do not roll), which also defines it for the
    # top camera, where "forward x up" would vanish.
    right = np.stack((np.cos(az), np.zeros_like(az), -np.sin(az)), axis=-1)
    return dirs, right


def _fit_distances(forward, right, up, corners, config) -> np.ndarray:
    """Smallest distance >= config.distance at which each camera sees all bounding-box corners.

    forward, right, up: (C, 3) camera axes. corners: (8, 3) relative to the centre.
    """
    height, width = config.image_size
    tan_y = math.tan(config.fov_y / 2) * (1.0 - config.fit_margin)
    tan_x = tan_y * width / height
    x = np.abs(corners @ right.T)  # (8, C)
    y = np.abs(corners @ up.T)
    z = corners @ forward.T  # > 0: farther from the camera than the centre
    # A corner at depth D + z is inside the image iff |x| <= tan_x (D + z), same for y.
    need = np.maximum(x / tan_x, y / tan_y) - z
    return np.maximum(config.distance, need.max(axis=0))


def _hole_mask(rows, cols, config, rng) -> np.ndarray:
    """Which of one camera's hit pixels (rows, cols: (N,)) fall into a hole: (N,) bool.

    ``holes_per_camera`` blobs with random centres on the hit pixels and random relative sizes;
    exactly round(hole_fraction * N) pixels, those nearest to a blob in the size-scaled pixel
    distance, are removed, so the configured fraction holds per image whatever the blobs cover.
    """
    n = len(rows)
    k = int(round(config.hole_fraction * n))
    mask = np.zeros(n, dtype=bool)
    if k == 0:
        return mask
    n_blobs = min(config.holes_per_camera, n)
    centres = rng.choice(n, size=n_blobs, replace=False)
    sizes = rng.uniform(0.5, 1.5, size=n_blobs)
    d = np.full(n, np.inf)
    for centre, size in zip(centres, sizes, strict=True):
        d = np.minimum(d, np.hypot(rows - rows[centre], cols - cols[centre]) / size)
    mask[np.argpartition(d, k - 1)[:k]] = True
    return mask


def _depth_gradients(depth, valid, config):
    """Plane fit z = z0 + gc * dcol + gr * drow to each valid pixel's depth window.

    depth, valid: (C, H, W). Neighbours farther in depth than the jump threshold are left out,
    so the fit never straddles a silhouette. Returns (pixels, z0, gc, gr, ok): pixels the
    (c, i, j) index arrays of the valid pixels, then per valid pixel (N,) the fitted depth, the
    gradients in metres per pixel, and ``ok``, False where the window holds too few
    non-collinear pixels for a plane.
    """
    r = config.normal_radius
    zp = np.pad(np.where(valid, depth, np.nan), ((0, 0), (r, r), (r, r)), constant_values=np.nan)
    c_idx, i_idx, j_idx = np.nonzero(valid)
    zc = depth[c_idx, i_idx, j_idx]
    di, dj = (g.ravel() for g in np.mgrid[-r : r + 1, -r : r + 1])  # (K,) window offsets
    # Gather the windows through flat indices into the padded maps: one fancy index, (N, K).
    rows, cols = depth.shape[1] + 2 * r, depth.shape[2] + 2 * r
    centre = (c_idx * rows + i_idx + r) * cols + j_idx + r
    zo = zp.ravel().take(centre[:, None] + di * cols + dj)
    step = np.maximum(np.abs(di), np.abs(dj))
    limit = (pixel_footprint(zc, config) * config.max_jump_pixels)[:, None] * step
    # Fit depth relative to the centre pixel: keeps the moment sums well conditioned.
    dz = zo - zc[:, None]
    with np.errstate(invalid="ignore"):
        inside = np.abs(dz) <= limit  # NaN (no depth) neighbours fail too
    dz = np.where(inside, dz, 0.0)
    w = inside.astype(np.float64)
    n, sc, sr, scc, scr, srr = (w @ np.stack((di**0, dj, di, dj * dj, dj * di, di * di), 1)).T
    sz, scz, srz = (dz @ np.stack((di**0, dj, di), 1)).T
    a, b, d = scc - sc * sc / n, scr - sc * sr / n, srr - sr * sr / n
    u, v = scz - sc * sz / n, srz - sr * sz / n
    det = a * d - b * b
    ok_flat = det > 1e-6 * n * n
    det = np.where(ok_flat, det, 1.0)
    gc, gr = (d * u - b * v) / det, (a * v - b * u) / det
    z0 = zc + (sz - gc * sc - gr * sr) / n
    return (c_idx, i_idx, j_idx), z0, gc, gr, ok_flat


def _triangulate(index, depth, config) -> np.ndarray:
    """Pixel-grid triangles of every camera. index: (C, H, W) int, point index or -1;
    depth: (C, H, W) metres. Returns (Fs, 3) int32, counter-clockwise seen from the camera."""
    valid = index >= 0
    va, vb = valid[:, :-1, :-1], valid[:, :-1, 1:]  # a b   one quad of the grid
    vc, vd = valid[:, 1:, :-1], valid[:, 1:, 1:]  #    c d
    # A full quad is split along b-c; a quad with one corner missing keeps the other three.
    candidates = (
        ("acb", va & vb & vc),
        ("cdb", vb & vc & vd),
        ("acd", va & vc & vd & ~vb),
        ("adb", va & vb & vd & ~vc),
    )
    height, width = index.shape[1:]
    flat_index, flat_depth = index.ravel(), depth.ravel()
    tris = []
    for corners, present in candidates:
        # The corners of the present quads (c, i, j) in the flattened maps, in quad order.
        cam, i, j = np.nonzero(present)
        a = (cam * height + i) * width + j
        at = {"a": a, "b": a + 1, "c": a + width, "d": a + width + 1}
        z0, z1, z2 = (flat_depth.take(at[k]) for k in corners)
        limit = pixel_footprint((z0 + z1 + z2) / 3, config) * config.max_jump_pixels
        spread = np.maximum(np.maximum(z0, z1), z2) - np.minimum(np.minimum(z0, z1), z2)
        smooth = spread <= limit
        tris.append(np.stack([flat_index.take(at[k][smooth]) for k in corners], axis=-1))
    return np.concatenate(tris).astype(np.int32)


def _coverage(verts, faces, origins, forward, right, up, offset, config) -> np.ndarray | None:
    """(C, H, W) bool: the pixels whose ray may meet a triangle of the mesh; None if unknown.

    Every point of a triangle in front of a camera projects into the bounding box of its
    corners' projections, so a ray can only hit the triangles whose box (grown by one pixel
    on every side, far more than the float32 error of the ray casting) holds its pixel. The
    boxes are painted with a summed-area table. None when a vertex is not in front of every
    camera (its projection is unbounded): then every ray is cast.
    """
    height, width = config.image_size
    n_cam = len(origins)
    focal = (height / 2) / math.tan(config.fov_y / 2)
    axes = np.concatenate((forward, right, up))  # (3C, 3)
    proj = verts @ axes.T - np.einsum("ck,ck->c", np.tile(origins, (3, 1)), axes)  # (V, 3C)
    depth = proj[:, :n_cam]
    if not (depth > 1e-6).all():
        return None
    # Pixel coordinates of the vertices: pixel (i, j) looks along x = (j + 0.5 - width / 2
    # + offset_j) / focal, y = -(i + 0.5 - height / 2 + offset_i) / focal.
    col = proj[:, n_cam : 2 * n_cam] / depth * focal + (width / 2 - 0.5 - offset[:, 1])
    row = proj[:, 2 * n_cam :] / depth * -focal + (height / 2 - 0.5 - offset[:, 0])
    bounds = []
    for coord, size in ((col, width), (row, height)):
        c0, c1, c2 = (np.take(coord, faces[:, k], axis=0) for k in range(3))  # (F, C)
        lo = np.minimum(np.minimum(c0, c1), c2) - 1.0  # first pixel, after truncation
        hi = np.maximum(np.maximum(c0, c1), c2) + 2.0  # one past the last pixel
        bounds += [np.minimum(np.maximum(b, 0.0), size).astype(np.int64) for b in (lo, hi)]
    j0, j1, i0, i1 = bounds
    # +1 at each box's first pixel, -1 past it along each axis, +1 past both: the 2-D
    # cumulative sum counts the boxes over every pixel.
    cam = np.arange(n_cam) * ((height + 1) * (width + 1))
    r0, r1 = i0 * (width + 1) + cam, i1 * (width + 1) + cam
    corner = np.concatenate((r0 + j0, r0 + j1, r1 + j0, r1 + j1), axis=None)
    sign = np.repeat(np.array([1.0, -1.0, -1.0, 1.0]), j0.size)
    count = np.bincount(corner, sign, n_cam * (height + 1) * (width + 1))
    count = count.reshape(n_cam, height + 1, width + 1).cumsum(axis=1).cumsum(axis=2)
    return count[:, :height, :width] > 0.5


# Below this many rays in the bounding boxes, finding the ones that can hit costs more than
# casting them all (e.g. the tiny preset's 64 x 48 images).
_MIN_RAYS_TO_CULL = 20000


def _as_mesh_arrays(verts, faces) -> tuple[np.ndarray, np.ndarray]:
    verts = np.asarray(verts)
    faces = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) < 3:
        raise ValueError(f"verts must have shape (V, 3) with V >= 3, got {verts.shape}.")
    if not np.issubdtype(verts.dtype, np.floating) or not np.isfinite(verts).all():
        raise ValueError("verts must be finite floats (metres); check for NaN or integer input.")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) < 1:
        raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {faces.shape}.")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be integer vertex indices, got dtype {faces.dtype}.")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise ValueError(
            f"faces must index verts, i.e. lie in [0, {len(verts) - 1}], "
            f"got [{faces.min()}, {faces.max()}]."
        )
    return verts.astype(np.float64), faces.astype(np.int64)


def scan_mesh(
    verts: np.ndarray,
    faces: np.ndarray,
    config: ScannerConfig,
    rng: np.random.Generator,
    center: np.ndarray | None = None,
) -> Scan:
    """Scan the triangle mesh (verts, faces) with the virtual rig: one raw 4D-scan frame.

    verts: (V, 3) float, metres. faces: (F, 3) int, indices into verts (any orientation).
    config: the rig and noise model. rng: every random draw of the frame comes from it (pixel
    and camera jitter, noise, holes, dropout, outliers), so one seed gives one scan.
    center: (3,) metres, the point all cameras look at; default the centre of the mesh's
    bounding box.
    Returns a Scan (points, normals, faces, camera, camera_centers, camera_forward).
    """
    verts, faces = _as_mesh_arrays(verts, faces)
    _check_config(config)
    _check_rng(rng)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    if center is None:
        center = 0.5 * (lo + hi)
    center = np.asarray(center, dtype=np.float64)
    if center.shape != (3,) or not np.isfinite(center).all():
        raise ValueError(f"center must be a finite (3,) point in metres or None, got {center}.")

    # Rig: cameras look at the centre; each one backs off until the bounding box fits.
    dirs, right = camera_directions(config)
    forward = -dirs
    up = np.cross(right, forward)  # image y axis, towards +y for every ring camera
    corners = np.stack(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij"), -1).reshape(8, 3)
    corners = corners - center
    dist = _fit_distances(forward, right, up, corners, config)
    n_cam = len(dirs)
    origins = center + dirs * dist[:, None] + rng.normal(0, config.position_jitter, (n_cam, 3))

    # Pixel grid in normalised image coordinates (x right, y up, the ray of pixel (i, j) is
    # forward + x right + y up), shifted by this frame's sub-pixel offset of each camera.
    height, width = config.image_size
    focal = (height / 2) / math.tan(config.fov_y / 2)  # pixels
    offset = rng.uniform(-config.pixel_jitter, config.pixel_jitter, (n_cam, 2))
    x = ((np.arange(width) + 0.5 - width / 2)[None, :] + offset[:, 1:2]) / focal  # (C, W)
    y = -((np.arange(height) + 0.5 - height / 2)[None, :] + offset[:, 0:1]) / focal  # (C, H)
    # Only pixels inside the projected bounding box can hit the mesh: cast just those.
    rel = corners[None] - (origins - center)[:, None]  # (C, 8, 3) corners seen from each camera
    depth_c = np.einsum("cnk,ck->cn", rel, forward)
    px = np.einsum("cnk,ck->cn", rel, right) / depth_c
    py = np.einsum("cnk,ck->cn", rel, up) / depth_c
    in_x = (x >= px.min(1, keepdims=True)) & (x <= px.max(1, keepdims=True))
    in_y = (y >= py.min(1, keepdims=True)) & (y <= py.max(1, keepdims=True))
    cast = in_y[:, :, None] & in_x[:, None, :]
    # ...and of those, only the ones near a triangle (most rays in the box miss the body),
    # where there are enough of them to pay for finding out. Leaving out rays that cannot
    # hit changes nothing: each ray is cast on its own.
    if np.count_nonzero(cast) > _MIN_RAYS_TO_CULL:
        cover = _coverage(verts, faces, origins, forward, right, up, offset, config)
        if cover is not None:
            cast &= cover
    cam_id, i_id, j_id = np.nonzero(cast)
    rays = (
        forward[cam_id]
        + x[cam_id, j_id][:, None] * right[cam_id]
        + y[cam_id, i_id][:, None] * up[cam_id]
    )
    ray_len = np.linalg.norm(rays, axis=-1)  # = 1 / cos(angle between ray and optical axis)
    rays /= ray_len[:, None]

    tri, hit = raycast.first_hits(verts, faces, origins[cam_id], rays)
    cam_id, i_id, j_id, rays, ray_len = cam_id[hit], i_id[hit], j_id[hit], rays[hit], ray_len[hit]
    normal = raycast.face_normals(verts, faces)[tri]
    cos_ray = np.einsum("nk,nk->n", normal, rays)
    # A ray along its triangle's plane (or a degenerate triangle) grazes at 90 degrees: it
    # would be dropped below anyway, and has no well-defined depth.
    sharp = np.abs(cos_ray) > 1e-9
    tri, cam_id, i_id, j_id = tri[sharp], cam_id[sharp], i_id[sharp], j_id[sharp]
    normal, cos_ray, ray_len = normal[sharp], cos_ray[sharp], ray_len[sharp]
    # Depth along the optical axis of the hit: intersect each ray with its triangle's plane
    # (embree reports only which triangle a ray hits first).
    corner0 = verts[faces[tri, 0]] - origins[cam_id]
    z_true = np.einsum("nk,nk->n", normal, corner0) / cos_ray / ray_len

    # Holes first: they remove surface the camera would have seen, whatever the angle.
    keep = np.ones(len(tri), dtype=bool)
    bounds = np.searchsorted(cam_id, np.arange(n_cam + 1))  # the hits are ordered by camera
    for cam in range(n_cam):
        sel = np.arange(bounds[cam], bounds[cam + 1])
        keep[sel[_hole_mask(i_id[sel], j_id[sel], config, rng)]] = False
    # Grazing dropout against the true face normal (either side: the mesh may be open).
    incidence = np.arccos(np.clip(np.abs(cos_ray), 0.0, 1.0))
    keep &= rng.random(len(tri)) < grazing_keep_probability(incidence, config)
    z = z_true + rng.normal(0.0, 1.0, len(tri)) * expected_depth_sigma(z_true, config)

    depth = np.full((n_cam, height, width), np.nan)
    valid = np.zeros((n_cam, height, width), dtype=bool)
    depth[cam_id[keep], i_id[keep], j_id[keep]] = z[keep]
    valid[cam_id[keep], i_id[keep], j_id[keep]] = True

    # Normals from the depth maps: a plane fit to each pixel's depth window gives the depth
    # gradient per pixel; with P(x, y) = z(x, y) (x right + y up + forward) the tangents are
    # dP/dx and dP/dy, and their cross product is the normal. A pixel with no plane (isolated
    # speckle) has no normal and is dropped, as a scanner drops it.
    (c_v, i_v, j_v), z0, gc, gr, ok = _depth_gradients(depth, valid, config)
    c_v, i_v, j_v, z0 = c_v[ok], i_v[ok], j_v[ok], z0[ok]
    z_x, z_y = gc[ok] * focal, -gr[ok] * focal  # metres per unit of x and of y
    xv, yv = x[c_v, j_v], y[c_v, i_v]
    r_v, u_v, f_v = right[c_v], up[c_v], forward[c_v]
    t_x = (z0 + xv * z_x)[:, None] * r_v + (yv * z_x)[:, None] * u_v + z_x[:, None] * f_v
    t_y = (xv * z_y)[:, None] * r_v + (z0 + yv * z_y)[:, None] * u_v + z_y[:, None] * f_v
    normals = np.cross(t_x, t_y)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    view = f_v + xv[:, None] * r_v + yv[:, None] * u_v  # un-normalised ray, unit depth
    # Face the camera: the sign of the cross product depends on the image axes' handedness.
    normals *= -np.sign(np.einsum("nk,nk->n", normals, view))[:, None]

    # Outliers are flying pixels of the sensor: they move along their ray after the normal
    # estimate of their pixel, and the triangulation below cuts them off when they jump far.
    z_meas = depth[c_v, i_v, j_v]
    is_out = rng.random(len(z_meas)) < config.outlier_fraction
    shift = rng.uniform(-config.outlier_max_offset, config.outlier_max_offset, int(is_out.sum()))
    z_meas[is_out] += shift / np.linalg.norm(view[is_out], axis=-1)  # shift along the ray
    points = origins[c_v] + view * z_meas[:, None]

    index = np.full((n_cam, height, width), -1, dtype=np.int64)
    index[c_v, i_v, j_v] = np.arange(len(c_v))
    depth = np.full((n_cam, height, width), np.nan)
    depth[c_v, i_v, j_v] = z_meas
    return Scan(
        points=points.astype(np.float32),
        normals=normals.astype(np.float32),
        faces=_triangulate(index, depth, config),
        camera=c_v.astype(np.int8),
        camera_centers=origins.astype(np.float32),
        camera_forward=forward.astype(np.float32),
    )


def sample_scan_surface(
    scan: Scan, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Uniform samples on the scan's triangles: the surface points Q_s of the IGR losses.

    scan: a Scan with at least one face. n: number of samples, >= 1. rng: the only randomness.
    Returns (points (n, 3) float32 metres, normals (n, 3) float32 unit): triangles are drawn
    with probability proportional to their area, then a uniform point inside; the normal is
    the barycentric blend of the vertex normals, renormalised (L_n compares it with grad f).
    """
    if not isinstance(scan, Scan):
        raise TypeError(f"scan must be a Scan (from scan_mesh), got {type(scan).__name__}.")
    if not _int_at_least(n, 1):
        raise ValueError(f"n must be an integer >= 1, got {n!r}.")
    _check_rng(rng)
    if len(scan.faces) == 0:
        raise ValueError(
            "scan has no faces to sample; scan a mesh that the cameras see (check center "
            "and the mesh size against ScannerConfig.distance)."
        )
    pts = scan.points.astype(np.float64)
    p0, p1, p2 = (pts.take(scan.faces[:, k], axis=0) for k in range(3))  # corners (Fs, 3)
    area = 0.5 * np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=-1)
    face = rng.choice(len(area), size=n, p=area / area.sum())
    corners = scan.faces[face]  # (n, 3): only the sampled faces' corners are needed below
    p = pts[corners]  # (n, 3 corners, 3)
    nrm = scan.normals.astype(np.float64)[corners]
    # Uniform barycentrics: fold the unit square's upper triangle back onto the lower one.
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    w = np.stack((1.0 - u - v, u, v), axis=-1)[:, :, None]  # (n, 3, 1)
    points = (w * p).sum(axis=1)
    normals = (w * nrm).sum(axis=1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    return points.astype(np.float32), normals.astype(np.float32)


def scan_to_trimesh(scan: Scan) -> trimesh.Trimesh:
    """The scan as a trimesh.Trimesh (vertices in point order, estimated vertex normals), for
    export: ``scan_to_trimesh(scan).export("frame.ply")``."""
    if not isinstance(scan, Scan):
        raise TypeError(f"scan must be a Scan (from scan_mesh), got {type(scan).__name__}.")
    return trimesh.Trimesh(
        vertices=scan.points, faces=scan.faces, vertex_normals=scan.normals, process=False
    )
