"""Checks for notebook 07, the baselines and Table 1.

The two answers are a configuration and a list of names, not tensors: the harness's
comparison would print two long reprs, so these checks compare field by field (7.1) and
name by name (7.2) and say which fields, or which predictors, differ.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from ._harness import Case, run_cases

__all__ = ["check_full_model_inputs", "check_ranking"]

# (message, expected, got) of a disagreement, or None when the answer is right
Difference = tuple[str, str, str] | None


def _short(x, limit: int = 160) -> str:
    text = repr(x)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ------------------------------------------------------------------ 7.1 full_model_inputs


def _reference_full_model_inputs(pose_dpose):
    encoder = dataclasses.replace(pose_dpose.encoder, with_heights=True)
    return dataclasses.replace(
        pose_dpose, encoder=encoder, feed_back_prior=pose_dpose.predict_change
    )


def _fields(d: dict, prefix: str = "") -> dict:
    """The fields of a nested ``dataclasses.asdict``, named ``encoder.history`` and so on."""
    out = {}
    for key, value in d.items():
        if isinstance(value, dict):
            out.update(_fields(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _compare_configs(got, want) -> Difference:
    from minimal_autoavatar.model import ModelConfig

    if not isinstance(got, ModelConfig):
        return (
            f"expected a ModelConfig, got {type(got).__name__}",
            f"ModelConfig(encoder=..., decoder=..., predict_change={want.predict_change}, "
            f"fill_holes={want.fill_holes}, feed_back_prior={want.feed_back_prior})",
            _short(got),
        )
    g, w = _fields(dataclasses.asdict(got)), _fields(dataclasses.asdict(want))
    missing = object()
    differ = [k for k in w if g.get(k, missing) != w[k] or type(g.get(k)) is not type(w[k])]
    if not differ:
        return None
    s = "" if len(differ) == 1 else "s"
    return (
        f"{len(differ)} field{s} of the ModelConfig differ{'' if s else 's'}: {', '.join(differ)}",
        ", ".join(f"{k}={w[k]!r}" for k in differ),
        ", ".join(f"{k}={g.get(k, '(absent)')!r}" for k in differ),
    )


def _pose_dpose(size: str = "tutorial", **kwargs):
    from minimal_autoavatar.model import model_config

    return model_config("Pose+dPose", size, **kwargs)


def check_full_model_inputs(func) -> None:
    """Exercise 7.1: the ModelConfig of the full model from that of Pose+dPose, the same
    recipe with the paper's inputs."""
    from minimal_autoavatar.train import CONFIGS

    cases = [
        Case("the shipped tutorial Pose+dPose (CONFIGS['tutorial_pose_dpose'].model)",
             (CONFIGS["tutorial_pose_dpose"].model,)),
        Case("the paper-size Pose+dPose, no departure (nothing to feed back)",
             (_pose_dpose("paper"),)),
        Case("a tutorial Pose+dPose with a history of 5 frames, predict_change and fill_holes",
             (_pose_dpose(predict_change=True, fill_holes=True, history=5),)),
        Case("a 64 x 64 UV map and fill_holes, but no predict_change",
             (_pose_dpose(fill_holes=True, uv_resolution=64),)),
        Case("predict_change, but not fill_holes", (_pose_dpose(predict_change=True),)),
    ]  # fmt: skip
    run_cases(
        "Exercise 7.1 (full_model_inputs)",
        func,
        _reference_full_model_inputs,
        cases,
        compare=_compare_configs,
        hint="the full model adds the heights to Pose+dPose's inputs (encoder with_heights=True, "
        "their derivatives kept) and, where it predicts a change of the heights, feeds back "
        "its prior heights (feed_back_prior=predict_change); every size, the history and the "
        "other departures stay those of the input: dataclasses.replace, not a fresh config.",
    )


check_full_model_inputs.reference = _reference_full_model_inputs  # `yours_or_reference`


# ------------------------------------------------------------------ 7.2 ranking


def _reference_ranking(rows, split, k, metric="scan_mm"):
    kept = (r for r in rows if r["split"] == split and r["k"] == k and not math.isnan(r[metric]))
    return [r["predictor"] for r in sorted(kept, key=lambda r: r[metric])]


def _names(names: Sequence[str]) -> str:
    return "[" + ", ".join(repr(n) for n in names) + "]" + ("" if names else " (none)")


