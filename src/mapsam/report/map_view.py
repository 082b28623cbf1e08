"""The report's 3D view: each scene's semantic mesh and camera path in a small WebGL viewer.

The viewer (``map_view.js``, ~8 kB, no library) and the meshes are inlined, so the page stays
one file that opens offline. A mesh is coloured three ways, switched in the page: by its fused
NYU40 class, by the map's confidence in it, and by how often refinement changed the label of
the pixels that see it (the refined labels against the pseudo-labels, over the refined frames).
Meshes above ``MAX_VERTICES`` are decimated by vertex clustering, and the page says so.
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from mapsam import labels as nyu40
from mapsam.data.label_folder import depth_path, label_path, read_labels
from mapsam.data.scannet import Scene
from mapsam.io import read_single_channel
from mapsam.mapping.mesh import Mesh
from mapsam.pipeline.layout import MESH_FILE, SceneRun

MAX_VERTICES = 150_000
"""Above this a mesh is decimated for the page (a 100k-vertex mesh is ~2.5 MB inlined)."""
STYLE = """#mapview .legend span{display:inline-block;margin:2px 8px 2px 0;font-size:12px}
#mapview .legend i{display:inline-block;width:12px;height:12px;margin-right:4px;
vertical-align:middle;border:1px solid #888}#mv-canvas{border:1px solid #ccc;cursor:grab;
max-width:100%}#mapview .controls{margin:.3em 0}#mapview .note{color:#666;font-size:12px}"""
SEEN_TOLERANCE = 0.1
"""A vertex counts as seen by a frame when within this many metres of its rendered depth."""


@dataclass
class MapView:
    """One scene's mesh as the viewer draws it."""

    name: str
    vertices: np.ndarray
    """(V, 3) float32 metres."""
    faces: np.ndarray
    """(F, 3) uint32."""
    colours: dict[str, np.ndarray]
    """Colour mode -> (V, 3) uint8."""
    path: np.ndarray
    """(N, 3) float32 camera centres in frame order."""
    up: np.ndarray
    """(3,) the world's up: the mean of the cameras' up directions."""
    ids: list[int]
    """The NYU40 ids on the mesh (the class legend)."""
    notes: list[str] = field(default_factory=list)


