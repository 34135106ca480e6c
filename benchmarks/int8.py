"""int8 layers for the deployed AR step: their speed beside float32's and the official code's, and what they cost.

    python benchmarks/int8.py speed [--official PATH] [--threads 1 2] [--histories 32 256] [--batches 1 16]
                                    [--weight-only]
    python benchmarks/int8.py accuracy --checkpoint RUN/checkpoint.pt [--episodes 50] [--seed 0] [--name N]

``speed``: the cached AR step in steady state at the official size (8 layers, 4 heads, width 256, chunk 8,
8 targets, 10 DDIM steps; ``cdp.modules.steady_ar_step``), after ``optimize_for_inference()`` in float32 and
with ``weights="int8"`` (W8A8: :mod:`cdp.inference.quant`), timed in interleaved rounds with the official
CDP3 step (``--official``, as ``benchmarks/official.py`` imports it; batch 1 only, its own code has no
batch here). Bounds: the weight bound reads the step's weights (int8 layers 1 byte a weight) once per
denoising step at the read bandwidth of a 256 MB sum; the GEMM bound runs the step's matmul FLOPs at the
1024-cube float32 matmul rate (float32) or the 1024-cube ``torch._int_mm`` rate (int8), both measured in
the same process and thread count. ``--weight-only`` adds, at the first setting, the weight-only forms that
were measured and not kept: ``F.linear(x, w_int8.to(x.dtype)) * scale`` (Inductor's freezing folds it back
into float32 weights), and torchao's ``Int8WeightOnlyConfig`` and ``Int8DynamicActivationInt8WeightConfig``
where torchao is installed. Writes ``results/int8.md`` and ``int8.png``.

``accuracy``: a trained checkpoint, optimised in float32 and in int8 (the same weights): the actions of 100
AR steps on the same observations (the float32 policy's rollout, replayed to the int8 actor: each keeps its
own history), max and RMS of their difference, normalised and in env units; then ``--episodes`` evaluation
episodes of each on the same env seeds, paired episode by episode (McNemar's exact test on the discordant
pairs, and the paired difference's 95 % interval). Writes ``results/int8_accuracy_<name>.md`` and ``.png``.
"""
from __future__ import annotations

import argparse
import copy
import math
import statistics
import subprocess
import time
from pathlib import Path

import torch

from _common import header, interleaved, optimize, save_fig, step_flops, summary, write

ROOT = Path(__file__).resolve().parents[1]


def int_mm_gops(rounds: int = 5) -> float:
    """The 1024-cube int8 matmul rate (``torch._int_mm``, int32 sums), GOP/s."""
    a = torch.randint(-127, 128, (1024, 1024), dtype=torch.int8)
    b = torch.randint(-127, 128, (1024, 1024), dtype=torch.int8)
    for _ in range(3):
        torch._int_mm(a, b)
    best = math.inf
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(5):
            torch._int_mm(a, b)
        best = min(best, (time.perf_counter() - t0) / 5)
    return 2 * 1024 ** 3 / best / 1e9


def weight_bytes(sampler, int8: bool) -> int:
    """The bytes the compiled step reads: the transformer's weights, its int8 layers at 1 byte a weight."""
    from cdp.inference.quant import MIN_WIDTH

    total = 0
    for m in sampler.transformer.modules():
        for name, p in m.named_parameters(recurse=False):
            wide = isinstance(m, torch.nn.Linear) and min(m.in_features, m.out_features) >= MIN_WIDTH
            total += p.numel() * (1 if int8 and wide and name == "weight" else p.element_size())
    return total


def our_sampler(L: int):
    import cdp
    from official import CHUNK, SIZE, STEPS, TARGETS

    cfg = cdp.CDPConfig(history=L, chunk=CHUNK, n_valid=TARGETS, n_redundant=0, cyclic_period=L + TARGETS,
                        num_inference_steps=STEPS, dropout=0.0, **SIZE)
    torch.manual_seed(0)
    sampler = cdp.modules.DiffusionSampler(action_dim=4, config=cfg).eval()
    with torch.no_grad():  # weights of a trained scale (the init's std 0.02 makes every activation tiny)
        for p in sampler.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.9 / p.shape[1] ** 0.5)
    return sampler


