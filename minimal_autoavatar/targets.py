"""The training targets: the signed heights of the fitted template on every raw scan.

Stage 1 of the paper (Sec. 3.4) feeds the network "ground-truth" signed heights H*_t,
measured on the raw scans; every heights loss and metric of this package compares with
them too. They are the method's preprocessing, not part of the data: for each frame, the
world gives the raw scan (`data_synth.dataset.Dataset.scans`, regenerated bit for bit from
its seed) and the fitted pose (`Dataset.fitted_body`), and the observer points of the
posed template are searched against the scan mesh by ray casting
(`observer.signed_heights_from_mesh`, range [H_MIN, H_MAX]): H*_t (V,), metres, h_min
where no crossing was found (holes, silhouettes).

They are cached beside the dataset, ``<root>/<preset>.heights/``: ``<subject>/<motion>.npy``
(N, V) float32 per sequence and ``manifest.json`` with the version of the code that computes
them (`version`: this module, ``observer.py`` and `geometry3d`), the search range, and per
file its sha256 and the hash of the data it was computed from (`data_hash`). The cache is
rebuilt when that code or the range changes; a sequence whose data was rebuilt, or whose
file is missing, truncated or corrupt, is named and only it is recomputed, and the
sequences of a dataset opened for some of them (`Dataset`'s ``sequences``) are the only ones
computed, the others left for later. ``scan_heights(dataset, subject, motion)`` checks,
builds when needed and loads; a first build of the tutorial preset takes about a minute and a
half on 2 cores (about 0.05 s to re-scan a frame and 0.03 s to search its heights).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import time
import weakref
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from data_synth.dataset import (
    Dataset,
    DatasetError,
    _default_workers,
    _sha256,
    _single_threaded,
    _single_threaded_children,
    check_files,
    sequence_files,
)
from minimal_autoavatar.observer import H_MAX, H_MIN, signed_heights_from_mesh

__all__ = ["ScanHeights", "scan_heights", "version", "data_hash", "build", "folder"]

FORMAT_VERSION = 2


def version() -> str:
    """sha256 of the code that computes the heights (this module, the observer search,
    the shared geometry and ray casting): heights computed by other code are stale."""
    import geometry3d

    h = hashlib.sha256()
    here = Path(__file__).parent
    sources = [here / "targets.py", here / "observer.py"]
    sources += sorted(Path(geometry3d.__file__).parent.glob("*.py"))
    for path in sources:
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:16]


def folder(dataset: Dataset) -> Path:
    """Where the heights of ``dataset`` are cached: beside its folder."""
    return dataset.root / f"{dataset.preset}.heights"


def _settings() -> dict:
    return {"h_min": H_MIN, "h_max": H_MAX}


def sequence_heights(dataset: Dataset, subject: str, motion: str, bar=None) -> np.ndarray:
    """(N, V) float32, metres: the signed heights of the fitted template on each raw scan of
    subject/motion (computed, not cached: `scan_heights` caches)."""
    verts, normals = dataset.fitted_body(subject, motion)
    out = np.zeros(verts.shape[:2], np.float32)
    for f, scan in enumerate(dataset.scans(subject, motion)):
        h = signed_heights_from_mesh(
            scan.points, scan.faces, verts[f], normals[f], h_min=H_MIN, h_max=H_MAX
        )
        out[f] = h.numpy()
        if bar is not None:
            bar.update(1)
    return out


def _write(path: Path, heights: np.ndarray) -> None:
    """One .npy, written to a temporary file and renamed into place (never half a file)."""
    tmp = path.with_suffix(".npy.tmp")
    with open(tmp, "wb") as fh:
        np.lib.format.write_array(fh, np.ascontiguousarray(heights), allow_pickle=False)
    os.replace(tmp, path)


def _job(root: str, preset: str, subject: str, motion: str) -> None:
    dataset = Dataset(preset, root, False, check_hashes=False, sequences=[(subject, motion)])
    _write(folder(dataset) / subject / f"{motion}.npy", sequence_heights(dataset, subject, motion))


NOT_COMPUTED = "is not computed yet"  # a sequence of a dataset built in parts, not yet here


def _data_hashes(dataset: Dataset) -> dict[tuple[str, str], str]:
    """`data_hash` of every sequence the dataset was opened for, its manifest read once."""
    manifest = json.loads((dataset.folder / "manifest.json").read_text())
    return {
        (s, m): hashlib.sha256(
            json.dumps(
                {rel: manifest["files"][rel]["sha256"] for rel in sequence_files(s, m)},
                sort_keys=True,
            ).encode()
        ).hexdigest()[:16]
        for s, m in dataset.sequences
    }


def data_hash(dataset: Dataset, subject: str, motion: str) -> str:
    """The bytes the heights of subject/motion are computed from: a sha256 of the sha256 that
    the dataset's manifest lists for the sequence's two files. Not `Dataset.manifest_hash`,
    which names the data by its configuration only (what a trained model records: another
    processor's build of the same configuration differs in its last bits), so that heights
    are computed again whenever their sequence is rebuilt with other bytes."""
    dataset.check_names(subject, motion)
    return _data_hashes(dataset)[subject, motion]


def _files(dataset: Dataset) -> list[tuple[str, str, str]]:
    """(subject, motion, heights file) of each sequence the dataset was opened for."""
    return [(s, m, f"{s}/{m}.npy") for s, m in dataset.sequences]


def check(dataset: Dataset, check_hashes: bool = True) -> tuple[list[str], dict[str, str]]:
    """(problems of the whole cache, {file: its problem}); both empty: ready to use."""
    path = folder(dataset) / "manifest.json"
    if not path.exists():
        return [f"no signed heights at {folder(dataset)} (no manifest.json)"], {}
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        return [f"{path} is not valid JSON ({err})"], {}
    problems = []
    if manifest.get("format_version") != FORMAT_VERSION:
        problems.append(f"format version {manifest.get('format_version')}")
    if manifest.get("version") != version():
        problems.append("computed by another version of the observer code (stale)")
    if manifest.get("settings") != _settings():
        problems.append("computed with another search range (stale)")
    if problems:
        return problems, {}
    files, broken, data = manifest.get("files", {}), {}, _data_hashes(dataset)
    for s, m, rel in _files(dataset):
        if rel not in files:
            broken[rel] = f"{rel} {NOT_COMPUTED}"
        elif files[rel].get("data") != data[s, m]:
            broken[rel] = f"{rel} was computed on other data (its sequence was rebuilt)"
    listed = {rel: files[rel] for *_, rel in _files(dataset) if rel in files}
    return problems, {**broken, **check_files(folder(dataset), listed, check_hashes)}


def build(
    dataset: Dataset,
    only: list[str] | None = None,
    workers: int | None = None,
    quiet: bool = False,
) -> Path:
    """Compute and cache the signed heights of every sequence of ``dataset`` (or of the
    files ``only``, e.g. "B/hips.npy", keeping the others of the manifest); returns the
    cache's folder. workers: processes (default: one per usable core for a large preset)."""
    out = folder(dataset)
    manifest_path = out / "manifest.json"
    kept = {}
    if only is not None and manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        if (old.get("format_version"), old.get("version"), old.get("settings")) == (
            FORMAT_VERSION,
            version(),
            _settings(),
        ):  # heights of the same code and range
            kept = old.get("files", {})
    manifest_path.unlink(missing_ok=True)  # incomplete until the new manifest is written
    for s in dataset.config.subjects:
        (out / s).mkdir(parents=True, exist_ok=True)
    jobs = [(s, m, rel) for s, m, rel in _files(dataset) if only is None or rel in only]
    n = dataset.config.n_frames
    total = len(jobs) * n
    if workers is None:
        workers = _default_workers(total)
    workers = max(1, min(workers, len(jobs)))
    t0 = time.perf_counter()
    with tqdm(total=total, desc="signed heights", unit="frame", disable=quiet) as bar:
        if workers == 1:
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                for s, m, rel in jobs:
                    _write(out / rel, sequence_heights(dataset, s, m, bar))
            finally:
                torch.set_num_threads(threads)
        else:
            ctx = multiprocessing.get_context("spawn")
            with (
                _single_threaded_children(),
                ProcessPoolExecutor(
                    workers, ctx, initializer=_single_threaded, initargs=(ctx.Value("i", 0),)
                ) as pool,
            ):
                root = str(dataset.root)
                futures = [pool.submit(_job, root, dataset.preset, s, m) for s, m, _ in jobs]
                for fut in as_completed(futures):
                    fut.result()
                    bar.update(n)
    files, data = dict(kept), _data_hashes(dataset)  # those of other sequences, kept
    for s, m, rel in jobs:
        files[rel] = {
            "sha256": _sha256(out / rel), "bytes": (out / rel).stat().st_size,
            "data": data[s, m],
        }  # fmt: skip
    manifest = {
        "format_version": FORMAT_VERSION,
        "preset": dataset.preset,
        "version": version(),
        "settings": _settings(),
        "files": dict(sorted(files.items())),
    }
    tmp = manifest_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, manifest_path)
    if not quiet:
        print(
            f"signed heights of '{dataset.preset}': {len(jobs)} sequences, {total} frames in "
            f"{time.perf_counter() - t0:.1f} s -> {out}"
        )
    return out


