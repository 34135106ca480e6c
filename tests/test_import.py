"""Demonstrations users already have: LeRobot folders (v3.0 and v2.1, parquet and video columns),
Diffusion Policy's zarr replay buffers (format 2 and 3) and robomimic HDF5 files, each written here
with that format's own library, imported value for value and trained with no env."""
import json

import numpy as np
import pytest
import torch

from cdp.cli import main as cli
from cdp.data import DemoDataset

LENGTHS = (6, 9, 5)
RNG = np.random.default_rng(0)
N = sum(LENGTHS)
STATE = RNG.normal(size=(N, 2)).astype(np.float32)
ENV_STATE = RNG.normal(size=(N, 16)).astype(np.float32)
ACTION = RNG.normal(size=(N, 2)).astype(np.float32)
IMAGE = RNG.integers(0, 255, (N, 8, 8, 3), dtype=np.uint8)   # [H, W, C] as LeRobot / robomimic store them
EPISODE = np.repeat(np.arange(len(LENGTHS)), LENGTHS)
FRAME = np.concatenate([np.arange(n) for n in LENGTHS])
TINY = ["--set", "d_model=32", "n_layers=1", "history=4", "n_valid=2", "n_redundant=0", "chunk=2", "cyclic_period=8",
        "batch_size=4", "warmup_steps=1", "log_every=1", "checkpoint_every=2"]
FPS = 10


def write_video(path, frames):
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264rgb", rate=FPS)   # lossless, so the test can ask for equal values
        s.width, s.height, s.pix_fmt, s.options = frames.shape[2], frames.shape[1], "rgb24", {"crf": "0"}
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def frame_table(rows):
    import pyarrow as pa

    return pa.table({
        "observation.state": pa.array(list(STATE[rows]), type=pa.list_(pa.float32(), 2)),
        "observation.environment_state": pa.array(list(ENV_STATE[rows]), type=pa.list_(pa.float32(), 16)),
        "action": pa.array(list(ACTION[rows]), type=pa.list_(pa.float32(), 2)),
        "episode_index": pa.array(EPISODE[rows], type=pa.int64()),
        "frame_index": pa.array(FRAME[rows], type=pa.int64()),
        "timestamp": pa.array(FRAME[rows] / FPS, type=pa.float32()),
        "index": pa.array(rows, type=pa.int64()),
        "task_index": pa.array(np.zeros(len(rows), np.int64)),
        "next.success": pa.array(FRAME[rows] == np.array(LENGTHS)[EPISODE[rows]] - 1),
    })


def features():
    return {"observation.state": {"dtype": "float32", "shape": [2]},
            "observation.environment_state": {"dtype": "float32", "shape": [16]},
            "observation.image": {"dtype": "video", "shape": [8, 8, 3], "names": ["height", "width", "channel"]},
            "action": {"dtype": "float32", "shape": [2]}}


