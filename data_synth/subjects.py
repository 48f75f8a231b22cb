"""Identity presets: who is being scanned.

A subject plays the role of one DFaust person together with their SMPL shape fit. It
fixes three things:

* proportions, from which `data_synth.body.build_template` builds the subject's
  template (the analogue of the fitted SMPL mesh in its rest pose);
* how soft the tissue is: a gain per soft region and scales on the natural frequency
  and damping ratio, read by the soft-tissue simulation;
* a static *personal offset field*: the true surface sits off the template along the
  rest normals by a few millimetres to a few centimetres, as a real body sits off its
  SMPL fit (SMPL's shape space cannot express every belly). This is why the paper's
  signed heights are signed and why their range [-2 cm, +8 cm] is not centred on zero.

Lengths are metres, frequencies are dimensionless multipliers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from data_synth.skeleton import NUM_JOINTS, PARENTS

if TYPE_CHECKING:
    from data_synth.body import Template

__all__ = ["SOFT_REGIONS", "Subject", "SUBJECTS", "get_subject", "personal_offsets"]

# Where fat jiggles. `Template.soft_regions[:, i]` is the membership of region i and
# `Subject.fat_gain[i]` its gain, in this order.
SOFT_REGIONS: tuple[str, ...] = ("belly", "chest", "buttocks", "thighs", "upper_arms")


@dataclass(frozen=True)
class Subject:
    """One identity: proportions, softness and personal offset field.

    Proportions (metres unless said otherwise):
        height: standing height in the rest pose, soles to crown (1.5 ... 2.1).
        shoulder_width: distance between the two shoulder joints.
        hip_width: distance between the two hip joints.
        limb_girth: dimensionless scale on arm and leg radii (1 = average).
        torso_girth: dimensionless scale on torso width and depth (1 = average).
        belly: extra forward protrusion of the belly, metres (0 = flat).
    Softness, read by the soft-tissue simulation:
        fat_gain: one dimensionless gain per SOFT_REGIONS entry, >= 0; how strongly the
            tissue of that region responds to the skin's acceleration (0 = rigid). The
            response to a given acceleration also grows as 1 / frequency^2, so a softer
            subject (lower frequency_scale) needs a smaller gain for the same peaks; the
            presets are tuned for peaks of 1.5-4 cm on jumps.
        frequency_scale: multiplies the simulation's natural frequencies (< 1 = softer).
        damping_scale: multiplies its damping ratios (< 1 = wobbles longer).
    Personal offset field (see `personal_offsets`):
        offset_bump_amplitude: standard deviation of the random bump heights, metres.
        offset_bump_radius: standard deviation of each Gaussian bump, metres.
        offset_num_bumps: number of bumps.
        offset_region: mean outward offset per SOFT_REGIONS entry, metres.
        offset_max: bound on |offset|, metres; the field saturates smoothly (tanh).
        offset_seed: seed of the bumps, so the field is the same every run.
    """

    name: str
    height: float = 1.70
    shoulder_width: float = 0.36
    hip_width: float = 0.18
    limb_girth: float = 1.0
    torso_girth: float = 1.0
    belly: float = 0.0
    fat_gain: tuple[float, ...] = (0.6, 0.5, 0.6, 0.5, 0.4)
    frequency_scale: float = 1.0
    damping_scale: float = 1.0
    offset_bump_amplitude: float = 0.004
    offset_bump_radius: float = 0.06
    offset_num_bumps: int = 60
    offset_region: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    offset_max: float = 0.03
    offset_seed: int = 0

    def __post_init__(self) -> None:
        if not 1.5 <= self.height <= 2.1:
            raise ValueError(f"height must be in [1.5, 2.1] metres, got {self.height}.")
        for field, lo, hi in (
            ("shoulder_width", 0.25, 0.5),
            ("hip_width", 0.12, 0.26),
            ("limb_girth", 0.7, 1.5),
            ("torso_girth", 0.7, 1.5),
            ("belly", 0.0, 0.12),
            ("frequency_scale", 0.2, 5.0),
            ("damping_scale", 0.2, 5.0),
            ("offset_bump_radius", 0.01, 0.5),
            ("offset_max", 0.0, 0.05),
        ):
            value = getattr(self, field)
            if not lo <= value <= hi:
                raise ValueError(f"{field} must be in [{lo}, {hi}], got {value}.")
        for field in ("fat_gain", "offset_region"):
            value = getattr(self, field)
            if not isinstance(value, tuple) or len(value) != len(SOFT_REGIONS):
                raise ValueError(
                    f"{field} must be a tuple of {len(SOFT_REGIONS)} floats, one per "
                    f"SOFT_REGIONS entry {SOFT_REGIONS}, got {value!r}."
                )
        if min(self.fat_gain) < 0:
            raise ValueError(f"fat_gain must be >= 0 for every region, got {self.fat_gain}.")
        if self.offset_bump_amplitude < 0 or self.offset_num_bumps < 0:
            raise ValueError("offset_bump_amplitude and offset_num_bumps must be >= 0.")

    def gain(self, region: str) -> float:
        """The soft-tissue gain of one SOFT_REGIONS entry, e.g. ``subject.gain("belly")``."""
        if region not in SOFT_REGIONS:
            raise ValueError(f"region must be one of {SOFT_REGIONS}, got {region!r}.")
        return self.fat_gain[SOFT_REGIONS.index(region)]


SUBJECTS: dict[str, Subject] = {
    # Slim and firm: little fat, stiff and well damped tissue, a close SMPL fit.
    "A": Subject(
        name="A",
        height=1.74,
        shoulder_width=0.37,
        hip_width=0.17,
        limb_girth=0.95,
        torso_girth=0.93,
        belly=0.0,
        fat_gain=(1.4, 1.2, 0.55, 0.55, 0.65),
        frequency_scale=1.3,
        damping_scale=1.3,
        offset_bump_amplitude=0.003,
        offset_region=(0.002, 0.002, 0.003, 0.002, 0.001),
        offset_max=0.012,
        offset_seed=11,
    ),
    # Heavier and softer: big belly, soft chest and thighs, and a looser SMPL fit that
    # leaves up to a few centimetres on the belly and buttocks.
    "B": Subject(
        name="B",
        height=1.66,
        shoulder_width=0.36,
        hip_width=0.19,
        limb_girth=1.15,
        torso_girth=1.15,
        belly=0.05,
        fat_gain=(0.42, 0.47, 0.28, 0.28, 0.32),
        frequency_scale=0.8,
        damping_scale=0.8,
        offset_bump_amplitude=0.005,
        offset_region=(0.018, 0.008, 0.014, 0.006, 0.004),
        offset_max=0.03,
        offset_seed=22,
    ),
    # Tall and athletic: broad shoulders, muscular limbs, moderate softness.
    "C": Subject(
        name="C",
        height=1.84,
        shoulder_width=0.41,
        hip_width=0.18,
        limb_girth=1.08,
        torso_girth=1.0,
        belly=0.0,
        fat_gain=(0.8, 0.85, 0.36, 0.36, 0.34),
        frequency_scale=1.1,
        damping_scale=1.0,
        offset_bump_amplitude=0.004,
        offset_region=(0.004, 0.003, 0.005, 0.003, 0.002),
        offset_max=0.02,
        offset_seed=33,
    ),
}


def get_subject(name: str | Subject) -> Subject:
    """The preset called ``name`` (a key of SUBJECTS); a Subject is returned unchanged."""
    if isinstance(name, Subject):
        return name
    if name not in SUBJECTS:
        raise ValueError(
            f"subject must be one of {sorted(SUBJECTS)} or a Subject instance, got {name!r}."
        )
    return SUBJECTS[name]


def personal_offsets(template: Template, subject: str | Subject | None = None) -> torch.Tensor:
    """The subject's static offset of the true surface from its template, along the normals.

    template: a `data_synth.body.Template` (its rest vertices, joints and soft regions
        are used).
    subject: a SUBJECTS key or a Subject; defaults to the template's own subject.
    Returns (V,) float32 metres, positive outwards, |offset| < subject.offset_max.

    The field is a sum of Gaussian bumps (centres scattered around the bones from the
    subject's seed, heights ~ N(0, offset_bump_amplitude)) plus a mean offset per soft
    region weighted by the template's region memberships, squashed by
    ``offset_max * tanh(. / offset_max)`` so it stays bounded yet smooth. The bumps are
    placed in space, not on vertices, so every template size of one subject gets the
    same field.
    """
    subject = get_subject(template.name if subject is None else subject)
    verts = template.verts.double()
    joints = template.rest_joints.double()
    rng = np.random.default_rng(subject.offset_seed)
    n = subject.offset_num_bumps
    # A bump centre lies near a random point on a random bone (joint -> parent), so the
    # bumps fall on the body rather than in the empty space of its bounding box.
    child = rng.integers(1, NUM_JOINTS, size=n)
    parent = np.asarray(PARENTS)[child]
    t = rng.uniform(0.0, 1.0, size=(n, 1))
    jn = joints.numpy()
    centres = jn[parent] + t * (jn[child] - jn[parent]) + rng.normal(0.0, 0.06, size=(n, 3))
    heights = rng.normal(0.0, subject.offset_bump_amplitude, size=n)
    d2 = torch.cdist(verts, torch.from_numpy(centres)) ** 2
    bumps = torch.exp(-0.5 * d2 / subject.offset_bump_radius**2) @ torch.from_numpy(heights)
    regions = template.soft_regions.double() @ torch.tensor(subject.offset_region).double()
    raw = bumps + regions
    if subject.offset_max == 0.0:
        return torch.zeros_like(raw, dtype=torch.float32)
    return (subject.offset_max * torch.tanh(raw / subject.offset_max)).float()
