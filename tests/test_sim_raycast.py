"""The ray caster against analytic geometry, and the camera's conventions."""

import math

import numpy as np
import pytest

from companion.errors import DataError
from companion.frame import Intrinsics, Mount
from sitl.camera import HD720, RES_640x360, VGA, StereoCamera, intrinsics_for
from sitl.raycast import cast, render
from sitl.scene import get_scene, make_texture, scene_from_dict
from sitl.vehicle import BODY_FROM_OPTICAL, VehicleState, rot_zyx
from tests.conftest import need_set

SMALL = Intrinsics(80.0, 80.0, 80.0, 45.0, 160, 90, 0.12)  # pixel (45, 80) is on the axis


def _scene(*prims, background=0.0):
    return scene_from_dict({"name": "t", "background": background, "primitive": list(prims)})


def _rays(intr):
    u, v = np.meshgrid((np.arange(intr.width) - intr.cx) / intr.fx, (np.arange(intr.height) - intr.cy) / intr.fy)
    return u, v


def test_plane_depth_is_z_from_a_tilted_pose():
    # Wall x = 5; camera at x = 1 yawed 30 degrees right: a ray's Z is independent of the pixel
    # only through the pose, so compare with the closed form Z = (5 - 1) / (d_world . x).
    scene = _scene({"kind": "plane", "point": [5, 0, 0], "normal": [-1, 0, 0]})
    yaw = math.radians(30)
    r = rot_zyx(0, 0, yaw) @ BODY_FROM_OPTICAL
    z, _, ids = render(scene, SMALL, r, np.array([1.0, 0.5, -1.0]))
    u, v = _rays(SMALL)
    dx = r[0, 0] * u + r[0, 1] * v + r[0, 2]               # world x component of ray (u, v, 1)
    expect = np.where(dx > 0, 4.0 / np.where(dx > 0, dx, 1), np.inf)
    finite = np.isfinite(expect)
    assert finite.mean() > 0.9
    np.testing.assert_allclose(z[finite], expect[finite], rtol=1e-5)
    assert np.all(ids[finite] == 0)
    # Centre pixel looks along the optical axis: Z = 4 / cos(30 deg).
    assert z[45, 80] == pytest.approx(4.0 / math.cos(yaw), rel=1e-3)


def test_box_distances_from_known_poses():
    scene = _scene({"kind": "box", "center": [6, 0, -1], "size": [2, 2, 2]})
    # Straight at the near face (x = 5) from x = 0: range 5 along +x.
    t, ids = cast(scene, np.array([0.0, 0.0, -1.0]), np.array([[1, 0, 0], [0, 1, 0], [1, 0.1, 0]], np.float32))
    assert t[0] == pytest.approx(5.0, abs=1e-4) and ids[0] == 0
    assert math.isinf(t[1]) and ids[1] == -1
    assert t[2] == pytest.approx(5.0, abs=1e-4)             # x = 5 reached at t = 5 (y = 0.5, inside face)
    # From the side (y = -4) toward +y: the face y = -1 at range 3; diagonal corner ray misses.
    t2, _ = cast(scene, np.array([6.0, -4.0, -1.0]), np.array([[0, 1, 0], [0.6, 0.8, 0]], np.float32))
    assert t2[0] == pytest.approx(3.0, abs=1e-4)
    # The 0.6/0.8 ray reaches y = -1 at t = 3.75, x = 8.25: beyond the face (x <= 7) -> miss.
    assert math.isinf(t2[1])
    # A yawed box (45 deg): the near edge of a 2x2 box is sqrt(2) from its centre.
    rot = _scene({"kind": "box", "center": [6, 0, -1], "size": [2, 2, 2], "yaw_deg": 45})
    t3, _ = cast(rot, np.array([0.0, 0.0, -1.0]), np.array([[1, 0, 0]], np.float32))
    assert t3[0] == pytest.approx(6.0 - math.sqrt(2.0), abs=1e-4)


