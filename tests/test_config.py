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
