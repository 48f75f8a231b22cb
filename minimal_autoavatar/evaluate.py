"""Every predictor side by side, by the same code: the learned models and what needs no learning.

A learned model is only worth teaching if it beats what needs no learning. This module
evaluates, on the same rollouts (the paper's protocol, `metrics.rollout_starts`) and with the
same metrics:

* ``Template``: the fitted template posed at p_{t+1}, h = 0 (what a body model alone gives);
* ``Hold``: the template posed at p_{t+1} and displaced along its normals by the last observed
  heights, the missing ones filled from their neighbours (`encoding.fill_missing_heights`):
  the simplest autoregressive model, whose state never changes;
* the pose-only models of Table 1, ``Pose``, ``Pose+dPose``, ``PoseTCN``, ``SNARF`` and
  ``SoftSMPL`` (each frame from its poses);
* the latent-space autoregressions ``G-embed`` and ``L-embed`` (`embeddings`);
* the full model (``Ours``, and ``Ours (paper inputs)``), rolled out on its own heights.

Each predictor gives, at every step of a rollout, heights (V,) and a mesh: marching cubes on
the predicted SDF for the SDF models, the displaced template for the two references, the
predicted mesh itself for SoftSMPL (its heights found on it by ray casting).
Per step k the metrics are

* ``scan_mm``: the paper's scan-to-prediction distance (`metrics.scan_to_mesh_distance`), with
  ``floor_mm``, the same distance to the *true* surface (the noise floor of the scan);
* ``oracle_mm``: mean |h - h_true| over the body (head, hands and feet left out), h_true the
  heights of the fitted template on the *true* surface: an error no real dataset can give;
* ``heights_mm``: mean |h - h_scan| on the same vertices where the scan's heights were found;
* from k = 2 on, the paper's volume change (`metrics.volume_change_error`, the change from
  step k - 1 to step k): ``volume_scan`` against the raw scan (the paper's reference),
  ``volume_true`` against the true surface, and ``volume_floor``, the true surface's own
  error against the scan (the floor of ``volume_scan``). Inside a learned model's surface is
  where its SDF is negative; inside Template's, Hold's and SoftSMPL's, inside their closed
  meshes.

and per rollout, over its first 8 steps (`dynamics_stats`, on the vertices whose heights are
found in all 8 frames): ``corr``, on the soft regions, the correlation of the frame-to-frame
changes of the predicted heights with those of the true soft-tissue offsets; ``wobble_mm``,
the median over the body's vertices of the mean |second difference| of the heights;
``flips``, the fraction of consecutive changes that flip sign (median over the vertices).
The same three for the true surface's heights are the reference.

`Evaluation.tables` lays the results out as the paper's Table 1 (a) and (b), with the
paper's DFaust numbers beside ours (`DFAUST`); `Evaluation.plot` draws each metric against
the rollout length. With ``cache``, `evaluate` keeps every predictor's record of every
rollout on disk, keyed by what determines it (`predictor_key`, `evaluation_version`), so a
second run evaluates only the models that changed and an interrupted run resumes.

Command line: ``python -m minimal_autoavatar evaluate`` (the shipped models; ``--out`` for
the Markdown and CSV tables and the plot; fast mode: fewer rollouts, coarser meshes).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import importlib
import inspect
import json
import math
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from data_synth.body import pose_template
from minimal_autoavatar import model as model_module
from minimal_autoavatar.embeddings import EmbeddingAvatar, fit_latents, rollout_latents
from minimal_autoavatar.encoding import fill_missing_heights, missing_heights
from minimal_autoavatar.metrics import (
    cube_offsets,
    inside_closed_mesh,
    rollout_starts,
    scan_points_near_body,
    scan_to_mesh_distance,
    volume_change_error,
    volume_descriptor,
    winding_numbers,
)
from minimal_autoavatar.model import FROZEN_PARTS, AutoAvatar
from minimal_autoavatar.observer import signed_heights_from_mesh
from minimal_autoavatar.rollout import predicted_mesh, rollout
from minimal_autoavatar.softsmpl import MeshPrediction
from minimal_autoavatar.targets import scan_heights

__all__ = [
    "STEPS",
    "DYNAMICS_STEPS",
    "Reference",
    "predictor_name",
    "rollout_predictor",
    "true_heights",
    "dynamics_stats",
    "gap_decomposition",
    "static_history_effect",
    "DFAUST",
    "Evaluation",
    "STAGES",
    "evaluation_version",
    "predictor_key",
    "evaluate",
]

STEPS = (1, 2, 4, 8, 16, 30)  # rollout lengths reported (the paper's Table 1)
DYNAMICS_STEPS = 8  # the rollout length over which the dynamics statistics are taken


@dataclass(frozen=True)
class Reference:
    """A predictor that needs no learning: ``kind`` "template" (h = 0) or "hold" (the last
    observed heights, filled, held for ever), on the subject's template."""

    kind: str
    template: object

    def __post_init__(self):
        if self.kind not in ("template", "hold"):
            raise ValueError(f'kind must be "template" or "hold", got {self.kind!r}.')


def predictor_name(predictor) -> str:
    """The name a predictor has in the tables: Template, Hold, Pose, Pose+dPose, PoseTCN,
    G-embed, L-embed, SNARF, SoftSMPL, Ours, or "Ours (paper inputs)" for the full model with the
    paper's inputs (T = 3 frames of heights and poses, no skin acceleration; the tutorial's
    Ours has more)."""
    if isinstance(predictor, Reference):
        return predictor.kind.capitalize()
    name = predictor.config.variant
    if name != "Ours":
        return name
    e = predictor.config.encoder
    paper = e.history == 3 and e.pose_history in (None, 3) and not e.with_skin_acceleration
    return f"{name} (paper inputs)" if paper else name


def true_heights(dataset, subject: str, motion: str, frames) -> torch.Tensor:
    """(len(frames), V) the heights of the fitted template on the *true* surface, metres."""
    true = dataset.true_surface(subject, motion)
    verts, normals = dataset.fitted_body(subject, motion)
    faces = dataset.template(subject).faces.numpy()
    return torch.stack(
        [signed_heights_from_mesh(true[a].numpy(), faces, verts[a], normals[a]) for a in frames]
    )


