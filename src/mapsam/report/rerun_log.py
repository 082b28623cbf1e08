"""Rerun recordings of mapsam's data: frames, poses, labels, the semantic mesh and scores.

Rerun (``rerun-sdk``, the ``view`` extra) is the logging viewer robotics projects use for RGB-D,
poses and maps. A scene ``S`` is logged under ``/S``::

    /S/camera                     the camera's pose (Transform3D) per frame
    /S/camera/image               its pinhole (intrinsics at the working size)
    /S/camera/image/rgb           the colour image (JPEG)
    /S/camera/image/depth         depth (millimetres)
    /S/camera/image/<labels>      deeplab, pseudo, refined, gt, live, keyframe: segmentation
                                  images, named and coloured by the NYU40 annotation context
    /S/mesh                       the semantic mesh (NYU40 vertex colours)
    /S/path                       the camera path
    /S/miou/<labels>              per-frame mIoU against GT, a time series

on the ``frame`` timeline (the frame id; the stream position online).
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from mapsam import labels as nyu40
from mapsam.camera import Size
from mapsam.data.label_folder import label_path, read_labels
from mapsam.data.scannet import Scene
from mapsam.errors import InputError
from mapsam.io import atomic_path
from mapsam.mapping.mesh import Mesh

INSTALL = "pip install 'mapsam[view]' (or: pip install rerun-sdk==0.47.0)"
TIMELINE = "frame"
LABEL_KINDS = ("deeplab", "pseudo", "refined")
"""The label folders of a run's scene, by the name its metrics record gives them."""


def import_rerun() -> Any:
    """The rerun module, or an InputError naming the install command."""
    try:
        import rerun
    except ImportError as e:
        raise InputError(f"the Rerun viewer's SDK is not installed: {INSTALL}") from e
    return rerun


class RerunLog:
    """One recording, written to ``save`` (an .rrd that appears only when the ``with`` block
    succeeds) or streamed to a viewer it spawns."""

    def __init__(self, application: str, save: Path | None = None) -> None:
        self.rr = rr = import_rerun()
        self.rec = rr.RecordingStream(f"mapsam-{application}")
        self._files = contextlib.ExitStack()
        if save is not None:
            self.rec.save(str(self._files.enter_context(atomic_path(save))))
        else:
            if sys.platform.startswith("linux") and not (
                os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
            ):
                raise InputError(
                    "no screen to show the Rerun viewer on (neither DISPLAY nor WAYLAND_DISPLAY "
                    "is set); give --save FILE.rrd and open it later with `rerun FILE.rrd`"
                )
            # the viewer ships in the same environment's bin/, which need not be on PATH
            here = str(Path(sys.executable).parent)
            if here not in os.environ.get("PATH", "").split(os.pathsep):
                os.environ["PATH"] = here + os.pathsep + os.environ.get("PATH", "")
            try:
                self.rec.spawn()
            except Exception as e:  # rerun raises its own errors when no viewer can start
                raise InputError(
                    f"cannot start the Rerun viewer ({e}); give --save FILE.rrd and open it "
                    "later with `rerun FILE.rrd`"
                ) from e
        classes = [(i, nyu40.NAMES[i], tuple(int(c) for c in nyu40.PALETTE[i]))
                   for i in range(nyu40.NUM_CLASSES + 1)]  # fmt: skip
        self.rec.log("/", rr.AnnotationContext(classes), static=True)

    def scene(self, name: str, poses: list[np.ndarray]) -> None:
        """The scene's up axis (from its cameras) and camera path."""
        rr = self.rr
        if not poses:
            return
        up = -np.mean([p[:3, 1] for p in poses], 0)
        axis = int(np.argmax(np.abs(up)))
        coordinates = {(2, True): rr.ViewCoordinates.RIGHT_HAND_Z_UP,
                       (1, True): rr.ViewCoordinates.RIGHT_HAND_Y_UP,
                       (1, False): rr.ViewCoordinates.RIGHT_HAND_Y_DOWN}  # fmt: skip
        view = coordinates.get((axis, bool(up[axis] > 0)))
        if view is not None:
            self.rec.log(f"{name}", view, static=True)
        path = np.array([p[:3, 3] for p in poses], np.float32)
        self.rec.log(f"{name}/path", rr.LineStrips3D([path], colors=[(0, 0, 0)]), static=True)

    def frame(
        self,
        name: str,
        time: int,
        rgb: np.ndarray,
        depth: np.ndarray | None,
        pose: np.ndarray,
        K: np.ndarray,
        labels: dict[str, np.ndarray],
    ) -> None:
        """One frame: pose, pinhole, colour, depth and each label image given."""
        rr = self.rr
        self.rec.set_time(TIMELINE, sequence=time)
        if np.isfinite(pose).all():
            self.rec.log(f"{name}/camera", rr.Transform3D(translation=pose[:3, 3],
                                                          mat3x3=pose[:3, :3]))  # fmt: skip
        h, w = rgb.shape[:2]
        self.rec.log(f"{name}/camera/image", rr.Pinhole(image_from_camera=K, resolution=[w, h]))
        self.rec.log(f"{name}/camera/image/rgb", rr.Image(rgb).compress(jpeg_quality=85))
        if depth is not None:
            mm = np.clip(np.round(np.nan_to_num(depth) * 1000), 0, 65535).astype(np.uint16)
            self.rec.log(f"{name}/camera/image/depth", rr.DepthImage(mm, meter=1000.0))
        for kind, image in labels.items():
            self.rec.log(f"{name}/camera/image/{kind}", rr.SegmentationImage(image))

    def scalar(self, name: str, time: int, series: str, value: float) -> None:
        self.rec.set_time(TIMELINE, sequence=time)
        self.rec.log(f"{name}/miou/{series}", self.rr.Scalars(value))

    def mesh(self, name: str, mesh: Mesh, time: int | None = None) -> None:
        """The semantic mesh: static, or (online) at ``time`` so that it grows in the viewer."""
        if len(mesh.faces) == 0:
            return
        if time is not None:
            self.rec.set_time(TIMELINE, sequence=time)
        self.rec.log(
            f"{name}/mesh",
            self.rr.Mesh3D(vertex_positions=mesh.vertices, triangle_indices=mesh.faces,
                           vertex_colors=mesh.colors),
            static=time is None,
        )  # fmt: skip

    def __enter__(self) -> RerunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        """Flush and close; a saved recording takes its name only now, and only if complete."""
        try:
            self.rec.flush()
            self.rec.disconnect()
        except RuntimeError as e:  # a spawned viewer that never connected
            self._files.__exit__(*exc)
            raise InputError(
                f"the Rerun viewer did not take the recording ({e}); give --save FILE.rrd"
            ) from None
        self._files.__exit__(*exc)