class ScanHeights:
    """The cached signed heights of a dataset, checked, built or repaired when needed.

    ``ScanHeights(dataset)(subject, motion)`` -> (N, V) tensor, metres.
    build_if_needed=False raises `data_synth.dataset.DatasetError` instead of building.
    """

    def __init__(self, dataset: Dataset, build_if_needed: bool = True, check_hashes=True):
        self.dataset = dataset
        problems, broken = check(dataset, check_hashes)
        if problems or broken:
            if not build_if_needed:
                raise DatasetError(
                    f"the signed heights of '{dataset.preset}' at {folder(dataset)} cannot be "
                    "used: " + "; ".join(problems + list(broken.values()))
                    + ". They are rebuilt by: python -m minimal_autoavatar heights "
                    f"--preset {dataset.preset}"
                )  # fmt: skip
            if problems:
                print(f"Computing the signed heights of '{dataset.preset}' ({problems[0]}).")
                build(dataset)
            else:
                damaged = {r: p for r, p in broken.items() if not p.endswith(NOT_COMPUTED)}
                if damaged:
                    print(f"Recomputing {', '.join(damaged)} only ({'; '.join(damaged.values())}).")
                if len(broken) > len(damaged):
                    print(
                        f"Computing the signed heights of {len(broken) - len(damaged)} "
                        f"sequence(s) of '{dataset.preset}' not computed yet."
                    )
                build(dataset, only=list(broken))
        self._cache: dict[tuple[str, str], torch.Tensor] = {}

    def __call__(self, subject: str, motion: str) -> torch.Tensor:
        self.dataset.check_names(subject, motion)
        key = (subject, motion)
        if key not in self._cache:
            path = folder(self.dataset) / subject / f"{motion}.npy"
            self._cache[key] = torch.from_numpy(np.load(path))
        return self._cache[key]


_OPEN: weakref.WeakKeyDictionary[Dataset, ScanHeights] = weakref.WeakKeyDictionary()


def scan_heights(dataset: Dataset, subject: str, motion: str) -> torch.Tensor:
    """(N, V) metres: the signed heights of the fitted template on every raw scan of
    subject/motion (H*_t of the paper), from the cache (checked once per dataset object,
    built or repaired when needed)."""
    if dataset not in _OPEN:
        _OPEN[dataset] = ScanHeights(dataset)
    return _OPEN[dataset](subject, motion)
