"""int8 layers (W8A8) for the deployed AR step: the layer, the compiled step, the export, the refusals."""
import json
import logging
import subprocess
import sys

import pytest
import torch

from cdp import CausalDiffusionPolicy, export_policy
from cdp.cli import main
from cdp.export import _int8_copy
from cdp.inference import compile as compile_
from cdp.inference.quant import Int8Linear, check_int8, quantize_int8
from test_export import OBS, RUN_WITHOUT_CDP, actor_actions, make_policy

# Stated tolerance of int8 against float32 on the test model below (normalised units, over 5 AR steps; the
# actions span [-1, 1]): 8-bit rounding of weights and activations (about 0.4 % of each row's range) through
# 2 layers and 4 denoising steps, on random weights of a trained scale, measured 0.14 max and 0.043 RMS.
# On trained checkpoints it is smaller: benchmarks/results/int8_accuracy_*.md.
TOLERANCE, RMS_TOLERANCE = 0.2, 0.06
_INT_MM = torch._int_mm


def saturating(a, b):
    """What an x86 CPU without VNNI computes: int8 pairs summed in saturating int16 (here, the sum clamped)."""
    return _INT_MM(a, b).clamp(-2 ** 15, 2 ** 15 - 1)


def test_the_int8_layer_is_its_unfused_reference_exactly_and_near_the_float32_layer():
    torch.manual_seed(0)
    linear = torch.nn.Linear(96, 80)
    q = Int8Linear.from_linear(linear)
    assert q.weight.dtype == torch.int8 and q.weight.shape == (96, 80) and q.scale.shape == (80,)
    x = torch.randn(3, 7, 96) * 4                                            # rows of different ranges
    x[0, 0] *= 100
    torch.testing.assert_close(q(x), q.reference(x), atol=0, rtol=0)  # int32 sums = float64 sums, bit for bit
    # Within 8-bit rounding of the float32 layer: per row, ~|x|max * |w|max * sqrt(in) / 127 at most.
    err = (q(x) - linear(x)).abs().amax(-1)
    bound = x.abs().amax(-1) * linear.weight.abs().max() * 96 ** 0.5 / 127
    assert (err < bound).all() and (err > 0).any()
    # The int8 copy: every wide linear layer swapped, the narrow action embedding and head kept, the source unchanged.
    policy = make_policy(d_model=64, n_heads=4)
    net = quantize_int8(policy.sampler.transformer)
    kinds = {type(m).__name__ for m in net.modules()}
    assert "Int8Linear" in kinds and not any(isinstance(m, torch.nn.Linear) and min(m.in_features, m.out_features)
                                             >= 64 for m in net.modules())
    assert isinstance(net.action_in, torch.nn.Linear) and isinstance(net.action_out, torch.nn.Linear)
    assert all(p.dtype == torch.float32 for p in policy.parameters())
    with pytest.raises(ValueError, match=r"no linear layer is 64 wide or more both ways \(widths \[\(3, 32\)"):
        quantize_int8(make_policy().sampler.transformer)  # width 32: nothing to quantise, refused, not float32


def test_the_compiled_int8_step_equals_its_eager_reference_and_stays_near_float32(caplog):
    """optimize_for_inference(weights="int8"): actions within TOLERANCE of float32's, equal (to float32 rounding)
    to the same int8 layers run eagerly; the policy's state dict untouched; a later float32 call undoes it."""
    policy = make_policy(d_model=64, n_heads=4)
    obs = torch.randn(20, 1, 2, OBS, generator=torch.Generator().manual_seed(5))
    float32 = actor_actions(policy, obs, resets=[0])
    reference = actor_actions(_int8_copy(policy).eval(), obs, resets=[0])   # eager, the same int8 layers
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    with caplog.at_level(logging.INFO, logger="cdp"):
        policy.optimize_for_inference(weights="int8", threads=1, batch_sizes=(1,))
    assert policy.sampler.quantized and "compiled for batch 1" in caplog.text
    int8 = actor_actions(policy, obs, resets=[0])
    torch.testing.assert_close(int8, reference, atol=1e-5, rtol=0)
    span = torch.tensor([4.0, 3.0, 2.5])  # the normaliser's action range (make_policy)
    normalised = ((int8 - float32) * 2 / span).abs()
    assert 0 < normalised.max() < TOLERANCE and normalised.pow(2).mean().sqrt() < RMS_TOLERANCE, normalised.max()
    assert set(policy.state_dict()) == set(state)
    assert all(torch.equal(v, state[k]) for k, v in policy.state_dict().items())
    policy.optimize_for_inference(threads=1)  # float32 again: the int8 graphs are not kept
    assert not policy.sampler.quantized
    torch.testing.assert_close(actor_actions(policy, obs, resets=[0]), float32, atol=1e-5, rtol=0)


