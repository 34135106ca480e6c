"""The one configuration dataclass of CDP.

Defaults follow the paper's simulation table (history L = 20, 8 valid + 4
redundant targets, history noise 1/6) and the official code's model size
(8 layers, 4 heads, width 256).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["CDPConfig", "check_types"]


def check_types(config, owner: str) -> None:
    """Every field of a config dataclass holds its declared type: ints are ints (not 8.5, not
    True), floats are finite numbers, booleans are booleans (not the string ``'no'``), strings
    are strings. Raises ``ValueError`` naming the field."""
    for field in dataclasses.fields(config):
        value, kind = getattr(config, field.name), str(field.type)
        bad = None
        if kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                bad = "must be an integer"
        elif kind == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                bad = "must be a number"
            elif not math.isfinite(value):
                bad = "must be finite"
            else:
                setattr(config, field.name, float(value))
        elif kind == "bool":
            if not isinstance(value, bool):
                bad = "must be a boolean (True or False)"
        elif kind == "str":
            if not isinstance(value, str):
                bad = "must be a string"
        elif kind == "tuple":
            if not isinstance(value, (tuple, list)) or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
                bad = "must be a tuple of finite numbers"
        if bad:
            raise ValueError(f"{owner}.{field.name}: {bad}, got {value!r}")

_PREDICTION_TYPES = ("sample", "epsilon")
_CONDITIONINGS = ("vaca", "film")
_TEMPORAL_MASKS = ("cta", "causal")


@dataclass
class CDPConfig:
    """Every size and setting of a Causal Diffusion Policy.

    Args:
        history: L, the number of executed actions the policy conditions on.
            ``0`` is the Diffusion Policy baseline (no history, same model).
        n_valid: targets executed per AR step.
        n_redundant: extra targets predicted for coherence and then dropped.
        chunk: c, history actions per chunk; a chunk attends only to itself,
            which is what makes its cached K/V exact.
        history_noise: sigma of the Gaussian perturbation of the history
            actions in training (normalised space).
        obs_frames: T_o, observation frames per token set.
        d_model, n_layers, n_heads, mlp_ratio, dropout: transformer size.
        cyclic_period: P of the cyclic temporal embedding, ``>= L + M``.
        num_train_timesteps: DDPM steps in training.
        num_inference_steps: DDIM steps at inference.
        prediction_type: ``"sample"`` (x0, the paper's objective) or
            ``"epsilon"``.
        clip_sample: clip the predicted clean sample to [-1, 1] while sampling.
        conditioning: how each block reads the observation: ``"vaca"`` (the
            paper's visual-action cross-attention) or ``"film"`` (feature-wise
            modulation, as DP3 and LeRobot's Diffusion Policy).
        temporal_mask: ``"cta"`` (the paper's chunk-local history attention,
            whose cache is exact) or ``"causal"`` (a full causal mask over
            the history, the variant CTA improves on; its cache is not exact).

    Example:
        >>> from cdp import CDPConfig
        >>> cfg = CDPConfig(history=8, chunk=4, d_model=64, n_layers=2)
        >>> cfg.horizon
        12
        >>> CDPConfig(history=10, chunk=4)
        Traceback (most recent call last):
        ...
        ValueError: CDPConfig.history: must be a multiple of chunk (4), got 10
    """

    history: int = 20
    n_valid: int = 8
    n_redundant: int = 4
    chunk: int = 4
    history_noise: float = 1 / 6
    obs_frames: int = 2
    d_model: int = 256
    n_layers: int = 8
    n_heads: int = 4
    mlp_ratio: int = 4
    dropout: float = 0.1
    cyclic_period: int = 64
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    prediction_type: str = "sample"
    clip_sample: bool = True
    conditioning: str = "vaca"
    temporal_mask: str = "cta"

    def __post_init__(self):
        def fail(name, rule):
            raise ValueError(f"CDPConfig.{name}: {rule}, got {getattr(self, name)!r}")

        check_types(self, "CDPConfig")
        for name in ("n_valid", "chunk", "obs_frames", "d_model", "n_layers", "n_heads",
                     "mlp_ratio", "num_train_timesteps", "num_inference_steps", "cyclic_period"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                fail(name, "must be a positive integer")
        for name in ("history", "n_redundant"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                fail(name, "must be a non-negative integer")
        if self.history % self.chunk:
            fail("history", f"must be a multiple of chunk ({self.chunk})")
        if self.n_valid % self.chunk:
            fail("n_valid", f"must be a multiple of chunk ({self.chunk})")
        if self.d_model % self.n_heads:
            fail("d_model", f"must be a multiple of n_heads ({self.n_heads})")
        if self.cyclic_period < self.history + self.horizon:
            fail("cyclic_period", f"must be >= history + n_valid + n_redundant "
                 f"({self.history + self.horizon})")
        if not 0.0 <= self.dropout < 1.0:
            fail("dropout", "must lie in [0, 1)")
        if self.history_noise < 0:
            fail("history_noise", "must be >= 0")
        if self.num_inference_steps > self.num_train_timesteps:
            fail("num_inference_steps",
                 f"must be <= num_train_timesteps ({self.num_train_timesteps})")
        if self.prediction_type not in _PREDICTION_TYPES:
            fail("prediction_type", f"must be one of {_PREDICTION_TYPES}")
        if self.conditioning not in _CONDITIONINGS:
            fail("conditioning", f"must be one of {_CONDITIONINGS}")
        if self.temporal_mask not in _TEMPORAL_MASKS:
            fail("temporal_mask", f"must be one of {_TEMPORAL_MASKS}")

    @property
    def horizon(self) -> int:
        """M, the number of denoising targets (valid + redundant)."""
        return self.n_valid + self.n_redundant

    @property
    def n_chunks(self) -> int:
        """History chunks, L / c."""
        return self.history // self.chunk

    @property
    def d_head(self) -> int:
        return self.d_model // self.n_heads

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "CDPConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"CDPConfig: unknown fields {unknown}")
        return cls(**values)

    def replace(self, **changes) -> "CDPConfig":
        return dataclasses.replace(self, **changes)
