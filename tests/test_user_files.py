"""Nothing of the user's is ever touched, and a run records what it really did.

Each case is a fault a user hit: the user's files are checked byte for byte (hash, size, mtime)
before and after, with the exit code and the one-line message."""
import hashlib
import json
import os
import shutil
import subprocess
import sys
import warnings

import pytest
import torch

from cdp.cli import main as cli
from cdp.data import DatasetError, DemoDataset
from helpers import TINY
from helpers import one_line_error as refused


def snapshot(*paths):
    """(sha256, size, mtime) of every file under ``paths``, following nothing."""
    out = {}
    for root in paths:
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for p in files:
            st = os.lstat(p)
            out[str(p)] = (hashlib.sha256(p.read_bytes()).hexdigest(), st.st_size, st.st_mtime_ns)
    return out


def train(data, out, *extra):
    return ["train", "--data", str(data), "--out", str(out), "--eval-episodes", "0", "--quiet", "--set", *TINY, *extra]


def collect(out, episodes=3):
    return ["collect", "--env", "metaworld/reach", "--episodes", str(episodes), "--max-steps", "60", "--out", str(out),
            "--quiet"]


@pytest.fixture
def data(reach_data, tmp_path):
    copy = tmp_path / "data"
    shutil.copytree(reach_data, copy)
    return copy


def edit_meta(folder, fn):
    meta = json.loads((folder / "meta.json").read_text())
    fn(meta)
    (folder / "meta.json").write_text(json.dumps(meta))


# -- cdp writes, truncates and deletes only what it created --------------------------------------------
def test_continuing_a_dataset_never_writes_through_a_symlinked_column(data, tmp_path, capsys):
    mine = tmp_path / "mine.bin"
    shutil.copy(data / "action.bin", mine)
    with open(mine, "ab") as f:
        f.write(b"tail the user wrote")       # bytes past the manifest's: a truncation would cut them
    (data / "action.bin").unlink()
    (data / "action.bin").symlink_to(mine)
    before = snapshot(mine)
    refused(capsys, collect(data), "action.bin", "symbolic link")
    assert snapshot(mine) == before


def test_a_manifest_naming_a_path_outside_is_refused_before_any_write(data, tmp_path, capsys):
    mine = tmp_path / "elsewhere.bin"
    shutil.copy(data / "action.bin", mine)
    before = snapshot(mine)
    edit_meta(data, lambda m: next(f for f in m["files"] if f["file"] == "action.bin").update(file=str(mine)))
    refused(capsys, collect(data), "points outside the dataset")
    assert snapshot(mine) == before


def test_overwrite_and_resume_touch_only_the_files_cdp_recorded(data, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli(train(data, out, "--steps", "2")) == 0
    # A user's folders that look like logs, and a CSV under a scalars/ folder of their own.
    (out / "results" / "scalars").mkdir(parents=True)
    (out / "results" / "scalars" / "loss.csv").write_text("5,0.1\n9,0.2\n")
    before = snapshot(out / "results")
    refused(capsys, train(data, out, "--steps", "2", "--overwrite"), "results", "did not write")
    assert snapshot(out / "results") == before and (out / "checkpoint.pt").is_file()
    assert cli(train(data, out, "--steps", "3", "--resume")) == 0   # trims cdp's own CSVs back to step 2
    assert snapshot(out / "results") == before
    shutil.rmtree(out / "results")
    assert cli(train(data, out, "--steps", "2", "--overwrite")) == 0


def test_saving_onto_a_dataset_never_deletes_a_users_file(data, tmp_path):
    (data / "notes.txt").write_text("mine")
    before = snapshot(data)
    ds = DemoDataset.load(data)
    with pytest.raises(DatasetError, match="notes.txt"):
        ds.save(data)
    assert snapshot(data) == before


def test_a_killed_save_leaves_nothing_the_next_save_does_not_clean(tmp_path, monkeypatch):
    from cdp.data import storage

    ds = DemoDataset(*_tiny_frames())
    (tmp_path / ".d.user.tmp").mkdir()                 # a user's folder with a name like cdp's temporaries
    (tmp_path / ".d.user.tmp" / "x").write_text("mine")
    before = snapshot(tmp_path / ".d.user.tmp")

    def killed(folder, meta):
        raise KeyboardInterrupt

    monkeypatch.setattr(storage, "_write_meta", killed)
    monkeypatch.setattr(storage.shutil, "rmtree", lambda *a, **k: None)  # as if the process died: no clean-up
    with pytest.raises(KeyboardInterrupt):
        ds.save(tmp_path / "d")
    monkeypatch.undo()
    left = [p.name for p in tmp_path.iterdir() if p.name.startswith(".d.") and p.name != ".d.user.tmp"]
    assert left, "the killed write left its temporary folder"
    ds.save(tmp_path / "d")
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".d.")] == [".d.user.tmp"]
    assert snapshot(tmp_path / ".d.user.tmp") == before


