"""Staged training (paper Sec. 3.4): teacher forcing, then rollout.

Stage 1 (teacher forcing): a step takes the ground-truth heights H_{t-T+1..t} (measured on
the raw scans, `targets.scan_heights`) and the fitted poses p_{t-T+1..t+1}, predicts the
SDF of frame t+1 and is trained on that frame's raw scan with the IGR losses of Eq. (3).

Stage 2 (rollout of 2): the first step as in stage 1; the second step is fed the heights of
the model's *own* first prediction (computed by the observer-point search, detached: no
backpropagation through time, as in the authors' code) and trained on the scan of frame
t+2. The loss is the mean over the two steps. This teaches the model to recover from its
own small errors, which teacher forcing never shows it.

Adam, batch size 1 (one frame of one sequence of the training split per iteration), the
learning rates of the paper for the ``paper`` config. Configurations (`CONFIGS`):

* ``tiny``: the tiny dataset and a miniature network; a few seconds; for tests.
* ``tutorial``: the tutorial dataset, the tutorial-size network, trained on a 2-core CPU
  (the time it took is in ``tutorial.json``); the shipped model
  (``minimal_autoavatar/models/tutorial.pt``). It departs from the paper, each departure a
  config field and an ablation row (benchmarks/RESULTS.md, "Departures from the paper"):
  a longer history of heights (HEIGHTS_HISTORY) beside the poses of the last 3 and the
  skin's acceleration (`encoding.EncoderConfig`); a predicted change of the heights, filled
  holes and the prior heights fed back (`model.ModelConfig`); and, instead of Eq. (3), the
  heights objectives of `losses` in three stages: the prior heights one step ahead of
  histories corrupted by noise (`losses.history_noise`, HISTORY_NOISE); the prior heights
  on the model's own 6-step rollouts without noise; then the decoder alone, the encoder
  frozen, reading that prior back through the SDF (`losses.heights_loss`).
* ``tutorial_pose``, ``tutorial_pose_dpose``, ``tutorial_posetcn``, ``tutorial_gembed``,
  ``tutorial_lembed``, ``tutorial_paper_inputs``: the other learned rows of Table 1 (Pose,
  Pose+dPose, PoseTCN, G-embed, L-embed, and the full model with the paper's inputs), each a
  configuration of the same encoder and decoder (`ARCHITECTURES`: `posetcn`, `embeddings`),
  on the same data at about the same budget (their shipped files sit beside the tutorial
  model; ``make table1`` trains whichever is missing).
* ``tutorial_snarf``: Table 1's SNARF row (`snarf`: a canonical surface posed by a learned
  forward skinning field through root finding), on the same data and scans with Eq. (3)
  and the tutorial's heights loss, as many iterations as the full model's training time
  buys it.
* ``tutorial_softsmpl``: the paper's Fig. 7 comparison, SoftSMPL (`softsmpl`: a GRU over the
  fitted poses predicting the template's soft-tissue offsets), trained on the registrations
  of the same clips (the true surface in template topology, which no real scan gives)
  unposed with their own poses, instead of the scans. Both are shipped beside the others.
* ``paper``: the paper's sizes, point counts, iterations and learning rates, on the
  ``full`` dataset; for a GPU.

A run lives in a folder (default ``runs/<config>``): ``checkpoint.pt`` (written every
``checkpoint_every`` iterations and at the end of each stage, atomically: a temporary file
renamed into place, so an interrupted run never leaves a corrupt checkpoint), ``log.csv``
(one row per iteration), ``heights.csv`` (every ``checkpoint_every`` iterations, the heights
error on training and held-out frames, `monitor_heights`) and ``config.json``. Running the
same config again resumes from the checkpoint, and says so when the run has finished; a
finished run whose config has since gained stages after its own goes on with the new ones
(the same computation as the longer config from scratch); a checkpoint of another config or
dataset is refused with a message.

Command line: ``python -m minimal_autoavatar train --config tutorial [--device cpu]``.
"""

from __future__ import annotations

import ast
import csv
import dataclasses
import hashlib
import importlib
import inspect
import json
import math
import os
import random
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from data_synth.dataset import PRESETS, Dataset, Sequence, splits
from minimal_autoavatar.decoder import DecoderConfig
from minimal_autoavatar.embeddings import (
    EmbeddingAvatar,
    EmbeddingConfig,
    embedding_config,
    frame_index,
    latent_step_losses,
)
from minimal_autoavatar.encoding import EncoderConfig, missing_heights
from minimal_autoavatar.losses import (
    STAGE1,
    STAGE2,
    TUTORIAL_STAGE1,
    TUTORIAL_STAGE2,
    SamplingConfig,
    heights_loss,
    history_noise,
    igr_losses,
    prior_heights_loss,
    sample_points,
)
from minimal_autoavatar.model import AutoAvatar, ModelConfig, model_config
from minimal_autoavatar.posetcn import PoseTCNAvatar, PoseTCNConfig, posetcn_config
from minimal_autoavatar.snarf import SnarfAvatar, SnarfConfig
from minimal_autoavatar.softsmpl import (
    SoftSmplAvatar,
    SoftSmplConfig,
    registration_loss,
    registration_offsets,
)
from minimal_autoavatar.targets import scan_heights

__all__ = [
    "StageConfig",
    "TrainConfig",
    "CONFIGS",
    "get_config",
    "FORWARD_MODULES",
    "ARCHITECTURES",
    "build_model",
    "model_config_from_dict",
    "forward_modules",
    "code_version",
    "Frames",
    "target_frames",
    "LOSSES",
    "PARTS",
    "training_step",
    "make_optimizer",
    "begin_stage",
    "stage_pairs",
    "train",
    "save_checkpoint",
    "load_checkpoint",
    "load_model",
    "model_from_state",
    "CheckpointError",
    "read_log",
    "monitor_heights",
]

