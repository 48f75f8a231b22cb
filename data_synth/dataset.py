"""The dataset: presets, splits, the on-disk cache with its manifest, and loading.

One sequence is one subject performing one motion. Building it runs the whole world:

    motion (true pose) -> posed template + personal offsets -> soft-tissue dynamics
    -> true surface -> virtual depth cameras -> raw scan -> surface samples
    true pose -> smooth fitting errors -> fitted pose (all a model ever sees)

The world knows nothing of the method that learns from it. It stores two things per
sequence, in two files:

* what a capture gives (`Sequence`, ``<motion>.npz``): the fitted poses, and the raw scans'
  surface samples with normals. A raw scan mesh is not stored: every frame's scan is drawn
  from its own seed, so :meth:`Dataset.scan` / :meth:`Dataset.scans` regenerate it bit for
  bit (a method computes its training targets from them);
* what no capture gives (`Oracle`, ``<motion>.oracle.npz``): the true poses and the true
  soft-tissue offsets, from which the true surface in template topology is recomputed
  exactly. Only oracle metrics and figures read it.

Files: ``<root>/<preset>/<subject>/<motion>.npz``, ``<motion>.oracle.npz`` and
``<root>/<preset>/manifest.json`` (format version, config, seed, generator version,
per-file sha256). The manifest is written last, so an interrupted build never looks
complete; a file that is missing, truncated or corrupt is named, and only its sequence is
rebuilt (`repair`). A dataset may be built in parts: ``Dataset(preset, sequences=[...])``
builds (and checks) only the sequences it is given, the manifest lists the files built so
far, and a later ``Dataset(preset)`` builds the rest, keeping them. The root is, in order:
the ``root`` argument, ``$AUTOAVATAR_DATA``, ``data/`` in a source checkout,
``~/.cache/minimal-autoavatar``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import multiprocessing
import os
import time
import zipfile
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from .body import Template, build_template, pose_template
from .fits import fit_poses
from .motions import MOTION_NAMES, make_motion
from .scanner import Scan, ScannerConfig, sample_scan_surface, scan_mesh
from .softtissue import simulate, tissue_params
from .subjects import SUBJECTS, get_subject, personal_offsets

FORMAT_VERSION = 2
DATA_ENV = "AUTOAVATAR_DATA"
_REPO = Path(__file__).resolve().parent.parent


class DatasetError(RuntimeError):
    """The dataset on disk is missing, incomplete, corrupt or stale."""


@dataclass(frozen=True)
class DatasetConfig:
    """Everything that determines a dataset's bytes (with the generator's code)."""

    preset: str
    template_size: str
    subjects: tuple[str, ...]
    motions: tuple[str, ...]
    n_frames: int  # per sequence, at ``fps``
    n_surface_samples: int  # scan surface points with normals stored per frame
    scanner: ScannerConfig = field(default_factory=ScannerConfig)
    fps: float = 60.0
    ramp_s: float = 0.4  # each motion starts at rest and ramps in over this time
    seed: int = 0
    # Paper Sec. 4.1: the second halves of these motions form the interpolation set.
    interpolation_motions: tuple[str, ...] = ("chicken_wings", "running_on_spot")
    # ...and one motion per subject, never trained on, the extrapolation set.
    extrapolation_motion: tuple[tuple[str, str], ...] = (
        ("A", "one_leg_jump"),
        ("B", "one_leg_loose"),
    )

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


PRESETS: dict[str, DatasetConfig] = {
    # unit tests and fast mode: seconds. Four motions only, so both subjects extrapolate
    # to one_leg_jump (the tutorial and full presets follow the paper's splits exactly).
    "tiny": DatasetConfig(
        preset="tiny",
        template_size="tiny",
        subjects=("A", "B"),
        motions=("chicken_wings", "running_on_spot", "jumping_jacks", "one_leg_jump"),
        n_frames=36,
        n_surface_samples=1500,
        scanner=ScannerConfig(image_size=(64, 48)),
        ramp_s=0.25,
        extrapolation_motion=(("A", "one_leg_jump"), ("B", "one_leg_jump")),
    ),
    # the notebooks and the shipped tutorial model
    "tutorial": DatasetConfig(
        preset="tutorial",
        template_size="tutorial",
        subjects=("A", "B"),
        motions=MOTION_NAMES,
        n_frames=120,
        n_surface_samples=4000,
    ),
    # paper-like frame counts (DFaust sequences are a few hundred frames)
    "full": DatasetConfig(
        preset="full",
        template_size="large",
        subjects=("A", "B"),
        motions=MOTION_NAMES,
        n_frames=360,
        n_surface_samples=10000,
        scanner=ScannerConfig(image_size=(192, 144)),
    ),
}


def get_config(preset: str) -> DatasetConfig:
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}.")
    return PRESETS[preset]


def default_root() -> Path:
    """Where datasets live unless told otherwise (see the module docstring)."""
    if os.environ.get(DATA_ENV):
        return Path(os.environ[DATA_ENV]).expanduser()
    if (_REPO / "pyproject.toml").exists():
        return _REPO / "data"
    return Path.home() / ".cache" / "minimal-autoavatar"


def generator_version() -> str:
    """sha256 of the world's source code and of the shared layer it builds on
    (`geometry3d`: rotations, normals, ray casting): data built by other code is stale."""
    import geometry3d

    h = hashlib.sha256()
    here = Path(__file__).parent
    sources = [p for p in sorted(here.glob("*.py")) if p.name not in ("__main__.py", "stats.py")]
    sources += sorted(Path(geometry3d.__file__).parent.glob("*.py"))
    for path in sources:  # __main__.py and stats.py write no data
        # line endings normalised: a checkout with CRLF (git on Windows) is the same code
        h.update(path.name.encode() + b"\0" + path.read_bytes().replace(b"\r\n", b"\n"))
    return h.hexdigest()[:16]


# --------------------------------------------------------------------------- splits


@dataclass(frozen=True)
class Clip:
    """Frames ``[start, stop)`` of one sequence."""

    subject: str
    motion: str
    start: int
    stop: int

    @property
    def n_frames(self) -> int:
        return self.stop - self.start


def splits(config: DatasetConfig) -> dict[str, list[Clip]]:
    """The paper's protocol (Sec. 4.1) for every subject: ``train``, ``interpolation``
    (second halves of the interpolation motions; their first halves are trained on)
    and ``extrapolation`` (one motion per subject that is never trained on)."""
    extrap = dict(config.extrapolation_motion)
    out: dict[str, list[Clip]] = {"train": [], "interpolation": [], "extrapolation": []}
    half = config.n_frames // 2
    for s in config.subjects:
        for m in config.motions:
            if m == extrap.get(s):
                out["extrapolation"].append(Clip(s, m, 0, config.n_frames))
            elif m in config.interpolation_motions:
                out["train"].append(Clip(s, m, 0, half))
                out["interpolation"].append(Clip(s, m, half, config.n_frames))
            else:
                out["train"].append(Clip(s, m, 0, config.n_frames))
    return out


# ---------------------------------------------------------------------- generation


def _seed(config: DatasetConfig, subject: str, motion: str) -> np.random.SeedSequence:
    # Names, not list positions, so adding a motion to a preset changes no other sequence.
    key = [config.seed] + list(f"{subject}/{motion}".encode())
    return np.random.SeedSequence(key)


def _frame_rngs(config: DatasetConfig, subject: str, motion: str) -> list[np.random.Generator]:
    seq = _seed(config, subject, motion).spawn(config.n_frames + 2)
    return [np.random.default_rng(s) for s in seq[2:]]


def _motion_and_fit(config: DatasetConfig, subject: str, motion: str):
    seq = _seed(config, subject, motion).spawn(config.n_frames + 2)
    motion_seed = int(seq[0].generate_state(1)[0])
    mot = make_motion(
        motion, config.n_frames, fps=config.fps, seed=motion_seed, ramp_s=config.ramp_s
    )
    fq, ft = fit_poses(mot.local_quats, mot.root_trans, np.random.default_rng(seq[1]))
    return mot, fq, ft


def true_surface_from(template: Template, offsets: torch.Tensor, quats, trans, dynamic):
    """The true surface in template topology: template + personal offsets, posed with the
    true pose, plus the dynamic offsets along the posed normals. Returns (N, V, 3)."""
    verts, normals = pose_template(template, quats, trans, rest_offsets=offsets)
    return verts + dynamic[..., None] * normals


def build_frame(config: DatasetConfig, true_verts, faces, rng):
    """One frame of a build, every draw from ``rng``: the raw scan of the true surface
    (V, 3) and its ``config.n_surface_samples`` surface points with normals. Returns
    (scan, points, normals). The scan is drawn first, so that `Dataset.scan` regenerates
    it from a fresh generator of the same seed."""
    scan = scan_mesh(true_verts, faces, config.scanner, rng)
    points, normals = sample_scan_surface(scan, config.n_surface_samples, rng)
    return scan, points, normals


def generate_sequence(
    config: DatasetConfig,
    subject: str,
    motion: str,
    progress=None,
    template: Template | None = None,
) -> dict:
    """All stored arrays of one sequence (numpy, float32 unless noted): {"capture": the
    arrays of `Sequence`, "oracle": those of `Oracle`}.

    template: the subject's template at ``config.template_size`` if the caller already has
    it (a build's worker gets it from the one that built it); built (or taken from the
    cache) here otherwise. The result does not depend on where it was built.
    """
    subj = get_subject(subject)
    if template is None:
        template = build_template(subj, config.template_size)
    elif (template.name, template.size) != (subj.name, config.template_size):
        raise ValueError(
            f"template is {template.name!r} at size {template.size!r}; this sequence needs "
            f"{subj.name!r} at {config.template_size!r}."
        )
    offsets = personal_offsets(template, subj)
    mot, fit_q, fit_t = _motion_and_fit(config, subject, motion)
    with torch.no_grad():
        skinned, normals = pose_template(template, mot.local_quats, mot.root_trans, offsets)
        dynamic = simulate(skinned, normals, tissue_params(template, subj), fps=config.fps)
        # Stored as float32; the true surface is computed from exactly what is stored so
        # that Dataset.scan() regenerates this build's scans bit for bit. It is
        # true_surface_from(template, offsets, mot.local_quats, mot.root_trans, dynamic),
        # whose posing is the one just done (same inputs, same bits): not done twice.
        dynamic = torch.as_tensor(dynamic, dtype=torch.float32)
        true_verts = skinned + dynamic[..., None] * normals
    faces = template.faces.numpy()
    n, s = config.n_frames, config.n_surface_samples
    points = np.zeros((n, s, 3), np.float32)
    point_normals = np.zeros((n, s, 3), np.float16)
    n_scan_points = np.zeros(n, np.int32)
    for f, rng in enumerate(_frame_rngs(config, subject, motion)):
        scan, p, pn = build_frame(config, true_verts[f].numpy(), faces, rng)
        points[f], point_normals[f] = p, pn.astype(np.float16)
        n_scan_points[f] = len(scan.points)
        if progress is not None:
            progress.update(1)
    capture = {
        "fit_quats": fit_q.numpy().astype(np.float32),
        "fit_trans": fit_t.numpy().astype(np.float32),
        "scan_points": points,
        "scan_normals": point_normals,
        "n_scan_points": n_scan_points,
    }
    oracle = {
        "true_quats": mot.local_quats.numpy().astype(np.float32),
        "true_trans": mot.root_trans.numpy().astype(np.float32),
        "dynamic_offsets": dynamic.numpy().astype(np.float32),
    }
    return {"capture": capture, "oracle": oracle}


def _write_npz(path: Path, arrays: dict) -> None:
    """An uncompressed .npz with fixed timestamps, so the same arrays give the same bytes,
    written to a temporary file and renamed into place (never half a file)."""
    tmp = path.with_suffix(".npz.tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            zf.writestr(
                zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), buf.getvalue()
            )
    os.replace(tmp, path)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def _single_threaded_children():
    """Processes started inside get one BLAS / OpenMP thread each.

    The thread pools of numpy's BLAS read these variables when the library loads, which in
    a spawned worker happens while it unpickles its first task, before any initializer
    runs: set in the worker they come too late, and every worker would run as many BLAS
    threads as there are cores, fighting the other workers for them (about 2.7x slower).
    A child copies the parent's environment when it starts, so they are set here, around
    the pool, and restored afterwards.
    """
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update(dict.fromkeys(_THREAD_VARS, "1"))
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _usable_cores() -> int:
    """The cores this process may run on (a container or ``taskset`` may allow fewer than
    the machine has)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _default_workers(frames: int) -> int:
    """Processes for a build of ``frames`` frames: one per usable core, or this process alone
    for fewer than 300 (a worker's start, importing torch, costs about as much as 50 frames,
    and the tiny preset's 288 are done in seconds)."""
    return 1 if frames < 300 else _usable_cores()