def _compare_names(got, want) -> Difference:
    if not isinstance(got, list | tuple):
        return (f"expected a list of predictor names, got {type(got).__name__}", _names(want),
                _short(got))  # fmt: skip
    odd = [x for x in got if not isinstance(x, str)]
    if odd:
        return (
            f"expected a list of predictor names (str), got a {type(got).__name__} of "
            f"{type(odd[0]).__name__}",
            _names(want),
            _short(list(got)),
        )
    got = list(got)
    if got == want:
        return None
    extra = [n for n in got if n not in want]
    missing = [n for n in want if n not in got]
    if len(got) != len(want) or extra or missing:
        parts = []
        if extra:
            parts.append("should not be there: " + ", ".join(map(repr, extra)))
        if missing:
            parts.append("missing: " + ", ".join(map(repr, missing)))
        if not parts:
            parts.append("some names more than once")
        msg = f"expected {len(want)} predictors, got {len(got)} ({'; '.join(parts)})"
    else:
        i = next(i for i, (g, w) in enumerate(zip(got, want, strict=True)) if g != w)
        msg = f"the order differs from place {i + 1} on: expected {want[i]!r} there, got {got[i]!r}"
    return msg, _names(want), _names(got)


_PREDICTORS = ("Template", "Hold", "Pose", "Pose+dPose", "PoseTCN", "G-embed", "L-embed",
              "Ours (paper inputs)", "Ours")  # fmt: skip
_SPLITS = ("interpolation", "extrapolation")
_STEPS = (1, 2, 4, 8)


def _rows() -> list[dict]:
    """Made-up `Evaluation.steps` rows: random errors, a row missing here and there, NaN
    where a metric was not measured, and a tie."""
    rng = np.random.default_rng(7)
    nan = math.nan
    rows = []
    for split in _SPLITS:
        for name in _PREDICTORS:
            for k in _STEPS:
                if (name, k) == ("L-embed", 8) or (name, split, k) == (
                    "Ours (paper inputs)",
                    "extrapolation",
                    4,
                ):
                    continue  # not evaluated at that length
                floor = float(rng.uniform(0.5, 1.0))
                rows.append(
                    {
                        "predictor": name, "split": split, "k": k, "n": int(rng.integers(4, 12)),
                        "scan_mm": float(rng.uniform(1.5, 8.0)), "floor_mm": floor,
                        # the oracle needs a network's heights: none for Template and Hold
                        "oracle_mm": nan if name in ("Template", "Hold")
                        else float(rng.uniform(1.0, 6.0)),
                        "heights_mm": float(rng.uniform(1.0, 9.0)),
                        # a volume change needs two frames: none after one step
                        "volume_scan": nan if k == 1 else float(rng.uniform(0.0, 0.01)),
                        "volume_true": nan if k == 1 else float(rng.uniform(0.0, 0.01)),
                        "volume_floor": nan if k == 1 else float(rng.uniform(0.0, 0.002)),
                    }
                )  # fmt: skip
    at = {(r["predictor"], r["split"], r["k"]): r for r in rows}
    at["Template", "interpolation", 2]["scan_mm"] = nan  # not measured
    at["Hold", "extrapolation", 2]["volume_scan"] = nan
    # a tie, Pose+dPose's row before G-embed's (whose name sorts first)
    at["Pose+dPose", "extrapolation", 4]["scan_mm"] = at["G-embed", "extrapolation", 4]["scan_mm"]
    at["Ours", "interpolation", 4]["oracle_mm"] = at["PoseTCN", "interpolation", 4]["oracle_mm"]
    return rows


def check_ranking(func) -> None:
    """Exercise 7.2: the predictors of one split and rollout length, best first by a metric."""
    rows = _rows()
    cases = [
        Case("interpolation, 1 step, scan_mm (the default metric)", (rows, "interpolation", 1)),
        Case("interpolation, 2 steps: Template's scan_mm is NaN (not measured)",
             (rows, "interpolation", 2)),
        Case("extrapolation, 4 steps: Pose+dPose and G-embed tie, Ours (paper inputs) has no "
             "row", (rows, "extrapolation", 4)),
        Case("extrapolation, 8 steps: L-embed has no row", (rows, "extrapolation", 8)),
        Case("volume_scan after 1 step: NaN in every row (a change needs two frames)",
             (rows, "interpolation", 1, "volume_scan")),
        Case("volume_scan, extrapolation, 2 steps (NaN for Hold)",
             (rows, "extrapolation", 2, "volume_scan")),
        Case("oracle_mm, interpolation, 4 steps: NaN for Template and Hold, Ours and PoseTCN "
             "tie", (rows, "interpolation", 4, "oracle_mm")),
        Case("the same rows in reverse order, extrapolation, 4 steps: the tie the other way",
             (rows[::-1], "extrapolation", 4)),
        Case("arguments by name, heights_mm", (),
             dict(rows=rows, split="extrapolation", k=1, metric="heights_mm")),
        Case("16 steps: no row that long", (rows, "interpolation", 16)),
    ]  # fmt: skip
    run_cases(
        "Exercise 7.2 (ranking)",
        func,
        _reference_ranking,
        cases,
        compare=_compare_names,
        hint="keep the rows of that split and that k whose metric is not NaN (math.isnan), "
        "sort them by row[metric], lowest first, with a key on the value alone (Python's sort "
        "is stable: a tie keeps the rows' order), and return the predictor names.",
    )


check_ranking.reference = _reference_ranking  # `yours_or_reference`
