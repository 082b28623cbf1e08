"""The synthetic scene generator: readable scenes, geometry and labels that agree across views,
determinism, realistic camera paths, the domain styles and clear errors. Scenes are tiny."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest

from mapsam import labels as nyu40
from mapsam.camera import backproject, project
from mapsam.cli import main
from mapsam.data import Scene
from mapsam.data.synthetic import DOMAINS, generate_scene, regenerate, write_preview
from mapsam.data.synthetic.generate import STRUCTURE, build_scene, camera_intrinsics
from mapsam.data.synthetic.sensor import SensorConfig, depth_sigma, exposure_gains
from mapsam.data.synthetic.style import (
    DomainStyle,
    check_style,
    get_style,
    style_from_dict,
    style_to_dict,
)
from mapsam.data.synthetic.trajectory import TrajectoryConfig, clearance_map, make_trajectory
from mapsam.errors import InputError

SIZE = (80, 60)


def tree_hash(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def clean_and_noisy(tmp_path_factory) -> tuple[Path, Path]:
    """The same living room twice (10 frames): without and with sensor noise."""
    base = tmp_path_factory.mktemp("synthetic")
    kw = dict(
        domain="source",
        frames=10,
        seed=7,
        color_size=SIZE,
        room_type="living_room",
        show_progress=False,
    )
    return (
        generate_scene(base / "clean", noise=False, **kw),
        generate_scene(base / "noisy", noise=True, **kw),
    )


def _reproject(scene: Scene, a: int, b: int):
    """Frame a's depth pushed into frame b: b's pixels, predicted z and a's valid pixel mask."""
    fa, fb = scene.frame(a), scene.frame(b)
    valid = fa.depth > 0
    pts = backproject(fa.depth.astype(np.float64), fa.K_depth, fa.pose)[valid]
    uv, z = project(pts, fb.K_depth, fb.pose)
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    h, w = fb.depth.shape
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return fa, fb, valid, u[inside], v[inside], z[inside], inside


def test_geometry_and_labels_agree_across_frames(clean_and_noisy):
    clean, noisy = clean_and_noisy
    scene = Scene(clean, size=None)
    fa, fb, valid, u, v, z, inside = _reproject(scene, 0, 6)
    zb = fb.depth[v, u]
    same = (zb > 0) & (np.abs(zb - z) < 0.01 + 0.01 * z)  # exact depth: mm + sub-pixel slope
    assert inside.mean() > 0.5 and same.mean() > 0.6
    gt_a = fa.gt[valid][inside][same]
    gt_b = fb.gt[v[same], u[same]]
    assert (gt_a == gt_b).mean() >= 0.95
    assert len(np.unique(gt_a)) >= 3
    # with noise on, the same surfaces disagree only as much as the noise model allows
    nb = Scene(noisy, size=None).frame(6)
    in_range = z[same] < 4.0  # farther, the sensor's range ends (holes, by design)
    measured = nb.depth[v[same], u[same]][in_range]
    ref = z[same][in_range]
    seen = measured > 0
    assert seen.mean() > 0.6  # holes exist, but most of a surface is measured
    sigma = depth_sigma(ref[seen], SensorConfig())
    err = np.abs(measured[seen] - ref[seen])
    assert np.mean(err < 4 * sigma + 0.01 + 0.01 * ref[seen]) > 0.95
    assert np.any(nb.depth != fb.depth)  # and the noise is there


def test_scene_reads_back_with_exact_gt(clean_and_noisy, capsys):
    for root in clean_and_noisy:
        scene = Scene(root, size=None)
        assert len(scene) == 10 and scene.label_space == "nyu40" and scene.has_gt
        assert scene.meta["domain"] == "source" and scene.meta["recipe"] == "recipe.json"
        classes, objects = set(), []
        for frame in scene:
            assert frame.rgb.shape == (60, 80, 3) and frame.depth.shape == (60, 80)
            assert frame.has_valid_pose and frame.gt.max() <= 40
            ids = np.unique(frame.gt)
            classes |= set(ids.tolist())
            objects.append(np.sum(~np.isin(ids, STRUCTURE) & (ids > 0)))
        assert len(classes - {0}) >= 5
        assert np.mean(objects) >= 2  # the camera looks at furniture, not at bare walls
        np.testing.assert_allclose(scene.K_color, camera_intrinsics(SIZE))
        assert main(["info", str(root), "--size", "80x60", "--json"]) == 0
    assert '"label_space": "nyu40"' in capsys.readouterr().out


