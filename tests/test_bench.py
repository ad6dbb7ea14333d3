"""`companion bench`: what it measures is real (daemon over UDP, Middlebury TRAIN only); no timing asserted."""

from __future__ import annotations

import json

import numpy as np
import pytest

from companion import cli
from companion.commands import bench
from companion.commands.bench import full
from companion.errors import ConfigError
from sitl.dataset import MIDDLEBURY_TEST, MIDDLEBURY_TRAIN
from tests.conftest import need_set

HEADLINE = {"cpu", "resolution", "fps", "latency_p50_ms", "latency_p99_ms", "model_speedup", "model_max_error_cm",
            "geometry_p50_ms", "band_loop_p50_ms", "uvc_match_fps", "rss_growth_mb", "stages"}


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.t += s


def test_stats_ms():
    s = bench.stats_ms([1.0, 2.0, 3.0, 4.0, 100.0, float("nan")])
    assert s["n"] == 5 and s["p50_ms"] == 3.0 and s["max_ms"] == 100.0 and s["min_ms"] == 1.0
    assert s["iqr_ms"] == pytest.approx(2.0)
    assert 4.0 < s["p99_ms"] <= 100.0
    assert bench.stats_ms([])["p50_ms"] is None


def test_gap_meter_rate_and_largest_gap():
    m = full._GapMeter()
    for t in (0.0, 1.0, 2.0, 3.5, 4.5, 4.5):      # a repeated time is not a new message
        m.add(t)
    r = m.result()
    assert r["count"] == 5
    assert r["rate_hz"] == pytest.approx(4 / 4.5)
    assert r["max_gap_ms"] == pytest.approx(1500.0)


def test_prerendered_source_paces_and_cycles():
    clock = FakeClock()
    intr, depths, left, right = bench.prerender(64, 36, n=3, fps=100.0)
    assert all(d.shape == (36, 64) and d.dtype == np.float32 for d in depths)
    src = bench.PrerenderedSource(intr, depths, left, right, fps=100.0, clock=clock, sleep=clock.sleep)
    src.open()
    frames = [src.read(0.1) for _ in range(7)]
    assert all(f is not None for f in frames)
    t = np.array([f.t_s for f in frames])
    assert np.allclose(np.diff(t), 0.01)                 # paced at 100 fps by the clock
    assert [f.seq for f in frames] == list(range(1, 8))
    assert frames[0].depth_m is frames[3].depth_m        # three frames, cycled, never copied
    assert frames[0].left_grey.shape == (36, 64)
    assert src.read(0.001) is None                       # next frame not due within the timeout
    clock.t += 1.0                                       # the reader was busy for a second
    assert src.read(0.1) is not None and src.late == 1


