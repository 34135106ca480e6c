"""A part of a user's own, importable by a fresh process (the composition round-trip test)."""
import torch
from torch import nn


class GatedMLP(nn.Module):
    """A gated MLP over history and targets: what a user swaps in for the block's ActionMLP."""

    def __init__(self, d_model: int, hidden: int):
        super().__init__()
        self.d_model, self.hidden = d_model, hidden
        self.ln = nn.LayerNorm(d_model)
        self.up = nn.Linear(d_model, 2 * hidden)
        self.down = nn.Linear(hidden, d_model)

    def build_kwargs(self) -> dict:
        return {"d_model": self.d_model, "hidden": self.hidden}

    def _mlp(self, x):
        a, b = self.up(self.ln(x)).chunk(2, dim=-1)
        return x + self.down(torch.sigmoid(a) * b)

    def forward(self, history, targets):
        return self._mlp(history), self._mlp(targets)
