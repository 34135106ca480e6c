"""What a hostile or careless user gives the newer surfaces (exports and their runtime, importers, the
history diagnostic, evaluation records): every case refused with one line, or handled, never data lost,
mixed or silently wrong. Inputs are built here by small builders, never committed binaries."""
import json
import shutil

import numpy as np
import pytest
import torch

from cdp import export_policy
from cdp.cli import main as cli
from cdp.folders import FolderError
from test_export import OBS, actor_actions, make_policy


# -- exports: a manifest of their own files, sealed -------------------------------------------------------
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return export_policy(make_policy(), tmp_path_factory.mktemp("export") / "exported")


def copy_of(exported, tmp_path, name="copy"):
    return Path(shutil.copytree(exported, tmp_path / name))


from pathlib import Path  # noqa: E402


def test_export_never_deletes_files_it_did_not_write(exported, tmp_path):
    policy = make_policy()
    folder = copy_of(exported, tmp_path)
    (folder / "notes.txt").write_text("mine")
    (folder / "calib").mkdir()
    with pytest.raises(FolderError, match="calib is not a file cdp.s export wrote"):
        export_policy(policy, folder)
    assert (folder / "notes.txt").read_text() == "mine" and (folder / "calib").is_dir()
    other = tmp_path / "other-tool"
    other.mkdir()
    (other / "export.json").write_text(json.dumps({"format": "someone.else", "weights": "w.bin"}))
    (other / "w.bin").write_bytes(b"\0" * 8)
    with pytest.raises(FolderError, match="is not a cdp export's"):
        export_policy(policy, other)
    assert sorted(p.name for p in other.iterdir()) == ["export.json", "w.bin"]
    export_policy(policy, copy_of(exported, tmp_path, "again"))  # an export of its own files alone is replaced


@pytest.mark.parametrize("tamper, says", [
    (lambda f: _edit_meta(f, n_valid=2), "export.json was edited or is damaged"),
    (lambda f: _edit_meta(f, history=4), "export.json was edited or is damaged"),
    (lambda f: _flip_byte(f / "ar_step.pt2"), "ar_step.pt2 does not match the checksum"),
    (lambda f: (f / "encode.pt2").unlink(), "encode.pt2 is missing"),
    (lambda f: (f / "export.json").write_text("{not json"), "export.json is not valid JSON"),
])
def test_an_edited_or_damaged_export_is_refused_with_one_line(exported, tmp_path, tamper, says):
    from cdp.runtime import ExportedPolicy

    folder = copy_of(exported, tmp_path)
    tamper(folder)
    with pytest.raises(ValueError, match=says) as err:
        ExportedPolicy(folder)
    assert len(str(err.value).splitlines()) == 1


def test_a_program_from_another_export_is_refused(exported, tmp_path):
    from cdp.runtime import ExportedPolicy

    other = export_policy(make_policy(d_model=64), tmp_path / "other")
    folder = copy_of(exported, tmp_path)
    shutil.copyfile(other / "ar_step.pt2", folder / "ar_step.pt2")
    with pytest.raises(ValueError, match="ar_step.pt2 does not match the checksum"):
        ExportedPolicy(folder)
    # A package dropped in beside an export that had none is never loaded: the manifest does not list it.
    folder = copy_of(exported, tmp_path, "plus")
    (folder / "ar_step.aoti.pt2").write_bytes(b"not a package")
    assert ExportedPolicy(folder).act({"observation": torch.zeros(1, 2, OBS)}).shape == (1, 3)


def _edit_meta(folder, **changes):
    meta = json.loads((folder / "export.json").read_text())
    (folder / "export.json").write_text(json.dumps({**meta, **changes}))