CHECKPOINT_FORMAT = 1
LOSS_NAMES = ("L_s", "L_n", "L_igr", "L_o", "L_hp", "L_hs", "L_z", "L_reg", "total")
# What a stage can train on: Eq. (3), the two terms of the heights loss (not in the paper),
# for G-embed and L-embed the next code of the dynamics (`embeddings`), and for SoftSMPL
# the registrations (`softsmpl.registration_loss`)
LOSSES = ("igr", "prior", "sdf", "latent", "registration")
# The parts of the network (`model.AutoAvatar` attributes) a stage can leave untrained
PARTS = ("encoder", "decoder")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used here (other config, dataset or format)."""


@dataclass(frozen=True)
class StageConfig:
    """One training stage. iterations: optimiser steps; lr: Adam's learning rate;
    sampling: the points per frame (`losses.SamplingConfig`); rollout: the steps per
    iteration (1 = teacher forcing, 2 = the paper's stage 2).

    losses: which objectives the stage sums (`LOSSES`): "igr", Eq. (3) on the raw scan (the
        paper's, alone); "prior", `prior_heights_loss` (L_hp, the prior heights against the
        scan's heights: no decoder evaluated, the cheapest); "sdf", `heights_loss` (L_hs,
        the SDF along the observer rays); the last two are not in the paper. For G-embed
        and L-embed (`embeddings`), "prior" and "sdf" auto-decode every training frame
        from its own code, and "latent" (alone) trains the dynamics on the codes (L_z);
        "registration" (alone, SoftSMPL's) the predicted mesh on the frame's registration
        (L_reg, `softsmpl.registration_loss`).
    frozen: the parts of the network this stage does not train (`PARTS`): ("encoder",)
        trains the decoder alone, to read back the prior heights that the encoder learnt in
        the stages before without changing them (the encoder's features still feed it).
        Not in the paper.
    history_noise: sigma, metres: the ground-truth history heights are corrupted by a
        random walk over its T frames, smooth over the body (`history_noise`), whose last
        frame has standard deviation sigma, before a step predicts from them (the noise
        injection of Sanchez-Gonzalez et al. 2020). The target is not moved, so the change
        the model must predict includes undoing the noise of H_t: it learns to pull a
        drifting history back, which a rollout needs. Not in the paper; 0 = off; no effect on
        a pose-only model.
    """

    iterations: int
    lr: float
    sampling: SamplingConfig
    rollout: int = 1
    losses: tuple[str, ...] = ("igr",)
    history_noise: float = 0.0
    frozen: tuple[str, ...] = ()

    def __post_init__(self):
        if self.iterations < 0 or self.rollout < 1 or not self.lr > 0:
            raise ValueError(
                f"StageConfig needs iterations >= 0, rollout >= 1 and lr > 0, got {self}."
            )
        if not 0 <= self.history_noise < 0.02:
            raise ValueError(
                f"StageConfig.history_noise is a standard deviation in metres, 0 (off) to "
                f"0.02, got {self.history_noise}."
            )
        if not self.losses or any(x not in LOSSES for x in self.losses):
            raise ValueError(
                f"StageConfig.losses must be a non-empty tuple of {LOSSES}, got {self.losses!r}."
            )
        if "registration" in self.losses and len(self.losses) > 1:
            raise ValueError(
                "StageConfig.losses: 'registration' (a SoftSMPL model's) trains alone, got "
                f"{self.losses!r}."
            )
        if any(x not in PARTS for x in self.frozen) or set(self.frozen) == set(PARTS):
            raise ValueError(
                f"StageConfig.frozen must be a tuple of {PARTS} that leaves one part to train, "
                f"got {self.frozen!r}."
            )


@dataclass(frozen=True)
class TrainConfig:
    """A training run: what data, what model, which stages.

    dataset: a `data_synth` preset. subject: whose model (AutoAvatar is subject-specific).
    stages: stage 1 then stage 2. seed: the only randomness (frames, points, weights).
    checkpoint_every: iterations between checkpoints.
    """

    name: str
    dataset: str
    subject: str
    model: ModelConfig
    stages: tuple[StageConfig, ...]
    seed: int = 0
    checkpoint_every: int = 50

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        stages = tuple(
            StageConfig(
                **{
                    **s,
                    "sampling": SamplingConfig(**s["sampling"]),
                    "losses": tuple(s["losses"]),
                    "frozen": tuple(s.get("frozen", ())),
                }
            )
            for s in d.pop("stages")
        )
        return cls(model=model_config_from_dict(d.pop("model")), stages=stages, **d)


_TINY_MODEL = ModelConfig(
    encoder=EncoderConfig(uv_resolution=32, unet_depth=2, unet_width=8, feature_channels=16),
    decoder=DecoderConfig(feature_channels=16, k=6, hidden=32, pos_freqs=2),
    predict_change=True,
    fill_holes=True,
)
_HEIGHTS = ("prior", "sdf")
# metres: the std of the noise on the history of the tutorial recipe's training steps
# (`history_noise`), about the error the rollout adds to its history per step
HISTORY_NOISE = 0.0015
# frames of heights the tutorial model sees (the paper: T = 3). From frame to frame the heights
# of a raw scan move several times more by the scan's noise than by the soft tissue: a linear
# predictor needs many frames to tell where the tissue is going, and more than 12 hardly help
# (benchmarks/results/history_length.md)
HEIGHTS_HISTORY = 12
# G-embed's and L-embed's stages: the codes with the shape decoder (the prior heights, then
# both heights losses) for as many iterations as the pose-only recipe's first two stages,
# then the dynamics alone, which are cheap
EMBED_ITERATIONS = (1500, 500, 6000)
SNARF_ITERATIONS = (750, 200)
# SoftSMPL's stages: a step costs about 20 ms, so that these take about half the full model's
# time (its loss has flattened by then)
SOFTSMPL_ITERATIONS = (20000, 5000)


def _tutorial(name: str, variant: str) -> TrainConfig:
    """The tutorial recipe for one Table 1 variant: the same data and about the same budget for
    each. "Ours" has the tutorial's inputs (below); "Ours (paper inputs)" the paper's (T = 3
    frames of heights and poses, no skin acceleration), otherwise the same recipe, so that the
    departure is a row of the table; "PoseTCN" is `posetcn` (16 poses); "G-embed" and
    "L-embed" are `embeddings`, whose two phases share the budget: auto-decoding as the
    pose-only recipe, then the dynamics. A pose-only model has no state to roll out: an
    own-rollout stage is six frames per step to it, and a decoder stage with a frozen encoder
    leaves its encoder, which must learn the whole offset from the template, short of
    training (that recipe put both pose-only models farther from the scans than the bare
    template), so the pose-only variants keep the recipe shipped before, whose later stages
    train encoder and decoder together."""
    noise = HISTORY_NOISE
    # the full model: heights from HEIGHTS_HISTORY frames back, poses from the last 3 as in
    # the paper, and the template's acceleration along its normals (`encoding.EncoderConfig`)
    longer = dict(history=HEIGHTS_HISTORY, pose_history=3, with_skin_acceleration=True)
    if variant == "PoseTCN":
        model = posetcn_config("tutorial", predict_change=True, fill_holes=True)
    elif variant in ("G-embed", "L-embed"):
        kind = "global" if variant == "G-embed" else "local"
        clips = [c for c in splits(PRESETS["tutorial"])["train"] if c.subject == "B"]
        model = embedding_config(kind, clips, predict_change=True, fill_holes=True)
        return TrainConfig(
            name=name, dataset="tutorial", subject="B", model=model, checkpoint_every=500,
            stages=(
                StageConfig(EMBED_ITERATIONS[0], 3e-4, TUTORIAL_STAGE1, losses=("prior",)),
                StageConfig(EMBED_ITERATIONS[1], 1e-4, TUTORIAL_STAGE1, losses=_HEIGHTS),
                StageConfig(EMBED_ITERATIONS[2], 3e-4, TUTORIAL_STAGE1, losses=("latent",)),
            ),
        )  # fmt: skip
    else:
        model = model_config(
            variant.removesuffix(" (paper inputs)"), "tutorial", predict_change=True,
            fill_holes=True, feed_back_prior=True, **(longer if variant == "Ours" else {}),
        )  # fmt: skip
    # each stage's learning rate is one that stays stable (at 1e-3 the tanh of the predicted
    # change saturated and never recovered)
    # the prior heights, one step from noisy histories: the change, and a pull back
    first = StageConfig(1500, 3e-4, TUTORIAL_STAGE1, losses=("prior",), history_noise=noise)
    if model.encoder.with_heights:
        stages = (
            first,
            # the prior heights on the model's own 6-step rollouts, no noise: smooth rollouts
            StageConfig(400, 1e-4, TUTORIAL_STAGE1, rollout=6, losses=("prior",)),
            # the decoder alone learns to read that prior back through the SDF
            StageConfig(600, 1e-4, TUTORIAL_STAGE1, losses=("sdf",), frozen=("encoder",)),
        )
    else:
        stages = (
            first,
            StageConfig(500, 1e-4, TUTORIAL_STAGE1, losses=_HEIGHTS, history_noise=noise),
            StageConfig(
                300, 5e-5, TUTORIAL_STAGE2, rollout=2, losses=_HEIGHTS, history_noise=noise
            ),
        )
    return TrainConfig(
        name=name, dataset="tutorial", subject="B", model=model, stages=stages,
        checkpoint_every=100,
    )  # fmt: skip


def _published(name: str, model, iterations, lrs, losses, checkpoint_every: int) -> TrainConfig:
    """A published system's recipe (SNARF, SoftSMPL): its own objectives in stages of the given
    iterations and learning rates, on the tutorial data of the other rows."""
    stages = tuple(
        StageConfig(n, lr, TUTORIAL_STAGE1, losses=losses)
        for n, lr in zip(iterations, lrs, strict=True)
    )
    return TrainConfig(name=name, dataset="tutorial", subject="B", model=model, stages=stages,
                       checkpoint_every=checkpoint_every)  # fmt: skip


CONFIGS: dict[str, TrainConfig] = {
    "tiny": TrainConfig(
        name="tiny",
        dataset="tiny",
        subject="B",
        model=_TINY_MODEL,
        stages=(
            StageConfig(6, 1e-3, SamplingConfig(300, 300, 100), losses=("igr", *_HEIGHTS)),
            StageConfig(2, 1e-4, SamplingConfig(200, 200, 100), rollout=2, losses=_HEIGHTS),
        ),
        checkpoint_every=4,
    ),
    "tutorial": _tutorial("tutorial", "Ours"),
    "tutorial_pose": _tutorial("tutorial_pose", "Pose"),
    "tutorial_pose_dpose": _tutorial("tutorial_pose_dpose", "Pose+dPose"),
    "tutorial_posetcn": _tutorial("tutorial_posetcn", "PoseTCN"),
    "tutorial_paper_inputs": _tutorial("tutorial_paper_inputs", "Ours (paper inputs)"),
    "tutorial_gembed": _tutorial("tutorial_gembed", "G-embed"),
    # SNARF (`snarf`): Eq. (3) on the raw scans with the tutorial's heights loss, as many
    # iterations as the full model's training time buys it (benchmarks/training_speed.py)
    "tutorial_snarf": _published(
        "tutorial_snarf",
        SnarfConfig(),
        SNARF_ITERATIONS,
        (3e-4, 1e-4),
        ("igr", "sdf"),
        checkpoint_every=100,
    ),  # fmt: skip
    "tutorial_lembed": _tutorial("tutorial_lembed", "L-embed"),
    # SoftSMPL (`softsmpl`): the registrations of the same clips, not their scans, unposed with
    # their own (the true) poses
    "tutorial_softsmpl": _published(
        "tutorial_softsmpl",
        SoftSmplConfig(),
        SOFTSMPL_ITERATIONS,
        (1e-3, 1e-4),
        ("registration",),
        checkpoint_every=1000,
    ),  # fmt: skip
    "paper": TrainConfig(
        name="paper",
        dataset="full",
        subject="B",
        model=model_config("Ours", "paper"),
        stages=(
            StageConfig(90_000, 1e-4, STAGE1, rollout=1),
            StageConfig(7_500, 1e-5, STAGE2, rollout=2),
        ),
        checkpoint_every=1000,
    ),
}


def get_config(name: str, **overrides) -> TrainConfig:
    """A named config, with fields replaced by ``overrides`` (e.g. ``subject="A"``)."""
    if name not in CONFIGS:
        raise ValueError(f"config must be one of {list(CONFIGS)}, got {name!r}.")
    return dataclasses.replace(CONFIGS[name], **overrides)


# The modules whose code computes a model's forward pass (with the config and the weights,
# what a checkpoint's numbers mean): the network, the observer-point search, the rotations
# and the skinning of the template
FORWARD_MODULES = (
    "minimal_autoavatar.uv",
    "minimal_autoavatar.unet",
    "minimal_autoavatar.encoding",
    "minimal_autoavatar.decoder",
    "minimal_autoavatar.observer",
    "minimal_autoavatar.model",
    "geometry3d",
    "data_synth.body",
)
# The networks a config can describe: (its config class, the model class, the modules it adds
# to FORWARD_MODULES), the most derived config class first. A baseline's own module is part of
# its code version only, so adding a baseline leaves the other checkpoints valid.
ARCHITECTURES = (
    (PoseTCNConfig, PoseTCNAvatar, ("minimal_autoavatar.posetcn",)),
    (SnarfConfig, SnarfAvatar, ("minimal_autoavatar.snarf",)),
    # SoftSMPL's input is PoseTCN's of a vertex every joint moves
    (SoftSmplConfig, SoftSmplAvatar, ("minimal_autoavatar.softsmpl", "minimal_autoavatar.posetcn")),
    # the test-time fit of the history's codes (with the heights losses) is part of a rollout
    (
        EmbeddingConfig,
        EmbeddingAvatar,
        ("minimal_autoavatar.embeddings", "minimal_autoavatar.losses"),
    ),
    (ModelConfig, AutoAvatar, ()),
)


def _architecture(config) -> tuple:
    for entry in ARCHITECTURES:
        if isinstance(config, entry[0]):
            return entry
    raise TypeError(
        f"config must be one of {[a[0].__name__ for a in ARCHITECTURES]}, got {type(config)}."
    )


def build_model(config: ModelConfig, template) -> AutoAvatar:
    """The untrained network a model config describes (`ARCHITECTURES`), on the template."""
    return _architecture(config)[1](config, template)


def model_config_from_dict(d: dict) -> ModelConfig:
    """The model config of ``config.to_dict()``: the architecture whose fields it has."""
    for cls, _, _ in ARCHITECTURES:
        if {f.name for f in dataclasses.fields(cls)} == set(d):
            return cls.from_dict(d)
    raise CheckpointError(f"no model architecture has the fields {sorted(d)}.")


def forward_modules(config: ModelConfig) -> tuple[str, ...]:
    """The modules whose code computes the forward pass of the model ``config`` describes."""
    return FORWARD_MODULES + _architecture(config)[2]


def _computation(source: str) -> str:
    """What a module's source computes, as text: its syntax tree without the docstrings and
    the arguments of its ``raise`` statements (comments, layout and line numbers are not in
    a syntax tree)."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef)) and body:
            first = body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                if isinstance(first.value.value, str):
                    node.body = body[1:] or [ast.Pass()]
        if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call):
            node.exc.args, node.exc.keywords = [], []
    return ast.dump(tree)


def code_version(
    sources: dict[str, str] | None = None, modules: tuple[str, ...] = FORWARD_MODULES
) -> str:
    """A hash of what the modules of a model's forward pass compute (`_computation`): a
    checkpoint records it, and loading warns when it has changed since. A docstring, a
    comment or an error message changes nothing; a change to a computation changes it.

    sources: {module: source text}, default the installed ``modules`` (FORWARD_MODULES, or
    `forward_modules` of a model's config; a test passes edited ones)."""
    if sources is None:
        sources = {m: inspect.getsource(importlib.import_module(m)) for m in modules}
    h = hashlib.sha256()
    for name in sorted(sources):
        h.update(f"{name}\n{_computation(sources[name])}\n".encode())
    return h.hexdigest()[:12]


# ---------------------------------------------------------------------------- data


def target_frames(clips, history: int, rollout: int) -> list[tuple[str, int]]:
    """(motion, u) for every frame u that can be the first target of a training iteration.

    clips: `data_synth.dataset.Clip` (motion, start, stop: frames [start, stop)). Predicting
    u needs the heights of u-history .. u-1 (and the poses up to u); a rollout of r steps
    also predicts u+1 .. u+r-1. All of them must lie in the clip: start + history <= u and
    u + rollout <= stop.
    """
    return [(c.motion, u) for c in clips for u in range(c.start + history, c.stop - rollout + 1)]


class Frames:
    """The training frames of one subject, as (sequence, target frame) pairs.

    A step predicting frame u needs heights u-T .. u-1 and poses u-T .. u inside the same
    clip; a rollout of r steps also needs frames u+1 .. u+r-1. `pairs(r)` lists the target
    frames u for which all of that lies in a clip of the split; `sequence(motion)` and
    `heights(motion)` give the capture and its signed heights (`targets.scan_heights`),
    `registration_offsets(motion, targets)` its registrations as a SoftSMPL model learns them
    (`softsmpl.registration_offsets`).
    """

    def __init__(self, dataset: Dataset, subject: str, history: int, split: str = "train"):
        if subject not in dataset.config.subjects:
            raise ValueError(
                f"subject must be one of {list(dataset.config.subjects)}, got {subject!r}."
            )
        self.dataset, self.subject, self.history = dataset, subject, history
        self.clips = [c for c in dataset.splits[split] if c.subject == subject]
        self.sequences = {c.motion: dataset.sequence(subject, c.motion) for c in self.clips}
        self.scan_heights = {c.motion: scan_heights(dataset, subject, c.motion) for c in self.clips}
        self._registrations: dict[tuple[str, str], torch.Tensor] = {}

    def pairs(self, rollout: int, history: int | None = None) -> list[tuple[str, int]]:
        """The target frames of a rollout of ``rollout`` steps after ``history`` frames
        (default: the model's)."""
        history = self.history if history is None else history
        out = target_frames(self.clips, history, rollout)
        if not out:
            raise ValueError(f"no clip is long enough for a history of {history} + {rollout}.")
        return out

    def sequence(self, motion: str) -> Sequence:
        return self.sequences[motion]

    def heights(self, motion: str) -> torch.Tensor:
        return self.scan_heights[motion]

    def registration_offsets(self, motion: str, targets: str = "registration") -> torch.Tensor:
        """(N, V, 3) metres, every frame of the sequence (computed once): its registrations
        (the true surface in template topology) unposed into rest offsets of the template
        with the registration's own pose (``targets`` "registration": the true pose, which a
        fit to a registration recovers) or the pose fitted to the scan ("fitted")."""
        key = (motion, targets)
        if key not in self._registrations:
            if targets == "registration":
                truth = self.dataset.oracle(self.subject, motion)
                quats, trans = truth.true_quats, truth.true_trans
            else:
                seq = self.sequence(motion)
                quats, trans = seq.fit_quats, seq.fit_trans
            self._registrations[key] = registration_offsets(
                self.dataset.template(self.subject),
                self.dataset.true_surface(self.subject, motion), quats, trans,
            )  # fmt: skip
        return self._registrations[key]


def training_step(
    model: AutoAvatar,
    seq: Sequence,
    scan_h: torch.Tensor,
    u: int,
    stage: StageConfig,
    generator: torch.Generator,
    registration_offsets: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The losses of one iteration: ``stage.rollout`` steps from target frame u of ``seq``.
    scan_h: (N, V) the sequence's heights on the raw scans (the history of the first step,
    and the targets). registration_offsets: (N, V, 3) the sequence's registrations as rest
    offsets, the targets of the "registration" loss (`Frames.registration_offsets`).

    Step s predicts frame u + s from heights that are ground truth for s = 0 and, for later
    steps, end with the model's own detached predictions; the loss terms are averaged over
    the steps. Returns the dict of `LOSS_NAMES` (a term the stage does not use is 0), with
    ``total`` the sum to backpropagate.
    """
    device = model.knn_idx.device
    if isinstance(model, EmbeddingAvatar):  # one frame: its own code, or the dynamics
        terms = {k: torch.zeros((), device=device) for k in LOSS_NAMES}
        terms.update(latent_step_losses(model, seq, scan_h, u, stage))
        terms["total"] = terms["L_hp"] + terms["L_hs"] + terms["L_z"]
        return terms
    T = model.history
    c = model.config
    if "registration" in stage.losses:  # SoftSMPL: the frame's mesh on its registration
        if registration_offsets is None:
            raise ValueError("the 'registration' loss needs the sequence's registrations.")
        pred = model.predict(None, seq.fit_quats[u - T : u + 1], seq.fit_trans[u - T : u + 1])
        terms = {k: torch.zeros((), device=device) for k in LOSS_NAMES}
        terms["L_reg"] = terms["total"] = registration_loss(pred, registration_offsets[u])
        return terms
    H = scan_h[u - T : u].to(device) if model.uses_heights else None
    if H is not None and stage.history_noise > 0:
        H = history_noise(H, model.faces, stage.history_noise, c.h_min, generator)
    per_step = []
    zero = torch.zeros((), device=device)
    for s in range(stage.rollout):
        a = u + s
        pred = model.predict(H, seq.fit_quats[a - T : a + 1], seq.fit_trans[a - T : a + 1])
        terms = {k: zero for k in LOSS_NAMES}
        if "igr" in stage.losses:
            samples = sample_points(
                seq.scan_points[a].to(device),
                seq.scan_normals[a].to(device),
                pred.verts.detach(),
                stage.sampling,
                generator,
            )
            terms.update(igr_losses(pred, samples))
        target = scan_h[a].to(device)
        if "prior" in stage.losses:
            terms["L_hp"] = prior_heights_loss(pred, target, c.h_min, c.h_max)
        if "sdf" in stage.losses:
            terms["L_hs"] = heights_loss(pred, target, c.h_min, c.h_max)
        terms["total"] = terms["total"] + (terms["L_hp"] + terms["L_hs"])
        per_step.append(terms)
        if s + 1 < stage.rollout and H is not None:
            H = torch.cat((H[1:], model.next_heights(pred)[None]), dim=0)
    return {k: sum(d[k] for d in per_step) / len(per_step) for k in per_step[0]}


MONITOR_FRAMES = 6  # frames per split whose heights error `monitor_heights` reports
MONITOR_FIELDS = ("stage", "iteration", "split", "heights_mm")


def monitor_heights(model: AutoAvatar, dataset: Dataset, subject: str) -> dict[str, float]:
    """The heights error as training goes: {split: mm} for "train" and "interpolation".

    On MONITOR_FRAMES frames spread over each split, one step from the scan's heights of the
    frames before: mean |h - h_scan| over the vertices outside FROZEN_PARTS whose scan
    height was found, h what the autoregression feeds back (`AutoAvatar.next_heights`: read
    back from the predicted SDF by the observer-point search, or the prior heights with
    ``ModelConfig.feed_back_prior``). The IGR losses can fall while this rises (the surface
    the observer search reads back is not the one the losses reward): the log shows it.
    G-embed and L-embed: "train" alone, each frame decoded from its own learned code (a
    held-out frame has none until `embeddings.fit_latents` fits one).
    """
    from minimal_autoavatar.model import FROZEN_PARTS

    was_training = model.training
    model.eval()
    body = ~model.template.part_mask(*FROZEN_PARTS).to(model.knn_idx.device)
    T, out = model.history, {}
    coded = isinstance(model, EmbeddingAvatar)
    for split in ("train",) if coded else ("train", "interpolation"):
        pairs = target_frames(
            [c for c in dataset.splits[split] if c.subject == subject], T, rollout=1
        )
        picks = [pairs[i * len(pairs) // MONITOR_FRAMES] for i in range(MONITOR_FRAMES)]
        errs = []
        for motion, u in picks:
            seq, scan_h = dataset.sequence(subject, motion), scan_heights(dataset, subject, motion)
            H = scan_h[u - T : u] if model.uses_heights else None
            with torch.no_grad():
                if coded:
                    code = model.latents[frame_index(model.config, motion, u)]
                    pred = model.decode(code, seq.fit_quats[u], seq.fit_trans[u])
                    h = model.heights_from_prediction(pred).cpu()
                else:
                    q, t = seq.fit_quats[u - T : u + 1], seq.fit_trans[u - T : u + 1]
                    h = model.next_heights(model.predict(H, q, t)).cpu()
            target = scan_h[u]
            ok = body.cpu() & ~missing_heights(target, model.config.h_min)
            errs.append(float((h - target).abs()[ok].mean()))
        out[split] = 1e3 * sum(errs) / len(errs)
    model.train(was_training)
    return out


# ---------------------------------------------------------------------- checkpoints


def save_checkpoint(path: Path, state: dict) -> None:
    """torch.save to a temporary file beside ``path``, then an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path, map_location="cpu") -> dict:
    """A checkpoint's dict, loaded with ``weights_only=True`` (tensors and plain data only:
    loading never runs code from the file). Raises CheckpointError with what to do."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(
            f"no checkpoint at {path}: train one with `python -m minimal_autoavatar train "
            "--config tutorial`, or pass the path of an existing one."
        )
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # truncated file, not a torch file, unsafe content
        raise CheckpointError(f"{path} is not a readable checkpoint ({err}).") from err
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path} is not a minimal_autoavatar checkpoint of format {CHECKPOINT_FORMAT}."
        )
    return state


def _check_dataset(state: dict, dataset: Dataset, path) -> None:
    info = state["dataset"]
    if info["preset"] != dataset.preset or info["manifest_hash"] != dataset.manifest_hash:
        raise CheckpointError(
            f"{path} was trained on the '{info['preset']}' dataset with manifest "
            f"{info['manifest_hash']}, but this dataset is '{dataset.preset}' with manifest "
            f"{dataset.manifest_hash}: the data (or data_synth) has changed since. Retrain "
            f"(python -m minimal_autoavatar train --config {state['config']['name']}) or "
            "rebuild the dataset the model was trained on."
        )


def load_model(
    path, dataset: Dataset | None = None, device: str = "cpu"
) -> tuple[AutoAvatar, dict]:
    """An `AutoAvatar` with the weights of a checkpoint, in eval mode, and the checkpoint's
    dict (config, dataset, metadata; without the weights).

    dataset: when given, the checkpoint must have been trained on exactly this data
    (same preset and manifest hash), or CheckpointError says so. A checkpoint written by
    other network code (`code_version`) loads with a warning; its weights may not fit.
    """
    return model_from_state(load_checkpoint(path, map_location=device), dataset, device, path)


def model_from_state(
    state: dict, dataset: Dataset | None = None, device: str = "cpu", source="the checkpoint"
) -> tuple[AutoAvatar, dict]:
    """`load_model` of a checkpoint's dict already in memory (``source`` names it in the
    errors)."""
    config = TrainConfig.from_dict(state["config"])
    if dataset is not None:
        _check_dataset(state, dataset, source)
    now = code_version(modules=forward_modules(config.model))
    if state["code_version"] != now:
        warnings.warn(
            f"{source} was written by code version {state['code_version']}, this is "
            f"{now}: the network code has changed since it was trained.",
            stacklevel=3,
        )
    from data_synth.body import build_template

    template = build_template(config.subject, state["template"]["size"])
    model = build_model(config.model, template).to(device)
    if isinstance(model, EmbeddingAvatar) and "latents" in state["model"]:
        model.init_latents()  # a training checkpoint: the codes of the training frames
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as err:
        raise CheckpointError(
            f"the weights in {source} do not fit the network its config describes ({err})."
        ) from err
    model.eval()
    meta = {k: v for k, v in state.items() if k not in ("model", "optimizer", "generator")}
    return model, meta


# ------------------------------------------------------------------------ training


def _seed_everything(seed: int) -> torch.Generator:
    random.seed(seed)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def read_log(path: Path) -> list[dict]:
    """The rows of a run's log.csv as dicts of strings (empty when there is none)."""
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


