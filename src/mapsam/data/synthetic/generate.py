"""Generate synthetic RGB-D scenes with exact NYU40 ground truth, in the ScanNet layout.

``generate_scene`` builds one room from a seed (layout, materials, furniture, lights, camera
path), renders every frame and writes it through :class:`mapsam.data.SceneWriter`, with the
recipe (everything needed to make it again) in ``recipe.json``. Same arguments, same bytes.
Three random streams come from the seed, so that the sensor noise never changes the room:
``[seed, 0]`` the room, ``[seed, 1]`` the camera path, ``[seed, 2, frame]`` each frame's noise.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mapsam import labels as nyu40
from mapsam.camera import Size, format_size, parse_size
from mapsam.config import check_seed, to_dict
from mapsam.data.frame import Frame
from mapsam.data.scannet import (
    COLOR_DIR,
    DEPTH_DIR,
    INTRINSIC_COLOR,
    INTRINSIC_DEPTH,
    LABEL_DIR,
    META_FILE,
    POSE_DIR,
    SceneWriter,
)
from mapsam.data.synthetic.furniture import Kit
from mapsam.data.synthetic.materials import MaterialLibrary
from mapsam.data.synthetic.mesh import SceneMesh
from mapsam.data.synthetic.placement import furnish
from mapsam.data.synthetic.render import Lighting, SceneRenderer
from mapsam.data.synthetic.room import build_shell, ceiling_lamps, make_layout
from mapsam.data.synthetic.sensor import ColorEffects, DepthSensor, SensorConfig, exposure_gains
from mapsam.data.synthetic.settings import GenerateConfig
from mapsam.data.synthetic.style import (
    ROOM_TYPES,
    DomainStyle,
    get_style,
    style_from_dict,
    style_to_dict,
)
from mapsam.data.synthetic.trajectory import TrajectoryConfig, make_trajectory
from mapsam.errors import InputError
from mapsam.io import make_dirs, read_json, remove_stale_temporaries, write_json
from mapsam.progress import progress

GENERATOR_VERSION = "1.1"
"""Bumped whenever the same recipe would give different bytes."""
RECIPE_FILE = "recipe.json"
PREVIEW_FILE = "preview.png"
RUN_RECORD = "generate.json"
"""``OUT_DIR/generate.json``: the settings of the ``mapsam generate`` run that wrote OUT_DIR."""
GENERATOR = "mapsam.data.synthetic"
MIN_SIDE, MAX_SIDE = 16, 4096
ROOM_WEIGHTS = {
    "bedroom": 0.25,
    "living_room": 0.25,
    "office": 0.2,
    "kitchen": 0.2,
    "bathroom": 0.1,
}
"""How often each room type is drawn (small bathrooms hold the fewest classes)."""
HFOV_DEG = 58.0
"""Horizontal field of view of ScanNet's colour and depth cameras."""


def camera_intrinsics(size: Size, hfov_deg: float = HFOV_DEG) -> np.ndarray:
    """Pinhole K with square pixels and the principal point at the image centre."""
    w, h = size
    f = (w / 2) / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene ``index`` of a run with ``seed`` (a 32-bit integer, kept in the recipe)."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def _check_inputs(frames: int, color_size, depth_size) -> tuple[Size, Size]:
    if not isinstance(frames, int | np.integer) or frames < 1:
        raise InputError(f"frames must be a positive integer, got {frames!r}")
    sizes = []
    for name, size in (("color_size", color_size), ("depth_size", depth_size)):
        s = parse_size(size)
        if not (MIN_SIDE <= s[0] <= MAX_SIDE and MIN_SIDE <= s[1] <= MAX_SIDE):
            raise InputError(
                f"{name} {format_size(s)}: each side must lie in {MIN_SIDE}..{MAX_SIDE} pixels"
            )
        sizes.append(s)
    (cw, ch), (dw, dh) = sizes
    if abs(cw / ch - dw / dh) > 0.02 * cw / ch:
        raise InputError(
            f"color_size {cw}x{ch} and depth_size {dw}x{dh} must have the same aspect ratio "
            "(the two cameras share one field of view)"
        )
    return sizes[0], sizes[1]


