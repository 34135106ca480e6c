"""Every command and code block of the README runs, in the README's order, on a tiny setting.

The blocks are read from README.md itself, so an edit that breaks one fails here. The tiny setting is a
list of substitutions (fewer episodes and steps, a small model); each must match the README's text, so the
list cannot silently stop applying. The import commands read stand-ins written at the paths the README
names (the real files are downloads), built with each format's own library.
"""
import json
import re
import shlex
import sys
from pathlib import Path

import numpy as np
import pytest

from cdp.cli import main as cli
from helpers import TINY

README = Path(__file__).parents[1] / "README.md"
NOT_RUN = {"make test": "this suite"}
MAKE = {"make quickstart": "cdp quickstart --out outputs/quickstart"}   # the Makefile's command for it
TINY_RUN = ["--steps", "2", "--eval-episodes", "0", "--quiet", "--set", *TINY]
# (pattern, replacement): the tiny setting of the README's Python blocks.
PYTHON_TINY = [(r"CDPConfig\(\)", "CDPConfig(d_model=32, n_layers=1, history=8, n_valid=4, n_redundant=0, chunk=4, "
                                  "cyclic_period=16, num_inference_steps=2)"),
               (r"LazyMemmapStorage\(100_000\)", "LazyMemmapStorage(1_000)"),
               (r"frames_per_batch=400, total_frames=4000", "frames_per_batch=60, total_frames=120")]


def blocks():
    """The README's fenced blocks as (language, text), in order."""
    return re.findall(r"^```(\w*)\n(.*?)^```", README.read_text(), flags=re.S | re.M)


def commands(text):
    for line in text.splitlines():
        line = line.split(" #")[0].strip()
        if line:
            yield line


def tiny_command(argv, last_train):
    """The README's command on the tiny setting (fewer episodes and steps, a small model)."""
    if argv[:2] == ["train", "..."]:         # "cdp train ... --policy dp": the line above, as the baseline
        argv = [*last_train, *argv[2:]]
        argv[argv.index("--out") + 1] += "-dp"
    if argv[0] == "collect":
        argv[argv.index("--episodes") + 1] = "1"
    if argv[0] == "train":
        argv = [*argv, *TINY_RUN]
    if argv[0] == "quickstart":
        argv = [*argv, "--steps", "2", "--quiet", "--set", *TINY]
    if argv[0] == "eval":
        argv[argv.index("--episodes") + 1] = "1"
        argv += ["--max-steps", "8", "--quiet"]
    return argv


def write_standins(root: Path):
    """The files the README's import commands read, where it names them: LeRobot's Push-T (a folder in
    LeRobot's layout, PNG frames), Diffusion Policy's Push-T zarr (img, state), robomimic's lift HDF5."""
    import io

    import h5py
    import pyarrow as pa
    import pyarrow.parquet as pq
    import zarr
    from PIL import Image

    rng = np.random.default_rng(0)
    lengths = [12, 10]
    n = sum(lengths)
    episode = np.repeat(np.arange(len(lengths)), lengths)
    frame = np.concatenate([np.arange(k) for k in lengths])
    images = rng.integers(0, 255, (n, 96, 96, 3), dtype=np.uint8)
    png = []
    for im in images:
        buf = io.BytesIO()
        Image.fromarray(im).save(buf, format="PNG")
        png.append({"bytes": buf.getvalue(), "path": None})
    folder = root / "lerobot" / "pusht"
    (folder / "meta").mkdir(parents=True)
    (folder / "data" / "chunk-000").mkdir(parents=True)
    (folder / "meta" / "info.json").write_text(json.dumps({
        "codebase_version": "v3.0", "fps": 10, "features": {
            "observation.image": {"dtype": "image", "shape": [96, 96, 3]},
            "observation.state": {"dtype": "float32", "shape": [2]}, "action": {"dtype": "float32", "shape": [2]}}}))
    pq.write_table(pa.table({
        "observation.image": pa.array(png, type=pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
        "observation.state": pa.array(list(rng.normal(size=(n, 2)).astype(np.float32)), type=pa.list_(pa.float32(), 2)),
        "action": pa.array(list(rng.normal(size=(n, 2)).astype(np.float32)), type=pa.list_(pa.float32(), 2)),
        "episode_index": episode, "frame_index": frame}), folder / "data" / "chunk-000" / "file-000.parquet")
    store = zarr.open_group(str(root / "pusht_cchi_v7_replay.zarr"), mode="w", zarr_format=2)
    store.create_group("data").create_array("img", data=images.astype(np.float32))
    store["data"].create_array("state", data=rng.normal(size=(n, 5)).astype(np.float32))
    store["data"].create_array("action", data=rng.normal(size=(n, 2)).astype(np.float32))
    store.create_group("meta").create_array("episode_ends", data=np.cumsum(lengths).astype(np.int64))
    (root / "lift" / "ph").mkdir(parents=True)
    with h5py.File(root / "lift" / "ph" / "low_dim.hdf5", "w") as f:
        for e, k in enumerate(lengths):
            f[f"data/demo_{e}/actions"] = rng.normal(size=(k, 7)).astype(np.float32)
            f[f"data/demo_{e}/obs/object"] = rng.normal(size=(k, 10)).astype(np.float32)


@pytest.mark.filterwarnings("error:CDPActor")
def test_every_readme_command_and_block_runs_on_a_tiny_setting(tmp_path, monkeypatch, capsys):
    import torch

    makefile = (README.parent / "Makefile").read_text()
    for line, command in MAKE.items():
        assert command.split(" ", 1)[1] in makefile, f"the Makefile no longer runs {command!r} for {line!r}"
    monkeypatch.chdir(tmp_path)
    write_standins(tmp_path)
    scope = {"__name__": "readme"}
    ran, last_train = [], None
    for lang, text in blocks():
        if lang == "bash":
            for line in commands(text):
                if line in NOT_RUN:
                    continue
                argv = shlex.split(MAKE.get(line, line))
                assert argv[0] == "cdp", f"a README command cdp does not run: {line!r}"
                argv = tiny_command(argv[1:], last_train)
                if argv[0] == "train" and "..." not in line:
                    last_train = argv[:argv.index("--steps")]
                assert cli(argv) == 0, f"README: {line!r} failed: {capsys.readouterr().err[-1500:]}"
                ran.append(line)
        elif lang == "python":
            code = text
            for pattern, tiny in PYTHON_TINY:
                code = re.sub(pattern, tiny, code)
            if "ExportedPolicy" in code or "PolicyRunner" in code:
                # The inputs the deployment blocks name: one env frame of the policy's keys, and the stacked frames.
                keys = scope.setdefault("__keys", getattr(scope["policy"], "obs_keys", None))
                td = scope["env"].reset()
                scope["stacked"] = {k: td.get(k)[None] for k in keys}
                scope["frame"] = {k: td.get(k)[-1][None] for k in keys}
            exec(compile(code, str(README), "exec"), scope)
            ran.append(text.splitlines()[0])
    for pattern, _ in PYTHON_TINY:
        assert any(re.search(pattern, text) for lang, text in blocks() if lang == "python"), \
            f"the tiny setting's {pattern!r} no longer matches the README: update PYTHON_TINY"
    assert sum(line.startswith("cdp ") for line in ran) >= 10 and "make quickstart" in ran
    assert isinstance(scope["action"], torch.Tensor) and torch.isfinite(scope["action"]).all()
    sys.path[:] = [p for p in sys.path if "exported" not in p]