def dynamics_stats(
    h: torch.Tensor, offsets: torch.Tensor, soft: torch.Tensor, body: torch.Tensor
) -> dict:
    """How a rollout's heights move.

    h: (n, V) heights of n consecutive frames, metres. offsets: (n, V) the true soft-tissue
    offsets of the same frames. soft: (V,) bool, the vertices of the soft regions; body:
    (V,) bool, the vertices outside the frozen parts.
    Returns dict(corr, wobble_mm, flips): on the soft regions, the correlation of the
    frame-to-frame changes of h with those of the offsets (pooling the n - 1 changes of all
    soft vertices; NaN when h does not change); on the body, the median over the vertices of
    the mean |second difference| (mm, notebook 05's wobble) and the median fraction of
    consecutive changes that flip sign. A vertex whose height is missing (h_min: no crossing,
    `encoding.missing_heights`) in any of the n frames is left out of all three: a jump to
    h_min is not a motion of the surface (NaN where no vertex is left).
    """
    found = ~missing_heights(h).any(0)
    soft, body = soft & found, body & found
    if not body.any():
        return {"corr": math.nan, "wobble_mm": math.nan, "flips": math.nan}
    dh, ds = (h[1:] - h[:-1])[:, soft], (offsets[1:] - offsets[:-1])[:, soft]
    a, b = dh.flatten().double(), ds.flatten().double()
    a, b = a - a.mean(), b - b.mean()
    denom = float(a.norm() * b.norm())
    corr = float(a @ b) / denom if denom > 0 else math.nan
    d = (h[1:] - h[:-1])[:, body]
    second = (d[1:] - d[:-1]).abs()
    flips = ((d[1:] * d[:-1]) < 0).double()
    return {
        "corr": corr,
        "wobble_mm": 1e3 * float(second.mean(0).median()),
        "flips": float(flips.mean(0).median()),
    }


def gap_decomposition(dataset, subject: str, motion: str, frames=None) -> dict[str, float]:
    """What lies between the fitted template and a raw scan, along the template's normals.

    The synthetic world knows each part: the true surface is the template with the subject's
    static offsets, posed with the *true* pose, plus the soft tissue; the model sees the
    template posed with the *fitted* pose and a noisy scan. Heights are measured from the
    fitted template (`observer.signed_heights_from_mesh`) on three surfaces: the static
    body (no soft tissue) posed with the fitted pose, the same posed with the true pose, and
    the true surface. Returns, in mm (means over the body without head, hands and feet, where
    the heights are found) unless noted:

    * ``total``: mean |h_true|, the whole gap the network must learn;
    * ``static``: mean |h| on the static body at the fitted pose (personal shape);
    * ``static_temporal``: the temporal standard deviation of h_true, averaged over vertices;
    * ``fit_drift``: mean |h(true pose) - h(fitted pose)| on the static body;
    * ``soft_tissue``: mean |soft-tissue offset| (all vertices), ``soft_tissue_peak`` its max;
    * ``scan_noise``: mean |h_scan - h_true| where the scan's height was found;
    * ``missing_scan``, ``missing_true``: percent of heights at h_min on the scan and on the
      true surface (the rays that find no crossing).
    """
    from data_synth.dataset import true_surface_from

    seq, truth = dataset.sequence(subject, motion), dataset.oracle(subject, motion)
    frames = list(range(seq.n_frames)) if frames is None else list(frames)
    tpl = dataset.template(subject)
    body = ~tpl.part_mask(*FROZEN_PARTS)
    faces = tpl.faces.numpy()
    offsets = dataset.personal_offsets(subject)
    verts, normals = dataset.fitted_body(subject, motion)
    zero = torch.zeros_like(truth.dynamic_offsets[frames])
    with torch.no_grad():
        at_fit = true_surface_from(tpl, offsets, seq.fit_quats[frames], seq.fit_trans[frames], zero)
        at_true = true_surface_from(
            tpl, offsets, truth.true_quats[frames], truth.true_trans[frames], zero
        )

    def heights(surfaces):
        return torch.stack(
            [
                signed_heights_from_mesh(surfaces[i].numpy(), faces, verts[a], normals[a])
                for i, a in enumerate(frames)
            ]
        )

    h_fit, h_static, h_true = (
        heights(at_fit),
        heights(at_true),
        true_heights(dataset, subject, motion, frames),
    )
    h_scan = scan_heights(dataset, subject, motion)[frames]
    found = body & ~missing_heights(h_true) & ~missing_heights(h_fit) & ~missing_heights(h_static)
    scan_ok = body & ~missing_heights(h_true) & ~missing_heights(h_scan)
    dyn = truth.dynamic_offsets[frames]
    return {
        "total": 1e3 * float(h_true.abs()[found].mean()),
        "static": 1e3 * float(h_fit.abs()[found].mean()),
        "static_temporal": 1e3 * float(h_true.std(0)[body].mean()),
        "fit_drift": 1e3 * float((h_static - h_fit).abs()[found].mean()),
        "soft_tissue": 1e3 * float(dyn.abs().mean()),
        "soft_tissue_peak": 1e3 * float(dyn.abs().max()),
        "scan_noise": 1e3 * float((h_scan - h_true).abs()[scan_ok].mean()),
        "missing_scan": 100 * float(missing_heights(h_scan).float().mean()),
        "missing_true": 100 * float(missing_heights(h_true).float().mean()),
    }


def static_history_effect(model, dataset, subject: str, split: str, every: int = 4) -> float:
    """mm: how much worse the 1-step heights error (against the scan) on the soft regions
    gets when the history is static (H_t repeated: zero height derivatives), averaged over
    every ``every``-th frame of the split's clips. Near 0 for a model that ignores its
    history."""
    tpl = dataset.template(subject)
    soft = (tpl.soft_regions.max(1).values > 0.5) & ~tpl.part_mask(*FROZEN_PARTS)
    T, diffs = model.history, []
    for clip in [c for c in dataset.splits[split] if c.subject == subject]:
        seq = dataset.sequence(subject, clip.motion)
        scan_h = scan_heights(dataset, subject, clip.motion)
        for a in range(clip.start + T, clip.stop, every):
            target = scan_h[a]
            ok = soft & (target > model.config.h_min + 1e-6)
            errs = []
            for H in (scan_h[a - T : a], scan_h[a - 1 : a].expand(T, -1)):
                with torch.no_grad():
                    pred = model.predict(
                        H, seq.fit_quats[a - T : a + 1], seq.fit_trans[a - T : a + 1]
                    )
                    h = model.heights_from_prediction(pred)
                errs.append(float((h - target).abs()[ok].mean()))
            diffs.append(errs[1] - errs[0])
    return 1e3 * sum(diffs) / len(diffs)


def _nanmean(values) -> float:
    """The mean of the values that are not NaN (NaN when all are: Hold's state never moves)."""
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else math.nan


