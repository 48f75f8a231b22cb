"""Checks for notebook 04, the IGR losses."""

from __future__ import annotations

import torch

from minimal_autoavatar import losses

from ._harness import Case, ExerciseFailed, _compare, _copy, _describe, run_cases

__all__ = ["check_sdf_and_gradient", "check_igr_terms"]

TERMS = ("L_s", "L_n", "L_igr", "L_o", "total")


def _randn(*shape: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, generator=g, dtype=torch.float64)


def _unit(*shape: int, seed: int) -> torch.Tensor:
    x = _randn(*shape, seed=seed)
    return x / x.norm(dim=-1, keepdim=True)


# ------------------------------------------------------------ 4.1 sdf_and_gradient


def _reference_sdf_and_gradient(sdf_fn, points):
    return losses.sdf_and_gradient(sdf_fn, points, create_graph=True)


def _sphere(q):  # the exact SDF of a sphere of radius 0.3 m: unit gradients
    return q.norm(dim=-1) - 0.3


_PLANE_A = torch.tensor([1.2, -0.4, 1.6], dtype=torch.float64)  # length 2.04, not a unit


def _plane(q):  # a plane, with a gradient of length 2.04 along a fixed direction
    return q @ _PLANE_A.to(q.dtype) - 0.1


def _mlp(seed: int, trainable: bool = False) -> torch.nn.Module:
    torch_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(3, 16), torch.nn.Softplus(beta=10.0),
        torch.nn.Linear(16, 16), torch.nn.Softplus(beta=10.0),
        torch.nn.Linear(16, 1),
    ).double()  # fmt: skip
    torch.random.set_rng_state(torch_state)
    net.requires_grad_(trainable)
    return net


class _MLPField:
    """A small network's field, (..., N, 3) -> (..., N); its weights are fixed per seed."""

    def __init__(self, seed: int, trainable: bool = False):
        self.net = _mlp(seed, trainable)

    def __call__(self, q):
        return self.net(q).squeeze(-1)


def _field_cases() -> list[Case]:
    mlp = _MLPField(0)
    return [
        Case("a sphere's SDF, ||q|| - 0.3, at 50 points", (_sphere, 0.4 * _randn(50, 3, seed=0))),
        Case("a plane a.q - 0.1 with ||a|| = 2.04 (not a unit gradient)",
             (_plane, _randn(20, 3, seed=1))),
        Case("a small MLP with fixed weights, 40 points", (mlp, 0.5 * _randn(40, 3, seed=2))),
        Case("the sphere, batched points (2, 30, 3): frames", (_sphere, _randn(2, 30, 3, seed=3))),
        Case("the MLP, batched points (3, 2, 10, 3)", (mlp, 0.5 * _randn(3, 2, 10, 3, seed=4))),
        Case("the MLP at a single point (1, 3)", (mlp, _randn(1, 3, seed=5))),
    ]  # fmt: skip


def _call(exercise: str, func, case: Case):
    try:
        return func(*_copy(case.args), **_copy(case.kwargs))
    except NotImplementedError:
        raise
    except RuntimeError as err:
        if "does not require grad" not in str(err):
            raise ExerciseFailed(
                f"{exercise}: your function raised RuntimeError on the case '{case.name}': {err}"
            ) from err
        raise ExerciseFailed(
            f"{exercise}: wrong answer on the case '{case.name}': autograd raised "
            f"RuntimeError ({err}); expected the gradient with respect to points that "
            "require grad: the points you are given do not.\n"
            "  hint: differentiate with respect to q = points.detach().requires_grad_(True), "
            "and evaluate sdf_fn on q."
        ) from err
    except Exception as err:
        raise ExerciseFailed(
            f"{exercise}: your function raised {type(err).__name__} on the case "
            f"'{case.name}': {err}"
        ) from err


def _fail(exercise: str, case: str, msg: str, got, want, hint: str) -> ExerciseFailed:
    return ExerciseFailed(
        "\n".join(
            [
                f"{exercise}: wrong answer on the case '{case}': {msg}.",
                f"  expected: {_describe(want)}",
                f"  got:      {_describe(got)}",
                f"  hint: {hint}",
            ]
        )
    )


def _weight_grads(loss: torch.Tensor, params: list[torch.Tensor]) -> tuple:
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return tuple(
        torch.zeros_like(p) if g is None else g for g, p in zip(grads, params, strict=True)
    )


