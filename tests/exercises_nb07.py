"""Reference solution and plausible mistakes for the checks of notebook 07 (merged into
tests/test_exercises.py)."""

from __future__ import annotations

import dataclasses
import math

from minimal_autoavatar.model import model_config
from minimal_autoavatar.train import CONFIGS


def _full_model_inputs(pose_dpose):
    encoder = dataclasses.replace(pose_dpose.encoder, with_heights=True)
    return dataclasses.replace(
        pose_dpose, encoder=encoder, feed_back_prior=pose_dpose.predict_change
    )


# the full model of the tutorial's Table 1 is the Pose+dPose recipe with the paper's inputs
assert (
    _full_model_inputs(CONFIGS["tutorial_pose_dpose"].model)
    == CONFIGS["tutorial_paper_inputs"].model
), "CONFIGS['tutorial_paper_inputs'] is no longer tutorial_pose_dpose with the paper's inputs"


def _heights_only(pose_dpose):  # feed_back_prior forgotten
    encoder = dataclasses.replace(pose_dpose.encoder, with_heights=True)
    return dataclasses.replace(pose_dpose, encoder=encoder)


def _always_feed_back(pose_dpose):  # raises without predict_change (the paper-size case)
    encoder = dataclasses.replace(pose_dpose.encoder, with_heights=True)
    return dataclasses.replace(pose_dpose, encoder=encoder, feed_back_prior=True)


def _no_height_derivatives(pose_dpose):  # the heights without {g(dH_k)}
    encoder = dataclasses.replace(
        pose_dpose.encoder, with_heights=True, with_height_derivatives=False
    )
    return dataclasses.replace(
        pose_dpose, encoder=encoder, feed_back_prior=pose_dpose.predict_change
    )


def _fresh_ours(pose_dpose):  # the input ignored: no departures, the tutorial's sizes
    return model_config("Ours", "tutorial")


def _fresh_ours_with_departures(pose_dpose):  # departures kept, sizes and history lost
    p = pose_dpose.predict_change
    return model_config("Ours", "tutorial", predict_change=p, fill_holes=pose_dpose.fill_holes,
                        feed_back_prior=p)  # fmt: skip


def _tutorial_inputs(pose_dpose):  # the tutorial's own inputs, not the paper's
    encoder = dataclasses.replace(
        pose_dpose.encoder,
        with_heights=True,
        history=12,
        pose_history=3,
        with_skin_acceleration=True,
    )
    return dataclasses.replace(
        pose_dpose, encoder=encoder, feed_back_prior=pose_dpose.predict_change
    )


def _no_pose_derivatives(pose_dpose):  # the heights in place of the pose derivatives
    encoder = dataclasses.replace(
        pose_dpose.encoder, with_heights=True, with_pose_derivatives=False
    )
    return dataclasses.replace(
        pose_dpose, encoder=encoder, feed_back_prior=pose_dpose.predict_change
    )


def _encoder_only(pose_dpose):  # the encoder's config, not the model's
    return dataclasses.replace(pose_dpose.encoder, with_heights=True)


def _feed_back_if_fill_holes(pose_dpose):  # the departures confused
    encoder = dataclasses.replace(pose_dpose.encoder, with_heights=True)
    return dataclasses.replace(pose_dpose, encoder=encoder, feed_back_prior=pose_dpose.fill_holes)


CASES = {
    "check_full_model_inputs": (
        _full_model_inputs,
        [_heights_only, _always_feed_back, _no_height_derivatives, _fresh_ours,
         _fresh_ours_with_departures, _tutorial_inputs, _no_pose_derivatives, _encoder_only,
         _feed_back_if_fill_holes],
    ),
}  # fmt: skip


def _kept(rows, split, k, metric):
    return [r for r in rows if r["split"] == split and r["k"] == k and not math.isnan(r[metric])]


def _ranking(rows, split, k, metric="scan_mm"):
    return [r["predictor"] for r in sorted(_kept(rows, split, k, metric), key=lambda r: r[metric])]


def _highest_first(rows, split, k, metric="scan_mm"):
    kept = sorted(_kept(rows, split, k, metric), key=lambda r: r[metric], reverse=True)
    return [r["predictor"] for r in kept]


def _nan_kept(rows, split, k, metric="scan_mm"):  # NaN compares False: it lands anywhere
    kept = [r for r in rows if r["split"] == split and r["k"] == k]
    return [r["predictor"] for r in sorted(kept, key=lambda r: r[metric])]


def _split_ignored(rows, split, k, metric="scan_mm"):
    kept = [r for r in rows if r["k"] == k and not math.isnan(r[metric])]
    return [r["predictor"] for r in sorted(kept, key=lambda r: r[metric])]


def _k_ignored(rows, split, k, metric="scan_mm"):
    kept = [r for r in rows if r["split"] == split and not math.isnan(r[metric])]
    return [r["predictor"] for r in sorted(kept, key=lambda r: r[metric])]


def _metric_ignored(rows, split, k, metric="scan_mm"):  # always scan_mm
    return _ranking(rows, split, k)


def _ties_by_name(rows, split, k, metric="scan_mm"):
    kept = sorted(_kept(rows, split, k, metric), key=lambda r: (r[metric], r["predictor"]))
    return [r["predictor"] for r in kept]


def _ties_in_table_order(rows, split, k, metric="scan_mm"):  # Table 1's order, not the rows'
    order = ["Template", "Hold", "Pose", "Pose+dPose", "PoseTCN", "G-embed", "L-embed",
             "Ours (paper inputs)", "Ours"]  # fmt: skip
    kept = sorted(
        _kept(rows, split, k, metric), key=lambda r: (r[metric], order.index(r["predictor"]))
    )
    return [r["predictor"] for r in kept]


def _rows_returned(rows, split, k, metric="scan_mm"):  # the rows, not their names
    return sorted(_kept(rows, split, k, metric), key=lambda r: r[metric])


def _nan_of_scan_only(rows, split, k, metric="scan_mm"):  # NaN looked for in scan_mm alone
    kept = [r for r in rows if r["split"] == split and r["k"] == k and not math.isnan(r["scan_mm"])]
    return [r["predictor"] for r in sorted(kept, key=lambda r: r[metric])]


CASES["check_ranking"] = (
    _ranking,
    [_highest_first, _nan_kept, _split_ignored, _k_ignored, _metric_ignored, _ties_by_name,
     _ties_in_table_order, _rows_returned, _nan_of_scan_only],
)  # fmt: skip
