"""NR2-Net: features, view-weighted cost maps and the non-local recurrent regularisation.

The depth sweep reads like the paper: planes are processed in blocks of ``s``; within a block the cost
maps are built for all planes at once (warping, view weights, the first cell's input gates), then the
recurrent U-Net regularises them one plane after the other; at the end of each block the depth
attention module distils every other plane of it into the block state B(t), which conditions the
non-local cell during the next block. The logits of each plane are yielded as soon as they exist, so a
caller can reduce them online (inference) or stack them (training).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch
import torch.nn.functional as F
from torch import nn

import mvs.model.precision as precision
from mvs.check import check_shape, check_shapes
from mvs.errors import ConfigError
from mvs.geometry import warp_to_reference
from mvs.model.attention import DepthAttention
from mvs.model.config import NR2Config
from mvs.model.cost import ViewWeightNet, cost_maps
from mvs.model.features import FeatureNet
from mvs.model.regularizer import RecurrentUNet


class NR2Net(nn.Module):
    """The network, composed of its built parts (:func:`build_model` builds them from a config).

    Args:
        cfg: the config the parts were built from (saved with the weights; ``block_size`` and ``sweep`` are
            read at run time).
        features: the feature extractor, (B, 3, H, W) -> (B, C, H, W), with ``out_channels`` = C.
        view_weight: the view-weight network of the cost maps, on C channels.
        regularizer: the recurrent U-Net over C-channel cost maps.
        attention: the depth attention module, or None for the recurrent "Baseline"; its ``samples`` is
            ``block_size / 2`` and its state has the regulariser's ``block_state_channels``.
    """

    def __init__(
        self,
        cfg: NR2Config,
        features: FeatureNet,
        view_weight: ViewWeightNet,
        regularizer: RecurrentUNet,
        attention: DepthAttention | None,
    ) -> None:
        super().__init__()
        if view_weight.in_channels != features.out_channels:
            raise ConfigError(f"view weights read {view_weight.in_channels} channels, "
                              f"the features have {features.out_channels}")
        if attention is not None and (attention.samples != cfg.block_size // 2
                                      or attention.out_channels != regularizer.block_state_channels):
            raise ConfigError(
                f"the depth attention samples {attention.samples} planes into {attention.out_channels} state "
                f"channels; block size {cfg.block_size} needs {cfg.block_size // 2} and the non-local cell has "
                f"{regularizer.block_state_channels}"
            )
        if (attention is None) != (regularizer.block_state_channels == 0):
            raise ConfigError(
                f"attention {'absent' if attention is None else 'given'} but the regulariser has "
                f"{'no' if regularizer.block_state_channels == 0 else 'a'} non-local cell: they go together"
            )
        self.cfg = cfg
        self.features = features
        self.view_weight = view_weight
        self.regularizer = regularizer
        self.attention = attention

    def extract_features(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) standardised images -> (B, C, H, W) features."""
        return self.features(images)

    def sweep(
        self,
        ref_feat: torch.Tensor,
        src_feats: Sequence[torch.Tensor],
        src_P_ref: Sequence[torch.Tensor],
        depths: torch.Tensor,
    ) -> Iterator[tuple[int, torch.Tensor]]:
        """Regularise the cost maps of all planes in sweep order, yielding each plane's logits.

        Args:
            ref_feat: (B, C, H, W) reference features; H and W divisible by 4.
            src_feats: N-1 source feature maps, each (B, C, Hs, Ws).
            src_P_ref: N-1 transforms (B, 4, 4), reference pixel-depth -> source pixel-depth coordinates.
            depths: (B, D) metric depth of each plane, in sweep order.

        Yields:
            (k, logit) with k the plane's position in ``depths`` and logit (B, H, W).
        """
        sizes = check_shapes([(ref_feat, "B C H W", "ref_feat"), (depths, "B D", "depths")])
        B, C, H, W, D = (sizes[k] for k in "BCHWD")
        if H % 4 or W % 4:
            raise ValueError(f"reference size {W}x{H} must be divisible by 4 for the U-Net")
        if len(src_feats) == 0 or len(src_feats) != len(src_P_ref):
            raise ValueError(f"need >= 1 source view and one transform each, got {len(src_feats)}/{len(src_P_ref)}")
        s = self.cfg.block_size
        cell0 = self.regularizer.first
        states = self.regularizer.initial_states()
        block_state: torch.Tensor | None = None
        for start in range(0, D, s):
            block = depths[:, start : start + s]
            Db = block.shape[1]  # planes in this block (s, or fewer in the last one)
            with precision.geometry_region(ref_feat.device.type):
                warped = [
                    warp_to_reference(precision.fp32(f), precision.fp32(src_P_ref_i), precision.fp32(block), (H, W))
                    for f, src_P_ref_i in zip(src_feats, src_P_ref, strict=True)
                ]
            # The regulariser reads -C(d): the higher, the better the match (a logit, as the paper's C_r(d)).
            x = -cost_maps(precision.fp32(ref_feat), warped, self.view_weight)  # (B, C, Db, H, W)
            del warped
            x0 = cell0.input_gates(x.permute(0, 2, 1, 3, 4).reshape(B * Db, C, H, W))
            # unbind, not x0[:, p]: the backward of Db slices would zero-fill and add Db gradients of the
            # whole block (measured: a sixth of a training step); unbind's is one stack
            x0_planes = x0.reshape(B, Db, -1, H, W).unbind(1)
            regs = []
            for p in range(Db):
                logit, states, h_last = self.regularizer.step(x0_planes[p], states, block_state)
                if p % 2 == 0:
                    regs.append(h_last)
                yield start + p, logit[:, 0]
            if self.attention is not None:
                raw = x[:, :, 0::2]
                reg = precision.like(torch.stack(regs, dim=2), raw)
                missing = self.attention.samples - raw.shape[2]
                if missing > 0:  # the last, partial block: zero planes stand for the absent ones
                    raw = F.pad(raw, (0, 0, 0, 0, 0, missing))
                    reg = F.pad(reg, (0, 0, 0, 0, 0, missing))
                block_state = self.attention(raw, reg, block_state)

    def forward(self, images: torch.Tensor, src_P_ref: torch.Tensor, depths: torch.Tensor) -> torch.Tensor:
        """Full logit volume for training (use :mod:`mvs.inference` at test time: it never stores it).

        Args:
            images: (B, V, 3, H, W) standardised images, view 0 the reference.
            src_P_ref: (B, V-1, 4, 4) reference -> source transforms.
            depths: (B, D) plane depths in sweep order.

        Returns:
            (B, D, H, W) logits in sweep order.
        """
        sizes = check_shape(images, "B V 3 H W", "images")
        check_shape(src_P_ref, "B Vs 4 4", "src_P_ref", {"B": sizes["B"]})
        B, V, H, W = sizes["B"], sizes["V"], sizes["H"], sizes["W"]
        feats = self.extract_features(images.reshape(B * V, 3, H, W)).reshape(B, V, -1, H, W)
        srcs = [feats[:, i] for i in range(1, V)]
        transforms = [src_P_ref[:, i - 1] for i in range(1, V)]
        logits = [logit for _, logit in self.sweep(feats[:, 0], srcs, transforms, depths)]
        return torch.stack(logits, dim=1)


def build_model(cfg: NR2Config) -> NR2Net:
    """The network for a config, with freshly initialised weights: every part built from the config's fields.

    The parts are built in this order (features, view weights, regulariser, attention), which is the order
    of the state_dict and of the random initialisation.
    """
    per_group = cfg.gn_channels_per_group
    features = FeatureNet(cfg.feature_channels, cfg.feature_stem_channels, cfg.feature_dilations, per_group)
    view_weight = ViewWeightNet(features.out_channels, cfg.view_weight_hidden, cfg.view_weight_channels_per_group)
    regularizer = RecurrentUNet(
        features.out_channels, cfg.lstm_hidden, cfg.non_local_cell if cfg.non_local else None, per_group
    )
    attention = None
    if cfg.non_local:
        attention = DepthAttention(
            raw_channels=features.out_channels,
            reg_channels=regularizer.out_channels,
            block_size=cfg.block_size,
            state_channels=regularizer.block_state_channels,
            per_group=per_group,
            scale=regularizer.block_state_scale,
        )
    return NR2Net(cfg, features, view_weight, regularizer, attention)
