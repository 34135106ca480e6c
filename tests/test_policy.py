"""CausalDiffusionPolicy: training signal, encoders through keys, checkpoints, errors."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded

from cdp import CDPConfig, CausalDiffusionPolicy
from cdp.modules import ImageEncoder, PointCloudEncoder, StateEncoder

from helpers import window_batch


def specs(shapes, frames=2, action_dim=3):
    obs = Composite({k: Unbounded(shape=(frames, *s)) for k, s in shapes.items()})
    return obs, Bounded(-1, 1, shape=(action_dim,))


def test_loss_falls_and_policy_overfits_a_tiny_dataset(small_config):
    """Eight windows whose targets are a fixed function of the observation.

    A predictor that ignored the observation would do no better than the
    targets' variance: targets are uniform on [-1, 1], variance 1/3. We ask
    the sampled chunk's MSE (5 DDIM steps from fresh noise) to fall below
    0.06, more than 5x under that, which only a policy that learned the map
    from observation to chunk reaches (800 steps end near 0.03, 1200 near
    0.01; the summation order, and so the exact value, varies with the
    thread count).
    """
    torch.manual_seed(0)
    cfg = small_config
    policy = CausalDiffusionPolicy.from_specs(*specs({"observation": (5,)}), cfg)
    g = torch.Generator().manual_seed(0)
    batch = window_batch(cfg, {"observation": (5,)}, 3, B=8, generator=g)
    opt = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    losses = []
    for _ in range(800):
        loss = policy.loss(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-50:]) / 50 < 0.2 * sum(losses[:50]) / 50
    policy.eval()
    td = batch.select("observation").copy()
    td["cdp", "action_history"] = policy.normalizer.normalize("action", batch["history", "action"])
    td["cdp", "history_mask"] = batch["history", "mask"]
    td["cdp", "chunk_obs"] = policy.encode(batch["history", "obs"])
    td["cdp", "step"] = batch["step"][:, None]
    torch.manual_seed(1)
    pred = policy(td)["cdp", "targets"]
    mse = (pred - batch["action"]).pow(2).mean().item()
    assert mse < 0.06, mse


@pytest.mark.parametrize("shapes,encoder_cls", [
    ({"observation": (6,)}, StateEncoder),
    ({"pixels": (3, 32, 32)}, ImageEncoder),
    ({"point_cloud": (64, 3)}, PointCloudEncoder),
    ({("robot", "state"): (4,)}, StateEncoder),
    ({"agent_pos": (4,), "point_cloud": (64, 3)}, PointCloudEncoder),
])
def test_encoders_swap_through_keys(small_config, shapes, encoder_cls):
    cfg = small_config
    torch.manual_seed(0)
    policy = CausalDiffusionPolicy.from_specs(*specs(shapes), cfg)
    assert type(policy.encoder) is encoder_cls
    assert set(policy.encoder.in_keys) == set(shapes)
    batch = window_batch(cfg, shapes, 3, B=4)
    loss = policy.loss(batch)["loss"]
    loss.backward()
    grads = [p.grad for p in policy.encoder.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads), "the encoder must receive gradient"
    policy.eval()
    out = policy(batch.select(*shapes))
    assert out["action_chunk"].shape == (4, cfg.n_valid, 3)
    assert torch.isfinite(out["action_chunk"]).all()
    # The observation must matter: other observations, other actions (same noise).
    torch.manual_seed(3)
    a = policy(batch.select(*shapes).clone())["action_chunk"]
    torch.manual_seed(3)
    b = policy(window_batch(cfg, shapes, 3, B=4, generator=torch.Generator().manual_seed(9)).select(*shapes))["action_chunk"]
    assert (a - b).abs().max() > 1e-4


def test_custom_encoder_is_used_as_given(small_config):
    enc = StateEncoder({"a": (3,), "b": (2,)}, d_model=small_config.d_model)
    obs_spec = Composite(a=Unbounded(shape=(2, 3)), b=Unbounded(shape=(2, 2)), c=Unbounded(shape=(2, 7)))
    policy = CausalDiffusionPolicy.from_specs(obs_spec, Bounded(-1, 1, shape=(2,)), small_config, encoder=enc)
    assert policy.encoder is enc and policy.obs_keys == ["a", "b"]


def test_save_load_round_trip(tmp_path, small_config):
    torch.manual_seed(0)
    policy = CausalDiffusionPolicy.from_specs(*specs({"point_cloud": (32, 3), "pos": (4,)}), small_config).eval()
    policy.normalizer.set_range("pos", torch.full((4,), -3.0), torch.full((4,), 5.0))
    path = tmp_path / "p.pt"
    policy.save(path)
    loaded = CausalDiffusionPolicy.load(path).eval()
    assert loaded.config == policy.config
    td = TensorDict({"point_cloud": torch.randn(2, 2, 32, 3), "pos": torch.randn(2, 2, 4)}, batch_size=[2])
    torch.manual_seed(5)
    a = policy(td.clone())["action_chunk"]
    torch.manual_seed(5)
    b = loaded(td.clone())["action_chunk"]
    assert torch.equal(a, b)
    torch.testing.assert_close(loaded.normalizer.normalize("pos", torch.tensor([5.0] * 4)), torch.ones(4))


def test_load_rejects_bad_files(tmp_path, small_config):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="junk.pt is not a readable cdp checkpoint"):
        CausalDiffusionPolicy.load(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="not a cdp policy checkpoint"):
        CausalDiffusionPolicy.load(other)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        CausalDiffusionPolicy.load(tmp_path / "missing.pt")
    good = tmp_path / "good.pt"
    CausalDiffusionPolicy.from_specs(*specs({"observation": (5,)}), small_config).save(good)
    with pytest.raises(ValueError, match=r"different config \(history: file 8, given 4"):
        CausalDiffusionPolicy.load(good, config=small_config.replace(history=4))


@pytest.mark.parametrize("field,value,match", [
    ("history", 10, "history: must be a multiple of chunk"),
    ("n_valid", 6, "n_valid: must be a multiple of chunk"),
    ("cyclic_period", 20, r"cyclic_period: must be >= history \+ n_valid \+ n_redundant \(32\)"),
    ("d_model", 30, "d_model: must be a multiple of n_heads"),
    ("prediction_type", "v", "prediction_type: must be one of"),
    ("chunk", 0, "chunk: must be a positive integer"),
    ("dropout", 1.5, "dropout"),
    ("num_inference_steps", 500, "num_inference_steps"),
])
def test_bad_config_names_the_field(field, value, match):
    with pytest.raises(ValueError, match=f"CDPConfig.{match}"):
        CDPConfig(**{field: value})


def test_bad_inputs_name_key_and_shape(small_config):
    policy = CausalDiffusionPolicy.from_specs(*specs({"observation": (5,)}), small_config).eval()
    with pytest.raises(ValueError, match=r"observation 'observation': expected shape \[\.\.\., 2, 5\]"):
        policy(TensorDict(observation=torch.randn(3, 2, 6), batch_size=[3]))
    with pytest.raises(KeyError, match=r"\['observation'\] missing"):
        policy(TensorDict(obs=torch.randn(3, 2, 5), batch_size=[3]))
    with pytest.raises(ValueError, match="leading frame dim of obs_frames=2"):
        CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(5,))), Bounded(-1, 1, shape=(2,)),
                                         small_config)
    batch = window_batch(small_config, {"observation": (5,)}, 3, B=2)
    batch["action"] = batch["action"][:, :3]
    with pytest.raises(ValueError, match=r"batch 'action': expected shape \[B, 6, 3\]"):
        policy.loss(batch)