def generated_files(out: Path, recipe: dict[str, Any]) -> set[Path]:
    """Every file the generator writes for ``recipe`` in the scene folder ``out``."""
    frames, ext = int(recipe.get("frames", 0)), recipe.get("color_ext", "jpg")
    files = {out / RECIPE_FILE, out / META_FILE, out / PREVIEW_FILE}
    files |= {out / INTRINSIC_COLOR, out / INTRINSIC_DEPTH}
    for i in range(frames):
        files |= {out / COLOR_DIR / f"{i}.{ext}", out / DEPTH_DIR / f"{i}.png"}
        files |= {out / POSE_DIR / f"{i}.txt", out / LABEL_DIR / f"{i}.png"}
    return files


def check_target(out: Path, overwrite: bool = False) -> set[Path]:
    """A scene goes only into a new or empty folder, or, with ``overwrite``, over a scene this
    generator made that holds only the files it wrote, which it returns (the caller deletes
    them): an older scene's frames never mix with the new ones, and nothing the generator did
    not write is deleted."""
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: is a file; a scene is a folder")
    if not out.is_dir() or not any(out.iterdir()):
        return set()
    if not overwrite:
        raise InputError(
            f"{out}: already holds files; choose a new folder, or give --overwrite to replace "
            "the generated scene there whole"
        )
    recipe_path = out / RECIPE_FILE
    recipe = read_json(recipe_path, "scene recipe") if recipe_path.is_file() else {}
    if not isinstance(recipe, dict) or recipe.get("generator") != GENERATOR:
        raise InputError(
            f"{out}: not a scene this generator made (no {RECIPE_FILE} of {GENERATOR}); "
            "--overwrite does not delete it: remove it yourself or choose another folder"
        )
    remove_stale_temporaries(out)
    ours = generated_files(out, recipe)
    present = {p for p in out.rglob("*") if not p.is_dir()}
    foreign = sorted(str(p.relative_to(out)) for p in present - ours)
    if foreign:
        shown = ", ".join(foreign[:5]) + (
            f" and {len(foreign) - 5} more" if len(foreign) > 5 else ""
        )
        raise InputError(
            f"{out}: holds files the generator did not write ({shown}); --overwrite deletes only "
            "its own: move them out first"
        )
    return present


def replace_scene(out: Path, files: set[Path]) -> None:
    """Delete a generated scene's ``files`` (see :func:`check_target`) and the folders they
    leave empty."""
    for f in files:
        f.unlink(missing_ok=True)
    for folder in sorted({f.parent for f in files}, key=lambda p: -len(p.parts)):
        if folder != out and folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()


def check_run_record(out_dir: Path) -> Path:
    """``OUT_DIR/generate.json``, the record of a ``mapsam generate`` run, unless a file of that
    name is not one (then it is refused, before any scene is written, and left alone)."""
    path = out_dir / RUN_RECORD
    if not path.exists():
        return path
    record = read_json(path, "generate record") if path.is_file() else None
    fields = {f.name for f in dataclasses.fields(GenerateConfig)}
    if not isinstance(record, dict) or not (
        record.get("generator") == GENERATOR or set(record) <= fields  # an older record
    ):
        raise InputError(
            f"{path}: not a record mapsam generate wrote; it is not replaced: move it away or "
            "choose another folder"
        )
    return path


@dataclass
class BuiltScene:
    """A furnished room ready to render: geometry, materials, lights and label tables."""

    room_type: str
    renderer_inputs: dict[str, Any]
    instance_class: np.ndarray  # instance id -> NYU40 id
    no_return: np.ndarray  # instance id -> True where depth sensors see nothing (glass)
    interest: np.ndarray  # (K, 3) points the camera looks at
    boxes: list[tuple[np.ndarray, np.ndarray]]  # object bounds the camera keeps away from
    box_classes: list[str]  # NYU40 name of each placed object (boxes[i])
    layout: Any
    n_objects: int


