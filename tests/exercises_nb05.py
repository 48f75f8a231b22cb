"""Reference solution and plausible mistakes for the check of notebook 05 (merged into
tests/test_exercises.py)."""

from __future__ import annotations

import torch

from minimal_autoavatar.observer import signed_heights
from minimal_autoavatar.rollout import rollout_step
from minimal_autoavatar.train import target_frames


def _reference(model, H, quats, trans):
    return rollout_step(model, H, quats, trans)[1]


def _step_no_shift(model, H, quats, trans):  # appends without dropping: (T + 1, V)
    h = model.heights_from_prediction(model.predict(H, quats, trans))
    return torch.cat((H, h[None]), dim=0)


def _step_drops_newest(model, H, quats, trans):  # keeps the oldest, loses H_t
    h = model.heights_from_prediction(model.predict(H, quats, trans))
    return torch.cat((H[:-1], h[None]), dim=0)


def _step_prepends(model, H, quats, trans):  # the new heights first: time runs backwards
    h = model.heights_from_prediction(model.predict(H, quats, trans))
    return torch.cat((h[None], H[:-1]), dim=0)


def _step_heights_only(model, H, quats, trans):  # returns H_{t+1} alone, not the history
    return model.heights_from_prediction(model.predict(H, quats, trans))


def _step_body_at_t(model, H, quats, trans):  # measures along the body of frame t
    pred = model.predict(H, quats, trans)
    verts, normals = model.body(quats[-2], trans[-2])
    h = signed_heights(pred, verts, normals, model.config.h_min, model.config.h_max)
    return torch.cat((H[1:], h[None]), dim=0)


def _step_ignores_history(model, H, quats, trans):  # predicts from zero heights
    h = model.heights_from_prediction(model.predict(torch.zeros_like(H), quats, trans))
    return torch.cat((H[1:], h[None]), dim=0)


def _step_repeats_last(model, H, quats, trans):  # never measures: H_t stands in for H_{t+1}
    return torch.cat((H[1:], H[-1:]), dim=0)


CASES = {
    "check_rollout_step": (
        _reference,
        [_step_no_shift, _step_drops_newest, _step_prepends, _step_heights_only,
         _step_body_at_t, _step_ignores_history, _step_repeats_last],
    ),
}  # fmt: skip


def _targets_no_history(clips, history, rollout):  # u from the clip's first frame
    return [(c.motion, u) for c in clips for u in range(c.start, c.stop - rollout + 1)]


def _targets_ignore_rollout(clips, history, rollout):  # the second step runs off the clip
    return [(c.motion, u) for c in clips for u in range(c.start + history, c.stop)]


def _targets_off_by_one(clips, history, rollout):  # stop treated as inclusive
    return [(c.motion, u) for c in clips for u in range(c.start + history, c.stop - rollout + 2)]


def _targets_from_zero(clips, history, rollout):  # frames counted from 0, not the clip's start
    return [(c.motion, u) for c in clips
            for u in range(history, c.stop - c.start - rollout + 1)]  # fmt: skip


def _targets_history_minus_one(clips, history, rollout):  # one history frame outside the clip
    return [
        (c.motion, u) for c in clips for u in range(c.start + history - 1, c.stop - rollout + 1)
    ]


CASES["check_target_frames"] = (
    target_frames,
    [_targets_no_history, _targets_ignore_rollout, _targets_off_by_one, _targets_from_zero,
     _targets_history_minus_one],
)  # fmt: skip