def test_full_path_run_with_the_real_daemon(tmp_path):
    """A short run through the CLI: real daemon, real UDP to the fake autopilot, JSON with the headline keys."""
    out = tmp_path / "bench.json"
    rc = cli.main(["bench", "--parts", "full", "--duration", "2", "--warmup", "0.5", "--enhancer", "none",
                   "--fps", "50", "--json", str(out), "--quiet"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert HEADLINE <= set(res)
    assert res["resolution"] == "640x360" and res["cpu"]
    full = res["full"]
    assert full["enhancer"] == "none"
    assert res["fps"] > 0 and full["obstacle_distance_hz"] > 0
    assert res["latency_p50_ms"] > 0 and res["latency_p99_ms"] >= res["latency_p50_ms"]
    for name in ("enhance", "fusion", "geometry", "encode", "send", "frame_to_message"):
        assert res["stages"][name]["p50_ms"] is not None
    assert full["heartbeat"]["count"] >= 1
    assert full["distance_sensor"]["count"] > 10         # the sim laser at 50 Hz reached the autopilot
    assert not full["errors"]
    assert np.isfinite(res["rss_growth_mb"])
    assert res["env"]["git_commit"]
    assert res["env"]["host_speed_start"]["numpy_ms"]["p50"] > 0 and res["env"]["host_speed_end"]["python_ms"]["p50"] > 0
    assert full["tables_ahead"]["where"] in ("process", "thread", "none")   # says where the tables were built


def test_full_path_hovering_runs_the_hover_stage():
    """--hover: the fake sends LOCAL_POSITION_NED at 0 m/s, so consensus is told the vehicle is still."""
    res = bench.run_bench(duration_s=1.5, warmup_s=0.5, parts=("full",), enhancer="consensus", fps=30, hover=True)
    full = res["full"]
    assert full["hover"] and full["frames"] > 10 and not full["errors"]
    # the link asks for its streams one at a time: LOCAL_POSITION_NED comes third, within about a second
    assert full["frames_still"] >= 10
    plain = bench.run_bench(duration_s=1.0, warmup_s=0.3, parts=("full",), enhancer="consensus", fps=30)["full"]
    assert plain["frames_still"] == 0                      # no position from the fake: never taken for still


def test_model_part_compares_against_eager_fp32():
    m = bench.bench_model(160, 90, "", repeats=3)
    assert m["max_error_cm"] <= 1.0                      # the backend chosen is accurate, whatever its speed
    assert m["eager"]["n"] == 3 and m["fast"]["n"] == 3
    assert m["speedup"] > 0 and m["backend"] in ("eager", "folded", "mixed")
    assert set(m["max_error_cm_by_backend"]) >= {"eager", "folded"}
    assert m["max_error_cm_by_backend"]["eager"] == 0.0
    assert 0 < m["roofline"]["fast_share_of_peak"] and m["roofline"]["speedup_bound"] > 0


def test_geometry_part_times_both_methods():
    g = bench.bench_geometry(160, 90, repeats=5)
    assert g["pixels"] == 160 * 90
    assert g["geometry"]["n"] == 5 and g["band_loop"]["n"] == 5
    assert g["geometry_new_attitude"]["n"] == 5


def test_middlebury_train_only_and_scaled_to_640x360():
    seen = []
    for scene, left, right, gt, s, calib in bench.middlebury_640x360(need_set("middlebury2014")):
        seen.append(scene)
        assert left.shape == right.shape == gt.shape == (360, 640)
        assert left.dtype == np.uint8
        fin = gt[np.isfinite(gt)]
        assert fin.size > 0.3 * gt.size and fin.max() < calib["ndisp"] * s + 1
    assert seen and set(seen) <= set(MIDDLEBURY_TRAIN)
    assert not set(seen) & set(MIDDLEBURY_TEST)


def test_uvc_part_quality_is_measured():
    u = bench.bench_uvc(need_set("middlebury2014"), repeats=1, variants=(("default", {}),))
    v = u["variants"]["default"]
    assert v["matcher"] == "sgbm" and v["num_disparities"] == 64     # as UvcSource builds it by default
    assert 0.3 < v["coverage"] <= 1.0
    assert 0.0 < v["epe_px"] < 20.0 and 0.0 <= v["bad2"] <= 1.0
    assert v["fps"] > 0


def test_bad_arguments_are_clear():
    with pytest.raises(ConfigError, match="resolution"):
        bench.run_bench(resolution="4k", parts=())
    with pytest.raises(ConfigError, match="parts"):
        bench.run_bench(parts=("full", "disk"))
    assert cli.main(["bench", "--duration", "0"]) == 2


def test_the_fusion_part_times_frames_whose_ground_is_fitted():
    """The full path's frames (a wall close ahead) rarely get a ground fit; this part times the yard
    flight, where the fit runs on every frame in good and low light and is refused in the dark."""
    res = bench.bench_fusion(160, 90, lux_levels=(300.0, 0.3), frames=3, passes=1)
    good, dark = res["lux"]["300"], res["lux"]["0.3"]
    assert good["fitted_share"] == 1.0 and good["n"] == 3 and good["p50_ms"] > 0
    assert dark["fitted_share"] == 0.0 and dark["measured_share"] < good["measured_share"]
    # The same frames as a 100 frames/s camera with fusion.fit_hz = 40: frame 0 fitted, 1 and 2 not.
    assert res["rated"] == {"fps": 100.0, "fit_hz": 40.0}
    assert good["rated"]["fitted_share"] == pytest.approx(1 / 3) and good["rated"]["n"] == 3
    # The whole pipeline on the same frames: every frame processed (a refused one raises).
    assert good["path"]["n"] == 3 and dark["path"]["n"] == 3 and good["path"]["p50_ms"] > 0
    assert good["path"]["fps"] == pytest.approx(1000.0 / good["path"]["p50_ms"])
    summary = bench.flat_summary({"env": {"cpu": "x"}, "resolution": "160x90", "fusion": res})
    assert set(summary["fusion_ground_p50_ms"]) == {"300", "0.3"}
    assert set(summary["fusion_fit_rate_mean_ms"]) == {"300", "0.3"}
    assert set(summary["path_ground_fitted_p50_ms"]) == {"300", "0.3"}
    env = {"cpu": "x", "cores": 2, "torch_threads": 2, "bf16_hardware": False, "git_commit": "abc",
           "git_dirty": False, "load_1min_start": 0.1}
    text = bench.table({"env": env, "resolution": "160x90", "fusion": res, "summary": summary})
    assert "at 100 frames/s with fusion.fit_hz = 40" in text and "whole Pipeline.on_frame" in text


def test_conv_flop_counts_the_studys_layers():
    from companion.enhance.models import PaperDepth
    # 3x3 convs 1->8, 8->16, 16->8, 8->1: 72 + 1152 + 1152 + 72 = 2448 multiply-adds a pixel.
    assert bench.conv_flop(PaperDepth(), 360, 640) == 2 * 2448 * 360 * 640


def test_roofline_bounds_the_speedup_by_the_measured_peak():
    from companion.enhance.models import PaperDepth
    r = bench.roofline(PaperDepth(), 90, 160, eager_ms=4.0, fast_ms=2.0)
    assert r["peak_gflops"] > 0 and r["peak"]["runs"] >= 5
    assert r["floor_ms"] == pytest.approx(r["model_gflop"] / r["peak_gflops"] * 1e3)
    assert r["speedup_bound"] == pytest.approx(4.0 / r["floor_ms"])
    assert r["fast_gflops"] == pytest.approx(2 * r["eager_gflops"])


def test_host_speed_is_recorded_and_a_change_during_the_run_is_flagged():
    hs = bench.host_speed(repeats=3)
    assert 0 < hs["numpy_ms"]["min"] <= hs["numpy_ms"]["p50"] and 0 < hs["python_ms"]["min"] <= hs["python_ms"]["p50"]
    env = {"cpu": "x", "cores": 2, "torch_threads": 2, "bf16_hardware": False, "git_commit": "abc",
           "git_dirty": False, "load_1min_start": 0.1, "host_speed_start": hs}
    steady = bench.table({"env": {**env, "host_speed_end": hs}, "resolution": "160x90", "summary": {}})
    assert "host speed" in steady and "straddle" not in steady
    slower = {k: {"min": 2 * v["min"], "p50": 2 * v["p50"]} for k, v in hs.items()}
    assert "straddle" in bench.table({"env": {**env, "host_speed_end": slower}, "resolution": "160x90", "summary": {}})
