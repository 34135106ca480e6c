"""The policy as TensorDictModules: parts swapped by keys, the variants the config names, TorchRL conventions."""
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cdp import CDPActor, CDPConfig, CausalDiffusionPolicy
from cdp.cli import main as cli
from cdp.modules import (CONDITIONING_KEYS, ActionMLP, CausalActionBlock, CausalTemporalAttention, FiLMConditioning,
                         FullCausalMask, ImageEncoder, PointCloudEncoder, StateEncoder, VisualActionCrossAttention,
                         cta_mask)
from cdp.modules.transformer import CTA_KEYS, MASK_KEYS, MLP_KEYS, CTAMask
from helpers import TINY, make_pendulum, window_batch

DATA = Path(__file__).parent / "data"


def _policy(cfg, obs_dim=3, action_dim=1, seed=0):
    spec = Composite(observation=Unbounded(shape=(cfg.obs_frames, obs_dim)))
    return CausalDiffusionPolicy.from_specs(spec, Bounded(-2, 2, shape=(action_dim,)), cfg, seed=seed).eval()


def _written(module, td):
    """The leaf keys ``module`` adds to (or replaces in) ``td``, by running it."""
    before = {k: v for k, v in td.items(True, True)}
    out = module(td)
    return {k for k, v in out.items(True, True) if k not in before or v is not before[k]}


def _keys(keys):
    return {k if isinstance(k, str) or len(k) > 1 else k[0] for k in keys}


