"""benchmarks/observer_vs_grid.py: right on a shape whose heights are known, and runs end to
end at a tiny size (the notebook 01 cost table and the full benchmark use the same code);
benchmarks/raycast.py runs end to end on the tiny dataset; benchmarks/notebook_times.py times a
notebook and refuses one that raises."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

import nbformat
import numpy as np
import pytest
import torch
import trimesh

from minimal_autoavatar.model import model_config
from minimal_autoavatar.train import get_config

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location(
    "observer_vs_grid", ROOT / "benchmarks" / "observer_vs_grid.py"
)
bench = importlib.util.module_from_spec(_spec)
sys.modules["observer_vs_grid"] = bench  # dataclasses look their module up
_spec.loader.exec_module(bench)


def _script(name: str):
    """benchmarks/<name>.py, imported as a module (as it runs: its folder on the path, for
    the scripts that import `results`)."""
    if str(ROOT / "benchmarks") not in sys.path:
        sys.path.append(str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _sphere_frame(n: int = 300, radius: float = 0.31) -> bench.Frame:
    """Observer points on a sphere of 0.30 m inside a true sphere of ``radius``: h = r - 0.30."""
    g = torch.Generator().manual_seed(0)
    normals = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    verts = 0.30 * normals
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return bench.Frame(
        verts=verts,
        normals=normals,
        faces=torch.from_numpy(mesh.faces.astype(np.int64)),
        true_verts=torch.from_numpy(mesh.vertices).float(),
        anchors=verts[:64].contiguous(),
        anchor_normals=normals[:64].contiguous(),
        gt_heights=torch.full((n,), radius - 0.30),
        size="sphere",
        frame=0,
    )


@pytest.fixture(scope="module")
def tiny_frame():
    return bench.make_frame("tiny")


def test_grid_axes_are_isotropic_and_cover_the_box():
    lo, hi = np.array([-0.3, 0.0, -0.1]), np.array([0.3, 1.8, 0.2])
    axes = bench.grid_axes(lo, hi, 64)
    steps = [np.diff(a) for a in axes]
    assert len(axes[1]) == 64
    assert np.allclose(np.concatenate(steps), steps[1][0])
    assert all(a[0] == lo[i] and a[-1] >= hi[i] - 1e-12 for i, a in enumerate(axes))


def test_routes_on_a_sphere():
    frame = _sphere_frame()
    sdf = lambda x: x.norm(dim=-1) - 0.31  # noqa: E731
    h, _ = bench.observer_route(sdf, frame)
    assert (h - 0.01).abs().max() < 1e-5
    h_grid, info = bench.grid_route(sdf, frame, 48)
    assert max(info["grid_shape"]) == 48 and min(info["grid_shape"]) > 40
    # marching cubes cuts chords: the mesh lies inside the sphere by a fraction of a voxel
    err = (h_grid - 0.01).abs()
    assert err.max() < 0.2 * info["voxel_m"] and float(err.mean()) > 1e-5


def test_decoder_cost_leaves_the_field_unchanged():
    frame = _sphere_frame()
    surface = bench.SurfaceSDF(frame.true_verts.numpy(), frame.faces.numpy())
    decoder = bench.DecoderCost(frame.anchors, frame.anchor_normals)
    sdf = bench.DecoderCostSDF(surface, decoder, chunk=100)
    x = torch.randn(250, 3, generator=torch.Generator().manual_seed(1)) * 0.3
    with torch.no_grad():
        out = decoder(x)
    assert out.shape == (250,) and bool(torch.isfinite(out).all()) and float(out.std()) > 0
    assert torch.equal(sdf(x), surface(x))
    assert sdf.evaluations == 250
    assert (surface(x) - (x.norm(dim=-1) - 0.31)).abs().max() < 2e-3  # near a true distance
    again = bench.DecoderCost(frame.anchors, frame.anchor_normals)
    with torch.no_grad():
        assert torch.equal(again(x), out)  # the seed fixes every weight


def test_run_tiny_in_process(tiny_frame):
    r = bench.run("tiny", grids=(8,), repeats=1, progress=False, isolate=False)
    routes = {x["route"]: x for x in r["routes"]}
    assert list(routes) == ["observer", "grid 8", "observer, cheap SDF"]
    m = tiny_frame.verts.shape[0]
    assert routes["observer"]["evaluations"] == 9 * m
    assert routes["grid 8"]["evaluations"] == np.prod(routes["grid 8"]["info"]["grid_shape"])
    assert routes["observer"]["err_p95_m"] < 5e-4
    assert routes["grid 8"]["err_mean_m"] > routes["observer"]["err_mean_m"]
    assert np.array_equal(r["gt_heights"], tiny_frame.gt_heights.numpy())
    table = bench.format_table(r)
    assert "grid 8 / observer" in table and "one process" in table


def test_route_in_its_own_process(tiny_frame, tmp_path):
    path = tmp_path / "frame.npz"
    tiny_frame.save(path)
    r = bench._run_isolated(bench.OBSERVER_CHEAP, path, 1, 60.0, tmp_path, None)
    assert r["evaluations"] == 9 * tiny_frame.verts.shape[0] and r["runs"] == 1
    assert r["heights"].shape == (tiny_frame.verts.shape[0],)
    if sys.platform.startswith("linux"):
        assert r["peak_bytes"] is not None and r["peak_exact"]


def test_scan_heights_match_sdf_heights_on_a_synthetic_frame(tiny_frame):
    """The two routes to signed heights agree on one frame of the world: the SDF path on
    (a field of) the true surface, and the mesh path on that frame's raw scan, which is
    how stage-1 ground truth is measured. Observer points are the template posed with the
    fitted pose, as in the dataset. Rays through holes give h_min and are left out."""
    from data_synth.body import build_template, pose_template
    from data_synth.fits import fit_poses
    from data_synth.motions import make_motion
    from data_synth.scanner import ScannerConfig, scan_mesh
    from minimal_autoavatar.observer import H_MIN, signed_heights, signed_heights_from_mesh

    f = tiny_frame
    motion = make_motion(bench.MOTION, bench.N_FRAMES, seed=0)
    fit_q, fit_t = fit_poses(motion.local_quats, motion.root_trans, 0)
    verts, normals = pose_template(build_template("A", "tiny"), fit_q[f.frame], fit_t[f.frame])
    h_sdf = signed_heights(bench.SurfaceSDF(f.true_verts, f.faces), verts, normals)
    h_true = signed_heights_from_mesh(f.true_verts, f.faces, verts, normals)
    assert (h_sdf - h_true).abs().median() < 1e-4  # both find the true surface's crossings

    def scan_minus_sdf(image_size):
        config = ScannerConfig(image_size=image_size)
        scan = scan_mesh(f.true_verts.numpy(), f.faces.numpy(), config, np.random.default_rng(0))
        h_scan = signed_heights_from_mesh(scan.points, scan.faces, verts, normals)
        seen = (h_scan > H_MIN + 1e-4) & (h_sdf > H_MIN + 1e-4)
        assert seen.float().mean() > 0.8
        return (h_scan - h_sdf)[seen]

    # The tutorial's rig (96 x 72): measured 1.17 mm, signed median -0.95 mm. What remains is
    # the depth noise (2 mm along the rays) and the depth-map chords cutting the corners of
    # the true mesh, an inward bias that a noise-free scan shows too; finer pixels cut
    # shorter chords (128 x 96: 0.88 and -0.56 mm).
    diff = scan_minus_sdf(ScannerConfig().image_size)
    assert diff.abs().median() < 1.5e-3
    assert diff.median() > -1.2e-3
    finer = scan_minus_sdf((128, 96))
    assert diff.median() < finer.median() < 0 and finer.abs().median() < diff.abs().median()


def test_raycast_benchmark_runs_and_checks_its_answers(monkeypatch, capsys):
    """benchmarks/raycast.py on two frames of the tiny dataset: its answers agree with
    trimesh's (the script asserts it) and it prints both timings."""
    script = _script("raycast")
    argv = ["raycast.py", "--preset", "tiny", "--frames", "2", "--repeats", "1"]
    monkeypatch.setattr(sys, "argv", argv)
    script.main()
    out = capsys.readouterr().out
    assert "camera rays, first hits" in out and "height rays, all crossings" in out