# The paper's Table 1 on DFaust, for the columns beside ours (Sec. 4.1): the mean
# scan-to-prediction distance in mm after 1, 2, 4, 8, 16 and 30 rollout steps, and the mean
# squared error of the volume change after 2 .. 30. Another dataset, other bodies, scans
# and fits: their absolute values are not comparable with ours, their order and trend are.
DFAUST = {
    "scan_mm": {
        "interpolation": {
            "SNARF": (7.428, 7.372, 7.337, 7.476, 7.530, 7.656),
            "Pose": (4.218, 4.202, 4.075, 4.240, 4.409, 4.426),
            "PoseTCN": (4.068, 4.118, 4.086, 4.228, 4.405, 4.411),
            "Pose+dPose": (3.852, 3.841, 3.764, 3.972, 4.164, 4.156),
            "G-embed": (2.932, 3.006, 3.131, 3.462, 3.756, 3.793),
            "L-embed": (1.784, 2.138, 2.863, 4.250, 5.448, 5.916),
            "Ours": (1.569, 1.914, 2.587, 3.627, 4.736, 5.255),
        },
        "extrapolation": {
            "SNARF": (7.264, 7.287, 7.321, 7.387, 7.308, 7.251),
            "Pose": (4.303, 4.306, 4.308, 4.299, 4.385, 4.398),
            "PoseTCN": (4.090, 4.091, 4.105, 4.119, 4.233, 4.257),
            "Pose+dPose": (3.984, 3.991, 4.017, 4.063, 4.162, 4.190),
            "G-embed": (2.884, 2.926, 3.043, 3.258, 3.577, 3.787),
            "L-embed": (1.329, 1.539, 2.079, 3.326, 4.578, 5.192),
            "Ours": (1.150, 1.361, 1.834, 2.689, 3.789, 4.526),
        },
    },
    "volume_scan": {
        "interpolation": {
            "SNARF": (math.nan, 0.01582, 0.01552, 0.01610, 0.01658, 0.01682),
            "Pose": (math.nan, 0.01355, 0.01305, 0.01341, 0.01367, 0.01387),
            "PoseTCN": (math.nan, 0.01364, 0.01323, 0.01350, 0.01399, 0.01416),
            "Pose+dPose": (math.nan, 0.01288, 0.01247, 0.01273, 0.01311, 0.01321),
            "G-embed": (math.nan, 0.01179, 0.01168, 0.01199, 0.01248, 0.01265),
            "L-embed": (math.nan, 0.01003, 0.01180, 0.01466, 0.01716, 0.01844),
            "Ours": (math.nan, 0.00902, 0.01053, 0.01258, 0.01456, 0.01565),
        },
        "extrapolation": {
            "SNARF": (math.nan, 0.01178, 0.01194, 0.01251, 0.01228, 0.01206),
            "Pose": (math.nan, 0.01027, 0.01039, 0.01074, 0.01052, 0.01039),
            "PoseTCN": (math.nan, 0.01020, 0.01038, 0.01064, 0.01040, 0.01029),
            "Pose+dPose": (math.nan, 0.00992, 0.01014, 0.01048, 0.01029, 0.01013),
            "G-embed": (math.nan, 0.00936, 0.00959, 0.00995, 0.00996, 0.00998),
            "L-embed": (math.nan, 0.00648, 0.00821, 0.01100, 0.01308, 0.01402),
            "Ours": (math.nan, 0.00567, 0.00715, 0.00915, 0.01039, 0.01107),
        },
    },
}
DFAUST_STEPS = (1, 2, 4, 8, 16, 30)


def _paper_row(paper: dict, name: str):
    """The paper's numbers of a predictor (its Ours, with the paper's inputs, beside both of
    ours), or None."""
    return paper.get(name) or paper.get(name.removesuffix(" (paper inputs)"))


# metric -> (its table's title, the oracle metric shown in parentheses, the value's format,
# the axis label of `Evaluation.plot`)
_TABLES = {
    "scan_mm": ("(a) mean scan-to-prediction distance, mm (heights vs true surface)",
                "oracle_mm", "{:.2f}", "scan to prediction (mm)"),
    "volume_scan": ("(b) mean squared error of the volume change against the scan "
                    "(against the true surface)", "volume_true", "{:.5f}",
                    "MSE of the volume change vs scan"),
}  # fmt: skip
_FLOORS = {"scan_mm": "floor_mm", "volume_scan": "volume_floor"}


