"""The shipped models: how they are made, loaded and checked.

``minimal_autoavatar/models/<name>.pt`` is the training config ``<name>`` (`train.CONFIGS`)
trained on this repository's tutorial dataset: ``tutorial``, the full model, and the two
pose-only baselines of Table 1 trained at the same budget on the same data,
``tutorial_pose`` and ``tutorial_pose_dpose`` (`SHIPPED_NAMES`). Each is made by two
commands (``make model`` and ``make baselines`` run them):

    python -m minimal_autoavatar train --config tutorial
    python -m minimal_autoavatar export-model runs/tutorial/checkpoint.pt

``export-model`` drops the optimiser state (the file holds the weights, the config, the
dataset's manifest hash and the code version), evaluates the model with the paper's
protocol (`evaluate.evaluate`) and stores the results in the checkpoint's ``metadata`` and,
readable, in ``<name>.json`` beside it, with the run's loss log (``<name>_log.csv``). It
also records a *check*: a short evaluation (the one-step errors of the first rollouts, at
a coarse mesh resolution) that `check_shipped` re-runs in seconds; the test suite does so
against the current code and data.

Notebooks 05-07, ``python -m minimal_autoavatar demo`` and ``evaluate`` load them with
`load_shipped` instead of training for minutes.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import time
from pathlib import Path

import torch

from minimal_autoavatar.evaluate import STEPS, Evaluation, Reference, evaluate
from minimal_autoavatar.train import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    TrainConfig,
    load_checkpoint,
    load_model,
    read_log,
    save_checkpoint,
)

__all__ = [
    "SHIPPED",
    "SHIPPED_NAMES",
    "CHECK",
    "shipped_path",
    "export_model",
    "training_log",
    "load_shipped",
    "load_tutorial_model",
    "check_shipped",
    "evaluate_shipped",
]

MODELS = Path(__file__).parent / "models"
SHIPPED = MODELS / "tutorial.pt"
SHIPPED_NAMES = ("tutorial", "tutorial_pose", "tutorial_pose_dpose")
# The quick evaluation stored at export and re-run by the tests.
CHECK = dict(splits=("interpolation",), steps=(1,), resolution=64, max_rollouts=2)
REPORT = dict(steps=(1, 8), resolution=128)  # the full table: `evaluate`


def shipped_path(name: str = "tutorial") -> Path:
    """Where the shipped model of training config ``name`` lives (it may not exist yet)."""
    if name not in SHIPPED_NAMES:
        raise ValueError(f"name must be one of {list(SHIPPED_NAMES)}, got {name!r}.")
    return MODELS / f"{name}.pt"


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


def _check(model, dataset, subject: str) -> dict:
    """The quick evaluation (`CHECK`): its scan and oracle errors after one step."""
    row = evaluate([model], dataset, subject, **CHECK).steps[0]
    return {"scan_mm": row["scan_mm"], "oracle_mm": row["oracle_mm"]}


def export_model(checkpoint, out=None, dataset_root=None, progress: bool = True) -> Path:
    """A finished run's checkpoint -> the shipped file (weights only, with metadata).
    out: default `shipped_path` of the run's config."""
    from data_synth.dataset import Dataset

    state = load_checkpoint(checkpoint)
    config = TrainConfig.from_dict(state["config"])
    if state["stage"] < len(config.stages):
        raise ValueError(
            f"{checkpoint} is unfinished (stage {state['stage'] + 1} of {len(config.stages)}, "
            f"iteration {state['iteration']}): run the training to its end first."
        )
    out = Path(out) if out is not None else shipped_path(config.name)
    dataset = Dataset(config.dataset, root=dataset_root)
    model, _ = load_model(checkpoint, dataset)
    t0 = time.perf_counter()
    report = evaluate([model], dataset, config.subject, progress=progress, **REPORT)
    log_csv = Path(checkpoint).parent / "log.csv"
    metadata = {
        "made_by": [
            f"python -m minimal_autoavatar train --config {config.name}",
            f"python -m minimal_autoavatar export-model {checkpoint}",
        ],
        "training": _throughput(log_csv) if log_csv.exists() else {},
        "train_seconds": state["seconds"],
        "metrics": {"rows": report.steps, "dynamics": report.dynamics, **REPORT},
        "check": {
            **{k: list(v) if isinstance(v, tuple) else v for k, v in CHECK.items()},
            **_check(model, dataset, config.subject),
        },
        "evaluation_seconds": time.perf_counter() - t0,
        "machine": f"{platform.machine()}, {torch.get_num_threads()} torch threads",
        "torch": str(torch.__version__),
        "date": time.strftime("%Y-%m-%d"),
    }
    shipped = {k: v for k, v in state.items() if k not in ("optimizer", "generator")}
    shipped.update(format=CHECKPOINT_FORMAT, metadata=metadata)
    save_checkpoint(out, shipped)
    info = {k: shipped[k] for k in ("config", "dataset", "template", "code_version", "metadata")}
    # each file written beside its place and renamed into it: never half a file
    tmp = out.with_name(out.stem + ".json.tmp")
    tmp.write_text(json.dumps(info, indent=1) + "\n")
    os.replace(tmp, out.with_suffix(".json"))
    if log_csv.exists():  # the loss curves of the shipped model, for notebook 05
        tmp = out.with_name(out.stem + "_log.csv.tmp")
        shutil.copyfile(log_csv, tmp)
        os.replace(tmp, training_log(out))
    return out


