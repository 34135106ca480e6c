"""Pretrained folders: config.json + model.safetensors, read back in a fresh process with no pickle loaded, the
same actions; a folder edited or cut off is refused with one line; only cdp's two files are written."""
import json
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cdp import CDPConfig, CausalDiffusionPolicy
from cdp.cli import main as cli
from test_cache import trained_looking

CFG = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=1, n_heads=4,
                cyclic_period=16, num_inference_steps=3)


def _policy(conditioning="vaca"):
    torch.manual_seed(0)
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 5))),
                                              Bounded(-1, 1, shape=(3,)), CFG.replace(conditioning=conditioning))
    trained_looking(policy.sampler)
    policy.normalizer.set_range("observation", -torch.arange(1.0, 6.0), torch.arange(1.0, 6.0))
    return policy.eval()


def _actions(policy):
    obs = torch.linspace(-1, 1, 2 * 2 * 5).reshape(2, 2, 5)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(TensorDict(observation=obs, batch_size=[2]))["action_chunk"]


# A fresh interpreter where any unpickling fails: the folder must load from JSON and safetensors alone.
FRESH = """
import pickle, sys, torch
def no(*a, **k):
    raise AssertionError("a pickle was loaded")
pickle.load = pickle.loads = torch.load = no
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from cdp import CausalDiffusionPolicy
policy = CausalDiffusionPolicy.from_pretrained(sys.argv[1])
assert not policy.training
obs = torch.linspace(-1, 1, 2 * 2 * 5).reshape(2, 2, 5)
with set_exploration_type(ExplorationType.DETERMINISTIC):
    out = policy(TensorDict(observation=obs, batch_size=[2]))["action_chunk"]
print(repr(out.flatten().tolist()))
"""


@pytest.mark.parametrize("conditioning", ["vaca", "film"])
def test_from_pretrained_acts_the_same_in_a_fresh_process_without_pickles(tmp_path, conditioning):
    policy = _policy(conditioning)
    folder = policy.save_pretrained(tmp_path / "pretrained")
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]
    config = json.loads((folder / "config.json").read_text())
    assert config["policy"]["config"]["conditioning"] == conditioning
    assert config["normalizer"]["observation"]["scale"] == [1.0, 2.0, 3.0, 4.0, 5.0]
    from safetensors.torch import load_file
    assert set(load_file(folder / "model.safetensors")) == set(policy.state_dict())
    out = subprocess.run([sys.executable, "-c", FRESH, str(folder)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    got = torch.tensor(eval(out.stdout.strip().splitlines()[-1]))
    torch.testing.assert_close(got, _actions(policy).flatten(), atol=1e-6, rtol=0)
    assert not CausalDiffusionPolicy.from_pretrained(folder).training


def test_an_edited_or_cut_off_folder_is_refused_and_a_users_folder_is_not_written(tmp_path):
    policy = _policy()
    folder = policy.save_pretrained(tmp_path / "p")
    weights = folder / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="does not match the checksum"):
        CausalDiffusionPolicy.from_pretrained(folder)
    policy.save_pretrained(folder)  # saved again over cdp's own folder: fine
    config = json.loads((folder / "config.json").read_text())
    config["normalizer"]["action"]["scale"][0] = 9.0
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="normaliser statistics for 'action' differ"):
        CausalDiffusionPolicy.from_pretrained(folder)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.json").write_text('{"model_type": "bert"}')
    with pytest.raises(FileExistsError, match="is not a cdp pretrained config"):
        policy.save_pretrained(mine)
    assert (mine / "config.json").read_text() == '{"model_type": "bert"}' and len(list(mine.iterdir())) == 1
    with pytest.raises(FileNotFoundError, match="model.safetensors is missing"):
        CausalDiffusionPolicy.from_pretrained(mine)


def test_cdp_export_pretrained_writes_a_checkpoints_policy(tmp_path, capsys):
    policy = _policy()
    policy.save(tmp_path / "policy.pt")
    assert cli(["export-pretrained", "--checkpoint", str(tmp_path / "policy.pt"), "--out", str(tmp_path / "hf")]) == 0
    torch.testing.assert_close(_actions(CausalDiffusionPolicy.from_pretrained(tmp_path / "hf")), _actions(policy))
    assert cli(["export-pretrained", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "x")]) == 2
    assert "--checkpoint" in capsys.readouterr().err


def test_a_second_writer_on_the_same_folder_is_refused_while_one_writes(tmp_path):
    import os

    from cdp.folders import FolderError

    policy = _policy()
    folder = tmp_path / "p"
    lock = tmp_path / ".p.cdp-lock"  # what another process's save holds while it writes (a live pid: our parent)
    lock.write_text(json.dumps({"pid": os.getppid(), "host": os.uname().nodename, "since": "now"}))
    with pytest.raises(FolderError, match="in use by another cdp process"):
        policy.save_pretrained(folder)
    assert not folder.exists()
    lock.unlink()
    policy.save_pretrained(folder)
    assert not lock.exists(), "the lock is released after a save"
    CausalDiffusionPolicy.from_pretrained(folder)


def test_push_to_hub_and_a_hub_id_round_trip_offline_through_the_hub_cache(tmp_path, monkeypatch):
    """push_to_hub's upload lands in a local stand-in for the hub, laid out as huggingface_hub's cache;
    a fresh process with HF_HUB_OFFLINE=1 loads the hub id from that cache and acts the same."""
    import shutil

    import huggingface_hub

    cache, calls = tmp_path / "hub-cache", []

    class LocalHub:  # the two HfApi calls push_to_hub makes, served by a folder
        def __init__(self, token=None):
            calls.append(("token", token))

        def create_repo(self, repo_id, private=None, exist_ok=False, repo_type=None):
            calls.append(("create", repo_id, private, exist_ok, repo_type))

        def upload_folder(self, repo_id, folder_path, commit_message, revision=None, repo_type=None):
            repo = cache / f"models--{repo_id.replace('/', '--')}"
            commit = "0" * 39 + "1"
            shutil.copytree(folder_path, repo / "snapshots" / commit)
            (repo / "refs").mkdir()
            (repo / "refs" / "main").write_text(commit)
            calls.append(("upload", sorted(p.name for p in __import__("pathlib").Path(folder_path).iterdir())))
            return f"local://{repo_id}@{commit}"

    monkeypatch.setattr(huggingface_hub, "HfApi", LocalHub)
    policy = _policy()
    assert policy.push_to_hub("me/reach", private=True, token="t") == "local://me/reach@" + "0" * 39 + "1"
    assert calls == [("token", "t"), ("create", "me/reach", True, True, "model"),
                     ("upload", ["README.md", "config.json", "model.safetensors"])]
    card = (cache / "models--me--reach" / "snapshots" / ("0" * 39 + "1") / "README.md").read_text()
    assert "from_pretrained(\"me/reach\")" in card and "History 8" in card
    env = {**__import__("os").environ, "HF_HUB_OFFLINE": "1", "HF_HUB_CACHE": str(cache)}
    out = subprocess.run([sys.executable, "-c", FRESH, "me/reach"], capture_output=True, text=True, env=env,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert torch.allclose(torch.tensor(eval(out.stdout.strip().splitlines()[-1])), _actions(policy).flatten())
    # An id the cache does not hold, offline: one line naming it.
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(FileNotFoundError, match="me/other is no folder here and the hub gave no snapshot"):
        CausalDiffusionPolicy.from_pretrained("me/other", cache_dir=cache)
