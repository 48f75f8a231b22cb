"""AutoAvatar = dynamic feature encoder + articulation-aware decoder (paper Sec. 3).

One autoregressive step, with the paper's T = 3 (the tutorial model's heights reach back 12
frames, its poses 3: `encoding.EncoderConfig.pose_history`):

    H_{t-2..t} (T heights), p_{t-2..t+1} (T + 1 poses)
        --DynamicFeatureEncoder-->  Z_{t+1}  (one feature per template vertex)
        --SDFDecoder with the template posed at p_{t+1}-->  f_{t+1}(q), an SDF
        --signed_heights on f_{t+1}-->  H_{t+1}  (fed back: the autoregression)

`AutoAvatar.predict` does the first two arrows and returns a `Prediction`, a callable SDF
(points (..., N, 3) -> values (..., N)) that also carries the posed body and the features,
so it can go straight into `losses.igr_losses`, `meshing.extract_mesh` and
`observer.signed_heights`. `AutoAvatar.heights_from_prediction` is the third arrow.

The posed template is the *fitted* body: a model only ever sees the fitted poses
(``Sequence.fit_quats``, ``fit_trans``), never the true ones. The template has no personal
offsets: what sits between it and the subject's surface (the static offsets and the
dynamics) is for the network to learn, as the paper's SMPL fits carry no personal detail
beyond the shape parameters.

A pose-only model (``variant="Pose"`` or ``"Pose+dPose"``, Table 1) takes ``H=None``.

Three departures from the paper, switched on in the ``tutorial`` training config and off in
``paper`` (`ModelConfig`):

* ``predict_change``: the encoder returns one more channel, a per-vertex change dH, and the
  decoder's template prior is moved out to the prior heights H_t + dH (pose-only models: dH
  alone, heights from the template). With a zero network the surface is the last heights
  reposed at p_{t+1}, the `Hold` predictor, and the network learns the change, as learned
  simulators predict accelerations rather than positions. The ``tutorial`` config trains
  the prior heights on the next scan's heights (`losses.prior_heights_loss`) and the SDF
  along the observer rays (`losses.heights_loss`).
* ``fill_holes``: missing heights (h_min, no crossing) of the history are filled from their
  neighbours (`encoding.fill_missing_heights`) before the encoder sees them.
* ``feed_back_prior``: the heights fed back to the next step are the prior heights H_t + dH
  (`AutoAvatar.next_heights`), not the observer search on the predicted SDF (the third arrow
  above, which still measures the predicted surface). The decoder is trained only along
  the observer rays and its prior averages neighbouring tangent planes
  (`decoder.template_plane_distance`), so a surface read back and fed back can lose a little
  detail at every step and the loss compounds; the prior heights are what
  `losses.prior_heights_loss` trains, one step at a time, so the history keeps what the
  training saw.

What each of them buys is measured by `benchmarks/ablation.py` (benchmarks/RESULTS.md,
"Departures from the paper").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn as nn

from data_synth.body import Template, pose_template
from data_synth.skeleton import PARENTS
from geometry3d import check_shape
from minimal_autoavatar.decoder import DECODER_SIZES, DecoderConfig, DecoderDetails, SDFDecoder
from minimal_autoavatar.encoding import (
    DynamicFeatureEncoder,
    EncoderConfig,
    encoder_config,
    fill_missing_heights,
)
from minimal_autoavatar.observer import H_MAX, H_MIN, signed_heights

__all__ = [
    "FROZEN_PARTS",
    "CHANGE_SCALE",
    "ModelConfig",
    "model_config",
    "Prediction",
    "AutoAvatar",
]

# Sec. 3.4 (inference): the scans are noisy on the hands and feet and the body fit is
# poor on the head, so their dynamic features are frozen to those of the first frame.
FROZEN_PARTS: tuple[str, ...] = ("head", "left_hand", "right_hand", "left_foot", "right_foot")
# metres: the change channel's tanh output times this is dH (half the search range: a
# pose-only model's dH is the whole height, within [-2 cm, 8 cm]).
CHANGE_SCALE = 0.05


@dataclass(frozen=True)
class ModelConfig:
    """Everything that shapes an `AutoAvatar` besides its template.

    encoder, decoder: the two halves' configurations; their feature channels must agree.
    h_min, h_max: the signed-height range, metres (paper: [-2 cm, 8 cm]).
    height_samples, height_iters: the observer-point search (`observer.signed_heights`).
    predict_change: the encoder predicts a change of the heights (one more output channel),
        and the decoder's template prior sits at the last heights plus that change (module
        docstring): the one switch of that departure, it turns decoder.template_prior on.
        Not in the paper.
    fill_holes: fill the missing heights of the history before encoding. Not in the paper.
    feed_back_prior: the autoregression feeds back the prior heights H_t + dH instead of the
        heights measured on the predicted SDF (module docstring; needs predict_change and
        an encoder that takes heights). Not in the paper.
    """

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    h_min: float = H_MIN
    h_max: float = H_MAX
    height_samples: int = 6
    height_iters: int = 3
    predict_change: bool = False
    fill_holes: bool = False
    feed_back_prior: bool = False

    def __post_init__(self):
        if self.encoder.feature_channels != self.decoder.feature_channels:
            raise ValueError(
                f"the encoder makes {self.encoder.feature_channels} feature channels but the "
                f"decoder expects {self.decoder.feature_channels}: set both to the same C."
            )
        if self.predict_change and not self.decoder.template_prior:
            # the prior heights are where the decoder's template prior sits
            object.__setattr__(
                self, "decoder", dataclasses.replace(self.decoder, template_prior=True)
            )
        if self.feed_back_prior and not (self.predict_change and self.encoder.with_heights):
            raise ValueError(
                "feed_back_prior feeds back the prior heights H_t + dH: it needs "
                "predict_change=True and an encoder with heights (variant 'Ours')."
            )
        if not self.h_min < 0 < self.h_max:
            raise ValueError(f"need h_min < 0 < h_max, got [{self.h_min}, {self.h_max}].")

    @property
    def variant(self) -> str:
        """The Table 1 name of the encoder's inputs."""
        e = self.encoder
        if e.with_heights:
            return "Ours"
        return "Pose+dPose" if e.with_pose_derivatives else "Pose"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        d = dict(d)
        return cls(
            encoder=EncoderConfig(**d.pop("encoder")),
            decoder=DecoderConfig(**d.pop("decoder")),
            **d,
        )