def _flip_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_the_runtime_and_the_actor_agree_on_a_non_finite_frame(exported):
    """Both refuse the frame with an error naming the key and env; the state stays as before, so the
    next finite frames give the actions a run without the bad frame gives."""
    from cdp import CDPActor
    from cdp.runtime import ExportedPolicy

    policy = make_policy()
    obs = torch.randn(10, 1, 2, OBS, generator=torch.Generator().manual_seed(3))
    bad = obs[4].clone()
    bad[0, -1, 2] = float("nan")
    runtime = ExportedPolicy(exported)
    got = []
    for t in range(10):
        if t == 4:
            with pytest.raises(FloatingPointError, match="observation 'observation' of env 0 is not finite"):
                runtime.act({"observation": bad})
        got.append(runtime.act({"observation": obs[t]}))
    clean = ExportedPolicy(exported)  # the same frames without the bad one: the same actions, bit for bit
    assert torch.equal(torch.stack(got), torch.stack([clean.act({"observation": obs[t]}) for t in range(10)]))
    actor = CDPActor(policy)
    td = actor.make_tensordict_primer().primers.zero().expand(1).clone()
    td.update({"observation": bad, "is_init": torch.ones(1, 1, dtype=torch.bool)})
    with pytest.raises(FloatingPointError, match="observation 'observation' of env 0 is not finite"):
        actor(td)


@pytest.mark.parametrize("observation, says", [("abc", "must be a dict"), (None, "must be a dict"),
                                               ({"observation": "abc"}, "is a str, not an array"),
                                               ({"observation": None}, "is a NoneType, not an array")])
def test_the_runtime_names_an_observation_of_the_wrong_kind(exported, observation, says):
    from cdp.runtime import ExportedPolicy

    with pytest.raises(TypeError, match=says):
        ExportedPolicy(exported).act(observation)


