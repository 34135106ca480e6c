"""The exact cache: cached and uncached sampling give the same actions over AR steps."""
import copy
import os
import subprocess
import sys
import warnings

import pytest
import torch
from torch._inductor.utils import run_and_get_code

from cdp import CDPConfig
from cdp.modules import DiffusionSampler
from helpers import micro_gemm_kernels


def trained_looking(sampler):
    """Weights of a trained scale: at init (std 0.02) the output barely depends on anything."""
    with torch.no_grad():
        for p in sampler.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.3 / p.shape[1] ** 0.5 * 3)
    return sampler


def run_ar_steps(sampler, cfg, n_ar, use_cache, seed=0, B=3, A=3, T_mem=2, dtype=torch.float32):
    """Drive the sampler as the actor does: history rolls by n_valid per AR step."""
    g = torch.Generator().manual_seed(seed)
    L, c = cfg.history, cfg.chunk
    history = torch.zeros(B, L, A, dtype=dtype)
    mask = torch.zeros(B, L, dtype=torch.bool)
    chunk_obs = torch.zeros(B, L // c, T_mem, cfg.d_model, dtype=dtype)
    kv = torch.zeros(B, cfg.n_layers, 2, cfg.n_heads, L, cfg.d_head, dtype=dtype)
    outputs = []
    for k in range(n_ar):
        step = torch.full((B,), k * cfg.n_valid, dtype=torch.long)
        obs = torch.randn(B, T_mem, cfg.d_model, generator=g).to(dtype)
        noise = torch.randn(B, cfg.horizon, A, generator=g).to(dtype)
        past = kv[..., min(cfg.n_valid, L):, :] if use_cache else None
        targets, new_kv = sampler.sample(obs, history, mask, chunk_obs, step, noise=noise, past_kv=past)
        outputs.append(targets)
        if use_cache:
            kv = new_kv
        executed = targets[:, : cfg.n_valid]
        # The executed chunks enter the history with the observations seen at their first actions.
        new_obs = [obs] + [torch.randn(B, T_mem, cfg.d_model, generator=g).to(dtype)
                           for _ in range(cfg.n_valid // c - 1)]
        history = torch.cat([history, executed], 1)[:, -L:] if L else history
        mask = torch.cat([mask, torch.ones(B, cfg.n_valid, dtype=torch.bool)], 1)[:, -L:] if L else mask
        if L:
            chunk_obs = torch.cat([chunk_obs, torch.stack(new_obs, 1)], 1)[:, -(L // c):]
    return outputs, mask


@pytest.mark.parametrize("history,chunk,n_valid", [(8, 2, 4), (8, 4, 4), (12, 4, 8), (4, 4, 8), (0, 4, 4)])
def test_cached_equals_uncached(history, chunk, n_valid):
    """In float64 the cached step is the uncached one to 1e-12 (the cache's logic is exact); in float32 the
    two differ only by rounding: the GEMMs run on different row counts, for which MKL's sgemm picks kernels
    that sum in different orders, and trained-scale weights amplify that over the AR steps (1e-6 to 4e-5
    over seeds here, with either weight layout)."""
    cfg = CDPConfig(history=history, chunk=chunk, n_valid=n_valid, n_redundant=2, d_model=32, n_layers=3,
                    n_heads=4, cyclic_period=32, num_inference_steps=6)
    torch.manual_seed(0)
    sampler = trained_looking(DiffusionSampler(action_dim=3, config=cfg)).eval()
    n_ar = 5
    for dtype, atol in ((torch.float64, 1e-12), (torch.float32, 1e-4)):
        sampler.to(dtype)
        cached, mask = run_ar_steps(sampler, cfg, n_ar, use_cache=True, dtype=dtype)
        uncached, _ = run_ar_steps(sampler, cfg, n_ar, use_cache=False, dtype=dtype)
        if history:
            assert mask.all(), "the history must have filled up within the run"
        for k, (a, b) in enumerate(zip(cached, uncached)):
            assert a.dtype == dtype
            torch.testing.assert_close(a, b, atol=atol, rtol=0, msg=f"{dtype}, AR step {k}")


def test_history_changes_the_actions():
    """A cache that silently ignored the history would pass the test above; this one would not."""
    cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=2, cyclic_period=16,
                    num_inference_steps=4)
    torch.manual_seed(0)
    sampler = trained_looking(DiffusionSampler(action_dim=3, config=cfg)).eval()
    B = 2
    obs, noise = torch.randn(B, 2, 32), torch.randn(B, 6, 3)
    chunk_obs = torch.randn(B, 2, 2, 32)
    step = torch.full((B,), 8)
    full = torch.ones(B, 8, dtype=torch.bool)
    a, _ = sampler.sample(obs, torch.randn(B, 8, 3), full, chunk_obs, step, noise=noise)
    b, _ = sampler.sample(obs, torch.randn(B, 8, 3), full, chunk_obs, step, noise=noise)
    assert (a - b).abs().max() > 1e-2
    # ...while an empty slot's content must not matter at all.
    h = torch.randn(B, 8, 3)
    half = full.clone()
    half[:, :4] = False
    h2 = h.clone()
    h2[:, :4] = 100.0
    c, _ = sampler.sample(obs, h, half, chunk_obs, step, noise=noise)
    d, _ = sampler.sample(obs, h2, half, chunk_obs, step, noise=noise)
    torch.testing.assert_close(c, d, atol=1e-6, rtol=0)


def test_optimized_samplers_match_eager_each_with_graphs_of_its_own_compiled_at_the_call(caplog):
    """The compiled, weight-frozen sampler gives the eager sampler's actions over AR steps; in float32 on a CPU
    its linear layers (64 wide and more) run on Inductor's C++ GEMM template (not MKL). Each optimised sampler
    compiles graphs of its own (Dynamo counts its recompile limit per code object: a second sampler sharing the
    first one's would find the limit reached and run eager); ``batch_sizes`` compiles at the call, logged, and a
    shape past the limit warns and runs eager. (One test: each compile takes tens of seconds on CI's CPUs; the
    compiled uncached step is checked in test_modules.py, the bfloat16 one below.)"""
    import logging

    from torch._dynamo.utils import counters

    from cdp.modules import steady_ar_step

    cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=64, n_layers=1, n_heads=4,
                    cyclic_period=16, num_inference_steps=2)
    torch.manual_seed(0)
    sampler = trained_looking(DiffusionSampler(action_dim=3, config=cfg)).eval()
    keys = set(sampler.state_dict())
    eager, _ = run_ar_steps(sampler, cfg, 3, use_cache=True)
    with torch._dynamo.config.patch(recompile_limit=2):  # an AR step's two graphs: the first denoising step, the rest
        sampler.optimize_for_inference()
        counters.clear()
        with torch._inductor.config.patch(fx_graph_cache=False):  # generate the kernels here, not from disk
            (got, _), code = run_and_get_code(run_ar_steps, sampler, cfg, 3, use_cache=True)
        assert counters["stats"]["unique_graphs"] == 2
        # The template's micro-kernels are declared noexcept (GCC otherwise stores every accumulator at every
        # k: 2.5x slower), and only those: the stock template is what other compiles in the process get.
        kernels = micro_gemm_kernels("".join(code))
        assert kernels and all(flag for _, flag in kernels), kernels
        from cdp.inference.kernels import _MICRO_GEMM_SIGNATURE, _micro_gemm_class
        assert _micro_gemm_class().TEMPLATE_KERNEL.count(_MICRO_GEMM_SIGNATURE) == 1
        # The template's kernels: at least one per linear layer 64 wide or more (MKL's path: 0; the action
        # embedding and head, 3 -> 64 and 64 -> 3, keep MKL).
        n_linear = sum(isinstance(m, torch.nn.Linear) and min(m.in_features, m.out_features) >= 64
                       for m in sampler.transformer.modules())
        assert counters["inductor"]["cpp_templated_kernel_counter"] >= n_linear, dict(counters["inductor"])
        assert set(sampler.state_dict()) == keys, "the compiled step must not enter the state dict"
        for k, (a, b) in enumerate(zip(got, eager)):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=0, msg=f"AR step {k}")

        # A second sampler of the class, its own weights, optimised for the actor's batch of 2 at the call.
        small = cfg.replace(d_model=16, n_heads=2)
        torch.manual_seed(1)
        other = trained_looking(DiffusionSampler(action_dim=3, config=small)).eval()
        own = {B: steady_ar_step(other, B)()[0] for B in (2, 3)}
        with caplog.at_level(logging.INFO, logger="cdp"):
            other.optimize_for_inference(batch_sizes=(2,))
        assert (f"compiling the denoising step for batch 2, history 8, 4 cached slots, {torch.get_num_threads()} "
                "thread(s) (2 graph(s))") in caplog.text
        assert "compiled for batch 2 in" in caplog.text
        graphs = counters["stats"]["unique_graphs"]
        assert graphs == 4, "the second sampler ran eager: it shares the first one's recompile limit"
        out, _ = steady_ar_step(other, 2)()  # the actor's call at that shape: no new graph
        assert counters["stats"]["unique_graphs"] == graphs
        torch.testing.assert_close(out, own[2], atol=1e-5, rtol=0)  # its weights, not the first sampler's
        with pytest.warns(UserWarning, match="past Dynamo's recompile"):
            out, _ = steady_ar_step(other, 3)()
        torch.testing.assert_close(out, own[3], atol=1e-5, rtol=0)
        # Dynamo guards on the thread count: a new count (a ParallelEnv's workers starting) compiles every shape
        # again, which cdp says, and counts against the limit.
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(1 if threads > 1 else 2)
            with pytest.warns(UserWarning) as record:
                out, _ = steady_ar_step(other, 2)()
        finally:
            torch.set_num_threads(threads)
        said = [str(w.message) for w in record]
        assert any(f"thread count is {1 if threads > 1 else 2} now" in m and f"compiled at {threads}" in m
                   for m in said), said
        assert any("past Dynamo's recompile" in m for m in said), said
        torch.testing.assert_close(out, own[2], atol=1e-5, rtol=0)
    # Frozen weights go stale in training: train() drops the compiled step, and sampling is eager again.
    sampler.train().eval()
    with torch.no_grad():
        sampler.transformer.action_out.bias.add_(1.0)
    moved, _ = run_ar_steps(sampler, cfg, 1, use_cache=True)
    assert (moved[0] - eager[0]).abs().max() > 1e-3


def test_bfloat16_sampler_tracks_float32():
    """bfloat16 weights: the schedule stays float32 and the actions stay close to float32's.

    At t = 0, 1 - alpha is ~1e-4: in bfloat16 it rounds to 0 and the DDIM step
    divided by it (the actions came out NaN before the fix).
    """
    cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=2, n_heads=4,
                    cyclic_period=16, num_inference_steps=10, prediction_type="sample")
    torch.manual_seed(0)
    sampler = trained_looking(DiffusionSampler(action_dim=3, config=cfg)).eval()
    ref, _ = run_ar_steps(sampler, cfg, 3, use_cache=True)
    low = copy.deepcopy(sampler).to(torch.bfloat16)
    assert low.schedule.alphas_cumprod.dtype == torch.float32
    assert low.transformer.action_out.weight.dtype == torch.bfloat16
    got, _ = run_ar_steps(low, cfg, 3, use_cache=True, dtype=torch.bfloat16)
    for k, (a, b) in enumerate(zip(got, ref)):
        assert a.dtype == torch.bfloat16 and torch.isfinite(a).all(), f"AR step {k}"
        # Rounding these (sensitive, trained-scale) weights to bfloat16 alone moves the actions by ~0.1.
        torch.testing.assert_close(a.float(), b, atol=0.25, rtol=0, msg=f"AR step {k}")


def _float32_looks_slower(monkeypatch):
    """Make ``dtype="auto"`` time the float32 step 50 ms slower than it is (so that it keeps bfloat16)."""
    import time as _time

    from cdp.inference import harness

    real = harness.steady_ar_step

    def steady_ar_step(s, *args, **kwargs):
        run, slow = real(s, *args, **kwargs), s._autocast_dtype is None

        def timed():
            out = run()
            if slow:
                _time.sleep(0.05)
            return out
        return timed

    monkeypatch.setattr(harness, "steady_ar_step", steady_ar_step)


def test_optimize_for_inference_bfloat16_tracks_float32(monkeypatch, caplog):
    """The compiled bfloat16 step gives float32's actions to bfloat16's rounding.

    With ``optimize_for_inference(torch.bfloat16)`` (the one bfloat16 path) the module and all tensors in and
    out stay float32; only the compiled step computes in bfloat16. On a CPU with native bfloat16 its GEMMs are
    autotuned at the call, and the step is reached through ``dtype="auto"`` (both precisions compiled and
    timed; the float32 step made to look slower here, so bfloat16 is kept): one bfloat16 compile, minutes
    on CI's CPUs, covers both. Without native bfloat16 the GEMMs stay on oneDNN and it warns.
    """
    import logging

    from cdp.inference.cpu import native_bf16

    cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=1, n_heads=4,
                    cyclic_period=16, num_inference_steps=3)
    torch.manual_seed(0)
    sampler = trained_looking(DiffusionSampler(action_dim=3, config=cfg)).eval()
    ref, _ = run_ar_steps(sampler, cfg, 2, use_cache=True)
    low = copy.deepcopy(sampler)
    native = native_bf16()
    if native:
        _float32_looks_slower(monkeypatch)
    with warnings.catch_warnings(record=True) as caught, caplog.at_level(logging.INFO, logger="cdp"):
        warnings.simplefilter("always")
        low.optimize_for_inference("auto" if native else torch.bfloat16, threads=None)
    assert any("no native bfloat16" in str(w.message) for w in caught) == (not native)
    if native:
        assert "optimize_for_inference(dtype='auto'): bfloat16 chosen" in caplog.text, caplog.text
    assert low.compute_dtype == torch.bfloat16
    dtype = torch.float32
    assert all(p.dtype == torch.float32 for p in low.parameters())
    with pytest.raises(ValueError, match="dtype must be float32, bfloat16, float16 or 'auto', got torch.int8"):
        copy.deepcopy(sampler).optimize_for_inference(torch.int8)
    got, _ = run_ar_steps(low, cfg, 2, use_cache=True, dtype=dtype)
    for k, (a, b) in enumerate(zip(got, ref)):
        assert a.dtype == dtype and torch.isfinite(a).all()
        # Issue 37 asks 3e-2 of float32's actions: 0.018-0.026 here (AMD EPYC; eager bfloat16 is 0.025-0.033
        # off). The bound keeps a margin because the kernels are autotuned by timing at the call, so which
        # GEMMs (and so which roundings) run can change from run to run and CPU to CPU; a wrong graph would
        # be ~1 off, and exact float32 (bfloat16 silently not applied) < 1e-5.
        err = (a.float() - b).abs().max().item()
        assert 1e-4 < err < 5e-2, f"AR step {k}: {err}"