def model_config(
    variant: str = "Ours",
    size: str = "tutorial",
    template_prior: bool = False,
    predict_change: bool = False,
    fill_holes: bool = False,
    feed_back_prior: bool = False,
    **encoder_overrides,
) -> ModelConfig:
    """The ModelConfig of a Table 1 variant ("Pose", "Pose+dPose", "Ours") at a size
    ("paper" or "tutorial"). template_prior: the decoder learns the residual from the posed
    template (`decoder.template_plane_distance`; not in the paper). predict_change,
    fill_holes, feed_back_prior: the departures of `ModelConfig` (predict_change implies
    template_prior; feed_back_prior applies to "Ours" only and is ignored for the others).
    ``encoder_overrides`` go to `encoding.encoder_config`."""
    if size not in DECODER_SIZES:
        raise ValueError(f"size must be one of {list(DECODER_SIZES)}, got {size!r}.")
    return ModelConfig(
        encoder=encoder_config(variant, size, **encoder_overrides),
        decoder=dataclasses.replace(DECODER_SIZES[size], template_prior=template_prior),
        predict_change=predict_change,
        fill_holes=fill_holes,
        feed_back_prior=feed_back_prior and variant == "Ours",
    )


class Prediction:
    """f_{t+1}: the SDF predicted for one frame (or a batch of frames), as a callable.

    ``pred(queries)`` maps (..., N, 3) points in metres to (..., N) signed distances.
    Attributes: ``Z`` (..., V, C) the features, ``verts`` and ``normals`` (..., V, 3) the
    fitted body posed at p_{t+1}, ``decoder`` and ``knn_idx``, and ``prior_heights``
    (..., V) metres, where the decoder's template prior sits (None without
    ``ModelConfig.predict_change``). Differentiable with respect to the queries and the
    network's parameters.
    """

    def __init__(self, decoder: SDFDecoder, Z, verts, normals, knn_idx, prior_heights=None):
        self.decoder, self.Z, self.verts, self.normals = decoder, Z, verts, normals
        self.knn_idx, self.prior_heights = knn_idx, prior_heights

    def __call__(self, queries: torch.Tensor) -> torch.Tensor:
        return self.decoder(
            queries, self.Z, self.verts, self.normals, self.knn_idx, self.prior_heights
        )

    def details(self, queries: torch.Tensor) -> DecoderDetails:
        """The decoder's neighbours, pooling weights and features at the queries."""
        return self.decoder.forward_with_details(
            queries, self.Z, self.verts, self.normals, self.knn_idx, self.prior_heights
        )

    def bounds(self, margin: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
        """(min (3,), max (3,)) of the posed body grown by ``margin`` metres (one frame)."""
        v = self.verts.detach().reshape(-1, 3)
        return v.min(0).values - margin, v.max(0).values + margin

    def detach(self) -> Prediction:
        """The same SDF with features that carry no gradient (for evaluation)."""
        prior = None if self.prior_heights is None else self.prior_heights.detach()
        return Prediction(
            self.decoder, self.Z.detach(), self.verts, self.normals, self.knn_idx, prior
        )


class AutoAvatar(nn.Module):
    """The model of the paper: ``predict(history) -> SDF`` and the heights of that SDF.

    config: ModelConfig. template: the subject's template body (`data_synth.body.Template`).
    parents: the kinematic tree (default: the SMPL tree of `data_synth.skeleton`).
    """

    def __init__(
        self, config: ModelConfig, template: Template, parents: Sequence[int] = PARENTS
    ) -> None:
        super().__init__()
        if not isinstance(config, ModelConfig):
            raise TypeError(f"config must be a ModelConfig (model_config()), got {type(config)}.")
        self.config = config
        self.template = template
        # with predict_change, one channel more: the change of the heights
        extra = int(config.predict_change)
        self.encoder = DynamicFeatureEncoder(config.encoder, template, parents, extra)
        self.decoder = SDFDecoder(config.decoder)
        self.register_buffer("knn_idx", template.knn_idx.clone(), persistent=False)
        self.register_buffer("frozen_mask", template.part_mask(*FROZEN_PARTS), persistent=False)
        self.register_buffer("faces", template.faces.clone(), persistent=False)

    @property
    def history(self) -> int:
        """T: the number of past heights a step takes (it takes T + 1 poses)."""
        return self.config.encoder.history

    @property
    def uses_heights(self) -> bool:
        return self.config.encoder.with_heights

    def body(self, quats: torch.Tensor, trans: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The template posed by (fitted) poses: quats (..., 24, 4), trans (..., 3) ->
        (verts, normals), each (..., V, 3)."""
        device = self.knn_idx.device
        return pose_template(self.template, quats.to(device).float(), trans.to(device).float())

    def predict(
        self,
        H: torch.Tensor | None,
        quats: torch.Tensor,
        trans: torch.Tensor,
        frozen: Prediction | None = None,
    ) -> Prediction:
        """One step: the SDF of frame t+1 from the history.

        H: (..., T, V) signed heights H_{t-T+1} .. H_t, metres (None for a pose-only model).
        quats: (..., T+1, 24, 4) the fitted poses p_{t-T+1} .. p_{t+1}; trans: (..., T+1, 3).
        frozen: optional `Prediction` (inference: that of the first predicted frame) whose
            features, and prior heights, replace the predicted ones on FROZEN_PARTS.
        Returns a `Prediction` for frame t+1.
        """
        device = self.knn_idx.device
        c = self.config
        T, V = self.history, self.template.num_verts
        if H is not None:
            check_shape(
                "H", H, (T, V), f"Pass the T = {T} previous heights of the V = {V} vertices."
            )
            H = H.to(device)
            if c.fill_holes:
                H = fill_missing_heights(H, self.faces, c.h_min)
        Z = self.encoder(H, quats.to(device), trans.to(device))
        prior = None
        if c.predict_change:  # the last channel is the change dH (module docstring)
            Z, change = Z[..., :-1], CHANGE_SCALE * Z[..., -1]
            prior = change if H is None else H[..., -1, :] + change
        if frozen is not None:
            if not isinstance(frozen, Prediction) or frozen.Z.shape[-2:] != Z.shape[-2:]:
                raise ValueError(
                    f"frozen must be the Prediction of a frame of this model (features "
                    f"(..., {V}, {Z.shape[-1]})), e.g. that of the first predicted frame."
                )
            Z = torch.where(self.frozen_mask[:, None], frozen.Z.to(Z), Z)
            if prior is not None:
                prior = torch.where(self.frozen_mask, frozen.prior_heights.to(prior), prior)
        verts, normals = self.body(quats[..., -1, :, :], trans[..., -1, :])
        return Prediction(self.decoder, Z, verts, normals, self.knn_idx, prior)

    def next_heights(self, prediction: Prediction) -> torch.Tensor:
        """H_{t+1} (..., V), metres, detached, as the next step's history takes it: the
        observer-point search on the predicted SDF (`heights_from_prediction`, the paper),
        or the prior heights H_t + dH with ``ModelConfig.feed_back_prior``."""
        if self.config.feed_back_prior:
            return prediction.prior_heights.detach()
        return self.heights_from_prediction(prediction)

    def heights_from_prediction(self, prediction: Prediction) -> torch.Tensor:
        """H_{t+1} (..., V), metres, detached: the observer-point search on the predicted SDF
        along the normals of the posed body (no backpropagation through time)."""
        c = self.config
        with torch.no_grad():
            return signed_heights(
                prediction.detach(),
                prediction.verts.detach(),
                prediction.normals.detach(),
                h_min=c.h_min,
                h_max=c.h_max,
                n_samples=c.height_samples,
                n_iters=c.height_iters,
            )