@dataclass
class Evaluation:
    """The tables of `evaluate`: ``steps`` rows (predictor, split, k, n, scan_mm, floor_mm,
    oracle_mm, heights_mm, volume_scan, volume_true, volume_floor) and ``dynamics`` rows
    (predictor, split, n, corr, wobble_mm, flips), the true surface's dynamics under the
    predictor name "true surface"; ``seconds``: {stage: (wall, CPU)} seconds spent, the
    cached rollouts costing nothing (`STAGES`)."""

    steps: list[dict] = field(default_factory=list)
    dynamics: list[dict] = field(default_factory=list)
    seconds: dict = field(default_factory=dict)

    def save(self, path: Path) -> Path:
        """The tables as JSON at ``path`` (written beside it, then renamed into place)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(dataclasses.asdict(self), indent=0) + "\n")
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: Path) -> Evaluation:
        """The Evaluation `save` wrote."""
        d = json.loads(Path(path).read_text())
        return cls(steps=d["steps"], dynamics=d["dynamics"], seconds=d["seconds"])

    def predictors(self) -> list[str]:
        """The predictors of the tables, in their order."""
        return list(dict.fromkeys(r["predictor"] for r in self.steps))

    def value(self, predictor: str, split: str, k: int, metric: str = "scan_mm") -> float:
        for r in self.steps:
            if (r["predictor"], r["split"], r["k"]) == (predictor, split, k):
                return r[metric]
        raise KeyError(f"no row for {predictor} / {split} / {k} steps.")

    def markdown(self) -> str:
        lines = [
            "| predictor | split | steps | rollouts | scan to prediction (mm) | noise floor (mm) "
            "| heights vs true surface (mm) | heights vs scan (mm) | volume change vs scan "
            "| vs true surface | true surface vs scan |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for r in self.steps:
            vol = " | ".join(
                _fmt("{:.5f}", r.get(m, math.nan))
                for m in ("volume_scan", "volume_true", "volume_floor")
            )
            lines.append(
                f"| {r['predictor']} | {r['split']} | {r['k']} | {r['n']} | "
                f"{_fmt('{:.2f}', r['scan_mm'])} | {_fmt('{:.2f}', r['floor_mm'])} | "
                f"{r['oracle_mm']:.2f} | {r['heights_mm']:.2f} | {vol} |"
            )
        lines += [
            "",
            f"Over {DYNAMICS_STEPS}-step rollouts: correlation of the frame-to-frame changes of "
            "the heights with those of the true soft-tissue offsets (soft regions); wobble "
            "(median over the body of the mean |second difference|) and fraction of sign flips "
            "of the change (median over the body).",
            "",
            "| predictor | split | rollouts | correlation | wobble (mm) | sign flips |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for r in self.dynamics:
            lines.append(
                f"| {r['predictor']} | {r['split']} | {r['n']} | {_fmt('{:.2f}', r['corr'])} "
                f"| {r['wobble_mm']:.2f} | {100 * r['flips']:.0f} % |"
            )
        return "\n".join(lines) + "\n"

    def dynamics_table(self) -> str:
        """The dynamics table of `markdown` (its paragraph and rows) alone."""
        return self.markdown().split("\n\n", 1)[1]

    def tables(self, dynamics: bool = True, metrics=tuple(_TABLES)) -> str:
        """The report's Markdown, laid out as the paper's Table 1: for (a) the scan distance
        and (b) the volume change (``metrics``: "scan_mm", "volume_scan" or both), per split
        one row per predictor and one column per rollout length, "against the scan (against
        the true surface)", the lowest of a column against the scan in bold, then the
        paper's DFaust numbers of the predictors it has (`DFAUST`), the noise floor (the
        true surface against the scan) and the rollouts averaged; then, with ``dynamics``,
        `dynamics_table`."""
        unknown = set(metrics) - set(_TABLES)
        if unknown:
            raise ValueError(f"metrics must be among {list(_TABLES)}, got {sorted(unknown)}.")
        out = []
        for metric in metrics:
            title, oracle, form, _ = _TABLES[metric]
            rows = [r for r in self.steps if not math.isnan(r.get(metric, math.nan))]
            if not rows:
                continue
            floor = _FLOORS[metric]
            out += [f"**{title}**", ""]
            for split in dict.fromkeys(r["split"] for r in rows):
                out += self._table(metric, oracle, floor, form, split, rows)
        return "\n".join(out) + ("\n" + self.dynamics_table() if dynamics else "")

    def _table(self, metric, oracle, floor, form, split, rows) -> list[str]:
        rows = [r for r in rows if r["split"] == split]
        names = list(dict.fromkeys(r["predictor"] for r in rows))
        ks = sorted({r["k"] for r in rows})
        cell = {(r["predictor"], r["k"]): r for r in rows}
        best = {k: min(cell[n, k][metric] for n in names if (n, k) in cell) for k in ks}
        paper = DFAUST[metric][split]
        shown = [k for k in ks if k in DFAUST_STEPS]
        head = [f"{k} step{'s' * (k > 1)}" for k in ks] + [f"DFaust {k}" for k in shown]
        out = [f"| {split} | " + " | ".join(head) + " |", "| --- |" + " --- |" * len(head)]
        for n in names:
            cells = []
            for k in ks:
                r = cell.get((n, k))
                text = "-" if r is None else f"{_fmt(form, r[metric])} ({_fmt(form, r[oracle])})"
                cells.append(f"**{text}**" if r is not None and r[metric] == best[k] else text)
            ref = _paper_row(paper, n)
            cells += [_fmt(form, ref[DFAUST_STEPS.index(k)]) if ref else "" for k in shown]
            out.append(f"| {n} | " + " | ".join(cells) + " |")
        first = names[0]
        blank = [""] * len(shown)
        floor_cells = [_fmt(form, cell[first, k][floor]) if (first, k) in cell else "-" for k in ks]
        n_cells = [str(cell[first, k]["n"]) if (first, k) in cell else "-" for k in ks]
        out.append("| noise floor | " + " | ".join(floor_cells + blank) + " |")
        out.append("| rollouts | " + " | ".join(n_cells + blank) + " |")
        out.append("")
        return out

    def plot(self, path: Path) -> Path:
        """A PNG of each metric against the rollout length, one line per predictor, one
        panel per split (the noise floor dashed); returns its path."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        splits = list(dict.fromkeys(r["split"] for r in self.steps))
        metrics = [
            m for m in _TABLES if any(not math.isnan(r.get(m, math.nan)) for r in self.steps)
        ]
        fig, axes = plt.subplots(
            len(metrics), len(splits), figsize=(5.2 * len(splits), 3.6 * len(metrics)),
            squeeze=False, constrained_layout=True,
        )  # fmt: skip
        for i, metric in enumerate(metrics):
            floor = _FLOORS[metric]
            for j, split in enumerate(splits):
                ax = axes[i, j]
                rows = [r for r in self.steps if r["split"] == split and not math.isnan(r[metric])]
                for name in dict.fromkeys(r["predictor"] for r in rows):
                    mine = [r for r in rows if r["predictor"] == name]
                    ax.plot([r["k"] for r in mine], [r[metric] for r in mine], "o-", label=name)
                if rows:
                    first = [r for r in rows if r["predictor"] == rows[0]["predictor"]]
                    ax.plot([r["k"] for r in first], [r[floor] for r in first], "k--",
                            label="noise floor (true surface)")  # fmt: skip
                ax.set_xscale("log", base=2)
                ax.set_xticks(STEPS, [str(k) for k in STEPS])
                ax.set_xlabel("rollout steps")
                ax.set_ylabel(_TABLES[metric][3])
                ax.set_title(split)
        handles, labels = axes[0, 0].get_legend_handles_labels()
        ncol = min(len(labels), 5)
        fig.legend(handles, labels, loc="outside lower center", ncol=ncol, fontsize=8)
        path = Path(path)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path

    def by_step(self, metric: str, split: str) -> tuple[list[int], dict[str, list[float]]]:
        """(the steps k at which ``metric`` has a value on ``split``, {predictor: its value
        at each of them}): one long rollout's metric frame by frame, frame start + k - 1
        (`pretrained.FIG7`, the paper's Fig. 7)."""
        rows = [r for r in self.steps if r["split"] == split and not math.isnan(r[metric])]
        ks = sorted({r["k"] for r in rows})
        cell = {(r["predictor"], r["k"]): r[metric] for r in rows}
        names = dict.fromkeys(r["predictor"] for r in rows)
        return ks, {name: [cell.get((name, k), math.nan) for k in ks] for name in names}

    def wide(self, metric: str) -> list[dict]:
        """The rows of Table 1 (a) (``metric`` "scan_mm") or (b) ("volume_scan"), as the
        paper lays them out: one per split and predictor, a column per rollout length, then
        the paper's DFaust numbers (empty where the paper has no such predictor)."""
        ks = sorted({r["k"] for r in self.steps if not math.isnan(r.get(metric, math.nan))})
        cell = {(r["predictor"], r["split"], r["k"]): r[metric] for r in self.steps}
        out = []
        for split in dict.fromkeys(r["split"] for r in self.steps):
            paper = DFAUST[metric][split]
            for name in dict.fromkeys(r["predictor"] for r in self.steps if r["split"] == split):
                row = {"split": split, "predictor": name}
                row |= {f"{k} steps": cell.get((name, split, k), math.nan) for k in ks}
                ref = _paper_row(paper, name)
                row |= {
                    f"DFaust {k} steps": ref[DFAUST_STEPS.index(k)] if ref else ""
                    for k in ks
                    if k in DFAUST_STEPS
                }
                out.append(row)
        return out

    def write(self, out: Path) -> list[Path]:
        """In ``out``: evaluation.md (the tables), table1a.csv and table1b.csv (`wide`),
        steps.csv and dynamics.csv (every row), rollout_errors.png (`plot`); returns their
        paths."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        paths = [out / "evaluation.md"]
        tmp = paths[0].with_suffix(".md.tmp")
        tmp.write_text(self.tables())
        tmp.replace(paths[0])
        tables = {"table1a.csv": self.wide("scan_mm"), "table1b.csv": self.wide("volume_scan")}
        tables |= {"steps.csv": self.steps, "dynamics.csv": self.dynamics}
        for name, rows in tables.items():
            path = out / name
            tmp = path.with_suffix(".csv.tmp")
            with tmp.open("w", newline="") as f:
                writer = csv.DictWriter(f, list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)
            tmp.replace(path)
            paths.append(path)
        return [*paths, self.plot(out / "rollout_errors.png")]


def _fmt(form: str, x) -> str:
    return "-" if x is None or math.isnan(x) else form.format(x)


# --------------------------------------------------------------------------- the protocol

STAGES = (
    "rollout",  # the learned models' steps: the encoder and the decoder
    "code fit",  # G-embed's and L-embed's codes of the history (`embeddings.fit_latents`)
    "heights search",  # their observer-point search (`observer.signed_heights`)
    "meshing",  # marching cubes on the predicted SDF (`rollout.predicted_mesh`)
    "scan distance",  # scan to predicted and true surface (`metrics.scan_to_mesh_distance`)
    "truth heights",  # the heights on the true surface (`true_heights`)
    "volume (prediction)",  # the predictions' inside tests at the cubes' points
    "volume (reference)",  # the true surface's and the raw scan's (`metrics.winding_numbers`)
)
EVALUATION_MODULES = (
    "minimal_autoavatar.evaluate",
    "minimal_autoavatar.metrics",
    "minimal_autoavatar.rollout",
    "minimal_autoavatar.meshing",
    "minimal_autoavatar.targets",
)


def evaluation_version() -> str:
    """A hash of what the evaluation and the models' forward pass compute
    (`train.code_version` over EVALUATION_MODULES and train.FORWARD_MODULES): a cached
    result is reused only while it is unchanged."""
    from minimal_autoavatar.train import FORWARD_MODULES, code_version

    modules = (*FORWARD_MODULES, *EVALUATION_MODULES)
    return code_version({m: inspect.getsource(importlib.import_module(m)) for m in modules})


def predictor_key(predictor, code_fit: dict | None = None) -> str:
    """A hash of what a predictor predicts with: a reference's kind and template; a learned
    model's config, the code of its forward pass (`train.code_version` of its modules: a
    baseline's own module is in its key only), every parameter and buffer (so a retrained
    model gets a new key) and, for G-embed and L-embed, ``code_fit``."""
    h = hashlib.sha256()
    if isinstance(predictor, Reference):
        h.update(predictor.kind.encode())
        tensors = {"verts": predictor.template.verts, "faces": predictor.template.faces}
    else:
        from minimal_autoavatar.train import code_version, forward_modules

        h.update(repr(predictor.config).encode())
        h.update(code_version(modules=forward_modules(predictor.config)).encode())
        if isinstance(predictor, EmbeddingAvatar):
            h.update(repr(sorted(_code_fit(code_fit).items())).encode())
        tensors = {**dict(predictor.named_parameters()), **dict(predictor.named_buffers())}
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name} {t.dtype} {tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()[:16]


class _Clock:
    """Wall and CPU seconds per stage, exclusive: time inside a nested stage is the inner's."""

    def __init__(self):
        self.seconds = {s: [0.0, 0.0] for s in STAGES}
        self._stack: list[list] = []  # [stage, wall at last charge, CPU at last charge]

    def _charge(self) -> None:
        if self._stack:
            top, now = self._stack[-1], (time.perf_counter(), time.process_time())
            self.seconds[top[0]][0] += now[0] - top[1]
            self.seconds[top[0]][1] += now[1] - top[2]
            top[1:] = now

    @contextmanager
    def __call__(self, stage: str):
        self._charge()
        self._stack.append([stage, time.perf_counter(), time.process_time()])
        try:
            yield
        finally:
            self._charge()
            self._stack.pop()
            if self._stack:
                self._stack[-1][1:] = (time.perf_counter(), time.process_time())