# -- importers: episodes by identity, per-episode lengths --------------------------------------------------
def _lerobot_state_folder(root, episode_index, frame_index):
    """A state-only LeRobot v3 folder with the given per-row episode and frame indices."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = len(episode_index)
    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0", "fps": 10, "features": {
        "observation.state": {"dtype": "float32", "shape": [2]}, "action": {"dtype": "float32", "shape": [2]}}}))
    values = np.arange(2 * n, dtype=np.float32).reshape(n, 2)
    pq.write_table(pa.table({"observation.state": pa.array(list(values), type=pa.list_(pa.float32(), 2)),
                             "action": pa.array(list(values), type=pa.list_(pa.float32(), 2)),
                             "episode_index": np.asarray(episode_index), "frame_index": np.asarray(frame_index)}),
                   root / "data" / "chunk-000" / "file-000.parquet")
    return root


@pytest.mark.parametrize("episode_index, frame_index, says", [
    ([0, 0, 0, 1, 1, 1], [0, 1, 2, 0, 1, 2], None),                      # two episodes: fine
    ([0, 0, 0, 0, 0, 0], [0, 1, 2, 0, 1, 2], "frame_index 0 more than once: two episodes share episode_index 0"),
    ([0, 0, 0, 1, 1, 1], [0, 1, 3, 0, 1, 2], "a frame is missing"),
])
def test_lerobot_episodes_that_share_an_index_or_lack_a_frame_are_refused(tmp_path, capsys, episode_index,
                                                                          frame_index, says):
    src = _lerobot_state_folder(tmp_path / "src", episode_index, frame_index)
    code = cli(["import", "--lerobot", str(src), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    if says is None:
        assert code == 0, err
        return
    assert code == 2 and says in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()


def test_hdf5_demos_whose_lengths_balance_out_are_refused_not_shifted(tmp_path, capsys):
    import h5py

    path = tmp_path / "low_dim.hdf5"
    with h5py.File(path, "w") as f:
        f["data/demo_0/actions"] = np.zeros((4, 2), np.float32)
        f["data/demo_0/obs/state"] = np.zeros((5, 3), np.float32)      # a frame too many ...
        f["data/demo_1/actions"] = np.zeros((4, 2), np.float32)
        f["data/demo_1/obs/state"] = np.zeros((3, 3), np.float32)      # ... and one too few: 8 = 8 in total
    assert cli(["import", "--hdf5", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "data/demo_0/obs/state has 5 frames, data/demo_0/actions 4" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("frames, says", [(10, "frames that lie in no episode"), (6, "episodes past the data")])
def test_zarr_frames_outside_the_episodes_are_named(tmp_path, capsys, frames, says):
    import zarr

    path = tmp_path / "replay.zarr"
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    root.create_group("data").create_array("state", data=np.zeros((frames, 3), np.float32))
    root["data"].create_array("action", data=np.zeros((frames, 2), np.float32))
    root.create_group("meta").create_array("episode_ends", data=np.array([4, 8], np.int64))
    assert cli(["import", "--zarr", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert says in err and "ends at 8" in err and len(err.strip().splitlines()) == 1, err


# -- the history diagnostic on the dataset its checkpoint trained on ------------------------------------------
def test_history_use_refuses_another_dataset_at_the_recorded_path(reach_data, tmp_path, capsys, monkeypatch):
    from helpers import TINY

    data = tmp_path / "data"
    shutil.copytree(reach_data, data)
    run = tmp_path / "run"
    monkeypatch.chdir(tmp_path)
    assert cli(["train", "--data", "data", "--out", str(run), "--steps", "2", "--eval-episodes", "0", "--quiet",
                "--set", *TINY]) == 0
    # Another dataset now lies where the run's was (or, run from another folder, where its relative path points).
    shutil.rmtree(data)
    _other_dataset(reach_data, data)
    capsys.readouterr()
    assert cli(["history-use", "--checkpoint", str(run / "checkpoint.pt"), "--windows", "4"]) == 2
    err = capsys.readouterr().err
    assert "is not the dataset" in err and "by its manifest's checksum" in err and len(err.strip().splitlines()) == 1
    # Given explicitly, another dataset is used, with a note.
    assert cli(["history-use", "--checkpoint", str(run / "checkpoint.pt"), "--windows", "4", "--data",
                str(data)]) == 0
    assert "note:" in capsys.readouterr().out


def _other_dataset(reach_data, out):
    """The reach dataset with other actions: the same format and shapes, another checksum."""
    from cdp.data import DemoDataset

    ds = DemoDataset.load(reach_data)
    frames = ds.frames.clone()
    frames["action"] = frames["action"] * 0.5
    DemoDataset(frames, dict(ds.meta)).save(out)


# -- evaluation records ---------------------------------------------------------------------------------
@pytest.fixture
def checkpoint(reach_data, tmp_path):
    from helpers import TINY

    run = tmp_path / "run"
    assert cli(["train", "--data", str(reach_data), "--out", str(run), "--steps", "2", "--eval-episodes", "0",
                "--quiet", "--set", *TINY]) == 0
    return run / "checkpoint.pt"


def test_eval_never_writes_over_a_users_file_and_refuses_a_second_evaluation_at_once(checkpoint, tmp_path, capsys):
    from cdp.folders import run_lock

    mine = tmp_path / "mine"
    mine.mkdir()
    shutil.copyfile(checkpoint, mine / "best.pt")
    (mine / "best.eval.json").write_text("my notes\n")
    capsys.readouterr()
    args = ["eval", "--checkpoint", str(mine / "best.pt"), "--episodes", "1", "--max-steps", "3", "--quiet"]
    assert cli(args) == 2
    err = capsys.readouterr().err
    assert "best.eval.json exists and is not an evaluation cdp wrote" in err and len(err.strip().splitlines()) == 1
    assert (mine / "best.eval.json").read_text() == "my notes\n"
    (mine / "best.eval.json").unlink()
    assert cli(args) == 0
    record = json.loads((mine / "best.eval.json").read_text())
    assert record["format"] == "cdp.EvalResults" and record["results"][0]["episodes"] == 1
    assert cli(args) == 0  # its own earlier results are replaced
    # An evaluation of the same checkpoint already running: the second is refused before its episodes.
    with run_lock(mine / "best.eval.json", path=mine / ".best.eval.json.cdp-lock"):
        import subprocess
        import sys

        done = subprocess.run([sys.executable, "-m", "cdp", *args], capture_output=True, text=True)
    assert done.returncode == 2 and "is in use by another cdp process" in done.stderr, done.stderr[-800:]


def test_a_lock_naming_an_impossible_process_is_one_line(tmp_path):
    from cdp.folders import FolderError, run_lock

    (tmp_path / ".cdp-run.lock").write_text(json.dumps({"pid": 2 ** 70, "host": "h"}))
    with pytest.raises(FolderError, match="not a cdp lock that can be read"):
        with run_lock(tmp_path):
            pass


# -- the importer suite: every damaged or odd file is exit 2, one line, no traceback ------------------------
def _lerobot(root, info=None, columns=None, extra_file=None):
    """A LeRobot v3 folder of 2 episodes x 3 frames; ``columns`` replaces or adds parquet columns."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    text = info if isinstance(info, str) else json.dumps(info if info is not None else {
        "codebase_version": "v3.0", "fps": 10, "features": {"observation.state": {"dtype": "float32", "shape": [2]},
                                                           "action": {"dtype": "float32", "shape": [2]}}})
    (root / "meta" / "info.json").write_text(text)
    vec = pa.list_(pa.float32(), 2)
    table = {"observation.state": pa.array([[float(i), 0.0] for i in range(6)], type=vec),
             "action": pa.array([[0.0, float(i)] for i in range(6)], type=vec),
             "episode_index": np.repeat([0, 1], 3), "frame_index": np.tile([0, 1, 2], 2)}
    table.update(columns or {})
    pq.write_table(pa.table(table), root / "data" / "chunk-000" / "file-000.parquet")
    if extra_file is not None:
        pq.write_table(pa.table(extra_file), root / "data" / "chunk-000" / "file-001.parquet")
    return root


