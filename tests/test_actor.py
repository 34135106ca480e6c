"""CDPActor in TorchRL envs, collectors and replay buffers."""
import functools

import pytest
import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyTensorStorage, SliceSampler
from torchrl.envs import ParallelEnv, SerialEnv

from cdp import CDPActor, CDPConfig, CausalDiffusionPolicy
from cdp.data import state_free_replay_buffer

from helpers import make_pendulum

MAX_STEPS = (7, 11, 13)


@pytest.fixture
def config():
    return CDPConfig(history=8, n_valid=4, n_redundant=2, chunk=2, d_model=32, n_layers=2, cyclic_period=16,
                     num_inference_steps=3, dropout=0.0)


@pytest.fixture
def policy(config):
    torch.manual_seed(0)
    env = make_pendulum()
    return CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, config).eval()


def batched(kind):
    fns = [functools.partial(make_pendulum, m) for m in MAX_STEPS]
    return SerialEnv(3, fns) if kind == "serial" else ParallelEnv(3, fns, mp_start_method="fork")


def collect(env, actor, frames, seed=0, **kwargs):
    env.set_seed(seed)
    torch.manual_seed(seed)
    collector = Collector(env, actor, frames_per_batch=frames, total_frames=frames,
                          auto_register_policy_transforms=True, **kwargs)
    data = next(iter(collector))
    collector.shutdown()
    return data


def check_trajectories(data, actor, config):
    """Per env: state flows, resets clear, replanning follows the env's own queue, actions follow the queue.

    A frame holds one copy of the state, the one after its action (the actor writes it in place of the one it
    read), so the state frame t's step read is frame t - 1's, or zeros after a reset.
    """
    unnorm = functools.partial(actor.policy.normalizer.unnormalize, "action")
    n_envs, T = data.batch_size
    resets_seen = 0
    for e in range(n_envs):
        d = data[e]
        step = d["cdp", "step"].squeeze(-1)
        is_init = d["is_init"].squeeze(-1)
        for t in range(T):
            queue = d["cdp", "action_queue"][t]
            if is_init[t]:
                resets_seen += t > 0
                assert step[t] == 1 and d["cdp", "history_mask"][t].sum() == 1
                replanned = True
            elif t > 0:
                assert step[t] == step[t - 1] + 1, (e, t)
                assert torch.equal(d["cdp", "action_history"][t, :-1], d["cdp", "action_history"][t - 1, 1:])
                replanned = not torch.equal(queue, d["cdp", "action_queue"][t - 1])
            else:
                continue  # the state frame 0 read is not in the batch
            assert replanned == bool((step[t] - 1) % config.n_valid == 0), (e, t)
            torch.testing.assert_close(d["action"][t], unnorm(queue[(step[t] - 1) % config.n_valid]))
            # The executed action (normalised) enters the history.
            torch.testing.assert_close(d["cdp", "action_history"][t, -1], queue[(step[t] - 1) % config.n_valid])
        assert step.max() <= MAX_STEPS[e], "each env ends its episodes at its own length"
    return resets_seen


@pytest.mark.parametrize("kind", ["serial", "parallel"])
def test_collector_carries_state_per_env(kind, policy, config):
    actor = CDPActor(policy)
    data = collect(batched(kind), actor, frames=3 * 30)
    assert data.batch_size == (3, 30)
    resets = check_trajectories(data, actor, config)
    assert resets >= 3 * 2, "every env must have been reset mid-collection"
    # Resets are per env: at a frame where env 0 resets, env 2 (another length) carries on.
    init0 = data["is_init"][0].squeeze(-1).nonzero().squeeze(-1)
    t = int(init0[init0 > 0][0])
    assert data["cdp", "step"][2, t] != 1
    assert "cdp" not in data["next"].keys(), "one copy of the state a frame"


def test_cached_and_uncached_actors_act_the_same(policy, config):
    a = collect(batched("serial"), CDPActor(policy, use_cache=True), frames=3 * 40)
    b = collect(batched("serial"), CDPActor(policy, use_cache=False), frames=3 * 40)
    assert (a["is_init"].sum() > 6)  # several episode resets inside the run
    assert ((a["cdp", "step"] - 1) % config.n_valid == 0).sum() > 12  # and many AR steps
    torch.testing.assert_close(a["action"], b["action"], atol=1e-5, rtol=0)
    assert "kv_cache" not in b["cdp"].keys()


def test_rollout_without_collector(policy, config):
    env = make_pendulum(max_steps=20)
    actor = CDPActor(policy)
    env.append_transform(actor.make_tensordict_primer())
    td = env.rollout(20, actor)
    assert td.batch_size == (20,)
    assert td["cdp", "step"].squeeze(-1).tolist() == list(range(1, 21))
    assert td["cdp", "history_mask"][-1].all()
    assert "cdp" not in td["next"].keys()
    # By hand: step_mdp carries the root state on; td["next"] (LSTMModule's idiom) has none, and the actor says so.
    from torchrl.envs.utils import step_mdp
    td = env.reset()
    for t in range(5):
        td = actor(td)
        assert int(td["cdp", "step"]) == t + 1
        td = step_mdp(env.step(td))
    with pytest.raises(KeyError, match=r"not under 'next'.*step_mdp\(env.step\(td\)\)"):
        actor(env.step(actor(td))["next"])


