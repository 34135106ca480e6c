"""Evaluation videos for every observation type: the simulator's camera, whatever the policy reads."""
import av
import numpy as np
import torch

from cdp.cli import main as cli
from helpers import TINY


def test_eval_renders_videos_of_a_state_policy_and_logs_them(reach_data, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli(["train", "--data", str(reach_data), "--out", str(out), "--steps", "2", "--eval-episodes", "0",
                "--quiet", "--set", *TINY]) == 0
    videos = tmp_path / "videos"
    assert cli(["eval", "--checkpoint", str(out / "checkpoint.pt"), "--episodes", "2", "--max-steps", "12",
                "--video", "2", "--video-dir", str(videos), "--logger", "csv", "--quiet"]) == 0
    files = sorted(videos.glob("*.mp4"))
    assert [f.name for f in files] == ["noise0_episode0.mp4", "noise0_episode1.mp4"]
    with av.open(str(files[0])) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 13 and frames[0].shape == (84, 84, 3)          # the reset frame and 12 steps
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).max() > 0, "the arm moved"
    logged = list(videos.rglob("*.pt"))                                   # the CSV logger keeps videos as tensors
    assert logged and torch.load(logged[0], weights_only=True).shape[-3:] == (3, 84, 84)


def test_the_recorder_keeps_one_list_of_frames_per_episode():
    from cdp.envs import RenderFrames, make_env

    env = make_env("metaworld/reach", obs="state", max_steps=5)
    rec = RenderFrames(max_episodes=2)
    env.append_transform(rec)
    env.rollout(12, break_when_any_done=False)    # 5-step episodes: resets at 0, 5, 10
    assert [len(ep) for ep in rec.episodes][:2] == [6, 6]
    assert len(rec.episodes) == 3 and rec.episodes[0][0].dtype == np.uint8


def test_the_readmes_video_example_runs_without_moviepy_on_a_state_run(reach_data, tmp_path, capsys, monkeypatch):
    """`cdp eval --video 2 --logger tensorboard` on a state run, where moviepy is missing: the MP4s are written,
    the scalars logged, and one line says that this state run's videos are the MP4 files (no error)."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "moviepy" else real(name, *a))
    out = tmp_path / "run"
    assert cli(["train", "--data", str(reach_data), "--out", str(out), "--steps", "2", "--eval-episodes", "0",
                "--quiet", "--set", *TINY]) == 0
    videos = tmp_path / "videos"
    assert cli(["eval", "--checkpoint", str(out / "checkpoint.pt"), "--episodes", "1", "--max-steps", "6",
                "--video", "1", "--video-dir", str(videos), "--logger", "tensorboard", "--quiet"]) == 0, \
        capsys.readouterr().err
    said = capsys.readouterr().out
    assert "this state run's videos are the MP4 files" in said and "pixels" not in said
    assert [f.name for f in videos.glob("*.mp4")] == ["noise0_episode0.mp4"]
    assert list(videos.rglob("events.out.tfevents*")), "the tensorboard logger got the scalars"
