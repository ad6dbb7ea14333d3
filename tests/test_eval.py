"""Evaluation metrics against hand-computed values, and the JSON the command writes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from companion.evaluation.metrics import BANDS, SectorSums, ScreenSums, band_metrics, compare_draws, window_mean
from tests.conftest import need_set


def test_band_metrics_by_hand():
    gt = np.array([[1.0, 1.0, 4.0, 4.0], [8.0, np.nan, 12.0, 1.5]], np.float32)
    pred = np.array([[1.1, np.nan, 3.0, 4.0], [8.0, 5.0, np.inf, 1.5]], np.float32)
    r = {k: v.result() for k, v in band_metrics(pred, gt).items()}
    # 0-2: gt 1, 1, 1.5 -> covered 1.1 (err .1), 1.5 (0): AbsRel (0.1 + 0) / 2, coverage 2/3
    assert r["0-2"]["pixels"] == 3 and r["0-2"]["coverage"] == pytest.approx(2 / 3)
    assert r["0-2"]["absrel"] == pytest.approx(0.05, abs=1e-6)
    assert r["0-2"]["rmse"] == pytest.approx(math.sqrt(0.01 / 2), abs=1e-6)
    assert r["0-2"]["delta125"] == 1.0
    # 2-5.5: 4 -> 3 (|e|/g = .25, ratio 1.333 > 1.25) and 4 -> 4
    assert r["2-5.5"]["absrel"] == pytest.approx(0.125) and r["2-5.5"]["delta125"] == 0.5
    assert r["2-5.5"]["rmse"] == pytest.approx(math.sqrt(0.5))
    assert r["5.5-10"] == {"absrel": 0.0, "rmse": 0.0, "delta125": 1.0, "coverage": 1.0, "pixels": 1}
    # 10-20: one GT pixel, predicted +inf (too far): not covered, errors null
    assert r["10-20"] == {"absrel": None, "rmse": None, "delta125": None, "coverage": 0.0, "pixels": 1}


def test_band_without_ground_truth_is_null():
    r = {k: v.result() for k, v in band_metrics(np.ones((2, 2)), np.ones((2, 2))).items()}
    assert r["10-20"] == {"absrel": None, "rmse": None, "delta125": None, "coverage": None, "pixels": 0}


def test_sector_metrics_by_hand():
    max_cm = 2000
    free, unk = max_cm + 1, 65535
    true = np.full(72, unk, np.int64)
    pred = np.full(72, unk, np.int64)
    true[:6] = [500, 500, 500, 100, free, 300]
    pred[:6] = [520, 600, free, 150, 800, unk]
    # 0: err 20, fine.  1: +100 > max(50, 30): dangerous.  2: free over an obstacle: dangerous.
    # 3: +50 > max(10, 30): dangerous.  4: obstacle where free: false obstacle.  5: unknown.
    s = SectorSums()
    s.add(pred.astype(np.uint16), true.astype(np.uint16), max_cm)
    r = s.result()
    assert r["truth_obstacle_sectors"] == 5 and r["truth_observed_sectors"] == 6
    assert r["dangerous"] == 3 and r["dangerous_rate"] == pytest.approx(3 / 5)
    assert r["false_obstacles"] == 1 and r["false_obstacle_rate"] == pytest.approx(1 / 6)
    assert r["mean_error_cm"] == pytest.approx((20 + 100 + 50) / 3)
    assert r["unknown_rate"] == pytest.approx(1 / 5)
    near = SectorSums()
    near.add(np.array([400] + [unk] * 71, np.uint16), np.array([500] + [unk] * 71, np.uint16), max_cm)
    assert near.result()["false_obstacles"] == 1 and near.result()["dangerous"] == 0
    # The results table shows the count beside the rate: 3 of 5 sectors.
    from companion.evaluation.tables import markdown_table
    bands = {k: {"absrel": None, "rmse": None, "delta125": None, "coverage": None, "pixels": 0} for k in BANDS}
    lines = markdown_table("t", [{"model": "x", "bands": bands, "sectors": r, "screen": [], "ms_per_frame": 1.0}])
    assert "| 60.0 (3) |" in lines[4] and "sectors with an obstacle in the truth: 5" in lines[-2]


def test_window_and_screen_means():
    d = np.full((9, 9), 2.0, np.float32)
    d[4, 4] = np.nan
    d[3, 3] = 4.0
    assert window_mean(d, 4, 4) == pytest.approx((23 * 2.0 + 4.0) / 24)
    assert window_mean(np.full((9, 9), np.nan), 4, 4) is None
    s = ScreenSums()
    for v in (1.9, 2.1, None, 2.3):
        s.add(v)
    r = s.result(2.0)
    assert r["mean_m"] == pytest.approx(2.1) and r["error_pct"] == pytest.approx(5.0)
    assert r["frames_valid"] == 3 and r["frames"] == 4


def test_eval_command_writes_the_json_schema(tmp_path):
    (tmp_path / "mb").mkdir()
    (tmp_path / "mb" / "ArtL").symlink_to(need_set("middlebury2014") / "ArtL", target_is_directory=True)
    out = tmp_path / "r.json"
    rc = main(["eval", "--model", "none", "--data", str(tmp_path / "mb"), "--light", "5", "--frames", "1",
               "--screen-frames", "1", "--json", str(out), "--plots", str(tmp_path / "plots")])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["model"] == "none" and set(r["bands"]) == set(BANDS)
    for b in r["bands"].values():
        assert set(b) >= {"absrel", "rmse", "delta125", "coverage", "pixels"}
    assert r["bands"]["10-20"]["pixels"] == 0 and r["bands"]["10-20"]["absrel"] is None
    assert r["bands"]["0-2"]["pixels"] > 1000 and 0 < r["bands"]["0-2"]["coverage"] < 1
    assert set(r["sectors"]) >= {"mean_error_cm", "dangerous_rate", "false_obstacle_rate"}
    assert [s["distance_m"] for s in r["screen"]] == [1.0 + 0.5 * i for i in range(13)]
    assert all(set(s) >= {"distance_m", "mean_m", "error_pct"} for s in r["screen"])
    assert (tmp_path / "plots" / "error_by_distance.png").stat().st_size > 1000
    assert (tmp_path / "plots" / "heatmap_ArtL.png").is_file()


def test_eval_refuses_a_folder_without_scenes(tmp_path, capsys):
    assert main(["eval", "--model", "none", "--data", str(tmp_path), "--screen-frames", "0"]) == 2
    assert "no Middlebury 2014 scenes" in capsys.readouterr().err


def test_eval_scores_the_sectors_as_the_daemon_sends_them(tmp_path):
    """Guarded (the default, as the daemon sends them) an enhancer's sectors are unknown exactly where the
    raw depth's are, and never more dangerous; --no-guard scores the enhancer's own."""
    (tmp_path / "mb").mkdir()
    (tmp_path / "mb" / "Adirondack").symlink_to(need_set("middlebury2014") / "Adirondack",   # a train scene
                                                target_is_directory=True)
    runs = {}
    for flag in ([], ["--no-guard"]):
        out = tmp_path / f"r{len(flag)}.json"
        rc = main(["eval", "--model", "none,fill-guided", "--data", str(tmp_path / "mb"), "--light", "3",
                   "--frames", "1", "--screen-frames", "0", "--json", str(out), *flag])
        assert rc == 0
        (_spec, results), = json.loads(out.read_text())["sections"]
        runs[bool(flag)] = {r["model"]: r for r in results}
    raw, guarded, own = runs[False]["none"], runs[False]["fill-guided"], runs[True]["fill-guided"]
    assert guarded["sector_guard"] is True and own["sector_guard"] is False
    assert guarded["sectors"]["unknown_rate"] == raw["sectors"]["unknown_rate"]
    assert guarded["sectors"]["dangerous"] <= raw["sectors"]["dangerous"]
    # Unguarded, the fills complete sectors the raw depth leaves unknown, and some of them read too far.
    assert own["sectors"]["unknown_rate"] < raw["sectors"]["unknown_rate"]
    assert own["sectors"]["dangerous"] > raw["sectors"]["dangerous"]
    assert guarded["bands"] == own["bands"]                                     # pixels are the enhancer's own


def test_eval_feeds_its_static_sequences_as_still_unless_moving(tmp_path):
    """The exposures of a Middlebury scene are a static camera: consensus averages them (its hover stage);
    with --moving it works frame by frame. The first frame of each sequence is the same either way."""
    (tmp_path / "mb").mkdir()
    (tmp_path / "mb" / "Adirondack").symlink_to(need_set("middlebury2014") / "Adirondack",   # a train scene
                                                target_is_directory=True)
    runs = {}
    for frames, flag in ((1, []), (1, ["--moving"]), (3, []), (3, ["--moving"])):
        out = tmp_path / f"r{frames}{len(flag)}.json"
        rc = main(["eval", "--model", "consensus", "--data", str(tmp_path / "mb"), "--light", "3",
                   "--frames", str(frames), "--screen-frames", "0", "--json", str(out), *flag])
        assert rc == 0
        runs[frames, bool(flag)] = json.loads(out.read_text())["bands"]
    assert runs[1, False] == runs[1, True]
    assert runs[3, False] != runs[3, True]
    assert runs[3, False]["0-2"]["absrel"] < runs[3, True]["0-2"]["absrel"]    # averaging 3 exposures helps


def test_downscaled_middlebury_has_zed_like_disparities_and_its_truth(tmp_path, capsys):
    from companion.enhance.data import downscale_scene, load_scene
    from sitl.training_views import lowlight_sample
    scene = load_scene(need_set("middlebury2014") / "ArtL")
    small = downscale_scene(scene, 3)
    h, w = scene.left_u8.shape
    assert small.left_u8.shape == small.gt_depth_m.shape == (h // 3, w // 3)
    assert small.intrinsics.fx == pytest.approx(scene.intrinsics.fx / 3)
    assert small.intrinsics.fx * small.intrinsics.baseline_m < 70        # the ZED at 640x360: 30 px m
    assert np.nanmedian(small.gt_depth_m) == pytest.approx(np.nanmedian(scene.gt_depth_m), rel=0.02)
    # matched clean, the small scene's depth agrees with its truth: intrinsics and search range are right
    s = lowlight_sample(small, math.inf, np.random.default_rng(0))
    ok = np.isfinite(s.frame.depth_m) & np.isfinite(s.gt_depth_m)
    assert ok.mean() > 0.3
    assert np.median(np.abs(s.frame.depth_m[ok] - s.gt_depth_m[ok]) / s.gt_depth_m[ok]) < 0.05
    assert main(["eval", "--model", "none", "--data", "sim:yard", "--downscale", "2", "--screen-frames", "0"]) == 2
    assert "only for Middlebury" in capsys.readouterr().err


def _draw(pixels, covered, abs_rel_sum):
    return {"seed": 0, "dangerous": 0, "bands": {b: {"pixels": pixels, "covered": covered,
                                                     "abs_rel_sum": abs_rel_sum} for b in BANDS}}


def test_compare_draws_by_hand():
    # a: AbsRel 0.1, 0.3, 0.2 over 10, 30, 10 covered pixels; b: 0.2, 0.2, 0.2 over 10 each.
    a = [_draw(100, 10, 1.0), _draw(100, 30, 9.0), _draw(100, 10, 2.0)]
    b = [_draw(100, 10, 2.0), _draw(100, 10, 2.0), _draw(100, 10, 2.0)]
    c = compare_draws(a, b, "0-2")
    assert c["n"] == 3 and c["wins"] == 1                     # only the first draw is below 0.2; the third ties
    assert c["diff"] == pytest.approx(12.0 / 50 - 6.0 / 30)   # pooled over pixels, not the mean of draws
    lo, hi = c["ci95"]
    assert lo <= c["diff"] <= hi and lo < 0 < hi
    # A draw where either covers nothing in the band is left out, not counted as a loss.
    c = compare_draws(a + [_draw(100, 0, 0.0)], b + [_draw(100, 5, 1.0)], "0-2")
    assert c["n"] == 3
    # The same difference in every draw: the interval is that difference.
    same = compare_draws([_draw(100, 10, 1.0)] * 4, [_draw(100, 10, 2.0)] * 4, "2-5.5")
    assert same["wins"] == 4 and same["ci95"] == pytest.approx([-0.1, -0.1]) and same["diff"] == pytest.approx(-0.1)
    assert compare_draws([_draw(100, 0, 0.0)], [_draw(100, 10, 1.0)], "0-2") == {
        "n": 0, "wins": 0, "diff": None, "ci95": None}


def test_eval_draws_pool_the_seeds_and_keep_each_draw(tmp_path):
    """--draws 2 --seed 101 is the runs at seeds 101 and 102, pooled; each draw's sums are that run's."""
    def run(seed, draws, name):
        out = tmp_path / f"{name}.json"
        md = tmp_path / f"{name}.md"
        rc = main(["eval", "--model", "none,consensus", "--data", "sim:room", "--sim-views", "1", "--light", "3",
                   "--seed", str(seed), "--draws", str(draws), "--screen-frames", "0", "--json", str(out),
                   "--markdown", str(md)])
        assert rc == 0
        (_spec, results), = json.loads(out.read_text())["sections"]
        return {r["model"]: r for r in results}, md.read_text()
    one, one_md = run(101, 1, "a")
    two, _ = run(102, 1, "b")
    both, both_md = run(101, 2, "ab")
    assert "draws" not in one["none"] and "Targets" in one_md
    assert [d["seed"] for d in both["consensus"]["draws"]] == [101, 102]
    for model in ("none", "consensus"):
        for band in BANDS:
            single = [one[model]["bands"][band], two[model]["bands"][band]]
            per_draw = [d["bands"][band] for d in both[model]["draws"]]
            assert [d["pixels"] for d in per_draw] == [s["pixels"] for s in single]
            assert both[model]["bands"][band]["pixels"] == sum(s["pixels"] for s in single)
            for d, s in zip(per_draw, single):
                if s["pixels"] and s["absrel"] is not None:
                    assert d["covered"] == round(s["coverage"] * s["pixels"])
                    assert d["abs_rel_sum"] / d["covered"] == pytest.approx(s["absrel"])
        assert sum(d["dangerous"] for d in both[model]["draws"]) == both[model]["sectors"]["dangerous"]
    # The validation table says what it is, compares over draws, and checks no targets.
    assert "2 draws pooled" in both_md and "seeds 101 to 102" in both_md
    assert "| `consensus` | `none` |" in both_md and "Targets (checked" not in both_md


def test_eval_refuses_no_draws_or_jobs(capsys):
    assert main(["eval", "--model", "none", "--data", "sim:room", "--draws", "0"]) == 2
    assert "--draws 0" in capsys.readouterr().err
    assert main(["eval", "--model", "none", "--data", "sim:room", "--draws", "2", "--jobs", "0"]) == 2
    assert "--jobs 0" in capsys.readouterr().err


def test_eval_draws_in_processes_score_the_same(tmp_path):
    """--jobs 2 scores each draw in a process of its own: the same numbers as one process, draws in order."""
    runs = {}
    for jobs in ("1", "2"):
        out = tmp_path / f"j{jobs}.json"
        rc = main(["eval", "--model", "none,consensus", "--data", "sim:room", "--sim-views", "1", "--light", "3",
                   "--seed", "101", "--draws", "3", "--jobs", jobs, "--screen-frames", "0", "--json", str(out)])
        assert rc == 0
        (_spec, results), = json.loads(out.read_text())["sections"]
        runs[jobs] = {r["model"]: r for r in results}
    for model in ("none", "consensus"):
        one, two = runs["1"][model], runs["2"][model]
        assert [d["seed"] for d in two["draws"]] == [101, 102, 103]
        assert two["sectors"] == one["sectors"] and two["frames"] == one["frames"]
        for band in BANDS:
            a, b = one["bands"][band], two["bands"][band]
            assert (a["pixels"], a["coverage"]) == (b["pixels"], b["coverage"])
            assert (a["absrel"] is None) == (b["absrel"] is None)
            if a["absrel"] is not None:
                assert b["absrel"] == pytest.approx(a["absrel"], rel=1e-9)
            for da, db in zip(one["draws"], two["draws"]):
                assert da["bands"][band]["covered"] == db["bands"][band]["covered"]
                assert db["bands"][band]["abs_rel_sum"] == pytest.approx(da["bands"][band]["abs_rel_sum"], rel=1e-9)
        assert two["by_depth"]["coverage"] == one["by_depth"]["coverage"]


def test_sector_sums_count_phantoms_as_issue_36_defines_them():
    """A sector sent nearer than half the truth, where the truth is over 2 m (free included), is a phantom;
    one near the truth, or where the truth is near, is not."""
    true = np.full(72, 65535, np.uint16)
    sent = true.copy()
    true[:10] = sent[:10] = 600                  # a wall at 6 m, read right
    sent[3] = 100                                # ... but one element at 1 m: a phantom
    sent[4] = 350                                # 3.5 m for 6 m: short, not a phantom (not under half)
    true[10:12] = sent[10:12] = 2001             # observed free
    sent[11] = 80                                # a phantom in free space
    true[12] = 150
    sent[12] = 40                                # truth under 2 m: not counted
    s = SectorSums()
    s.add(sent, true, 2000)
    r = s.result()
    assert r["phantoms"] == 2 and r["phantom_rate"] == 2 / 12