LOG_FIELDS = ("stage", "iteration", *LOSS_NAMES, "lr", "seconds")


def _same_config(recorded: dict, config: TrainConfig) -> bool:
    """Whether a checkpoint's config is ``config``; a field added since, at its default,
    changes nothing (a checkpoint written before it existed resumes)."""
    try:
        return TrainConfig.from_dict(recorded) == config
    except (TypeError, KeyError, ValueError):  # a field removed or renamed since
        return False


def _extended_by(state: dict, config: TrainConfig) -> bool:
    """Whether a checkpoint finished every stage of its config and ``config`` is that config
    with more stages after them (the run goes on with the new stages)."""
    n = len(state["config"].get("stages", ()))
    head = dataclasses.replace(config, stages=config.stages[:n])
    return n < len(config.stages) and state["stage"] >= n and _same_config(state["config"], head)


class _RunLog:
    """A run's log.csv (one row per iteration) and heights.csv (`monitor_heights` every
    ``checkpoint_every`` iterations), started afresh or, on resuming, with the rows up to
    the checkpoint's (stage, iteration) kept (those after it are lost with the iterations
    that wrote them)."""

    def __init__(self, out: Path, keep_until: tuple[int, int] | None):
        self.heights_path = out / "heights.csv"
        log_path = out / "log.csv"
        kept = {}
        for path in (log_path, self.heights_path):
            rows = read_log(path) if keep_until is not None else []
            kept[path] = [r for r in rows if (int(r["stage"]), int(r["iteration"])) <= keep_until]
        for path, fields in ((log_path, LOG_FIELDS), (self.heights_path, MONITOR_FIELDS)):
            with path.open("w", newline="") as f:
                writer = csv.DictWriter(f, fields)
                writer.writeheader()
                writer.writerows(kept[path])
        self._file = log_path.open("a", newline="")
        self._log = csv.DictWriter(self._file, LOG_FIELDS)

    def __enter__(self) -> _RunLog:
        return self

    def __exit__(self, *exc) -> None:
        self._file.close()

    def iteration(self, stage: int, iteration: int, values: dict, lr: float, dt: float) -> None:
        row = {"stage": stage, "iteration": iteration, **values, "lr": lr, "seconds": f"{dt:.4f}"}
        self._log.writerow(row)
        self._file.flush()

    def heights(self, stage: int, iteration: int, errors: dict[str, float]) -> None:
        with self.heights_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, MONITOR_FIELDS)
            for split, mm in errors.items():
                writer.writerow(
                    {"stage": stage, "iteration": iteration, "split": split,
                     "heights_mm": f"{mm:.4f}"}
                )  # fmt: skip


