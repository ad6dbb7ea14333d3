"""Enhancers: the interface, unknown depth kept explicit, the classical baselines, the networks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from companion.config import EnhancerConfig
from companion.enhance import LearnedEnhancer, enhancer_names, make_enhancer, pick_device
from companion.enhance.classical import normalized_fill
from companion.enhance.models import LiteFill, PaperDepth, PaperStereo, paper_denormalise, paper_normalise
from companion.errors import ConfigError
from companion.frame import DepthFrame, Intrinsics

INTR = Intrinsics(fx=100.0, fy=100.0, cx=31.5, cy=23.5, width=64, height=48, baseline_m=0.12)


def textured_pair(depth_m: float, rng: np.random.Generator, h: int = 48, w: int = 64):
    """A fronto-parallel textured plane: right = left shifted by the exact disparity fx B / Z."""
    d_px = INTR.fx * INTR.baseline_m / depth_m
    tex = rng.integers(0, 256, (h, w + 40)).astype(np.float32)
    import cv2
    tex = cv2.GaussianBlur(tex, (3, 3), 0.8)
    left = tex[:, 20:20 + w]
    xs = np.arange(w, dtype=np.float32)[None, :].repeat(h, 0) + 20 + np.float32(d_px)
    ys = np.arange(h, dtype=np.float32)[:, None].repeat(w, 1)
    right = cv2.remap(tex, xs, ys, cv2.INTER_LINEAR)
    return np.clip(left, 0, 255).astype(np.uint8), np.clip(right, 0, 255).astype(np.uint8)


def frame_of(depth: np.ndarray, t_s: float = 0.0, left=None, right=None) -> DepthFrame:
    h, w = depth.shape
    k = INTR if (h, w) == (48, 64) else Intrinsics(100.0, 100.0, w / 2 - 0.5, h / 2 - 0.5, w, h, 0.12)
    return DepthFrame(t_s=t_s, depth_m=depth.astype(np.float32), intrinsics=k, left_grey=left, right_grey=right)


def test_names_and_unknown_name():
    names = enhancer_names()
    for n in ("none", "default", "fill-guided", "temporal", "photometric", "consensus", "paper-depth", "paper-stereo",
              "ours"):
        assert n in names
    with pytest.raises(ConfigError, match="enhancer.name"):
        make_enhancer("magic", EnhancerConfig())


@pytest.mark.parametrize("name", ["none", "fill-guided", "temporal", "consensus"])
def test_classical_keeps_shape_dtype_and_infinities(name):
    rng = np.random.default_rng(1)
    depth = np.full((48, 64), 3.0, np.float32) + rng.normal(0, 0.01, (48, 64)).astype(np.float32)
    depth[10:14, 10:14] = np.nan
    depth[0, 0] = -np.inf
    depth[0, 1] = np.inf
    out = make_enhancer(name, EnhancerConfig()).enhance(frame_of(depth, left=np.full((48, 64), 90, np.uint8)))
    assert out.depth_m.shape == (48, 64) and out.depth_m.dtype == np.float32
    assert out.depth_m[0, 0] == -np.inf and out.depth_m[0, 1] == np.inf
    if name != "none":
        assert out.confidence is not None and out.confidence.dtype == np.float32
        low = out.confidence < EnhancerConfig().confidence_min
        assert np.all(np.isnan(out.depth_m[low]))


def test_fill_guided_fills_small_holes_and_leaves_unsupported_ones_unknown():
    depth = np.full((48, 64), 2.0, np.float32)
    depth[20:23, 30:33] = np.nan          # small hole inside a plane: fillable
    depth[:, 48:] = np.nan                # a 16-column band with nothing near its right edge
    out = make_enhancer("fill-guided", EnhancerConfig()).enhance(frame_of(depth, left=np.full((48, 64), 80, np.uint8)))
    assert np.allclose(out.depth_m[20:23, 30:33], 2.0, rtol=0.02)
    assert np.all(np.isnan(out.depth_m[:, 62:]))        # 14+ px from any measurement: no support


def test_normalized_fill_mean_of_neighbours():
    q = np.zeros((9, 9), np.float32)
    m = np.zeros((9, 9), bool)
    q[4, 3], q[4, 5] = 0.2, 0.4
    m[4, 3] = m[4, 5] = True
    filled, conf = normalized_fill(q, m, sizes=(5,), weights=(1.0,))
    # 2 of 25 pixels valid = 8 % < 10 %: not filled at this window
    assert conf[4, 4] == 0
    q[3, 4], m[3, 4] = 0.3, True
    filled, conf = normalized_fill(q, m, sizes=(5,), weights=(1.0,))
    assert filled[4, 4] == pytest.approx(0.3, abs=1e-6) and conf[4, 4] == pytest.approx(min(1.0, 0.12 / 0.25))


def test_temporal_averages_static_noise_and_follows_a_new_obstacle_at_once():
    rng = np.random.default_rng(2)
    enh = make_enhancer("temporal", EnhancerConfig(temporal_frames=5))
    errs = []
    for i in range(6):
        noisy = (4.0 * (1 + rng.normal(0, 0.01, (48, 64)))).astype(np.float32)
        out = enh.enhance(frame_of(noisy, t_s=i / 30))
        errs.append(np.nanstd(out.depth_m))
    assert errs[-1] < 0.7 * errs[0]
    hole = np.full((48, 64), np.nan, np.float32)
    held = enh.enhance(frame_of(hole, t_s=6 / 30))
    assert np.allclose(held.depth_m, 4.0, rtol=0.03)        # a hole keeps the recent estimate
    near = np.full((48, 64), 1.0, np.float32)
    out = enh.enhance(frame_of(near, t_s=7 / 30))
    assert np.allclose(out.depth_m, 1.0)                    # no lag for a new, nearer surface
    enh.reset()
    first = enh.enhance(frame_of(hole, t_s=8 / 30))
    assert np.all(np.isnan(first.depth_m))


def test_temporal_bridges_a_hole_only_after_three_agreeing_frames_and_for_at_most_n_minus_2():
    def bridged(agreeing: int, holes: int) -> list[bool]:
        enh = make_enhancer("temporal", EnhancerConfig(temporal_frames=5))
        for i in range(agreeing):
            enh.enhance(frame_of(np.full((8, 8), 3.0, np.float32), t_s=i / 30))
        return [bool(np.isfinite(enh.enhance(frame_of(np.full((8, 8), np.nan, np.float32),
                                                       t_s=(agreeing + k) / 30)).depth_m).all())
                for k in range(holes)]

    assert bridged(2, 1) == [False]
    assert bridged(3, 2) == [True, False]
    assert bridged(8, 4) == [True, True, True, False]     # N = 5: at most N - 2 frames stale


def test_temporal_resets_on_time_jump():
    enh = make_enhancer("temporal", EnhancerConfig())
    for i in range(3):
        enh.enhance(frame_of(np.full((48, 64), 5.0, np.float32), t_s=i / 30))
    out = enh.enhance(frame_of(np.full((48, 64), np.nan, np.float32), t_s=10.0))
    assert np.all(np.isnan(out.depth_m))


def test_photometric_needs_images_and_recovers_a_plane():
    enh = make_enhancer("photometric", EnhancerConfig())
    with pytest.raises(ConfigError, match="left and right images"):
        enh.enhance(frame_of(np.full((48, 64), 2.0, np.float32)))
    rng = np.random.default_rng(3)
    left, right = textured_pair(1.5, rng)
    depth = np.full((48, 64), np.nan, np.float32)
    depth[:, 30:40] = 1.5
    out = enh.enhance(frame_of(depth, left=left, right=right))
    ok = np.isfinite(out.depth_m)
    assert ok[:, 30:].mean() > 0.5
    assert np.median(out.depth_m[ok]) == pytest.approx(1.5, rel=0.03)


# ------------------------------------------------------------------ the study's architectures
def _layers(seq: nn.Module) -> list[tuple]:
    out = []
    for m in seq.modules():
        if isinstance(m, nn.Conv2d):
            out.append(("conv", m.in_channels, m.out_channels, m.kernel_size, m.padding, m.stride))
        elif isinstance(m, nn.BatchNorm2d):
            out.append(("bn", m.num_features))
        elif isinstance(m, nn.ReLU):
            out.append(("relu",))
        elif isinstance(m, nn.Sigmoid):
            out.append(("sigmoid",))
    return out


def conv(i, o):
    return ("conv", i, o, (3, 3), (1, 1), (1, 1))


def test_paper_depth_is_the_study_model_2_layer_for_layer():
    m = PaperDepth()
    assert _layers(m.encoder) == [conv(1, 8), ("bn", 8), ("relu",), conv(8, 16), ("bn", 16), ("relu",)]
    assert _layers(m.decoder) == [conv(16, 8), ("bn", 8), ("relu",), conv(8, 1), ("bn", 1), ("sigmoid",)]
    assert len(list(m.children())) == 2
    x = torch.rand(2, 1, 37, 53)
    y = m.eval()(x)
    assert y.shape == x.shape and y.dtype == torch.float32 and float(y.detach().min()) >= 0 and float(y.detach().max()) <= 1


def test_paper_stereo_is_the_study_model_3_with_one_shared_image_encoder():
    m = PaperStereo()
    enc = [conv(1, 8), ("bn", 8), ("relu",), conv(8, 8), ("bn", 8), ("relu",)]
    assert _layers(m.depth_encoder) == enc and _layers(m.image_encoder) == enc
    assert _layers(m.decoder) == [conv(24, 8), ("bn", 8), ("relu",), conv(8, 1), ("bn", 1), ("sigmoid",)]
    assert len(list(m.children())) == 3          # the right image has no encoder of its own
    d, l, r = torch.rand(1, 1, 20, 30), torch.rand(1, 1, 20, 30), torch.rand(1, 1, 20, 30)
    out = m(d, l, r)
    out.sum().backward()
    assert out.shape == d.shape
    # swapping left and right changes the input only through the shared encoder's features' order
    assert m.image_encoder[0].weight.grad is not None


def test_paper_normalisation_is_0_5_to_20_m():
    d = torch.tensor([[[[0.5, 20.0, 10.25, float("nan")]]]])
    n = paper_normalise(d)
    assert torch.allclose(n, torch.tensor([[[[0.0, 1.0, 0.5, 0.0]]]]))
    assert torch.allclose(paper_denormalise(torch.tensor([0.0, 1.0])), torch.tensor([0.5, 20.0]))


@pytest.mark.parametrize("hw", [(48, 64), (37, 53), (360, 640)])
def test_ours_shapes_dtype_and_positive_output(hw):
    torch.manual_seed(0)
    m = LiteFill().eval()
    q = torch.rand(1, 1, *hw) * 0.5 + 0.05
    mask = (torch.rand(1, 1, *hw) > 0.6).float()
    with torch.inference_mode():
        q_out, logit, keep, q_ctx = m(q * mask, mask, torch.rand(1, 1, *hw))
    assert q_out.shape == (1, 1, *hw) and logit.shape == (1, 1, *hw) and keep.shape == (1, 1, *hw)
    assert float(keep[mask == 0].abs().max()) == 0.0
    assert q_out.dtype == torch.float32 and bool(torch.isfinite(q_out).all()) and float(q_out.min()) > 0


def test_ours_receptive_field_reaches_a_large_hole():
    torch.manual_seed(0)
    m = LiteFill().eval()
    q = torch.full((1, 1, 96, 128), 0.25)
    mask = torch.ones_like(q)
    mask[..., 28:68, 44:84] = 0              # a 40 x 40 hole
    q.requires_grad_(True)
    out, _, _, _ = m(q * mask, mask, torch.full_like(q, 0.5))
    out[0, 0, 48, 64].backward()
    g = q.grad[0, 0].abs()
    assert float(g[:, :40].sum()) > 0         # the hole's centre depends on pixels > 24 px away


def test_device_choice():
    assert pick_device("cpu").type == "cpu"
    if torch.cuda.is_available():
        assert pick_device("auto").type == "cuda"
        m = LearnedEnhancer("ours", EnhancerConfig(device="cuda"), model=LiteFill())
        depth = np.full((48, 64), 2.0, np.float32)
        assert m.enhance(frame_of(depth)).depth_m.dtype == np.float32
    else:
        assert pick_device("auto").type == "cpu"
        with pytest.raises(ConfigError, match="CUDA"):
            pick_device("cuda")


@pytest.mark.parametrize("arch,cls", [("paper-depth", PaperDepth), ("paper-stereo", PaperStereo), ("ours", LiteFill)])
def test_learned_enhancer_frame_in_frame_out(arch, cls):
    torch.manual_seed(0)
    enh = LearnedEnhancer(arch, EnhancerConfig(device="cpu"), model=cls())
    rng = np.random.default_rng(0)
    depth = np.full((48, 64), 3.0, np.float32)
    depth[rng.random((48, 64)) < 0.5] = np.nan
    depth[:, :20] = np.nan
    depth[5, 30] = -np.inf
    left, right = textured_pair(3.0, rng)
    out = enh.enhance(frame_of(depth, left=left, right=right))
    assert out.depth_m.shape == depth.shape and out.depth_m.dtype == np.float32
    assert out.confidence is not None and out.confidence.shape == depth.shape
    assert out.depth_m[5, 30] == -np.inf
    low = out.confidence < 0.5
    assert np.all(np.isnan(out.depth_m[low]))
    if arch != "ours":
        assert np.all(np.isnan(out.depth_m[:, :10]))   # nothing valid within the 9x9 field: unknown


def test_paper_stereo_without_images_is_a_config_error():
    enh = LearnedEnhancer("paper-stereo", EnhancerConfig(device="cpu"), model=PaperStereo())
    with pytest.raises(ConfigError, match="left and right"):
        enh.enhance(frame_of(np.full((48, 64), 2.0, np.float32)))


def test_confidence_threshold_is_configurable():
    depth = np.full((48, 64), 2.0, np.float32)
    depth[:, 40:] = np.nan
    lo = make_enhancer("fill-guided", dataclasses.replace(EnhancerConfig(), confidence_min=0.0))
    hi = make_enhancer("fill-guided", dataclasses.replace(EnhancerConfig(), confidence_min=0.99))
    n_lo = np.isfinite(lo.enhance(frame_of(depth)).depth_m).sum()
    n_hi = np.isfinite(hi.enhance(frame_of(depth)).depth_m).sum()
    assert n_lo > n_hi >= 40 * 48


def test_band_rules_keep_raw_where_the_model_could_not_beat_it():
    from companion.enhance.models import apply_band_rules
    raw = np.array([[1.0, np.nan, 12.0, np.nan]], np.float32)
    pred = np.array([[1.1, 1.5, 13.0, 15.0]], np.float32)
    conf = np.array([[0.9, 0.6, 0.99, 0.99]], np.float32)
    out, c = apply_band_rules(pred, conf, raw, {"0-2": 0.7, "2-5.5": 0.5, "5.5-10": 0.5, "10-20": "raw"}, 0.5)
    # 0-2 m: 1.1 kept (0.9 >= 0.7), 1.5 dropped (0.6 < 0.7); beyond 10 m: the measurement, never a fill
    assert out[0, 0] == pytest.approx(1.1) and np.isnan(out[0, 1])
    assert out[0, 2] == pytest.approx(12.0) and np.isnan(out[0, 3])
    assert c[0, 2] == 1.0 and c[0, 1] == 0.0
