"""Every fast inference path against the reference (plain eager fp32): same outputs within tolerance.

No timing assertions: speed is measured by `companion bench`, never asserted here.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from companion.config import EnhancerConfig, load_config
from companion.enhance import LearnedEnhancer, fast
from companion.enhance.models import LiteFill, PaperDepth, PaperStereo
from companion.frame import DepthFrame, Intrinsics, Mount

CPU = torch.device("cpu")
H, W = 90, 160          # small frames keep the tests fast; the algebra does not depend on size


def with_bn_stats(model: nn.Module, seed: int = 0) -> nn.Module:
    """Non-trivial batch-norm statistics, so that folding has something to fold."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.copy_(torch.rand(m.num_features, generator=g) * 0.6 - 0.3)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) * 2.0 + 0.3)
                m.weight.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.bias.copy_(torch.rand(m.num_features, generator=g) * 0.4 - 0.2)
    return model.eval()


def make(arch: str) -> nn.Module:
    torch.manual_seed(3)
    return with_bn_stats({"paper-depth": PaperDepth, "paper-stereo": PaperStereo, "ours": LiteFill}[arch]())


def inputs_for(arch: str, seed: int = 7):
    d, left, right = fast.check_frame(H, W, seed)
    return fast.model_inputs(arch, d, left, right)


def raw(outputs):
    return outputs if isinstance(outputs, tuple) else (outputs,)


@pytest.mark.parametrize("arch", ["paper-depth", "paper-stereo"])
def test_fold_batchnorm_is_the_same_function(arch):
    model = make(arch)
    folded = fast.fold_batchnorm(model)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules()), "the original is left untouched"
    x = inputs_for(arch)
    with torch.inference_mode():
        for a, b in zip(raw(model(*x)), raw(folded(*x))):
            assert torch.allclose(a, b, atol=2e-6, rtol=1e-5)


def test_fold_handles_conv_without_bias_and_leaves_other_layers():
    torch.manual_seed(0)
    seq = nn.Sequential(nn.Conv2d(2, 4, 3, padding=1, bias=False), nn.BatchNorm2d(4), nn.ReLU(),
                        nn.Conv2d(4, 3, 1), nn.Sigmoid())
    with_bn_stats(seq)
    model = nn.Sequential(seq).eval()
    folded = fast.fold_batchnorm(model)
    kinds = [type(m) for m in folded[0]]
    assert kinds == [nn.Conv2d, nn.ReLU, nn.Conv2d, nn.Sigmoid]
    x = torch.randn(1, 2, 12, 17)
    with torch.no_grad():
        assert torch.allclose(model(x), folded(x), atol=1e-6)


@pytest.mark.parametrize("arch", ["paper-depth", "paper-stereo", "ours"])
def test_folded_backend_matches_eager_outputs(arch):
    model = make(arch)
    x = inputs_for(arch)
    eager = fast.build_backend("eager", arch, model, CPU)
    folded = fast.build_backend("folded", arch, model, CPU)
    for a, b in zip(raw(eager(*x)), raw(folded(*x))):
        assert a.dtype == torch.float32 and b.dtype == torch.float32
        assert a.shape == b.shape
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4)
    assert fast.max_error_cm(fast.depth_of(arch, eager(*x), x), fast.depth_of(arch, folded(*x), x)) < 0.01


def test_fused_conv_equals_conv_then_activation():
    torch.manual_seed(1)
    conv = nn.Conv2d(8, 16, 3, padding=1).eval()
    x = torch.randn(1, 8, 20, 33)
    for act, ref_fn in (("relu", torch.relu), ("sigmoid", torch.sigmoid)):
        with torch.inference_mode():
            got = fast.FusedConv(conv, act)(x)
            ref = ref_fn(conv(x))
        assert torch.allclose(got, ref, atol=1e-5)


@pytest.mark.skipif(not fast.cpu_has_bf16(), reason="bf16 'mixed' is only offered on CPUs with AMX / AVX-512 BF16")
@pytest.mark.parametrize("arch", ["paper-depth", "paper-stereo"])
def test_mixed_backend_keeps_float32_at_the_ends(arch):
    model = make(arch)
    x = inputs_for(arch)
    mixed = fast.build_backend("mixed", arch, model, CPU)
    convs = [m for m in mixed.module.modules() if isinstance(m, (nn.Conv2d, fast.FusedConv))]
    dtype = [m.weight.dtype for m in convs]
    assert dtype[-1] == torch.float32, "the output convolution runs in float32"
    assert torch.bfloat16 in dtype, "hidden layers run in bf16"
    out = mixed(*x)
    assert out.dtype == torch.float32
    err = fast.max_error_cm(fast.depth_of(arch, fast.build_backend("eager", arch, model, CPU)(*x), x),
                            fast.depth_of(arch, out, x))
    assert err < 5.0, "same function up to bf16 rounding of the hidden activations"


