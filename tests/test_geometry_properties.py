"""Property tests of the obstacle geometry: any depth in, only contract values out.

Small images keep hypothesis fast; the tables are rebuilt for every drawn
attitude and mount, so the cached path and the build path are both exercised.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from companion import geometry
from companion.config import ObstacleConfig
from companion.frame import Intrinsics, Mount

H, W = 8, 12
INTR = Intrinsics(6.0, 6.0, 5.5, 3.5, W, H)
# A principal point on a pixel centre makes rays exactly level or exactly ahead (signed zeros).
intrinsics = st.sampled_from([INTR, Intrinsics(6.0, 6.0, 6.0, 4.0, W, H), Intrinsics(4.0, 7.0, 0.0, 7.5, W, H)])

# As float32 values: hypothesis (6.175) refuses an array element that float32 cannot hold exactly.
special = st.sampled_from([float(np.float32(v)) for v in (np.nan, np.inf, -np.inf, 0.0, -0.0, -1.0, 1e-30, 0.05,
                                                          0.3, 19.99, 20.0, 20.01, 20.02, 1e30)])
depth_values = st.one_of(special, st.floats(-50.0, 60.0, width=32),
                         st.floats(allow_nan=True, allow_infinity=True, width=32))
depths = hnp.arrays(np.float32, (H, W), elements=depth_values)
angles_rad = st.one_of(st.just(0.0), st.floats(-0.6, 0.6))
mounts = st.one_of(st.just(Mount()),
                   st.builds(Mount, yaw_deg=st.floats(-180.0, 180.0), pitch_deg=st.floats(-30.0, 30.0),
                             roll_deg=st.floats(-20.0, 20.0)))
cfgs = st.builds(ObstacleConfig, min_distance_cm=st.integers(1, 200), max_distance_cm=st.integers(300, 3000),
                 band_low_m=st.one_of(st.just(0.0), st.floats(-2.0, 0.0)),
                 band_high_m=st.one_of(st.just(0.0), st.floats(1e-3, 2.0)),
                 min_points=st.integers(1, 6)).filter(lambda c: c.band_low_m < c.band_high_m)
kinds = st.sampled_from(["fov", "px4"])
masks = st.one_of(st.none(), hnp.arrays(np.bool_, (H, W)))


def allowed(out: np.ndarray, cfg: ObstacleConfig) -> bool:
    in_range = (out >= cfg.min_distance_cm) & (out <= cfg.max_distance_cm)
    return bool((in_range | (out == cfg.max_distance_cm + 1) | (out == 65535)).all())


@settings(max_examples=300, deadline=None)
@given(depth=depths, roll=angles_rad, pitch=angles_rad, mount=mounts, cfg=cfgs, kind=kinds, mask=masks,
       intr=intrinsics)
def test_any_depth_gives_only_contract_values(depth, roll, pitch, mount, cfg, kind, mask, intr):
    layout = geometry.make_layout(kind, [(intr, mount)])
    out = geometry.obstacle_distances_cm(depth, intr, mount, roll, pitch, layout, cfg, exclude_mask=mask)
    assert out.dtype == np.uint16 and out.shape == (72,)
    assert allowed(out, cfg), out
    assert not (out == 0).any()


obstacle_values = st.one_of(st.just(-np.inf), st.floats(0.0009765625, 60.0, width=32))


@settings(max_examples=300, deadline=None)
@given(depth=depths, roll=angles_rad, pitch=angles_rad, mount=mounts, cfg=cfgs, kind=kinds, mask=masks,
       where=hnp.arrays(np.bool_, (H, W)), obstacle=hnp.arrays(np.float32, (H, W), elements=obstacle_values),
       intr=intrinsics)
def test_adding_an_obstacle_never_raises_any_element(depth, roll, pitch, mount, cfg, kind, mask, where,
                                                     obstacle, intr):
    # An obstacle is a surface closer than what was there (or where nothing was seen):
    # new depth = min(old, obstacle) on some pixels; invalid old values (0, negative)
    # stay invalid because they are already smaller.
    layout = geometry.make_layout(kind, [(intr, mount)])
    before = geometry.obstacle_distances_cm(depth, intr, mount, roll, pitch, layout, cfg, exclude_mask=mask)
    nearer = np.where(where, np.fmin(depth, obstacle), depth).astype(np.float32)
    after = geometry.obstacle_distances_cm(nearer, intr, mount, roll, pitch, layout, cfg, exclude_mask=mask)
    assert (after <= before).all(), (before, after)


@settings(max_examples=100, deadline=None)
@given(arrays=st.lists(st.lists(st.sampled_from([30, 31, 500, 2000, 2001, 65535]), min_size=72, max_size=72),
                       min_size=1, max_size=4))
def test_merge_never_exceeds_any_camera_and_keeps_contract_values(arrays):
    cfg = ObstacleConfig()
    arrs = [np.array(a, dtype=np.uint16) for a in arrays]
    merged = geometry.merge_distances(arrs, cfg)
    assert allowed(merged, cfg)
    for a in arrs:
        assert (merged <= a).all()
    # Unknown only where no camera observed it.
    observed_somewhere = np.any([a != 65535 for a in arrs], axis=0)
    assert ((merged == 65535) == ~observed_somewhere).all()
