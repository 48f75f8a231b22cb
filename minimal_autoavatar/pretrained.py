"""The shipped tutorial model: how it is made, loaded and checked.

``minimal_autoavatar/models/tutorial.pt`` is the ``tutorial`` training config
(`train.CONFIGS`) trained on this repository's tutorial dataset, made by two commands
(``make model`` runs both):

    python -m minimal_autoavatar train --config tutorial
    python -m minimal_autoavatar export-model runs/tutorial/checkpoint.pt

``export-model`` drops the optimiser state (the file holds the weights, the config, the
dataset's manifest hash and the code version), evaluates the model with the paper's
protocol (`metrics.evaluate_rollouts`) and stores the results in the checkpoint's
``metadata`` and, readable, in ``tutorial.json`` beside it, with the run's loss log
(``tutorial_log.csv``). It also records a *check*: a
short evaluation (one-step errors of the first rollouts, at a coarse mesh resolution) that
`check_shipped` re-runs in seconds; the test suite does so against the current code and data.

Notebooks 05-07 and ``python -m minimal_autoavatar demo`` load it with `load_tutorial_model`
instead of training for minutes.
"""

from __future__ import annotations

import json
import platform
import shutil
import time
from pathlib import Path

import torch

from minimal_autoavatar.metrics import evaluate_rollouts
from minimal_autoavatar.train import (
    CHECKPOINT_FORMAT,
    TrainConfig,
    load_checkpoint,
    load_model,
    read_log,
    save_checkpoint,
)

__all__ = [
    "SHIPPED",
    "CHECK",
    "export_model",
    "training_log",
    "load_tutorial_model",
    "check_shipped",
]

SHIPPED = Path(__file__).parent / "models" / "tutorial.pt"
# The quick evaluation stored at export and re-run by the tests.
CHECK = dict(split="interpolation", steps=(1,), resolution=64, max_rollouts=2)
REPORT = dict(steps=(1, 8), resolution=128)


def _errors_dict(e) -> dict:
    return {
        "prediction_mm": {str(k): v for k, v in e.prediction_mm.items()},
        "noise_floor_mm": {str(k): v for k, v in e.noise_floor_mm.items()},
        "n_rollouts": e.n_rollouts,
    }


def _throughput(log_csv: Path) -> dict:
    """Median iterations per second of each stage, from a run's log.csv."""
    rows = read_log(log_csv)
    out = {}
    for stage in sorted({int(r["stage"]) for r in rows}):
        secs = sorted(float(r["seconds"]) for r in rows if int(r["stage"]) == stage)
        out[f"stage{stage}"] = {
            "iterations": len(secs),
            "seconds": sum(secs),
            "iterations_per_second": 1.0 / secs[len(secs) // 2],
        }
    return out


def export_model(checkpoint, out=SHIPPED, dataset_root=None, progress: bool = True) -> Path:
    """A finished run's checkpoint -> the shipped file (weights only, with metadata)."""
    from data_synth.dataset import Dataset

    state = load_checkpoint(checkpoint)
    config = TrainConfig.from_dict(state["config"])
    if state["stage"] < len(config.stages):
        raise ValueError(
            f"{checkpoint} is unfinished (stage {state['stage'] + 1} of {len(config.stages)}, "
            f"iteration {state['iteration']}): run the training to its end first."
        )
    dataset = Dataset(config.dataset, root=dataset_root)
    model, _ = load_model(checkpoint, dataset)
    t0 = time.perf_counter()
    metrics = {
        split: _errors_dict(
            evaluate_rollouts(model, dataset, config.subject, split, progress=progress, **REPORT)
        )
        for split in ("interpolation", "extrapolation")
    }
    check = evaluate_rollouts(model, dataset, config.subject, **CHECK)
    log_csv = Path(checkpoint).parent / "log.csv"
    metadata = {
        "made_by": [
            f"python -m minimal_autoavatar train --config {config.name}",
            f"python -m minimal_autoavatar export-model {checkpoint}",
        ],
        "training": _throughput(log_csv) if log_csv.exists() else {},
        "train_seconds": state["seconds"],
        "metrics": {**metrics, "steps": list(REPORT["steps"]), "resolution": REPORT["resolution"]},
        "check": {
            **{k: list(v) if isinstance(v, tuple) else v for k, v in CHECK.items()},
            "prediction_mm": check.prediction_mm[1],
        },  # fmt: skip
        "evaluation_seconds": time.perf_counter() - t0,
        "machine": f"{platform.machine()}, {torch.get_num_threads()} torch threads",
        "torch": str(torch.__version__),
        "date": time.strftime("%Y-%m-%d"),
    }
    shipped = {k: v for k, v in state.items() if k not in ("optimizer", "generator")}
    shipped.update(format=CHECKPOINT_FORMAT, metadata=metadata)
    out = Path(out)
    save_checkpoint(out, shipped)
    info = {k: shipped[k] for k in ("config", "dataset", "template", "code_version", "metadata")}
    out.with_suffix(".json").write_text(json.dumps(info, indent=1) + "\n")
    if log_csv.exists():  # the loss curves of the shipped model, for notebook 05
        shutil.copyfile(log_csv, training_log(out))
    return out


def training_log(model_path=SHIPPED) -> Path:
    """The log.csv of the run a shipped model came from (one row per iteration)."""
    model_path = Path(model_path)
    return model_path.with_name(model_path.stem + "_log.csv")


def load_tutorial_model(dataset=None, device: str = "cpu"):
    """(model, metadata) of the shipped tutorial model; with ``dataset`` (the tutorial
    `Dataset`), checked to have been trained on exactly that data."""
    return load_model(SHIPPED, dataset, device)


def check_shipped(model, dataset, metadata: dict) -> tuple[float, float]:
    """(recorded, measured): the shipped model's quick check, re-run now (`CHECK`)."""
    config = TrainConfig.from_dict(metadata["config"])
    measured = evaluate_rollouts(model, dataset, config.subject, **CHECK).prediction_mm[1]
    return metadata["metadata"]["check"]["prediction_mm"], measured
