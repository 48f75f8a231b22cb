"""Checks for notebook 01, articulated observer points."""

from __future__ import annotations

import contextlib
import io

import torch

from minimal_autoavatar.observer import (
    H_MAX,
    H_MIN,
    Bracket,
    bracket_first_crossing,
    height_samples,
    points_along_normals,
    secant_step,
)

from ._harness import Case, ExerciseFailed, run_cases

__all__ = ["check_bracket_first_crossing", "check_refine_bracket"]


def refine_bracket(sdf, verts, normals, bracket, n_iters=3, method="secant"):
    """The reference of exercise 1.2: the refinement of `observer.signed_heights`, on a
    given `Bracket` (..., M) of rays ``verts + h normals`` (..., M, 3).

    Each of the ``n_iters`` steps evaluates the SDF once on all M rays, at the secant point
    of each bracket (``method="secant"``) or its midpoint ("bisection"); the new point
    replaces the end of its sign, so f_lo < 0 <= f_hi holds throughout. Returns the heights
    (..., M): a last secant step where the bracket was found, its h_lo elsewhere.
    tests/test_observer.py proves that it gives `signed_heights`' heights.
    """
    with torch.no_grad():
        h_lo, h_hi, f_lo, f_hi, found = bracket
        start = h_lo  # h_min where no bracket was found
        for _ in range(n_iters):
            h = secant_step(h_lo, f_lo, h_hi, f_hi) if method == "secant" else (h_lo + h_hi) / 2
            f = sdf(verts + h[..., None] * normals)
            inside = f < 0  # the new point replaces the end with its sign
            h_lo, f_lo = torch.where(inside, h, h_lo), torch.where(inside, f, f_lo)
            h_hi, f_hi = torch.where(inside, h_hi, h), torch.where(inside, f_hi, f)
        return torch.where(found, secant_step(h_lo, f_lo, h_hi, f_hi), start)


def _pattern(*signs: float) -> torch.Tensor:
    """One ray's samples, (1, S): the magnitudes grow away from h = 0 like an SDF's."""
    s = torch.tensor(signs, dtype=torch.float64)
    return (s * (0.002 + 0.003 * torch.arange(len(signs), dtype=torch.float64)))[None]


def check_bracket_first_crossing(func) -> None:
    """Exercise 1.1: ``bracket_first_crossing(values, hs)`` -> ``Bracket(h_lo, h_hi, f_lo,
    f_hi, found)``: the two samples around the first inside -> outside change along each
    ray, valid only when the ray starts inside; h_lo = h_hi = hs[0], f_lo = -1, f_hi = 1
    and found = False otherwise."""
    hs = height_samples(6, dtype=torch.float64)  # -2, 0, 2, 4, 6, 8 cm
    g = torch.Generator().manual_seed(1)
    noisy = torch.randn(2, 40, 6, generator=g, dtype=torch.float64) * 0.02
    noisy[..., 0] -= 0.01  # most rays start inside
    # rays of a sphere of radius 0.33 m seen from points at 0.30 m with outward normals, and
    # from points at 0.38 m (starting outside): crossings at +3 cm and none
    dirs = torch.nn.functional.normalize(
        torch.randn(8, 3, generator=g, dtype=torch.float64), dim=-1
    )
    radii = torch.tensor([0.30] * 4 + [0.38] * 4, dtype=torch.float64)[:, None]
    sphere = points_along_normals(radii * dirs, dirs, hs).norm(dim=-1) - 0.33  # (8, 6)
    cases = [
        Case("one ray, crossing between the 3rd and 4th samples",
             (_pattern(-1, -1, -1, 1, 1, 1), hs)),
        Case("one ray, crossing in the first interval", (_pattern(-1, 1, 1, 1, 1, 1), hs)),
        Case("all inside: no crossing in range", (_pattern(-1, -1, -1, -1, -1, -1), hs)),
        Case("all outside: no crossing in range", (_pattern(1, 1, 1, 1, 1, 1), hs)),
        Case("two exits: the first one counts", (_pattern(-1, -1, 1, -1, -1, 1), hs)),
        Case("outside -> inside only (entering another body part): no exit, not found",
             (_pattern(1, 1, -1, -1, -1, -1), hs)),
        Case("starts outside, enters, then exits: not found (the ray must start inside)",
             (_pattern(1, -1, -1, 1, 1, 1), hs)),
        Case("a sample exactly 0 counts as outside (values >= 0)",
             (torch.tensor([[-0.03, -0.01, 0.0, 0.01, 0.03, 0.05]], dtype=torch.float64), hs)),
        Case("8 rays of a sphere, 4 starting inside and 4 outside, (8, 6)", (sphere, hs)),
        Case("a batch of random rays, (2, 40, 6)", (noisy, hs)),
        Case("5 samples (the authors' code), a batch (2, 40, 5)",
             (noisy[..., :5], height_samples(5, dtype=torch.float64))),
    ]  # fmt: skip
    run_cases(
        "Exercise 1.1 (bracket_first_crossing)",
        func,
        bracket_first_crossing,
        cases,
        atol=0.0,
        rtol=0.0,
        hint="outputs 0-4 are h_lo, h_hi, f_lo, f_hi, found. outside = values >= 0; the first "
        "outside sample along the last axis is the bracket's upper end, the sample before it "
        "the lower end; found needs the first sample inside and some sample outside. Work "
        "along dim=-1 so any batch shape works.",
    )