def build_scene(style: DomainStyle, seed: int, room_type: str | None = None) -> BuiltScene:
    """Lay out, furnish and light one room; no rendering yet."""
    rng = np.random.default_rng([seed, 0])
    weights = np.array([ROOM_WEIGHTS[r] for r in style.room_types])
    drawn = style.room_types[int(rng.choice(len(weights), p=weights / weights.sum()))]
    kind = room_type or drawn  # drawn either way: naming the drawn type keeps the same room
    if kind not in ROOM_TYPES:
        raise InputError(f"unknown room type {kind!r}; choose one of {', '.join(ROOM_TYPES)}")
    layout = make_layout(kind, rng)
    mats = MaterialLibrary(style, rng)
    kit = Kit(rng, mats, style.shape_variants)
    shell = build_shell(layout, mats, rng)
    n_lamps = int(rng.integers(style.lamp_count[0], style.lamp_count[1] + 1))
    lamp_parts, lamp_pos = ceiling_lamps(layout, n_lamps, mats, rng)
    placer = furnish(layout, kit, style)
    mesh = SceneMesh()
    classes, no_return = [0], [False]
    shell_ids: dict[str, int] = {}

    def new_instance(cls: str, glass: bool = False) -> int:
        classes.append(nyu40.ID[cls])
        no_return.append(glass)
        return len(classes) - 1

    for part in shell:  # one instance per structural class, each window pane its own
        glass = part.cls == "window" and mats.rows[part.material][1, 3] > 0
        if glass:
            inst = new_instance("window", glass=True)
        else:
            inst = shell_ids.setdefault(part.cls, new_instance(part.cls))
        mesh.add(part.tris, part.material, inst)
    for part in lamp_parts:
        mesh.add(part.tris, part.material, new_instance("lamp"))
    for placed in placer.placed:
        ids: dict[str, int] = {}
        for part in placed.model.parts:
            inst = ids.setdefault(part.cls, new_instance(part.cls))
            mesh.add(part.tris.transformed(placed.T), part.material, inst)
    vertices, instances = mesh.arrays()
    textures, materials = mats.arrays()
    lo, hi = layout.bounds
    lamp_power = rng.uniform(*style.lamp_intensity, len(lamp_pos))
    elevation = np.radians(rng.uniform(*style.sun_elevation_deg))
    azimuth = rng.uniform(0, 2 * np.pi)
    sun_dir = np.array(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ]
    )
    ambient = style.ambient * np.asarray(style.ambient_color)
    lighting = Lighting(
        lamp_positions=lamp_pos,
        lamp_colors=lamp_power[:, None] * np.asarray(style.lamp_color)[None],
        sun_direction=sun_dir,
        sun_color=rng.uniform(*style.sun_intensity) * np.asarray(style.sun_color),
        ambient_up=ambient,
        ambient_down=ambient * 0.55,
        shadow_floor=style.shadow_floor,
    )
    furniture = [p for p in placer.placed if p.hi[2] > 0.3 and p.model.cls != "curtain"]
    interest = [(p.lo + p.hi) / 2 for p in furniture]
    if len(interest) < 3:  # a nearly empty room: look at its walls too
        interest += [np.array([*w.point(w.length / 2), 1.2]) for w in layout.walls]
    boxes = [(p.lo, p.hi) for p in placer.placed]
    return BuiltScene(
        room_type=kind,
        renderer_inputs={
            "vertices": vertices,
            "instances": instances,
            "textures": textures,
            "materials": materials,
            "lighting": lighting,
            "room_bounds": (lo, hi),
        },
        instance_class=np.array(classes, dtype=np.uint8),
        no_return=np.array(no_return),
        interest=np.array(interest),
        boxes=boxes,
        box_classes=[p.model.cls for p in placer.placed],
        layout=layout,
        n_objects=len(placer.placed),
    )


STRUCTURE = np.array([nyu40.ID[c] for c in ("wall", "floor", "ceiling", "door", "window")])


def view_quality(renderer: SceneRenderer, pose: np.ndarray, instance_class: np.ndarray) -> float:
    """How good a view is for a scan: several objects in sight, nothing right in front."""
    size = (64, 48)
    geo = renderer.render(pose, camera_intrinsics(size), size, color=False)
    z = geo.z[geo.z > 0]
    if z.size == 0:
        return -10.0
    ids, counts = np.unique(geo.instance, return_counts=True)
    objects = ~np.isin(instance_class[ids], STRUCTURE) & (ids > 0) & (counts >= 10)
    close = float(np.mean(z < 0.8))
    return float(min(objects.sum(), 6)) + min(float(np.median(z)), 3.0) / 3.0 - 8.0 * close


@dataclass(frozen=True)
class SceneSpec:
    """Everything that determines a scene's bytes (the recipe, as arguments)."""

    style: DomainStyle
    seed: int
    frames: int
    color_size: Size
    depth_size: Size
    noise: bool
    room_type: str | None
    color_ext: str