def test_multisync_collector_returns_state_free_data(policy):
    actor = CDPActor(policy)
    from cdp.actor import exclude_state
    collector = MultiSyncCollector([functools.partial(make_pendulum, 9)] * 2, actor, frames_per_batch=40,
                                   total_frames=40, auto_register_policy_transforms=True, postproc=exclude_state)
    data = next(iter(collector))
    collector.shutdown()
    assert data.numel() == 40
    assert "cdp" not in data.keys() and "cdp" not in data["next"].keys()
    assert torch.isfinite(data["action"]).all()


def test_replay_buffer_drops_state_and_slices_windows(policy):
    data = collect(batched("serial"), CDPActor(policy), frames=3 * 30)
    rb = state_free_replay_buffer(LazyTensorStorage(1000), sampler=SliceSampler(slice_len=5, traj_key=("collector", "traj_ids")),
                                  batch_size=20)
    rb.extend(data.reshape(-1))
    stored = rb[:]
    assert "cdp" not in stored.keys() and "cdp" not in stored["next"].keys()
    sample = rb.sample()
    ids = sample["collector", "traj_ids"].view(4, 5)
    assert (ids == ids[:, :1]).all(), "each slice comes from one trajectory"
    steps = sample["step_count"].view(4, 5)
    assert ((steps[:, 1:] - steps[:, :-1]) == 1).all()
    keep = state_free_replay_buffer(LazyTensorStorage(1000), keep_state=True)
    keep.extend(data.reshape(-1))
    assert "cdp" in keep[:].keys()


def test_env_mismatch_is_caught_when_actor_meets_env(config):
    from torchrl.data import Bounded, Composite, Unbounded
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 3))),
                                              Bounded(-1, 1, shape=(2,)), config)
    actor = CDPActor(policy)
    with pytest.raises(ValueError, match="the env's 'action' has 1 dims, the policy acts in 2"):
        make_pendulum().append_transform(actor.make_tensordict_primer()).specs
    policy4 = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 4))),
                                               Bounded(-1, 1, shape=(1,)), config)
    with pytest.raises(ValueError, match=r"env observation 'observation' has frames of shape \[3\]"):
        make_pendulum().append_transform(CDPActor(policy4).make_tensordict_primer()).specs
    policy_px = CausalDiffusionPolicy.from_specs(Composite(pixels=Unbounded(shape=(2, 3, 8, 8))),
                                                 Bounded(-1, 1, shape=(1,)), config)
    with pytest.raises(KeyError, match=r"no observation \['pixels'\]"):
        make_pendulum().append_transform(CDPActor(policy_px).make_tensordict_primer()).specs
    # A step that is not a reset and has lost the state (a tensordict rebuilt by hand): the actor says what to do.
    env = make_pendulum()
    actor = CDPActor(CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, config).eval())
    td = env.reset()
    td["is_init"][:] = False
    with pytest.raises(KeyError, match=r"state \('cdp', 'action_history'\) is missing .* not a reset.*make_tensordict_primer"):
        actor(td)
    # At a reset a missing state is a fresh env's (zeros): the same first action as with the primer's zeros.
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    first = env.reset()
    primed = first.clone().update(actor.make_tensordict_primer().primers.zero())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(actor(first.clone())["action"], actor(primed)["action"], rtol=0, atol=0)



