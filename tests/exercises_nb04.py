"""Reference solutions and plausible mistakes for the checks of notebook 04 (merged into
tests/test_exercises.py)."""

from __future__ import annotations

import torch

from minimal_autoavatar import losses
from minimal_autoavatar.course.exercises import check_igr_terms


def _solved_sdf_and_gradient(sdf_fn, points):
    return losses.sdf_and_gradient(sdf_fn, points, create_graph=True)


def _no_create_graph(sdf_fn, points):  # right numbers, but a constant to the optimiser
    return losses.sdf_and_gradient(sdf_fn, points, create_graph=False)


def _gradient_of_the_sum(sdf_fn, points):  # returns the summed value, not one per point
    q = points.detach().requires_grad_(True)
    total = sdf_fn(q).sum()
    (grad,) = torch.autograd.grad(total, q, create_graph=True)
    return total, grad


def _points_not_requiring_grad(sdf_fn, points):  # autograd has nothing to differentiate by
    values = sdf_fn(points)
    (grad,) = torch.autograd.grad(values.sum(), points, create_graph=True)
    return values, grad


def _gradient_wrt_values(sdf_fn, points):  # d f / d f: ones, of the values' shape
    q = points.detach().requires_grad_(True)
    values = sdf_fn(q)
    (grad,) = torch.autograd.grad(values.sum(), values, create_graph=True)
    return values, grad


def _detached_values(sdf_fn, points):  # L_s and L_o would not train the network
    values, grad = losses.sdf_and_gradient(sdf_fn, points, create_graph=True)
    return values.detach(), grad


def _finite_differences(sdf_fn, points, h=1e-4):  # central differences: close, not exact
    eye = torch.eye(3, dtype=points.dtype)
    values = sdf_fn(points)
    with torch.no_grad():
        grad = torch.stack(
            [(sdf_fn(points + h * e) - sdf_fn(points - h * e)) / (2 * h) for e in eye], -1
        )
    return values, grad


def _sign_flipped(sdf_fn, points):  # the normals would point inwards
    values, grad = losses.sdf_and_gradient(sdf_fn, points, create_graph=True)
    return values, -grad


def _normalised(sdf_fn, points):  # unit gradients: L_igr would always be 0
    values, grad = losses.sdf_and_gradient(sdf_fn, points, create_graph=True)
    return values, grad / grad.norm(dim=-1, keepdim=True)


# the solution: the check's own reference (the terms of `losses` on the sets' slices)
_solved_igr_terms = check_igr_terms.reference


def _with(name, **change):
    """The solution with some terms replaced by functions of (values, grad, samples, weights,
    gamma)."""

    def wrong(values, grad, samples, weights=(1.0, 1.0, 1.0, 0.1), gamma=50.0):
        terms = _solved_igr_terms(values, grad, samples, weights, gamma)
        for k, f in change.items():
            terms[k] = f(values, grad, samples, weights, gamma)
        return terms

    wrong.__name__ = name
    return wrong


def _n(samples):
    return samples.surface.shape[-2], samples.near.shape[-2]


_eikonal_box_only = _with(  # L_igr on the box points only, not the near-surface ones
    "_eikonal_box_only",
    L_igr=lambda v, g, s, w, gamma: losses.eikonal_loss(g[..., sum(_n(s)) :, :]),
)
_eikonal_everywhere = _with(  # L_igr on every point, the surface ones too
    "_eikonal_everywhere", L_igr=lambda v, g, s, w, gamma: losses.eikonal_loss(g)
)
_eikonal_squared_norm = _with(  # (||g||^2 - 1)^2, as if it were cheaper
    "_eikonal_squared_norm",
    L_igr=lambda v, g, s, w, gamma: (((g[..., _n(s)[0] :, :] ** 2).sum(-1) - 1) ** 2).mean(),
)
_offsurface_near_and_box = _with(  # L_o on the near-surface points as well
    "_offsurface_near_and_box",
    L_o=lambda v, g, s, w, gamma: losses.offsurface_loss(v[..., _n(s)[0] :], gamma),
)
_offsurface_no_abs = _with(  # exp(-gamma f): huge inside the surface
    "_offsurface_no_abs",
    L_o=lambda v, g, s, w, gamma: torch.exp(-gamma * v[..., sum(_n(s)) :]).mean(),
)
_offsurface_fixed_gamma = _with(  # ignores the argument
    "_offsurface_fixed_gamma",
    L_o=lambda v, g, s, w, gamma: losses.offsurface_loss(v[..., sum(_n(s)) :], 50.0),
)
_normal_squared = _with(  # ||g - n||^2
    "_normal_squared",
    L_n=lambda v, g, s, w, gamma: ((g[..., : _n(s)[0], :] - s.normals) ** 2).sum(-1).mean(),
)


def _total_unweighted(values, grad, samples, weights=(1.0, 1.0, 1.0, 0.1), gamma=50.0):
    terms = _solved_igr_terms(values, grad, samples, weights, gamma)
    terms["total"] = terms["L_s"] + terms["L_n"] + terms["L_igr"] + terms["L_o"]
    return terms


def _a_tuple(values, grad, samples, weights=(1.0, 1.0, 1.0, 0.1), gamma=50.0):  # no names
    return tuple(_solved_igr_terms(values, grad, samples, weights, gamma).values())[:4]


CASES = {
    "check_sdf_and_gradient": (
        _solved_sdf_and_gradient,
        [_no_create_graph, _gradient_of_the_sum, _points_not_requiring_grad,
         _gradient_wrt_values, _detached_values, _finite_differences, _sign_flipped,
         _normalised],
    ),
    "check_igr_terms": (
        _solved_igr_terms,
        [_eikonal_box_only, _eikonal_everywhere, _eikonal_squared_norm,
         _offsurface_near_and_box, _offsurface_no_abs, _offsurface_fixed_gamma,
         _normal_squared, _total_unweighted, _a_tuple],
    ),
}  # fmt: skip