def _single_threaded(counter=None) -> None:
    """A worker's initializer: one thread for torch, and, where the system allows it, one
    core for the whole process. Embree (the ray casting) builds each scene with a thread
    pool as large as the process's set of cores; with every worker's pool spread over all
    cores, each scene build costs about twice its single-threaded time in waiting (measured
    on 2 cores). Worker k takes the k-th allowed core."""
    os.environ.update(dict.fromkeys(_THREAD_VARS, "1"))
    torch.set_num_threads(1)
    if counter is not None and hasattr(os, "sched_setaffinity"):
        with counter.get_lock():
            k = counter.value
            counter.value += 1
        cores = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cores[k % len(cores)]})


def sequence_files(subject: str, motion: str) -> tuple[str, str]:
    """The two files of a sequence, relative to the preset's folder: (capture, oracle)."""
    return f"{subject}/{motion}.npz", f"{subject}/{motion}.oracle.npz"


def _write_sequence(
    folder: Path,
    config: DatasetConfig,
    subject: str,
    motion: str,
    bar=None,
    template: Template | None = None,
):
    arrays = generate_sequence(config, subject, motion, bar, template)
    capture, oracle = sequence_files(subject, motion)
    _write_npz(folder / capture, arrays["capture"])
    _write_npz(folder / oracle, arrays["oracle"])