def _tiny_frames(n=(4, 3)):
    from tensordict import TensorDict

    ep = torch.cat([torch.full((k,), i) for i, k in enumerate(n)])
    step = torch.cat([torch.arange(k) for k in n])
    frames = TensorDict(observation=torch.randn(sum(n), 3), action=torch.randn(sum(n), 2), episode=ep, step=step,
                        success=torch.zeros(sum(n), 1, dtype=torch.bool), batch_size=[sum(n)])
    return frames, {"obs_keys": ["observation"], "env": None, "obs": "state"}


# -- a manifest that cannot lie -----------------------------------------------------------------------
@pytest.mark.parametrize("field, edit", [
    ("dtype", lambda m: next(f for f in m["files"] if f["file"] == "action.bin").update(dtype="int32")),
    ("frame_shape", lambda m: next(f for f in m["files"] if f["file"] == "action.bin").update(frame_shape=[2, 2])),
    ("env", lambda m: m.update(env="metaworld/push")),
    ("max_steps", lambda m: m.update(max_steps=7)),
])
def test_an_edited_manifest_field_is_named(data, tmp_path, capsys, field, edit):
    edit_meta(data, edit)
    before = snapshot(data)
    refused(capsys, train(data, tmp_path / "r", "--steps", "2"), "meta.json", f"field {field!r}", "changed")
    assert snapshot(data) == before and not (tmp_path / "r" / "checkpoint.pt").exists()


@pytest.mark.parametrize("edit, needle", [
    (lambda m: m.update(frames=None), "field 'frames'"),
    (lambda m: m.update(obs_keys="observation"), "field 'obs_keys'"),
    (lambda m: m.update(env_kwargs=[1]), "field 'env_kwargs'"),
    (lambda m: m.update(max_steps="long"), "field 'max_steps'"),
    (lambda m: m.update(action_dim=0), "field 'action_dim'"),
    (lambda m: m.update(obs_keys=["observation", "nope"]), "'nope'"),
])
def test_metadata_of_the_wrong_type_is_one_line(data, tmp_path, capsys, edit, needle):
    from cdp.data.storage import _seal

    def resealed(m):  # the user's own edit, resealed, so the type check (not the seal) speaks
        edit(m)
        m["seal"] = _seal(m)

    edit_meta(data, resealed)
    refused(capsys, train(data, tmp_path / "r", "--steps", "2"), needle)


def test_a_dataset_without_frames_is_refused(tmp_path):
    frames, meta = _tiny_frames()
    with pytest.raises(DatasetError, match="at least one frame"):
        DemoDataset(frames[:0], meta).save(tmp_path / "empty")
    assert not (tmp_path / "empty").exists()


