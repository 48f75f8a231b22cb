"""Reference solutions and plausible mistakes for the checks of notebook 04 (merged into
tests/test_exercises.py)."""

from __future__ import annotations

import torch

from minimal_autoavatar import losses


def _eikonal_squared_norm(grad):  # (||g||^2 - 1)^2: the squared norm, as if it were cheaper
    return (((grad**2).sum(-1) - 1.0) ** 2).mean()


def _eikonal_norm_squared_no_minus(grad):  # ||g||^2 - 1, not squared: can go negative
    return ((grad**2).sum(-1) - 1.0).mean()


def _eikonal_sum(grad):  # a sum, as the paper writes L_s and L_n: scales with the point count
    return ((grad.norm(dim=-1) - 1.0) ** 2).sum()


def _eikonal_wrong_axis(grad):  # the norm over the points instead of x, y, z
    return ((grad.norm(dim=-2) - 1.0) ** 2).mean()


def _eikonal_abs(grad):  # |(||g|| - 1)|: an L1 penalty
    return (grad.norm(dim=-1) - 1.0).abs().mean()


def _eikonal_per_frame_last(grad):  # the mean of the last frame only
    return ((grad.norm(dim=-1) - 1.0) ** 2).reshape(-1, grad.shape[-2])[-1].mean()


def _offsurface_no_abs(values, gamma=50.0):  # exp(-gamma f): huge inside the surface
    return torch.exp(-gamma * values).mean()


def _offsurface_plus(values, gamma=50.0):  # exp(+gamma |f|): rewards the zero crossings
    return torch.exp(gamma * values.abs()).mean()


def _offsurface_fixed_gamma(values, gamma=50.0):  # ignores the argument
    return torch.exp(-50.0 * values.abs()).mean()


def _offsurface_sum(values, gamma=50.0):
    return torch.exp(-gamma * values.abs()).sum()


def _offsurface_squared(values, gamma=50.0):  # exp(-gamma f^2): a Gaussian, far too wide
    return torch.exp(-gamma * values**2).mean()


CASES = {
    "check_eikonal_loss": (
        losses.eikonal_loss,
        [_eikonal_squared_norm, _eikonal_norm_squared_no_minus, _eikonal_sum,
         _eikonal_wrong_axis, _eikonal_abs, _eikonal_per_frame_last],
    ),
    "check_offsurface_loss": (
        losses.offsurface_loss,
        [_offsurface_no_abs, _offsurface_plus, _offsurface_fixed_gamma, _offsurface_sum,
         _offsurface_squared],
    ),
}  # fmt: skip