def test_scan_resolution_benchmark_runs_and_measures(capsys):
    """benchmarks/scan_resolution.py on two frames of the tiny dataset at two image sizes:
    more pixels give more scan points, the heights on the scan stay within millimetres of
    the heights on the true surface, and every ray that finds the truth is counted."""
    script = _script("scan_resolution")
    rows = script.main(
        ["--preset", "tiny", "--sizes", "48x36", "64x48", "--frames", "2", "--rounds", "1"]
    )
    assert [r["size"] for r in rows] == [(48, 36), (64, 48)]
    assert rows[0]["points"] < rows[1]["points"]
    for r in rows:
        assert 0.1 < r["dh_mean_mm"] < 5.0 and r["dh_mean_mm"] < r["dh_p95_mm"] < 15.0
        assert 0.0 <= r["lost"] < 0.5 and r["ms_per_frame"] > 0
    assert "|dh| mean" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        script.main(["--preset", "tiny", "--sizes", "96-72"])


def test_notebook_times_runs_a_notebook_and_reads_its_cpu_time(tmp_path):
    times = _script("notebook_times")
    fixture = tmp_path / "nb" / "fx.ipynb"
    fixture.parent.mkdir()
    fixture.write_bytes((ROOT / "tests" / "fixtures" / "exercise_fixture.ipynb").read_bytes())
    wall, cpu = times.time_notebook(fixture, fast=True, timeout=120)
    assert 0 < cpu and 0 < wall < 120
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell("1 / 0")]
    nbformat.write(nb, fixture)
    with pytest.raises(RuntimeError, match="ZeroDivisionError"):
        times.time_notebook(fixture, fast=True, timeout=120)


