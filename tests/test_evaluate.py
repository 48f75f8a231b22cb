"""Every predictor by the same code: Template, Hold, the pose-only and the full model."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import torch

from data_synth.body import pose_template
from minimal_autoavatar.encoding import fill_missing_heights, missing_heights
from minimal_autoavatar.evaluate import (
    Evaluation,
    Reference,
    dynamics_stats,
    evaluate,
    predictor_key,
    predictor_name,
    rollout_predictor,
    true_heights,
)
from minimal_autoavatar.metrics import scan_to_mesh_distance
from minimal_autoavatar.model import FROZEN_PARTS
from minimal_autoavatar.observer import H_MIN
from minimal_autoavatar.targets import scan_heights


@pytest.fixture(scope="module")
def tiny(tiny_dataset):
    return tiny_dataset


@pytest.fixture(scope="module")
def model(tiny_model):
    return tiny_model


def test_dynamics_stats_on_known_signals():
    t = torch.arange(9.0)[:, None]
    offsets = 0.01 * torch.sin(t * torch.linspace(0.5, 1.0, 4)[None])  # (9, 4)
    soft = torch.ones(4, dtype=torch.bool)
    assert dynamics_stats(offsets, offsets, soft, soft)["corr"] == pytest.approx(1.0)
    assert dynamics_stats(-2 * offsets + 0.3, offsets, soft, soft)["corr"] == pytest.approx(-1.0)
    assert math.isnan(dynamics_stats(torch.zeros(9, 4), offsets, soft, soft)["corr"])  # Hold
    ramp = 0.001 * t.expand(9, 4)
    assert dynamics_stats(ramp, offsets, soft, soft)["wobble_mm"] == pytest.approx(0.0, abs=1e-6)
    assert dynamics_stats(ramp, offsets, soft, soft)["flips"] == 0.0
    zigzag = 0.001 * (-1.0) ** t.expand(9, 4)  # up one frame, down the next
    z = dynamics_stats(zigzag, offsets, soft, soft)
    assert z["flips"] == 1.0 and z["wobble_mm"] == pytest.approx(4.0)
    # A height missing in one frame (h_min: no crossing) is no motion: that vertex is left out.
    for h in (offsets, ramp, zigzag):
        holed = torch.cat((h, 0.002 * t), dim=1)  # a fifth vertex, found in every frame ...
        holed[4, 4] = H_MIN  # ... but one: without the rule, it jumps by centimetres
        five = torch.ones(5, dtype=torch.bool)
        want = dynamics_stats(h, offsets, soft, soft)
        got = dynamics_stats(holed, torch.cat((offsets, offsets[:, :1]), 1), five, five)
        for key in ("corr", "wobble_mm", "flips"):
            assert got[key] == pytest.approx(want[key]), (key, got, want)
    gone = torch.full((9, 4), H_MIN)
    assert all(math.isnan(v) for v in dynamics_stats(gone, offsets, soft, soft).values())


def test_reference_predictors(tiny):
    tpl = tiny.template("B")
    seq = tiny.sequence("B", "one_leg_jump")
    a, n = 12, 4
    hold = Reference("hold", tpl)
    scan_h = scan_heights(tiny, "B", "one_leg_jump")
    h, meshes, _ = rollout_predictor(hold, seq, scan_h, a, n, None, mesh_steps=(1, 3))
    want = fill_missing_heights(scan_h[a - 1], tpl.faces)
    assert torch.equal(h, want.expand(n, -1)) and not missing_heights(h).any()
    v, f = meshes[3]
    verts, normals = pose_template(tpl, seq.fit_quats[a + 2], seq.fit_trans[a + 2])
    torch.testing.assert_close(torch.as_tensor(v), verts + want[:, None] * normals)
    h0, m0, _ = rollout_predictor(
        Reference("template", tpl), seq, scan_h, a, n, None, mesh_steps=(2,)
    )
    assert torch.equal(h0, torch.zeros_like(h0))
    v0, _ = m0[2]
    posed = pose_template(tpl, seq.fit_quats[a + 1], seq.fit_trans[a + 1])[0]
    torch.testing.assert_close(torch.as_tensor(v0), posed)
    assert (
        predictor_name(hold) == "Hold" and predictor_name(Reference("template", tpl)) == "Template"
    )
    with pytest.raises(ValueError, match="kind must be"):
        Reference("last", tpl)


def test_evaluate_puts_every_predictor_side_by_side(tiny, model, tmp_path):
    tpl = tiny.template("B")
    refs = [Reference("template", tpl), Reference("hold", tpl)]
    e = evaluate([*refs, model], tiny, "B", ("extrapolation",), steps=(1, 2, 8), every=10,
                 resolution=32, volume=False)  # fmt: skip
    names = {r["predictor"] for r in e.steps}
    # the tiny model has the paper's inputs (T = 3 heights and poses, nothing else)
    assert names == {"Template", "Hold", "Ours (paper inputs)"}
    for r in e.steps:
        assert r["n"] == 2  # rollouts from frames 10 and 20 of the 36-frame clip reach 8 steps
        assert 0 < r["floor_mm"] < 5 and r["floor_mm"] < r["scan_mm"]
        assert all(math.isfinite(r[m]) for m in ("scan_mm", "oracle_mm", "heights_mm"))
    # the oracle error of Template is the mean |true height| over the body, recomputed here
    body = ~tpl.part_mask(*FROZEN_PARTS)
    ht = true_heights(tiny, "B", "one_leg_jump", [10, 20])
    want = [1e3 * float(h.abs()[body & ~missing_heights(h)].mean()) for h in ht]
    assert e.value("Template", "extrapolation", 1, "oracle_mm") == pytest.approx(sum(want) / 2)
    assert e.value("Template", "extrapolation", 1) > e.value("Hold", "extrapolation", 1)
    dyn = {r["predictor"]: r for r in e.dynamics}
    assert math.isnan(dyn["Hold"]["corr"]) and dyn["Hold"]["wobble_mm"] == 0
    assert -1 <= dyn["true surface"]["corr"] <= 1 and not math.isnan(
        dyn["Ours (paper inputs)"]["corr"]
    )
    md = e.markdown()
    assert "| Hold | extrapolation | 8 | 2 |" in md and "true surface" in md
    paths = e.write(tmp_path / "eval")
    with paths[3].open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(e.steps) == 3 * 3
    assert float(rows[0]["scan_mm"]) == pytest.approx(e.steps[0]["scan_mm"])
    h_only = evaluate([refs[1]], tiny, "B", ("extrapolation",), steps=(1,), every=10,
                      resolution=None)  # fmt: skip
    assert math.isnan(h_only.steps[0]["scan_mm"]) and math.isfinite(h_only.steps[0]["oracle_mm"])
    with pytest.raises(ValueError, match="distinct names"):
        evaluate(refs + refs[:1], tiny, "B")


def test_tables_pivot_the_steps_and_bold_the_closest_to_the_scan():
    """`Evaluation.tables`, laid out as Table 1: per metric and split a row per predictor
    and a column per rollout length, "against the scan (against the true surface)", the
    lowest of each column against the scan in bold, the paper's DFaust numbers of the
    predictors it has beside them, then the noise floor and the rollouts of each column,
    then the dynamics table."""

    def row(p, split, k, scan, oracle, vol=math.nan, n=4):
        return dict(predictor=p, split=split, k=k, n=n, scan_mm=scan, floor_mm=1.3 + k / 100,
                    oracle_mm=oracle, heights_mm=0.0, volume_scan=vol, volume_true=vol / 3,
                    volume_floor=0.004)  # fmt: skip

    e = Evaluation(
        steps=[row("Hold", "interpolation", 1, 2.13, 2.55),
               row("Hold", "interpolation", 8, 4.87, 6.14, 0.0125),
               row("Ours", "interpolation", 1, 1.82, 2.47),
               row("Ours", "interpolation", 8, 5.01, 4.49, 0.0093),
               row("Ours", "extrapolation", 1, 1.81, 1.50)],
        dynamics=[dict(predictor="Ours", split="interpolation", n=4, corr=0.61, wobble_mm=0.17,
                       flips=0.17)],
    )  # fmt: skip
    title_a, interp, extrap, title_b, volume, dynamics = e.tables().split("\n\n", 5)
    assert title_a.startswith("**(a) mean scan-to-prediction distance")
    assert interp.splitlines() == [
        "| interpolation | 1 step | 8 steps | DFaust 1 | DFaust 8 |",
        "| --- | --- | --- | --- | --- |",
        "| Hold | 2.13 (2.55) | **4.87 (6.14)** |  |  |",
        "| Ours | **1.82 (2.47)** | 5.01 (4.49) | 1.57 | 3.63 |",
        "| noise floor | 1.31 | 1.38 |  |  |",
        "| rollouts | 4 | 4 |  |  |",
    ]
    assert extrap.splitlines()[2] == "| Ours | **1.81 (1.50)** | 1.15 |"
    assert title_b.startswith("**(b) mean squared error of the volume change")
    assert volume.splitlines() == [  # no volume change after one step: the paper's (b) too
        "| interpolation | 8 steps | DFaust 8 |",
        "| --- | --- | --- |",
        "| Hold | 0.01250 (0.00417) |  |",
        "| Ours | **0.00930 (0.00310)** | 0.01258 |",
        "| noise floor | 0.00400 |  |",
        "| rollouts | 4 |  |",
    ]
    assert "| Ours | interpolation | 4 | 0.61 | 0.17 | 17 % |" in dynamics


def test_scan_distance_of_a_mesh_helper_is_exact_on_a_plane():
    import numpy as np

    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    d = scan_to_mesh_distance(np.array([[0.5, 0.5, 0.002], [0.2, 0.3, -0.01]]), verts, faces)
    np.testing.assert_allclose(d, [0.002, 0.01])


def test_volume_change_beside_its_floor_and_recomputed_by_hand(tiny, model, tmp_path):
    """Table 1 (b) for Hold, recomputed from the metric's parts: the cubes around the true
    surface's body vertices, inside the held, reposed template, against the true surface."""
    from minimal_autoavatar.metrics import (
        cube_offsets,
        inside_closed_mesh,
        volume_change_error,
        volume_descriptor,
    )

    tpl = tiny.template("B")
    hold = Reference("hold", tpl)
    e = evaluate([hold, model], tiny, "B", ("extrapolation",), steps=(1, 2, 4), every=10,
                 resolution=None, max_rollouts=1)  # fmt: skip
    ours = predictor_name(model)
    for name in ("Hold", ours):
        assert math.isnan(e.value(name, "extrapolation", 1, "volume_scan"))
        for k in (2, 4):
            for m in ("volume_scan", "volume_true", "volume_floor"):
                assert 0 < e.value(name, "extrapolation", k, m) < 0.1, (name, k, m)
    for k in (2, 4):  # the floor is the true surface's error against the scan: one per step
        floors = {e.value(n, "extrapolation", k, "volume_floor") for n in ("Hold", ours)}
        assert len(floors) == 1
    clip = tiny.splits["extrapolation"][0]
    a = clip.start + 10  # the first rollout
    body = ~tpl.part_mask(*FROZEN_PARTS).numpy()
    offsets = cube_offsets(tpl.num_verts)[body]
    seq, true = tiny.sequence("B", clip.motion), tiny.true_surface("B", clip.motion)
    held = fill_missing_heights(scan_heights(tiny, "B", clip.motion)[a - 1], tpl.faces)
    faces = tpl.faces.numpy()
    desc = {"true": [], "hold": []}
    for frame in (a, a + 1):  # steps 1 and 2
        points = (true[frame].numpy()[body][:, None] + offsets).reshape(-1, 3)
        v, n = pose_template(tpl, seq.fit_quats[frame], seq.fit_trans[frame])
        for kind, verts in (
            ("true", true[frame].numpy()),
            ("hold", (v + held[:, None] * n).numpy()),
        ):
            inside = inside_closed_mesh(points, verts, faces).reshape(offsets.shape[:2])
            desc[kind].append(volume_descriptor(inside))
    want = volume_change_error(np.stack(desc["true"]), np.stack(desc["hold"]))[0]
    assert e.value("Hold", "extrapolation", 2, "volume_true") == pytest.approx(want, rel=1e-9)
    paths = e.write(tmp_path / "eval")
    names = ["evaluation.md", "table1a.csv", "table1b.csv", "steps.csv", "dynamics.csv"]
    assert [p.name for p in paths] == [*names, "rollout_errors.png"]
    assert "**(b) mean squared error of the volume change" in paths[0].read_text()
    with paths[2].open() as f:  # Table 1 (b) as the paper lays it out
        table = list(csv.DictReader(f))
    assert [r["predictor"] for r in table] == ["Hold", "Ours (paper inputs)"]
    assert list(table[1])[2:] == ["2 steps", "4 steps", "DFaust 2 steps", "DFaust 4 steps"]
    assert float(table[0]["2 steps"]) == pytest.approx(e.value("Hold", "extrapolation", 2,
                                                                "volume_scan"))  # fmt: skip
    assert table[0]["DFaust 2 steps"] == "" and float(table[1]["DFaust 2 steps"]) == 0.00567
    assert paths[-1].stat().st_size > 10_000