def _jobs(config: DatasetConfig) -> list[tuple[str, str]]:
    return [(s, m) for s in config.subjects for m in config.motions]


NOT_BUILT = "is not built yet"  # the problem of a file a build in parts has not made yet


def _names(pairs) -> str:
    """ "A/hips, B/knees": (subject, motion) pairs as the messages name them."""
    return ", ".join(f"{s}/{m}" for s, m in pairs)


def _sequences(config: DatasetConfig, sequences=None) -> list[tuple[str, str]]:
    """The (subject, motion) pairs of ``sequences`` (default: every one of the preset), in
    the preset's order, each checked to be one of the preset's."""
    jobs = _jobs(config)
    if sequences is None:
        return jobs
    asked = {tuple(pair) for pair in sequences}
    unknown = sorted(asked - set(jobs))
    if unknown or not asked:
        raise ValueError(
            "sequences must be (subject, motion) pairs of the preset: subjects "
            f"{list(config.subjects)}, motions {list(config.motions)}; got "
            + (f"{unknown}" if unknown else "none")
            + "."
        )
    return [job for job in jobs if job in asked]


def build(
    preset: str = "tutorial",
    root: str | Path | None = None,
    quiet: bool = False,
    workers: int | None = None,
    only: list[tuple[str, str]] | None = None,
) -> Path:
    """Generate a preset's dataset under ``root``; returns the preset's folder.

    Deterministic: the same preset and code write byte-identical files, whatever the
    number of ``workers`` (processes; default: one per usable core, one for small presets).
    only: (subject, motion) pairs to (re)generate, keeping the other files of the manifest
    as they are (`repair` passes the broken ones and those not built yet); default: every
    sequence. The manifest lists the sequences built, now or before.
    """
    config = get_config(preset)
    folder = Path(root or default_root()) / preset
    folder.mkdir(parents=True, exist_ok=True)
    manifest_path = folder / "manifest.json"
    generator = generator_version()  # of the code that runs now, not of later edits
    kept = {}  # the files of an earlier build of the same data, which `only` keeps
    if only is not None and manifest_path.exists():
        with contextlib.suppress(json.JSONDecodeError):
            old = json.loads(manifest_path.read_text())
            same = (FORMAT_VERSION, config.to_json(), generator)
            if (old.get("format_version"), old.get("config"), old.get("generator")) == same:
                kept = old.get("files", {})
    manifest_path.unlink(missing_ok=True)  # incomplete until the new manifest is written
    t0 = time.perf_counter()
    jobs = _sequences(config, only)
    for subject in config.subjects:
        (folder / subject).mkdir(exist_ok=True)
    total = len(jobs) * config.n_frames
    # Sequences are independent: one process per core, each single-threaded (BLAS and
    # torch threads would only compete for the same cores). Small builds stay in-process.
    if workers is None:
        workers = _default_workers(total)
    workers = max(1, min(workers, len(jobs)))
    threads = torch.get_num_threads()
    verb = "building" if only is None else "repairing"
    with tqdm(total=total, desc=f"{verb} {preset}", unit="frame", disable=quiet) as bar:
        if workers == 1:
            torch.set_num_threads(1)  # small per-frame tensors: threads only add overhead
            try:
                for subject, motion in jobs:
                    _write_sequence(folder, config, subject, motion, bar)
            finally:
                torch.set_num_threads(threads)
        else:
            ctx = multiprocessing.get_context("spawn")
            subjects = sorted({s for s, _ in jobs})
            with (
                _single_threaded_children(),
                ProcessPoolExecutor(
                    workers, ctx, initializer=_single_threaded, initargs=(ctx.Value("i", 0),)
                ) as pool,
            ):
                # Each template is built once, by one worker, in parallel with the others,
                # and handed to every job of its subject (otherwise every worker builds
                # every subject's template).
                sizes = [config.template_size] * len(subjects)
                built = pool.map(build_template, subjects, sizes)
                templates = dict(zip(subjects, built, strict=True))
                # Longest first (the cost of a frame grows with the template), so that the
                # workers finish together; a stable sort keeps the order of equal jobs.
                order = sorted(jobs, key=lambda job: -templates[job[0]].num_verts)
                futures = [
                    pool.submit(_write_sequence, folder, config, s, m, None, templates[s])
                    for s, m in order
                ]
                for fut in as_completed(futures):
                    fut.result()
                    bar.update(config.n_frames)
    files = {}  # the sequences built now, and those kept (of a build in parts)
    written = {rel for job in jobs for rel in sequence_files(*job)}
    for job in _jobs(config):
        for rel in sequence_files(*job):
            if rel in written:
                files[rel] = {
                    "sha256": _sha256(folder / rel), "bytes": (folder / rel).stat().st_size
                }  # fmt: skip
            elif rel in kept:
                files[rel] = kept[rel]
    manifest = {
        "format_version": FORMAT_VERSION,
        "preset": preset,
        "seed": config.seed,
        "generator": generator,
        "config": config.to_json(),
        "files": files,
    }
    tmp = manifest_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, manifest_path)
    if not quiet:
        size = sum(files[rel]["bytes"] for rel in written) / 2**20
        print(
            f"{preset}: {len(jobs)} sequences ({len(written)} files), {total} frames, "
            f"{size:.1f} MiB in {time.perf_counter() - t0:.1f} s -> {folder}"
        )
    return folder


