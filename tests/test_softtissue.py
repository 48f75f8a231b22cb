"""Soft-tissue simulation: exactness, invariances, stability, history, calibration."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from data_synth.body import build_template, pose_template
from data_synth.motions import make_motion
from data_synth.softtissue import (
    RIGID_PARTS,
    TissueParams,
    integrate_oscillators,
    simulate,
    skin_acceleration,
    tissue_params,
    uniform_laplacian,
)
from data_synth.subjects import personal_offsets

FPS = 60.0


def _sphere(subdivisions: int = 3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.15)
    verts = torch.from_numpy(np.asarray(m.vertices)).double()
    faces = torch.from_numpy(np.asarray(m.faces)).long()
    return verts, faces


def _params(faces, n, freq_hz=3.0, zeta=0.15, gain=0.5, kappa=0.0, max_offset=0.05):
    return TissueParams(
        omega=np.full(n, 2 * math.pi * freq_hz),
        zeta=np.full(n, zeta),
        gain=np.full(n, gain),
        laplacian=uniform_laplacian(faces, n),
        kappa=kappa,
        max_offset=max_offset,
    )


def _rigid_clip(verts, positions, angles=None):
    """(N, V, 3) sphere moved rigidly to ``positions`` (N, 3), rotated about z by ``angles``."""
    x = verts[None].expand(len(positions), -1, -1).clone()
    if angles is not None:
        c, s = torch.cos(angles)[:, None], torch.sin(angles)[:, None]
        x0, y0 = x[..., 0].clone(), x[..., 1].clone()
        x[..., 0], x[..., 1] = c * x0 - s * y0, s * x0 + c * y0
    return x + positions[:, None, :]


def _normals(x):
    return torch.nn.functional.normalize(x - x.mean(dim=1, keepdim=True), dim=-1)


def _step_response(t, omega, zeta):
    """s(t) of s'' + 2 zeta omega s' + omega^2 s = 1, s(0) = s'(0) = 0."""
    sigma, wd = zeta * omega, omega * math.sqrt(1 - zeta**2)
    return (1 - np.exp(-sigma * t) * (np.cos(wd * t) + sigma / wd * np.sin(wd * t))) / omega**2


# ------------------------------------------------------------------ arrays and spheres


def test_uniform_laplacian_spectrum():
    _, faces = _sphere(2)
    n = int(faces.max()) + 1
    lap = uniform_laplacian(faces, n)
    assert lap.shape == (n, n)
    assert np.allclose(lap @ np.ones(n), 0.0)  # constants are in the kernel
    ev = np.linalg.eigvals(lap.toarray())
    assert np.abs(ev.imag).max() < 1e-9 and ev.real.min() > -1e-9 and ev.real.max() <= 2.0
    with pytest.raises(ValueError, match="faces"):
        uniform_laplacian(faces, n - 5)


def test_exact_integrator_matches_the_analytic_step_response():
    n, omega, zeta = 4, 2 * math.pi * 3.0, 0.15
    _, faces = _sphere(0)
    params = _params(faces, 12, kappa=0.0)
    u = np.ones((240, 12))
    s = integrate_oscillators(u, params, FPS)[:, :n]
    expected = _step_response(np.arange(240) / FPS, omega, zeta)
    assert np.abs(s - expected[:, None]).max() < 1e-12 * np.abs(expected).max() * 1e3
    # with a stiff membrane, a uniform field never stretches it: still exact
    stiff = _params(faces, 12, kappa=5e4)
    s = integrate_oscillators(u, stiff, FPS)
    assert np.abs(s - expected[:, None]).max() < 1e-9


def test_free_response_rings_at_the_configured_frequency():
    _, faces = _sphere(0)
    freq, zeta = 2.5, 0.1
    params = _params(faces, 12, freq_hz=freq, zeta=zeta, kappa=0.0)
    u = np.zeros((600, 12))
    u[:3] = 5.0  # a short push, then free oscillation
    s = integrate_oscillators(u, params, FPS)[:, 0]
    # zero crossings after the push, interpolated linearly between frames
    idx = np.nonzero(np.sign(s[4:-1]) != np.sign(s[5:]))[0] + 4
    crossings = idx + s[idx] / (s[idx] - s[idx + 1])
    measured = 1.0 / (2.0 * np.mean(np.diff(crossings)) / FPS)
    assert measured == pytest.approx(freq * math.sqrt(1 - zeta**2), rel=5e-3)


def test_no_motion_and_uniform_motion_give_zero_offsets():
    verts, faces = _sphere()
    n = len(verts)
    params = _params(faces, n, kappa=1e4)
    still = verts[None].expand(90, -1, -1)
    assert torch.equal(simulate(still, _normals(still), params), torch.zeros(90, n))
    t = torch.arange(90, dtype=torch.float64)[:, None] / FPS
    glide = _rigid_clip(verts, t * torch.tensor([0.8, -0.3, 1.5], dtype=torch.float64))
    assert simulate(glide, _normals(glide), params).abs().max() < 1e-9


def test_acceleration_by_central_differences():
    verts, _ = _sphere(0)
    t = torch.arange(20, dtype=torch.float64)[:, None] / FPS
    acc = torch.tensor([0.0, -9.81, 2.0], dtype=torch.float64)
    x = _rigid_clip(verts, 0.5 * acc * t**2)
    a = skin_acceleration(x, FPS)
    assert torch.allclose(a[1:-1], acc.expand(18, 12, 3), atol=1e-6)
    assert torch.equal(a[0], torch.zeros(12, 3)) and torch.equal(a[-1], torch.zeros(12, 3))


def test_simulate_is_driven_by_the_forcing_of_exercise_0_3():
    """The reference of Exercise 0.3 is the forcing `simulate` integrates, bit for bit, and
    it is -gain (n . a) for a rigid motion at constant acceleration (0 at the two ends)."""
    from minimal_autoavatar.course.exercises.nb00 import tissue_forcing

    verts, faces = _sphere(2)
    n = len(verts)
    gain = np.random.default_rng(0).uniform(0.0, 1.0, n)
    params = TissueParams(
        omega=np.full(n, 2 * math.pi * 3.0),
        zeta=np.full(n, 0.15),
        gain=gain,
        laplacian=uniform_laplacian(faces, n),
        kappa=1e3,
    )
    t = torch.arange(60, dtype=torch.float64)[:, None] / FPS
    hop = torch.stack((0.3 * t[:, 0], 0.1 * torch.sin(12 * t[:, 0]) ** 2, 0 * t[:, 0]), -1)
    for dtype in (torch.float64, torch.float32):  # pose_template gives float32
        x = _rigid_clip(verts, hop, angles=3.0 * t[:, 0] ** 2).to(dtype)
        normals = _normals(x)
        s = integrate_oscillators(tissue_forcing(x, normals, params.gain, FPS), params, FPS)
        m = params.max_offset
        driven = torch.from_numpy(m * np.tanh(s / m)).float()
        assert torch.equal(simulate(x, normals, params, FPS), driven)
        assert driven.abs().max() > 1e-3  # the clip does drive the tissue

    acc = torch.tensor([0.0, -9.81, 2.0], dtype=torch.float64)
    x = _rigid_clip(verts, 0.5 * acc * t**2)
    normals = _normals(x)
    want = -gain * (normals @ acc).numpy()
    want[[0, -1]] = 0.0
    assert np.allclose(tissue_forcing(x, normals, gain, FPS), want, atol=1e-6)


def test_offsets_are_causal_and_history_dependent_on_a_sphere():
    verts, faces = _sphere()
    n = len(verts)
    params = _params(faces, n, kappa=1e4)
    t = torch.arange(180, dtype=torch.float64) / FPS
    bounce = torch.zeros(180, 3, dtype=torch.float64)
    bounce[:, 1] = 0.06 * torch.sin(2 * math.pi * 2.0 * t) ** 2
    x = _rigid_clip(verts, bounce)
    s = simulate(x, _normals(x), params)
    # changing frames 120... leaves the offsets of frames 0-119 alone
    x2 = x.clone()
    x2[120:] += torch.tensor([0.0, 0.2, 0.0], dtype=torch.float64) * t[120:, None, None]
    s2 = simulate(x2, _normals(x2), params)
    assert torch.equal(s[:120], s2[:120]) and (s[120:] - s2[120:]).abs().max() > 1e-3
    # frame 90 is back at the start position; after bouncing its offsets are not zero
    assert bounce[90].abs().max() < 1e-12 and s[90].abs().max() > 3e-3


def test_no_blow_up_over_10000_frames():
    verts, faces = _sphere(2)
    n = len(verts)
    # a stiff membrane and mixed frequencies, the hardest case for the splitting
    rng = np.random.default_rng(0)
    params = TissueParams(
        omega=2 * math.pi * rng.uniform(2.0, 8.0, n),
        zeta=rng.uniform(0.1, 0.5, n),
        gain=rng.uniform(0.0, 1.0, n),
        laplacian=uniform_laplacian(faces, n),
        kappa=2e4,
    )
    t = torch.arange(10000, dtype=torch.float64) / FPS
    pos = torch.zeros(10000, 3, dtype=torch.float64)
    pos[:, 1] = 0.08 * torch.sin(2 * math.pi * 2.3 * t) ** 3
    pos[:, 0] = 0.05 * torch.sin(2 * math.pi * 0.7 * t)
    x = _rigid_clip(verts, pos, angles=0.6 * torch.sin(2 * math.pi * 1.1 * t))
    acc = skin_acceleration(x, FPS)
    drive = (_normals(x) * acc).sum(-1).numpy()
    s = integrate_oscillators(-params.gain * drive, params, FPS)
    assert np.isfinite(s).all()
    first, last = np.abs(s[:2000]).max(), np.abs(s[-2000:]).max()
    assert last < 1.5 * first < 0.05  # periodic forcing, bounded periodic response
    # white-noise forcing excites every mode of the membrane; once it stops, all of them
    # must die out (a growing mode of the splitting would take over instead)
    u = np.zeros((3000, n))
    u[:500] = rng.normal(0.0, 10.0, (500, n))
    s = integrate_oscillators(u, params, FPS)
    assert np.abs(s[-500:]).max() < 1e-6 * np.abs(s[:500]).max()


# ------------------------------------------------------------------ the real template

JUMP_PEAK_MM = (15.0, 40.0)  # the design range of jiggle peaks on jumps, millimetres


@pytest.fixture(scope="module")
def bodies():
    out = {}
    for name in ("A", "B"):
        template = build_template(name, "tiny")
        out[name] = (template, personal_offsets(template, name), tissue_params(template, name))
    return out


def _run(body, motion, seed=0, hold_frames=0, n_frames=240):
    template, offsets, params = body
    mot = make_motion(motion, n_frames, seed=seed, hold_frames=hold_frames)
    with torch.no_grad():
        verts, normals = pose_template(template, mot.local_quats, mot.root_trans, offsets)
    return simulate(verts, normals, params, fps=mot.fps), mot


def _soft(template):
    return template.soft_regions.max(dim=1).values > 0.5


def test_tissue_params_follow_the_regions(bodies):
    for name, (template, _, p) in bodies.items():
        assert p.num_verts == template.num_verts
        fat = template.soft_regions.max(dim=1).values.numpy() > 0.95
        muscle = template.soft_regions.sum(dim=1).numpy() < 0.01
        hz = p.omega / (2 * math.pi)
        assert 2.0 <= hz[fat].min() and hz[fat].max() <= 4.0, name
        assert 0.1 <= p.zeta[fat].min() and p.zeta[fat].max() <= 0.2, name
        assert 4.5 <= hz[muscle].min() and hz[muscle].max() <= 8.0, name
        assert 0.25 <= p.zeta[muscle].min() and p.zeta[muscle].max() <= 0.5, name
        # bone under the skin: no gain away from the part boundaries
        rigid = template.part_mask(*RIGID_PARTS).numpy()
        assert np.median(p.gain[rigid]) == 0.0 and p.gain[fat].min() > 0.1
        assert p.kappa > 0


def test_same_pose_different_history_different_surface(bodies):
    template, offsets, params = bodies["B"]
    s, mot = _run(bodies["B"], "jumping_jacks", n_frames=150)
    # the other history: standing still in the final pose all along
    still_q = mot.local_quats[-1:].expand(150, -1, -1)
    still_t = mot.root_trans[-1:].expand(150, -1)
    with torch.no_grad():
        verts, normals = pose_template(template, still_q, still_t, offsets)
    s_still = simulate(verts, normals, params)
    assert s_still.abs().max() < 1e-6
    diff = (s[-1] - s_still[-1]).abs()[_soft(template)]
    assert diff.max() > 5e-3 and (diff > 2e-3).float().mean() > 0.05


@pytest.mark.parametrize("subject", ["A", "B"])
@pytest.mark.parametrize("motion", ["jumping_jacks", "one_leg_jump", "light_hopping"])
def test_jumps_jiggle_by_a_few_centimetres(bodies, subject, motion):
    template = bodies[subject][0]
    s, _ = _run(bodies[subject], motion)
    peak = 1000 * s[:, _soft(template)].abs().max().item()
    lo, hi = JUMP_PEAK_MM
    assert lo <= peak <= hi, (
        f"subject {subject}, {motion}: soft-tissue peak {peak:.1f} mm is outside "
        f"[{lo}, {hi}] mm; retune Subject.fat_gain in data_synth/subjects.py (the peak "
        "scales linearly with the gains)."
    )
    rigid = template.part_mask("head").numpy()
    assert 1000 * s[:, rigid].abs().max().item() < 0.3 * peak


def test_jiggle_decays_after_the_motion_stops(bodies):
    # subject B has the softest, least damped tissue: the slowest decay
    template = bodies["B"][0]
    s, mot = _run(bodies["B"], "one_leg_jump", n_frames=240, hold_frames=120)
    soft = s[:, _soft(template)].abs()
    peak = soft[: mot.n_active].max()
    after = soft[mot.n_active + 90 :].max()  # 1.5 to 2 s after the stop
    assert after < 0.1 * peak


def test_offsets_stay_bounded_by_the_soft_limit(bodies):
    template, offsets, p = bodies["A"]
    loud = TissueParams(p.omega, p.zeta, 50.0 * p.gain, p.laplacian, p.kappa, p.max_offset)
    mot = make_motion("one_leg_jump", 200, seed=1)
    with torch.no_grad():
        verts, normals = pose_template(template, mot.local_quats, mot.root_trans, offsets)
    s = simulate(verts, normals, loud)
    assert torch.isfinite(s).all() and s.abs().max() <= p.max_offset


def test_errors_name_the_argument():
    verts, faces = _sphere(0)
    with pytest.raises(ValueError, match="zeta"):
        _params(faces, 12, zeta=1.2)
    p = _params(faces, 12)
    x = verts[None].expand(5, -1, -1)
    with pytest.raises(ValueError, match="vertices"):
        simulate(x[:, :10], _normals(x)[:, :10], p)
    with pytest.raises(ValueError, match="normals"):
        simulate(x, _normals(x)[:4], p)


def test_the_softer_subject_jiggles_more(bodies):
    # Subject B (lower frequencies, less damping) responds more to the same motion than A.
    mean = {}
    for name in ("A", "B"):
        s, _ = _run(bodies[name], "jumping_jacks")
        mean[name] = s[:, _soft(bodies[name][0])].abs().mean().item()
    assert mean["B"] > 1.2 * mean["A"], mean