def decimate(mesh: Mesh, max_vertices: int) -> Mesh:
    """Vertex clustering on a grid coarse enough for ``max_vertices``: each cell's vertices
    become their mean, taking the most common label; faces that collapse are dropped."""
    if len(mesh.vertices) <= max_vertices:
        return mesh
    lo = mesh.vertices.min(0)
    cell = float(np.ptp(mesh.vertices, 0).max()) / 512
    while True:
        keys = np.floor((mesh.vertices - lo) / cell).astype(np.int64)
        _, inverse = np.unique(keys, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        count = int(inverse.max()) + 1
        if count <= max_vertices:
            break
        cell *= 1.25
    sums = np.zeros((count, 3))
    np.add.at(sums, inverse, mesh.vertices)
    verts = (sums / np.bincount(inverse, minlength=count)[:, None]).astype(np.float32)
    votes = np.zeros((count, nyu40.NUM_CLASSES + 1), np.int32)
    np.add.at(votes, (inverse, mesh.labels), 1)
    faces = inverse[mesh.faces]
    a, b, c = faces.T
    faces = faces[(a != b) & (b != c) & (a != c)]
    conf = None
    if mesh.confidence is not None:
        conf = np.bincount(inverse, mesh.confidence, count) / np.bincount(inverse, minlength=count)
    return Mesh(verts, faces.astype(np.int32), votes.argmax(1).astype(np.uint8), conf)


def refinement_changes(
    vertices: np.ndarray, scene: Scene, pseudo: Path, refined: Path
) -> np.ndarray | None:
    """Per vertex, the share of the refined frames seeing it (by the pseudo folder's rendered
    depth) whose refined label differs from the pseudo-label there; NaN where no frame sees it,
    None when the folders hold no frame with both."""
    changed = np.zeros(len(vertices))
    seen = np.zeros(len(vertices))
    K = scene.K_color
    w, h = scene.working_size
    frames = sorted(int(p.stem) for p in Path(refined).glob("*.png") if p.stem.isdigit())
    used = 0
    for i in frames:
        if not (label_path(pseudo, i).is_file() and depth_path(pseudo, i).is_file()):
            continue
        pose = scene.read_pose(i)
        if not np.isfinite(pose).all():
            continue
        cam = (vertices - pose[:3, 3]) @ pose[:3, :3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(K[0, 0] * cam[:, 0] / z + K[0, 2]).astype(np.int64)
            v = np.round(K[1, 1] * cam[:, 1] / z + K[1, 2]).astype(np.int64)
        inside = np.flatnonzero((z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h))
        depth = read_single_channel(depth_path(pseudo, i), (np.uint16,), "rendered depth")
        d = depth[v[inside], u[inside]] / 1000.0
        inside = inside[(d > 0) & (np.abs(d - z[inside]) < SEEN_TOLERANCE)]
        before = read_labels(pseudo, i)[v[inside], u[inside]]
        after = read_labels(refined, i)[v[inside], u[inside]]
        seen[inside] += 1
        changed[inside] += before != after
        used += 1
    if not used:
        return None
    with np.errstate(invalid="ignore"):
        return changed / seen


def _ramp(values: np.ndarray, low: tuple, high: tuple) -> np.ndarray:
    """``values`` in [0, 1] (NaN grey) as colours from ``low`` to ``high``."""
    t = np.clip(np.nan_to_num(values, nan=0.0), 0, 1)[:, None]
    out = (np.array(low) * (1 - t) + np.array(high) * t).astype(np.uint8)
    out[np.isnan(values)] = (200, 200, 200)
    return out


def scene_view(run_root: Path, metrics: dict, scene_dir: Path, size) -> MapView | None:
    """The view of one scene of a run from its metrics record; None when it has no mesh."""
    voxel = metrics.get("voxel_size")
    if voxel is None:
        return None
    mesh_path = SceneRun(run_root, metrics["scene"]).map(voxel) / MESH_FILE
    if not mesh_path.is_file():
        return None
    full = Mesh.read_ply(mesh_path)
    if len(full.faces) == 0:
        return None
    mesh = decimate(full, MAX_VERTICES)
    notes = [f"{len(mesh.vertices):,} vertices, {len(mesh.faces):,} faces"]
    if len(mesh.vertices) < len(full.vertices):
        notes[0] += f" (decimated from {len(full.vertices):,} vertices for the page)"
    colours = {"class": mesh.colors}
    if mesh.confidence is not None:
        # The fused posterior saturates; spread its top end (1 - c on a log scale, 1e-4 .. 0.5).
        doubt = np.log10(np.clip(1 - mesh.confidence, 1e-4, 0.5))
        colours["confidence"] = _ramp((doubt - np.log10(0.5)) / -np.log10(0.5e4), (230, 60, 40),
                                      (40, 90, 200))  # fmt: skip
    scene = Scene(scene_dir, size=size)
    dirs = metrics.get("dirs", {})
    if dirs.get("pseudo") and dirs.get("refined"):
        share = refinement_changes(
            mesh.vertices, scene, run_root / dirs["pseudo"], run_root / dirs["refined"]
        )
        if share is not None:
            colours["changed by refinement"] = _ramp(share, (225, 225, 225), (200, 20, 160))
            seen = ~np.isnan(share)
            if seen.any():
                notes.append(
                    f"refinement changed the label on {100 * np.mean(share[seen] > 0.5):.1f}% of "
                    "the vertices the refined frames see (more than half of their views)"
                )
    poses = [scene.read_pose(i) for i in scene.frame_ids]
    poses = [p for p in poses if np.isfinite(p).all()]
    path = np.array([p[:3, 3] for p in poses], np.float32).reshape(-1, 3)
    up = -np.mean([p[:3, 1] for p in poses], 0) if poses else np.array([0.0, 0.0, 1.0])
    ids = sorted(int(i) for i in np.unique(mesh.labels) if i)
    faces = mesh.faces.astype(np.uint32)
    return MapView(metrics["scene"], mesh.vertices, faces, colours, path, up, ids, notes)


def run_views(res) -> list[MapView]:
    """The views of every scene of a run (or of an experiment's first cell with a mesh)."""
    if not res.scenes:
        return []
    size = tuple(res.config["frames"]["size"])
    views = []
    for scene in res.scenes:
        for cell in res.cells:
            metrics = cell.per_scene.get(scene)
            view = metrics and scene_view(res.root, metrics, Path(res.scene_dirs[scene]), size)
            if view:
                views.append(view)
                break
    return views


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode()


def view_html(views: list[MapView]) -> str:
    """The viewer's HTML: a canvas, its controls and legend, the meshes and the script."""
    data = [
        {
            "name": v.name,
            "vertices": _b64(v.vertices.astype("<f4")),
            "faces": _b64(v.faces.astype("<u4")),
            "colours": {k: _b64(c) for k, c in v.colours.items()},
            "path": _b64(v.path.astype("<f4")),
            "up": [float(x) for x in v.up],
            "classes": [[nyu40.NAMES[i], [int(c) for c in nyu40.PALETTE[i]]] for i in v.ids],
            "notes": v.notes,
        }
        for v in views
    ]
    script = resources.files("mapsam.report").joinpath("map_view.js").read_text()
    options = "".join(f"<option>{html.escape(v.name)}</option>" for v in views)
    return (
        f"<style>{STYLE}</style><div id='mapview'><div class='controls'>"
        f"<select id='mv-scene'>{options}</select> <select id='mv-mode'></select> "
        "<span class='note'>drag: turn, shift-drag: move, wheel: zoom; black: camera path "
        "(green dot: first frame)</span></div>"
        "<canvas id='mv-canvas' width='960' height='600'></canvas>"
        "<div id='mv-legend' class='legend'></div><p id='mv-notes' class='note'></p></div>"
        f"<script>const MAPSAM_VIEWS={json.dumps(data)};\n{script}</script>"
    )