def _resumable(ckpt_path: Path, config: TrainConfig, dataset: Dataset, device) -> dict | None:
    """The checkpoint a run of ``config`` goes on from (None: there is none), after checking
    that it belongs to ``config`` (or to ``config`` without its last stages) and its data."""
    if not ckpt_path.exists():
        return None
    state = load_checkpoint(ckpt_path, map_location=device)
    if _extended_by(state, config):
        print(
            f"{ckpt_path} finished the first {state['stage']} stages of '{config.name}', "
            f"which now has {len(config.stages)}: training the new ones."
        )
    elif not _same_config(state["config"], config):
        raise CheckpointError(
            f"{ckpt_path} belongs to another configuration than '{config.name}' as it is "
            "now; pass restart=True (--restart) to start over, or another out folder."
        )
    _check_dataset(state, dataset, ckpt_path)
    return state


def _checkpoint_state(config, dataset, model, optimizer, generator, stage, iteration, seconds):
    """What a checkpoint holds (`load_checkpoint`, `load_model`): stage is the index of the
    stage to run next, iteration the iterations of it done, seconds the training time."""
    return {
        "format": CHECKPOINT_FORMAT,
        "config": config.to_dict(),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "generator": generator.get_state(),
        "stage": stage,
        "iteration": iteration,
        "seconds": seconds,
        "dataset": {"preset": dataset.preset, "manifest_hash": dataset.manifest_hash},
        "template": {
            "subject": config.subject,
            "size": dataset.config.template_size,
            "num_verts": model.template.num_verts,
        },
        "code_version": code_version(modules=forward_modules(config.model)),
        "metadata": {},
    }