def _png_column(blobs):
    import pyarrow as pa

    return pa.array([{"bytes": b, "path": None} for b in blobs],
                    type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))


def _zarr(root, ends=None, arrays=None, ends_group=False):
    import zarr

    store = zarr.open_group(str(root), mode="w", zarr_format=2)
    data = store.create_group("data")
    for name, value in (arrays or {"state": np.zeros((6, 3), np.float32),
                                   "action": np.zeros((6, 2), np.float32)}).items():
        data.create_array(name, data=value)
    meta = store.create_group("meta")
    if ends_group:
        meta.create_group("episode_ends")
    else:
        meta.create_array("episode_ends", data=np.asarray([3, 6] if ends is None else ends))
    return root


def _hdf5(path, demos):
    import h5py

    with h5py.File(path, "w") as f:
        for name, (actions, obs) in demos.items():
            f[f"data/{name}/actions"] = actions
            for k, v in obs.items():
                f[f"data/{name}/obs/{k}"] = v
    return path


def _ragged():
    import pyarrow as pa

    return {"observation.state": pa.array([[0.0, 1.0]] * 5 + [[0.0]], type=pa.list_(pa.float32()))}


def _nulls():
    import pyarrow as pa

    return {"observation.state": pa.array([[0.0, 1.0]] * 5 + [None], type=pa.list_(pa.float32()))}


def _strings():
    import pyarrow as pa

    return {"action": pa.array([["a", "b"]] * 6, type=pa.list_(pa.string(), 2))}


def _width0():
    import pyarrow as pa

    return {"action": pa.array([[]] * 6, type=pa.list_(pa.float32()))}


def _huge():
    import pyarrow as pa

    return {"action": pa.array([[1e300, 0.0]] * 6, type=pa.list_(pa.float64(), 2))}


