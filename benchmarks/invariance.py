"""How much a model's prediction changes when the whole sequence is turned and moved rigidly.

The world's soft tissue depends on the skinned acceleration alone, so a sequence turned
about any axis and shifted jiggles the same, and so should every prediction. For a
checkpoint (default: the shipped tutorial model), one frame of a motion with its
ground-truth history: every frame's root rotation and translation are turned together by
90 degrees about the vertical axis (and, second, about a horizontal one) and shifted, so
the posed body moves rigidly (its largest vertex error is printed), and the 1-step heights
are compared with those of the original (mean and max |difference|, mm).

    python benchmarks/invariance.py [--checkpoint FILE] [--motion one_leg_loose] [--frame 40]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch

from data_synth.dataset import Dataset
from geometry3d import quat_from_axis_angle, quat_mul, quat_rotate
from minimal_autoavatar.pretrained import SHIPPED
from minimal_autoavatar.targets import scan_heights
from minimal_autoavatar.train import TrainConfig, load_checkpoint, load_model


def turned(model, quats, trans, axis_angle, shift):
    """(quats, trans) of the sequence turned by G about the origin and shifted: the body
    posed with them is G v + shift for every vertex v of the original."""
    G = quat_from_axis_angle(torch.tensor(axis_angle, dtype=torch.float32))
    J0 = model.template.rest_joints[0].float()
    q = quats.clone()
    q[:, 0] = quat_mul(G, quats[:, 0])
    return q, quat_rotate(G, J0 + trans) + torch.tensor(shift) - J0, G


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=SHIPPED)
    parser.add_argument("--motion", default="one_leg_loose")
    parser.add_argument("--frame", type=int, default=40, help="the predicted frame t+1")
    args = parser.parse_args(argv)
    config = TrainConfig.from_dict(load_checkpoint(args.checkpoint)["config"])
    ds = Dataset(config.dataset)
    model, _ = load_model(args.checkpoint, ds)
    seq = ds.sequence(config.subject, args.motion)
    T, a = model.history, args.frame
    H = scan_heights(ds, config.subject, args.motion)[a - T : a] if model.uses_heights else None
    q, t = seq.fit_quats[a - T : a + 1], seq.fit_trans[a - T : a + 1]
    with torch.no_grad():
        h = model.heights_from_prediction(model.predict(H, q, t))
        for label, axis_angle in (
            ("90 degrees about the vertical (y)", (0.0, math.pi / 2, 0.0)),
            ("90 degrees about a horizontal axis (x)", (math.pi / 2, 0.0, 0.0)),
        ):
            shift = (0.7, 0.2, -1.3)
            q2, t2, G = turned(model, q, t, axis_angle, shift)
            v = model.body(q[-1], t[-1])[0]
            v2 = model.body(q2[-1], t2[-1])[0]
            rigid = (quat_rotate(G, v) + torch.tensor(shift) - v2).norm(dim=-1).max()
            d = (model.heights_from_prediction(model.predict(H, q2, t2)) - h).abs()
            print(
                f"{label} and shifted by {shift} m: body moved rigidly to "
                f"{1e3 * float(rigid):.4f} mm; 1-step heights differ by "
                f"{1e3 * float(d.mean()):.4f} mm on average, {1e3 * float(d.max()):.4f} mm at most"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