def _block_td(B=2, L=4, M=3, D=32, H=4, chunk=2):
    empty = torch.zeros(B, H, 0, D // H)
    return TensorDict(history=torch.randn(B, L, D), targets=torch.randn(B, M, D), history_mask=torch.ones(B, L, dtype=torch.bool),
                      mask=cta_mask(torch.ones(B, L, dtype=torch.bool), M, chunk), past_k=empty, past_v=empty,
                      history_memory=torch.randn(B * L // chunk, 3, D), target_memory=torch.randn(B, 3, D))


def test_every_public_module_writes_exactly_its_out_keys(small_config):
    cfg = small_config
    parts = [TensorDictModule(CausalTemporalAttention(32, 4), *CTA_KEYS),
             TensorDictModule(VisualActionCrossAttention(32, 4), *CONDITIONING_KEYS),
             TensorDictModule(FiLMConditioning(32), *CONDITIONING_KEYS),
             TensorDictModule(ActionMLP(32), *MLP_KEYS),
             TensorDictModule(CTAMask(2), *MASK_KEYS), TensorDictModule(FullCausalMask(), *MASK_KEYS),
             CausalActionBlock.from_config(CDPConfig(history=4, chunk=2, d_model=32))]
    for part in parts:
        td = _block_td()
        # Parts write tokens back under the same keys (new tensors), so compare by identity, not by name only.
        assert _written(part, td) == _keys(part.out_keys), part
    encoders = [StateEncoder({"observation": (5,)}, 32, 2), ImageEncoder({"pixels": (3, 16, 16)}, 32, 2),
                PointCloudEncoder({"point_cloud": (32, 3)}, 32, 2)]
    for enc in encoders:
        key, shape = next(iter(enc.shapes.items()))
        td = TensorDict({key: torch.rand(3, 2, *shape)}, batch_size=[3])
        assert _written(enc, td) == _keys(enc.out_keys)
    policy = _policy(cfg)
    td = TensorDict(observation=torch.randn(3, 2, 3), batch_size=[3])
    assert "action_chunk" in policy.out_keys
    assert _written(policy, td) == _keys(policy.out_keys)
    assert _written(policy.sampler, TensorDict({("cdp", "obs_tokens"): torch.randn(3, 2, 32)}, batch_size=[3])) \
        == _keys(policy.sampler.out_keys)
    actor = CDPActor(policy)
    state = actor.make_tensordict_primer().primers.zero().expand(3).clone()
    state.update({"observation": torch.randn(3, 2, 3), "is_init": torch.ones(3, 1, dtype=torch.bool)})
    assert _written(actor, state) == _keys(actor.out_keys)


def test_a_block_refuses_parts_whose_keys_do_not_fit():
    block = CausalActionBlock.from_config(CDPConfig(history=4, chunk=2, d_model=32))
    stray = TensorDictModule(FiLMConditioning(32), in_keys=["history", "targets", "history_memory", "goal"],
                             out_keys=["history", "targets"])
    with pytest.raises(ValueError, match=r"conditioning reads \['goal'\]"):
        CausalActionBlock(block["cta"], stray, block["mlp"])
    with pytest.raises(ValueError, match="no part writes"):
        CausalActionBlock(block["mlp"], block["conditioning"], block["mlp"])
    with pytest.raises(TypeError, match="mlp must be a TensorDictModule"):
        CausalActionBlock(block["cta"], block["conditioning"], ActionMLP(32))


class _Unconditioned(torch.nn.Module):
    """Conditioning that ignores the observation: a swap the sampler must then run."""

    def forward(self, history, targets, history_memory, target_memory):
        return history, targets


@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "optimize_for_inference"])
def test_the_sampler_runs_the_part_swapped_in_by_keys(small_config, compiled):
    cfg = small_config.replace(n_layers=1)
    policy = _policy(cfg)
    net = policy.sampler.transformer
    g = torch.Generator().manual_seed(0)
    obs_a, obs_b = torch.randn(2, 2, 32, generator=g), torch.randn(2, 2, 32, generator=g)
    args = (torch.randn(2, 8, 1, generator=g), torch.ones(2, 8, dtype=torch.bool), torch.randn(2, 2, 2, 32, generator=g),
            torch.tensor([8, 12]))
    noise = torch.randn(2, cfg.horizon, 1, generator=g)

    def sample(obs):
        return policy.sampler.sample(obs, *args, noise=noise)[0]

    assert (sample(obs_a) - sample(obs_b)).abs().max() > 1e-4  # VACA reads the observation
    block = net.blocks[0]
    net.blocks[0] = CausalActionBlock(block["cta"], TensorDictModule(_Unconditioned(), *CONDITIONING_KEYS), block["mlp"])
    if compiled:
        policy.optimize_for_inference()
    torch.testing.assert_close(sample(obs_a), sample(obs_b))  # nothing reads it now


@pytest.mark.parametrize("variant", [{"conditioning": "film"}, {"temporal_mask": "causal"}], ids=["film", "full-causal"])
def test_a_variant_trains_and_acts_through_the_actor_and_a_collector(small_config, variant):
    from torchrl.collectors import Collector

    from cdp.actor import exclude_state

    cfg = small_config.replace(**variant)
    env = make_pendulum(max_steps=20)
    policy = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, cfg, seed=0)
    kinds = {type(b["conditioning"].module) for b in policy.sampler.transformer.blocks}
    assert kinds == ({FiLMConditioning} if "conditioning" in variant else {VisualActionCrossAttention})
    assert isinstance(policy.sampler.transformer.mask.module, FullCausalMask if "temporal_mask" in variant else CTAMask)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    batch = window_batch(cfg, policy.obs_shapes, 1, 16, torch.Generator().manual_seed(0))
    losses = []
    policy.train()
    for _ in range(30):
        loss = policy.loss(batch, generator=torch.Generator().manual_seed(1))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses
    policy.eval()
    actor = CDPActor(policy)
    assert actor.use_cache == ("temporal_mask" not in variant)  # a causal mask's cache would be stale
    collector = Collector(env, actor, frames_per_batch=20, total_frames=40, auto_register_policy_transforms=True,
                          postproc=exclude_state)
    batches = list(collector)
    collector.shutdown()
    actions = torch.cat([b["action"] for b in batches])
    assert actions.shape == (40, 1) and torch.isfinite(actions).all()
    assert actions.abs().max() <= 2.0 + 1e-5 and actions.std() > 0