def log_scene(
    log: RerunLog,
    scene: Scene,
    frame_ids: list[int],
    folders: dict[str, Path],
    mesh: Mesh | None,
    scores: dict[str, dict[str, float]] | None = None,
) -> int:
    """Every frame of ``frame_ids``: colour, depth, pose, GT and the labels of each folder
    that holds the frame; the mesh; per-frame mIoU from ``scores`` (frame id -> kind -> value).
    Returns the frames logged."""
    poses = {i: scene.read_pose(i) for i in frame_ids}
    log.scene(scene.name, [p for p in poses.values() if np.isfinite(p).all()])
    if mesh is not None:
        log.mesh(scene.name, mesh)
    for i in frame_ids:
        labels = {k: read_labels(f, i) for k, f in folders.items() if label_path(f, i).is_file()}
        gt = scene.read_gt(i) if scene.has_gt else None
        if gt is not None:
            labels["gt"] = gt
        rgb = scene.read_rgb(i)
        depth = scene.read_depth(i) if scene.register_depth else None
        log.frame(scene.name, i, rgb, depth, poses[i], scene.K_color, labels)
        for kind, value in (scores or {}).get(str(i), {}).items():
            log.scalar(scene.name, i, kind, float(value))
    return len(frame_ids)


def log_run(log: RerunLog, run_root: Path, scenes: list[str] | None, every: int = 1) -> int:
    """A run folder's scenes (all, or those named): their frames with DeepLab, pseudo, refined
    and GT labels, the mesh and the per-frame scores. Returns the frames logged."""
    from mapsam.pipeline.layout import MESH_FILE, SceneRun
    from mapsam.report.results import load_results

    res = load_results(run_root)
    unknown = sorted(set(scenes or []) - set(res.scenes))
    if unknown:
        raise InputError(f"{run_root}: no scene {', '.join(unknown)} (it has {res.scenes})")
    size: Size = tuple(res.config["frames"]["size"])
    total = 0
    for name in scenes or res.scenes:
        metrics = next(c.per_scene[name] for c in res.cells if name in c.per_scene)
        scene = Scene(res.scene_dirs[name], size=size)
        folders = {k: run_root / d for k, d in metrics.get("dirs", {}).items() if k in LABEL_KINDS}
        ids = sorted(int(p.stem) for p in folders.get("deeplab", Path("/nonexistent")).glob(
            "*.png") if p.stem.isdigit()) or list(scene.frame_ids)  # fmt: skip
        mesh_path = SceneRun(run_root, name).map(metrics.get("voxel_size", 0.05)) / MESH_FILE
        mesh = Mesh.read_ply(mesh_path) if mesh_path.is_file() else None
        per_frame = (metrics.get("evaluation") or {}).get("per_frame", {})
        total += log_scene(log, scene, ids[::every], folders, mesh, per_frame)
    return total


class StreamLog:
    """``mapsam online --rerun``: each frame as the loop takes it (its live labels, GT, the
    keyframe labels it trained on), the map's mesh every ``mesh_every`` frames so that it grows,
    and the live and source models' running mIoU as time series."""

    def __init__(self, log: RerunLog, name: str, mesh_every: int = 30) -> None:
        self.log, self.name, self.mesh_every = log, name, mesh_every
        self._scored = self._keyframes = self._last = 0

    def frame(self, n: int, frame: Any, live: np.ndarray, loop: Any) -> None:
        """Frame ``n`` of the stream after ``loop`` (an OnlineLoop) took it."""
        self._last = n
        labels = {"live": live}
        if frame.gt is not None:
            labels["gt"] = frame.gt
        if loop.status.keyframes > self._keyframes and loop.buffer:
            labels["keyframe"] = loop.buffer[-1][1]
            self._keyframes = loop.status.keyframes
        registered = frame.depth.shape == live.shape and np.allclose(frame.K_depth, frame.K_color)
        depth = frame.depth if registered else None
        self.log.frame(self.name, n, frame.rgb, depth, frame.pose, frame.K_color, labels)
        if len(loop.scored) > self._scored:
            self._scored = len(loop.scored)
            self.log.scalar(self.name, n, "live", loop.status.miou)
            self.log.scalar(self.name, n, "source", loop.status.source_miou)
        if n % self.mesh_every == 0 and loop.status.integrated:
            self.log.mesh(self.name, loop.map.to_mesh(), n)

    def close(self, loop: Any) -> None:
        """The map's final mesh, at the stream's last frame."""
        if loop.status.integrated:
            self.log.mesh(self.name, loop.map.to_mesh(), self._last)