# -- a run is what it records -------------------------------------------------------------------------
def test_a_resumed_run_records_only_what_it_used(data, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli(train(data, out, "--steps", "2", "--set", "lr=0.002")) == 0
    ckpt = out / "checkpoint.pt"
    before = snapshot(ckpt)
    # Settings a resume cannot apply are refused, and the checkpoint stays as it was.
    refused(capsys, train(data, out, "--resume", "--set", "batch_size=16"), "batch_size", "8", "16")
    refused(capsys, train(data, out, "--resume", "--set", "seed=3"), "seed")
    assert snapshot(ckpt) == before
    # Without --set the recorded settings carry on (not the defaults); a longer run is applied for real.
    assert cli(train(data, out, "--resume", "--steps", "4")) == 0
    state = torch.load(ckpt, weights_only=True)
    assert state["step"] == 4 and state["train_config"]["steps"] == 4 and state["train_config"]["lr"] == 0.002
    group = state["optimizer"]["param_groups"][0]
    assert group["initial_lr"] == state["train_config"]["lr"]
    assert list(group["betas"]) == state["train_config"]["betas"]
    assert group["weight_decay"] == state["train_config"]["weight_decay"]
    assert state["scheduler"]["last_epoch"] == state["step"]
    assert "steps 2 -> 4" in capsys.readouterr().out


def test_a_resume_on_other_data_is_refused_unless_asked(data, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli(train(data, out, "--steps", "2")) == 0
    other = tmp_path / "other"
    shutil.copytree(data, other)
    ds = DemoDataset.load(other)
    ds.frames = ds.frames[: ds.frames["episode"].eq(0).sum()].clone()   # the first episode only
    shutil.rmtree(other)
    ds.save(other)
    refused(capsys, train(other, out, "--resume", "--steps", "3"), "not the dataset", "--other-data")
    assert cli(train(other, out, "--resume", "--steps", "3", "--other-data")) == 0


def test_set_groups_merge_and_a_key_given_twice_is_an_error(data, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli([*train(data, out, "--steps", "2"), "--set", "n_heads=2", "ema_max=0.99"]) == 0
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    cfg = state["model"]["config"]
    assert cfg["n_heads"] == 2 and cfg["d_model"] == 32 and cfg["n_layers"] == 1      # both groups applied
    assert state["train_config"]["ema_max"] == 0.99
    refused(capsys, [*train(data, tmp_path / "r2", "--steps", "2"), "--set", "n_layers=2"], "n_layers", "twice")
    refused(capsys, train(data, tmp_path / "r3", "--steps", "2", "--set", "compile=perhaps"), "--set compile=perhaps",
            "boolean")
    refused(capsys, train(data, tmp_path / "r4", "--steps", "2", "--set", "device=tpu9"), "--set device tpu9")


# -- locks that mean something ------------------------------------------------------------------------
def test_two_collections_into_one_folder_are_locked_out(tmp_path, capsys):
    from cdp.folders import _start_time

    out = tmp_path / "d"
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock = tmp_path / ".d.cdp-lock"
        lock.write_text(json.dumps({"pid": live.pid, "host": os.uname().nodename, "started": _start_time(live.pid)}))
        refused(capsys, collect(out, 1), "in use by another cdp process", str(live.pid))
        assert not out.exists()
    finally:
        live.kill()
        live.wait()
    assert cli(collect(out, 1)) == 0 and not (tmp_path / ".d.cdp-lock").exists()


# -- bounds before allocation -------------------------------------------------------------------------
def test_sizes_that_cannot_fit_are_refused_before_allocation_and_leave_no_lock(data, tmp_path, capsys):
    out = tmp_path / "run"
    argv = [a if not a.startswith("batch_size=") else "batch_size=100000000" for a in train(data, out, "--steps", "2")]
    line = refused(capsys, argv, "GiB", "batch_size")
    assert "memory" in line and not (out / ".cdp-run.lock").exists()
    refused(capsys, ["collect", "--env", "metaworld/reach", "--obs", "pixels", "--image-size", "60000", "--out",
                     str(tmp_path / "d"), "--quiet"], "GiB")


# -- distinct demonstrations ---------------------------------------------------------------------------
def test_metaworld_demonstrations_have_distinct_layouts():
    from cdp.data import collect_demos

    ds = collect_demos("metaworld/reach", episodes=50, max_steps=2, keep_failures=True, progress=False)
    assert ds.meta["distinct_start_states"] == 50


# -- the rest: one line each, checked before the work ------------------------------------------------------
def test_checkpoint_and_eval_faults_are_named_before_the_work(data, tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    assert cli(train(data, out, "--steps", "2")) == 0
    ckpt = out / "checkpoint.pt"
    # --json into a folder that cannot be written: refused before evaluating.
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if not os.access(ro, os.W_OK):  # root ignores the bits
            refused(capsys, ["eval", "--checkpoint", str(ckpt), "--episodes", "1", "--json", str(ro / "r.json")],
                    "--json", "cannot write")
    finally:
        ro.chmod(0o700)
    refused(capsys, ["eval", "--checkpoint", str(ckpt), "--episodes", "1", "--json", str(tmp_path)], "is a folder")
    # A malformed encoder recipe, and one whose keyword arguments do not build.
    payload = torch.load(ckpt, weights_only=True)["policy"]
    for recipe, needle in (({"class": "os.system", "kwargs": {}}, "encoder recipe is malformed"),
                           ({**payload["encoder"], "kwargs": {**payload["encoder"]["kwargs"], "bogus": 1}},
                            "cannot be built")):
        torch.save({**payload, "encoder": recipe}, tmp_path / "bad.pt")
        refused(capsys, ["eval", "--checkpoint", str(tmp_path / "bad.pt"), "--episodes", "1", "--env",
                         "metaworld/reach"], needle)
    # A full disk while writing a checkpoint: the last one is kept, one line names the file.
    before = snapshot(ckpt)
    import cdp.policy

    def full(obj, f):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(cdp.policy.torch, "save", full)
    refused(capsys, train(data, out, "--resume", "--steps", "4"), str(ckpt), "No space left on device", "kept")
    monkeypatch.undo()
    assert snapshot(ckpt) == before and not any(p.name.endswith("cdp-tmp") for p in out.iterdir())


def test_bad_env_kwargs_in_a_dataset_fail_before_training(data, tmp_path, capsys):
    from cdp.data.storage import _seal

    def bad(m):
        m["env_kwargs"] = {"no_such_option": 3}
        m["seal"] = _seal(m)

    edit_meta(data, bad)
    refused(capsys, train(data, tmp_path / "r", "--steps", "2"), "env_kwargs", "no_such_option")
    assert not (tmp_path / "r" / "checkpoint.pt").exists()


def test_a_retry_after_a_run_that_died_before_its_checkpoint_goes_through(data, tmp_path, capsys):
    out = tmp_path / "run"
    refused(capsys, train(data, out, "--steps", "2", "--set", "lr=1e30"), "loss is")   # dies at step 1
    assert not (out / "checkpoint.pt").exists() and any(out.iterdir())               # its logs are left
    assert cli(train(data, out, "--steps", "2")) == 0


@pytest.mark.parametrize("plugin, needle", [("no_such_plugin_mod", "ModuleNotFoundError"),
                                            ("cdp_bad_syntax", "SyntaxError"), ("cdp_raises", "RuntimeError: boom")])
def test_a_broken_plugin_is_named(tmp_path, plugin, needle):
    (tmp_path / "cdp_bad_syntax.py").write_text("def register(:\n")
    (tmp_path / "cdp_raises.py").write_text("raise RuntimeError('boom')\n")
    env = {**os.environ, "CDP_ENV_PLUGINS": plugin, "PYTHONPATH": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "cdp", "collect", "--env", "x/y", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, env=env, timeout=300)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr[-2000:]
    assert lines[0].startswith("cdp: error: CDP_ENV_PLUGINS") and plugin in lines[0] and needle in lines[0], lines


def test_a_vulkan_dir_that_is_not_a_folder_is_named(tmp_path, monkeypatch):
    from cdp.envs.vulkan import VulkanUnavailable, find_icd

    monkeypatch.setenv("CDP_VULKAN_DIR", str(tmp_path / "nope"))
    with pytest.raises(VulkanUnavailable, match="CDP_VULKAN_DIR=.*nope is not a folder"):
        find_icd()


def test_loss_on_a_batch_missing_keys_and_train_mode_under_deterministic(small_config):
    from tensordict import TensorDict
    from torchrl.data import Composite, Unbounded
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from cdp import CausalDiffusionPolicy

    cfg = small_config.replace(dropout=0.1)
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, 3))), Unbounded(shape=(2,)), cfg)
    with pytest.raises(KeyError, match="no 'step'"):
        policy.loss(TensorDict(observation=torch.zeros(2, 2, 3), action=torch.zeros(2, cfg.horizon, 2), batch_size=[2]))
    obs = TensorDict(observation=torch.zeros(1, 2, 3), batch_size=[1])
    with set_exploration_type(ExplorationType.DETERMINISTIC), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        policy.train()(obs.clone())
        policy.eval()(obs.clone())
    assert [str(w.message) for w in caught if "train mode" in str(w.message)] and len(
        [w for w in caught if "train mode" in str(w.message)]) == 1
