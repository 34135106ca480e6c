"""A policy composed of parts of one's own (FiLM in one block, a user's MLP in another, the full
causal mask) saves, loads in a fresh process and acts the same."""
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Composite, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cdp import CDPConfig, CausalDiffusionPolicy
from cdp.modules import CONDITIONING_KEYS, MLP_KEYS, CausalActionBlock, FiLMConditioning

TESTS = Path(__file__).resolve().parent


def composed():
    from user_parts import GatedMLP

    cfg = CDPConfig(history=4, n_valid=2, n_redundant=1, chunk=2, d_model=32, n_layers=2, n_heads=4, cyclic_period=8,
                    temporal_mask="causal", dropout=0.0, num_inference_steps=3)
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 5))), Unbounded(shape=(3,)),
                                              cfg, seed=0)
    blocks = policy.sampler.transformer.blocks
    film = TensorDictModule(FiLMConditioning(32), *CONDITIONING_KEYS)
    blocks[0] = CausalActionBlock(blocks[0]["cta"], film, blocks[0]["mlp"])
    mlp = TensorDictModule(GatedMLP(32, 48), *MLP_KEYS)
    blocks[1] = CausalActionBlock(blocks[1]["cta"], blocks[1]["conditioning"], mlp)
    with torch.no_grad():
        for p in policy.parameters():   # weights away from their initial values, so a fresh build would differ
            p.add_(0.01 * torch.randn_like(p))
    return policy.eval()


def act(policy):
    td = TensorDict(observation=torch.linspace(-1, 1, 10).reshape(1, 2, 5), batch_size=[1])
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        return policy(td)["action_chunk"]


def test_a_composed_policy_round_trips_through_a_fresh_process(tmp_path):
    policy = composed()
    path = tmp_path / "policy.pt"
    policy.save(path)
    expected = act(policy)
    torch.save(expected, tmp_path / "expected.pt")
    script = f"""
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from cdp import CausalDiffusionPolicy
policy = CausalDiffusionPolicy.load({str(path)!r}).eval()
blocks = policy.sampler.transformer.blocks
assert type(blocks[0]["conditioning"].module).__name__ == "FiLMConditioning"
assert type(blocks[1]["mlp"].module).__name__ == "GatedMLP"
assert policy.config.temporal_mask == "causal"
td = TensorDict(observation=torch.linspace(-1, 1, 10).reshape(1, 2, 5), batch_size=[1])
with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
    got = policy(td)["action_chunk"]
torch.testing.assert_close(got, torch.load({str(tmp_path / "expected.pt")!r}), rtol=0, atol=1e-6)
print("same actions")
"""
    env = {**os.environ, "PYTHONPATH": f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0 and "same actions" in r.stdout, r.stderr[-3000:]


def test_a_part_whose_class_cannot_be_imported_is_named(tmp_path):
    policy = composed()
    payload = policy.payload()
    assert set(payload["parts"]) == {"blocks.0.conditioning", "blocks.1.mlp"}   # only what departs from the config
    payload["parts"]["blocks.1.mlp"]["tdmodule"]["class"] = "no_such_package.parts:GatedMLP"
    with pytest.raises(ValueError, match=r"blocks.1.mlp: its class no_such_package.parts:GatedMLP cannot be imported"):
        CausalDiffusionPolicy.from_payload(payload, source="p.pt")


def test_a_part_without_build_kwargs_saves_and_says_why_it_cannot_load(tmp_path):
    policy = composed()
    blocks = policy.sampler.transformer.blocks

    class Plain(torch.nn.Module):
        def forward(self, history, targets):
            return history, targets

    blocks[0] = CausalActionBlock(blocks[0]["cta"], blocks[0]["conditioning"], TensorDictModule(Plain(), *MLP_KEYS))
    policy.save(tmp_path / "p.pt")
    with pytest.raises(ValueError, match="blocks.0.mlp.*give its class a build_kwargs"):
        CausalDiffusionPolicy.load(tmp_path / "p.pt")


def test_parts_run_as_tensordict_modules_hooks_fire_and_selected_keys_hold():
    from cdp.modules import ActionMLP, Part, run_module

    cfg = CDPConfig(history=4, n_valid=2, n_redundant=1, chunk=2, d_model=16, n_layers=2, n_heads=2, cyclic_period=8,
                    dropout=0.0, num_inference_steps=3)
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 5))), Unbounded(shape=(3,)),
                                              cfg, seed=0).eval()
    calls = []
    policy.sampler.transformer.blocks[0]["cta"].register_forward_hook(lambda m, i, o: calls.append(type(m).__name__))
    act(policy)
    assert calls == ["Part"] * cfg.num_inference_steps          # once per denoising step, through the public call
    # A user's TensorDictModule with keyword dispatch, and a Part whose out_keys were narrowed.
    double = TensorDictModule(lambda history, targets: (2 * history, 2 * targets),
                              in_keys={"history": "history", "targets": "targets"}, out_keys=["history", "targets"])
    env = {"history": torch.ones(1, 4, 16), "targets": torch.ones(1, 2, 16)}
    run_module(double, env)
    assert env["history"].eq(2).all() and env["targets"].eq(2).all()
    mlp = Part(ActionMLP(16), *MLP_KEYS)
    mlp.select_out_keys("targets")
    history = torch.randn(1, 4, 16)
    env = run_module(mlp, {"history": history, "targets": torch.randn(1, 2, 16)})
    assert env["history"] is history                            # not selected: not written
    with pytest.raises(TypeError, match="lists"):
        Part(ActionMLP(16), {"history": "history"}, ["history"])


def test_saving_a_policy_leaves_the_random_state_alone(tmp_path):
    """payload() compares the parts with a reference block it builds: that must not draw from torch's RNG,
    or a run resumed from its checkpoint would take other dropout masks than the uninterrupted one."""
    policy = composed()
    torch.manual_seed(7)
    before = torch.get_rng_state()
    policy.save(tmp_path / "p.pt")
    assert torch.equal(torch.get_rng_state(), before)
