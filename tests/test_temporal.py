"""Temporal degradations (evaluation only): frames that stall, drop, arrive late or black out, each
checked on a known sequence; shapes and dtypes kept; the same seed, the same pattern."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase
from torchrl.data import Composite, Unbounded

from cdp.envs.transforms import Blackout, DroppedFrames, FrozenSensor, ObservationLatency, temporal_degradation


class Counter(EnvBase):
    """An env whose observation at step t is t (a state and a tiny uint8 image), so a delivered frame says its age."""

    def __init__(self):
        super().__init__()
        self.observation_spec = Composite(observation=Unbounded(shape=(3,)),
                                          pixels=Unbounded(shape=(1, 2, 2), dtype=torch.uint8))
        self.action_spec = Unbounded(shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self.t = 0

    def _obs(self):
        return {"observation": torch.full((3,), float(self.t)), "pixels": torch.full((1, 2, 2), self.t, dtype=torch.uint8)}

    def _reset(self, td):
        self.t = 0
        return TensorDict(self._obs(), batch_size=[])

    def _step(self, td):
        self.t += 1
        return TensorDict({**self._obs(), "reward": torch.zeros(1), "done": torch.tensor([False])}, batch_size=[])

    def _set_seed(self, seed):
        pass


def seen(transform, steps=40):
    from torchrl.envs import TransformedEnv

    env = TransformedEnv(Counter(), transform)
    td = env.rollout(steps, break_when_any_done=False)
    obs = torch.cat([td["observation"][:1], td["next", "observation"]])[:, 0]          # what the policy saw
    pix = torch.cat([td["pixels"][:1], td["next", "pixels"]])
    assert td["next", "observation"].shape[1:] == (3,) and td["next", "pixels"].dtype == torch.uint8
    assert (pix.reshape(len(pix), -1)[:, 0].float() == obs).all(), "every key of the sensor is the same frame"
    return obs.long().tolist()


def test_latency_shifts_every_frame_by_d():
    assert seen(ObservationLatency(d=3), 10) == [0, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7]


def test_a_frozen_sensor_repeats_exactly_k_frames_per_stall():
    frames = seen(FrozenSensor(p=0.2, k=4, seed=0))
    runs, current = [], 1
    for a, b in zip(frames, frames[1:]):
        if b == a:
            current += 1
        else:
            runs.append(current)
            current = 1
        assert b == a or b > a, "time never runs backwards"
    stalls = [r for r in runs if r > 1]
    assert stalls and all(r % 5 == 0 for r in stalls), runs   # the frame before the stall, then 4 repeats
    assert seen(FrozenSensor(p=0.2, k=4, seed=0)) == frames and seen(FrozenSensor(p=0.2, k=4, seed=1)) != frames


def test_dropped_frames_repeat_the_last_delivered_one():
    frames = seen(DroppedFrames(p=0.5, seed=0))
    assert all(b == a or b == t for t, (a, b) in enumerate(zip(frames, frames[1:]), start=1)), frames
    repeats = sum(b == a for a, b in zip(frames, frames[1:]))
    assert 8 < repeats < 32                                    # about half of 40
    assert seen(DroppedFrames(p=0.0)) == list(range(41))


@pytest.mark.parametrize("fill", ["zeros", "last"])
def test_a_blackout_is_k_steps_of_zeros_or_of_the_last_frame(fill):
    t = Blackout(k=6, fill=fill, start_within=10, seed=3)
    frames = seen(t, 30)
    start = t._start
    assert 1 <= start <= 10
    expect = list(range(31))
    for s in range(start, start + 6):
        expect[s] = 0 if fill == "zeros" else start - 1
    assert frames == expect


def test_names_and_values_from_the_command_line():
    assert isinstance(temporal_degradation("frozen", "0.1,7"), FrozenSensor)
    assert temporal_degradation("frozen", "0.1,7").k == 7 and temporal_degradation("latency", "2").d == 2
    with pytest.raises(ValueError, match="--degrade blackout=2,grey"):
        temporal_degradation("blackout", "2,grey")
    with pytest.raises(ValueError, match="not a degradation"):
        temporal_degradation("jitter", "1")


def test_cdp_eval_degrade_runs_and_names_a_bad_value(reach_data, tmp_path, capsys):
    from cdp.cli import main as cli
    from helpers import TINY, one_line_error

    out = tmp_path / "run"
    assert cli(["train", "--data", str(reach_data), "--out", str(out), "--steps", "2", "--eval-episodes", "0",
                "--quiet", "--set", *TINY]) == 0
    one_line_error(capsys, ["eval", "--checkpoint", str(out / "checkpoint.pt"), "--degrade", "latency=x"],
                   "--degrade latency=x")
    assert cli(["eval", "--checkpoint", str(out / "checkpoint.pt"), "--episodes", "1", "--max-steps", "8",
                "--degrade", "latency=2", "frozen=0.2,3", "--quiet"]) == 0
    assert "latency=2 frozen=0.2,3" in capsys.readouterr().out
    # Given twice, --degrade adds (it replaced the first group before), and a name in both groups is refused.
    assert cli(["eval", "--checkpoint", str(out / "checkpoint.pt"), "--episodes", "1", "--max-steps", "8",
                "--degrade", "latency=2", "--degrade", "frozen=0.2,3", "--quiet"]) == 0
    assert "latency=2 frozen=0.2,3" in capsys.readouterr().out
    one_line_error(capsys, ["eval", "--checkpoint", str(out / "checkpoint.pt"), "--degrade", "latency=2",
                            "--degrade", "latency=3"], "--degrade latency: given twice")
