"""Training windows by episode identity: any TorchRL buffer a multi-env collector fills (flattened,
``ndim=2``, wrapped) gives, element by element, the windows built env by env from the same episodes."""
from functools import partial

import pytest
import torch
from helpers import make_pendulum, reference_windows
from tensordict import TensorDict
from torchrl.data import Composite, LazyTensorStorage, TensorDictReplayBuffer, Unbounded

from cdp import CDPConfig, CausalDiffusionPolicy
from cdp.data import DatasetError, DemoDataset, WindowSampler, assemble_windows
from cdp.data.windows import gather

CFG = CDPConfig(history=4, n_valid=2, n_redundant=1, chunk=2, obs_frames=2, cyclic_period=8)
LENGTHS = (7, 11, 13)   # each env's episode cap: episodes end at different times and span batches
PER_ENV = 10            # steps per env in a batch


@pytest.fixture(scope="module")
def batches():
    """Four [3 envs, 10 steps] batches of a Collector over three Pendulums with different caps."""
    from torchrl.collectors import Collector
    from torchrl.envs import SerialEnv

    torch.manual_seed(0)
    env = SerialEnv(len(LENGTHS), [partial(make_pendulum, n) for n in LENGTHS])
    env.set_seed(0)
    collector = Collector(env, None, frames_per_batch=PER_ENV * len(LENGTHS), total_frames=4 * PER_ENV * len(LENGTHS))
    out = [b.clone() for b in collector]
    collector.shutdown()
    assert all(b.batch_size == (len(LENGTHS), PER_ENV) for b in out)
    return out


def reference_of(frames, stacked=False):
    """The frames (one per step) grouped env by env, episode by episode, in time order: the layout
    the windows are defined on. Returns them and a map (trajectory id, step) -> reference index.
    ``stacked`` keeps the env's stacked frames as they are (read with one frame per observation)."""
    traj = frames["collector", "traj_ids"].reshape(-1)
    step = frames["step_count"].reshape(-1)
    order = sorted(range(traj.numel()), key=lambda i: (int(traj[i]), int(step[i])))
    obs = frames["observation"][order]
    ref = TensorDict(observation=obs if stacked else obs[:, -1], action=frames["action"][order],
                     episode=traj[order], batch_size=[len(order)])
    where = {(int(traj[i]), int(step[i])): r for r, i in enumerate(order)}
    return ref, where


def reference_index(flat, where):
    """Each frame's place among the reference frames, by its (trajectory id, step)."""
    return torch.tensor([where[(int(a), int(b))] for a, b in zip(flat["collector", "traj_ids"].reshape(-1),
                                                                  flat["step_count"].reshape(-1))])


def assert_windows_match(rb, stored, ref, where, check_step=True, stacked_ref=False):
    """Every stored frame's window equals the reference window of the same (trajectory, step)."""
    n = stored.batch_size.numel()
    flat = stored.reshape(n)
    t = torch.arange(n)
    w = assemble_windows(rb.sampler.sample_at(rb.storage, t), CFG, ["observation"])
    r_index = reference_index(flat, where)
    if stacked_ref:  # one stored (stacked) observation per window slot
        expected = reference_windows(ref, CFG.replace(obs_frames=1), ["observation"], r_index)
        expected["observation"] = expected["observation"].squeeze(1)
        expected["history", "obs", "observation"] = expected["history", "obs", "observation"].squeeze(2)
    else:
        expected = reference_windows(ref, CFG, ["observation"], r_index)
    for key in expected.keys(True, True):
        if key == "step" and not check_step:
            continue
        assert torch.equal(w[key], expected[key]), key
    return w


def test_flattened_multi_env_batches_give_the_env_by_env_windows(batches):
    full = torch.cat(batches, dim=1)                                   # (3 envs, 40 steps)
    ref, where = reference_of(full.reshape(-1))
    assert (full["next", "done"].sum(1) >= 2).all(), "every env ends episodes inside the collection"
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), sampler=WindowSampler(CFG, frames_stacked=True),
                                batch_size=16)
    for b in batches:
        rb.extend(b.reshape(-1))
    w = assert_windows_match(rb, rb.storage[:len(rb)], ref, where)
    assert w["history", "mask"].sum() > 0 and (~w["history", "mask"]).sum() > 0
    # Steps are the env's own: an episode spanning two batches keeps counting.
    assert w["step"].max() == max(LENGTHS) - 1


def test_a_storage_of_envs_by_time_gives_the_same_windows(batches):
    full = torch.cat(batches, dim=1)
    ref, where = reference_of(full.reshape(-1))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000, ndim=2), sampler=WindowSampler(CFG, frames_stacked=True),
                                batch_size=16)
    for b in batches:
        rb.extend(b)
    stored = rb.storage[:]
    assert stored.batch_size == (4 * PER_ENV, len(LENGTHS))           # TorchRL's [time, env] layout
    assert_windows_match(rb, stored, ref, where)
    sample = rb.sample()
    assert sample.batch_size == (16, WindowSampler(CFG, frames_stacked=True).window_length())
    # The Trainer's gather (column by column, index_select) reads the same frames as the storage's own get.
    index, _ = rb.sampler.sample(rb.storage, 16)
    assert isinstance(index, tuple) and index[0].shape == (16, rb.sampler.window_length())
    fast, slow = gather(rb.storage, index, ["action", "observation"]), rb.storage.get(index)
    for key in ("action", "observation"):
        assert torch.equal(fast[key], slow[key]), key