def test_same_seed_same_bytes_and_recipe_regenerates(tmp_path):
    kw = dict(domain="target-C", frames=4, seed=3, color_size=(64, 48), show_progress=False)
    a = tree_hash(generate_scene(tmp_path / "a", **kw))
    b = tree_hash(generate_scene(tmp_path / "b", **kw))
    assert a == b and len(a) == 4 * 4 + 4  # colour, depth, pose, label per frame + 4 files
    c = tree_hash(regenerate(tmp_path / "a" / "recipe.json", tmp_path / "c", show_progress=False))
    assert c == a
    d = tree_hash(generate_scene(tmp_path / "d", **{**kw, "workers": 2}))
    assert d == a  # splitting frames over processes changes nothing
    e = tree_hash(generate_scene(tmp_path / "e", **{**kw, "seed": 4}))
    assert e != a


def test_scannet_colour_size_with_own_depth_intrinsics(tmp_path):
    root = generate_scene(
        tmp_path / "s",
        frames=2,
        seed=1,
        color_size=(1296, 968),
        depth_size=(640, 480),
        show_progress=False,
    )
    scene = Scene(root, size=None, register_depth=False)
    assert scene.color_size == (1296, 968) and scene.depth_size == (640, 480)
    np.testing.assert_allclose(scene.K_color_native, camera_intrinsics((1296, 968)))
    np.testing.assert_allclose(scene.K_depth_native, camera_intrinsics((640, 480)))
    # registered into the colour camera, depth lines up with the labels of the colour image
    reg = Scene(root, size=(320, 240))
    frame = reg[0]
    assert frame.depth.shape == frame.gt.shape == (240, 320)
    assert (frame.depth > 0).mean() > 0.5


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"domain": "mars"}, "unknown domain 'mars'"),
        ({"color_size": (8, 8)}, "color_size 8x8"),
        ({"color_size": (640, 480), "depth_size": (640, 640)}, "same aspect ratio"),
        ({"color_size": "640by480"}, "expected WIDTHxHEIGHT"),
        ({"frames": 0}, "frames must be a positive integer"),
        ({"room_type": "garage"}, "unknown room type 'garage'"),
    ],
)
def test_bad_input_is_a_clear_error(tmp_path, kwargs, message):
    with pytest.raises(InputError, match=message):
        generate_scene(tmp_path / "x", show_progress=False, **kwargs)
    assert not (tmp_path / "x").exists()


def test_cli_generate_writes_scenes_preview_and_record(tmp_path, capsys):
    out = tmp_path / "gen"
    argv = [
        "generate",
        str(out),
        "--domain",
        "target-A",
        "--scenes",
        "2",
        "--frames",
        "3",
        "--color-size",
        "64x48",
        "--depth-size",
        "64x48",
        "--preview",
    ]
    assert main(argv) == 0
    scenes = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert scenes == ["target-A_0000", "target-A_0001"]
    assert (out / "target-A_0000" / "preview.png").stat().st_size > 1000
    assert tree_hash(out / "target-A_0000") != tree_hash(out / "target-A_0001")
    assert main(["generate", str(tmp_path / "bad"), "--domain", "nope"]) == 2
    assert "unknown domain" in capsys.readouterr().err


def test_preview_sheet_has_three_columns(clean_and_noisy, tmp_path):
    import cv2

    path = write_preview(clean_and_noisy[1], tmp_path / "p.png", rows=3)
    sheet = cv2.imread(str(path))
    assert sheet.shape[1] == 3 * 240 and sheet.shape[0] > 3 * 180


