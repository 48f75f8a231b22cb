"""The shipped models load against the current code and dataset, reproduce the quick
evaluation recorded in their metadata, and show what the tutorial is for: the full model
beats what needs no learning and the pose-only models (`evaluate.evaluate`)."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest
import torch

from data_synth.dataset import Dataset, get_config, splits
from minimal_autoavatar import pretrained as P
from minimal_autoavatar.evaluate import Evaluation, Reference, evaluate, static_history_effect
from minimal_autoavatar.train import CONFIGS, TrainConfig, code_version, forward_modules, read_log


@pytest.fixture(scope="module")
def tutorial():
    return Dataset("tutorial")  # built on first use (a few minutes)


@pytest.fixture(scope="module")
def shipped(tutorial):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "code has changed" warning
        return {name: P.load_shipped(name, tutorial) for name in P.SHIPPED_NAMES}


@pytest.mark.parametrize("name", P.SHIPPED_NAMES)
def test_shipped_file_is_small_plain_data_of_its_config(name):
    path = P.shipped_path(name)
    assert path.exists(), "make model / make baselines / make table1 write it"
    assert path.stat().st_size < 20 * 2**20
    state = torch.load(path, weights_only=True)
    assert "optimizer" not in state and "generator" not in state
    info = json.loads(path.with_suffix(".json").read_text())
    assert info["metadata"] == json.loads(json.dumps(state["metadata"]))
    assert info["config"] == state["config"]
    assert TrainConfig.from_dict(state["config"]) == CONFIGS[name]
    assert state["code_version"] == code_version(modules=forward_modules(CONFIGS[name].model)), (
        "the network code changed since the shipped model was trained: retrain it (make model)"
    )
    rows = state["metadata"]["metrics"]["rows"]
    assert {(r["split"], r["k"]) for r in rows} >= {("interpolation", 1), ("extrapolation", 8)}
    assert all(r["scan_mm"] > r["floor_mm"] > 0 for r in rows)
    log = read_log(P.training_log(path))
    assert len(log) == sum(s.iterations for s in CONFIGS[name].stages)


@pytest.mark.parametrize("name", P.SHIPPED_NAMES)
def test_shipped_model_reproduces_its_recorded_check(tutorial, shipped, name):
    """The quick check, on a dataset opened for `check_sequences` alone (what `make demo`
    builds): it reads no other sequence."""
    model, meta = shipped[name]
    subject = meta["config"]["subject"]
    part = Dataset("tutorial", tutorial.root, sequences=P.check_sequences(subject))
    recorded, measured = P.check_shipped(model, part, meta)
    for k in ("scan_mm", "oracle_mm"):
        assert measured[k] == pytest.approx(recorded[k], rel=0.02, abs=0.05)


def test_the_check_reads_the_sequences_of_its_rollouts_alone():
    """`CHECK`'s two rollouts (every 20th frame of the interpolation split, the first two)
    both lie in the first interpolation motion of the subject: the demo builds that one."""
    first = splits(get_config("tutorial"))["interpolation"][0]
    assert P.check_sequences(first.subject) == [(first.subject, first.motion)]


def test_missing_shipped_model_says_how_to_make_it(monkeypatch, tmp_path):
    monkeypatch.setattr(P, "MODELS", tmp_path)
    with pytest.raises(P.CheckpointError, match="make model"):
        P.load_shipped("tutorial")
    with pytest.raises(ValueError, match="name must be one of"):
        P.shipped_path("huge")


# Table 1 as `make evaluate` recorded it (every rollout of both splits, benchmarks/results/),
# which the claims below are tested on; the next test re-runs its spot check live, so the
# record is not taken on trust
RECORDED = Path(__file__).resolve().parent.parent / "benchmarks" / "results"
# the shipped models whose rollouts cost no test-time fit and no root finding (G-embed and
# L-embed fit the codes of every rollout's history first, SNARF finds the canonical points of
# every height search: notebook 07 re-runs them too)
SPOT_CHECKED = ("tutorial", "tutorial_softsmpl", "tutorial_pose", "tutorial_pose_dpose",
                "tutorial_posetcn", "tutorial_paper_inputs")  # fmt: skip


@pytest.fixture(scope="module")
def recorded():
    return Evaluation.load(RECORDED / "evaluate.json")  # Hold, Template and every shipped model


def test_the_recorded_table_is_what_the_shipped_models_give_now(tutorial, shipped):
    """The spot check `make evaluate` records beside Table 1 (`pretrained.SPOT`: the first
    extrapolation rollout, heights after 1, 2, 4 and 8 steps, and their dynamics), re-run
    with Hold and six shipped models: the same numbers as the record, and as Table 1's own
    rollouts of that start (the record was made by the code and models of today)."""
    spot = Evaluation.load(RECORDED / "evaluate_spot.json")
    tpl = tutorial.template("B")
    models = [shipped[n][0] for n in SPOT_CHECKED]
    keys = ("splits", "steps", "resolution", "volume", "max_rollouts")
    live = evaluate(
        [Reference("hold", tpl), *models], tutorial, "B", **{k: P.SPOT[k] for k in keys}
    )
    for row in live.steps:
        name, split, k = row["predictor"], row["split"], row["k"]
        for metric in ("heights_mm", "oracle_mm"):
            want = spot.value(name, split, k, metric)
            assert row[metric] == pytest.approx(want, rel=1e-3, abs=1e-3), (name, k, metric)
    dyn = {d["predictor"]: d for d in spot.dynamics}
    for d in live.dynamics:
        for key in ("corr", "wobble_mm", "flips"):
            assert d[key] == pytest.approx(
                dyn[d["predictor"]][key], rel=1e-3, abs=1e-3, nan_ok=True
            )


@pytest.mark.parametrize("split", ["interpolation", "extrapolation"])
@pytest.mark.parametrize("k", [1, 2, 4])
def test_full_model_beats_hold(recorded, split, k):
    """After 1, 2 and 4 steps the full model's heights are closer to the scan's than Hold's
    (in heights; Table 1 (a) of benchmarks/results/evaluate.md has the same on meshes)."""
    ours, hold = (recorded.value(p, split, k, "heights_mm") for p in ("Ours", "Hold"))
    assert ours < hold, (split, k, ours, hold)


def test_full_model_beats_the_pose_only_models(recorded):
    """After 1 to 8 steps, on both splits, the full model's heights are closer to the scan's
    and to the true surface's than those of Pose, Pose+dPose and PoseTCN."""
    for split in ("interpolation", "extrapolation"):
        for k in (1, 2, 4, 8):
            for metric in ("heights_mm", "oracle_mm"):
                ours = recorded.value("Ours", split, k, metric)
                for pose in ("Pose", "Pose+dPose", "PoseTCN"):
                    assert ours < recorded.value(pose, split, k, metric), (split, k, pose)