def make_optimizer(
    model: AutoAvatar, config: TrainConfig, fuse_codes: bool = True
) -> torch.optim.Adam:
    """The run's Adam over the model's weights, at the first stage's learning rate; for
    G-embed and L-embed also over the training frames' codes (made here, on the model's
    device: `init_latents`), at ``latent_lr_scale`` times the stage's rate.

    One frame's code has a gradient at a step, yet Adam updates all of them (L-embed: 840
    frames of 16 x 64 x 64, 55 M numbers): fused Adam (``fuse_codes``, where PyTorch has it:
    >= 2.4 on a CPU or CUDA) makes one pass over them, the same arithmetic to rounding, which
    makes L-embed's auto-decoding steps 1.7 to 2.6 times as fast on a CPU
    (benchmarks/training_speed.py)."""
    groups = [{"params": list(model.parameters())}]
    if isinstance(model, EmbeddingAvatar):
        model.init_latents(config.seed)
        where = model.latents.device.type
        fused = fuse_codes and where in ("cpu", "cuda") and torch.__version__ >= "2.4"
        groups.append(
            {"params": [model.latents], "lr_scale": config.model.latent_lr_scale}
            | ({"fused": True} if fused else {})
        )
    return torch.optim.Adam(groups, lr=config.stages[0].lr)