# -------------------------------------------------------------------------- loading


def _check(
    preset: str, root, check_hashes: bool, sequences=None
) -> tuple[list[str], dict[str, str]]:
    """(problems of the whole preset, {file: its problem}) for ``sequences`` (default: every
    one); both empty: ready to use. A file of those sequences that the manifest does not list
    is one not built yet (a build in parts)."""
    config = get_config(preset)
    wanted = {rel for job in _sequences(config, sequences) for rel in sequence_files(*job)}
    folder = Path(root or default_root()) / preset
    path = folder / "manifest.json"
    if not path.exists():
        return [f"no dataset at {folder} (no manifest.json)"], {}
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        return [f"{path} is not valid JSON ({err})"], {}
    problems = []
    if manifest.get("format_version") != FORMAT_VERSION:
        problems.append(
            f"format version {manifest.get('format_version')}, expected {FORMAT_VERSION}"
        )
    if manifest.get("config") != config.to_json():
        problems.append("built with another configuration of this preset (stale)")
    if manifest.get("generator") != generator_version():
        problems.append("built by another version of data_synth (stale)")
    expected = {rel for job in _jobs(config) for rel in sequence_files(*job)}
    files = manifest.get("files", {})
    if not set(files) <= expected:
        problems.append("the manifest lists files that the preset does not have")
    broken = {rel: f"{rel} {NOT_BUILT}" for rel in sorted(wanted - set(files))}
    listed = {rel: meta for rel, meta in files.items() if rel in wanted}
    return problems, {**broken, **check_files(folder, listed, check_hashes)}