def test_ablation_variants_change_one_thing_each():
    """benchmarks/ablation.py: the variants are the tutorial recipe scaled down, each changed
    where its name says (no training here: the configs only)."""
    ablation = _script("ablation")
    base = get_config("tutorial")
    v = ablation.variants(0.25)
    recipe = v["tutorial recipe"]
    first, own, decoder = recipe.stages
    assert [s.iterations for s in recipe.stages] == [375, 100, 150]
    assert [dataclasses.replace(s, iterations=0) for s in recipe.stages] == [
        dataclasses.replace(s, iterations=0) for s in base.stages
    ]
    assert recipe.model == base.model
    assert (own.rollout, own.history_noise, decoder.frozen) == (6, 0.0, ("encoder",))
    assert v["no own-rollout stage"].stages == (first, decoder)
    joint = v["decoder stage trains the encoder too (prior + sdf)"].stages
    assert joint[:2] == (first, own) and joint[2].frozen == () and "prior" in joint[2].losses
    assert all(s.history_noise == 0 for s in v["no history noise"].stages)
    assert v["no history noise"].model == base.model
    before = v["the recipe before (1-step sdf, 2-step rollouts, all noisy)"].stages
    assert [(s.iterations, s.rollout, s.frozen) for s in before] == [
        (375, 1, ()), (125, 1, ()), (75, 2, ()),
    ]  # fmt: skip
    assert all(s.history_noise == first.history_noise for s in before)
    assert not v["no prior feedback (the measured surface, as the paper)"].model.feed_back_prior
    assert not v["no hole filling"].model.fill_holes
    assert v["IGR losses (Eq. 3) instead of heights"].stages[0].losses == ("igr",)
    paper = v["the paper's history (3 frames of heights, no skin acceleration)"].model.encoder
    assert (paper.history, paper.pose_history, paper.with_skin_acceleration) == (3, None, False)
    assert base.model.encoder.in_channels - paper.in_channels == (12 - 3) + 2
    no_acc = v["no skin acceleration"].model
    assert no_acc.encoder == dataclasses.replace(base.model.encoder, with_skin_acceleration=False)
    assert dataclasses.replace(no_acc, encoder=base.model.encoder) == base.model