@pytest.mark.parametrize("ndim", [1, 2])
def test_a_wrapped_circular_buffer_masks_what_it_overwrote(batches, ndim):
    capacity = 51 if ndim == 1 else 17 * len(LENGTHS)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity, ndim=ndim),
                                sampler=WindowSampler(CFG, frames_stacked=True), batch_size=8)
    for b in batches:
        rb.extend(b.reshape(-1) if ndim == 1 else b)
    stored = rb.storage[:]
    flat = stored.reshape(-1)
    assert flat.batch_size.numel() == capacity < 4 * PER_ENV * len(LENGTHS), "the buffer has wrapped"
    # The reference: the surviving frames of each episode, contiguous in time, as if the episode began there
    # (each keeps the frames the env stacked for it, the overwritten ones among them).
    ref, where = reference_of(flat, stacked=True)
    w = assert_windows_match(rb, stored, ref, where, check_step=False, stacked_ref=True)
    # ... but each frame keeps its true step, and an episode whose start was overwritten is masked before
    # its first surviving frame, never read from the episode written after it in storage.
    assert torch.equal(w["step"], flat["step_count"].reshape(-1))
    lost = flat["step_count"].reshape(-1) > 0
    first_kept = torch.zeros_like(lost)
    traj, step = flat["collector", "traj_ids"].reshape(-1), flat["step_count"].reshape(-1)
    for i in range(traj.numel()):
        first_kept[i] = step[i] == step[traj == traj[i]].min()
    assert (lost & first_kept).any(), "some episode lost its start"
    assert not w["history", "mask"][lost & first_kept].any()


def test_ids_that_collide_are_refused_by_name(batches):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), sampler=WindowSampler(CFG, frames_stacked=True),
                                batch_size=4)
    rb.extend(batches[0].reshape(-1))
    rb.extend(batches[0].reshape(-1))   # a second collector's frames with the same trajectory ids
    with pytest.raises(ValueError, match="trajectory ids collide"):
        rb.sample()


def test_a_named_trajectory_key_that_is_absent_is_an_error_not_a_fallback(batches):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=4,
                                sampler=WindowSampler(CFG, frames_stacked=True, traj_key="episode"))
    rb.extend(batches[0].reshape(-1))
    with pytest.raises(ValueError, match="trajectory key 'episode' is not in the storage"):
        rb.sample()


def test_done_flags_alone_split_each_env_stream(batches):
    """Without ids or step counts, each env's done flags along its time axis give the episodes."""
    full = torch.cat(batches, dim=1)
    ref, where = reference_of(full.reshape(-1))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000, ndim=2), sampler=WindowSampler(CFG, frames_stacked=True),
                                batch_size=4)
    for b in batches:
        rb.extend(b.exclude(("collector", "traj_ids"), "step_count"))
    t = torch.arange(len(rb))
    w = assemble_windows(rb.sampler.sample_at(rb.storage, t), CFG, ["observation"])
    stored = torch.stack(batches, 0).permute(0, 2, 1).reshape(-1)     # what the [time, env] storage holds, flat
    expected = reference_windows(ref, CFG, ["observation"], reference_index(stored, where))
    for key in expected.keys(True, True):
        assert torch.equal(w[key], expected[key]), key


@pytest.mark.parametrize("stacked", [True, False])
def test_the_wrong_stacking_flag_is_one_line_saying_which_to_pass(batches, stacked):
    cfg = CFG.replace(d_model=32, n_layers=1)
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 3))), Unbounded(shape=(1,)), cfg)
    frames = batches[0].reshape(-1)
    if not stacked:  # a buffer of one frame per step, sampled as if it stacked them
        frames = frames.set("observation", frames["observation"][:, -1])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=WindowSampler(cfg, frames_stacked=not stacked),
                                batch_size=4)
    rb.extend(frames)
    with pytest.raises(ValueError, match=f"frames_stacked={stacked}\\)"):
        policy.loss(rb.sample())


def test_a_dataset_whose_episodes_are_interleaved_is_refused():
    frames = TensorDict(observation=torch.randn(6, 2), action=torch.randn(6, 1),
                        episode=torch.tensor([0, 1, 0, 1, 0, 1]), step=torch.tensor([0, 0, 1, 1, 2, 2]),
                        success=torch.ones(6, 1, dtype=torch.bool), batch_size=[6])
    with pytest.raises(DatasetError, match="episode 0's frames are not contiguous"):
        DemoDataset(frames, {"obs_keys": ["observation"]})
    frames = frames[torch.tensor([0, 2, 4, 1, 3, 5])]
    frames["step"] = torch.tensor([0, 2, 1, 0, 1, 2])
    with pytest.raises(DatasetError, match="episode 0: steps .* not consecutive"):
        DemoDataset(frames, {"obs_keys": ["observation"]})


def test_several_collectors_writing_one_buffer_give_the_env_by_env_windows(batches):
    """Two collectors' batches interleaved in one buffer, with distinct trajectory ids (as a
    MultiSyncCollector's workers have): each frame's window comes from its own collector's episode."""
    other = [b.clone() for b in batches]
    for b in other:
        b["collector", "traj_ids"] += 1000
        b["observation"] += 50.0
        b["action"] -= 10.0
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), sampler=WindowSampler(CFG, frames_stacked=True),
                                batch_size=16)
    for a, b in zip(batches, other):
        rb.extend(a.reshape(-1))
        rb.extend(b.reshape(-1))
    both = torch.cat([torch.cat(batches, dim=1).reshape(-1), torch.cat(other, dim=1).reshape(-1)])
    ref, where = reference_of(both)
    w = assert_windows_match(rb, rb.storage[:len(rb)], ref, where)
    mask = w["history", "mask"][..., None]
    from_other = (w["action"][:, :1] < -5).expand_as(w["history", "action"])
    assert ((w["history", "action"] < -5) == from_other)[mask].all(), "a window's history and targets: one collector"