def test_an_int8_export_acts_in_a_fresh_process_without_cdp_and_is_refused_where_int8_saturates(tmp_path,
                                                                                              monkeypatch):
    policy = make_policy(d_model=64, n_heads=4)
    policy.save(tmp_path / "policy.pt")
    assert main(["export", "--checkpoint", str(tmp_path / "policy.pt"), "--out", str(tmp_path / "exported"),
                 "--weights", "int8"]) == 0
    meta = json.loads((tmp_path / "exported" / "export.json").read_text())
    assert meta["weights"] == "int8"
    program = torch.export.load(tmp_path / "exported" / "ar_step.pt2")
    int8 = [n for n, t in program.state_dict.items() if t.dtype == torch.int8]
    wide_float = {n for n, t in program.state_dict.items() if t.dtype == torch.float32 and t.dim() == 2
                  and min(t.shape) >= 64}
    assert int8 and wide_float == {"sampler.transformer.temporal_embedding"}, wide_float  # a table, not a layer
    obs = torch.randn(14, 1, 2, OBS, generator=torch.Generator().manual_seed(3)) * 2
    torch.save((obs, [0]), tmp_path / "obs.pt")
    run = subprocess.run([sys.executable, "-c", RUN_WITHOUT_CDP, str(tmp_path / "exported"), str(tmp_path / "obs.pt"),
                          str(tmp_path / "actions.pt")], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "modules: []" in run.stdout
    got = torch.load(tmp_path / "actions.pt")
    loaded = CausalDiffusionPolicy.load(tmp_path / "policy.pt").eval()
    torch.testing.assert_close(got, actor_actions(_int8_copy(loaded).eval(), obs, [0]), atol=1e-5, rtol=0)
    assert (got - actor_actions(loaded, obs, [0])).abs().max() > 0  # int8, not float32 under another name
    # On a robot computer whose int8 matmul saturates, the runtime refuses the package instead of acting wrongly.
    sys.path.insert(0, str(tmp_path / "exported"))
    try:
        from cdp.runtime import ExportedPolicy

        monkeypatch.setattr(torch, "_int_mm", saturating)
        with pytest.raises(RuntimeError, match="runs int8 layers, and this CPU's int8 matmul is not exact"):
            ExportedPolicy(tmp_path / "exported")
    finally:
        sys.path.remove(str(tmp_path / "exported"))


def test_int8_is_refused_in_one_line_where_the_backend_is_missing_or_inexact(monkeypatch, tmp_path, capsys, caplog):
    policy = make_policy(d_model=64, n_heads=4)
    with pytest.raises(ValueError, match="int8 layers are for CPU deployment, and this policy is on meta"):
        check_int8("meta")
    with pytest.raises(ValueError, match="does not combine with dtype=torch.bfloat16"):
        policy.optimize_for_inference(torch.bfloat16, weights="int8")
    with pytest.raises(ValueError, match="weights must be 'float32', 'int8' or 'auto', got 'int4'"):
        policy.optimize_for_inference(weights="int4")

    def missing(*args):
        raise RuntimeError("_int_mm: no kernel for the CPU backend\n(a long C++ trace)")

    monkeypatch.setattr(torch, "_int_mm", missing)
    with pytest.raises(ValueError, match=r"has no int8 matmul on the CPU \(torch._int_mm: _int_mm: no kernel for "
                                         r"the CPU backend\); use float32"):
        policy.optimize_for_inference(weights="int8")
    assert policy.sampler._compiled is None  # refused before anything was compiled
    policy.save(tmp_path / "policy.pt")
    code = main(["export", "--checkpoint", str(tmp_path / "policy.pt"), "--out", str(tmp_path / "x"),
                 "--weights", "int8"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "--weights int8" in err and "no int8 matmul" in err, err
    assert not (tmp_path / "x").exists()

    # An x86 CPU without VNNI sums int8 pairs in saturating int16: the product is wrong, so int8 is refused
    # (and the exported runtime refuses an int8 package there); weights="auto" falls back to float32.
    monkeypatch.setattr(torch, "_int_mm", saturating)
    with pytest.raises(ValueError, match=r"int8 matmul is not exact \(off by \d+ on a probe"):
        policy.optimize_for_inference(weights="int8")
    with caplog.at_level(logging.INFO, logger="cdp"):
        policy.optimize_for_inference(weights="auto", threads=1)
    assert not policy.sampler.quantized and "weights='auto'): float32, as this CPU's int8 matmul" in caplog.text


@pytest.mark.parametrize("ms, chosen", [({None: 10.0, "int8": 8.5}, True), ({None: 10.0, "int8": 9.5}, False)])
def test_weights_auto_keeps_int8_only_where_it_measured_10_percent_faster(monkeypatch, caplog, ms, chosen):
    """The choice, with the timing stubbed (the compiles it would time are what the tests above check)."""
    monkeypatch.setattr(compile_.harness, "steady_ar_step", lambda *a, **k: lambda: None)
    monkeypatch.setattr(compile_, "_interleaved", lambda sampler, optimised, runs: ms)
    policy = make_policy(d_model=64, n_heads=4)
    with caplog.at_level(logging.INFO, logger="cdp"):
        policy.optimize_for_inference(weights="auto", threads=1)
    assert policy.sampler.quantized == chosen
    assert f"{'int8' if chosen else 'float32'} chosen; AR step at batch 1: float32 10.0 ms" in caplog.text