class SceneJob:
    """A built scene with its renderer and camera path, rendering frames on request.

    Each worker process builds its own job from the same spec; every frame depends only on
    (spec, frame index), so any split of the frames over workers writes the same bytes.
    """

    def __init__(self, spec: SceneSpec, out: Path) -> None:
        self.spec = spec
        self.out = out
        self.scene = build_scene(spec.style, spec.seed, spec.room_type)
        self.traj_cfg = TrajectoryConfig()
        self.sensor_cfg = SensorConfig(noise=spec.noise)
        self.renderer = SceneRenderer(**self.scene.renderer_inputs)
        try:
            self.poses = make_trajectory(
                self.scene.layout,
                self.scene.boxes,
                self.scene.interest,
                spec.frames,
                np.random.default_rng([spec.seed, 1]),
                self.traj_cfg,
                view_score=lambda pose: view_quality(
                    self.renderer, pose, self.scene.instance_class
                ),
            )
        except BaseException:
            self.renderer.close()
            raise
        self.K_color = camera_intrinsics(spec.color_size)
        self.K_depth = camera_intrinsics(spec.depth_size)
        rng_gain = np.random.default_rng([spec.seed, 1, 1])
        self.gains = exposure_gains(spec.frames, rng_gain, self.sensor_cfg, self.traj_cfg.fps)
        self.camera_gain = spec.style.exposure * np.asarray(spec.style.white_balance)
        self.effects = ColorEffects(
            spec.color_size, self.sensor_cfg, np.random.default_rng([spec.seed, 3, 0])
        )
        self.sensor = DepthSensor(
            self.K_depth, spec.depth_size, self.sensor_cfg, np.random.default_rng([spec.seed, 3, 1])
        )
        self.writer = SceneWriter(out, meta=self.meta(), color_ext=spec.color_ext)

    def recipe(self) -> dict[str, Any]:
        spec = self.spec
        return {
            "generator": GENERATOR,
            "generator_version": GENERATOR_VERSION,
            "domain": spec.style.name,
            "seed": int(spec.seed),
            "frames": int(spec.frames),
            "color_size": list(spec.color_size),
            "depth_size": list(spec.depth_size),
            "noise": bool(spec.noise),
            "room_type": self.scene.room_type,
            "color_ext": spec.color_ext,
            "style": style_to_dict(spec.style),
            "trajectory": dataclasses.asdict(self.traj_cfg),
            "sensor": dataclasses.asdict(self.sensor_cfg),
        }

    def meta(self) -> dict[str, Any]:
        return {
            "source": "mapsam synthetic generator",
            "domain": self.spec.style.name,
            "room_type": self.scene.room_type,
            "objects": self.scene.n_objects,
            "fps": self.traj_cfg.fps,
            "recipe": RECIPE_FILE,
            "complete": False,  # until every frame is written: a killed scene is refused
        }

    def render_frame(self, f: int) -> None:
        spec, pose = self.spec, self.poses[f]
        rng = np.random.default_rng([spec.seed, 2, f])
        view = self.renderer.render(
            pose, self.K_color, spec.color_size, gain=self.camera_gain * self.gains[f]
        )
        geo = view
        if spec.depth_size != spec.color_size:
            geo = self.renderer.render(pose, self.K_depth, spec.depth_size, color=False)
        depth = self.sensor(geo.z, geo.normal, pose, self.scene.no_return[geo.instance], rng)
        self.writer.write(
            Frame(
                index=f,
                rgb=self.effects(view.color, rng),
                depth=depth,
                pose=pose,
                K_color=self.K_color,
                K_depth=self.K_depth,
                gt=self.scene.instance_class[view.instance],
            )
        )

    def close(self) -> None:
        self.renderer.close()


_WORKER_JOB: SceneJob | None = None


def _worker_init(spec: SceneSpec, out: Path) -> None:
    global _WORKER_JOB
    _WORKER_JOB = SceneJob(spec, out)


def _worker_render(frames: list[int]) -> int:
    for f in frames:
        _WORKER_JOB.render_frame(f)
    return len(frames)