def test_a_full_causal_cache_is_stale_and_cta_is_exact(small_config):
    """Why CTA: with its chunk-local history rows the cached actor equals the uncached one; a full
    causal mask's cached K/V saw history that has left the window, so the two drift apart."""
    torch.manual_seed(0)
    obs = torch.randn(40, 2, 3)
    for mask, exact in (("cta", True), ("causal", False)):
        policy = _policy(small_config.replace(temporal_mask=mask, clip_sample=False))
        with torch.no_grad():  # weights of a trained size, not the 0.02 of init, so attention is not uniform
            for p in policy.parameters():
                p.add_(0.1 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
        runs = []
        for use_cache in (True, False):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the causal mask's cache is inexact: what this test shows
                actor = CDPActor(policy, use_cache=use_cache)
            td = actor.make_tensordict_primer().primers.zero()
            actions = []
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                for t in range(40):
                    td.update({"observation": obs[t], "is_init": torch.tensor([t == 0])})
                    td = actor(td)
                    actions.append(td["action"])
                    # the actor wrote its new state at the root, where the next step reads it
            runs.append(torch.stack(actions))
        gap = (runs[0] - runs[1]).abs().max().item()
        assert (gap < 1e-5) if exact else (gap > 1e-4), (mask, gap)


def test_deterministic_mode_repeats_actions_and_random_mode_samples(small_config):
    # An untrained x0-predictor nearly ignores its noise; an epsilon-predictor passes it through.
    policy = _policy(small_config.replace(prediction_type="epsilon"))
    obs = torch.randn(12, 2, 3, generator=torch.Generator().manual_seed(0))

    def rollout():
        actor = CDPActor(policy)
        td = actor.make_tensordict_primer().primers.zero()
        out = []
        for t in range(12):
            td.update({"observation": obs[t], "is_init": torch.tensor([t == 0])})
            td = actor(td)
            out.append(td["action"])
        return torch.stack(out)

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.manual_seed(1)
        a = rollout()
        torch.manual_seed(2)
        b = rollout()
    torch.testing.assert_close(a, b, atol=0, rtol=0)
    with set_exploration_type(ExplorationType.RANDOM):
        c, d = rollout(), rollout()
    assert (c - d).abs().max() > 1e-2


def test_multistep_actor_wrapper_runs_the_history_zero_baseline(small_config):
    from torchrl.envs import SerialEnv
    from torchrl.modules import MultiStepActorWrapper

    cfg = small_config.replace(history=0)
    env = SerialEnv(2, lambda: make_pendulum(max_steps=30))  # the wrapper indexes envs by is_init: a batch
    policy = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, cfg, seed=0).eval()
    calls = []
    policy.register_forward_hook(lambda *args: calls.append(1))
    actor = MultiStepActorWrapper(policy, n_steps=cfg.n_valid)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(12, actor)
    env.close()
    assert rollout["action"].shape == (2, 12, 1)
    assert len(calls) == 12 // cfg.n_valid  # one chunk per n_valid steps, for both envs at once
    # The wrapper executes the chunk the policy wrote, in order.
    first = rollout[:, 0]["action_chunk"]                                    # (envs, n_valid, A)
    torch.testing.assert_close(rollout["action"][:, : cfg.n_valid], first)


def test_from_specs_is_not_fooled_by_keys_that_transforms_add(small_config):
    env = TransformedEnv(make_pendulum(), RewardSum())
    assert "episode_reward" in env.observation_spec.keys()
    policy = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, small_config)
    assert policy.obs_keys == ["observation"]
    mixed = Composite(observation=Unbounded(shape=(2, 5)), pixels=Unbounded(shape=(3, 8, 8)))
    with pytest.raises(ValueError, match=r"cannot tell the observation keys.*'pixels'.*obs_keys="):
        CausalDiffusionPolicy.from_specs(mixed, Bounded(-1, 1, shape=(2,)), small_config)
    policy = CausalDiffusionPolicy.from_specs(mixed, Bounded(-1, 1, shape=(2,)), small_config, obs_keys=["observation"])
    assert policy.obs_keys == ["observation"]


def test_the_frame_stacking_advice_is_a_call_that_works(small_config):
    from torchrl.envs import GymEnv

    import cdp.envs  # noqa: F401  (the message names cdp.envs.FrameStack)

    env = GymEnv("Pendulum-v1")
    with pytest.raises(ValueError, match="FrameStack") as err:
        CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, small_config)
    call = str(err.value).split("frames with ")[1].split(" (or")[0]
    fixed = eval(call, {"TransformedEnv": TransformedEnv, "env": env, "cdp": cdp})  # the advice, run as written
    policy = CausalDiffusionPolicy.from_specs(fixed.observation_spec, fixed.action_spec, small_config)
    assert policy.obs_shapes == {"observation": (3,)}
    # An env stacking 3 frames for a policy of 2: the advice is the config that reads them, which works.
    three = TransformedEnv(env, cdp.envs.FrameStack({"observation": (3,)}, 3))
    with pytest.raises(ValueError, match=r"CDPConfig\(obs_frames=3\)") as err:
        CausalDiffusionPolicy.from_specs(three.observation_spec, three.action_spec, small_config)
    policy = CausalDiffusionPolicy.from_specs(three.observation_spec, three.action_spec,
                                              small_config.replace(obs_frames=3))
    assert policy.obs_shapes == {"observation": (3,)}