def weight_only_forms(base, B: int) -> dict:
    """The weight-only int8 forms measured and not kept (see cdp.inference.quant), optimised at this setting."""
    import torch.nn.functional as F
    from torch import nn

    from cdp.modules import steady_ar_step

    class Folded(nn.Module):  # what Inductor's woq pattern would match; freezing folds the dequantise first
        def __init__(self, linear):
            super().__init__()
            w = linear.weight.detach()
            scale = w.abs().amax(1).clamp_min(1e-12) / 127
            self.register_buffer("weight", torch.round(w / scale[:, None]).clamp(-127, 127).to(torch.int8))
            self.register_buffer("scale", scale)
            self.register_buffer("bias", linear.bias.detach().clone())

        def forward(self, x):
            return F.linear(x, self.weight.to(x.dtype)) * self.scale + self.bias

    def wide(m, fqn=""):
        return isinstance(m, nn.Linear) and min(m.in_features, m.out_features) >= 64

    forms = {}
    s = copy.deepcopy(base)
    for parent in list(s.transformer.modules()):
        for name, child in list(parent.named_children()):
            if wide(child):
                setattr(parent, name, Folded(child))
    forms["int8 weight-only, dequantise in the graph"] = s
    try:
        from torchao.quantization import (Int8DynamicActivationInt8WeightConfig, Int8WeightOnlyConfig,
                                          quantize_)
    except ImportError:
        print("torchao is not installed: its rows are left out (pip install torchao)")
    else:
        for label, config in (("torchao Int8WeightOnlyConfig", Int8WeightOnlyConfig()),
                              ("torchao Int8DynamicActivationInt8WeightConfig",
                               Int8DynamicActivationInt8WeightConfig())):
            s = copy.deepcopy(base)
            quantize_(s.transformer, config, filter_fn=wide)
            forms[label] = s
    runs = {}
    for label, s in forms.items():
        optimize(s)
        runs[label] = steady_ar_step(s, B, True)
        runs[label]()
    return runs