def test_mixed_is_not_offered_for_litefill():
    assert "mixed" not in fast.candidates("ours", CPU)
    with pytest.raises(ValueError, match="mixed"):
        fast.build_backend("mixed", "ours", make("ours"), CPU)


@pytest.mark.parametrize("arch", ["paper-depth", "paper-stereo", "ours"])
def test_accelerate_picks_an_accurate_backend(arch):
    model = make(arch)
    chosen = fast.accelerate(arch, model, CPU, repeats=1, size=(H, W))
    tried = chosen.report["tried"]
    assert chosen.name in tried and tried[chosen.name]["ok"]
    assert tried[chosen.name]["max_error_cm"] <= fast.TOLERANCE_CM
    assert "eager" in tried
    # and it really is that accurate on other frames than the one it was chosen on
    eager = fast.build_backend("eager", arch, model, CPU)
    for seed in (11, 12):
        x = inputs_for(arch, seed)
        assert fast.max_error_cm(fast.depth_of(arch, eager(*x), x), fast.depth_of(arch, chosen(*x), x)) \
            <= fast.TOLERANCE_CM


def test_accelerate_refuses_an_inaccurate_backend(monkeypatch):
    """With a tolerance tighter than bf16 can meet, 'mixed' is never chosen, even when asked for."""
    model = make("paper-depth")
    monkeypatch.setattr(fast, "TOLERANCE_CM", 0.01)
    chosen = fast.accelerate("paper-depth", model, CPU, repeats=1, size=(H, W))
    assert chosen.name != "mixed"
    assert chosen.report["tried"][chosen.name]["max_error_cm"] <= 0.01
    if "mixed" in chosen.report["tried"]:
        assert chosen.report["tried"]["mixed"]["ok"] is False
        forced = fast.accelerate("paper-depth", model, CPU, prefer="mixed", repeats=1, size=(H, W))
        assert forced.name == "eager"


def test_prefer_forces_a_backend():
    chosen = fast.accelerate("paper-depth", make("paper-depth"), CPU, prefer="folded", repeats=1, size=(H, W))
    assert chosen.name == "folded"


def frame_of(depth, left, right):
    intr = Intrinsics(fx=W * 0.7, fy=W * 0.7, cx=(W - 1) / 2, cy=(H - 1) / 2, width=W, height=H)
    return DepthFrame(1.0, depth, intr, Mount(), "test", 1, left, right)


@pytest.mark.parametrize("arch", ["paper-depth", "paper-stereo", "ours"])
def test_enhancer_output_same_with_every_backend(arch):
    """The whole enhance() (inputs, model, confidence, threshold) agrees between 'eager' and 'auto'."""
    model = make(arch)
    ref = LearnedEnhancer(arch, EnhancerConfig(device="cpu", backend="eager"), model=model)
    auto = LearnedEnhancer(arch, EnhancerConfig(device="cpu", backend="auto"), model=model)
    assert ref.backend.name == "eager"
    d, left, right = fast.check_frame(H, W, 21)
    a = ref.enhance(frame_of(d, left, right))
    b = auto.enhance(frame_of(d, left, right))
    fa, fb = np.isfinite(a.depth_m), np.isfinite(b.depth_m)
    # a pixel may flip across confidence_min only if its confidence sits on it; everything else agrees
    both = fa & fb
    assert (fa != fb).mean() < 0.001
    assert np.all(np.isinf(a.depth_m) == np.isinf(b.depth_m))
    if both.any():
        assert np.max(np.abs(a.depth_m[both] - b.depth_m[both])) * 100 <= fast.TOLERANCE_CM


def test_config_backend_key():
    cfg = load_config(None, {"enhancer.backend": "folded"})
    assert cfg.enhancer.backend == "folded"
    from companion.errors import ConfigError
    with pytest.raises(ConfigError):
        load_config(None, {"enhancer.backend": "fast"})


def test_max_error_cm_counts_finiteness_disagreement():
    a = np.array([1.0, 2.0, np.nan], np.float32)
    assert fast.max_error_cm(a, a + np.float32(0.005)) == pytest.approx(0.5, abs=1e-3)
    assert fast.max_error_cm(a, np.array([1.0, np.nan, np.nan], np.float32)) == float("inf")


def test_cpu_info_is_read():
    name, flags = fast.cpu_info()
    assert isinstance(name, str) and name
    assert fast.cpu_has_bf16() == ("amx_bf16" in flags or "avx512_bf16" in flags)