def lerobot_v3(root):
    """LeRobot v3.0: two data files, episodes back to back in one video file per chunk."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    info = {"codebase_version": "v3.0", "fps": FPS, "features": features(), "total_episodes": len(LENGTHS),
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    # Rows written out of order across files: the reader orders them by episode and frame.
    rows = np.arange(N)
    pq.write_table(frame_table(rows[N // 2:]), root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(frame_table(rows[:N // 2]), root / "data" / "chunk-000" / "file-001.parquet")
    write_video(root / "videos" / "observation.image" / "chunk-000" / "file-000.mp4", IMAGE)
    starts = np.concatenate([[0], np.cumsum(LENGTHS)[:-1]])
    pq.write_table(pa.table({"episode_index": np.arange(len(LENGTHS)), "length": np.array(LENGTHS),
                             "videos/observation.image/chunk_index": np.zeros(len(LENGTHS), np.int64),
                             "videos/observation.image/file_index": np.zeros(len(LENGTHS), np.int64),
                             "videos/observation.image/from_timestamp": starts / FPS}),
                   root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "task": ["push the T"]}), root / "meta" / "tasks.parquet")
    return root


def lerobot_v21(root):
    """LeRobot v2.1: one parquet and one video file per episode, meta/episodes.jsonl."""
    import pyarrow.parquet as pq

    (root / "meta").mkdir(parents=True)
    info = {"codebase_version": "v2.1", "fps": FPS, "features": features(), "chunks_size": 1000,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    lines = []
    for e, n in enumerate(LENGTHS):
        rows = np.nonzero(EPISODE == e)[0]
        (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(frame_table(rows), root / "data" / "chunk-000" / f"episode_{e:06d}.parquet")
        write_video(root / "videos" / "chunk-000" / "observation.image" / f"episode_{e:06d}.mp4", IMAGE[rows])
        lines.append(json.dumps({"episode_index": e, "tasks": ["push the T"], "length": n}))
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "push the T"}) + "\n")
    return root


def assert_imported(out, keys):
    ds = DemoDataset.load(out)
    assert ds.n_episodes == len(LENGTHS) and len(ds) == N
    assert np.array_equal(ds.frames["action"].numpy(), ACTION)
    assert np.array_equal(ds.frames["episode"].numpy(), EPISODE)
    assert np.array_equal(ds.frames["step"].numpy(), FRAME)
    for key, source in keys.items():
        value = ds.frames[key].numpy()
        if source.ndim == 4:   # images come in as [C, H, W] uint8
            assert ds.frames[key].dtype == torch.uint8
            value = value.transpose(0, 2, 3, 1)
        assert value.dtype == source.dtype or source.dtype == np.float32, key
        assert np.array_equal(value, source), key
    return ds


def train_without_env(data, tmp_path, capsys):
    run = tmp_path / "run"
    assert cli(["train", "--data", str(data), "--out", str(run), "--steps", "2", "--quiet", *TINY]) == 0, \
        capsys.readouterr().err
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 2 and ckpt["run"]["env"] is None
    assert "needs --env" in capsys.readouterr().out   # says how to evaluate


@pytest.mark.parametrize("layout", ["v3.0", "v2.1"])
def test_a_lerobot_folder_imports_every_value_and_trains_without_an_env(layout, tmp_path, capsys):
    src = (lerobot_v3 if layout == "v3.0" else lerobot_v21)(tmp_path / "lerobot")
    out = tmp_path / "data"
    assert cli(["import", "--lerobot", str(src), "--out", str(out)]) == 0, capsys.readouterr().err
    ds = assert_imported(out, {("observation", "state"): STATE, ("observation", "environment_state"): ENV_STATE,
                               ("observation", "image"): IMAGE})
    assert ds.meta["source"]["format"] == layout and ds.meta["obs"] == "pixels"
    assert [ds.meta["tasks"][str(int(i))] for i in ds.frames["task_index"]] == ["push the T"] * N
    ends = np.cumsum(LENGTHS) - 1
    assert ds.frames["success"].reshape(-1).nonzero().reshape(-1).tolist() == ends.tolist()
    train_without_env(out, tmp_path, capsys)


def test_lerobot_keys_can_be_renamed_and_chosen(tmp_path, capsys):
    src = lerobot_v3(tmp_path / "lerobot")
    out = tmp_path / "data"
    assert cli(["import", "--lerobot", str(src), "--out", str(out), "--map", "observation.environment_state=keypoints",
                "--obs-keys", "observation.state", "keypoints"]) == 0, capsys.readouterr().err
    ds = assert_imported(out, {("observation", "state"): STATE, "keypoints": ENV_STATE})
    assert ds.obs_keys == [("observation", "state"), "keypoints"]


def test_a_lerobot_folder_gives_the_same_keys_by_import_and_by_torchrls_buffer(tmp_path, capsys):
    """One key convention: `cdp import --lerobot` and TorchRL's LeRobotExperienceReplay (its columns route,
    which its hub route calls) name the same LeRobot columns with the same nested keys and the same values."""
    import pyarrow.parquet as pq
    from torchrl.data.datasets import LeRobotExperienceReplay

    src = lerobot_v21(tmp_path / "lerobot")
    out = tmp_path / "data"
    assert cli(["import", "--lerobot", str(src), "--out", str(out)]) == 0, capsys.readouterr().err
    ds = DemoDataset.load(out)
    table = pq.read_table(sorted((src / "data").rglob("*.parquet"))).to_pydict()
    columns = {k: torch.tensor(np.asarray(v)) for k, v in table.items() if k.startswith("observation.") or k == "action"}
    columns["observation.images.front"] = torch.zeros(N, 3, 8, 8, dtype=torch.uint8)
    rb = LeRobotExperienceReplay.from_columns(columns, batch_size=2)
    theirs = {k for k in rb[:].keys(True, True) if isinstance(k, tuple) and k[0] == "observation"}
    ours = set(ds.obs_keys)
    assert ours - {("observation", "image")} == theirs - {("observation", "image", "front")}
    for key in ours & theirs:
        assert torch.equal(ds.frames[key], rb[:][key].to(ds.frames[key].dtype)), key
    from cdp.data.external import lerobot_key
    assert lerobot_key("observation.images.front") == ("observation", "image", "front")


def test_map_refuses_reserved_and_repeated_targets(tmp_path, capsys):
    """--map onto the actions or the bookkeeping, or two columns onto one key, would leak the target into the
    input or lose a column: refused with one line, nothing written."""
    src = lerobot_v3(tmp_path / "lerobot")
    cases = [(["observation.state=action"], "a key cdp keeps for the actions"),
             (["observation.state=episode"], "its own bookkeeping"),
             (["observation.state=step"], "its own bookkeeping"),
             (["observation.state=x", "observation.environment_state=x"], "onto one key 'x'")]
    for i, (pairs, says) in enumerate(cases):
        out = tmp_path / f"out{i}"
        assert cli(["import", "--lerobot", str(src), "--out", str(out), "--map", *pairs]) == 2
        err = capsys.readouterr().err
        assert says in err and len(err.strip().splitlines()) == 1 and not out.exists(), err


@pytest.mark.parametrize("fmt", [2, 3])
def test_a_diffusion_policy_zarr_store_imports_every_value_and_trains(fmt, tmp_path, capsys):
    import zarr

    path = tmp_path / "pusht_replay.zarr"
    root = zarr.open_group(str(path), mode="w", zarr_format=fmt)
    data = root.create_group("data")
    data.create_array("state", data=np.concatenate([STATE, ENV_STATE[:, :3]], 1))
    data.create_array("keypoint", data=ENV_STATE.reshape(N, 8, 2))
    data.create_array("img", data=IMAGE.astype(np.float32))          # Diffusion Policy stores 0..255 floats
    data.create_array("action", data=ACTION)
    root.create_group("meta").create_array("episode_ends", data=np.cumsum(LENGTHS).astype(np.int64))
    out = tmp_path / "data"
    assert cli(["import", "--zarr", str(path), "--out", str(out), "--obs-keys", "state", "img"]) == 0, \
        capsys.readouterr().err
    ds = assert_imported(out, {"state": np.concatenate([STATE, ENV_STATE[:, :3]], 1), "img": IMAGE})
    assert ds.obs_keys == ["state", "img"]
    assert cli(["import", "--zarr", str(path), "--out", str(tmp_path / "all")]) == 0
    assert DemoDataset.load(tmp_path / "all").obs_keys == ["img", "keypoint", "state"]   # by name
    out2 = tmp_path / "state_only"
    assert cli(["import", "--zarr", str(path), "--out", str(out2), "--obs-keys", "state"]) == 0
    train_without_env(out2, tmp_path, capsys)
    # --map renames zarr arrays as it does LeRobot columns (a dotted name nests); bad targets refused.
    mapped = tmp_path / "mapped"
    assert cli(["import", "--zarr", str(path), "--out", str(mapped), "--obs-keys", "state", "img",
                "--map", "state=observation", "img=pixels.front"]) == 0, capsys.readouterr().err
    ds = DemoDataset.load(mapped)
    assert ds.obs_keys == ["observation", ("pixels", "front")]
    assert torch.equal(ds.frames["observation"], torch.from_numpy(np.concatenate([STATE, ENV_STATE[:, :3]], 1)))
    for pairs, says in ((["state=action"], "keeps for the actions"), (["nope=x"], "--map nope: no such array")):
        assert cli(["import", "--zarr", str(path), "--out", str(tmp_path / "bad"), "--map", *pairs]) == 2
        err = capsys.readouterr().err
        assert says in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "bad").exists(), err


def test_a_robomimic_hdf5_file_imports_every_value_and_trains(tmp_path, capsys):
    import h5py

    path = tmp_path / "low_dim.hdf5"
    with h5py.File(path, "w") as f:
        # Written out of order: robomimic's order is by the demo's number (demo_10 after demo_2).
        ids = [0, 2, 10]
        for i in (10, 0, 2):
            e = ids.index(i)
            rows = EPISODE == e
            g = f.create_group(f"data/demo_{i}")
            g["actions"] = ACTION[rows]
            g["obs/robot0_eef_pos"] = STATE[rows]
            g["obs/object"] = ENV_STATE[rows]
            g["obs/agentview_image"] = IMAGE[rows]
            g["dones"] = (FRAME[rows] == LENGTHS[e] - 1).astype(np.int64)
    out = tmp_path / "data"
    assert cli(["import", "--hdf5", str(path), "--out", str(out)]) == 0, capsys.readouterr().err
    ds = assert_imported(out, {"robot0_eef_pos": STATE, "object": ENV_STATE, "agentview_image": IMAGE})
    assert int(ds.frames["success"].sum()) == len(LENGTHS)
    out2 = tmp_path / "low"
    assert cli(["import", "--hdf5", str(path), "--out", str(out2), "--obs-keys", "robot0_eef_pos", "object"]) == 0
    mapped = tmp_path / "mapped"
    assert cli(["import", "--hdf5", str(path), "--out", str(mapped), "--obs-keys", "robot0_eef_pos",
                "--map", "robot0_eef_pos=agent_pos"]) == 0, capsys.readouterr().err
    assert DemoDataset.load(mapped).obs_keys == ["agent_pos"]
    train_without_env(out2, tmp_path, capsys)


def test_what_is_not_the_format_is_one_line_naming_what_is_missing(tmp_path, capsys):
    import h5py
    import zarr

    (tmp_path / "notlerobot").mkdir()
    (tmp_path / "notlerobot" / "README").write_text("hi")
    store = zarr.open_group(str(tmp_path / "noends.zarr"), mode="w", zarr_format=2)
    store.create_group("data").create_array("action", data=ACTION)
    store.create_group("meta")
    with h5py.File(tmp_path / "nodata.hdf5", "w") as f:
        f["mask/train"] = np.zeros(3)
    cases = [(["--lerobot", str(tmp_path / "notlerobot")], "no meta/info.json"),
             (["--zarr", str(tmp_path / "noends.zarr")], "no meta/episode_ends"),
             (["--hdf5", str(tmp_path / "nodata.hdf5")], "no data/ group")]
    for args, needle in cases:
        out = tmp_path / f"out{len(needle)}"
        assert cli(["import", *args, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("cdp: error:") and needle in err and "\n" not in err, err
        assert not out.exists()


def test_a_non_finite_value_is_refused_naming_key_and_episode(tmp_path, capsys):
    import h5py

    path = tmp_path / "bad.hdf5"
    with h5py.File(path, "w") as f:
        for e, n in enumerate(LENGTHS):
            rows = EPISODE == e
            obs = STATE[rows].copy()
            if e == 1:
                obs[3, 0] = np.nan
            f[f"data/demo_{e}/actions"] = ACTION[rows]
            f[f"data/demo_{e}/obs/eef"] = obs
    assert cli(["import", "--hdf5", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "'eef' holds NaN or inf in episode 1" in err


def test_the_torchrl_lerobot_buffer_trains_through_the_window_sampler(tmp_path):
    """The API route without import: TorchRL's LeRobotExperienceReplay with a WindowSampler."""
    from torchrl.data import Composite, Unbounded
    from torchrl.data.datasets import LeRobotExperienceReplay

    from cdp import CDPConfig, CausalDiffusionPolicy
    from cdp.data import WindowSampler
    from cdp.train import TrainConfig, Trainer

    cfg = CDPConfig(d_model=32, n_layers=1, history=4, n_valid=2, n_redundant=0, chunk=2, cyclic_period=8)
    columns = {"observation.state": torch.from_numpy(STATE), "action": torch.from_numpy(ACTION),
               "episode_index": torch.from_numpy(EPISODE), "frame_index": torch.from_numpy(FRAME)}
    rb = LeRobotExperienceReplay.from_columns(columns, sampler=WindowSampler(cfg), batch_size=4)
    key = ("observation", "state")
    policy = CausalDiffusionPolicy.from_specs(Composite({key: Unbounded(shape=(2, 2))}), Unbounded(shape=(2,)), cfg,
                                              obs_keys=[key])
    sample = rb.sample()
    assert sample.batch_size[0] == 4 and torch.isfinite(policy.loss(sample)["loss"])
    trainer = Trainer(policy, rb, TrainConfig(steps=2, batch_size=4, warmup_steps=1), tmp_path / "run", progress=False)
    trainer.fit()
    assert trainer.step == 2


