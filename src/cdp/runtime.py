"""Run a policy exported by ``cdp export`` (:meth:`cdp.CausalDiffusionPolicy.export`) with torch alone.

This file imports nothing but torch and the standard library: ``export``
copies it into the export folder as ``cdp_runtime.py``, so a robot computer
needs torch and the folder, not cdp::

    import sys; sys.path.insert(0, "exported")
    from cdp_runtime import ExportedPolicy

    policy = ExportedPolicy("exported")      # the programs, their state layout, the schedule of AR steps
    policy.reset()                           # at every episode start
    action = policy.act({"observation": obs})  # obs: (B, obs_frames, *frame), the env's units

It does what :class:`cdp.CDPActor` does for envs in lockstep: the current
observation's tokens at each chunk boundary, an AR step when the queue is
empty (the cached step: only the chunks executed since the last AR step are
computed, beside the K/V of the older ones), then the next queued action,
appended to the history. With ``deterministic=True`` (the default) each AR
step starts from zero noise, as the actor under TorchRL's DETERMINISTIC
exploration type, so the actions equal the policy's to float precision.
"""
from __future__ import annotations

import hashlib
import json
import pathlib

import torch

__all__ = ["ExportedPolicy", "FORMAT", "seal", "check_seal"]

FORMAT = "cdp.Export/1"