def _sdf_inside(pred, points: np.ndarray, chunk: int = 1 << 15) -> np.ndarray:
    """(P,) bool: where the predicted SDF is negative at the points (P, 3)."""
    x = torch.as_tensor(points, dtype=torch.float32, device=pred.verts.device)
    with torch.no_grad():
        return (
            torch.cat([pred(x[i : i + chunk]) < 0 for i in range(0, len(x), chunk)]).cpu().numpy()
        )


def rollout_predictor(
    predictor,
    seq,
    scan_h: torch.Tensor,
    start: int,
    n_steps: int,
    resolution: int | None,
    mesh_steps=(),
    probes: dict | None = None,
    clock: _Clock | None = None,
    heights_steps=None,
    code_fit: dict | None = None,
) -> tuple[torch.Tensor, dict, dict]:
    """Frames start .. start + n_steps - 1 of ``seq`` predicted from the ground-truth heights
    of the frames before ``start`` alone.

    scan_h: (N, V) the sequence's heights on the raw scans (`targets.scan_heights`).

    predictor: a `Reference` or a learned model (pose-only models predict every frame from
    its poses; the full model rolls out on its own heights, features of FROZEN_PARTS frozen;
    G-embed and L-embed fit the codes of the T frames before ``start`` to their scans, then
    roll out on their own codes).
    mesh_steps: the steps k (1-based) whose mesh to return, at ``resolution`` (SoftSMPL's
    and the references' meshes are their own). probes: {k: points (P, 3)} to test for
    inside at step k: the SDF's sign (an SDF model) or the closed mesh (the displaced
    template, SoftSMPL's: `metrics.inside_closed_mesh`). clock: charged by `STAGES`.
    heights_steps: the steps whose heights are needed (default: all); a pose-only model
    predicts only those and the steps of ``mesh_steps`` and ``probes``, and the full model
    searches for the heights of those alone when it feeds back its prior heights
    (`rollout.rollout`'s ``measure_frames``); the heights of the others are NaN.
    code_fit: G-embed's and L-embed's fit of the history's codes, the keyword arguments
    ``iterations`` and ``lr`` of `embeddings.fit_latents` (`pretrained.CODE_FIT`).
    Returns (heights (n_steps, V), {k: (verts, faces)}, {k: inside (P,) bool}).
    """
    probes, clock = probes or {}, clock or _Clock()
    q, t = seq.fit_quats, seq.fit_trans
    heights, meshes, inside = [], {}, {}
    if isinstance(predictor, Reference):
        tpl = predictor.template
        if predictor.kind == "hold":
            h = fill_missing_heights(scan_h[start - 1], tpl.faces)
        else:
            h = torch.zeros(tpl.num_verts)
        for k in range(1, n_steps + 1):
            heights.append(h)
            if k in mesh_steps or k in probes:
                v, n = pose_template(tpl, q[start + k - 1], t[start + k - 1])
                mesh = ((v + h[:, None] * n).numpy(), tpl.faces.numpy())
                if k in mesh_steps:
                    meshes[k] = mesh
                if k in probes:
                    with clock("volume (prediction)"):
                        inside[k] = inside_closed_mesh(probes[k], *mesh)
        return torch.stack(heights), meshes, inside

    def measure(k, pred):
        if isinstance(pred, MeshPrediction):  # SoftSMPL's mesh, as the references' meshes
            mesh = pred.numpy()
            if k in mesh_steps:
                meshes[k] = mesh
            if k in probes:
                with clock("volume (prediction)"):
                    inside[k] = inside_closed_mesh(probes[k], *mesh)
            return
        if k in mesh_steps:
            with clock("meshing"):
                meshes[k] = predicted_mesh(pred, resolution)
        if k in probes:
            with clock("volume (prediction)"):
                inside[k] = _sdf_inside(pred, probes[k])

    model: AutoAvatar = predictor
    T = model.history
    wanted = set(range(1, n_steps + 1)) if heights_steps is None else set(heights_steps)
    if isinstance(model, EmbeddingAvatar):  # the codes of the history fitted, then rolled out
        with clock("code fit"):
            fit = _code_fit(code_fit)
            codes = fit_latents(model, seq, scan_h, range(start - T, start), **fit)
        with clock("rollout"):
            codes = rollout_latents(model, q, t, start, n_steps, codes)

        def frame(a: int):  # frame a's SDF, decoded from its rolled-out code
            return model.decode(codes[a - start], q[a], t[a])

    elif model.uses_heights:  # the autoregression: the model's own heights after step 1
        with clock("rollout"):
            result = rollout(
                model, q, t, start, n_steps, scan_h[start - T : start],
                callback=lambda frame, pred, _h: measure(frame - start + 1, pred),
                measure_frames={start + k - 1 for k in wanted},
            )  # fmt: skip
        return result.heights, meshes, inside
    else:  # a pose-only model: each frame from its own poses

        def frame(a: int):
            return model.predict(None, q[a - T : a + 1], t[a - T : a + 1])

    # the frames whose heights, mesh or inside tests are asked for, one prediction each
    heights = torch.full((n_steps, model.template.num_verts), math.nan)
    with clock("rollout"), torch.no_grad():
        for k in sorted(wanted | set(mesh_steps) | set(probes)):
            pred = frame(start + k - 1)
            if k in wanted:
                heights[k - 1] = model.heights_from_prediction(pred).cpu()
            measure(k, pred)
    return heights, meshes, inside


