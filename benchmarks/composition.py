"""The composed blocks against a reference commit of this repository, timed in one process.

    python benchmarks/composition.py [--ref 3208d9c] [--quick]          # TensorDictModule blocks vs plain modules
    python benchmarks/composition.py --ref da9dcee --name composition_parts --label "..."   # the Part fast path

``--ref`` is a git commit of this repository whose ``src/cdp`` is imported beside the working
tree's (as ``cdp_ref``); both build the same model, and their calls are timed in alternating
rounds, so the machine's drift (this VM's speed moves 20-50 % within an hour) hits both alike.
Rows: one AR step at batch 1 (the latency table's settings: CDP cached and DP, float32 and
bfloat16 weights, eager and ``optimize_for_inference``), the cached and uncached AR step at
batch 16, and a training step (loss, backward) at batch 16. Writes results/<name>.md and
<name>.png (default: composition).
"""
from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from _common import RESULTS, header, optimize, write

ROOT = Path(__file__).resolve().parents[1]


def import_ref(ref: str):
    """The package ``src/cdp`` of commit ``ref``, imported as ``cdp_ref``."""
    tmp = Path(tempfile.mkdtemp(prefix="cdp_ref_"))
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref, "src/cdp"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=archive, check=True)
    pkg = tmp / "cdp_ref"
    (tmp / "src" / "cdp").rename(pkg)
    for path in pkg.rglob("*.py"):
        text = path.read_text()
        path.write_text(re.sub(r"\b(from|import) cdp\b", r"\1 cdp_ref", text))
    sys.path.insert(0, str(tmp))
    import cdp_ref

    return cdp_ref


def sample_call(pkg, B, L, dtype, compiled, cached, size):
    cfg = pkg.CDPConfig(history=L, chunk=4, n_valid=8, n_redundant=4, n_heads=4, cyclic_period=max(32, L + 12),
                        dropout=0.0, **size)
    torch.manual_seed(0)
    # bfloat16 is the users' one path: optimize_for_inference(torch.bfloat16) on the float32 module, float32 in.
    sampler = pkg.modules.DiffusionSampler(action_dim=4, config=cfg).eval()
    if compiled:
        optimize(sampler, None if dtype == torch.float32 else dtype)
    g = torch.Generator().manual_seed(0)
    D, T = cfg.d_model, 2
    args = (torch.randn(B, T, D, generator=g), torch.randn(B, L, 4, generator=g),
            torch.ones(B, L, dtype=torch.bool), torch.randn(B, cfg.n_chunks, T, D, generator=g),
            torch.full((B,), 1000, dtype=torch.long))
    noise = torch.randn(B, cfg.horizon, 4, generator=g)
    past = None
    if cached and L:
        past = torch.randn(B, cfg.n_layers, 2, cfg.n_heads, L - min(cfg.n_valid, L), cfg.d_head, generator=g).to(dtype)

    def run():
        with torch.no_grad():  # as the actor runs it (Dynamo guards on the grad mode)
            return sampler.sample(*args, noise=noise, past_kv=past)[0]

    return run


def train_call(pkg, B, size):
    cfg = pkg.CDPConfig(history=20, chunk=4, n_valid=8, n_redundant=4, n_heads=4, cyclic_period=32, dropout=0.0, **size)
    torch.manual_seed(0)
    sampler = pkg.modules.DiffusionSampler(action_dim=4, config=cfg).train()
    g = torch.Generator().manual_seed(0)
    D, T, L = cfg.d_model, 2, 20
    batch = (torch.randn(B, cfg.horizon, 4, generator=g), torch.randn(B, T, D, generator=g),
             torch.randn(B, L, 4, generator=g), torch.ones(B, L, dtype=torch.bool),
             torch.randn(B, cfg.n_chunks, T, D, generator=g), torch.randint(0, 100, (B,), generator=g))

    def run():
        sampler.zero_grad(set_to_none=True)
        sampler.loss(*batch, generator=torch.Generator().manual_seed(1)).backward()

    return run