def check_files(folder: Path, files: dict, check_hashes: bool = True) -> dict[str, str]:
    """{file: its problem} for the files of a manifest ({relative path: {"bytes", "sha256"}})
    under ``folder`` that are missing, of another size or (check_hashes) other bytes."""
    broken = {}
    for rel, meta in files.items():
        p = folder / rel
        if not p.exists():
            broken[rel] = f"{rel} is missing"
        elif p.stat().st_size != meta["bytes"]:
            size = p.stat().st_size
            broken[rel] = f"{rel} has {size} bytes, expected {meta['bytes']} (truncated?)"
        elif check_hashes and _sha256(p) != meta["sha256"]:
            broken[rel] = f"{rel} does not match its sha256 (corrupt or modified)"
    return broken


def verify(
    preset: str, root: str | Path | None = None, check_hashes: bool = True, sequences=None
) -> list[str]:
    """Problems with a preset's files on disk, of ``sequences`` (default: every one; empty
    list: ready to use)."""
    problems, broken = _check(preset, root, check_hashes, sequences)
    return problems + list(broken.values())


def repair(
    preset: str, root: str | Path | None = None, quiet: bool = False, sequences=None
) -> list[str]:
    """Make a preset's dataset usable (its ``sequences``, default every one), doing as little
    as possible: nothing when it verifies; only the sequences not built yet or with a
    missing, truncated or corrupt file when the rest of it is sound; a fresh build of those
    asked for otherwise. Returns the problems it found (empty: nothing done)."""
    problems, broken = _check(preset, root, True, sequences)
    if problems:
        if not quiet:
            print(f"The '{preset}' dataset needs building ({problems[0]}); building it now.")
        build(preset, root, quiet=quiet, only=sequences)
    elif broken:
        jobs = _jobs(get_config(preset))
        only = [j for j in jobs if any(f in broken for f in sequence_files(*j))]
        names = _names(only)
        damaged = [p for p in broken.values() if not p.endswith(NOT_BUILT)]
        if not quiet and damaged:
            print(
                f"The '{preset}' dataset has {len(damaged)} broken file(s) ("
                + "; ".join(damaged)
                + f"); rebuilding {names} only."
            )
        elif not quiet:
            print(f"Building the {len(only)} sequence(s) of '{preset}' not built yet: {names}.")
        build(preset, root, quiet=quiet, only=only)
    return problems + list(broken.values())


