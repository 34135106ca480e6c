"""cdp.inference's patches of torch internals: each applies to the torch installed, and one that no longer does
is named, with the torch it was written for, instead of silently dropping the speed it bought."""
import warnings

import torch

from cdp import CDPConfig
from cdp.inference import PATCHES, kernels, stale_patches


def test_every_patch_applies_to_the_installed_torch():
    # When this fails after a torch upgrade, the message says which patch no longer matches and what it costs:
    # rewrite it for the new torch (and its written_against), or pin torch back.
    assert stale_patches() == {}, stale_patches()
    assert {p.name for p in PATCHES} == {"autotuning hook", "noexcept micro-GEMM", "identity guards"}
    assert all(p.written_against == "2.13.0" for p in PATCHES)


def test_a_patch_that_no_longer_matches_is_named_and_skipped(monkeypatch):
    from cdp.modules import DiffusionSampler

    # A torch whose micro-kernel template changed: the signature the patch rewrites is not found.
    monkeypatch.setattr(kernels, "_MICRO_GEMM_SIGNATURE", "    int64_t ldc_renamed\n) {")
    kernels._micro_gemm_texts.cache_clear()
    kernels.warn_stale_patches.cache_clear()
    try:
        stale = stale_patches()
        assert list(stale) == ["noexcept micro-GEMM"]
        assert f"written against torch 2.13.0, and in torch {torch.__version__}" in stale["noexcept micro-GEMM"]
        assert "1.3-1.5x slower" in stale["noexcept micro-GEMM"]
        template = kernels._micro_gemm_class().TEMPLATE_KERNEL
        with kernels.cpp_gemm_template(False):  # the patch steps aside: the template is the stock one
            assert kernels._micro_gemm_class().TEMPLATE_KERNEL is template
        cfg = CDPConfig(history=8, chunk=4, n_valid=4, n_redundant=2, d_model=16, n_layers=1, n_heads=2,
                        cyclic_period=16, num_inference_steps=2)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            DiffusionSampler(3, cfg).optimize_for_inference(threads=None)  # no batch sizes: nothing compiles
            DiffusionSampler(3, cfg).optimize_for_inference(threads=None)
        said = [str(w.message) for w in caught if "noexcept micro-GEMM" in str(w.message)]
        assert len(said) == 1, "once a process, not at every call"
        assert "does not apply" in said[0] and "pin torch" in said[0]
    finally:
        kernels._micro_gemm_texts.cache_clear()
        kernels.warn_stale_patches.cache_clear()


def test_the_patched_template_is_noexcept_only_inside_the_block():
    gemm = kernels._micro_gemm_class()
    stock = gemm.TEMPLATE_KERNEL
    with kernels.cpp_gemm_template(True):
        assert "noexcept {" in gemm.TEMPLATE_KERNEL and gemm.TEMPLATE_KERNEL != stock
    assert gemm.TEMPLATE_KERNEL is stock