def test_a_cached_evaluation_computes_only_what_changed(tiny, model, tmp_path):
    import copy

    tpl = tiny.template("B")
    hold = Reference("hold", tpl)
    args = dict(splits=("extrapolation",), steps=(1, 2), every=10, resolution=None,
                max_rollouts=2, cache=tmp_path / "cache")  # fmt: skip
    first = evaluate([hold, model], tiny, "B", **args)
    assert first.seconds["volume (reference)"][0] > 0 and first.seconds["rollout"][0] > 0
    again = evaluate([hold, model], tiny, "B", **args)
    same = repr  # NaN (no volume change after one step) is not equal to itself
    assert same(again.steps) == same(first.steps) and same(again.dynamics) == same(first.dynamics)
    assert all(wall == 0 for wall, _ in again.seconds.values()), again.seconds
    changed = copy.deepcopy(model)
    with torch.no_grad():
        next(changed.parameters()).add_(1e-3)
    assert predictor_key(changed) != predictor_key(model)
    assert predictor_key(copy.deepcopy(model)) == predictor_key(model)
    third = evaluate([hold, changed], tiny, "B", **args)
    assert third.seconds["rollout"][0] > 0  # the changed model is evaluated again ...
    assert third.seconds["volume (reference)"][0] == 0  # ... against the cached references
    hold_rows = [r for r in third.steps if r["predictor"] == "Hold"]
    assert same(hold_rows) == same([r for r in first.steps if r["predictor"] == "Hold"])
    # Another evaluation (here: other steps) does not read these records.
    other = evaluate([hold], tiny, "B", **{**args, "steps": (1, 3)})
    assert other.seconds["truth heights"][0] > 0 and {r["k"] for r in other.steps} == {1, 3}