def _code_fit(code_fit: dict | None) -> dict:
    if not (isinstance(code_fit, dict) and set(code_fit) == {"iterations", "lr"}):
        raise ValueError(
            "G-embed and L-embed fit the codes of a rollout's history to its scans first: pass "
            f"code_fit=dict(iterations=..., lr=...) (pretrained.CODE_FIT), got {code_fit!r}."
        )
    return code_fit


class _Truth:
    """What every predictor is compared with on one rollout, each part computed when first
    asked for: the true surface's and the scan's heights, the scan points near the body, the
    noise floor, the cubes' points and the references' volume descriptors (kept in ``memo``,
    shared by the rollouts that cover a frame, and, the descriptors, on disk in ``cache``)."""

    def __init__(self, dataset, subject, motion, start, n_steps, body, offsets, clock, cache,
                 memo):  # fmt: skip
        self.dataset, self.subject, self.motion = dataset, subject, motion
        self.start, self.n_steps, self.body, self.offsets = start, n_steps, body, offsets
        self.clock, self.cache, self.memo = clock, cache, memo
        self.frames = list(range(start, start + n_steps))
        self.faces = dataset.template(subject).faces.numpy()
        self.seq = dataset.sequence(subject, motion)
        self.scan_h = scan_heights(dataset, subject, motion)
        self.offsets_true = dataset.oracle(subject, motion).dynamic_offsets[self.frames]
        self._h_true = self._true = self._fit = None
        self._floor: dict[int, float] = {}

    @property
    def h_true(self) -> torch.Tensor:
        """(n_steps, V) the heights on the true surface (each frame measured once per
        `evaluate`, in ``memo``)."""
        if self._h_true is None:
            todo = [a for a in self.frames if ("h_true", self.motion, a) not in self.memo]
            if todo:
                with self.clock("truth heights"):
                    h = true_heights(self.dataset, self.subject, self.motion, todo)
                self.memo.update(
                    {("h_true", self.motion, a): x for a, x in zip(todo, h, strict=True)}
                )
            self._h_true = torch.stack([self.memo["h_true", self.motion, a] for a in self.frames])
        return self._h_true

    def true_surface(self, k: int) -> np.ndarray:
        if self._true is None:
            self._true = self.dataset.true_surface(self.subject, self.motion).numpy()
        return self._true[self.start + k - 1]

    def scan_points(self, k: int) -> np.ndarray:
        frame = self.start + k - 1
        if self._fit is None:
            self._fit = self.dataset.fitted_body(self.subject, self.motion)[0]
        return scan_points_near_body(self.seq.scan_points[frame].numpy(), self._fit[frame])

    def floor_mm(self, k: int) -> float:
        """The noise floor at step k, measured once for all the predictors."""
        if k not in self._floor:
            with self.clock("scan distance"):
                d = scan_to_mesh_distance(self.scan_points(k), self.true_surface(k), self.faces)
            self._floor[k] = 1e3 * float(d.mean())
        return self._floor[k]

    def probes(self, k: int) -> np.ndarray:
        """(Vb * S, 3) the cubes' points at step k, around the true surface's body vertices."""
        return (self.true_surface(k)[self.body][:, None] + self.offsets).reshape(-1, 3)

    def references(self, steps) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """{k: (true, scan)}: the volume descriptors (Vb,) at each of the steps of the true
        surface (exact, closed) and of the raw scan (winding number >= 1/2); the scans that
        are needed regenerated together (`Dataset.scans`)."""
        frames = {k: self.start + k - 1 for k in steps}
        todo = []
        for k, frame in frames.items():
            key = ("volume", self.motion, frame)
            path = self._reference_path(frame)
            if key not in self.memo and path is not None and path.exists():
                with np.load(path) as f:
                    self.memo[key] = f["true"], f["scan"]
            if key not in self.memo:
                todo.append(k)
        if todo:
            with self.clock("volume (reference)"):
                shape = self.offsets.shape[:2]
                scans = self.dataset.scans(self.subject, self.motion, [frames[k] for k in todo])
                for k, scan in zip(todo, scans, strict=True):
                    points = self.probes(k)
                    inside = inside_closed_mesh(points, self.true_surface(k), self.faces)
                    w = winding_numbers(points, scan.points, scan.faces)
                    true = volume_descriptor(inside.reshape(shape))
                    seen = volume_descriptor((w >= 0.5).reshape(shape))
                    self.memo["volume", self.motion, frames[k]] = true, seen
                    path = self._reference_path(frames[k])
                    if path is not None:
                        path.parent.mkdir(parents=True, exist_ok=True)
                        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
                        np.savez(tmp, true=true, scan=seen)
                        os.replace(tmp, path)
        return {k: self.memo["volume", self.motion, frame] for k, frame in frames.items()}

    def _reference_path(self, frame: int) -> Path | None:
        if self.cache is None:
            return None
        return self.cache / "references" / f"{self.subject}-{self.motion}-{frame}.npz"