def test_history_length_fit_recovers_a_linear_process():
    """benchmarks/history_length.py: on heights that follow a known linear rule of the
    encoder's inputs, the least-squares fit finds the rule, and its rollout reproduces them."""
    script = _script("history_length")
    V, N = 30, 60
    g = torch.Generator().manual_seed(0)
    acc = 0.1 * torch.randn(N, V, generator=g, dtype=torch.float64)
    h = torch.zeros(N, V, dtype=torch.float64)
    h[:3] = 0.01 * torch.randn(3, V, generator=g, dtype=torch.float64)
    # H_{t+1} - H_t = 0.6 dH_t - 0.2 dH_{t-1} - 0.03 H_t + 0.004 a_t - 0.002 a_{t-1} + 1e-4
    rule = torch.tensor([-0.03, 0.6, -0.2, 0.004, -0.002, 1e-4], dtype=torch.float64)
    m = script.Motion.__new__(script.Motion)
    m.acc, m.missing = acc, torch.zeros(N, V, dtype=torch.bool)
    m.offsets = torch.zeros(N, V, dtype=torch.float64)
    for t in range(2, N - 1):
        m.heights = h
        h[t + 1] = h[t] + m.features(h[t - 2 : t + 1], t, True) @ rule
    clip = SimpleNamespace(motion="m", start=0, stop=N)
    soft = torch.ones(V, dtype=torch.bool)
    coef = script.fit({"m": m}, [clip], soft, 3, with_acc=True)
    torch.testing.assert_close(coef, rule, atol=1e-8, rtol=1e-6)
    without = script.fit({"m": m}, [clip], soft, 3, with_acc=False)
    assert without.shape == (4,)  # H_t, two differences, the constant


def test_template_prior_benchmark_measures_every_mesh(tiny_model, tiny_dataset):
    """benchmarks/template_prior.py on the tiny model: one row per mesh it names, every
    distance finite and at least the noise floor's, and a model without prior heights is
    refused."""
    script = _script("template_prior")
    result = script.prior_distances(
        tiny_model, tiny_dataset, "B", ks=(2, 4), resolution=32, max_starts=1
    )
    assert list(result) == ["extrapolation"]  # the tiny dataset has no interpolation start
    rows = result["extrapolation"]
    assert len(rows) == 6 and "prior alone, 4 of all vertices" in rows
    floor = rows.pop("noise floor (true surface)")
    assert all(np.isfinite(v) and v >= floor > 0 for v in rows.values()), rows
    without = SimpleNamespace(config=model_config("Ours", "tutorial"))  # the paper's: no prior
    with pytest.raises(ValueError, match="no prior heights"):
        script.prior_distances(without, tiny_dataset, "B", resolution=32)


