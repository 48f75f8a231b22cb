"""Two-stage training (paper Sec. 3.4): teacher forcing, then rollout.

Stage 1 (teacher forcing): a step takes the ground-truth heights H_{t-T+1..t} (measured on
the raw scans, ``Sequence.gt_heights``) and the fitted poses p_{t-T+1..t+1}, predicts the
SDF of frame t+1 and is trained on that frame's raw scan with the IGR losses of Eq. (3).

Stage 2 (rollout of 2): the first step as in stage 1; the second step is fed the heights of
the model's *own* first prediction (computed by the observer-point search, detached: no
backpropagation through time, as in the authors' code) and trained on the scan of frame
t+2. The loss is the mean over the two steps. This teaches the model to recover from its
own small errors, which teacher forcing never shows it.

Adam, batch size 1 (one frame of one sequence of the training split per iteration), the
learning rates of the paper for the ``paper`` config. Configurations (`CONFIGS`):

* ``tiny``: the tiny dataset and a miniature network; a few seconds; for tests.
* ``tutorial``: the tutorial dataset, the tutorial-size network; minutes on a laptop CPU.
  Far fewer iterations than the paper (800 + 80, not 90 000 + 7 500), so two departures
  make them count: learning rates 3 x the paper's (3e-4, then 3e-5; at 1e-3 the surface
  loss fell, then the training became unstable and lost it), and a decoder that learns the
  residual from the posed template (``template_prior``) instead of starting from f = 0.
  The shipped model (``minimal_autoavatar/models/tutorial.pt``) is this config.
* ``paper``: the paper's sizes, point counts, iterations and learning rates, on the
  ``full`` dataset; for a GPU.

A run lives in a folder (default ``runs/<config>``): ``checkpoint.pt`` (written every
``checkpoint_every`` iterations and at the end of each stage, atomically: a temporary file
renamed into place, so an interrupted run never leaves a corrupt checkpoint), ``log.csv``
(one row per iteration) and ``config.json``. Running the same config again resumes from the
checkpoint; a checkpoint of another config or dataset is refused with a message.

Command line: ``python -m minimal_autoavatar train --config tutorial [--device cpu]``.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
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

from data_synth.dataset import Dataset, Sequence
from minimal_autoavatar.decoder import DecoderConfig
from minimal_autoavatar.encoding import EncoderConfig
from minimal_autoavatar.losses import (
    STAGE1,
    STAGE2,
    TUTORIAL_STAGE1,
    TUTORIAL_STAGE2,
    SamplingConfig,
    igr_losses,
    sample_points,
)
from minimal_autoavatar.model import AutoAvatar, ModelConfig, model_config

__all__ = [
    "StageConfig",
    "TrainConfig",
    "CONFIGS",
    "get_config",
    "code_version",
    "Frames",
    "target_frames",
    "training_step",
    "train",
    "save_checkpoint",
    "load_checkpoint",
    "load_model",
    "CheckpointError",
    "read_log",
]

CHECKPOINT_FORMAT = 1
LOSS_NAMES = ("L_s", "L_n", "L_igr", "L_o", "total")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used here (other config, dataset or format)."""


@dataclass(frozen=True)
class StageConfig:
    """One training stage. iterations: optimiser steps; lr: Adam's learning rate;
    sampling: the points per frame (`losses.SamplingConfig`); rollout: the steps per
    iteration (1 = teacher forcing, 2 = the paper's stage 2)."""

    iterations: int
    lr: float
    sampling: SamplingConfig
    rollout: int = 1

    def __post_init__(self):
        if self.iterations < 0 or self.rollout < 1 or not self.lr > 0:
            raise ValueError(
                f"StageConfig needs iterations >= 0, rollout >= 1 and lr > 0, got {self}."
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
            StageConfig(**{**s, "sampling": SamplingConfig(**s["sampling"])})
            for s in d.pop("stages")
        )
        return cls(model=ModelConfig.from_dict(d.pop("model")), stages=stages, **d)


_TINY_MODEL = ModelConfig(
    encoder=EncoderConfig(uv_resolution=32, unet_depth=2, unet_width=8, feature_channels=16),
    decoder=DecoderConfig(feature_channels=16, k=6, hidden=32, pos_freqs=2, template_prior=True),
)