def interleaved(a, b, rounds, iters):
    """Median ms per call of ``a`` and ``b`` over ``rounds`` rounds, the order alternating each round."""
    for fn in (a, b) * 5:  # past first-call effects (allocator growth, kernel caches) for both
        fn()
    times = {0: [], 1: []}
    for r in range(rounds):
        for i in ((0, 1) if r % 2 == 0 else (1, 0)):
            fn = (a, b)[i]
            t0 = time.perf_counter()
            for _ in range(iters):
                fn()
            times[i].append((time.perf_counter() - t0) / iters * 1e3)
    return statistics.median(times[0]), statistics.median(times[1]), min(times[0]), min(times[1])


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--ref", default="3208d9c", help="the commit to compare against (default: the last with "
                                                    "plain-module blocks)")
    p.add_argument("--label", default="plain `nn.Module` blocks; new: this tree (blocks as TensorDictSequentials of "
                   "CTA / conditioning / MLP TensorDictModules, run through `run_module`)",
                   help="what the reference is and what changed, for the table's header")
    p.add_argument("--name", default="composition", help="results/<name>.md and .png")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--rounds", type=int, default=12)
    p.add_argument("--only", nargs="*", default=None, metavar="TEXT",
                   help="only the rows whose setting contains one of these texts (e.g. 'float32, optimize_for_inference')")
    args = p.parse_args()

    def wanted(name):
        return args.only is None or any(text in name for text in args.only)
    import cdp

    ref = import_ref(args.ref)
    size = dict(d_model=32, n_layers=1) if args.quick else dict(d_model=256, n_layers=8)
    rounds, iters = (2, 2) if args.quick else (args.rounds, 10)
    rows = []
    modes = ((torch.float32, False),) + (() if args.quick else ((torch.float32, True), (torch.bfloat16, True)))
    settings = [("CDP L=20 cached", 1, 20, dtype, compiled) for dtype, compiled in modes]
    settings += [("DP L=0", 1, 0, dtype, compiled) for dtype, compiled in modes]
    for name, B, L, dtype, compiled in settings:
        if not wanted(f"{name}, {str(dtype)[6:]}{', optimize_for_inference' if compiled else ''}, batch {B}"):
            continue
        old = sample_call(ref, B, L, dtype, compiled, True, size)
        new = sample_call(cdp, B, L, dtype, compiled, True, size)
        rows.append((f"{name}, {str(dtype)[6:]}{', optimize_for_inference' if compiled else ''}, batch {B}",
                     *interleaved(old, new, rounds, iters)))
        print(rows[-1], flush=True)
    for cached in (True, False):
        if not wanted(f"CDP L=64 {'cached' if cached else 'uncached'}, float32, batch 16"):
            continue
        old, new = (sample_call(pkg, 16, 64, torch.float32, False, cached, size) for pkg in (ref, cdp))
        rows.append((f"CDP L=64 {'cached' if cached else 'uncached'}, float32, batch 16",
                     *interleaved(old, new, rounds, max(2, iters // 4))))
        print(rows[-1], flush=True)
    if wanted("training step (loss + backward), float32, batch 16"):
        old, new = train_call(ref, 16, size), train_call(cdp, 16, size)
        rows.append(("training step (loss + backward), float32, batch 16",
                     *interleaved(old, new, rounds, max(2, iters // 4))))
    lines = ["# The composed blocks against a reference commit (same process, alternating rounds)\n", header(),
             f"- reference: commit `{args.ref}` ({args.label})\n",
             f"- width {size['d_model']}, {size['n_layers']} layers, 4 heads, 8 + 4 targets, 10 DDIM steps; "
             f"median ms of {rounds} alternating rounds of {iters} calls (batch 16 and training: fewer calls)\n",
             "| setting | reference ms (median / min) | new ms (median / min) | new / reference (median / min) |",
             "|---|---|---|---|"]
    for name, a, b, a_min, b_min in rows:
        lines.append(f"| {name} | {a:.2f} / {a_min:.2f} | {b:.2f} / {b_min:.2f} | {b / a:.3f} / {b_min / a_min:.3f} |")
    worst = max(r[2] / r[1] for r in rows)
    lines.append(f"\nWorst median ratio: {worst:.3f} (the goal: within 5 %, i.e. <= 1.05).")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 0.4 * len(rows) + 1.2))
    ax.barh([r[0] for r in rows], [r[2] / r[1] for r in rows])
    ax.axvline(1.0, color="k", lw=0.8)
    ax.axvline(1.05, color="r", ls="--", lw=0.8, label="+5 %")
    ax.set_xlabel("new / reference time")
    ax.tick_params(axis="y", labelsize=7)
    ax.legend(fontsize=7)
    fig.tight_layout()
    name = f"{args.name}_quick" if args.quick else args.name
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / f"{name}.png", dpi=120)
    lines.append(f"\n![{name}]({name}.png)\n")
    write(name, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
