"""Config files: presets are YAML files shipped in the package, --set goes on top (parsed by
OmegaConf), and every run writes its resolved config and command, which repeat it bitwise."""
import shutil

import pytest
import torch

from cdp.cli import PRESETS, main as cli, read_config
from helpers import TINY


@pytest.fixture
def data(reach_data, tmp_path):
    copy = tmp_path / "data"
    shutil.copytree(reach_data, copy)
    return copy


def test_presets_are_the_shipped_files():
    from importlib.resources import files

    shipped = sorted(p.name.removesuffix(".yaml") for p in (files("cdp") / "presets").iterdir()
                     if p.name.endswith(".yaml"))
    assert shipped == sorted(PRESETS) and {"quickstart", "sim-state", "robofactory-point_cloud"} <= set(shipped)
    assert PRESETS["quickstart"]["train"]["steps"] == 3000 and PRESETS["robofactory-pixels"]["model"] == {
        "history_noise": 0.5}


def test_a_run_is_repeated_bitwise_from_its_written_config(data, tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    argv = ["train", "--data", str(data), "--out", str(a), "--steps", "3", "--eval-episodes", "0", "--quiet",
            "--set", *TINY, "dropout=0.1", "--set", "betas=[0.8, 0.9]", "lr=1"]
    assert cli(argv) == 0
    conf = read_config(a / "config.yaml")
    assert conf["train"]["betas"] == [0.8, 0.9] and conf["train"]["lr"] == 1.0 and conf["model"]["d_model"] == 32
    assert conf["data"] == str(data.resolve()) and conf["policy"] == "cdp"
    assert (a / "command.txt").read_text().split()[:2] == ["cdp", "train"] and "betas=[0.8, 0.9]" in (
        a / "command.txt").read_text()
    assert cli(["train", "--config", str(a / "config.yaml"), "--out", str(b), "--quiet"]) == 0
    wa = torch.load(a / "checkpoint.pt", weights_only=True)["model"]["state_dict"]
    wb = torch.load(b / "checkpoint.pt", weights_only=True)["model"]["state_dict"]
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    # --set on top of a config file; an --overwrite removes the written config with the rest.
    assert cli(["train", "--config", str(a / "config.yaml"), "--out", str(b), "--quiet", "--overwrite",
                "--set", "steps=2"]) == 0
    assert read_config(b / "config.yaml")["train"]["steps"] == 2


@pytest.mark.parametrize("text, needle", [("bogus: 1\n", "unknown key 'bogus'"),
                                          ("model:\n  widthh: 3\n", "model.widthh is not a field of CDPConfig"),
                                          ("train: 3\n", "'train' must be a mapping"),
                                          ("model: [unclosed\n", "not a YAML config")])
def test_a_bad_config_file_is_one_line_naming_the_key(data, tmp_path, capsys, text, needle):
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    assert cli(["train", "--config", str(bad), "--data", str(data), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and needle in err[0], err


def test_the_api_trainer_keeps_the_cli_promises(reach_data, tmp_path):
    from cdp import CDPConfig
    from cdp.cli import _build_policy
    from cdp.data import DemoDataset
    from cdp.train import RunFolderError, TrainConfig, Trainer

    ds = DemoDataset.load(reach_data)
    cfg = CDPConfig(history=8, n_valid=4, n_redundant=0, chunk=4, d_model=32, n_layers=1, cyclic_period=16)
    tcfg = TrainConfig(steps=2, batch_size=4, warmup_steps=1, log_every=1)

    def trainer(out, **kw):
        return Trainer(_build_policy(ds, cfg.to_dict(), "cdp"), ds, tcfg, out, progress=False, **kw)

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(RunFolderError, match="notes.txt"):
        trainer(mine).fit()
    assert [p.name for p in mine.iterdir()] == ["notes.txt"] and (mine / "notes.txt").read_text() == "keep"
    run = tmp_path / "run"
    trainer(run).fit()
    logs = list(run.rglob("*.csv"))
    assert any(p.name == "loss.csv" and p.parent.name == "train" for p in logs), logs   # CSV logs by default
    before = (run / "checkpoint.pt").read_bytes()
    with pytest.raises(RunFolderError, match="holds another run"):
        trainer(run).fit()
    assert (run / "checkpoint.pt").read_bytes() == before
    trainer(run, overwrite=True).fit()
    resumed = trainer(run).resume()
    assert resumed.step == 2


def test_a_sampler_is_passed_in_and_a_wrong_out_key_is_named():
    from tensordict.nn import TensorDictModule
    from torch import nn
    from torchrl.data import Composite, Unbounded

    from cdp import CDPConfig, CausalDiffusionPolicy
    from cdp.modules import DiffusionSampler

    cfg = CDPConfig(history=4, n_valid=2, n_redundant=0, chunk=2, d_model=16, n_layers=1, n_heads=2, cyclic_period=8)
    spec, act = Composite(observation=Unbounded(shape=(2, 3))), Unbounded(shape=(2,))
    sampler = DiffusionSampler(2, cfg)
    policy = CausalDiffusionPolicy.from_specs(spec, act, cfg, sampler=sampler)
    assert policy.sampler is sampler
    wrong = TensorDictModule(nn.Linear(3, 16), in_keys=["observation"], out_keys=["tokens"])
    with pytest.raises(ValueError, match=r"writes \['tokens'\], but the sampler reads \('cdp', 'obs_tokens'\)"):
        CausalDiffusionPolicy.from_specs(spec, act, cfg, encoder=wrong)
    with pytest.raises(ValueError, match="3-d actions"):
        CausalDiffusionPolicy.from_specs(spec, act, cfg, sampler=DiffusionSampler(3, cfg))


def test_python_m_cdp_train_takes_the_train_arguments():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "cdp", "train", "--help"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "usage: cdp train" in r.stdout and "--config" in r.stdout
    # The old entry (train.py no longer imports the CLI above it) says where the entry went.
    r = subprocess.run([sys.executable, "-m", "cdp.train", "--help"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "run `python -m cdp train ...`" in r.stderr, r.stderr


@pytest.mark.parametrize("text, needle", [
    ("train:\n  steps: abc\n", "train.steps"),
    ("model:\n  history: 8.5\n", "model.history"),
    ("eval: abc\n", "'eval' must be a mapping"),
    ("eval:\n  episodes: -5\n", "eval.episodes: must be at least 0"),
    ("train:\n  device: cuda\n", "train.device"),
    ("model:\n  n_heads: 3\n", "n_heads (3)"),
    ("train:\n  lr: -1\n", "TrainConfig.lr"),
    ("policy: ../../esc\n", "policy: must be cdp or dp"),
    ("policy: ${oc.env:HOME}\n", "policy: must be cdp or dp"),
    ("obs: lidar\n", "obs: must be one of"),
])
def test_a_bad_value_in_a_config_file_is_refused_before_anything_runs(data, tmp_path, capsys, text, needle):
    import torch as _torch

    if "cuda" in text and _torch.cuda.is_available():
        pytest.skip("this machine has a GPU, so cuda is a good device")
    work = tmp_path / "work"
    work.mkdir()
    bad = work / "bad.yaml"
    bad.write_text(text)
    before = sorted(p for p in tmp_path.rglob("*"))
    assert cli(["train", "--config", str(bad), "--data", str(data), "--out", str(work / "a" / "r"),
                "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and needle in err[0], err
    assert sorted(p for p in tmp_path.rglob("*")) == before  # nothing made, inside --out or above it


def test_resuming_from_an_edited_config_file_applies_or_refuses_the_edit(data, tmp_path, capsys):
    run = tmp_path / "run"
    assert cli(["train", "--data", str(data), "--out", str(run), "--steps", "2", "--eval-episodes", "0",
                "--quiet", "--set", *TINY]) == 0
    conf = run / "config.yaml"
    text = conf.read_text()
    conf.write_text(text.replace("lr: 0.001", "lr: 0.5") if "lr: 0.001" in text else text.replace("  lr:", "  lr: 0.5 #"))
    capsys.readouterr()
    assert cli(["train", "--config", str(conf), "--out", str(run), "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--resume: lr was" in err and "0.5" in err
    conf.write_text(text.replace("\n  steps: 2\n", "\n  steps: 4\n"))
    assert cli(["train", "--config", str(conf), "--out", str(run), "--resume", "--quiet"]) == 0
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 4
    assert read_config(conf)["train"]["steps"] == 4