def test_the_published_systems_beat_the_template_and_lose_to_the_full_model(recorded):
    """SNARF and SoftSMPL are closer to the scans than the bare template at every rollout
    length on both splits (they learn the subject's shape), and farther than the full model
    after 1 to 8 steps, against the scans and against the true surface (the paper: ahead of
    SNARF at every length)."""
    for split in ("interpolation", "extrapolation"):
        for k in (1, 2, 4, 8, 16, 30):
            template = recorded.value("Template", split, k)
            for name in ("SNARF", "SoftSMPL"):
                assert recorded.value(name, split, k) < template, (name, split, k)
        for k in (1, 2, 4, 8):
            for metric in ("scan_mm", "oracle_mm"):
                ours = recorded.value("Ours", split, k, metric)
                for name in ("SNARF", "SoftSMPL"):
                    assert ours < recorded.value(name, split, k, metric), (name, split, k)


@pytest.mark.parametrize("split", ["interpolation", "extrapolation"])
def test_full_model_rolls_out_smoothly(recorded, split):
    """Over 8-step rollouts the full model's heights wobble at most 0.5 mm (notebook 05's
    wobble, the median mean |second difference|) and their frame-to-frame change flips sign
    about as often as the true surface's: within 15 points (issue 11)."""
    dyn = {d["predictor"]: d for d in recorded.dynamics if d["split"] == split}
    ours, truth = dyn["Ours"], dyn["true surface"]
    assert ours["wobble_mm"] <= 0.5, ours
    assert abs(ours["flips"] - truth["flips"]) <= 0.15, (ours, truth)


def _correlations(recorded) -> dict:
    return {(d["predictor"], d["split"]): d["corr"] for d in recorded.dynamics}


def test_full_model_follows_the_soft_tissue_better_than_pose_alone(recorded):
    """Over 8-step rollouts, on the soft regions, the frame-to-frame changes of the full
    model's heights correlate with those of the true soft-tissue offsets at least 0.2 better
    than those of either pose-only model, on both splits (the dynamics table of
    benchmarks/results/evaluate.md)."""
    corr = _correlations(recorded)
    for split in ("interpolation", "extrapolation"):
        pose = max(corr["Pose", split], corr["Pose+dPose", split])
        assert corr["Ours", split] > pose + 0.2, (split, corr)


def test_the_tutorials_inputs_beat_the_papers_over_longer_rollouts(recorded):
    """The departure of the tutorial's inputs (12 frames of heights and the skin's
    acceleration) is measured by its own row: after one step both full models are within
    10 % of each other; after 8 steps the tutorial's is closer to the true surface on both
    splits (Table 1 in benchmarks/results/evaluate.md has every length)."""
    for split in ("interpolation", "extrapolation"):
        ours, paper = (recorded.value(n, split, 1, "oracle_mm") for n in
                       ("Ours", "Ours (paper inputs)"))  # fmt: skip
        assert abs(ours - paper) <= 0.1 * paper, (split, ours, paper)
        ours, paper = (recorded.value(n, split, 8, "oracle_mm") for n in
                       ("Ours", "Ours (paper inputs)"))  # fmt: skip
        assert ours < paper, (split, ours, paper)


def test_full_model_correlates_with_the_soft_tissue(recorded):
    """That correlation is at least 0.5 on both splits (issue 11; the dynamics table of
    benchmarks/results/evaluate.md has the measured ones, and the true surface's)."""
    corr = _correlations(recorded)
    for split in ("interpolation", "extrapolation"):
        assert corr["Ours", split] >= 0.5, (split, corr)


def test_full_model_is_near_the_noise_floor_after_one_step(tutorial, shipped):
    """After one step, on meshes (marching cubes at 128^3, the evaluate command's), the full
    model's scan-to-prediction distance is at most 1.5 times the noise floor (the same distance
    to the true surface) on both splits, and below Hold's (issue 11)."""
    tpl = tutorial.template("B")
    table = evaluate([Reference("hold", tpl), shipped["tutorial"][0]], tutorial, "B", steps=(1,))
    for split in ("interpolation", "extrapolation"):
        ours = table.value("Ours", split, 1)
        assert ours <= 1.5 * table.value("Ours", split, 1, "floor_mm"), (split, ours)
        assert ours < table.value("Hold", split, 1), split


def test_full_model_uses_its_history(tutorial, shipped):
    """Fed a static history (H_t repeated: zero height derivatives), the 1-step error on the
    soft regions gets measurably worse: the model reads the height derivatives."""
    model = shipped["tutorial"][0]
    for split in ("interpolation", "extrapolation"):
        assert static_history_effect(model, tutorial, "B", split, every=20) > 0.1  # mm