def test_float16_follows_the_cpus_float16_not_its_bfloat16(monkeypatch):
    """A CPU with native bfloat16 but not float16 (Zen 4: AVX-512 BF16, no AVX-512 FP16) is warned off float16,
    and one with native float16 is not. (No batch sizes: nothing compiles at the call.)"""
    from cdp.inference import cpu

    cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=1, cyclic_period=16,
                    num_inference_steps=2)
    monkeypatch.setattr(cpu, "native_bf16", lambda: True)
    for fp16, warned in ((False, True), (True, False)):
        monkeypatch.setattr(cpu, "native_fp16", lambda: fp16)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            DiffusionSampler(action_dim=3, config=cfg).optimize_for_inference(torch.float16, threads=None)
        assert any("no native float16" in str(w.message) for w in caught) == warned, [str(w.message) for w in caught]


def test_native_bfloat16_follows_the_kernels_caps(monkeypatch):
    """An AVX-512 BF16 CPU whose kernels are capped below it (``ATEN_CPU_CAPABILITY=avx2``, or oneDNN's
    ``ONEDNN_MAX_CPU_ISA`` below AVX512_CORE_BF16) runs bfloat16 as an AVX2-only CPU does, emulated, and
    ``optimize_for_inference`` says why; AVX-NE-CONVERT counts at AVX2. In a fresh process torch reports the
    environment's cap, which ``native_bf16`` reads."""
    from cdp.inference import cpu as diffusion

    def native(capability, onednn=None, units=(True, False)):
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
        monkeypatch.setattr(diffusion, "bf16_units", lambda: units)
        if onednn is None:
            monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
        else:
            monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", onednn)
        return diffusion.native_bf16.__wrapped__()

    assert native("AVX512") and native("AVX512", "avx512_core_amx") and native("AVX512", "ALL")
    assert native("AVX512", "A_LEVEL_NOT_KNOWN_YET")  # not taken for a cap
    assert not native("AVX2") and not native("DEFAULT") and not native("AVX512", "AVX512_CORE_VNNI")
    assert not native("AVX512", units=(False, False))
    assert native("AVX2", units=(False, True)) and not native("AVX2", "AVX2_VNNI", units=(False, True))

    cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=1, cyclic_period=16,
                    num_inference_steps=2)
    monkeypatch.setattr(diffusion, "native_bf16", lambda: False)
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    monkeypatch.delenv("MKL_ENABLE_INSTRUCTIONS", raising=False)
    for units, why in (((True, False), "this CPU has native bfloat16 but this process's kernels are capped below "
                        "it (ATEN_CPU_CAPABILITY=avx2)"), ((False, False), "this CPU has no native bfloat16 (no ")):
        monkeypatch.setattr(diffusion, "bf16_units", lambda: units)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")  # no batch sizes: nothing compiles at the call
            DiffusionSampler(action_dim=3, config=cfg).optimize_for_inference(torch.bfloat16, threads=None)
        assert any(why in str(w.message) for w in caught), [str(w.message) for w in caught]

    code = ("import torch; from cdp.inference.cpu import native_bf16; "
            "print(torch.backends.cpu.get_cpu_capability(), native_bf16())")
    env = {**os.environ, "ATEN_CPU_CAPABILITY": "default"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.split() == ["DEFAULT", "False"], out


def test_optimize_for_inference_auto_is_float32_alone_without_native_bfloat16(monkeypatch, caplog):
    """``dtype="auto"`` where the CPU has no native bfloat16: float32 alone is compiled, and exact. (Where it has,
    both are compiled and timed: the bfloat16 test above.)"""
    import logging

    from cdp.inference import cpu

    cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=1, n_heads=4,
                    cyclic_period=16, num_inference_steps=3)
    torch.manual_seed(0)
    sampler = trained_looking(DiffusionSampler(action_dim=3, config=cfg)).eval()
    ref, _ = run_ar_steps(sampler, cfg, 2, use_cache=True)
    monkeypatch.setattr(cpu, "native_bf16", lambda: False)
    _float32_looks_slower(monkeypatch)  # even so: bfloat16 is not tried
    with caplog.at_level(logging.INFO, logger="cdp"):
        sampler.optimize_for_inference("auto", threads=None)
    assert "float32, as this cpu has no native bfloat16" in caplog.text
    assert "bfloat16 chosen" not in caplog.text
    assert sampler.compute_dtype == torch.float32 and sampler._compiled is not None
    got, _ = run_ar_steps(sampler, cfg, 2, use_cache=True)
    for k, (a, b) in enumerate(zip(got, ref)):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0, msg=f"AR step {k}")
    with pytest.raises(ValueError, match="float16 or 'auto', got 'fast'"):
        sampler.optimize_for_inference("fast")