def test_rooms_hold_many_classes_without_intersections():
    classes: set[str] = set()
    for seed, kind in enumerate(["bedroom", "living_room", "office", "kitchen", "bathroom"] * 2):
        scene = build_scene(get_style("source" if seed % 2 else "target-A"), seed, kind)
        classes |= {nyu40.NAMES[c] for c in scene.instance_class[1:]}
        floor = [
            (lo, hi)
            for (lo, hi), c in zip(scene.boxes, scene.box_classes, strict=True)
            if lo[2] < 0.05 and c != "floormat"
        ]
        for i, (lo_a, hi_a) in enumerate(floor):
            for lo_b, hi_b in floor[i + 1 :]:
                overlap = np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0, None)
                assert overlap.min() <= 0.003  # touching (within 3 mm) is not intersecting
        lo, hi = scene.layout.bounds
        assert min(hi[:2] - lo[:2]) >= 3.0 and max(hi[:2] - lo[:2]) <= 8.0
    assert len(classes - {"wall", "floor", "ceiling", "door", "window"}) >= 14


def test_camera_moves_like_a_handheld_scan():
    cfg = TrajectoryConfig()
    scene = build_scene(get_style("source"), 5, "living_room")
    poses = make_trajectory(
        scene.layout, scene.boxes, scene.interest, 300, np.random.default_rng(0), cfg
    )
    pos = poses[:, :3, 3]
    speed = np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1) * cfg.fps
    assert speed.max() <= cfg.max_speed + 0.02 and speed.mean() > 0.05
    forward = poses[:, :3, 2]
    turn = np.degrees(np.arccos(np.clip(np.sum(forward[1:] * forward[:-1], 1), -1, 1)))
    assert turn.max() < cfg.max_turn_deg + 1.0
    assert pos[:, 2].min() >= 1.2 and pos[:, 2].max() <= 1.8
    dist, origin = clearance_map(scene.layout, scene.boxes)
    ij = ((pos[:, :2] - origin) / 0.05).astype(int)[:, ::-1]
    assert dist[ij[:, 0], ij[:, 1]].min() >= cfg.min_clearance - 0.08
    assert np.all(forward[:, 2] < 0.2)  # looking level or down at the room


def test_domain_styles_differ_and_round_trip():
    assert set(DOMAINS) >= {"source", "target-A", "target-B", "target-C"}
    source = DOMAINS["source"]
    for name, style in DOMAINS.items():
        assert style.name == name and check_style(style) is style
        assert style_from_dict(style_to_dict(style)) == style
        if name != "source":
            assert not set(style.wall_colors) & set(source.wall_colors)
            assert set(style.wall_patterns) != set(source.wall_patterns)
            assert style.lamp_color != source.lamp_color
            assert style.shape_variants["chair"] != source.shape_variants["chair"]
    bad = dataclasses.replace(DomainStyle(), wall_patterns=("velvet",))
    with pytest.raises(InputError, match="wall_patterns"):
        get_style(bad)
    with pytest.raises(InputError, match="unknown parameter"):
        style_from_dict({"name": "x", "sparkle": 1})


def test_exposure_drifts_by_the_same_small_amount_in_short_and_long_scenes():
    # The drift once was scaled by its spread over the scene's own frames, which is nearly zero
    # in a short scene: 16-frame scenes came out black or white.
    cfg = SensorConfig()
    for frames in (4, 16, 300):
        logs = np.concatenate(
            [np.log(exposure_gains(frames, np.random.default_rng(s), cfg, 15.0)) for s in range(60)]
        )
        assert np.abs(logs).max() < 5 * cfg.exposure_jitter
        assert 0.5 * cfg.exposure_jitter < logs.std() < 1.5 * cfg.exposure_jitter
    gains = exposure_gains(300, np.random.default_rng(0), cfg, 15.0)
    assert np.abs(np.diff(np.log(gains))).max() < 0.01  # a slow drift, not flicker
    assert np.all(exposure_gains(5, np.random.default_rng(0), SensorConfig(noise=False), 15.0) == 1)
