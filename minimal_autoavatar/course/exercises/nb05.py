"""Checks for notebook 05, autoregressive training and rollout."""

from __future__ import annotations

from functools import cache

import torch

from minimal_autoavatar.rollout import rollout_step

from ._harness import Case, run_cases

__all__ = ["check_rollout_step", "check_target_frames"]


@cache
def _model(history: int):
    """A small AutoAvatar with fixed random weights whose SDF crosses the height range: the
    decoder starts from the posed template and its head adds a few millimetres."""
    from data_synth.body import build_template
    from minimal_autoavatar.decoder import DecoderConfig
    from minimal_autoavatar.encoding import EncoderConfig
    from minimal_autoavatar.model import AutoAvatar, ModelConfig

    config = ModelConfig(
        encoder=EncoderConfig(
            history=history, uv_resolution=32, unet_depth=2, unet_width=8, feature_channels=8
        ),
        decoder=DecoderConfig(feature_channels=8, k=6, hidden=16, pos_freqs=2, template_prior=True),
    )
    with torch.random.fork_rng():
        torch.manual_seed(history)
        model = AutoAvatar(config, build_template("B", "tiny"))
        g = torch.Generator().manual_seed(10 + history)
        with torch.no_grad():
            for p in (model.encoder.unet.head.weight, model.decoder.head[-1].weight):
                p.copy_(0.05 * torch.randn(p.shape, generator=g))
    return model.eval()


def _history(model, seed: int, lo: float = -0.005, hi: float = 0.02) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    T, V = model.history, model.template.num_verts
    return lo + (hi - lo) * torch.rand(T, V, generator=g)


@cache
def _poses(n: int = 60):
    from data_synth.motions import make_motion

    m = make_motion("jumping_jacks", n, seed=1)
    return m.local_quats.float(), m.root_trans.float()


def _case(name: str, history: int, frame: int, seed: int) -> Case:
    model = _model(history)
    quats, trans = _poses()
    window = slice(frame - history, frame + 1)
    return Case(name, (model, _history(model, seed), quats[window], trans[window]))


def _reference(model, H, quats, trans):
    return rollout_step(model, H, quats, trans)[1]


def check_rollout_step(func) -> None:
    """Exercise 5.1: one autoregressive step, (T, V) history -> the next (T, V) history."""
    cases = [
        _case("T = 3, a standing start (frame 3)", 3, 3, seed=0),
        _case("T = 3, mid jump (frame 40)", 3, 40, seed=1),
        _case("T = 3, other heights", 3, 25, seed=2),
        _case("T = 2: a model with a history of two frames", 2, 30, seed=3),
    ]
    run_cases(
        "Exercise 5.1 (rollout_step)",
        func,
        _reference,
        cases,
        atol=1e-5,
        hint="predict frame t+1 with model.predict(H, quats, trans), measure its heights with "
        "model.heights_from_prediction (along the body posed at t+1), then drop the oldest "
        "row of H and append the new one at the end.",
    )


check_rollout_step.reference = _reference  # `yours_or_reference`


def _clips(*spans):
    from data_synth.dataset import Clip

    return [Clip("B", motion, start, stop) for motion, start, stop in spans]


def check_target_frames(func) -> None:
    """Exercise 5.2: the frames that can start a training iteration."""
    from minimal_autoavatar.train import target_frames

    cases = [
        Case("one clip of 10 frames, T = 3, teacher forcing", (_clips(("jump", 0, 10)), 3, 1)),
        Case("the same clip, a rollout of 2", (_clips(("jump", 0, 10)), 3, 2)),
        Case("a clip that starts at frame 60 (a second half)", (_clips(("run", 60, 70)), 3, 1)),
        Case("two clips, T = 2, rollout 3",
             (_clips(("jump", 0, 8), ("run", 20, 30)), 2, 3)),
        Case("a clip too short for T = 3 and a rollout of 2", (_clips(("jump", 5, 9)), 3, 2)),
        Case("arguments by name", (), dict(clips=_clips(("jump", 0, 6)), history=1, rollout=1)),
    ]  # fmt: skip
    run_cases(
        "Exercise 5.2 (target_frames)",
        func,
        target_frames,
        cases,
        hint="u needs history frames before it inside the clip (u - history >= start), and "
        "the last predicted frame u + rollout - 1 must be < stop; keep the clips' order.",
    )