def test_cylinder_and_nearest_surface_wins():
    scene = _scene({"kind": "plane", "point": [10, 0, 0], "normal": [-1, 0, 0]},
                   {"kind": "cylinder", "center": [4, 0], "radius": 0.5, "z_top": -3, "z_bottom": 0})
    t, ids = cast(scene, np.array([0.0, 0.0, -1.0]),
                  np.array([[1, 0, 0], [1, 0.2, 0], [0, 0, -1]], np.float32))
    assert t[0] == pytest.approx(3.5, abs=1e-4) and ids[0] == 1
    # Ray (1, 0.2): distance from the axis point (4, 0) is 4*0.2/sqrt(1.04) = 0.784 > 0.5 -> wall.
    assert t[1] == pytest.approx(10.0, abs=1e-3) and ids[1] == 0
    # Looking up from inside the cylinder's footprint? No: origin outside; straight up hits nothing.
    assert ids[2] == -1
    top = cast(scene, np.array([4.0, 0.0, -5.0]), np.array([[0, 0, 1]], np.float32))[0][0]
    assert top == pytest.approx(2.0, abs=1e-4)              # the cap at z = -3 from z = -5


def test_camera_truth_and_conventions_in_room():
    cam = StereoCamera(get_scene("screen"), SMALL)
    state = VehicleState(0.0, (8.0 - 3.0, 0.0, -1.0))      # vehicle centre 3 m from the screen
    frame = cam.capture(state, 1.0, 300.0, np.random.default_rng(0))
    # The default mount is zero, so the screen is exactly 3 m from the camera.
    assert frame.truth_m[45, 80] == pytest.approx(3.0, abs=1e-3)
    d = frame.depth_m
    assert d.dtype == np.float32 and d.shape == (90, 160)
    assert np.all(np.isnan(d) | np.isinf(d) | ((d >= 0.3) & (d <= 20.0)))
    centre = d[40:49, 75:84]
    assert np.isfinite(centre).mean() > 0.5
    assert np.nanmedian(np.where(np.isfinite(centre), centre, np.nan)) == pytest.approx(3.0, rel=0.08)
    assert frame.left_grey.dtype == np.uint8 and frame.right_grey.shape == (90, 160)


def test_intrinsics_table():
    assert VGA.fx == 264.0 and HD720.fx == 528.0
    assert RES_640x360.fx == pytest.approx(264.0) and RES_640x360.width == 640
    assert intrinsics_for("320x180").fx == pytest.approx(132.0)
    with pytest.raises(Exception):
        intrinsics_for("big")


def test_scene_file_errors_name_the_field():
    with pytest.raises(DataError, match="radius"):
        scene_from_dict({"primitive": [{"kind": "cylinder", "center": [0, 0], "radius": -1}]})
    with pytest.raises(DataError, match="unknown"):
        scene_from_dict({"primitive": [{"kind": "cone"}]})
    with pytest.raises(DataError, match="not a built-in"):
        get_scene("nowhere")


def test_mount_offset_moves_the_camera():
    scene = _scene({"kind": "plane", "point": [5, 0, 0], "normal": [-1, 0, 0]})
    cam = StereoCamera(scene, SMALL, Mount(x_m=0.5))
    truth, *_ = cam.render(VehicleState(0.0, (0.0, 0.0, -1.0)))
    assert truth[45, 80] == pytest.approx(4.5, abs=1e-4)
    # Pitched up 10 degrees (mount), the centre ray hits the wall at 4.5 / cos(10 deg).
    cam2 = StereoCamera(scene, SMALL, Mount(pitch_deg=10.0))
    truth2, *_ = cam2.render(VehicleState(0.0, (0.0, 0.0, -1.0)))
    assert truth2[45, 80] == pytest.approx(5.0 / math.cos(math.radians(10)), rel=1e-3)


def test_real_image_texture_and_capture_determinism():
    path = str(need_set("middlebury2014") / "Teddy" / "im0.png")
    scene = _scene({"kind": "plane", "point": [3, 0, -1], "normal": [-1, 0, 0], "extent": [4, 3],
                    "reflectance": 0.5, "texture": {"kind": "image", "path": path, "size_m": 4.0, "contrast": 1.0}})
    cam = StereoCamera(scene, SMALL)
    state = VehicleState(0.0, (0.0, 0.0, -1.0))
    _, albedo, _, ids = cam.render(state)
    assert (ids == 0).mean() > 0.9
    assert albedo[ids == 0].std() > 0.05                    # the image's structure is on the wall
    a = cam.capture(state, 1.0, 5.0, np.random.default_rng(42))
    b = cam.capture(state, 1.0, 5.0, np.random.default_rng(42))
    c = cam.capture(state, 1.0, 5.0, np.random.default_rng(43))
    assert np.array_equal(a.depth_m, b.depth_m, equal_nan=True) and np.array_equal(a.left_grey, b.left_grey)
    assert not np.array_equal(a.left_grey, c.left_grey)


