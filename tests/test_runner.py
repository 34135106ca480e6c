"""PolicyRunner: one env frame in, one action out, with the frame queue, history and cache kept inside; the same
actions as CDPActor in a collector, over 2 envs that reset at different steps."""
from functools import partial

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, GymEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType

from cdp import CDPActor, CDPConfig, CausalDiffusionPolicy, PolicyRunner
from cdp.envs import FrameStack
from test_cache import trained_looking

CFG = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=1, n_heads=4,
                cyclic_period=16, num_inference_steps=3, dropout=0.0)


def _pendulum(max_steps):
    return TransformedEnv(GymEnv("Pendulum-v1"), Compose(StepCounter(max_steps=max_steps),
                                                         FrameStack({"observation": (3,)}, CFG.obs_frames)))


@pytest.mark.parametrize("use_cache", [True, False])
def test_select_action_equals_the_actor_in_a_collector_over_two_envs_with_resets(use_cache):
    env = SerialEnv(2, [partial(_pendulum, 9), partial(_pendulum, 13)])  # the envs reset at different steps
    env.set_seed(0)
    torch.manual_seed(0)
    policy = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, CFG)
    trained_looking(policy.sampler)
    policy.eval()
    collector = Collector(env, CDPActor(policy, use_cache=use_cache), frames_per_batch=60, total_frames=60,
                          auto_register_policy_transforms=True, exploration_type=ExplorationType.DETERMINISTIC)
    batch = next(iter(collector))                                               # [2 envs, 30 steps]
    collector.shutdown()
    assert batch["is_init"][0, 9] and batch["is_init"][1, 13] and not batch["is_init"][0, 13]
    runner = PolicyRunner(policy, batch_size=2, use_cache=use_cache)
    for t in range(batch.shape[1]):
        starts = batch["is_init"][:, t].reshape(-1).nonzero().reshape(-1)
        runner.reset(starts.tolist())
        action = runner.select_action({"observation": batch["observation"][:, t, -1]})   # the newest frame only
        torch.testing.assert_close(action, batch["action"][:, t], atol=1e-5, rtol=0, msg=f"step {t}")


def test_one_robot_unbatched_frames_and_bad_input():
    torch.manual_seed(0)
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 5))),
                                              Bounded(-1, 1, shape=(3,)), CFG)
    runner = PolicyRunner(policy)
    a = runner.select_action({"observation": torch.zeros(5)})
    assert a.shape == (3,) and torch.isfinite(a).all()
    b = runner.select_action({"observation": torch.zeros(1, 5)})
    assert b.shape == (1, 3)
    with pytest.raises(KeyError, match="observation key 'observation' is missing"):
        runner.select_action({"state": torch.zeros(5)})
    with pytest.raises(ValueError, match=r"observation 'observation' has shape \[7\]; one frame is \[5\]"):
        runner.select_action({"observation": torch.zeros(7)})
    with pytest.raises(TypeError, match="must be a dict"):
        runner.select_action(torch.zeros(5))
    step = runner._state["step"].clone()
    with pytest.raises(FloatingPointError, match="not finite"):
        runner.select_action({"observation": torch.full((5,), float("nan"))})
    assert torch.equal(runner._state["step"], step), "a refused frame moved the runner's state"
    with pytest.raises(IndexError, match="out of range"):
        runner.reset(env_ids=[1])
    with pytest.raises(ValueError, match="batch_size must be a count"):
        PolicyRunner(policy, batch_size=0)


def test_a_lerobot_keyed_policy_takes_nested_or_dotted_frames():
    """A policy trained on a LeRobot import reads ("observation", "state"): the runner takes that frame as a
    TensorDict, nested dicts or LeRobot's flat "observation.state", and all three give the same action."""
    from tensordict import TensorDict

    key = ("observation", "state")
    torch.manual_seed(0)
    policy = CausalDiffusionPolicy.from_specs(Composite({key: Unbounded(shape=(2, 5))}), Bounded(-1, 1, shape=(3,)),
                                              CFG, obs_keys=[key])
    x = torch.randn(5)
    actions = []
    for frame in (TensorDict({key: x}), {"observation": {"state": x}}, {"observation.state": x}, {key: x}):
        runner = PolicyRunner(policy)
        actions.append(runner.select_action(frame))
    for a in actions[1:]:
        assert torch.equal(a, actions[0])
    with pytest.raises(KeyError, match=r"observation key \('observation', 'state'\) is missing"):
        PolicyRunner(policy).select_action({"observation": x})