def _rollout_record(predictor, truth: _Truth, reach, volume, resolution, soft, code_fit) -> dict:
    """One predictor on one rollout: {"rows": {k: metrics}, "dynamics": `dynamics_stats`},
    lengths in mm, volume errors as `metrics.volume_change_error`."""
    body = torch.from_numpy(truth.body)
    mesh_steps = reach if resolution is not None else ()
    vol = sorted({j for k in reach if k >= 2 for j in (k - 1, k)}) if volume else []
    need = min(DYNAMICS_STEPS, truth.n_steps)
    h, meshes, inside = rollout_predictor(
        predictor, truth.seq, truth.scan_h, truth.start, truth.n_steps, resolution, mesh_steps,
        probes={k: truth.probes(k) for k in vol}, clock=truth.clock,
        heights_steps=set(range(1, need + 1)) | set(reach), code_fit=code_fit,
    )  # fmt: skip
    shape = truth.offsets.shape[:2]
    desc = {k: volume_descriptor(inside[k].reshape(shape)) for k in inside}
    refs = truth.references(vol) if vol else {}
    rows = {}
    for k in reach:
        i = k - 1
        h_true, h_scan = truth.h_true[i], truth.scan_h[truth.start + i]
        ok_true = body & ~missing_heights(h_true)
        ok_scan = body & ~missing_heights(h_scan)
        row = dict.fromkeys(
            ("scan_mm", "floor_mm", "volume_scan", "volume_true", "volume_floor"), math.nan
        )
        row["oracle_mm"] = 1e3 * float((h[i] - h_true).abs()[ok_true].mean())
        row["heights_mm"] = 1e3 * float((h[i] - h_scan).abs()[ok_scan].mean())
        if k in meshes:
            with truth.clock("scan distance"):
                row["scan_mm"] = 1e3 * float(
                    scan_to_mesh_distance(truth.scan_points(k), *meshes[k]).mean()
                )
            row["floor_mm"] = truth.floor_mm(k)
        if k in desc and k - 1 in desc:
            pred = np.stack([desc[k - 1], desc[k]])
            (true0, scan0), (true1, scan1) = refs[k - 1], refs[k]
            true, scan = np.stack([true0, true1]), np.stack([scan0, scan1])
            row["volume_scan"] = float(volume_change_error(scan, pred)[0])
            row["volume_true"] = float(volume_change_error(true, pred)[0])
            row["volume_floor"] = float(volume_change_error(scan, true)[0])
        rows[k] = row
    dynamics = dynamics_stats(h[:need], truth.offsets_true[:need], soft, body)
    return {"rows": rows, "dynamics": dynamics}


def _true_dynamics(truth: _Truth, n: int, soft) -> dict:
    """The true surface's `dynamics_stats` over the first n steps of a rollout."""
    h, offsets = truth.h_true[:n], truth.offsets_true[:n]
    return {"dynamics": dynamics_stats(h, offsets, soft, torch.from_numpy(truth.body))}


def _cached(path: Path | None, compute, *args) -> dict:
    """The record at ``path`` (JSON), else ``compute(*args)`` written there (atomically)."""
    if path is not None and path.exists():
        record = json.loads(path.read_text())
        record["rows"] = {int(k): v for k, v in record.get("rows", {}).items()}
        return record
    record = compute(*args)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        # a name of this process's own: two exports at once may write the same record
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(record))
        os.replace(tmp, path)
    return record


@dataclass
class _Context:
    """What every rollout of one `evaluate` call shares: the predictors and their cache
    keys, the body's vertices, soft regions and cubes, and the settings."""

    dataset: object
    subject: str
    predictors: list
    names: list[str]
    keys: list
    body: torch.Tensor
    soft: torch.Tensor
    offsets: np.ndarray
    need: int
    volume: bool
    resolution: int | None
    folder: Path | None
    code_fit: dict | None = None
    memo: dict = field(default_factory=dict)

    def paths(self, job: str) -> list[Path | None]:
        """The cache files of one rollout: the true surface's, then each predictor's."""
        if self.folder is None:
            return [None] * (1 + len(self.names))
        return [self.folder / key / job for key in ("true_surface", *self.keys)]


def _evaluate_rollout(ctx: _Context, motion: str, start: int, n_steps: int, reach) -> tuple:
    """One rollout, every predictor: (true surface's record, [each predictor's record],
    {stage: [wall, CPU]} of what it computed)."""
    clock = _Clock()
    truth = _Truth(ctx.dataset, ctx.subject, motion, start, n_steps, ctx.body.numpy(),
                   ctx.offsets, clock, ctx.folder, ctx.memo)  # fmt: skip
    paths = ctx.paths(f"{motion}-{start}-{n_steps}.json")
    with _search_charged(clock):
        true = _cached(paths[0], _true_dynamics, truth, min(ctx.need, n_steps), ctx.soft)
        records = [
            _cached(
                path,
                _rollout_record,
                p,
                truth,
                reach,
                ctx.volume,
                ctx.resolution,
                ctx.soft,
                ctx.code_fit,
            )  # fmt: skip
            for p, path in zip(ctx.predictors, paths[1:], strict=True)
        ]
    return true, records, clock.seconds


_WORKER: _Context | None = None  # a worker process's context (`_start_worker`)


def _start_worker(state: dict, threads: int) -> None:
    """A worker of `evaluate`'s pool: its own dataset (opened, not pickled) and context."""
    global _WORKER
    from data_synth.dataset import Dataset

    torch.set_num_threads(threads)
    preset, root, sequences = state.pop("dataset")
    state["predictors"] = [_restored(p) for p in state["predictors"]]
    dataset = Dataset(preset, root, False, check_hashes=False, sequences=sequences)
    _WORKER = _Context(dataset=dataset, **state)


def _portable(predictor):
    """A predictor as a worker process can receive it: a `Reference` as it is, a learned
    model as (config, template, weights), since weight-normalised modules do not pickle."""
    if isinstance(predictor, Reference):
        return predictor
    # (G-embed's and L-embed's training codes are not needed to predict)
    state = {k: v.detach().cpu() for k, v in predictor.state_dict().items() if k != "latents"}
    return predictor.config, predictor.template, state


def _restored(portable):
    """The predictor `_portable` made portable, in eval mode on the CPU."""
    if isinstance(portable, Reference):
        return portable
    from minimal_autoavatar.train import build_model

    config, template, state = portable
    model = build_model(config, template)
    model.load_state_dict(state)
    return model.eval()


def _worker_rollout(*job) -> tuple:
    return _evaluate_rollout(_WORKER, *job)


@contextmanager
def _search_charged(clock: _Clock):
    """While open, the learned models' observer-point search (`model.signed_heights`)
    charges ``clock``'s "heights search" stage, so the rollout code knows nothing of timing."""
    original = model_module.signed_heights

    def timed(*args, **kwargs):
        with clock("heights search"):
            return original(*args, **kwargs)

    model_module.signed_heights = timed
    try:
        yield
    finally:
        model_module.signed_heights = original