def test_evaluation_stages_add_up_over_the_processes():
    """benchmarks/evaluate.py's breakdown: every stage of `evaluate.STAGES` (the search
    apart from the network), summed over the processes, the rest what no stage claims
    (jobs x the wall time, less the stages), the rows summing to the processes' time."""
    from minimal_autoavatar.evaluate import STAGES

    assert "heights search" in STAGES and "rollout" in STAGES
    script = _script("evaluate")
    seconds = {s: (10.0 * (i + 1), 9.0 * (i + 1)) for i, s in enumerate(STAGES)}
    stages = sum(10.0 * (i + 1) for i in range(len(STAGES)))
    for jobs, cached in ((1, False), (2, True)):
        table = script.stage_table(seconds, wall=300.0, cpu=500.0, jobs=jobs, cached=cached)
        assert f"the {jobs} process" in table.splitlines()[0]
        said = "read from the cache" if cached else "nothing read from a cache"
        assert said in table.splitlines()[0]
        rows = [line.split(" | ") for line in table.splitlines() if line.startswith("| ")][2:]
        walls = {r[0].lstrip("| "): float(r[1]) for r in rows}
        rest = "the rest (starting the processes, loading the models and data)"
        assert walls[rest] == jobs * 300 - stages
        assert sum(w for s, w in walls.items() if s != "all") == walls["all"] == jobs * 300
        assert len(rows) == len(STAGES) + 2  # the stages, the rest, all


def test_fig7_reads_one_rollout_frame_by_frame():
    """benchmarks/evaluate.py's Fig. 7: the rows of one long rollout become each predictor's
    values at frames start + k - 1 (`Evaluation.by_step`), the volume change from step 2 on,
    and the table counts the frames at which the full model is the lower."""
    from data_synth.dataset import get_config, splits
    from minimal_autoavatar.evaluate import Evaluation
    from minimal_autoavatar.pretrained import fig7_rollout

    script = _script("evaluate")
    rows = []
    for k in (1, 2, 3):
        for name, scan in (("SoftSMPL", 5.0), ("Ours", 4.0 + k)):  # Ours closer at k = 1 only
            vol = float("nan") if k == 1 else 0.01 * k
            rows.append({"predictor": name, "split": "extrapolation", "k": k, "scan_mm": scan,
                         "volume_scan": vol - (0.001 if name == "Ours" else 0.0)})  # fmt: skip
    result = Evaluation(steps=rows)
    motion, start = fig7_rollout()
    # the motion none of the models saw (the tutorial's extrapolation split), from its frame 20
    extrapolation = splits(get_config("tutorial"))["extrapolation"]
    assert [c.motion for c in extrapolation if c.subject == "B"] == [motion] and start == 20
    frames, values = script.per_frame(result, "scan_mm")
    assert frames == [start, start + 1, start + 2]
    assert values == {"SoftSMPL": [5.0, 5.0, 5.0], "Ours": [5.0, 6.0, 7.0]}
    frames, values = script.per_frame(result, "volume_scan")
    assert frames == [start + 1, start + 2] and len(values["Ours"]) == 2
    table = script.fig7_table(result)
    assert f"from frame {start}, 3 frames" in table.splitlines()[0]
    soft = next(line for line in table.splitlines() if line.startswith("| SoftSMPL"))
    # scan: Ours lower at no frame (5 = 5, then 6, 7); volume: lower at both
    assert soft.split(" | ")[2] == "0 of 3" and soft.split(" | ")[4].startswith("2 of 2")


def test_softsmpl_targets_measures_the_error_along_the_normals(tiny_dataset):
    """benchmarks/softsmpl_targets.py's measure: zero for the true surface itself, 1 mm for it
    moved 1 mm along the fitted template's normals, the same 1 mm for a tangential move too."""
    from data_synth.body import pose_template

    script = _script("softsmpl_targets")
    tpl = tiny_dataset.template("B")
    pairs = script.frames(tiny_dataset, "B", "extrapolation", history=3)[:3]
    assert pairs and all(a >= 3 for _, a in pairs)

    def moved(by, tangent=0.0):
        def verts_of(motion, a):
            seq = tiny_dataset.sequence("B", motion)
            _, n = pose_template(tpl, seq.fit_quats[a], seq.fit_trans[a])
            truth = tiny_dataset.true_surface("B", motion)[a]
            side = torch.linalg.cross(n, torch.tensor([0.0, 0.0, 1.0]).expand_as(n))
            side = torch.nn.functional.normalize(side, dim=-1)
            return truth + by * n + tangent * side, n

        return verts_of

    assert script.normal_error_mm(tiny_dataset, "B", pairs, moved(0.0)) == pytest.approx(
        0, abs=1e-4
    )
    assert script.normal_error_mm(tiny_dataset, "B", pairs, moved(1e-3)) == pytest.approx(
        1, rel=1e-3
    )
    assert script.normal_error_mm(tiny_dataset, "B", pairs, moved(1e-3, 5e-3)) == pytest.approx(
        1, rel=1e-3
    )