def test_a_version_1_checkpoint_loads_and_acts_as_it_did():
    """policy_v1.pt was written by cdp before the blocks were TensorDictModules (plain nn.Module blocks,
    other parameter names); policy_v1_expected.pt holds what that code sampled from it."""
    policy = CausalDiffusionPolicy.load(DATA / "policy_v1.pt").eval()
    e = torch.load(DATA / "policy_v1_expected.pt", weights_only=True)
    tokens = policy.encode(TensorDict(observation=e["observation"], batch_size=[2]))
    targets, _ = policy.sampler.sample(tokens, e["history"], e["mask"], e["chunk_obs"], e["step"], noise=e["noise"])
    torch.testing.assert_close(targets, e["targets"], atol=1e-6, rtol=0)


def test_the_cli_trains_and_evaluates_a_film_full_causal_policy(reach_data, tmp_path):
    run = tmp_path / "film"
    assert cli(["train", "--env", "metaworld/reach", "--data", str(reach_data), "--out", str(run), "--steps", "2",
                "--eval-episodes", "0", "--quiet", "--logger", "none",
                "--set", *TINY, "conditioning=film", "temporal_mask=causal"]) == 0
    policy = CausalDiffusionPolicy.load(run / "checkpoint.pt")
    assert (policy.config.conditioning, policy.config.temporal_mask) == ("film", "causal")
    assert isinstance(policy.sampler.transformer.blocks[0]["conditioning"].module, FiLMConditioning)
    assert cli(["eval", "--checkpoint", str(run / "checkpoint.pt"), "--episodes", "1", "--max-steps", "20",
                "--json", str(tmp_path / "eval.json"), "--quiet"]) == 0
    assert (tmp_path / "eval.json").exists()


def test_evaluate_in_parallel_envs_runs_each_envs_share_of_episodes(small_config):
    """Evaluation in a ParallelEnv: each env runs its share; shutting the collector down closes the env once."""
    from cdp.envs import make_env
    from cdp.evaluate import evaluate

    env = make_env("metaworld/reach", obs="state")
    policy = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, small_config, seed=0)
    env.close()
    r = evaluate(policy, "metaworld/reach", "state", episodes=4, max_steps=12, n_envs=2)
    assert r["episodes"] == 4 and r["mean_length"] == 12
    env = make_env("metaworld/reach", obs="point_cloud", num_points=64)
    cloud_policy = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, small_config, seed=0)
    env.close()
    r = evaluate(cloud_policy, "metaworld/reach", "point_cloud", episodes=1, max_steps=5, occlusion=0.5, dropout=0.2,
                 env_kwargs={"num_points": 64})
    assert r["episodes"] == 1
    with pytest.raises(ValueError, match="degrade point clouds"):
        evaluate(policy, "metaworld/reach", "state", episodes=1, max_steps=5, dropout=0.5)


def test_one_evaluation_seed_is_one_evaluation_and_leaves_the_global_rng_alone(small_config):
    """The policy's sampling noise is seeded with the episodes: the same seed twice gives the same returns
    whatever torch's RNG held, another seed other ones, and torch's RNG is as it was."""
    from cdp.envs import make_env
    from cdp.evaluate import evaluate

    env = make_env("metaworld/reach", obs="state")
    policy = CausalDiffusionPolicy.from_specs(env.observation_spec, env.action_spec, small_config, seed=0)
    env.close()
    torch.manual_seed(1)
    before = torch.get_rng_state()
    a = evaluate(policy, "metaworld/reach", "state", episodes=2, max_steps=10, seed=5)
    assert torch.equal(torch.get_rng_state(), before)
    torch.manual_seed(2)
    b = evaluate(policy, "metaworld/reach", "state", episodes=2, max_steps=10, seed=5)
    c = evaluate(policy, "metaworld/reach", "state", episodes=2, max_steps=10, seed=6)
    assert a["mean_return"] == b["mean_return"] and a["mean_return"] != c["mean_return"]