def test_scene_files_json_and_toml(tmp_path):
    import json

    from sitl.scene import load_scene
    j = tmp_path / "s.json"
    j.write_text(json.dumps({"name": "j", "primitive": [
        {"kind": "box", "center": [4, 0, -1], "size": [1, 1, 1], "texture": {"kind": "image", "path": "missing.png"}}]}))
    with pytest.raises(DataError, match="missing.png"):
        load_scene(j)
    t = tmp_path / "s.toml"
    t.write_text('name = "t"\n[[primitive]]\nkind = "plane"\npoint = [2, 0, 0]\nnormal = [-1, 0, 0]\n')
    s = load_scene(t)
    assert s.name == "t" and cast(s, np.zeros(3), np.array([[1, 0, 0]], np.float32))[0][0] == pytest.approx(2.0)
    (tmp_path / "bad.toml").write_text("[[primitive]\n")
    with pytest.raises(DataError, match="not valid TOML"):
        load_scene(tmp_path / "bad.toml")


@pytest.mark.parametrize("name, ahead_m", [("park", 18.0), ("street", 16.0)])
def test_outdoor_scenes_are_where_their_files_say(name, ahead_m):
    # The outdoor validation (park) and training (street) scenes, docs/models.md: from 1.5 m up at the
    # origin, looking north, the ground's Z below the centre row follows 1.5 m / tan(angle below the
    # axis), the building front stands ahead_m away above the horizon, and nothing of the scene lies
    # inside the free space its poses use, at either end of their yaw range.
    from sitl.training_views import POSES, ZED_640x360, render_pair
    from sitl.dataset import POSE_RANGES
    scene = get_scene(name)
    depth, left, right = render_pair(scene, 0.0, 0.0, 0.0, 1.5)
    k = ZED_640x360
    row = 300
    assert depth[row, 320] == pytest.approx(1.5 * k.fy / (row - k.cy), rel=1e-3)
    assert depth[150, 320] == pytest.approx(ahead_m, rel=1e-3)
    assert POSE_RANGES[name] == POSES[name]       # the dataset generator draws from the same free space
    (x0, x1), (y0, y1), (a0, a1), (h0, _) = POSES[name]
    for x in (x0, x1):
        for y in (y0, y1):
            for yaw_deg in (a0, 0.0, a1):
                d, *_ = render_pair(scene, x, y, math.radians(yaw_deg), h0)
                assert np.nanmin(d[:int(k.cy) - 5]) > 1.0   # above the horizon: no primitive within 1 m


def test_sim_views_do_not_depend_on_how_the_scene_is_rendered(monkeypatch):
    """The poses and light of `companion eval` / `train`'s views come from the seed alone: rendered
    darker (the sensor's Poisson draws then take other values), the same seed shows the same views."""
    import dataclasses
    import sitl.scene
    from sitl.training_views import sim_samples
    intr = Intrinsics(40.0, 40.0, 79.5, 44.5, 160, 90, 0.12)
    first = sim_samples("room", 3, (1.0, 30.0), 5, intr)
    plain = sitl.scene.get_scene

    def darker(name):
        s = plain(name)
        return dataclasses.replace(s, primitives=[dataclasses.replace(p, reflectance=p.reflectance * 0.5)
                                                  for p in s.primitives])
    monkeypatch.setattr(sitl.scene, "get_scene", darker)
    second = sim_samples("room", 3, (1.0, 30.0), 5, intr)
    for a, b in zip(first, second):
        assert np.array_equal(a.gt_depth_m, b.gt_depth_m, equal_nan=True)
        assert not np.array_equal(a.frame.left_grey, b.frame.left_grey)


def test_periodic_false_textures_do_not_repeat_and_bad_values_name_the_key():
    u, v = np.meshgrid(np.linspace(0.0, 3.0, 200, dtype=np.float32), np.linspace(0.0, 2.0, 100, dtype=np.float32))
    fp = np.full(u.shape, 0.004, np.float32)
    for kind, extra in (("noise", {"seed": 3}),
                        ("image", {"path": str(need_set("middlebury2014") / "Teddy" / "im0.png")})):
        tiled = make_texture({"kind": kind, "size_m": 1.0, **extra})
        free = make_texture({"kind": kind, "size_m": 1.0, "periodic": False, **extra})
        # one tile over, the tiled pattern is itself again; the non-periodic one is not
        assert np.allclose(tiled.sample(u + 1.0, v, fp), tiled.sample(u, v, fp), atol=1e-3)
        a, b = free.sample(u, v, fp).ravel(), free.sample(u + 1.0, v + 1.0, fp).ravel()
        assert np.corrcoef(a, b)[0, 1] < 0.7
        assert 0.7 < free.sample(u, v, fp).std() / tiled.sample(u, v, fp).std() < 1.3   # same contrast
    with pytest.raises(DataError, match="periodic = 'no'"):
        make_texture({"kind": "noise", "periodic": "no"}, "primitive 0 (wall) texture")
    with pytest.raises(DataError, match="primitive 0 .wall. texture: periodic = false is for kind 'noise', 'image' or 'bricks', not 'checker'"):
        make_texture({"kind": "checker", "periodic": False}, "primitive 0 (wall) texture")
    with pytest.raises(DataError, match="primitive 0 .wall. texture: rows = 7: non-periodic bricks need an even number"):
        make_texture({"kind": "bricks", "rows": 7, "periodic": False}, "primitive 0 (wall) texture")