CONFIGS: dict[str, TrainConfig] = {
    "tiny": TrainConfig(
        name="tiny",
        dataset="tiny",
        subject="B",
        model=_TINY_MODEL,
        stages=(
            StageConfig(6, 1e-3, SamplingConfig(300, 300, 100), rollout=1),
            StageConfig(2, 1e-4, SamplingConfig(200, 200, 100), rollout=2),
        ),
        checkpoint_every=4,
    ),
    "tutorial": TrainConfig(
        name="tutorial",
        dataset="tutorial",
        subject="B",
        model=model_config("Ours", "tutorial", template_prior=True),
        stages=(
            StageConfig(800, 3e-4, TUTORIAL_STAGE1, rollout=1),
            StageConfig(80, 3e-5, TUTORIAL_STAGE2, rollout=2),
        ),
    ),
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


_MODEL_FILES = ("geometry", "uv", "unet", "encoding", "decoder", "observer", "model")


def code_version() -> str:
    """The package version and a hash of the source files that define the network: a
    checkpoint records it, and loading warns when the code has changed since."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("minimal-autoavatar")
    except PackageNotFoundError:
        v = "unknown"
    h = hashlib.sha256()
    here = Path(__file__).parent
    for name in _MODEL_FILES:
        h.update((here / f"{name}.py").read_bytes())
    return f"{v}+{h.hexdigest()[:12]}"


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
    frames u for which all of that lies in a clip of the split.
    """

    def __init__(self, dataset: Dataset, subject: str, history: int, split: str = "train"):
        if subject not in dataset.config.subjects:
            raise ValueError(
                f"subject must be one of {list(dataset.config.subjects)}, got {subject!r}."
            )
        self.dataset, self.subject, self.history = dataset, subject, history
        self.clips = [c for c in dataset.splits[split] if c.subject == subject]
        self.sequences = {c.motion: dataset.sequence(subject, c.motion) for c in self.clips}

    def pairs(self, rollout: int) -> list[tuple[str, int]]:
        out = target_frames(self.clips, self.history, rollout)
        if not out:
            raise ValueError(f"no clip is long enough for a history of {self.history} + {rollout}.")
        return out

    def sequence(self, motion: str) -> Sequence:
        return self.sequences[motion]


def training_step(
    model: AutoAvatar,
    seq: Sequence,
    u: int,
    stage: StageConfig,
    generator: torch.Generator,
) -> dict[str, torch.Tensor]:
    """The losses of one iteration: ``stage.rollout`` steps from target frame u of ``seq``.

    Step s predicts frame u + s from heights that are ground truth for s = 0 and, for later
    steps, end with the model's own detached predictions; the loss terms are averaged over
    the steps. Returns the dict of `losses.igr_losses` (``total`` to backpropagate).
    """
    T = model.history
    device = model.knn_idx.device
    H = seq.gt_heights[u - T : u].to(device) if model.uses_heights else None
    per_step = []
    for s in range(stage.rollout):
        a = u + s
        pred = model.predict(H, seq.fit_quats[a - T : a + 1], seq.fit_trans[a - T : a + 1])
        samples = sample_points(
            seq.scan_points[a].to(device),
            seq.scan_normals[a].to(device),
            pred.verts.detach(),
            stage.sampling,
            generator,
        )
        per_step.append(igr_losses(pred, samples))
        if s + 1 < stage.rollout and H is not None:
            H = torch.cat((H[1:], model.heights_from_prediction(pred)[None]), dim=0)
    return {k: sum(d[k] for d in per_step) / len(per_step) for k in per_step[0]}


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
    state = load_checkpoint(path, map_location=device)
    config = TrainConfig.from_dict(state["config"])
    if dataset is not None:
        _check_dataset(state, dataset, path)
    if state["code_version"] != code_version():
        warnings.warn(
            f"{path} was written by code version {state['code_version']}, this is "
            f"{code_version()}: the network code has changed since it was trained.",
            stacklevel=2,
        )
    from data_synth.body import build_template

    template = build_template(config.subject, state["template"]["size"])
    model = AutoAvatar(config.model, template).to(device)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as err:
        raise CheckpointError(
            f"the weights in {path} do not fit the network its config describes ({err})."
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
    ckpt_path, log_path = out / "checkpoint.pt", out / "log.csv"
    dataset = Dataset(config.dataset, root=dataset_root)
    torch_device = torch.device(device)

    generator = _seed_everything(config.seed)
    model = AutoAvatar(config.model, dataset.template(config.subject)).to(torch_device)
    frames = Frames(dataset, config.subject, model.history)
    stage_index, done, elapsed = 0, 0, 0.0
    optimizer = torch.optim.Adam(model.parameters(), lr=config.stages[0].lr)
    if ckpt_path.exists() and not restart:
        state = load_checkpoint(ckpt_path, map_location=torch_device)
        if state["config"] != config.to_dict():
            raise CheckpointError(
                f"{ckpt_path} belongs to another configuration than '{config.name}' as it is "
                "now; pass restart=True (--restart) to start over, or another out folder."
            )
        _check_dataset(state, dataset, ckpt_path)
        model.load_state_dict(state["model"])
        stage_index, done, elapsed = state["stage"], state["iteration"], state["seconds"]
        optimizer = torch.optim.Adam(model.parameters(), lr=config.stages[stage_index].lr)
        if state.get("optimizer"):
            optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        rows = [
            r
            for r in read_log(log_path)
            if (int(r["stage"]), int(r["iteration"])) <= (stage_index + 1, done)
        ]
    else:
        rows = []
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(config.to_dict(), indent=1) + "\n")
    with log_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, LOG_FIELDS)
        writer.writeheader()
        writer.writerows(rows)

    def checkpoint(stage_i: int, iteration: int) -> None:
        save_checkpoint(
            ckpt_path,
            {
                "format": CHECKPOINT_FORMAT,
                "config": config.to_dict(),
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "generator": generator.get_state(),
                "stage": stage_i,
                "iteration": iteration,
                "seconds": elapsed,
                "dataset": {"preset": dataset.preset, "manifest_hash": dataset.manifest_hash},
                "template": {
                    "subject": config.subject,
                    "size": dataset.config.template_size,
                    "num_verts": model.template.num_verts,
                },
                "code_version": code_version(),
                "metadata": {},
            },
        )

    model.train()
    budget = math.inf if stop_after is None else stop_after
    with log_path.open("a", newline="") as f:
        writer = csv.DictWriter(f, LOG_FIELDS)
        while stage_index < len(config.stages):
            stage = config.stages[stage_index]
            pairs = frames.pairs(stage.rollout)
            for group in optimizer.param_groups:
                group["lr"] = stage.lr
            bar = tqdm(
                total=stage.iterations,
                initial=done,
                desc=f"stage {stage_index + 1} ("
                + (f"rollout {stage.rollout})" if stage.rollout > 1 else "teacher forcing)"),
                disable=not progress,
            )
            while done < stage.iterations:
                if budget <= 0:
                    bar.close()
                    checkpoint(stage_index, done)
                    return ckpt_path
                t0 = time.perf_counter()
                pick = int(torch.randint(len(pairs), (1,), generator=generator))
                motion, u = pairs[pick]
                terms = training_step(model, frames.sequence(motion), u, stage, generator)
                optimizer.zero_grad(set_to_none=True)
                terms["total"].backward()
                optimizer.step()
                done += 1
                budget -= 1
                dt = time.perf_counter() - t0
                elapsed += dt
                values = {k: float(terms[k].detach()) for k in LOSS_NAMES}
                if not math.isfinite(values["total"]):
                    raise FloatingPointError(
                        f"the loss became {values['total']} at stage {stage_index + 1}, "
                        f"iteration {done}: lower the learning rate of this stage."
                    )
                writer.writerow(
                    {
                        "stage": stage_index + 1,
                        "iteration": done,
                        **values,
                        "lr": stage.lr,
                        "seconds": f"{dt:.4f}",
                    }
                )
                f.flush()
                bar.set_postfix({k: f"{values[k]:.4f}" for k in ("L_s", "L_n", "L_igr", "L_o")})
                bar.update(1)
                if done % config.checkpoint_every == 0:
                    checkpoint(stage_index, done)
            bar.close()
            stage_index, done = stage_index + 1, 0
            checkpoint(stage_index, done)
    return ckpt_path