def test_table1_run_reads_each_stage_off_the_log():
    """The experiment's timing: each model's training and export from the lines its jobs
    print (two at a time, interleaved, another job's progress bar sharing a line), the stages
    between them, and a log cut short refused."""
    run = _script("table1_run")
    log = [
        (2.0, "setup: .venv, PyTorch (torch==2.13.0) and the package"),
        (60.0, "building tutorial: 100%|##########| 18/18"),
        (90.0, "OMP_NUM_THREADS=1 .venv/bin/python -m minimal_autoavatar train --config a --quiet"),
        (92.0, "training 'a' (runs/a/log.csv shows its progress)"),
        (93.0, "training 'b' (runs/b/log.csv shows its progress)"),
        (
            700.0,
            "\rrollouts:   0%|   | 0/1 [00:00<?, ?it/s]checkpoint: runs/b/checkpoint.pt (10.1 min)",
        ),
        (900.0, "wrote /c/minimal_autoavatar/models/b.pt and /c/minimal_autoavatar/models/b.json"),
        (1292.0, "checkpoint: runs/a/checkpoint.pt (20.0 min)\rrollouts:  11%|#  | 1/9"),
        (1400.0, "wrote minimal_autoavatar/models/a.pt and minimal_autoavatar/models/a.json"),
        (1401.0, ".venv/bin/python benchmarks/evaluate.py --cache outputs/table1/cache"),
        (1500.0, "(make table1 ended)"),
    ]
    t = run.timeline(log)
    assert (t["install"], t["dataset"], t["trainings"], t["evaluate"], t["whole"]) == (
        60.0, 32.0, 1308.0, 99.0, 1500.0
    )  # fmt: skip
    assert list(t["models"]) == ["a", "b"]  # the order their trainings started
    assert t["models"]["a"] == {"train": 1200.0, "export": 108.0}
    assert t["models"]["b"] == {"train": 607.0, "export": 200.0}
    with pytest.raises(ValueError, match=r"exported not: \['a'\]"):
        run.timeline([line for line in log if "models/a.pt" not in line[1]])
    with pytest.raises(ValueError, match="evaluation started: False"):
        run.timeline([line for line in log if "evaluate.py" not in line[1]])
    with pytest.raises(ValueError, match="empty"):
        run.timeline([])


def test_table1_run_compares_weights_and_rows(tmp_path):
    """A retrained model against the shipped one: the same tensors, a change, other tensors;
    the rows of two tables of the same predictor, split and steps alone compared."""
    from minimal_autoavatar.train import CHECKPOINT_FORMAT, save_checkpoint

    run = _script("table1_run")
    w = {"a": torch.arange(6.0).reshape(2, 3), "b": torch.ones(4)}
    files = {
        "same": {k: v.clone() for k, v in w.items()},
        "moved": {"a": w["a"] + 0.5, "b": w["b"]},
        "other": {"a": w["a"]},
    }
    for name, weights in {"shipped": w, **files}.items():
        save_checkpoint(tmp_path / f"{name}.pt", {"model": weights, "format": CHECKPOINT_FORMAT})
    verdict = {n: run.same_weights(tmp_path / f"{n}.pt", tmp_path / "shipped.pt") for n in files}
    assert verdict == {"same": "yes", "moved": "no (up to 0.5)", "other": "no (other tensors)"}
    row = lambda p, k, mm: {"predictor": p, "split": "interpolation", "k": k, "scan_mm": mm}  # noqa: E731
    mine = [row("Ours", 1, 5.0), row("Ours", 2, 6.0), row("Pose", 1, 9.0)]
    shipped = [row("Ours", 1, 5.25), row("Ours", 2, 5.0), row("Hold", 1, 1.0)]
    assert run.largest_difference(mine, shipped) == 1.0
    assert np.isnan(run.largest_difference(mine[2:], shipped))