def speed(args):
    from cdp.modules import steady_ar_step
    from official import STEPS, cube_gflops, import_official, official_step, read_gbps

    DP = Scheduler = None
    if args.official:
        DP, Scheduler = import_official(args.official.resolve())
    rows, checks = [], []
    first = True
    for threads in args.threads:
        torch.set_num_threads(threads)
        for L in args.histories:
            for B in args.batches:
                base = our_sampler(L)
                eager = steady_ar_step(base, B, True)
                reference = eager()[0]
                f32, int8 = copy.deepcopy(base), copy.deepcopy(base)
                optimize(f32)
                optimize(int8, weights="int8")
                fns = {"ours float32": steady_ar_step(f32, B, True), "ours int8": steady_ar_step(int8, B, True)}
                for name, fn in fns.items():
                    fn()  # compiles
                    checks.append(f"{threads} thread(s), L {L}, batch {B}: {name} targets "
                                  f"{(fn()[0] - reference).abs().max().item():.1e} from the eager float32 step's")
                if DP is not None and B == 1:
                    fns["official"] = official_step(DP, Scheduler, L)
                if args.weight_only and first:
                    fns.update(weight_only_forms(base, B))
                first = False
                flops = step_flops(eager, attention=False)
                cube, gbps, gops = cube_gflops(), read_gbps(), int_mm_gops()
                times = {name: summary(t) for name, t in interleaved(fns, args.rounds).items()}
                cube, gbps, gops = max(cube, cube_gflops()), max(gbps, read_gbps()), max(gops, int_mm_gops())
                for name, t in times.items():
                    is8 = name == "ours int8" or "Dynamic" in name
                    wbytes = (weight_bytes(base, True) if name == "ours int8" else fns[name].weight_bytes
                              if name == "official" else weight_bytes(base, False))
                    gemm = None if name == "official" else flops / ((gops if is8 else cube) * 1e9) * 1e3
                    rows.append(dict(threads=threads, L=L, batch=B, step=name, ms=t, weights_mb=wbytes / 1e6,
                                     weight_bound=STEPS * wbytes / (gbps * 1e9) * 1e3, gemm_bound=gemm,
                                     official=times.get("official"), rates=(cube, gops, gbps)))
                line = ", ".join(f"{n} {t[0]:.1f} ms" for n, t in times.items())
                print(f"threads {threads}, L {L}, batch {B}: {line}; float32 {cube:.0f} GFLOP/s, int8 "
                      f"{gops:.0f} GOP/s, read {gbps:.1f} GB/s", flush=True)
    ours = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    lines = ["# int8 layers in the AR step, beside float32 and the official code\n",
             header().replace(f"threads {torch.get_num_threads()},",
                              f"threads {'/'.join(map(str, args.threads))} (per row),"),
             f"- this tree at {ours}; official: `DP.conditional_sample` (policy/cdp3.py) as "
             "`benchmarks/official.py` times it (batch 1 only)\n",
             "- official size (width 256, 8 layers, 4 heads, chunk 8, 8 targets, 10 DDIM steps), cached AR step "
             "in steady state, `optimize_for_inference()` (float32) and `weights=\"int8\"` (W8A8: int8 weights "
             "per output channel, activations per row at each call, `torch._int_mm`); ms: median (min-max) of "
             f"{args.rounds} interleaved rounds; weight bound: the step's weights (int8 layers at 1 byte) read "
             "10x (a denoising step each) at the 256 MB-sum bandwidth; GEMM bound: the step's matmul FLOPs at "
             "the 1024-cube float32 (or `_int_mm` int8) rate, measured in the same process; goal (issue 57): "
             "int8 <= 0.15x official at batch 1\n",
             "| threads | L | batch | step | ms | / official | / float32 | weights MB | weight bound ms | "
             "/ weight bound | GEMM bound ms | / GEMM bound |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        med, lo, hi = r["ms"]
        f32 = next(x for x in rows if (x["threads"], x["L"], x["batch"], x["step"]) ==
                   (r["threads"], r["L"], r["batch"], "ours float32"))["ms"][0]
        off = f"{med / r['official'][0]:.2f}x" if r["official"] and r["step"] != "official" else ""
        gemm = f"{r['gemm_bound']:.1f} | {med / r['gemm_bound']:.1f}x" if r["gemm_bound"] else " | "
        lines.append(f"| {r['threads']} | {r['L']} | {r['batch']} | {r['step']} | {med:.1f} ({lo:.1f}-{hi:.1f}) | "
                     f"{off} | {med / f32:.2f}x | {r['weights_mb']:.1f} | {r['weight_bound']:.1f} | "
                     f"{med / r['weight_bound']:.1f}x | {gemm} |")
    for t in args.threads:
        mine = [r["rates"] for r in rows if r["threads"] == t]
        lines.append(f"\n{t} thread{'s' if t > 1 else ''}: 1024-cube float32 matmul "
                     f"{statistics.median(m[0] for m in mine):.0f} GFLOP/s, int8 `_int_mm` "
                     f"{statistics.median(m[1] for m in mine):.0f} GOP/s, read bandwidth "
                     f"{statistics.median(m[2] for m in mine):.1f} GB/s")
    lines.append("\nChecks: " + "; ".join(checks))
    lines.append(plot_speed(rows, args.name))
    write(args.name, "\n".join(lines) + "\n")


def plot_speed(rows, name: str = "int8") -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    settings = sorted({(r["threads"], r["L"], r["batch"]) for r in rows})
    names = list(dict.fromkeys(r["step"] for r in rows))
    fig, ax = plt.subplots(figsize=(12, 4))
    width = 0.8 / len(names)
    for j, step in enumerate(names):
        xs, ys = [], []
        for i, s in enumerate(settings):
            r = next((r for r in rows if (r["threads"], r["L"], r["batch"]) == s and r["step"] == step), None)
            if r:
                xs.append(i + j * width)
                ys.append(r["ms"][0])
        ax.bar(xs, ys, width, label=step)
    ax.set_xticks([i + 0.4 - width / 2 for i in range(len(settings))])
    ax.set_xticklabels([f"{t} thr\nL {L}\nbatch {b}" for t, L, b in settings], fontsize=8)
    ax.set_ylabel("ms per AR step")
    ax.set_yscale("log")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
    ax.set_title("Cached AR step, official size: float32, int8 (W8A8), official")
    fig.tight_layout()
    return save_fig(fig, name)


def replay_errors(policy, env_name: str, obs: str, seed: int, ar_steps: int = 100):
    """Actions of the float32 and int8 compiled policies on the same observations: the float32 one's rollout,
    replayed to the int8 actor (each keeps its own history). Returns (normalised, env-unit) differences."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from cdp import CDPActor
    from cdp.envs import make_env

    int8 = copy.deepcopy(policy)
    optimize(policy)
    optimize(int8, weights="int8")
    env = make_env(env_name, obs=obs, seed=seed,
                   obs_frames=policy.config.obs_frames, max_steps=10 ** 6)
    actors = [CDPActor(policy), CDPActor(int8)]
    states = [a.make_tensordict_primer().primers.zero().clone() for a in actors]
    diffs = []
    td = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(ar_steps * policy.config.n_valid):
            acts = []
            for k, actor in enumerate(actors):
                x = td.select(*policy.obs_keys, "is_init").clone()
                x.update(states[k])
                x = actor(x)
                states[k] = TensorDict({"cdp": x.get("cdp")}, batch_size=[])
                acts.append(x["action"])
            diffs.append((acts[1] - acts[0]))
            td = env.step(td.set("action", acts[0]))["next"]
            if bool(td.get("done", torch.zeros(1, dtype=torch.bool)).any()):
                td = env.reset()
                states = [a.make_tensordict_primer().primers.zero().clone() for a in actors]
    env.close()
    d = torch.stack(diffs)                                                    # (steps, A), env units
    scale = (policy.normalizer.unnormalize("action", torch.ones(d.shape[-1])) -
             policy.normalizer.unnormalize("action", torch.zeros(d.shape[-1]))).abs()
    return d / scale, d, policy, int8


def accuracy(args):
    from cdp import CausalDiffusionPolicy
    from cdp.policy import read_checkpoint
    from cdp.evaluate import evaluate

    policy = CausalDiffusionPolicy.load(args.checkpoint).eval()
    ckpt = read_checkpoint(args.checkpoint)
    run = ckpt.get("run", {}) if isinstance(ckpt, dict) else {}
    env_name, obs = args.env or run.get("env"), args.obs or run.get("obs", "state")
    if env_name is None:
        raise SystemExit(f"{args.checkpoint} does not say its env: pass --env")
    torch.set_num_threads(1)
    normalised, units, f32, int8 = replay_errors(policy, env_name, obs, args.seed)
    stats = {"normalised": normalised, "env units": units}
    outcomes = {}
    for name, p in (("float32", f32), ("int8", int8)):
        r = evaluate(p, env_name, obs=obs, episodes=args.episodes, max_steps=args.max_steps, seed=args.seed,
                     progress=True)
        outcomes[name] = r["successes"]
        print(f"{name}: {r['success_rate']:.0%} over {r['episodes']} episodes", flush=True)
    a, b = outcomes["float32"], outcomes["int8"]
    only_f32 = sum(x and not y for x, y in zip(a, b))
    only_int8 = sum(y and not x for x, y in zip(a, b))
    n = len(a)
    diff = [float(y) - float(x) for x, y in zip(a, b)]
    mean = sum(diff) / n
    se = statistics.pstdev(diff) / math.sqrt(n) if n > 1 else 0.0
    discordant = only_f32 + only_int8
    p = min(1.0, 2 * sum(math.comb(discordant, k) for k in range(min(only_f32, only_int8) + 1)) / 2 ** discordant) \
        if discordant else 1.0
    lines = [f"# int8 against float32: {env_name} ({args.name})\n", header(),
             f"- checkpoint `{args.checkpoint.name}` ({sum(p.numel() for p in policy.parameters()) / 1e6:.2f} M "
             f"parameters, width {policy.config.d_model}, {policy.config.n_layers} layers), both compiled "
             "(`optimize_for_inference()` and `weights=\"int8\"`), the same weights\n",
             f"- action difference over {normalised.shape[0]} env steps ({normalised.shape[0] // policy.config.n_valid}"
             " AR steps), int8 actor on the float32 rollout's observations, each with its own history:\n",
             "| units | max | RMS |", "|---|---|---|"]
    for unit, d in stats.items():
        lines.append(f"| {unit} | {d.abs().max().item():.4f} | {d.pow(2).mean().sqrt().item():.4f} |")
    lines += ["", f"- success over {n} episodes, seed {args.seed}, paired by episode (the same env seeds):\n",
              "| weights | success | only this one succeeded |", "|---|---|---|",
              f"| float32 | {sum(a)}/{n} ({sum(a) / n:.0%}) | {only_f32} |",
              f"| int8 | {sum(b)}/{n} ({sum(b) / n:.0%}) | {only_int8} |", "",
              f"paired difference int8 - float32: {mean:+.1%} (95 % interval {mean - 1.96 * se:+.1%} to "
              f"{mean + 1.96 * se:+.1%}); McNemar's exact test on the {discordant} discordant episodes: p = {p:.2f}"]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3))
    ax.plot(normalised.abs().amax(-1).numpy(), lw=0.8)
    ax.set_xlabel("env step")
    ax.set_ylabel("|int8 - float32| (normalised, max over dims)")
    ax.set_title(f"{env_name}: success float32 {sum(a) / n:.0%}, int8 {sum(b) / n:.0%} ({n} paired episodes)")
    fig.tight_layout()
    lines.append(save_fig(fig, f"int8_accuracy_{args.name}"))
    write(f"int8_accuracy_{args.name}", "\n".join(lines) + "\n")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--official", type=Path, help="the folder holding the official code's diffusion_policy package")
    s.add_argument("--threads", type=int, nargs="*", default=[1, 2])
    s.add_argument("--histories", type=int, nargs="*", default=[32, 256])
    s.add_argument("--batches", type=int, nargs="*", default=[1, 16])
    s.add_argument("--weight-only", action="store_true", help="also the weight-only forms measured and not kept")
    s.add_argument("--rounds", type=int, default=6)
    s.add_argument("--name", default="int8")
    a = sub.add_parser("accuracy")
    a.add_argument("--checkpoint", type=Path, required=True)
    a.add_argument("--env", help="default: the checkpoint's")
    a.add_argument("--obs", help="default: the checkpoint's")
    a.add_argument("--episodes", type=int, default=50)
    a.add_argument("--max-steps", type=int, default=100)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--name", default="reach")
    args = p.parse_args()
    speed(args) if args.command == "speed" else accuracy(args)


if __name__ == "__main__":
    main()