def check_sdf_and_gradient(func) -> None:
    """Exercise 4.1: (f(q), grad_q f(q)) by torch.autograd.grad, keeping the graph so that a
    loss on the gradient (L_n, L_igr) trains the network's weights."""
    exercise = "Exercise 4.1 (sdf_and_gradient)"
    hint = (
        "make a copy of the points that requires grad (points.detach().requires_grad_(True)), "
        "evaluate f on it once, and call torch.autograd.grad(values, q, "
        "grad_outputs=torch.ones_like(values), create_graph=True); return both, untouched."
    )
    if not callable(func):
        raise TypeError(f"{exercise}: pass your function itself, got {type(func).__name__}.")
    cases = _field_cases()
    for case in cases:
        want = _reference_sdf_and_gradient(*case.args)
        got = _call(exercise, func, case)
        msg = _compare(got, want, atol=1e-9, rtol=1e-7)
        if msg:
            raise _fail(exercise, case.name, msg, got, want, hint)

    # what create_graph buys: the losses on the values and on the gradient reach the weights
    name = "an MLP whose weights require grad: d L_igr / d weights and d mean(f) / d weights"
    points = 0.5 * _randn(64, 3, seed=6)
    field = _MLPField(1, trainable=True)
    params = list(field.net.parameters())
    want_values, want_grad = _reference_sdf_and_gradient(field, points)
    want = (_weight_grads(losses.eikonal_loss(want_grad), params),
            _weight_grads(want_values.mean(), params))  # fmt: skip
    cases.append(Case(name))
    got_values, got_grad = _call(exercise, func, Case(name, (field, points)))
    for what, t, why in [
        ("gradient", got_grad, "the gradient is a constant to the optimiser (create_graph=False, "
         "or a detached or finite-difference gradient): L_n and L_igr would not train the "
         "network"),
        ("values", got_values, "the values are detached: L_s and L_o would not train the "
         "network"),
    ]:  # fmt: skip
        if not isinstance(t, torch.Tensor) or not t.requires_grad:
            raise ExerciseFailed(
                f"{exercise}: wrong answer on the case '{name}': the returned {what} has no "
                f"graph back to the weights; expected a tensor with requires_grad=True: {why}.\n"
                f"  hint: {hint}"
            )
    got = (_weight_grads(losses.eikonal_loss(got_grad), params),
           _weight_grads(got_values.mean(), params))  # fmt: skip
    for i, what in enumerate(("d L_igr / d weights", "d mean(f) / d weights")):
        msg = _compare(got[i], want[i], atol=1e-9, rtol=1e-6)
        if msg:
            raise _fail(exercise, name, f"{what}: {msg}", got[i], want[i], hint)
    print(f"{exercise}: all {len(cases)} cases pass.")


check_sdf_and_gradient.reference = _reference_sdf_and_gradient  # `yours_or_reference`


# ------------------------------------------------------------------ 4.2 igr_terms


def _reference_igr_terms(values, grad, samples, weights=(1.0, 1.0, 1.0, 0.1), gamma=50.0):
    n_s, n_n = samples.surface.shape[-2], samples.near.shape[-2]
    terms = {
        "L_s": losses.surface_loss(values[..., :n_s]),
        "L_n": losses.normal_loss(grad[..., :n_s, :], samples.normals),
        "L_igr": losses.eikonal_loss(grad[..., n_s:, :]),
        "L_o": losses.offsurface_loss(values[..., n_s + n_n :], gamma),
    }
    terms["total"] = sum(w * t for w, t in zip(weights, terms.values(), strict=True))
    return terms


def _step(counts: tuple[int, int, int], batch: tuple[int, ...], seed: int, scale: float = 0.05):
    """(values, grad, samples) of a made-up step: random values and gradients at the
    concatenated (surface, near, box) points."""
    n_s, n_n, n_b = counts
    n = n_s + n_n + n_b
    samples = losses.Samples(
        surface=_randn(*batch, n_s, 3, seed=seed),
        normals=_unit(*batch, n_s, 3, seed=seed + 1),
        near=_randn(*batch, n_n, 3, seed=seed + 2),
        box=_randn(*batch, n_b, 3, seed=seed + 3),
    )
    values = scale * _randn(*batch, n, seed=seed + 4)
    grad = _unit(*batch, n, 3, seed=seed + 5) * (1.0 + 0.5 * _randn(*batch, n, 1, seed=seed + 6))
    return values, grad, samples


def _exact_sphere_step() -> tuple:
    """An exact SDF's values and gradients: L_s = L_n = L_igr = 0 on the surface points."""
    values, grad, samples = _step((30, 20, 10), (), seed=40)
    values[:30] = 0.0
    grad[:30] = samples.normals
    grad[30:] = _unit(30, 3, seed=47)
    return values, grad, samples


def check_igr_terms(func) -> None:
    """Exercise 4.2: the four terms of Eq. (3) and their weighted sum, from the values and
    gradients at the (surface, near, box) points of one step."""
    if not callable(func):
        raise TypeError(f"Exercise 4.2 (igr_terms): pass your function itself, got {func!r}.")

    def as_tuple(*args, **kwargs):
        out = func(*args, **kwargs)
        return tuple(out.get(k) for k in TERMS) if isinstance(out, dict) else out

    def reference(*args, **kwargs):
        return tuple(_reference_igr_terms(*args, **kwargs).values())

    cases = [
        Case("an exact SDF on the surface: L_s = L_n = L_igr = 0", _exact_sphere_step()),
        Case("30 surface, 20 near, 10 box points", _step((30, 20, 10), (), seed=0)),
        Case("10 surface, 40 near, 25 box points (unequal sets)", _step((10, 40, 25), (), seed=10)),
        Case("frames: (2, ...) points, one mean over all", _step((12, 8, 16), (2,), seed=20)),
        Case("weights (1, 1, 0, 0.1): no Eikonal term", _step((15, 15, 5), (), seed=30),
             dict(weights=(1.0, 1.0, 0.0, 0.1))),
        Case("weights (2, 0.5, 3, 0.7) and gamma = 10", _step((9, 11, 13), (), seed=50),
             dict(weights=(2.0, 0.5, 3.0, 0.7), gamma=10.0)),
        Case("values of +-1 mm: L_o near 1", _step((10, 10, 20), (), seed=60, scale=0.001)),
    ]  # fmt: skip
    run_cases(
        "Exercise 4.2 (igr_terms)",
        as_tuple,
        reference,
        cases,
        atol=1e-9,
        hint="return a dict with L_s, L_n, L_igr, L_o and total; the first n_surface points are "
        "Q_s (L_s, L_n), L_igr takes the near and box points, L_o the box points only; every "
        "term is a mean, total the weighted sum with the given weights and gamma.",
    )


check_igr_terms.reference = _reference_igr_terms  # `yours_or_reference`