def manifest_hash(preset: str, root: str | Path | None = None) -> str:
    """Names the data a model was trained on by what determines it: a sha256 of the
    manifest's format version and configuration, not of the code that wrote the files (a
    faster generator that writes the same data keeps trained models valid;
    tests/test_dataset.py fails on a change of data_synth that moves the data) nor of their
    bytes. The same code and configuration can write slightly different floats on another
    processor (the tiny preset's scans built on an AMD EPYC with AVX2 differ in their bytes
    from those pinned on an earlier machine; its oracle files do not), and a model trained
    on one machine's build is valid on another's. The per-file sha256 in the manifest still
    catches a file that is truncated or corrupt on disk (`check_files`)."""
    manifest = json.loads((Path(root or default_root()) / preset / "manifest.json").read_text())
    content = {k: manifest[k] for k in ("format_version", "config")}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class Sequence:
    """What a capture of one sequence gives, as torch tensors (see :func:`generate_sequence`).

    fit_quats (N, 24, 4), fit_trans (N, 3): the fitted poses, the model's only pose input.
    scan_points, scan_normals (N, S, 3): raw scan surface samples and their estimated normals.
    n_scan_points (N,): raw scan size per frame.
    The raw scans themselves: `Dataset.scans`. The truth behind them: `Oracle`.
    """

    subject: str
    motion: str
    fit_quats: torch.Tensor
    fit_trans: torch.Tensor
    scan_points: torch.Tensor
    scan_normals: torch.Tensor
    n_scan_points: torch.Tensor

    @property
    def n_frames(self) -> int:
        return self.fit_quats.shape[0]