def test_an_import_given_an_env_is_checked_against_it(tmp_path, capsys):
    import zarr

    path = tmp_path / "reach.zarr"
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    root.create_group("data").create_array("observation", data=RNG.normal(size=(N, 39)).astype(np.float32))
    root["data"].create_array("action", data=RNG.normal(size=(N, 4)).astype(np.float32))
    root.create_group("meta").create_array("episode_ends", data=np.cumsum(LENGTHS).astype(np.int64))
    assert cli(["import", "--zarr", str(path), "--env", "metaworld/reach", "--out", str(tmp_path / "ok")]) == 0
    assert DemoDataset.load(tmp_path / "ok").meta["env"] == "metaworld/reach"
    root["data"].create_array("state", data=RNG.normal(size=(N, 5)).astype(np.float32))
    assert cli(["import", "--zarr", str(path), "--env", "metaworld/reach", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "'state' is not one metaworld/reach (state) gives" in err and not (tmp_path / "bad").exists()


def test_training_normalises_with_a_lerobot_datasets_own_statistics_in_either_mode(tmp_path, capsys):
    """LeRobot's meta/stats.json comes in with the import and the normaliser takes it (mean / std or min-max),
    and the pretrained folder records which mode and where the statistics came from; keys the file does not
    cover are fitted to the frames."""
    from cdp import CausalDiffusionPolicy

    src = lerobot_v3(tmp_path / "lerobot")
    given = {"observation.state": {"mean": [1.0, -2.0], "std": [3.0, 0.5], "min": [-9.0, -9.0], "max": [9.0, 7.0]}}
    (src / "meta" / "stats.json").write_text(json.dumps(given))
    data = tmp_path / "data"
    assert cli(["import", "--lerobot", str(src), "--out", str(data), "--obs-keys", "observation.state"]) == 0
    assert DemoDataset.load(data).meta["stats"] == given
    for mode, centre, scale in (("mean-std", [1.0, -2.0], [3.0, 0.5]), ("min-max", [0.0, -1.0], [9.0, 8.0])):
        run = tmp_path / mode
        assert cli(["train", "--data", str(data), "--out", str(run), "--steps", "1", "--quiet", *TINY,
                    "--set", f"normalize={mode}"]) == 0, capsys.readouterr().err
        assert cli(["export-pretrained", "--checkpoint", str(run / "checkpoint.pt"), "--out", str(run / "hf")]) == 0
        policy = CausalDiffusionPolicy.from_pretrained(run / "hf")
        c, s = policy.normalizer._buffers_of(("observation", "state"))
        assert c.tolist() == centre and s.tolist() == scale, mode
        config = json.loads((run / "hf" / "config.json").read_text())["normalizer"]
        assert config["observation.state"]["mode"] == mode and config["observation.state"]["from"] == "dataset statistics"
        assert config["action"] == {**config["action"], "mode": mode, "from": "data"}
        c, s = policy.normalizer._buffers_of("action")
        expect = (ACTION.mean(0), ACTION.std(0)) if mode == "mean-std" else \
            ((ACTION.max(0) + ACTION.min(0)) / 2, (ACTION.max(0) - ACTION.min(0)) / 2)
        np.testing.assert_allclose(c.numpy(), expect[0], rtol=1e-5)
        np.testing.assert_allclose(s.numpy(), expect[1], rtol=1e-5)


def test_a_dataset_written_as_a_dp3_zarr_reads_back_to_the_same_arrays(tmp_path, capsys):
    """cdp export-data --zarr writes Diffusion Policy / DP3's layout (images [N, H, W, C] uint8,
    meta/episode_ends); cdp import --zarr reads it back value for value, episodes included."""
    import zarr
    from tensordict import TensorDict

    n = N
    frames = TensorDict({"point_cloud": torch.from_numpy(RNG.normal(size=(n, 16, 3)).astype(np.float32)),
                         "agent_pos": torch.from_numpy(STATE), "pixels": torch.from_numpy(IMAGE).permute(0, 3, 1, 2),
                         "action": torch.from_numpy(ACTION), "episode": torch.from_numpy(EPISODE),
                         "step": torch.from_numpy(FRAME), "success": torch.zeros(n, 1, dtype=torch.bool)},
                        batch_size=[n])
    DemoDataset(frames, {"obs_keys": ["point_cloud", "agent_pos", "pixels"]}).save(tmp_path / "data")
    store = tmp_path / "dp3.zarr"
    assert cli(["export-data", "--data", str(tmp_path / "data"), "--zarr", str(store), "--map", "agent_pos=state",
                "pixels=img"]) == 0, capsys.readouterr().err
    root = zarr.open_group(str(store), mode="r")
    assert sorted(root["data"].array_keys()) == ["action", "img", "point_cloud", "state"]
    assert root["data"]["img"].shape == (n, 8, 8, 3) and root["data"]["img"].dtype == np.uint8
    assert root["meta"]["episode_ends"][:].tolist() == np.cumsum(LENGTHS).tolist()
    assert cli(["import", "--zarr", str(store), "--out", str(tmp_path / "back"), "--map", "state=agent_pos",
                "img=pixels"]) == 0, capsys.readouterr().err
    back = DemoDataset.load(tmp_path / "back")
    for key in ("point_cloud", "agent_pos", "pixels", "action", "episode", "step"):
        assert torch.equal(back.frames[key], frames[key]), key
    assert cli(["export-data", "--data", str(tmp_path / "data"), "--zarr", str(store)]) == 2   # never over a store
    (tmp_path / "link.zarr").symlink_to(tmp_path / "gone.zarr")  # nor over a link, dangling or not
    assert cli(["export-data", "--data", str(tmp_path / "data"), "--zarr", str(tmp_path / "link.zarr")]) == 2
    assert "link.zarr is a symbolic link" in capsys.readouterr().err and (tmp_path / "link.zarr").is_symlink()
    assert not (tmp_path / "gone.zarr").exists()
    assert cli(["export-data", "--data", str(tmp_path / "data"), "--zarr", str(tmp_path / "x.zarr"),
                "--map", "nope=state"]) == 2 and "not an observation" in capsys.readouterr().err