def _schema_other():
    import pyarrow as pa

    return {"observation.state": pa.array([[0.0, 1.0]], type=pa.list_(pa.float64(), 2)),
            "action": pa.array([[0.0, 1.0]], type=pa.list_(pa.float32(), 2)),
            "episode_index": np.array([2]), "frame_index": np.array([0])}


def _no_rows():
    import pyarrow as pa

    vec = pa.list_(pa.float32(), 2)
    return {"observation.state": pa.array([], type=vec), "action": pa.array([], type=vec),
            "episode_index": np.array([], np.int64), "frame_index": np.array([], np.int64)}


LEROBOT_CASES = {
    "json syntax": (dict(info="{nope"), "not valid JSON"),
    "info a list": (dict(info="[1, 2]"), "must be a JSON object"),
    "version string": (dict(info=json.dumps({"codebase_version": "vX", "features": {}})), "LeRobot format 'vX'"),
    "ragged column": (dict(columns=None), None),  # filled below
    "null values": (dict(), "is empty (null) in row 5"),
    "string actions": (dict(), "holds"),
    "zero-wide action": (dict(), "at least one number"),
    "1e300 actions": (dict(), "beyond float32's range"),
    "schema mismatch": (dict(), "its columns differ"),
    "0 rows": (dict(), "hold no rows"),
    "undecodable image": (dict(), "row 0 is not a decodable image"),
}


@pytest.mark.parametrize("case", sorted(LEROBOT_CASES))
def test_a_damaged_lerobot_folder_is_one_line(tmp_path, capsys, case):
    build = {"ragged column": dict(columns=_ragged()), "null values": dict(columns=_nulls()),
             "string actions": dict(columns=_strings()), "zero-wide action": dict(columns=_width0()),
             "1e300 actions": dict(columns=_huge()), "schema mismatch": dict(extra_file=_schema_other()),
             "0 rows": dict(columns=_no_rows()),
             "undecodable image": dict(columns={"observation.image": _png_column([b"not a png"] * 6)})}
    kwargs = build.get(case, LEROBOT_CASES[case][0])
    says = LEROBOT_CASES[case][1] or "frames of different shapes"
    src = _lerobot(tmp_path / "src", **kwargs)
    _expect_refused(capsys, ["import", "--lerobot", str(src), "--out", str(tmp_path / "out")], says, tmp_path / "out")


ZARR_CASES = {
    "episode_ends 2-d": (dict(ends=[[3, 6]]), "must be 1-d"),
    "episode_ends float": (dict(ends=[2.5, 6.0]), "whole numbers"),
    "episode_ends a group": (dict(ends_group=True), "is a group"),
    "string array": (dict(arrays={"state": np.array([["a"]] * 6), "action": np.zeros((6, 2), np.float32)}),
                     "not numbers"),
    "past the data": (dict(ends=[3, 9]), "episodes past the data"),
    "trailing frames": (dict(ends=[3, 5]), "lie in no episode"),
}


@pytest.mark.parametrize("case", sorted(ZARR_CASES))
def test_a_damaged_zarr_store_is_one_line(tmp_path, capsys, case):
    kwargs, says = ZARR_CASES[case]
    src = _zarr(tmp_path / "replay.zarr", **kwargs)
    _expect_refused(capsys, ["import", "--zarr", str(src), "--out", str(tmp_path / "out")], says, tmp_path / "out")


HDF5_CASES = {
    "a demo of 0 frames": ({"demo_0": (np.zeros((3, 2)), {"s": np.zeros((3, 4))}),
                            "demo_1": (np.zeros((0, 2)), {"s": np.zeros((0, 4))})}, "data/demo_1 has 0 frames"),
    "action widths differ": ({"demo_0": (np.zeros((3, 2)), {"s": np.zeros((3, 4))}),
                              "demo_1": (np.zeros((3, 5)), {"s": np.zeros((3, 4))})}, "are 5 wide"),
    "observation shapes differ": ({"demo_0": (np.zeros((3, 2)), {"s": np.zeros((3, 4))}),
                                   "demo_1": (np.zeros((3, 2)), {"s": np.zeros((3, 6))})}, "frames are [6]"),
    "string observations": ({"demo_0": (np.zeros((3, 2)), {"s": np.array([b"x"] * 3)})}, "not numbers"),
}