def training_log(model_path=SHIPPED) -> Path:
    """The log.csv of the run a shipped model came from (one row per iteration)."""
    model_path = Path(model_path)
    return model_path.with_name(model_path.stem + "_log.csv")


def load_shipped(name: str = "tutorial", dataset=None, device: str = "cpu"):
    """(model, metadata) of a shipped model (`SHIPPED_NAMES`); with ``dataset`` (the tutorial
    `Dataset`), checked to have been trained on exactly that data."""
    path = shipped_path(name)
    if not path.exists():
        raise CheckpointError(
            f"{path} is missing: make it with `make model` (tutorial) or `make baselines` "
            "(the pose-only models)."
        )
    return load_model(path, dataset, device)


def load_tutorial_model(dataset=None, device: str = "cpu"):
    """`load_shipped` of the full tutorial model."""
    return load_shipped("tutorial", dataset, device)


def check_shipped(model, dataset, metadata: dict) -> tuple[dict, dict]:
    """(recorded, measured): the shipped model's quick check (`CHECK`), re-run now; each a
    dict of scan_mm and oracle_mm."""
    config = TrainConfig.from_dict(metadata["config"])
    recorded = {k: metadata["metadata"]["check"][k] for k in ("scan_mm", "oracle_mm")}
    return recorded, _check(model, dataset, config.subject)


def evaluate_shipped(
    dataset=None,
    steps=STEPS,
    resolution: int | None = 128,
    max_rollouts: int | None = None,
    progress: bool = False,
    cache=None,
    jobs: int = 1,
) -> Evaluation:
    """Table 1 on the tutorial data: Template, Hold and every shipped model (the full one
    last) on the same rollouts of both splits, both metrics (`evaluate.evaluate`, its
    arguments; ``jobs`` rollouts at once)."""
    from data_synth.dataset import Dataset

    dataset = dataset or Dataset("tutorial")
    loaded = [load_shipped(name, dataset) for name in SHIPPED_NAMES]
    subject = loaded[0][1]["config"]["subject"]
    tpl = dataset.template(subject)
    models = [model for model, _ in loaded]
    predictors = [Reference("template", tpl), Reference("hold", tpl), *models[::-1]]
    return evaluate(
        predictors, dataset, subject, steps=steps, resolution=resolution,
        max_rollouts=max_rollouts, progress=progress, cache=cache, jobs=jobs,
    )  # fmt: skip