def _sha256(path: pathlib.Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _meta_digest(meta: dict) -> str:
    body = {k: v for k, v in meta.items() if k != "seal"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def seal(folder: pathlib.Path, meta: dict) -> dict:
    """``meta`` with its manifest: the SHA-256 of every file the export wrote (``files``) and of the
    metadata itself (``seal``), so that a program, a weight or a setting changed afterwards is refused."""
    folder = pathlib.Path(folder)
    files = sorted(p.name for p in folder.iterdir() if p.is_file() and p.name != "export.json")
    meta = {**meta, "files": {name: _sha256(folder / name) for name in files}}
    return {**meta, "seal": _meta_digest(meta)}


def check_seal(folder: pathlib.Path, meta: dict) -> None:
    """The folder is the export its ``export.json`` describes: the metadata unedited, every recorded file
    present with its recorded checksum. Raises ``ValueError`` naming the file at fault."""
    where = pathlib.Path(folder) / "export.json"
    if not isinstance(meta.get("files"), dict) or meta.get("seal") != _meta_digest(meta):
        raise ValueError(f"ExportedPolicy: {where} was edited or is damaged (its seal does not match its "
                         "contents); export the policy again")
    for name, digest in meta["files"].items():
        path = pathlib.Path(folder) / name
        if pathlib.Path(name).name != name or not path.is_file():
            raise ValueError(f"ExportedPolicy: {path} is missing; {where} records it (export the policy again)")
        if _sha256(path) != digest:
            raise ValueError(f"ExportedPolicy: {path} does not match the checksum {where} records (an edited, "
                             "damaged or swapped file); export the policy again")


def int8_probe():
    """Two int8 operands whose product saturates an int16 pair sum first: (9, 256) and (256, 64)."""
    g = torch.Generator().manual_seed(0)
    a = torch.randint(-127, 128, (9, 256), dtype=torch.int8, generator=g)
    b = torch.randint(-127, 128, (256, 64), dtype=torch.int8, generator=g)
    a[:, :2], b[:2] = 127, -127
    return a, b


def int8_wrong() -> str | None:
    """Why this process's int8 matmul (``torch._int_mm``) is not exact, or None where it is.

    On an x86 CPU without VNNI (or with oneDNN capped below it, ``ONEDNN_MAX_CPU_ISA=AVX2``) oneDNN sums
    int8 pairs in saturating int16 (``vpmaddubsw``): products of int8 layers came out 72568 off on a probe
    of 256 products of +-127, and the policy's actions with them.
    """
    a, b = int8_probe()
    try:
        got = torch._int_mm(a, b)
    except (AttributeError, RuntimeError, NotImplementedError) as error:
        return f"this torch {torch.__version__} has no int8 matmul on the CPU (torch._int_mm: " \
               f"{str(error).splitlines()[0] if str(error) else type(error).__name__})"
    off = (got.double() - a.double() @ b.double()).abs().max().item()
    if off:
        return (f"this CPU's int8 matmul is not exact (off by {off:.0f} on a probe: its kernels sum int8 pairs in "
                "saturating int16, as x86 CPUs without VNNI do, or oneDNN is capped below VNNI by "
                "ONEDNN_MAX_CPU_ISA)")
    return None


def load_program(folder: pathlib.Path, name: str, aot: bool = True, files=None):
    """The callable ``name`` of an export folder: its AOTInductor package when there is one (and ``aot``; and,
    given the manifest's ``files``, when the export wrote it), else the program."""
    package = folder / f"{name}.aoti.pt2"
    if aot and package.exists() and (files is None or package.name in files):
        compiled = torch._inductor.aoti_load_package(str(package))
        # A package reads each input with the strides it was traced with, whatever the tensor's own: a view
        # (a slice of the K/V cache, as earlier exports returned it) would be read wrongly.
        return lambda *inputs: compiled(*(x.contiguous() for x in inputs))
    path = folder / f"{name}.pt2"
    if not path.exists():
        raise FileNotFoundError(f"ExportedPolicy: {path} is missing (an export folder holds encode.pt2, ar_step.pt2 "
                                "and export.json)")
    return torch.export.load(str(path)).module()


class ExportedPolicy:
    """An exported CDP policy stepping B envs in lockstep, its state held here.

    Args:
        folder: what ``cdp export`` wrote.
        deterministic: start each AR step from zero noise (the default);
            ``False`` draws N(0, I) noise from ``seed``.
        seed: the noise generator's seed when not deterministic.
        aot: run the AOTInductor packages when the folder has them
            (``export.json``'s ``aot_max_abs_diff`` says how far their
            actions were from the programs' at export); ``False`` runs the
            programs.
        threads: torch's intra-op threads for this process (``None``
            leaves them). On a 2-core machine with another process busy, 1
            thread kept the AR step's p99 within 1.1-1.5x the quiet p50 and 2
            threads made it 5-6.5x (``benchmarks/results/deploy.md``).

    Example:
        >>> import torch, tempfile
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from cdp import CDPConfig, CausalDiffusionPolicy, export_policy
        >>> cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=2)
        >>> policy = CausalDiffusionPolicy.from_specs(
        ...     Composite(observation=Unbounded(shape=(2, 5))), Bounded(-1, 1, shape=(3,)), cfg).eval()
        >>> folder = export_policy(policy, tempfile.mkdtemp())
        >>> exported = ExportedPolicy(folder)
        >>> exported.reset()
        >>> exported.act({"observation": torch.zeros(1, 2, 5)}).shape
        torch.Size([1, 3])
    """

    def __init__(self, folder, deterministic: bool = True, seed: int = 0, aot: bool = True,
                 threads: int | None = None):
        if threads is not None:
            torch.set_num_threads(threads)
        self.folder = pathlib.Path(folder)
        meta_path = self.folder / "export.json"
        if not meta_path.exists():
            raise FileNotFoundError(f"ExportedPolicy: {meta_path} is missing; is {self.folder} a `cdp export` folder?")
        try:
            self.meta = json.loads(meta_path.read_text())
        except ValueError as err:
            raise ValueError(f"ExportedPolicy: {meta_path} is not valid JSON ({err}); export the policy again") from None
        if not isinstance(self.meta, dict) or self.meta.get("format") != FORMAT:
            got = self.meta.get("format") if isinstance(self.meta, dict) else type(self.meta).__name__
            raise ValueError(f"ExportedPolicy: {meta_path} has format {got!r}, this runtime reads "
                             f"{FORMAT!r}; export the policy again with this cdp")
        check_seal(self.folder, self.meta)
        if self.meta.get("weights") == "int8":
            why = int8_wrong()
            if why:
                raise RuntimeError(f"ExportedPolicy: {self.folder} runs int8 layers, and {why}; export it with "
                                   "weights='float32' for this computer")
        self.encode = load_program(self.folder, "encode", aot, self.meta["files"])
        self.ar_step = load_program(self.folder, "ar_step", aot, self.meta["files"])
        self.deterministic = deterministic
        self.generator = torch.Generator().manual_seed(seed)
        self.reset()

    def reset(self) -> None:
        """Forget the episode: an empty history, an empty cache, step 0."""
        m = self.meta
        dtype = getattr(torch, m["state_dtype"])
        self.state = {
            "action_history": torch.zeros(m["batch"], *m["state_shapes"]["action_history"]),
            "history_mask": torch.zeros(m["batch"], *m["state_shapes"]["history_mask"], dtype=torch.bool),
            "chunk_obs": torch.zeros(m["batch"], *m["state_shapes"]["chunk_obs"], dtype=dtype),
            "action_queue": torch.zeros(m["batch"], *m["state_shapes"]["action_queue"]),
        }
        if m["use_cache"]:
            self.state["kv_cache"] = torch.zeros(m["batch"], *m["state_shapes"]["kv_cache"], dtype=dtype)
        self.queue = torch.zeros(m["batch"], *m["state_shapes"]["action_queue"])  # env units
        self.tokens = None
        self.step = 0

    @torch.no_grad()
    def act(self, observation: dict) -> torch.Tensor:
        """The next action (B, A) in env units, for observations (B, obs_frames, *frame) keyed as the policy's."""
        m, s = self.meta, self.state
        if not hasattr(observation, "keys"):
            raise TypeError(f"ExportedPolicy.act: observation must be a dict of the keys {m['obs_keys']}, got a "
                            f"{type(observation).__name__}")
        obs = []
        for key, shape in zip(m["obs_keys"], m["obs_shapes"]):
            name = key if isinstance(key, str) else tuple(key)
            if name not in observation:
                raise KeyError(f"ExportedPolicy.act: no observation {name!r} (the policy reads {m['obs_keys']})")
            try:
                x = torch.as_tensor(observation[name], dtype=torch.float32)
            except (TypeError, ValueError, RuntimeError):
                raise TypeError(f"ExportedPolicy.act: observation {name!r} is a {type(observation[name]).__name__}, "
                                "not an array of numbers") from None
            if list(x.shape) != [m["batch"], m["obs_frames"], *shape]:
                raise ValueError(f"ExportedPolicy.act: observation {name!r} has shape {list(x.shape)}, the export "
                                 f"takes {[m['batch'], m['obs_frames'], *shape]}")
            obs.append(x)
        for name, x in zip(m["obs_keys"], obs):
            # As CDPActor: a non-finite frame is refused before it reaches the history, the cache or the queue,
            # where it would turn every later action into NaN.
            bad = ~torch.isfinite(x).flatten(1).all(1)                        # (B,)
            if bool(bad.any()):
                raise FloatingPointError(f"ExportedPolicy.act: observation {name!r} of env {int(bad.nonzero()[0, 0])} "
                                         "is not finite (NaN or inf); nothing was written to the policy's state")
        pos = self.step
        at_chunk = pos % m["chunk"] == 0
        if at_chunk:
            self.tokens = self.encode(*obs)                                   # (B, T_mem, D)
        if pos % m["n_valid"] == 0:
            shape = (m["batch"], m["horizon"], m["action_dim"])
            noise = (torch.zeros(shape) if self.deterministic else torch.randn(shape, generator=self.generator))
            step = torch.full((m["batch"],), pos, dtype=torch.long)
            inputs = [self.tokens, s["action_history"], s["history_mask"], s["chunk_obs"], step, noise]
            if m["use_cache"]:
                s["action_queue"], self.queue, s["kv_cache"] = self.ar_step(*inputs, s["kv_cache"])
            else:
                s["action_queue"], self.queue = self.ar_step(*inputs)
        i = pos % m["n_valid"]
        action_n = s["action_queue"][:, i]                                    # (B, A), normalised
        if m["history"]:
            s["action_history"] = torch.cat([s["action_history"][:, 1:], action_n[:, None]], dim=1)
            s["history_mask"] = torch.cat([s["history_mask"][:, 1:], torch.ones_like(s["history_mask"][:, :1])], dim=1)
            if at_chunk:
                tokens = self.tokens[:, None].to(s["chunk_obs"].dtype)
                s["chunk_obs"] = torch.cat([s["chunk_obs"][:, 1:], tokens], dim=1)
        self.step += 1
        return self.queue[:, i].clone()