def rollout_plan(
    clips: dict, subject: str, splits, steps, every: int = 20, max_rollouts: int | None = None
) -> list[tuple[str, str, int, int, list[int]]]:
    """The rollouts `evaluate` runs (its arguments; clips: ``Dataset.splits``, or
    `data_synth.dataset.splits` of a preset's config, before its data exists): a list of
    (split, motion, start, n_steps, the steps of ``steps`` it reaches)."""
    steps = tuple(sorted(steps))
    need = min(DYNAMICS_STEPS, steps[-1])
    rollouts = []
    for split in splits:
        own = [c for c in clips[split] if c.subject == subject]
        starts = [(c, a) for c in own for a in rollout_starts(c.start, c.stop, need, every)]
        starts = starts[:max_rollouts] if max_rollouts is not None else starts
        if not starts:
            raise ValueError(f"no rollout of {need} steps fits in the {split} clips of {subject}.")
        for clip, a in starts:
            n_steps = min(steps[-1], clip.stop - a)
            rollouts.append((split, clip.motion, a, n_steps, [k for k in steps if k <= n_steps]))
    return rollouts


def evaluate(
    predictors,
    dataset,
    subject: str,
    splits=("interpolation", "extrapolation"),
    steps=STEPS,
    every: int = 20,
    resolution: int | None = 128,
    max_rollouts: int | None = None,
    progress: bool = False,
    volume: bool = True,
    cache: str | Path | None = None,
    jobs: int = 1,
    code_fit: dict | None = None,
) -> Evaluation:
    """All ``predictors`` on the same rollouts of ``subject``'s evaluation clips.

    predictors: `Reference` and `AutoAvatar` objects (names from `predictor_name`, unique).
    A rollout starts every ``every`` frames of each clip (from its ``every``-th frame) as long
    as DYNAMICS_STEPS (or max(steps), if fewer) steps fit, and runs max(steps) steps or to
    the clip's end; the error after k steps averages the rollouts that reach k.
    resolution: of the learned models' meshes; None skips the meshes (scan_mm and floor_mm
    are NaN, a few times faster). volume: the volume change after k >= 2 steps (False: NaN).
    max_rollouts: per split, for a quick check. cache: a folder where each predictor's
    record of each rollout is kept, keyed by `predictor_key`, `evaluation_version`, the
    dataset and these arguments: a second call computes only what is missing (a model that
    changed, a run that was interrupted). jobs: rollouts evaluated at once, each in its own
    process with 1/jobs of the torch threads (the results do not depend on it beyond float
    rounding; 1: all in this process). code_fit: G-embed's and L-embed's fit of each
    rollout's history codes (`rollout_predictor`; needed only when they are among the
    predictors, part of their cache key). Returns an `Evaluation`, its ``seconds`` by stage
    summed over the processes.
    """
    names = [predictor_name(p) for p in predictors]
    if any(isinstance(p, EmbeddingAvatar) for p in predictors):
        _code_fit(code_fit)
    if len(set(names)) != len(names):
        raise ValueError(f"predictors must have distinct names, got {names}.")
    steps = tuple(sorted(steps))
    if not steps or steps[0] < 1:
        raise ValueError(f"steps must be positive rollout lengths, got {steps}.")
    if not (isinstance(jobs, int) and jobs >= 1):
        raise ValueError(f"jobs must be a whole number of processes >= 1, got {jobs!r}.")
    tpl = dataset.template(subject)
    body = ~tpl.part_mask(*FROZEN_PARTS)
    soft = (tpl.soft_regions.max(1).values > 0.5) & body
    need = min(DYNAMICS_STEPS, steps[-1])
    folder = None
    if cache is not None:
        settings = repr((dataset.manifest_hash, subject, steps, resolution, volume))
        digest = hashlib.sha256(f"{settings} {evaluation_version()}".encode()).hexdigest()[:16]
        folder = Path(cache) / digest
    ctx = _Context(
        dataset, subject, list(predictors), names,
        # each model's weights hashed once, not once per rollout
        [predictor_key(p, code_fit) for p in predictors] if folder is not None
        else [None] * len(names),
        body, soft, cube_offsets(tpl.num_verts)[body.numpy()], need, volume, resolution, folder,
        code_fit,
    )  # fmt: skip
    rollouts = rollout_plan(dataset.splits, subject, splits, steps, every, max_rollouts)
    done = _run_rollouts(ctx, rollouts, jobs, progress)
    seconds = {s: [0.0, 0.0] for s in STAGES}
    result = Evaluation()
    for split in splits:
        acc = {(n, k): [] for n in names for k in steps}
        dyn = {n: [] for n in [*names, "true surface"]}
        for job, (true, records, spent) in zip(rollouts, done, strict=True):
            if job[0] != split:
                continue
            for s, (w, c) in spent.items():
                seconds[s][0] += w
                seconds[s][1] += c
            dyn["true surface"].append(true["dynamics"])
            for name, record in zip(names, records, strict=True):
                dyn[name].append(record["dynamics"])
                for k in job[4]:
                    acc[name, k].append(record["rows"][k])
        for name in names:
            for k in steps:
                rows = acc[name, k]
                if rows:
                    result.steps.append(
                        {"predictor": name, "split": split, "k": k, "n": len(rows)}
                        | {m: float(np.mean([float(r[m]) for r in rows])) for m in rows[0]}
                    )
        for name, rows in dyn.items():
            result.dynamics.append(
                {"predictor": name, "split": split, "n": len(rows)}
                | {m: _nanmean([r[m] for r in rows]) for m in rows[0]}
            )
    result.seconds = {s: tuple(v) for s, v in seconds.items()}
    return result


def _run_rollouts(ctx: _Context, rollouts: list, jobs: int, progress: bool) -> list:
    """`_evaluate_rollout` of each rollout, in order: those already cached (or all, with
    jobs = 1) in this process, the others spread over ``jobs`` worker processes."""
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(rollouts), desc="rollouts")
    done: list = [None] * len(rollouts)
    todo = []
    for i, (_, motion, a, n_steps, reach) in enumerate(rollouts):
        paths = ctx.paths(f"{motion}-{a}-{n_steps}.json")
        if jobs == 1 or all(p is not None and p.exists() for p in paths):
            done[i] = _evaluate_rollout(ctx, motion, a, n_steps, reach)
            if bar is not None:
                bar.update()
        else:
            todo.append(i)
    if todo:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        state = {f.name: getattr(ctx, f.name) for f in fields(_Context) if f.name != "memo"}
        d = ctx.dataset
        state["dataset"] = (d.preset, d.root, d.sequences)  # opened by each worker
        state["predictors"] = [_portable(p) for p in ctx.predictors]
        threads = max(1, torch.get_num_threads() // jobs)
        with ProcessPoolExecutor(
            min(jobs, len(todo)), multiprocessing.get_context("spawn"),
            initializer=_start_worker, initargs=(state, threads),
        ) as pool:  # fmt: skip
            futures = {pool.submit(_worker_rollout, *rollouts[i][1:]): i for i in todo}
            for future in as_completed(futures):
                done[futures[future]] = future.result()
                if bar is not None:
                    bar.update()
    if bar is not None:
        bar.close()
    return done
