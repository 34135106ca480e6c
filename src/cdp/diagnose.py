"""Does a trained policy read its action history? A diagnostic for any checkpoint.

On held-out windows, the denoising loss and the sampled actions with the true history are set
against the same windows with the history swapped: another episode's, a zeroed one (the
normalised midpoint of every action), and the same episode's from ``shift`` steps earlier. A model
that ignores its history shows no gap; one that conditions on it loses accuracy and changes its
actions. The noise, diffusion steps and observations are the same in every variant.
"""
from __future__ import annotations

import torch

from .data import DemoDataset, WindowSampler, assemble_windows

__all__ = ["history_use", "VARIANTS"]

VARIANTS = ("true", "other episode", "zeroed", "shifted")


def _windows(policy, storage, t):
    frames = WindowSampler(policy.config).sample_at(storage, t)
    return assemble_windows(frames, policy.config, obs_shapes=policy.obs_shapes)


@torch.no_grad()
def history_use(policy, data, windows: int = 256, seed: int = 0, shift: int | None = None) -> dict:
    """The history-use diagnostic of ``policy`` on ``windows`` windows of ``data`` (a DemoDataset or a
    TorchRL storage of episodes, one frame per step).

    Returns ``{"loss": {variant: loss}, "loss_gap": {variant: loss - true loss}, "action_change":
    {variant: mean |actions - true actions|, normalised units}}`` over :data:`VARIANTS`, and the
    windows' count. ``shift`` defaults to one history length. A policy without history (DP) has
    no gap by construction and is reported as such.
    """
    cfg = policy.config
    storage = data.storage() if isinstance(data, DemoDataset) else data
    was_training = policy.training
    policy.eval()
    g = torch.Generator().manual_seed(seed)
    index = WindowSampler(cfg).episodes(storage)
    n = len(index)
    t = torch.randint(0, n, (windows,), generator=g)
    out = {"windows": windows, "history": cfg.history, "shift": shift or cfg.history}
    if cfg.history == 0:
        out.update(loss={}, loss_gap={v: 0.0 for v in VARIANTS[1:]}, action_change={v: 0.0 for v in VARIANTS[1:]},
                   note="no history (history 0, Diffusion Policy): nothing to swap")
        policy.train(was_training)
        return out
    batch = _windows(policy, storage, t)
    # Another episode's history: the windows ordered by episode, each given the one half a batch away.
    place = index.place[t]
    order = torch.argsort(index.first[place], stable=True)            # a run's first place names its episode
    other = torch.empty_like(order)
    other[order] = order.roll(windows // 2)
    # The same episode, ``shift`` steps earlier (clamped at the episode's start).
    back = torch.maximum(index.first[place], place - out["shift"])
    earlier = _windows(policy, storage, index.order[back])
    zero = policy.normalizer.unnormalize("action", torch.zeros_like(batch.get(("history", "action"))))
    variants = {"true": batch.get("history"),
                "other episode": batch.get("history")[other],
                "zeroed": batch.get("history").clone().set("action", torch.where(
                    batch.get(("history", "mask"))[..., None], zero, 0.0)),
                "shifted": earlier.get("history")}
    obs_tokens = policy.encode(batch)
    step = batch.get("step").reshape(-1).long()
    noise = torch.zeros(windows, cfg.horizon, policy.action_dim)          # deterministic actions
    losses, actions = {}, {}
    for name, history in variants.items():
        b = batch.clone(False)
        b.set("history", history)
        losses[name] = float(policy.loss(b, generator=torch.Generator().manual_seed(seed + 1))["loss"])
        h = policy.normalizer.normalize("action", history.get("action"))
        targets, _ = policy.sampler.sample(obs_tokens, h, history.get("mask"), policy.encode(history.get("obs")), step,
                                           noise=noise)
        actions[name] = targets
    policy.train(was_training)
    out.update(loss=losses, loss_gap={k: losses[k] - losses["true"] for k in VARIANTS[1:]},
               action_change={k: float((actions[k] - actions["true"]).abs().mean()) for k in VARIANTS[1:]})
    return out


def format_table(result: dict) -> str:
    if "note" in result:
        return f"history-use: {result['note']}"
    rows = ["| history | loss | loss gap | mean action change (normalised) |", "|---|---|---|---|",
            f"| true | {result['loss']['true']:.5f} | - | - |"]
    for v in VARIANTS[1:]:
        label = f"shifted by {result['shift']}" if v == "shifted" else v
        rows.append(f"| {label} | {result['loss'][v]:.5f} | {result['loss_gap'][v]:+.5f} | "
                    f"{result['action_change'][v]:.4f} |")
    return "\n".join(rows)

