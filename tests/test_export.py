"""The exported step: torch.export programs of the encoder and the cached AR step, run by a torch-only runtime."""
import json
import subprocess
import sys
import zipfile

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cdp import CDPActor, CDPConfig, CausalDiffusionPolicy, export_policy
from cdp.cli import main
from cdp.folders import FolderError
from helpers import micro_gemm_kernels

OBS, A = 5, 3


def make_policy(**config):
    cfg = CDPConfig(**{**dict(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=2,
                              num_inference_steps=4), **config})
    torch.manual_seed(0)
    policy = CausalDiffusionPolicy.from_specs(Composite(observation=Unbounded(shape=(2, OBS))),
                                              Bounded(-2, 2, shape=(A,)), cfg).eval()
    with torch.no_grad():  # weights of a trained scale, and a normaliser that is not the identity
        for p in policy.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.9 / p.shape[1] ** 0.5)
    policy.normalizer.set_range("action", torch.full((A,), -2.0), torch.tensor([2.0, 1.0, 0.5]))
    policy.normalizer.set_range("observation", torch.full((OBS,), -3.0), torch.full((OBS,), 3.0))
    return policy


def actor_actions(policy, obs, resets, batch=1):
    """The actions CDPActor takes on a sequence of observations (T, B, 2, OBS), resetting where ``resets``."""
    actor = CDPActor(policy)
    td = actor.make_tensordict_primer().primers.zero().expand(batch).clone()
    out = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range(obs.shape[0]):
            td.update({"observation": obs[t], "is_init": torch.full((batch, 1), t in resets)})
            td = actor(td)
            out.append(td["action"].clone())
            # the actor wrote its new state at the root, where the next step reads it
    return torch.stack(out)                                                   # (T, B, A)


RUN_WITHOUT_CDP = """
import sys, torch
sys.modules["cdp"] = None          # importing cdp now fails: the runtime must not need it
sys.path.insert(0, sys.argv[1])
from cdp_runtime import ExportedPolicy
obs, resets = torch.load(sys.argv[2])
policy = ExportedPolicy(sys.argv[1])
actions = []
for t in range(obs.shape[0]):
    if t in resets:
        policy.reset()
    actions.append(policy.act({"observation": obs[t]}))
torch.save(torch.stack(actions), sys.argv[3])
print("modules:", sorted(m for m in sys.modules if m.split(".")[0] == "cdp" and sys.modules[m] is not None))
"""


def test_exported_aot_packages_act_as_the_actor_in_a_fresh_process_without_cdp(tmp_path):
    """The AOTInductor packages (what the runtime loads first) in a process where cdp cannot be imported. The
    third AR step is the first with a full history, where a package fed the cache as a strided view (how
    earlier exports returned it) read it wrongly and acted 1e-3 off."""
    policy = make_policy()
    policy.save(tmp_path / "policy.pt")
    assert main(["export", "--checkpoint", str(tmp_path / "policy.pt"), "--out", str(tmp_path / "exported"),
                 "--aot"]) == 0
    meta = json.loads((tmp_path / "exported" / "export.json").read_text())
    assert meta["use_cache"] and meta["state_shapes"]["kv_cache"][-2] == 8 - 4  # the slots the next AR step reads
    assert (tmp_path / "exported" / "ar_step.aoti.pt2").exists() and meta["aot_max_abs_diff"] <= 1e-5
    # Compiled as optimize_for_inference compiles: the C++ template's micro-kernels declared noexcept.
    with zipfile.ZipFile(tmp_path / "exported" / "ar_step.aoti.pt2") as package:
        sources = "".join(package.read(n).decode() for n in package.namelist() if n.endswith(".cpp"))
    kernels = micro_gemm_kernels(sources)
    assert kernels and all(flag for _, flag in kernels), kernels
    # Three AR steps, a reset inside a chunk's queue (step 14), then two more.
    obs = torch.randn(22, 1, 2, OBS, generator=torch.Generator().manual_seed(3)) * 2
    resets = [0, 14]
    torch.save((obs, resets), tmp_path / "obs.pt")
    run = subprocess.run([sys.executable, "-c", RUN_WITHOUT_CDP, str(tmp_path / "exported"), str(tmp_path / "obs.pt"),
                          str(tmp_path / "actions.pt")], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "modules: []" in run.stdout
    got = torch.load(tmp_path / "actions.pt")
    want = actor_actions(CausalDiffusionPolicy.load(tmp_path / "policy.pt").eval(), obs, resets)
    assert want.abs().max() > 0.1 and want[:, 0, 1].std() > 0.01  # actions that depend on something
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


def test_exported_batch_and_uncached_policies_act_as_the_actor(tmp_path):
    from cdp.runtime import ExportedPolicy

    obs = torch.randn(13, 2, 2, OBS, generator=torch.Generator().manual_seed(4))
    for name, policy in (("cached", make_policy()), ("uncached", make_policy(temporal_mask="causal"))):
        folder = export_policy(policy, tmp_path / name, batch=2)
        exported = ExportedPolicy(folder)
        assert exported.meta["use_cache"] == (name == "cached")
        got = torch.stack([exported.act({"observation": obs[t]}) for t in range(obs.shape[0])])
        torch.testing.assert_close(got, actor_actions(policy, obs, [0], batch=2), atol=1e-5, rtol=0, msg=name)


def test_export_keeps_a_users_folder_and_names_a_wrong_observation(tmp_path):
    from cdp.runtime import ExportedPolicy

    policy = make_policy()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(FolderError, match="holds files and is not a cdp export"):
        export_policy(policy, mine)
    assert (mine / "notes.txt").read_text() == "keep me"
    folder = export_policy(policy, tmp_path / "exported")
    export_policy(policy, folder)  # an earlier export is replaced, and nothing is left beside it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exported", "mine"]
    exported = ExportedPolicy(folder)
    with pytest.raises(ValueError, match=r"'observation' has shape \[1, 2, 4\]"):
        exported.act({"observation": torch.zeros(1, 2, 4)})
    with pytest.raises(KeyError, match="no observation 'observation'"):
        exported.act({"state": torch.zeros(1, 2, OBS)})


def test_export_refuses_a_symlink_and_a_second_export_at_once(tmp_path):
    import os

    from cdp.folders import _start_time

    policy = make_policy()
    target = tmp_path / "real"
    target.mkdir()
    (tmp_path / "link").symlink_to(target)
    with pytest.raises(FolderError, match="symbolic link"):
        export_policy(policy, tmp_path / "link")
    assert (tmp_path / "link").is_symlink() and list(target.iterdir()) == []
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / ".exported.cdp-lock").write_text(json.dumps(
            {"pid": live.pid, "host": os.uname().nodename, "started": _start_time(live.pid)}))
        with pytest.raises(FolderError, match="in use by another cdp process"):
            export_policy(policy, tmp_path / "exported")
        assert not (tmp_path / "exported").exists()
    finally:
        live.kill()
        live.wait()
    export_policy(policy, tmp_path / "exported")
    assert (tmp_path / "exported" / "export.json").exists() and not (tmp_path / ".exported.cdp-lock").exists()


def test_exports_from_two_threads_at_once_both_finish(tmp_path):
    import threading

    policy, errors = make_policy(), []

    def export(name):
        try:
            export_policy(policy, tmp_path / name)
        except Exception as e:  # noqa: BLE001  (reported below)
            errors.append(f"{name}: {type(e).__name__}: {e}")

    threads = [threading.Thread(target=export, args=(name,)) for name in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert all(json.loads((tmp_path / name / "export.json").read_text())["format"] for name in ("a", "b"))