def generate_scene(
    out_dir: str | Path,
    domain: str | DomainStyle = "source",
    frames: int = 300,
    seed: int = 0,
    color_size: Size | str = (640, 480),
    depth_size: Size | str | None = None,
    noise: bool = True,
    room_type: str | None = None,
    color_ext: str = "jpg",
    workers: int = 1,
    show_progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Render one synthetic scene into ``out_dir`` (ScanNet layout) and return its path.

    ``domain`` names a built-in style (``source``, ``target-A``, ``target-B``, ``target-C``) or
    is a :class:`DomainStyle`. ``depth_size`` defaults to ``color_size``; when they differ each
    image gets its own intrinsics (both cameras share the pose and the field of view).
    ``workers`` > 1 renders frames in that many processes (same bytes as one).
    ``out_dir`` must be new or empty, or with ``overwrite`` a generated scene (see
    :func:`check_target`).
    """
    style = get_style(domain)
    color_size, depth_size = _check_inputs(frames, color_size, depth_size or color_size)
    if room_type is not None and room_type not in ROOM_TYPES:
        raise InputError(f"unknown room type {room_type!r}; choose one of {', '.join(ROOM_TYPES)}")
    if color_ext not in ("jpg", "png"):
        raise InputError(f"color_ext must be 'jpg' or 'png', got {color_ext!r}")
    if workers < 1:
        raise InputError(f"workers must be at least 1, got {workers}")
    check_seed(seed)
    out = Path(out_dir)
    replace_scene(out, check_target(out, overwrite))
    make_dirs(out)
    spec = SceneSpec(
        style, int(seed), int(frames), color_size, depth_size, bool(noise), room_type, color_ext
    )
    job = SceneJob(spec, out)
    write_json(out / RECIPE_FILE, job.recipe())
    desc = f"render {out.name}"
    if workers == 1:
        try:
            for f in progress(range(frames), desc) if show_progress else range(frames):
                job.render_frame(f)
        finally:
            job.close()
    else:
        job.close()
        import multiprocessing as mp

        chunk = max(1, min(16, frames // (4 * workers)))
        chunks = [list(range(i, min(i + chunk, frames))) for i in range(0, frames, chunk)]
        ctx = mp.get_context("spawn")  # a fresh interpreter per worker: GL contexts do not fork
        with ctx.Pool(workers, initializer=_worker_init, initargs=(spec, out)) as pool:
            done = pool.imap_unordered(_worker_render, chunks)
            for _ in (
                progress(done, desc, total=len(chunks), unit="chunk") if show_progress else done
            ):
                pass
    write_json(out / META_FILE, {**read_json(out / META_FILE, "scene metadata"), "complete": True})
    return out


def regenerate(recipe_path: str | Path, out_dir: str | Path, show_progress: bool = True) -> Path:
    """Make a scene again from its ``recipe.json`` (same generator version: same bytes)."""
    recipe = read_json(recipe_path, "scene recipe")
    if recipe.get("generator_version") != GENERATOR_VERSION:
        raise InputError(
            f"{recipe_path}: made by generator version {recipe.get('generator_version')!r}; "
            f"this is {GENERATOR_VERSION!r}, which may not reproduce it byte for byte"
        )
    return generate_scene(
        out_dir,
        domain=style_from_dict(recipe["style"]),
        frames=recipe["frames"],
        seed=recipe["seed"],
        color_size=tuple(recipe["color_size"]),
        depth_size=tuple(recipe["depth_size"]),
        noise=recipe["noise"],
        room_type=recipe["room_type"],
        color_ext=recipe["color_ext"],
        show_progress=show_progress,
    )


def generate_scenes(
    cfg: GenerateConfig, out_dir: str | Path, workers: int = 1, overwrite: bool = False
) -> list[Path]:
    """The ``mapsam generate`` run: ``cfg.scenes`` scenes named ``<domain>_<i>`` in ``out_dir``
    (each scene folder new or empty, or replaced whole with ``overwrite``)."""
    get_style(cfg.domain)
    if cfg.scenes < 1:
        raise InputError(f"scenes must be at least 1, got {cfg.scenes}")
    _check_inputs(cfg.frames, cfg.color_size, cfg.depth_size)
    check_seed(cfg.seed)
    if workers < 1:
        raise InputError(f"workers must be at least 1, got {workers}")
    out = Path(out_dir)
    record = check_run_record(out)
    targets = [out / f"{cfg.domain}_{i:04d}" for i in range(cfg.scenes)]
    for target in targets:
        check_target(target, overwrite)  # every scene before the first is written
    paths = []
    for i, target in enumerate(targets):
        path = generate_scene(
            target,
            domain=cfg.domain,
            frames=cfg.frames,
            seed=scene_seed(cfg.seed, i),
            color_size=cfg.color_size,
            depth_size=cfg.depth_size,
            noise=cfg.noise,
            room_type=cfg.room_type,
            workers=workers,
            overwrite=overwrite,
        )
        if cfg.preview:
            from mapsam.data.synthetic.preview import write_preview

            write_preview(path, path / PREVIEW_FILE)
        paths.append(path)
    write_json(record, {"generator": GENERATOR, **to_dict(cfg)})
    return paths


__all__ = ["GenerateConfig", "generate_scene", "generate_scenes", "regenerate"]
