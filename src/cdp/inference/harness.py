"""What a benchmark harness needs to time cdp's AR step as cdp itself does.

:func:`steady_ar_step` is the step an actor runs mid-episode, on fixed inputs;
:func:`busy_core` is the load a robot computer is never without. ``choose_threads``
and ``optimize_for_inference(dtype="auto")`` time with them, and so do the
scripts in ``benchmarks/``.
"""
from __future__ import annotations

import contextlib
import subprocess
import sys

import torch

__all__ = ["busy_core", "steady_ar_step"]


@contextlib.contextmanager
def busy_core():
    """Another process busy on one core while inside: the load a robot computer is never without.

    A fresh interpreter spinning (nothing imported; it starts in ~20 ms), killed on exit.
    :func:`choose_threads` times the step under it; cdp's latency benchmarks
    use it for their "busy core" rows.

    Example:
        >>> with busy_core() as spinner:
        ...     spinner.poll() is None
        True
    """
    spinner = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdout.write('.'); sys.stdout.flush()\n"
                                "while True: pass"], stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)
    try:
        spinner.stdout.read(1)  # spinning from here on, not still starting
        yield spinner
    finally:
        spinner.kill()
        spinner.wait()
        spinner.stdout.close()


def steady_ar_step(sampler, batch: int = 1, use_cache: bool = True, n_tokens: int = 2,
                   dtype: torch.dtype | None = None, seed: int = 0):
    """A callable that runs one AR step in steady state: what cdp's benchmarks time, for a harness of yours.

    Steady state is the AR step an actor runs mid-episode: a full history of
    ``L`` actions, the newest ``min(n_valid, L)`` of them not cached yet (the
    cached step computes them beside the targets), env step 1000, fixed
    noise; uncached (``use_cache=False``) recomputes all ``L`` at every
    denoising step. The inputs are drawn once from ``seed`` on the sampler's
    device, as :class:`~cdp.CDPActor` gives them: in ``dtype`` (default: the
    weights'), the cache in the step's compute dtype unless ``dtype`` is
    given; kept in ``run.inputs``. Each call runs
    ``sampler.sample`` (under ``no_grad``, as the actor does), compiled if
    the sampler was optimised, and returns its ``(targets, kv)``.

    Example:
        >>> import torch
        >>> from cdp import CDPConfig
        >>> from cdp.modules import DiffusionSampler
        >>> cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=2)
        >>> run = steady_ar_step(DiffusionSampler(action_dim=3, config=cfg).eval())
        >>> run()[0].shape, run.inputs["past"].shape
        (torch.Size([1, 6, 3]), torch.Size([1, 2, 2, 4, 4, 8]))
    """
    cfg, A, B = sampler.config, sampler.action_dim, batch
    L = cfg.history
    device = sampler.schedule.alphas_cumprod.device
    cache_dtype = sampler.compute_dtype if dtype is None else dtype
    dtype = sampler.transformer.action_in.weight.dtype if dtype is None else dtype
    g = torch.Generator().manual_seed(seed)

    def draw(*shape, dtype=dtype):
        return torch.randn(*shape, generator=g).to(device=device, dtype=dtype)

    inputs = dict(obs=draw(B, n_tokens, cfg.d_model), history=draw(B, L, A),
                  mask=torch.ones(B, L, dtype=torch.bool, device=device),
                  chunk_obs=draw(B, cfg.n_chunks, n_tokens, cfg.d_model),
                  step=torch.full((B,), 1000, dtype=torch.long, device=device), noise=draw(B, cfg.horizon, A),
                  past=draw(B, cfg.n_layers, 2, cfg.n_heads, L - min(cfg.n_valid, L), cfg.d_head, dtype=cache_dtype))

    def run():  # under no_grad (``sample``'s), as the actor, collectors and evaluate() call it: Dynamo
        x = inputs  # guards on the grad mode, and inference_mode would compile graphs the actor never reuses
        return sampler.sample(x["obs"], x["history"], x["mask"], x["chunk_obs"], x["step"], noise=x["noise"],
                              past_kv=x["past"] if use_cache else None)

    run.inputs = inputs
    return run