@pytest.mark.parametrize("case", sorted(HDF5_CASES))
def test_a_damaged_hdf5_file_is_one_line(tmp_path, capsys, case):
    demos, says = HDF5_CASES[case]
    src = _hdf5(tmp_path / "low_dim.hdf5", demos)
    _expect_refused(capsys, ["import", "--hdf5", str(src), "--out", str(tmp_path / "out")], says, tmp_path / "out")


def test_an_empty_mapped_key_and_a_boolean_state(tmp_path, capsys):
    import pyarrow as pa

    src = _lerobot(tmp_path / "src")
    _expect_refused(capsys, ["import", "--lerobot", str(src), "--out", str(tmp_path / "out"), "--map",
                             "observation.state="], "an empty name", tmp_path / "out")
    # A boolean state (a contact switch) is imported as 0.0 / 1.0, so it trains.
    flags = _lerobot(tmp_path / "flags", columns={"observation.state": pa.array([[True, False]] * 6,
                                                                               type=pa.list_(pa.bool_(), 2))})
    assert cli(["import", "--lerobot", str(flags), "--out", str(tmp_path / "ok")]) == 0, capsys.readouterr().err
    from cdp.data import DemoDataset

    state = DemoDataset.load(tmp_path / "ok").frames["observation", "state"]
    assert state.dtype == torch.float32 and state[0].tolist() == [1.0, 0.0]


def _expect_refused(capsys, argv, says, out):
    capsys.readouterr()
    assert cli(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cdp: error: ") and says in lines[0], err
    assert "Traceback" not in err and not out.exists()


# -- runs, API --------------------------------------------------------------------------------------------
def test_api_misuse_is_one_line(monkeypatch, tmp_path):
    from collections import namedtuple

    from cdp import CDPActor
    from cdp.envs.transforms import temporal_degradation
    from cdp.evaluate import evaluate

    with pytest.warns(UserWarning, match="use_cache=True on temporal_mask='causal': this cache is not exact"):
        CDPActor(make_policy(temporal_mask="causal"), use_cache=True)
    assert CDPActor(make_policy(temporal_mask="causal")).use_cache is False
    with pytest.raises(ValueError, match=r"n_envs \(3\) is more than episodes \(1\)"):
        evaluate(make_policy(), "metaworld/reach", episodes=1, n_envs=3)
    for value in ("frozen=0.1,5,9", "latency=3,zeros"):
        name, v = value.split("=")
        with pytest.raises(ValueError, match="parts"):
            temporal_degradation(name, v)
    Usage = namedtuple("Usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: Usage(10 ** 9, 10 ** 9, 1000))
    with pytest.raises(FolderError, match="MB free; the export needs about"):
        export_policy(make_policy(), tmp_path / "exported")
    assert not (tmp_path / "exported").exists()


def test_an_encoder_of_the_wrong_width_is_refused_at_construction():
    from torchrl.data import Bounded, Composite, Unbounded

    from cdp import CDPConfig, CausalDiffusionPolicy
    from cdp.modules import StateEncoder

    cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=1)
    with pytest.raises(ValueError, match=r"the encoder StateEncoder .* tokens 48 wide, but the sampler's d_model "
                                         r"is 32; build the encoder with width 32"):
        CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, OBS))), Bounded(-1, 1, shape=(3,)),
                                         cfg, encoder=StateEncoder({"observation": (OBS,)}, d_model=48))


