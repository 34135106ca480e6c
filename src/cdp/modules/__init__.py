"""The building blocks of a Causal Diffusion Policy, each usable on its own."""
from .diffusion import DiffusionSampler, NoiseSchedule
from .encoders import ImageEncoder, PointCloudEncoder, StateEncoder, frame_kind
from .transformer import (
    CausalActionBlock,
    CausalActionTransformer,
    CausalTemporalAttention,
    Mish,
    VisualActionCrossAttention,
    cta_mask,
)

__all__ = [
    "StateEncoder", "ImageEncoder", "PointCloudEncoder", "frame_kind",
    "CausalTemporalAttention", "VisualActionCrossAttention", "CausalActionBlock",
    "CausalActionTransformer", "Mish", "cta_mask", "DiffusionSampler", "NoiseSchedule",
]