check_bracket_first_crossing.reference = bracket_first_crossing  # `yours_or_reference`


# ------------------------------------------------------------- 1.2 refine_bracket

EXERCISE_12 = "Exercise 1.2 (refine_bracket)"
HINT_12 = (
    "h_lo, f_lo and h_hi, f_hi are the bracket's ends, f_lo < 0 <= f_hi. Each of the n_iters "
    "iterations takes the secant point of those two ends, h = h_lo - f_lo (h_hi - h_lo) / "
    "(f_hi - f_lo), evaluates f = sdf(verts + h[..., None] * normals) once, and puts (h, f) "
    "in place of (h_lo, f_lo) where f < 0 and of (h_hi, f_hi) elsewhere (torch.where). Then "
    "one more secant step of the bracket gives the heights, and torch.where(found, h, "
    "bracket.h_lo) keeps h_min where no bracket was found."
)


def _bracket_on(sdf, verts, normals, n_samples=6, h_min=H_MIN, h_max=H_MAX) -> Bracket:
    """The coarse search of `signed_heights`: the bracket that refine_bracket starts from."""
    hs = height_samples(n_samples, h_min, h_max, dtype=verts.dtype)
    return bracket_first_crossing(sdf(points_along_normals(verts, normals, hs)), hs)


def _unit_dirs(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(
        torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1
    )


class _Profiles:
    """Six rays along +z from the points (0.1 i, 0, 0), each with its own profile of the field
    along it, u = z - root_i: a point's height on its ray is its z, its ray is round(10 x).
    Records every point it is called on (``seen``)."""

    NAMES = ("linear: a plane's SDF", "convex", "concave", "5 mm tanh(u / 5 mm)",
             "2 mm tanh(u / 2 mm), its zero near the bracket's top", "cubic")  # fmt: skip
    ROOTS = (0.013, 0.011, 0.015, 0.013, 0.017, 0.009)

    def __init__(self):
        n = len(self.ROOTS)
        self.roots = torch.tensor(self.ROOTS, dtype=torch.float64)
        self.verts = torch.zeros(n, 3, dtype=torch.float64)
        self.verts[:, 0] = 0.1 * torch.arange(n, dtype=torch.float64)
        self.normals = torch.zeros(n, 3, dtype=torch.float64)
        self.normals[:, 2] = 1.0
        self.seen: list[torch.Tensor] = []

    @staticmethod
    def profile(i: int, u):
        if i == 0:
            return u
        if i == 1:
            return u * (1 + 20 * u)
        if i == 2:
            return u * (1 - 20 * u)
        if i == 3:
            return 0.005 * torch.tanh(u / 0.005)
        if i == 4:
            return 0.002 * torch.tanh(u / 0.002)
        return u**3 / 0.01**2

    def ray_of(self, x: torch.Tensor) -> torch.Tensor:
        return (10 * x[..., 0]).round().long().clamp(0, len(self.ROOTS) - 1)

    def value(self, i: int, h: float) -> float:
        return float(self.profile(i, torch.tensor(h - self.ROOTS[i], dtype=torch.float64)))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        self.seen.append(x.detach().reshape(-1, 3).clone())
        ray = self.ray_of(x)
        u = x[..., 2] - self.roots.to(x.dtype)[ray]
        out = torch.zeros_like(u)
        for i in range(len(self.ROOTS)):
            out = torch.where(ray == i, self.profile(i, u), out)
        return out

    def heights_per_ray(self) -> list[list[float]]:
        """The heights evaluated on each ray, in the order of the calls."""
        pts = torch.cat(self.seen) if self.seen else torch.zeros(0, 3, dtype=torch.float64)
        ray = self.ray_of(pts)
        return [pts[ray == i, 2].tolist() for i in range(len(self.ROOTS))]


def _secant(h0, f0, h1, f1) -> float:
    return h0 - f0 * (h1 - h0) / (f1 - f0) if f1 != f0 else float("nan")


def _diagnose(field: _Profiles, ray: int, bracket0, history: list[float], got: float) -> str:
    """What a step that evaluated `got` after the (right) steps `history` did wrong."""
    lo, flo, hi, fhi = bracket0
    states = {"right": [lo, flo, hi, fhi], "wrong end": [lo, flo, hi, fhi],
              "stale f": [lo, flo, hi, fhi], "last two": [lo, flo, hi, fhi]}  # fmt: skip
    for h in history:
        f = field.value(ray, h)
        for rule, st in states.items():
            if rule == "last two":
                st[:] = [st[2], st[3], h, f]
            elif (f < 0) == (rule != "wrong end"):
                st[0:2] = [h, f] if rule != "stale f" else [h, st[1]]
            else:
                st[2:4] = [h, f] if rule != "stale f" else [h, st[3]]
    a, fa, b, fb = states["right"]
    want = _secant(a, fa, b, fb)
    where = (
        f"at iteration {len(history) + 1} on ray {ray} (profile: {field.NAMES[ray]}) your "
        f"function evaluated the SDF at h = {1e3 * got:.4f} mm, expected {1e3 * want:.4f} mm, "
        f"the secant point of the bracket [{1e3 * a:.4f}, {1e3 * b:.4f}] mm"
    )
    if not a <= got <= b:
        where += f"; {1e3 * got:.4f} mm lies outside that bracket"
    close = lambda x: abs(x - got) < 1e-10  # noqa: E731
    if close(0.5 * (a + b)):
        why = (
            "that is the bracket's midpoint: bisection. Evaluate at the secant point, where "
            "the line through (h_lo, f_lo) and (h_hi, f_hi) crosses zero: where the field is "
            "nearly linear it lands next to the zero, while a midpoint only halves the bracket."
        )
    elif close(_secant(*states["last two"])):
        why = (
            "that is the secant through the last two evaluated points, the plain secant method, "
            "which forgets the bracket: after two points on the same side of the zero it "
            "extrapolates and can leave the bracket. Keep the bracket: the new point replaces "
            "the end of its own sign, so the end of the other sign stays."
        )
    elif close(_secant(*states["wrong end"])):
        why = (
            "that is the secant point of a bracket whose wrong end was replaced: a point with "
            "f < 0 is inside and replaces (h_lo, f_lo); one with f >= 0 replaces (h_hi, f_hi)."
        )
    elif close(_secant(*states["stale f"])):
        why = (
            "that is the secant point of a bracket whose heights moved while its values did "
            "not: store the new point's value f(h) with h, in the end it replaces."
        )
    else:
        why = HINT_12
    return f"{where}.\n  hint: {why}"


def _trace(func, n_iters: int = 3) -> None:
    """Run func on the six profiles and compare, ray by ray, the heights it evaluates with
    those of the reference; raise ExerciseFailed on a wrong count or the first wrong point."""
    name = (
        "six rays along +z, each with its own profile of the field (linear, convex, concave, "
        f"two tanh, cubic), {n_iters} iterations: the points where the SDF is evaluated"
    )
    field = _Profiles()
    b = _bracket_on(field, field.verts, field.normals)
    field.seen = []
    refine_bracket(field, field.verts, field.normals, b, n_iters)
    want = field.heights_per_ray()
    field.seen = []
    try:
        func(field, field.verts.clone(), field.normals.clone(), Bracket(*(t.clone() for t in b)),
             n_iters)  # fmt: skip
    except NotImplementedError:
        raise
    except Exception:  # run_cases reports it, with its case
        return
    got = field.heights_per_ray()
    counts = [len(g) for g in got]
    rays = len(counts)
    if counts != [n_iters] * rays:
        total = sum(counts)
        if total == 0:
            why = (
                "your function never calls sdf: each iteration must evaluate the SDF at its "
                "new point, to learn which end of the bracket that point replaces."
            )
        elif total > n_iters * rays:
            why = (
                "count the iterations: `for _ in range(n_iters)` evaluates n_iters times; the "
                "bracket already holds the values at its ends (f_lo, f_hi), and the final "
                "secant step evaluates nothing."
            )
        else:
            why = (
                "each of the n_iters iterations evaluates the SDF once, at its new point: "
                "`for _ in range(n_iters)`, not range(n_iters - 1), and no ray skipped."
            )
        raise ExerciseFailed(
            f"{EXERCISE_12}: wrong answer on the case '{name}': expected {n_iters} SDF "
            f"evaluations per ray (one per iteration), got {counts} on the {rays} rays.\n"
            f"  hint: {why}"
        )
    for k in range(n_iters):
        for ray in range(rays):
            if abs(got[ray][k] - want[ray][k]) > 1e-10:
                start = (float(b.h_lo[ray]), float(b.f_lo[ray]), float(b.h_hi[ray]),
                         float(b.f_hi[ray]))  # fmt: skip
                msg = _diagnose(field, ray, start, want[ray][:k], got[ray][k])
                raise ExerciseFailed(f"{EXERCISE_12}: wrong answer on the case '{name}': {msg}")


def _bracketed(sdf, verts, normals, n_iters, **coarse) -> tuple:
    """A case's arguments: the rays, their bracket from the coarse search (as a plain tuple:
    the harness copies tuples), n_iters."""
    return (sdf, verts, normals, tuple(_bracket_on(sdf, verts, normals, **coarse)), n_iters)


def check_refine_bracket(func) -> None:
    """Exercise 1.2: ``refine_bracket(sdf, verts, normals, bracket, n_iters)`` -> heights
    (..., M): n_iters secant steps that keep the bracket, each one SDF evaluation at the
    secant point, the new point replacing the end of its sign, then a final secant step;
    h_min (the bracket's h_lo) where no bracket was found."""
    _trace(func)

    def as_bracket(sdf, verts, normals, b, n_iters):  # the harness passes the bracket as a tuple
        return func(sdf, verts, normals, Bracket(*b), n_iters)

    profiles = _Profiles()
    rays = (profiles, profiles.verts, profiles.normals)
    g = torch.Generator().manual_seed(12)
    xy = 0.2 * torch.rand(40, 2, generator=g, dtype=torch.float64) - 0.1
    plane_v = torch.cat((xy, torch.zeros(40, 1, dtype=torch.float64)), 1)
    up = torch.zeros(40, 3, dtype=torch.float64)
    up[:, 2] = 1.0

    def plane(x):  # the SDF of the plane z = 10 mm + 0.1 x, heights 10 mm + 0.1 x along +z
        return (x[..., 2] - 0.01 - 0.1 * x[..., 0]) / 1.01**0.5

    def slab(x):  # negative below z = 15 mm, 0 up to 25 mm, positive above
        return (x[..., 2] - 0.015).clamp(max=0.0) + (x[..., 2] - 0.025).clamp(min=0.0)

    n = _unit_dirs(60, seed=13)
    radii = torch.tensor([0.30] * 40 + [0.38] * 10 + [0.24] * 10, dtype=torch.float64)[:, None]

    def sphere(x):
        return x.norm(dim=-1) - 0.33

    centre = torch.tensor([0.015, -0.01, 0.02], dtype=torch.float64)

    def off_centre(x):  # rays from 0.3 n are not along this sphere's gradient
        return (x - centre).norm(dim=-1) - 0.33

    axes = torch.tensor([0.34, 0.31, 0.36], dtype=torch.float64)

    def ellipsoid(x):  # a quadratic, not a distance
        return ((x / axes) ** 2).sum(-1) - 1

    def flat(x):  # the same zero set as off_centre, flat beyond 2 mm from it
        return 0.002 * torch.tanh(off_centre(x) / 0.002)

    radii_b = torch.tensor([0.29, 0.31, 0.33, 0.36], dtype=torch.float64)[:, None]

    def per_frame(x):  # (2, N, 3): frame b is a sphere of radius radii_b[b]
        return x.norm(dim=-1) - radii_b[: x.shape[0]] if x.dim() == 3 else sphere(x)

    batch_v = (0.3 * n[:30]).expand(2, 30, 3).contiguous()
    batch_n = n[:30].expand(2, 30, 3).contiguous()
    v32, n32 = (0.3 * n).float(), n.float()

    def flat32(x):
        return flat(x.double()).float()

    groups = [
        ([
            Case("the plane z = 10 mm + 0.1 x, rays along +z, n_iters = 0: no evaluation, the "
                 "heights are the secant points of the brackets",
                 _bracketed(plane, plane_v, up, 0)),
            Case("the six profiles, n_iters = 1: after the last iteration, one more secant step "
                 "of the updated bracket (not the last evaluated point)", _bracketed(*rays, 1)),
            Case("the six profiles, n_iters = 3", _bracketed(*rays, 3)),
        ], "the heights are the secant points of the brackets after the n_iters updates: with "
           "n_iters = 0 that of the bracket as given; never the last evaluated point, which the "
           "last update has already put into the bracket."),
        ([
            Case("a field exactly 0 for 15 < z < 25 mm, rays along +z, 3 iterations: the coarse "
                 "sample at 20 mm and the secant points land on f = 0, which is outside (f >= 0)",
                 _bracketed(slab, plane_v, up, 3)),
        ], "f = 0 counts as outside, as in bracket_first_crossing: inside = f < 0. Counted as "
           "inside, a point with f = 0 replaces (h_lo, f_lo) while f_hi may be 0 too, and the "
           "next secant step divides 0 by 0."),
        ([
            Case("a sphere of radius 33 cm seen from 40 rays at 30 cm (crossing at 3 cm), 10 at "
                 "38 cm (starting outside) and 10 at 24 cm (never leaving in range), 3 iterations: "
                 "the 20 rays without a bracket stay at h_min",
                 _bracketed(sphere, radii * n, n, 3)),
            Case("the search range [-3, +9] cm with 7 samples, same rays: rays without a bracket "
                 "get this range's h_min, the bracket's h_lo",
                 _bracketed(sphere, radii * n, n, 3, n_samples=7, h_min=-0.03, h_max=0.09)),
        ], "where bracket.found is False the height is bracket.h_lo (the search's h_min, which "
           "need not be observer.H_MIN): torch.where(bracket.found, h, bracket.h_lo)."),
        ([
            Case("an off-centre sphere: rays not along its gradient, 2 iterations",
                 _bracketed(off_centre, 0.3 * n[:40], n[:40], 2)),
            Case("an ellipsoid as a quadratic (x/a)^2 + (y/b)^2 + (z/c)^2 - 1, not a distance, 3 "
                 "iterations", _bracketed(ellipsoid, 0.3 * n[:40], n[:40], 3)),
            Case("2 mm tanh(f / 2 mm) of the off-centre sphere, flat away from its zero, 3 "
                 "iterations", _bracketed(flat, 0.3 * n[:40], n[:40], 3)),
            Case("a batch of 2 frames (2, 30, 3), each its own sphere (radius 29 and 31 cm), 3 "
                 "iterations", _bracketed(per_frame, batch_v, batch_n, 3)),
            Case("11 coarse samples (one every cm), the off-centre sphere, 1 iteration",
                 _bracketed(off_centre, 0.3 * n[:40], n[:40], 1, n_samples=11)),
        ], HINT_12),
    ]  # fmt: skip
    converged = [
        Case("2 mm tanh(f / 2 mm) of the off-centre sphere, 20 iterations: the zero, as 60 "
             "bisection steps find it", _bracketed(flat, 0.3 * n[:40], n[:40], 20)),
        Case("the sphere of radius 33 cm from 30 cm, 3 iterations: the known heights, 3 cm "
             "(h_min without a crossing)", _bracketed(sphere, radii * n, n, 3)),
    ]  # fmt: skip

    def bisection(sdf, verts, normals, b, n_iters):
        return refine_bracket(sdf, verts, normals, Bracket(*b), 60, method="bisection")

    total = 1
    with contextlib.redirect_stdout(io.StringIO()):
        for cases, hint in groups:
            run_cases(EXERCISE_12, as_bracket, refine_bracket_reference, cases, atol=1e-10,
                      rtol=0.0, hint=hint)  # fmt: skip
            total += len(cases)
        run_cases(EXERCISE_12, as_bracket, bisection, converged, atol=1e-10, rtol=0.0,
                  hint=HINT_12)  # fmt: skip
        total += len(converged)
        # float32, as the notebook's rays: rounding differs with the order of operations
        run_cases(EXERCISE_12, as_bracket, refine_bracket_reference,
                  [Case("float32 rays and values (what the notebook uses), the flat field, 3 "
                        "iterations", _bracketed(flat32, v32, n32, 3))],
                  atol=1e-6, rtol=0.0, hint=HINT_12)  # fmt: skip
        total += 1
    print(f"{EXERCISE_12}: all {total} cases pass.")


def refine_bracket_reference(sdf, verts, normals, b, n_iters):
    """`refine_bracket` on a bracket passed as a plain tuple."""
    return refine_bracket(sdf, verts, normals, Bracket(*b), n_iters)


check_refine_bracket.reference = refine_bracket  # `yours_or_reference`
