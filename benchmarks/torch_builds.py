"""The CPU speed of PyTorch builds, side by side: the element-wise functions the networks use
and one forward and backward pass of the SDF decoder's layers, in each given interpreter.

The wheels differ: on Linux ``pip install torch`` (and ``make setup``) brings a CUDA build,
and its CPU kernels need not be the CPU wheel's. Each interpreter (a ``python`` of a virtual
environment with PyTorch) runs the same timings in a child process, one thread, rounds
alternating between the interpreters; the table has the median of the rounds and each
build's time over the first one's. ``--kernels avx2`` times each interpreter once more with
PyTorch's CPU kernels chosen by ``ATEN_CPU_CAPABILITY`` (by default PyTorch takes the widest
vector instructions the CPU has, AVX-512 where there is AVX-512); the column names the
kernels each run used.

    python benchmarks/torch_builds.py [--python .venv/bin/python /other/venv/bin/python]
        [--kernels avx2] [--rounds 5] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import results  # noqa: E402

ROOT = results.ROOT

# run in the child: milliseconds per call of each case, one thread, its own PyTorch, this
# repository's decoder
CHILD = r"""
import json, sys, time
import torch
from minimal_autoavatar.decoder import DecoderConfig, SDFDecoder
torch.set_num_threads(1)
torch.manual_seed(0)
F = torch.nn.functional
config = DecoderConfig()
x = torch.randn(20000, config.hidden)  # a decoder layer's output for 20,000 query points
mlp = SDFDecoder(config).point_mlp
points = torch.randn(20000, config.in_channels)

def decoder_pass():
    mlp.zero_grad()
    mlp(points).sum().backward()

cases = {
    "softplus (beta 100)": lambda: F.softplus(x, beta=config.softplus_beta),
    "log1p": lambda: x.log1p(),
    "exp": lambda: x.exp(),
    "tanh": lambda: x.tanh(),
    "matrix product": lambda: x @ x[: config.hidden],
    "decoder's point MLP, forward + backward": decoder_pass,
}
out = {"torch": torch.__version__, "hidden": config.hidden,
       "kernels": torch.backends.cpu.get_cpu_capability()}
for name, f in cases.items():
    f()
    times = []
    for _ in range(int(sys.argv[1])):
        t = time.perf_counter()
        for _ in range(10):
            f()
        times.append((time.perf_counter() - t) / 10 * 1e3)
    out[name] = min(times)
print(json.dumps(out))
"""


def measure(python: str, repeats: int, kernels: str | None = None) -> dict:
    """One round of the child's timings in ``python``: the best of ``repeats`` x 10 calls;
    ``kernels``: its ATEN_CPU_CAPABILITY (None: PyTorch's own choice)."""
    env = {"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    if kernels is not None:
        env["ATEN_CPU_CAPABILITY"] = kernels
    done = subprocess.run(
        [python, "-c", CHILD, str(repeats)], cwd=ROOT, capture_output=True, text=True, check=False,
        env=env,
    )  # fmt: skip
    if done.returncode:
        raise RuntimeError(f"{python} failed:\n{done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--python", nargs="+", default=[sys.executable],
        help="interpreters, each with its PyTorch (the first: the base of the ratios)",
    )  # fmt: skip
    parser.add_argument(
        "--kernels", nargs="*", default=[], choices=["default", "avx2", "avx512"],
        help="also time each interpreter with these ATEN_CPU_CAPABILITY kernels",
    )  # fmt: skip
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=5, help="of 10 calls, in each round")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.repeats < 1:
        parser.error(f"--rounds {args.rounds} --repeats {args.repeats}: give at least 1 each")
    for python in args.python:
        if not Path(python).exists():
            parser.error(f"--python {python}: no such interpreter")
    t0, c0 = time.perf_counter(), results.cpu_seconds()
    runs = [(p, k) for p in args.python for k in (None, *args.kernels)]
    rounds = {run: [] for run in runs}
    for _ in range(args.rounds):
        for run in runs:  # alternating, so that a slow spell hits every build
            rounds[run].append(measure(run[0], args.repeats, run[1]))
    first = rounds[runs[0]][0]
    cases = [k for k in first if k not in ("torch", "hidden", "kernels")]
    med = {
        run: {k: statistics.median(r[k] for r in rs) for k in cases} for run, rs in rounds.items()
    }
    builds = [f"{rounds[run][0]['torch']}, {rounds[run][0]['kernels']}" for run in runs]
    base = runs[0]
    head = "| case | " + " | ".join(f"torch {b} (ms)" for b in builds)
    head += "".join(f" | {b} / {builds[0]}" for b in builds[1:]) + " |"
    lines = [head, "| --- " * (2 * len(builds)) + "|"]  # the case, times, ratios
    for k in cases:
        row = f"| {k} | " + " | ".join(f"{med[run][k]:.2f}" for run in runs)
        row += "".join(f" | {med[run][k] / med[base][k]:.1f}" for run in runs[1:]) + " |"
        lines.append(row)
    text = (
        f"One thread, 20,000 points of the decoder's {first['hidden']} channels; the median over "
        f"{args.rounds} alternating rounds of the best of {args.repeats} x 10 calls, milliseconds "
        "per call.\n\n" + "\n".join(lines)
    )
    command = "python benchmarks/torch_builds.py --python " + " ".join(args.python)
    if args.kernels:
        command += " --kernels " + " ".join(args.kernels)
    command += f" --rounds {args.rounds} --repeats {args.repeats}"
    results.write("torch_builds", text, command, time.perf_counter() - t0,
                  results.cpu_seconds() - c0)  # fmt: skip
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