def test_threads_are_chosen_by_measurement_quiet_and_under_load_fewest_within_ten_percent():
    """choose_threads times the step at 1, 2, ... threads, quiet and with a core busy, and takes the fewest
    within 10 % of the fastest by the slower of the two;
    optimize_for_inference sets torch's thread count from it (or as asked) and leaves it with threads=None."""
    import time as _time
    from cdp.modules import choose_threads
    before = torch.get_num_threads()

    import contextlib

    import subprocess as _subprocess

    from cdp.inference import cpu, harness
    loaded = []  # set while choose_threads times under its busy core (a stand-in: sleeps feel no load)

    @contextlib.contextmanager
    def busy_core():
        loaded.append(True)
        yield
        loaded.pop()

    def step_taking(ms_by_threads, busy=None):
        return lambda: _time.sleep((busy if loaded and busy else ms_by_threads)[torch.get_num_threads()] / 1e3)

    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(harness, "busy_core", busy_core)
            assert choose_threads(step_taking({1: 20, 2: 19}), most=2) == 1, "a second thread within 10 %: one"
            assert choose_threads(step_taking({1: 20, 2: 8}), most=2) == 2, "a second thread 2.5x faster: two"
            assert choose_threads(step_taking({1: 20, 2: 8, 3: 30}), most=3) == 2  # candidates 1, 2, 3
            # Faster quiet, 5x slower with a core busy: the slower of the two ranks a count.
            slow_loaded = step_taking({1: 20, 2: 12}, busy={1: 21, 2: 60})
            assert choose_threads(slow_loaded, most=2) == 1
            assert choose_threads(slow_loaded, most=2, load=False) == 2, "quiet only"
            mp.setattr(harness, "busy_core", lambda: _subprocess.Popen(["/nonexistent/python"]))
            assert choose_threads(slow_loaded, most=2) == 2, "no process to start: quiet only, not an error"
            assert not loaded
        assert torch.get_num_threads() == before, "choose_threads leaves the count as it found it"
        with harness.busy_core() as spinner:  # the real one: a process running, gone on exit
            assert spinner.poll() is None
        assert spinner.poll() is not None
        # The default ceiling is the usable cores, not the count a first call set: a second call can choose more.
        torch.set_num_threads(1)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(cpu, "usable_cores", lambda: 4)
            mp.setattr(harness, "busy_core", busy_core)
            assert choose_threads(step_taking({1: 30, 2: 20, 4: 8})) == 4
            mp.setattr(cpu, "usable_cores", lambda: 1)
            assert choose_threads(lambda: pytest.fail("one core: nothing to time")) == 1
        torch.set_num_threads(before)
        cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=2, cyclic_period=16,
                        num_inference_steps=2)
        sampler = DiffusionSampler(action_dim=3, config=cfg).eval()
        torch.set_num_threads(2)
        sampler.optimize_for_inference(threads=None)
        assert torch.get_num_threads() == 2
        sampler.optimize_for_inference(threads=1)
        assert torch.get_num_threads() == 1
        torch.set_num_threads(2)
        sampler.optimize_for_inference()  # "auto": measured, one of the candidates
        assert torch.get_num_threads() in (1, 2)
        with pytest.raises(ValueError, match="threads must be 'auto', None or a count >= 1, got 'fast'"):
            sampler.optimize_for_inference(threads="fast")
    finally:
        torch.set_num_threads(before)