def test_table1_run_reports_a_kept_run_again(tmp_path, monkeypatch):
    """--reread: the report of a kept run from its saved log, its clone's tables and models
    (here the shipped ones: the same weights, no difference), without running; refused
    without a kept run."""
    import json
    import shutil

    run = _script("table1_run")
    name = "tutorial_softsmpl"
    (tmp_path / run.MODELS).mkdir(parents=True)
    shutil.copy(ROOT / run.MODELS / f"{name}.pt", tmp_path / run.MODELS)
    shutil.copytree(ROOT / "benchmarks" / "results", tmp_path / "benchmarks" / "results")
    lines = [
        (1.0, "setup: .venv, PyTorch (torch==2.13.0) and the package"),
        (30.0, "building tutorial:   0%|"),
        (90.0, f"training '{name}' (runs/{name}/log.csv shows its progress)"),
        (690.0, f"checkpoint: runs/{name}/checkpoint.pt (10.0 min)"),
        (1050.0, f"wrote /x/{run.MODELS}/{name}.pt and /x/{run.MODELS}/{name}.json"),
        (1051.0, ".venv/bin/python benchmarks/evaluate.py --cache outputs/table1/cache"),
        (1200.0, "(make table1 ended)"),
    ]
    saved = {"torch": "torch==2.13.0", "jobs": 2, "cpu": 2300.0, "lines": lines}
    (tmp_path / run.SAVED).write_text(json.dumps(saved))
    written = {}
    monkeypatch.setattr(run, "write", lambda *a: written.setdefault("args", a))
    assert run.main(["--keep", str(tmp_path), "--reread"]) == 0
    name_, text, command, wall, cpu = written["args"]
    assert (name_, command, wall, cpu) == (
        "table1_run",
        "python benchmarks/table1_run.py",
        1200.0,
        2300.0,
    )
    assert f"| `{name}` | 10.0 | 6.0 | yes |" in text
    assert "**the whole `make table1`** | **20.0**" in text
    assert "largest difference from the shipped table: 0.000 mm" in text
    with pytest.raises(SystemExit):
        run.main(["--keep", str(tmp_path / "nothing"), "--reread"])


def test_torch_builds_times_each_interpreter_and_refuses_a_missing_one(monkeypatch):
    """benchmarks/torch_builds.py with this interpreter twice (as two builds), each also with
    its kernels named (ATEN_CPU_CAPABILITY=default): a row per case, a time per run and a
    ratio near 1 for the same build; a missing interpreter refused by name."""
    builds = _script("torch_builds")
    written = {}
    monkeypatch.setattr(builds.results, "write", lambda *a: written.setdefault("args", a))
    argv = ["--python", sys.executable, sys.executable, "--kernels", "default"]
    assert builds.main([*argv, "--rounds", "1", "--repeats", "1"]) == 0
    name, table, command = written["args"][:3]
    assert name == "torch_builds" and command.endswith("--kernels default --rounds 1 --repeats 1")
    rows = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line]
    assert rows[0].startswith("| case | torch ") and len(rows) == 1 + 6, rows
    assert rows[0].count(", DEFAULT (ms)") == 2, rows[0]  # the kernels each run used
    for row in rows[1:]:
        values = [float(c) for c in row.strip("| ").split(" | ")[1:]]
        assert len(values) == 4 + 3 and all(v > 0 for v in values[:4]), row
        assert 0.2 < values[5] < 5, row  # the same build and kernels as the first column
    with pytest.raises(SystemExit):
        builds.main(["--python", "/no/such/python"])