def test_non_periodic_bricks_keep_the_mortar_grid_and_give_each_brick_its_own_tone():
    spec = {"kind": "bricks", "size_m": 2.4, "rows": 12, "seed": 32}
    tiled, free = make_texture(spec), make_texture({**spec, "periodic": False})
    # brick centres (course 0.2 m, brick 0.4 m; odd courses shifted by half a brick), 3 tiles wide
    course = np.arange(36)
    v = (course + 0.5) * 0.2
    u = np.arange(18)[None, :] * 0.4 + 0.2 - 0.2 * (course[:, None] % 2)
    v = np.broadcast_to(v[:, None], u.shape).astype(np.float32)
    u = u.astype(np.float32)
    fp = np.full(u.shape, 0.004, np.float32)
    t, f = tiled.sample(u, v, fp), free.sample(u, v, fp)
    assert np.allclose(tiled.sample(u + 2.4, v, fp), t, atol=1e-3)       # the tile repeats every 2.4 m
    assert np.corrcoef(free.sample(u + 2.4, v, fp).ravel(), f.ravel())[0, 1] < 0.3
    assert 0.7 < f.std() / t.std() < 1.3 and abs(f.mean() - t.mean()) < 0.05   # the same tones, drawn anew
    mortar_u = np.float32(0.4) * np.arange(1, 12, dtype=np.float32)             # vertical joints of course 0
    mortar = free.sample(mortar_u, np.full(11, 0.1, np.float32), np.full(11, 0.004, np.float32))
    assert np.allclose(mortar, -1.0, atol=0.05)                                  # the grid is unchanged
    far = free.sample(u, v, np.full(u.shape, 0.5, np.float32))                   # a pixel over 2 courses
    assert far.std() < 0.05 * f.std() + 1e-3                                     # averages the tones out


@pytest.mark.parametrize("periodic", [True, False])
def test_a_brick_wall_12_m_away_aliases_only_when_its_bricks_repeat(periodic):
    """The yard's wall: 2.4 m tiles of bricks, 53 px at 12 m. Tiled, SGBM matches part of it one tile
    off in the dark (the 0.56 m phantom on the yard's pad); with every brick's own tone it does not."""
    scene = _scene({"kind": "plane", "point": [12, 0, 0], "normal": [-1, 0, 0], "reflectance": 0.45,
                    "texture": {"kind": "bricks", "size_m": 2.4, "contrast": 0.55, "rows": 12, "seed": 32,
                                "periodic": periodic}})
    cam = StereoCamera(scene)
    fb = cam.intrinsics.fx * cam.intrinsics.baseline_m
    frame = cam.capture(VehicleState(0.0, (0.0, 0.0, -1.0)), 0.0, 3.0, np.random.default_rng(0))
    ok = np.isfinite(frame.depth_m) & np.isfinite(frame.truth_m)
    err_px = fb / frame.depth_m[ok] - fb / frame.truth_m[ok]
    aliased = np.abs(err_px - cam.intrinsics.fx * 2.4 / 12.0) < 2.0
    if periodic:
        assert aliased.mean() > 0.05
    else:
        assert aliased.sum() == 0 and (np.abs(err_px) > 3.0).mean() < 0.002 and ok.mean() > 0.5


