"""The report's 3D view: the mesh, its colour modes and the camera path inlined in the page, no
external URL, and a headless browser that draws it."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from conftest import PLANE_K as K
from conftest import PLANE_SIZE as SIZE
from conftest import plane_mesh
from mapsam import labels as nyu40
from mapsam.data.scannet import Scene
from mapsam.io import read_rgb
from mapsam.report import browser, map_view
from mapsam.report.build import write_report
from mapsam.report.results import load_results

WALL, FLOOR = nyu40.ID["wall"], nyu40.ID["floor"]


def test_refinement_changes_are_counted_where_the_frames_see_the_vertex(plane_run):
    run, scene_dir, metrics = plane_run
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


def test_report_inlines_the_3d_view_with_no_external_url(plane_run):
    run, _, _ = plane_run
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
def test_headless_chromium_draws_the_mesh_in_the_canvas(plane_run, tmp_path):
    run, _, _ = plane_run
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
