"""Every predictor side by side, by the same code: the learned models and what needs no learning.

A learned model is only worth teaching if it beats what needs no learning. This module
evaluates, on the same rollouts (the paper's protocol, `metrics.rollout_starts`) and with the
same metrics:

* ``Template``: the fitted template posed at p_{t+1}, h = 0 (what a body model alone gives);
* ``Hold``: the template posed at p_{t+1} and displaced along its normals by the last observed
  heights, the missing ones filled from their neighbours (`encoding.fill_missing_heights`):
  the simplest autoregressive model, whose state never changes;
* the pose-only models of Table 1, ``Pose`` and ``Pose+dPose`` (each frame from its poses);
* the full model (``Ours``), rolled out on its own heights.

Each predictor gives, at every step of a rollout, heights (V,) and a mesh: marching cubes on
the predicted SDF for the learned models, the displaced template for the two references.
Per step k the metrics are

* ``scan_mm``: the paper's scan-to-prediction distance (`metrics.scan_to_mesh_distance`), with
  ``floor_mm``, the same distance to the *true* surface (the noise floor of the scan);
* ``oracle_mm``: mean |h - h_true| over the body (head, hands and feet left out), h_true the
  heights of the fitted template on the *true* surface: an error no real dataset can give;
* ``heights_mm``: mean |h - h_scan| on the same vertices where the scan's heights were found.

and per rollout, over its first 8 steps (`dynamics_stats`, on the vertices whose heights are
found in all 8 frames): ``corr``, on the soft regions, the correlation of the frame-to-frame
changes of the predicted heights with those of the true soft-tissue offsets; ``wobble_mm``,
the median over the body's vertices of the mean |second difference| of the heights;
``flips``, the fraction of consecutive changes that flip sign (median over the vertices).
The same three for the true surface's heights are the reference.

Command line: ``python -m minimal_autoavatar evaluate`` (the shipped models; ``--out`` for
the Markdown and CSV tables; fast mode: fewer rollouts, coarser meshes).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from data_synth.body import pose_template
from minimal_autoavatar.encoding import fill_missing_heights, missing_heights
from minimal_autoavatar.metrics import (
    rollout_starts,
    scan_points_near_body,
    scan_to_mesh_distance,
)
from minimal_autoavatar.model import FROZEN_PARTS, AutoAvatar
from minimal_autoavatar.observer import signed_heights_from_mesh
from minimal_autoavatar.rollout import predicted_mesh, rollout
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
    "Evaluation",
    "evaluate",
]

STEPS = (1, 2, 4, 8, 30)  # rollout lengths reported (the paper's Table 1 uses 1 .. 30)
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
    """The name a predictor has in the tables: Template, Hold, Pose, Pose+dPose or Ours."""
    if isinstance(predictor, Reference):
        return predictor.kind.capitalize()
    return predictor.config.variant


def rollout_predictor(
    predictor,
    seq,
    scan_h: torch.Tensor,
    start: int,
    n_steps: int,
    resolution: int | None,
    mesh_steps=(),
) -> tuple[torch.Tensor, dict[int, tuple[np.ndarray, np.ndarray]]]:
    """Frames start .. start + n_steps - 1 of ``seq`` predicted from the ground-truth heights
    of the frames before ``start`` alone.

    scan_h: (N, V) the sequence's heights on the raw scans (`targets.scan_heights`).

    predictor: a `Reference` or an `AutoAvatar` (pose-only models predict every frame from
    its poses; the full model rolls out on its own heights, features of FROZEN_PARTS frozen).
    mesh_steps: the steps k (1-based) whose mesh to return, at ``resolution``.
    Returns (heights (n_steps, V), {k: (verts, faces)}).
    """
    q, t = seq.fit_quats, seq.fit_trans
    heights, meshes = [], {}
    if isinstance(predictor, Reference):
        tpl = predictor.template
        if predictor.kind == "hold":
            h = fill_missing_heights(scan_h[start - 1], tpl.faces)
        else:
            h = torch.zeros(tpl.num_verts)
        for k in range(1, n_steps + 1):
            heights.append(h)
            if k in mesh_steps:
                v, n = pose_template(tpl, q[start + k - 1], t[start + k - 1])
                meshes[k] = ((v + h[:, None] * n).numpy(), tpl.faces.numpy())
        return torch.stack(heights), meshes
    model: AutoAvatar = predictor
    if model.uses_heights:  # the autoregression: the model's own heights after the first step

        def keep(frame, pred, _h):
            if frame - start + 1 in mesh_steps:
                meshes[frame - start + 1] = predicted_mesh(pred, resolution)

        T = model.history
        result = rollout(model, q, t, start, n_steps, scan_h[start - T : start], callback=keep)
        return result.heights, meshes
    T = model.history
    with torch.no_grad():
        for k in range(1, n_steps + 1):
            a = start + k - 1
            pred = model.predict(None, q[a - T : a + 1], t[a - T : a + 1])
            heights.append(model.heights_from_prediction(pred).cpu())
            if k in mesh_steps:
                meshes[k] = predicted_mesh(pred, resolution)
    return torch.stack(heights), meshes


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


@dataclass
class Evaluation:
    """The tables of `evaluate`: ``steps`` rows (predictor, split, k, n, scan_mm, floor_mm,
    oracle_mm, heights_mm) and ``dynamics`` rows (predictor, split, n, corr, wobble_mm,
    flips), the true surface's dynamics under the predictor name "true surface"."""

    steps: list[dict] = field(default_factory=list)
    dynamics: list[dict] = field(default_factory=list)

    def value(self, predictor: str, split: str, k: int, metric: str = "scan_mm") -> float:
        for r in self.steps:
            if (r["predictor"], r["split"], r["k"]) == (predictor, split, k):
                return r[metric]
        raise KeyError(f"no row for {predictor} / {split} / {k} steps.")

    def markdown(self) -> str:
        lines = [
            "| predictor | split | steps | rollouts | scan to prediction (mm) | noise floor (mm) "
            "| heights vs true surface (mm) | heights vs scan (mm) |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for r in self.steps:
            lines.append(
                f"| {r['predictor']} | {r['split']} | {r['k']} | {r['n']} | {r['scan_mm']:.2f} "
                f"| {r['floor_mm']:.2f} | {r['oracle_mm']:.2f} | {r['heights_mm']:.2f} |"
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
            corr = "-" if math.isnan(r["corr"]) else f"{r['corr']:.2f}"
            lines.append(
                f"| {r['predictor']} | {r['split']} | {r['n']} | {corr} | {r['wobble_mm']:.2f} "
                f"| {100 * r['flips']:.0f} % |"
            )
        return "\n".join(lines) + "\n"

    def tables(self) -> str:
        """The report's Markdown: per split, one row per predictor and one column per
        rollout length, "scan to prediction (heights vs true surface)" in mm, the lowest
        scan distance of a column in bold, then the noise floor (the true surface's scan
        distance) and the rollouts averaged; then the dynamics table of `markdown`."""
        out = []
        for split in dict.fromkeys(r["split"] for r in self.steps):
            rows = [r for r in self.steps if r["split"] == split]
            names = list(dict.fromkeys(r["predictor"] for r in rows))
            ks = sorted({r["k"] for r in rows})
            cell = {(r["predictor"], r["k"]): r for r in rows}
            best = {
                k: min((cell[n, k]["scan_mm"] for n in names if (n, k) in cell), default=None)
                for k in ks
            }
            out += [
                f"| {split} | " + " | ".join(f"{k} step{'s' * (k > 1)}" for k in ks) + " |",
                "| --- |" + " --- |" * len(ks),
            ]
            for n in names:
                cells = []
                for k in ks:
                    r = cell.get((n, k))
                    text = "-" if r is None else f"{r['scan_mm']:.2f} ({r['oracle_mm']:.2f})"
                    cells.append(
                        f"**{text}**" if r is not None and r["scan_mm"] == best[k] else text
                    )
                out.append(f"| {n} | " + " | ".join(cells) + " |")
            first = names[0]
            out.append("| noise floor | " + " | ".join(
                f"{cell[first, k]['floor_mm']:.2f}" for k in ks) + " |")  # fmt: skip
            out.append("| rollouts | " + " | ".join(str(cell[first, k]["n"]) for k in ks) + " |")
            out.append("")
        dynamics = self.markdown().split("\n\n", 1)[1]
        return "\n".join(out) + "\n" + dynamics

    def write(self, out: Path) -> list[Path]:
        """evaluation.md, steps.csv and dynamics.csv in ``out``; returns their paths."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        paths = [out / "evaluation.md", out / "steps.csv", out / "dynamics.csv"]
        tmp = paths[0].with_suffix(".md.tmp")
        tmp.write_text(self.markdown())
        tmp.replace(paths[0])
        for path, rows in zip(paths[1:], (self.steps, self.dynamics), strict=True):
            tmp = path.with_suffix(".csv.tmp")
            with tmp.open("w", newline="") as f:
                writer = csv.DictWriter(f, list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)
            tmp.replace(path)
        return paths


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
) -> Evaluation:
    """All ``predictors`` on the same rollouts of ``subject``'s evaluation clips.

    predictors: `Reference` and `AutoAvatar` objects (names from `predictor_name`, unique).
    A rollout starts every ``every`` frames of each clip (from its ``every``-th frame) as long
    as DYNAMICS_STEPS (or max(steps), if fewer) steps fit, and runs max(steps) steps or to
    the clip's end; the error after k steps averages the rollouts that reach k.
    resolution: of the learned models' meshes; None skips the meshes (heights only: scan_mm
    and floor_mm are NaN, a few times faster). max_rollouts: per split, for a quick check.
    Returns an `Evaluation`.
    """
    names = [predictor_name(p) for p in predictors]
    if len(set(names)) != len(names):
        raise ValueError(f"predictors must have distinct names, got {names}.")
    steps = tuple(sorted(steps))
    if not steps or steps[0] < 1:
        raise ValueError(f"steps must be positive rollout lengths, got {steps}.")
    tpl = dataset.template(subject)
    body = ~tpl.part_mask(*FROZEN_PARTS)
    soft = (tpl.soft_regions.max(1).values > 0.5) & body
    faces = tpl.faces.numpy()
    need = min(DYNAMICS_STEPS, steps[-1])
    result = Evaluation()
    for split in splits:
        clips = [c for c in dataset.splits[split] if c.subject == subject]
        jobs = [(c, a) for c in clips for a in rollout_starts(c.start, c.stop, need, every)]
        jobs = jobs[:max_rollouts] if max_rollouts is not None else jobs
        if not jobs:
            raise ValueError(f"no rollout of {need} steps fits in the {split} clips of {subject}.")
        acc = {(n, k): [] for n in names for k in steps}
        dyn = {n: [] for n in [*names, "true surface"]}
        if progress:
            from tqdm.auto import tqdm

            jobs = tqdm(jobs, desc=f"{split} rollouts")
        for clip, a in jobs:
            seq = dataset.sequence(subject, clip.motion)
            scan_h = scan_heights(dataset, subject, clip.motion)
            n_steps = min(steps[-1], clip.stop - a)
            frames = list(range(a, a + n_steps))
            h_true = true_heights(dataset, subject, clip.motion, frames)
            h_scan = scan_h[frames]
            true_mesh = dataset.true_surface(subject, clip.motion)
            fit = dataset.fitted_body(subject, clip.motion)[0]
            offsets = dataset.oracle(subject, clip.motion).dynamic_offsets[frames]
            reach = [k for k in steps if k <= n_steps]
            dyn["true surface"].append(dynamics_stats(h_true[:need], offsets[:need], soft, body))
            for name, p in zip(names, predictors, strict=True):
                mesh_steps = reach if resolution is not None else ()
                h, meshes = rollout_predictor(p, seq, scan_h, a, n_steps, resolution, mesh_steps)
                dyn[name].append(dynamics_stats(h[:need], offsets[:need], soft, body))
                for k in reach:
                    i, frame = k - 1, a + k - 1
                    ok_true = body & ~missing_heights(h_true[i])
                    ok_scan = body & ~missing_heights(h_scan[i])
                    row = {"scan_mm": math.nan, "floor_mm": math.nan}
                    if k in meshes:
                        pts = scan_points_near_body(seq.scan_points[frame].numpy(), fit[frame])
                        row["scan_mm"] = scan_to_mesh_distance(pts, *meshes[k]).mean()
                        true_frame = true_mesh[frame].numpy()
                        row["floor_mm"] = scan_to_mesh_distance(pts, true_frame, faces).mean()
                    row["oracle_mm"] = (h[i] - h_true[i]).abs()[ok_true].mean()
                    row["heights_mm"] = (h[i] - h_scan[i]).abs()[ok_scan].mean()
                    acc[name, k].append(row)
        for name in names:
            for k in steps:
                rows = acc[name, k]
                if rows:
                    result.steps.append(
                        {"predictor": name, "split": split, "k": k, "n": len(rows)}
                        | {m: 1e3 * float(np.mean([float(r[m]) for r in rows])) for m in rows[0]}
                    )
        for name, rows in dyn.items():
            result.dynamics.append(
                {"predictor": name, "split": split, "n": len(rows)}
                | {m: _nanmean([r[m] for r in rows]) for m in rows[0]}
            )
    return result
