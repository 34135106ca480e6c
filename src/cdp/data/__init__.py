"""Demonstration data: collection with experts, datasets on disk, and CDP's training windows.

- :mod:`cdp.data.storage`: :class:`DemoDataset`, a folder of raw columns and a JSON manifest,
  written atomically, verified and memory-mapped on load, never unpickled.
- :mod:`cdp.data.windows`: :class:`WindowSampler`, the training windows as a TorchRL
  ``Sampler`` over any storage of episodes, and :func:`assemble_windows`.
- :mod:`cdp.data.collect`: :func:`collect_demos` (experts through collectors, resumable),
  state-free replay buffers, :func:`fit_normalizer`.
- :mod:`cdp.data.external`: demonstrations made elsewhere: :func:`from_lerobot`,
  :func:`from_zarr` (Diffusion Policy), :func:`from_hdf5` (robomimic), :func:`from_minari`, and
  :func:`check_against_env`; and out: :func:`to_zarr` (Diffusion Policy / DP3's replay buffer).

Frames are stored one observation frame each (the env's stacked frames are unstacked on
write); the window sampler rebuilds the ``T_o`` frames with the same "repeat the first frame"
padding as the env's ``CatFrames``.
"""
from .collect import DropActorState, collect_demos, fit_normalizer, state_free_replay_buffer, windows_buffer
from .external import check_against_env, from_hdf5, from_lerobot, from_minari, from_zarr, to_zarr
from .storage import DatasetError, DemoDataset, dataset_size_bytes
from .windows import EpisodeIndex, WindowSampler, assemble_windows, index_episodes

__all__ = ["DropActorState", "state_free_replay_buffer", "DemoDataset", "WindowSampler", "assemble_windows",
           "index_episodes", "EpisodeIndex", "collect_demos", "fit_normalizer", "DatasetError", "dataset_size_bytes",
           "windows_buffer", "from_lerobot", "from_zarr", "from_hdf5", "from_minari", "check_against_env", "to_zarr"]