def stage_pairs(frames: Frames, model: AutoAvatar, stage: StageConfig) -> list[tuple[str, int]]:
    """The (motion, u) a stage's iterations draw from (`Frames.pairs`): auto-decoding
    (G-embed, L-embed) trains every frame of the clips on its own code, with no history."""
    coding = isinstance(model, EmbeddingAvatar) and "latent" not in stage.losses
    return frames.pairs(stage.rollout, 0 if coding else None)


def begin_stage(model: AutoAvatar, optimizer, stage: StageConfig) -> None:
    """The stage's learning rate, and its frozen parts out of the gradient (a part without
    a gradient is left as it is by Adam)."""
    for group in optimizer.param_groups:
        group["lr"] = stage.lr * group.get("lr_scale", 1.0)
    for part in PARTS:
        module = getattr(model, part, None)
        if module is not None:
            module.requires_grad_(part not in stage.frozen)
        elif part in stage.frozen:
            raise ValueError(
                f"the stage freezes the {part}, which a {type(model).__name__} has not: "
                "leave StageConfig.frozen empty for it."
            )


def _finite_values(terms: dict, stage: int, iteration: int) -> dict[str, float]:
    values = {k: float(terms[k].detach()) for k in LOSS_NAMES}
    if not math.isfinite(values["total"]):
        raise FloatingPointError(
            f"the loss became {values['total']} at stage {stage}, iteration {iteration}: "
            "lower the learning rate of this stage."
        )
    return values


