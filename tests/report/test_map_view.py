"""The report's 3D view: the mesh, its colour modes and the camera path inlined in the page, no
external URL, and a headless browser that draws it."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from mapsam import labels as nyu40
from mapsam.data import Frame, SceneWriter
from mapsam.data.label_folder import write_depth, write_labels
from mapsam.data.scannet import Scene
from mapsam.io import read_rgb
from mapsam.mapping.mesh import Mesh
from mapsam.pipeline.layout import MESH_FILE, SceneRun
from mapsam.report import browser, map_view
from mapsam.report.build import write_report
from mapsam.report.results import load_results

SIZE = (64, 48)
K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
WALL, FLOOR = nyu40.ID["wall"], nyu40.ID["floor"]


def plane_mesh(n: int = 40) -> Mesh:
    """A grid on the plane z = 2 m in front of the cameras: wall above y = 0, floor below."""
    x, y = np.meshgrid(np.linspace(-1.6, 1.6, n), np.linspace(-0.9, 0.9, n))
    verts = np.stack([x.ravel(), y.ravel(), np.full(n * n, 2.0)], 1).astype(np.float32)
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    faces = np.concatenate([np.stack([i, i + 1, i + n], 1), np.stack([i + 1, i + n + 1, i + n], 1)])
    labels = np.where(verts[:, 1] < 0, WALL, FLOOR).astype(np.uint8)
    return Mesh(verts, faces.astype(np.int32), labels, np.linspace(0.4, 1, n * n, dtype=np.float32))


@pytest.fixture
def view_run(tmp_path):
    """A run folder by hand: one scene looking at a plane 2 m away, its mesh, pseudo-labels (all
    wall) and refined labels (floor on the left half of every frame)."""
    scene_dir, run = tmp_path / "scene0000_00", tmp_path / "run"
    writer = SceneWriter(scene_dir, color_ext="png")
    out = SceneRun(run, scene_dir.name)
    pseudo, refined = out.pseudo(0.05), out.root / "refined_5cm_calc"
    for i in range(3):
        pose = np.eye(4)
        pose[0, 3] = 0.05 * i
        depth = np.full(SIZE[::-1], 2.0, np.float32)
        writer.write(Frame(i, np.zeros((*SIZE[::-1], 3), np.uint8), depth, pose, K, K))
        write_labels(pseudo, i, np.full(SIZE[::-1], WALL, np.uint8))
        write_depth(pseudo, i, depth)
        labels = np.full(SIZE[::-1], WALL, np.uint8)
        labels[:, : SIZE[0] // 2] = FLOOR
        write_labels(refined, i, labels)
    out.map(0.05).mkdir(parents=True)
    plane_mesh().write_ply(out.map(0.05) / MESH_FILE)
    metrics = {"scene": scene_dir.name, "voxel_size": 0.05, "strategy": "calc", "options": "x",
               "evaluation": {}, "timings": {},
               "dirs": {"pseudo": str(pseudo.relative_to(run)),
                        "refined": str(refined.relative_to(run))}}  # fmt: skip
    (run / "metrics.json").write_text(json.dumps({"scenes": {scene_dir.name: metrics}}))
    config = {"scenes": [str(scene_dir)], "frames": {"size": list(SIZE)}}
    (run / "config.json").write_text(json.dumps(config))
    return run, scene_dir, metrics


def test_refinement_changes_are_counted_where_the_frames_see_the_vertex(view_run):
    run, scene_dir, metrics = view_run
    mesh = plane_mesh()
    hidden = np.array([[0.0, 0.0, 3.0], [0.0, 0.0, -2.0]], np.float32)  # behind the plane, behind
    verts = np.concatenate([mesh.vertices, hidden])
    share = map_view.refinement_changes(
        verts, Scene(scene_dir, size=SIZE), run / metrics["dirs"]["pseudo"],
        run / metrics["dirs"]["refined"],
    )  # fmt: skip
    u = K[0, 0] * verts[:, 0] / verts[:, 2] + K[0, 2]  # the first frame's column
    v = K[1, 1] * verts[:, 1] / verts[:, 2] + K[1, 2]
    inside = (verts[:, 2] > 0) & (u > 2) & (u < SIZE[0] - 3) & (v > 1) & (v < SIZE[1] - 2)
    assert np.isnan(share[-2:]).all()  # never seen: occluded, behind the cameras
    assert (share[inside & (u < SIZE[0] / 2 - 3)] == 1).all()
    assert (share[inside & (u > SIZE[0] / 2 + 3)] == 0).all()
    assert np.isnan(share[np.abs(verts[:, 0]) > 1.4]).all()  # outside every frame


def test_decimation_bounds_the_vertices_and_keeps_the_labels_in_place():
    mesh = plane_mesh(200)
    small = map_view.decimate(mesh, 2000)
    assert 500 < len(small.vertices) <= 2000 and len(small.faces) > 500
    assert np.abs(small.vertices.min(0) - mesh.vertices.min(0)).max() < 0.1
    away = np.abs(small.vertices[:, 1]) > 0.05
    expected = np.where(small.vertices[:, 1] < 0, WALL, FLOOR)
    assert (small.labels[away] == expected[away]).all()
    assert small.confidence is not None and small.confidence.min() >= 0.4
    assert map_view.decimate(mesh, 10**6) is mesh


def test_report_inlines_the_3d_view_with_no_external_url(view_run):
    run, _, _ = view_run
    page = write_report(run)[0].read_text()
    assert "The semantic map in 3D" in page and "const MAPSAM_VIEWS=" in page
    views = json.loads(re.search(r"const MAPSAM_VIEWS=(.*?);\n", page).group(1))
    (view,) = views
    assert set(view["colours"]) == {"class", "confidence", "changed by refinement"}
    assert [name for name, _ in view["classes"]] == ["wall", "floor"]
    assert len(view["vertices"]) * 3 // 4 == 40 * 40 * 12  # base64 of (V, 3) float32
    assert len(view["path"]) * 3 // 4 == 3 * 12  # three camera centres
    np.testing.assert_allclose(view["up"], [0, -1, 0])  # the cameras' image up
    assert "http://" not in page and "https://" not in page and "<script src" not in page


@pytest.mark.skipif(
    browser.chromium() is None,
    reason="no Chromium on this machine (scripts/test.sh installs Debian's chromium where it "
    "can: apt-get install chromium)",
)
def test_headless_chromium_draws_the_mesh_in_the_canvas(view_run, tmp_path):
    run, _, _ = view_run
    page, shot = tmp_path / "view.html", tmp_path / "shot.png"
    page.write_text(
        "<!doctype html><html><head><meta charset='utf-8'></head><body style='margin:0'>"
        f"{map_view.view_html(map_view.run_views(load_results(run)))}</body></html>"
    )
    browser.screenshot(page, shot, (1000, 700))
    canvas = read_rgb(shot)[40:620, 10:950].reshape(-1, 3).astype(int)
    drawn = (np.abs(canvas - 255).sum(1) > 30).mean()
    assert drawn > 0.05, f"the canvas is blank ({100 * drawn:.2f}% of its pixels drawn)"
    # Shaded by a headlight, the mesh keeps its class colours' hue: some pixels are wall-blue.
    wall = nyu40.PALETTE[WALL].astype(float)
    ratio = canvas / np.maximum(canvas.max(1, keepdims=True), 1)
    assert (np.abs(ratio - wall / wall.max()).sum(1) < 0.08).mean() > 0.01
