"""Demonstration data: replay buffers without the actor's state, datasets on disk, training windows."""
from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs.transforms import Transform

__all__ = ["DropActorState", "state_free_replay_buffer"]


class DropActorState(Transform):
    """A replay-buffer transform that drops the ``"cdp"`` actor state when data is written.

    A collector stores the actor's state (history, K/V cache, queue) in
    every frame; a demonstration buffer needs none of it, and the cache alone
    is hundreds of kB a frame at the default size.
    """

    def __init__(self):
        super().__init__(in_keys=[], out_keys=[])

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.exclude("cdp", ("next", "cdp"))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


def state_free_replay_buffer(storage, keep_state: bool = False, **kwargs) -> TensorDictReplayBuffer:
    """A ``TensorDictReplayBuffer`` that drops the ``"cdp"`` state on ``extend`` (unless ``keep_state``)."""
    if not keep_state:
        kwargs["transform"] = DropActorState()
    return TensorDictReplayBuffer(storage=storage, **kwargs)