def test_state_holds_only_what_the_next_ar_step_reads(policy, config):
    """The cache keeps the L - n_valid slots the next AR step reads and chunk_obs only the uncached chunks."""
    actor = CDPActor(policy)
    L, c, nv = config.history, config.chunk, config.n_valid
    specs = actor.state_specs()
    assert specs["kv_cache"].shape == (config.n_layers, 2, config.n_heads, L - nv, config.d_head)
    assert specs["chunk_obs"].shape == (nv // c, policy.n_tokens, config.d_model)
    assert CDPActor(policy, use_cache=False).state_specs()["chunk_obs"].shape[0] == L // c
    data = collect(batched("serial"), actor, frames=3 * 20)
    state = data.select("cdp", ("next", "cdp"), strict=False)
    assert state.bytes() / data.numel() == actor.bytes_per_frame()


def test_one_copy_of_the_state_a_frame_in_every_collector_and_env_layout(policy, config):
    """The state lives at the root only, whichever way the envs and collectors are put together: a primer
    outside a ParallelEnv (the collector's auto-registration) or inside each worker, a MultiSyncCollector,
    TorchRL's compact_obs, check_env_specs; and the bytes a frame holds are what bytes_per_frame() says."""
    from torchrl.envs import TransformedEnv, InitTracker
    from torchrl.envs.utils import check_env_specs
    actor = CDPActor(policy)

    def with_primer(max_steps):
        env = make_pendulum(max_steps)
        env.append_transform(actor.make_tensordict_primer())
        return env

    check_env_specs(with_primer(9))
    assert ("next", "cdp", "step") not in with_primer(9).fake_tensordict().keys(True)
    inside = ParallelEnv(3, [functools.partial(with_primer, m) for m in MAX_STEPS], mp_start_method="fork")
    layouts = {"inside workers": collect(inside, actor, frames=3 * 30),
               "compact_obs": collect(batched("serial"), actor, frames=3 * 30, compact_obs=True)}
    ms = MultiSyncCollector([functools.partial(make_pendulum, m) for m in MAX_STEPS[:2]], actor, frames_per_batch=40,
                            total_frames=40, auto_register_policy_transforms=True)
    layouts["multisync"] = next(iter(ms))
    ms.shutdown()
    for name, data in layouts.items():
        assert "cdp" not in data["next"].keys(), name
        assert data.select("cdp").bytes() / data.numel() == actor.bytes_per_frame(), name
        if name != "multisync":  # (its batch is split across workers differently)
            assert check_trajectories(data, actor, config) >= 3, name


def test_state_is_kept_in_the_dtype_the_step_computes_in(policy, config):
    fp32 = CDPActor(policy)
    assert fp32.state_dtype == policy.sampler.compute_dtype == torch.float32
    import copy
    assert CDPActor(copy.deepcopy(policy).to(torch.bfloat16)).state_dtype == torch.bfloat16  # the weights' dtype
    actor = CDPActor(policy, cache_dtype=torch.bfloat16)
    specs = actor.state_specs()
    assert specs["kv_cache"].dtype == specs["chunk_obs"].dtype == torch.bfloat16
    assert specs["action_history"].dtype == torch.float32  # the history is what the actor executed, exactly
    assert actor.bytes_per_frame() < 0.6 * fp32.bytes_per_frame()
    a = collect(SerialEnv(2, [make_pendulum] * 2), actor, frames=2 * 12)
    b = collect(SerialEnv(2, [make_pendulum] * 2), fp32, frames=2 * 12)
    assert a["cdp", "kv_cache"].dtype == torch.bfloat16
    assert a["cdp", "kv_cache"][:, -1].abs().sum() > 0  # written after the AR steps
    # Same noise, history and observations: a bf16 cache moves the actions by bf16 rounding only.
    torch.testing.assert_close(a["action"], b["action"], atol=0.05, rtol=0)


def test_primer_overrides_only_documented_transform_hooks_on_the_installed_torchrl():
    """The primer works on the torchrl that is installed (CI installs the newest the pins allow, so this is the
    check that lets the pin move) and leans on nothing private of TensorDictPrimer: it defines only the hooks
    TorchRL documents for writing a Transform, and calls no private primer method."""
    import ast
    import inspect
    import re
    import textwrap
    from pathlib import Path

    import torchrl
    from packaging.version import Version

    from cdp.actor import _CDPPrimer

    hooks = {"transform_output_spec", "transform_observation_spec", "transform_input_spec", "_step", "_inv_call"}
    defined = {k for k in vars(_CDPPrimer) if not (k.startswith("__") and k.endswith("__"))}
    assert defined == hooks, defined ^ hooks
    tree = ast.parse(textwrap.dedent(inspect.getsource(_CDPPrimer)))
    private_calls = [n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr.startswith("_")
                     and not n.attr.endswith("__")
                     and isinstance(n.value, ast.Call) and getattr(n.value.func, "id", None) == "super"]
    assert not private_calls, f"the primer calls the base class's private {private_calls}"
    pins = re.search(r'"torchrl>=([\d.]+),<([\d.]+)"', (Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert Version(pins[1]) <= Version(torchrl.__version__.split("+")[0]) < Version(pins[2])


MULTISYNC_SCRIPT = """
import functools, sys
sys.path.insert(0, {tests!r})
import cdp
from torchrl.collectors import MultiSyncCollector
from helpers import make_pendulum
from cdp import CDPActor, CDPConfig, CausalDiffusionPolicy
if __name__ == "__main__":
    cfg = CDPConfig(history=8, n_valid=4, n_redundant=2, chunk=2, d_model=32, n_layers=2, cyclic_period=16,
                    num_inference_steps=3, dropout=0.0)
    env = make_pendulum()
    policy = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, cfg).eval()
    ms = MultiSyncCollector([functools.partial(make_pendulum, 9)] * 2, CDPActor(policy), frames_per_batch=40,
                            total_frames=80, auto_register_policy_transforms=True)
    for batch in ms:
        print(tuple(batch.shape), flush=True)
    ms.shutdown()
    print("shut down", flush=True)
"""


def test_multisync_collector_script_exits_after_shutdown(tmp_path):
    """A script that runs a MultiSyncCollector and shuts it down exits (torchrl 0.14.1 hung here at exit, as it
    did with a plain MLP policy; the README says so where it recommends MultiSyncCollector)."""
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "multisync.py"
    script.write_text(MULTISYNC_SCRIPT.format(tests=str(Path(__file__).parent)))
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.splitlines() == ["(2, 20)", "(2, 20)", "shut down"]
