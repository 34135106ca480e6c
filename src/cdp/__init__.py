"""Causal Diffusion Policy on TorchRL."""
import os

# MuJoCo picks its GL backend when first imported; headless EGL unless the user chose.
os.environ.setdefault("MUJOCO_GL", "egl")

from .config import CDPConfig
from .policy import CausalDiffusionPolicy

__version__ = "0.1.0"


def __getattr__(name):
    # The actor imports torchrl's env machinery, the export torch.export's; load them on first use.
    if name == "CDPActor":
        from .actor import CDPActor

        return CDPActor
    if name == "export_policy":
        from .export import export_policy

        return export_policy
    if name == "PolicyRunner":
        from .runner import PolicyRunner

        return PolicyRunner
    raise AttributeError(f"module 'cdp' has no attribute {name!r}")


__all__ = ["CDPConfig", "CausalDiffusionPolicy", "CDPActor", "PolicyRunner", "export_policy", "__version__"]