def test_a_second_optimize_call_keeps_the_first_ones_graphs_and_the_actor_reuses_them(caplog, monkeypatch):
    """``optimize_for_inference((1,))`` then ``((2,))`` keeps batch 1's graphs (it used to compile anew and drop
    them), and the actor's first steps at either batch compile nothing: called outside ``no_grad`` (its
    encoder's tokens then require grad) it used to stall at its first step, unlogged, on guards the warm-up
    did not match. New weights since the first call compile every earlier batch size again."""
    import logging

    from torch._dynamo.utils import counters

    from cdp.inference import compile as compile_

    policy = make_policy(d_model=16, n_layers=1, n_heads=2, num_inference_steps=2)
    obs = torch.randn(3, 2, 2, OBS)
    eager = {B: actor_actions(policy, obs[:, :B], resets={0}, batch=B) for B in (1, 2)}
    with caplog.at_level(logging.INFO, logger="cdp"):
        policy.optimize_for_inference(batch_sizes=(1,), threads=1)
        policy.optimize_for_inference(batch_sizes=(2,), threads=1)
    assert "batch size(s) [1] kept, [2] compiled now" in caplog.text
    graphs = counters["stats"]["unique_graphs"]
    for B in (2, 1):
        got = actor_actions(policy, obs[:, :B], resets={0}, batch=B)  # not under no_grad, as a user may call it
        assert counters["stats"]["unique_graphs"] == graphs, f"batch {B}: the actor's first steps compiled again"
        torch.testing.assert_close(got, eager[B], atol=1e-5, rtol=0)

    warmed = []
    monkeypatch.setattr(compile_.harness, "steady_ar_step", lambda s, batch, **kw: lambda: warmed.append(batch))
    with torch.no_grad():
        next(policy.sampler.parameters()).mul_(1.01)  # in place, as load_state_dict writes
    policy.optimize_for_inference(batch_sizes=(4,), threads=1)
    assert sorted(warmed) == [1, 2, 4], "new weights: frozen graphs of the old ones must not be kept"


@pytest.mark.parametrize("n_valid", [4, 8])  # 8 = the history: the cache the next AR step reads is empty
def test_envs_out_of_phase_reuse_the_full_batch_graphs_compiled_at_the_call(n_valid):
    """Two envs whose episodes end at different steps need AR steps for one row at a time. With the step
    compiled for batch 2 only (what `cdp eval --num-envs 2 --optimize` compiles), such a step ran at batch 1
    and compiled anew inside the episode (tens of seconds, unlogged: the quickstart's 2-env evaluation took
    96 s for its first episode, 2 s now). It now runs at the full batch (the row repeated) and keeps its row,
    with the eager actor's actions; the actor's cache, a view of the last step's, is packed first (Dynamo
    guards strides, of an empty cache's too)."""
    from tensordict import TensorDict
    from torch._dynamo.utils import counters
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from cdp import CDPActor

    policy = make_policy(d_model=16, n_layers=1, n_heads=2, num_inference_steps=2, n_valid=n_valid)
    obs = torch.randn(14, 2, 2, OBS, generator=torch.Generator().manual_seed(6))
    init = torch.zeros(14, 2, 1, dtype=torch.bool)
    init[0] = True
    init[5, 0] = True  # env 0's episode ends at step 5: from then on the envs' AR steps fall on other steps

    def run():
        actor = CDPActor(policy)
        td = actor.make_tensordict_primer().primers.zero().expand(2).clone()
        out = []
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            for t in range(obs.shape[0]):
                td.update(TensorDict({"observation": obs[t], "is_init": init[t]}, batch_size=[2]))
                td = actor(td)
                out.append(td["action"].clone())
        return torch.stack(out)

    eager = run()
    policy.optimize_for_inference(batch_sizes=(2,), threads=1)
    graphs = counters["stats"]["unique_graphs"]
    got = run()
    assert counters["stats"]["unique_graphs"] == graphs, "an AR step for one env compiled a batch-1 graph"
    torch.testing.assert_close(got, eager, atol=1e-5, rtol=0)
