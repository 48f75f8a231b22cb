"""The shipped tutorial model loads against the current code and dataset, and reproduces
the quick evaluation recorded in its metadata."""

from __future__ import annotations

import json
import warnings

import pytest
import torch

from data_synth.dataset import Dataset
from minimal_autoavatar import pretrained as P
from minimal_autoavatar.train import CONFIGS, TrainConfig, code_version, read_log


@pytest.fixture(scope="module")
def tutorial():
    return Dataset("tutorial")  # built on first use (a few minutes)


def test_shipped_file_is_small_and_plain_data():
    assert P.SHIPPED.exists(), "make model writes it"
    assert P.SHIPPED.stat().st_size < 20 * 2**20
    state = torch.load(P.SHIPPED, weights_only=True)
    assert "optimizer" not in state and "generator" not in state
    info = json.loads(P.SHIPPED.with_suffix(".json").read_text())
    assert info["metadata"] == json.loads(json.dumps(state["metadata"]))
    assert info["config"] == state["config"]


def test_shipped_model_is_the_tutorial_config_of_this_code():
    state = torch.load(P.SHIPPED, weights_only=True)
    assert TrainConfig.from_dict(state["config"]) == CONFIGS["tutorial"]
    assert state["code_version"] == code_version(), (
        "the network code changed since the shipped model was trained: retrain it (make model)"
    )
    meta = state["metadata"]
    for split in ("interpolation", "extrapolation"):
        for k in ("1", "8"):
            assert meta["metrics"][split]["prediction_mm"][k] > 0
            assert 0 < meta["metrics"][split]["noise_floor_mm"][k] < 10
    rows = read_log(P.training_log())
    assert len(rows) == sum(s.iterations for s in CONFIGS["tutorial"].stages)


def test_shipped_model_reproduces_its_recorded_check(tutorial):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "code has changed" warning
        model, meta = P.load_tutorial_model(tutorial)
    recorded, measured = P.check_shipped(model, tutorial, meta)
    assert measured == pytest.approx(recorded, rel=0.02, abs=0.05)