def train(
    config: TrainConfig | str,
    out: str | Path | None = None,
    device: str = "cpu",
    dataset_root=None,
    restart: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> Path:
    """Train (or resume) a run; returns the path of its final checkpoint.

    config: a TrainConfig or the name of one in CONFIGS. out: the run folder (default
    runs/<config name>). device: "cpu", "cuda" or "mps". dataset_root: where the datasets
    live (default: `data_synth.dataset.default_root`). restart: ignore an existing
    checkpoint in ``out`` and start over. stop_after: stop (with a checkpoint) after this
    many iterations of this call, e.g. to demonstrate resuming.
    """
    if isinstance(config, str):
        config = get_config(config)
    out = Path(out or Path("runs") / config.name)
    ckpt_path = out / "checkpoint.pt"
    dataset = Dataset(config.dataset, root=dataset_root)
    generator = _seed_everything(config.seed)
    model = build_model(config.model, dataset.template(config.subject)).to(torch.device(device))
    frames = Frames(dataset, config.subject, model.history)
    optimizer = make_optimizer(model, config)
    state = None if restart else _resumable(ckpt_path, config, dataset, torch.device(device))
    stage_index, done, elapsed = 0, 0, 0.0
    if state is not None:
        if state["stage"] >= len(config.stages):
            print(
                f"{ckpt_path} has finished all {len(config.stages)} stages of '{config.name}'; "
                "nothing to do (--restart, or restart=True, trains it again from scratch)."
            )
            return ckpt_path
        model.load_state_dict(state["model"])
        if state.get("optimizer"):
            optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        stage_index, done, elapsed = state["stage"], state["iteration"], state["seconds"]
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(config.to_dict(), indent=1) + "\n")

    def checkpoint(stage_i: int, iteration: int) -> None:
        save_checkpoint(
            ckpt_path,
            _checkpoint_state(
                config, dataset, model, optimizer, generator, stage_i, iteration, elapsed
            ),
        )

    model.train()
    budget = math.inf if stop_after is None else stop_after
    keep = None if state is None else (stage_index + 1, done)
    with _RunLog(out, keep) as log:
        while stage_index < len(config.stages):
            stage = config.stages[stage_index]
            pairs = stage_pairs(frames, model, stage)
            begin_stage(model, optimizer, stage)
            bar = tqdm(
                total=stage.iterations,
                initial=done,
                desc=f"stage {stage_index + 1} ("
                + (f"rollout {stage.rollout}" if stage.rollout > 1 else "teacher forcing")
                + f", {'+'.join(stage.losses)})",
                disable=not progress,
            )
            while done < stage.iterations:
                if budget <= 0:
                    bar.close()
                    checkpoint(stage_index, done)
                    return ckpt_path
                t0 = time.perf_counter()
                motion, u = pairs[int(torch.randint(len(pairs), (1,), generator=generator))]
                terms = training_step(
                    model, frames.sequence(motion), frames.heights(motion), u, stage, generator,
                    frames.registration_offsets(motion, config.model.targets)
                    if "registration" in stage.losses else None,
                )  # fmt: skip
                optimizer.zero_grad(set_to_none=True)
                terms["total"].backward()
                optimizer.step()
                done, budget = done + 1, budget - 1
                dt = time.perf_counter() - t0
                elapsed += dt
                values = _finite_values(terms, stage_index + 1, done)
                log.iteration(stage_index + 1, done, values, stage.lr, dt)
                shown = [k for k in LOSS_NAMES[:-1] if values[k]]  # the terms this stage uses
                bar.set_postfix({k: f"{values[k]:.4f}" for k in shown})
                bar.update(1)
                if done % config.checkpoint_every == 0:
                    log.heights(
                        stage_index + 1, done, monitor_heights(model, dataset, config.subject)
                    )
                    checkpoint(stage_index, done)
            bar.close()
            stage_index, done = stage_index + 1, 0
            checkpoint(stage_index, done)
    return ckpt_path