def test_transformer_weights_are_stored_in_out_and_keep_it_through_copies_loads_and_training():
    """The AR step's GEMMs read W.t() contiguous (MKL's fast path at a few rows); copies, checkpoints,
    dtype casts and optimiser steps must keep that layout, and the values are nn.Linear's."""
    cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=32, n_layers=2, n_heads=4,
                    cyclic_period=16, num_inference_steps=3)

    def linears(sampler):
        return [m for m in sampler.transformer.modules() if isinstance(m, torch.nn.Linear)]

    def stored_in_out(sampler):
        return all(m.weight.t().is_contiguous() and not m.weight.is_contiguous() for m in linears(sampler))

    torch.manual_seed(0)
    sampler = DiffusionSampler(action_dim=3, config=cfg)
    assert len(linears(sampler)) > 10 and stored_in_out(sampler)
    fresh = DiffusionSampler(action_dim=3, config=cfg)
    fresh.load_state_dict(sampler.state_dict())
    assert stored_in_out(fresh) and all(torch.equal(a, b) for a, b in zip(fresh.parameters(), sampler.parameters()))
    assert stored_in_out(copy.deepcopy(sampler)) and stored_in_out(copy.deepcopy(sampler).to(torch.float64))
    opt = torch.optim.AdamW(sampler.parameters(), lr=1e-3)
    B, L, D = 4, cfg.history, cfg.d_model
    for _ in range(2):
        opt.zero_grad()
        sampler.loss(torch.randn(B, cfg.horizon, 3), torch.randn(B, 2, D), torch.randn(B, L, 3),
                     torch.ones(B, L, dtype=torch.bool), torch.randn(B, cfg.n_chunks, 2, D),
                     torch.randint(0, 100, (B,))).backward()
        assert all(m.weight.grad.stride() == m.weight.stride() for m in linears(sampler))
        opt.step()
    assert stored_in_out(sampler)
    assert not torch.equal(sampler.transformer.action_out.weight, fresh.transformer.action_out.weight)