@pytest.mark.parametrize("periodic", [True, False])
def test_a_far_wall_aliases_at_its_tile_period_only_when_the_texture_repeats(periodic):
    """A flat wall 15 m away, 1.6 m tiles: at 640x360 one tile spans 28 px, inside SGBM's 64. In the
    dark SGBM matches part of a repeating wall one tile off (disparity 28 + 2 px: a phantom at 1 m);
    the same wall without a period has no such matches (docs/simulation.md, "Limits")."""
    scene = _scene({"kind": "plane", "point": [15, 0, 0], "normal": [-1, 0, 0], "reflectance": 0.5,
                    "texture": {"kind": "noise", "size_m": 1.6, "contrast": 0.8, "seed": 42, "periodic": periodic}})
    cam = StereoCamera(scene)
    fb = cam.intrinsics.fx * cam.intrinsics.baseline_m
    err_px = []
    for seed in range(3):                       # three exposures: the share varies 2-17 % between them
        frame = cam.capture(VehicleState(0.0, (0.0, 0.0, -1.0)), 0.0, 3.0, np.random.default_rng(seed))
        ok = np.isfinite(frame.depth_m) & np.isfinite(frame.truth_m)
        assert ok.mean() > 0.4
        err_px.append(fb / frame.depth_m[ok] - fb / frame.truth_m[ok])
    err_px = np.concatenate(err_px)
    gross = np.abs(err_px) > 3.0
    aliased = np.abs(err_px - cam.intrinsics.fx * 1.6 / 15.0) < 2.0    # one tile (28 px) off
    if periodic:
        assert aliased.mean() > 0.03 and aliased.sum() > 0.8 * gross.sum()
    else:
        assert gross.mean() < 0.002


def _ground(texture_filter):
    return scene_from_dict({"name": "ground", "background": 0.02, "texture_filter": texture_filter, "primitive": [
        {"kind": "plane", "point": [0, 0, 0], "normal": [0, 0, -1], "reflectance": 0.25,
         "texture": {"kind": "noise", "size_m": 1.5, "contrast": 0.45, "beta": 0.8, "seed": 41}}]})


@pytest.mark.parametrize("texture_filter", ["isotropic", "anisotropic"])
def test_grazing_ground_keeps_its_texture_only_with_the_anisotropic_filter(texture_filter):
    """A level camera 1.5 m over textured ground, 30 lux: at 3.5-5.5 m a pixel's footprint is 2-4 times
    longer along the ray than across. Filtered for the long axis (one isotropic lookup) the texture
    across is blurred away and SGBM gets about a third of the ground within 0.5 px; with lookups
    along the footprint, each filtered for the short axis, it gets most (docs/simulation.md, "Limits")."""
    cam = StereoCamera(_ground(texture_filter))
    fb = cam.intrinsics.fx * cam.intrinsics.baseline_m
    within = []
    for seed in range(2):
        frame = cam.capture(VehicleState(0.0, (0.0, 0.0, -1.5)), 0.0, 30.0, np.random.default_rng(seed))
        band = np.isfinite(frame.truth_m) & (frame.truth_m > 3.5) & (frame.truth_m < 5.5)
        ok = band & np.isfinite(frame.depth_m) & (frame.depth_m > 0)
        assert ok.sum() > 0.7 * band.sum()
        within.append(np.abs(fb / frame.depth_m[ok] - fb / frame.truth_m[ok]) < 0.5)
    share = np.concatenate(within).mean()
    if texture_filter == "anisotropic":
        assert share > 0.75
    else:
        assert share < 0.5


def test_anisotropic_filter_changes_only_oblique_views_and_bad_values_name_the_key():
    # A wall straight ahead: where the footprint is under 1.5 times longer than wide (the centre of
    # the view), the anisotropic filter is the isotropic lookup exactly; toward the edges it differs.
    wall = {"kind": "plane", "point": [4, 0, 0], "normal": [-1, 0, 0], "reflectance": 0.5,
            "texture": {"kind": "noise", "size_m": 1.0, "seed": 5}}
    views = []
    for texture_filter in ("isotropic", "anisotropic"):
        scene = scene_from_dict({"name": "w", "texture_filter": texture_filter, "primitive": [wall]})
        views.append(render(scene, RES_640x360, BODY_FROM_OPTICAL, np.array([0.0, 0.0, -1.0]))[1])
    u, v = _rays(RES_640x360)
    head_on = 1.0 / np.sqrt(1.0 + u * u + v * v) > 0.7
    np.testing.assert_array_equal(views[0][head_on], views[1][head_on])
    assert np.abs(views[0] - views[1])[~head_on].max() > 0.01
    with pytest.raises(DataError, match="scene <dict>: texture_filter = 'aniso': must be one of isotropic, anisotropic"):
        scene_from_dict({"texture_filter": "aniso", "primitive": [wall]})
