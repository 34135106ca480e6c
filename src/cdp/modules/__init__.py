"""The building blocks of a Causal Diffusion Policy, each usable on its own."""
from .diffusion import DiffusionSampler, NoiseSchedule, busy_core, choose_threads, initial_noise, steady_ar_step
from .encoders import ImageEncoder, PointCloudEncoder, StateEncoder, frame_kind
from .transformer import (
    CONDITIONING_KEYS,
    CTA_KEYS,
    MASK_KEYS,
    MLP_KEYS,
    ActionMLP,
    CausalActionBlock,
    CausalActionTransformer,
    CausalTemporalAttention,
    CTAMask,
    FiLMConditioning,
    FullCausalMask,
    Mish,
    Part,
    VisualActionCrossAttention,
    cta_mask,
    full_causal_mask,
    run_module,
)

__all__ = [
    "StateEncoder", "ImageEncoder", "PointCloudEncoder", "frame_kind",
    "CausalTemporalAttention", "VisualActionCrossAttention", "FiLMConditioning", "ActionMLP", "CausalActionBlock",
    "CTAMask", "FullCausalMask", "cta_mask", "full_causal_mask", "CTA_KEYS", "CONDITIONING_KEYS", "MLP_KEYS",
    "MASK_KEYS", "Part", "run_module", "CausalActionTransformer", "Mish", "DiffusionSampler", "NoiseSchedule",
    "busy_core", "choose_threads", "initial_noise", "steady_ar_step",
]
