"""The history-use diagnostic: a gap on a model that can only copy its history, none on a DP."""
import torch
from tensordict import TensorDict
from torchrl.data import Composite, Unbounded

from cdp import CDPConfig, CausalDiffusionPolicy
from cdp.data import DemoDataset
from cdp.diagnose import history_use
from cdp.train import TrainConfig, Trainer


def constant_episodes(n=24, length=30):
    """Each episode repeats one random action; the observation says nothing, so only the history tells it."""
    g = torch.Generator().manual_seed(0)
    c = torch.rand(n, 2, generator=g) * 2 - 1
    frames = TensorDict(observation=torch.zeros(n * length, 3), action=c.repeat_interleave(length, 0),
                        episode=torch.arange(n).repeat_interleave(length), step=torch.arange(length).repeat(n),
                        success=torch.zeros(n * length, 1, dtype=torch.bool), batch_size=[n * length])
    return DemoDataset(frames, {"obs_keys": ["observation"], "obs": "state"})


def trained(ds, history, tmp_path):
    cfg = CDPConfig(history=history, n_valid=2, n_redundant=0, chunk=2, d_model=32, n_layers=1, n_heads=2,
                    cyclic_period=16, dropout=0.0, history_noise=0.0, num_inference_steps=4)
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 3))), Unbounded(shape=(2,)),
                                              cfg, seed=0)
    Trainer(policy, ds, TrainConfig(steps=300, batch_size=32, lr=3e-3, warmup_steps=10, log_every=100),
            tmp_path / f"run{history}", progress=False, logger=None).fit()
    return policy


def test_a_model_that_copies_its_history_shows_a_gap_and_a_dp_none(tmp_path):
    ds = constant_episodes()
    cdp = history_use(trained(ds, 4, tmp_path), ds, windows=128)
    gap, change = cdp["loss_gap"], cdp["action_change"]
    assert gap["other episode"] > 5 * cdp["loss"]["true"] and gap["zeroed"] > 5 * cdp["loss"]["true"], cdp
    assert change["other episode"] > 0.2 and change["zeroed"] > 0.2, cdp
    # The same episode earlier holds the same action: a model that copies its history barely notices.
    assert abs(gap["shifted"]) < 0.2 * gap["other episode"] and change["shifted"] < 0.5 * change["other episode"], cdp
    dp = history_use(trained(ds, 0, tmp_path), ds, windows=128)
    assert dp["loss_gap"] == {"other episode": 0.0, "zeroed": 0.0, "shifted": 0.0} and "no history" in dp["note"]


def test_the_cli_diagnoses_a_checkpoint_on_its_own_dataset(reach_data, tmp_path, capsys):
    import json

    from cdp.cli import main as cli
    from helpers import TINY

    out = tmp_path / "run"
    assert cli(["train", "--data", str(reach_data), "--out", str(out), "--steps", "2", "--eval-episodes", "0",
                "--quiet", "--set", *TINY]) == 0
    capsys.readouterr()
    assert cli(["history-use", "--checkpoint", str(out / "checkpoint.pt"), "--windows", "16",
                "--json", str(tmp_path / "h.json")]) == 0
    table = capsys.readouterr().out
    assert "| other episode |" in table and "| shifted by 8 |" in table
    result = json.loads((tmp_path / "h.json").read_text())
    assert result["windows"] == 16 and set(result["loss_gap"]) == {"other episode", "zeroed", "shifted"}