def test_rollouts_in_worker_processes_give_the_same_tables(tiny, model):
    """jobs = 2 spreads the rollouts over two processes (each opens the dataset itself): the
    same rows as in this process, the stages' seconds summed over the workers, the search
    charged apart from the network; a bad ``jobs`` is refused by name."""
    hold = Reference("hold", tiny.template("B"))
    args = dict(splits=("extrapolation",), steps=(1, 2), every=10, resolution=None,
                max_rollouts=2)  # fmt: skip
    here = evaluate([hold, model], tiny, "B", **args)
    spread = evaluate([hold, model], tiny, "B", jobs=2, **args)
    pairs = [*zip(here.steps, spread.steps, strict=True)]
    for a, b in pairs + [*zip(here.dynamics, spread.dynamics, strict=True)]:
        assert a.keys() == b.keys()  # the same up to float rounding (fewer threads per worker)
        for m in a:
            assert (
                a[m] == b[m]
                if isinstance(a[m], str)
                else a[m] == pytest.approx(b[m], rel=1e-4, abs=1e-9, nan_ok=True)
            ), m
    for e in (here, spread):
        assert e.seconds["heights search"][0] > 0 and e.seconds["rollout"][0] > 0, e.seconds
    for bad in (0, 1.5, "2"):
        with pytest.raises(ValueError, match="jobs must be"):
            evaluate([hold], tiny, "B", jobs=bad, **args)