@dataclass
class Oracle:
    """What no capture gives, for oracle metrics and figures only.

    true_quats (N, 24, 4), true_trans (N, 3): the true poses (the fitted ones are these
    plus smooth fitting errors). dynamic_offsets (N, V): the true soft-tissue offsets along
    the posed normals, metres (`Dataset.true_surface` poses them).
    """

    subject: str
    motion: str
    true_quats: torch.Tensor
    true_trans: torch.Tensor
    dynamic_offsets: torch.Tensor


def _load_npz(path: Path) -> dict[str, torch.Tensor]:
    with np.load(path) as z:
        return {
            k: torch.from_numpy(z[k].astype(np.float32) if z[k].dtype == np.float16 else z[k])
            for k in z.files
        }


class Dataset:
    """A verified dataset on disk. ``Dataset("tutorial")`` builds it first when missing or
    stale, and rebuilds only the broken sequences when a file is missing or corrupt
    (`repair`); ``build_if_needed=False`` raises :class:`DatasetError` instead."""

    def __init__(
        self,
        preset: str = "tutorial",
        root=None,
        build_if_needed: bool = True,
        check_hashes: bool = True,
        sequences=None,
    ):
        self.config = get_config(preset)
        self.preset = preset
        self.root = Path(root or default_root())
        self.folder = self.root / preset
        # the (subject, motion) pairs this object reads (default: all), the only ones checked
        # and built: a program that needs two sequences waits for those two
        self.sequences = _sequences(self.config, sequences)
        problems = verify(preset, self.root, check_hashes, sequences)
        if problems:
            if not build_if_needed:
                raise DatasetError(
                    f"The '{preset}' dataset at {self.folder} cannot be used: "
                    + "; ".join(problems)
                    + f". Rebuild it with: python -m data_synth build --preset {preset}"
                    + (f" --root {self.root}" if root else "")
                )
            repair(preset, self.root, sequences=sequences)
        self.splits = splits(self.config)
        self._cache: dict[tuple[str, str], Sequence] = {}
        self._oracle: dict[tuple[str, str], Oracle] = {}

    def __repr__(self) -> str:
        c = self.config
        return (
            f"Dataset({self.preset!r}: {len(c.subjects)} subjects x {len(c.motions)} motions "
            f"x {c.n_frames} frames at {c.fps:g} fps, at {self.folder}"
            + ("" if self.sequences == _jobs(c) else
               f"; opened for {_names(self.sequences)}")
            + ")"
        )  # fmt: skip

    @cached_property
    def manifest_hash(self) -> str:
        return manifest_hash(self.preset, self.root)

    def template(self, subject: str) -> Template:
        """The subject's template body (the fitted SMPL analogue)."""
        return build_template(get_subject(subject), self.config.template_size)

    def personal_offsets(self, subject: str) -> torch.Tensor:
        """(V,) metres: where the subject's true surface sits off the template at rest."""
        return personal_offsets(self.template(subject), get_subject(subject))

    def check_names(self, subject: str, motion: str) -> None:
        if subject not in self.config.subjects or motion not in self.config.motions:
            raise ValueError(
                f"no sequence {subject}/{motion} in '{self.preset}': subjects "
                f"{list(self.config.subjects)}, motions {list(self.config.motions)}."
            )
        if (subject, motion) not in self.sequences:
            raise ValueError(
                f"{subject}/{motion} is not among the sequences this Dataset was opened with "
                f"({_names(self.sequences)}): open "
                f"Dataset({self.preset!r}) for every sequence, or pass it in sequences."
            )

    def sequence(self, subject: str, motion: str) -> Sequence:
        """What the capture of subject/motion gives (fitted poses, scan samples)."""
        self.check_names(subject, motion)
        key = (subject, motion)
        if key not in self._cache:
            arrays = _load_npz(self.folder / sequence_files(subject, motion)[0])
            self._cache[key] = Sequence(subject, motion, **arrays)
        return self._cache[key]

    def oracle(self, subject: str, motion: str) -> Oracle:
        """The truth behind subject/motion (true poses, true soft-tissue offsets)."""
        self.check_names(subject, motion)
        key = (subject, motion)
        if key not in self._oracle:
            arrays = _load_npz(self.folder / sequence_files(subject, motion)[1])
            self._oracle[key] = Oracle(subject, motion, **arrays)
        return self._oracle[key]

    def true_surface(self, subject: str, motion: str) -> torch.Tensor:
        """(N, V, 3) metres: the true surface in template topology, every frame (oracle)."""
        truth = self.oracle(subject, motion)
        template = self.template(subject)
        with torch.no_grad():
            return true_surface_from(
                template,
                self.personal_offsets(subject),
                truth.true_quats,
                truth.true_trans,
                truth.dynamic_offsets,
            )

    def fitted_body(self, subject: str, motion: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, V, 3) vertices and normals of the template posed with the fitted poses."""
        seq = self.sequence(subject, motion)
        with torch.no_grad():
            return pose_template(self.template(subject), seq.fit_quats, seq.fit_trans)

    def scan(self, subject: str, motion: str, frame: int) -> Scan:
        """The raw scan of one frame, regenerated from its seed (identical to the build's)."""
        if not 0 <= frame < self.config.n_frames:
            raise ValueError(f"frame must be in [0, {self.config.n_frames}), got {frame}.")
        return next(self.scans(subject, motion, frames=[frame]))

    def scans(self, subject: str, motion: str, frames=None) -> Iterator[Scan]:
        """The raw scans of subject/motion, one per frame of ``frames`` (default: all), each
        regenerated from its seed (identical to the build's), the true surface posed once."""
        self.check_names(subject, motion)
        frames = range(self.config.n_frames) if frames is None else frames
        verts = self.true_surface(subject, motion).numpy()
        rngs = _frame_rngs(self.config, subject, motion)
        faces = self.template(subject).faces.numpy()
        for f in frames:
            yield scan_mesh(verts[f], faces, self.config.scanner, rngs[f])


def available_subjects() -> list[str]:
    return sorted(SUBJECTS)
