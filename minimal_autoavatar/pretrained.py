"""The shipped models: how they are made, loaded and checked.

``minimal_autoavatar/models/<name>.pt`` is the training config ``<name>`` (`train.CONFIGS`)
trained on this repository's tutorial dataset: ``tutorial``, the full model, and the
baselines of Table 1 trained at about the same budget on the same data (`SHIPPED_NAMES`):
the published systems ``tutorial_snarf`` (SNARF: `snarf`) and ``tutorial_softsmpl``
(SoftSMPL, trained on registrations: `softsmpl`), the pose-only ``tutorial_pose``,
``tutorial_pose_dpose`` and ``tutorial_posetcn`` (PoseTCN, 16 poses), the latent-space
autoregressions ``tutorial_gembed`` and ``tutorial_lembed`` (G-embed, L-embed:
`embeddings`), and ``tutorial_paper_inputs``, the full model with the paper's inputs. Each
is made by two commands (``make model``, ``make baselines`` and ``make table1`` run them):

    python -m minimal_autoavatar train --config tutorial
    python -m minimal_autoavatar export-model runs/tutorial/checkpoint.pt

``export-model`` drops the optimiser state (the file holds the weights, the config, the
dataset's manifest hash and the code version), evaluates the shipped model with the paper's
protocol (`evaluate.evaluate`, `REPORT`: Table 1's rows of this model) and stores the results
in its ``metadata`` and, readable, in ``<name>.json`` beside it, with the run's loss log
(``<name>_log.csv``). With ``--cache`` (the Makefile passes the experiment's) the
evaluation's records stay where ``make evaluate`` reads them, so the table costs no second
evaluation of the model. It also records a *check*: a short evaluation (the one-step errors
of the first rollouts, at a coarse mesh resolution) that `check_shipped` re-runs in seconds;
the test suite does so against the current code and data.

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

from minimal_autoavatar.evaluate import STEPS, Evaluation, Reference, evaluate, rollout_plan
from minimal_autoavatar.train import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    TrainConfig,
    load_checkpoint,
    load_model,
    model_from_state,
    read_log,
    save_checkpoint,
)

__all__ = [
    "SHIPPED",
    "SHIPPED_NAMES",
    "CHECK",
    "CODE_FIT",
    "SPOT",
    "FIG7",
    "shipped_path",
    "export_model",
    "shipped_weights",
    "training_log",
    "load_shipped",
    "load_tutorial_model",
    "check_shipped",
    "check_sequences",
    "fig7_rollout",
    "evaluate_shipped",
]

MODELS = Path(__file__).parent / "models"
SHIPPED = MODELS / "tutorial.pt"
# the full model, then the others in the order of the paper's Table 1
SHIPPED_NAMES = (
    "tutorial",
    "tutorial_snarf",
    "tutorial_softsmpl",
    "tutorial_pose",
    "tutorial_pose_dpose",
    "tutorial_posetcn",
    "tutorial_gembed",
    "tutorial_lembed",
    "tutorial_paper_inputs",
)
# The quick evaluation stored at export and re-run by the tests.
CHECK = dict(splits=("interpolation",), steps=(1,), resolution=64, max_rollouts=2)
# The export's evaluation: Table 1's protocol, `evaluate`'s defaults, as `make evaluate`
# runs it (so that the export's cached records are the ones the table reads)
REPORT = dict(steps=STEPS, resolution=128)
# G-embed's and L-embed's test-time fit of each rollout's history codes (`evaluate.evaluate`'s
# code_fit, `embeddings.fit_latents`): Adam's steps and learning rate
CODE_FIT = dict(iterations=10, lr=3e-2)
# One rollout of every shipped model, in heights alone (no meshes: a minute or two), that the
# experiment records beside its tables so that notebook 07 can re-run it and compare
SPOT = dict(splits=("extrapolation",), steps=(1, 2, 4, 8), resolution=None, volume=False,
            max_rollouts=1)  # fmt: skip
# The paper's Fig. 7: the full model beside the two published systems, frame by frame, on one
# long rollout of the motion none of them saw (60 frames of the extrapolation motion from
# frame 20, 2 s; SNARF's meshes, heights and inside tests cost about 7 s a frame), both
# metrics (`evaluate_shipped`'s keyword arguments)
FIG7 = dict(names=("tutorial_snarf", "tutorial_softsmpl", "tutorial"), splits=("extrapolation",),
            steps=tuple(range(1, 61)), resolution=128, max_rollouts=1)  # fmt: skip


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


def check_sequences(subject: str, preset: str = "tutorial") -> list[tuple[str, str]]:
    """The (subject, motion) pairs that the quick check (`CHECK`) of a model of ``subject``
    reads, known before the data is built (what `Dataset`'s ``sequences`` takes)."""
    from data_synth.dataset import get_config, splits

    clips = splits(get_config(preset))
    plan = rollout_plan(clips, subject, CHECK["splits"], CHECK["steps"],
                        max_rollouts=CHECK["max_rollouts"])  # fmt: skip
    return sorted({(subject, motion) for _, motion, *_ in plan})


def fig7_rollout(subject: str = "B", preset: str = "tutorial") -> tuple[str, int]:
    """(motion, first frame predicted) of `FIG7`'s one rollout of the shipped models'
    subject (`evaluate.rollout_plan`), known before the data is built."""
    from data_synth.dataset import get_config, splits

    clips = splits(get_config(preset))
    plan = rollout_plan(clips, subject, FIG7["splits"], FIG7["steps"],
                        max_rollouts=FIG7["max_rollouts"])  # fmt: skip
    ((_, motion, start, _, _),) = plan
    return motion, start


def _check(model, dataset, subject: str) -> dict:
    """The quick evaluation (`CHECK`): its scan and oracle errors after one step."""
    row = evaluate([model], dataset, subject, code_fit=CODE_FIT, **CHECK).steps[0]
    return {"scan_mm": row["scan_mm"], "oracle_mm": row["oracle_mm"]}


def export_model(
    checkpoint, out=None, dataset_root=None, progress: bool = True, cache=None
) -> Path:
    """A finished run's checkpoint -> the shipped file (weights only, with metadata).
    out: default `shipped_path` of the run's config. cache: `evaluate`'s, for the
    evaluation of the shipped model (`REPORT`, and `FIG7`'s rollout for the models in it):
    ``make evaluate`` then reads its records instead of evaluating the model again."""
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
    shipped = {k: v for k, v in state.items() if k not in ("optimizer", "generator")}
    shipped["model"] = shipped_weights(state["model"])
    # the model `load_shipped` will give (G-embed's and L-embed's without the training
    # frames' codes): its cache key is the one `make evaluate` looks up
    model, _ = model_from_state(shipped, dataset, source=checkpoint)
    t0 = time.perf_counter()
    report = evaluate(
        [model], dataset, config.subject, progress=progress, code_fit=CODE_FIT, cache=cache,
        **REPORT,
    )  # fmt: skip
    fig7 = {k: v for k, v in FIG7.items() if k != "names"}
    if cache is not None and config.name in FIG7["names"]:  # its rollout of Fig. 7, cached
        evaluate([model], dataset, config.subject, progress=progress, code_fit=CODE_FIT,
                 cache=cache, **fig7)  # fmt: skip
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


def shipped_weights(weights: dict) -> dict:
    """The weights a shipped model keeps: all but G-embed's and L-embed's codes of the
    training frames (a test sequence gets its own codes, `embeddings.fit_latents`; L-embed's
    are 220 MB)."""
    return {k: v for k, v in weights.items() if k != "latents"}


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
            f"{path} is missing: make it with `make model` (tutorial), `make baselines` (the "
            "others) or `make table1` (every missing one, then Table 1)."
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
    splits=("interpolation", "extrapolation"),
    volume: bool = True,
    names=SHIPPED_NAMES,
) -> Evaluation:
    """Table 1 on the tutorial data: Template, Hold and the shipped models ``names`` (default
    all; the baselines in the paper's order, then the full model) on the same rollouts of
    both splits, both metrics (`evaluate.evaluate`, its arguments; ``jobs`` rollouts at
    once). ``SPOT`` as keyword arguments is the experiment's spot check, ``FIG7`` its
    frame-by-frame comparison."""
    from data_synth.dataset import Dataset

    unknown = [n for n in names if n not in SHIPPED_NAMES]
    if unknown or not names:
        raise ValueError(f"names must be some of {list(SHIPPED_NAMES)}, got {list(names)}.")
    dataset = dataset or Dataset("tutorial")
    shipped = {name: load_shipped(name, dataset) for name in SHIPPED_NAMES if name in names}
    loaded = [shipped[n] for n in (*SHIPPED_NAMES[1:], SHIPPED_NAMES[0]) if n in names]
    subject = loaded[0][1]["config"]["subject"]
    tpl = dataset.template(subject)
    models = [model for model, _ in loaded]
    predictors = [Reference("template", tpl), Reference("hold", tpl), *models]
    return evaluate(
        predictors, dataset, subject, splits=splits, steps=steps, resolution=resolution,
        max_rollouts=max_rollouts, progress=progress, volume=volume, cache=cache, jobs=jobs,
        code_fit=CODE_FIT,
    )  # fmt: skip
