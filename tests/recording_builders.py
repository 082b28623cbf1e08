"""Tiny recordings in other tools' layouts, written byte by byte from their published formats
(ScanNet's .sens, Microsoft 7-Scenes, TUM RGB-D), for the importer tests."""

from __future__ import annotations

import struct
import zipfile
import zlib
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix()
    pose[:3, 3] = rng.normal(size=3)
    return pose


def encode(image: np.ndarray, ext: str) -> bytes:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(ext, image)
    assert ok
    return buf.tobytes()


def _mat16(m: np.ndarray) -> bytes:
    return struct.pack("<16f", *np.asarray(m, dtype=np.float32).ravel())


def write_sens(
    path: Path,
    colors: list[np.ndarray],
    depths: list[np.ndarray],
    poses: list[np.ndarray],
    K_color: np.ndarray,
    K_depth: np.ndarray,
    extrinsic_depth: np.ndarray | None = None,
    depth_shift: float = 1000.0,
) -> None:
    """A version-4 .sens: JPEG colour, zlib uint16 depth, float32 camera-to-world poses."""
    ch, cw = colors[0].shape[:2]
    dh, dw = depths[0].shape
    K4c, K4d = np.eye(4), np.eye(4)
    K4c[:3, :3], K4d[:3, :3] = K_color, K_depth
    name = b"StructureSensor"
    out = [struct.pack("<IQ", 4, len(name)), name]
    out += [_mat16(K4c), _mat16(np.eye(4)), _mat16(K4d)]
    out += [_mat16(np.eye(4) if extrinsic_depth is None else extrinsic_depth)]
    out += [struct.pack("<2i4IfQ", 2, 1, cw, ch, dw, dh, depth_shift, len(colors))]
    for k, (rgb, depth, pose) in enumerate(zip(colors, depths, poses, strict=True)):
        color_data = encode(rgb, ".jpg")
        depth_data = zlib.compress(depth.astype("<u2").tobytes())
        out += [_mat16(pose), struct.pack("<2Q", 1000 * k, 1000 * k + 5)]
        out += [struct.pack("<2Q", len(color_data), len(depth_data)), color_data, depth_data]
    path.write_bytes(b"".join(out))


def write_label_zip(path: Path, labels: dict[int, np.ndarray]) -> None:
    """ScanNet's <scene>_2d-label-filt.zip: label-filt/<i>.png, raw uint16 ids."""
    with zipfile.ZipFile(path, "w") as z:
        for i, raw in labels.items():
            z.writestr(f"label-filt/{i}.png", encode(raw.astype(np.uint16), ".png"))


def write_7scenes(
    root: Path,
    colors: list[np.ndarray],
    depths: list[np.ndarray],
    poses: list[np.ndarray],
    color_ext: str = ".png",
) -> None:
    """frame-XXXXXX.color.png (or .jpg) / .depth.png (uint16 mm, 65535 invalid) / .pose.txt."""
    root.mkdir(parents=True)
    for k, (rgb, depth, pose) in enumerate(zip(colors, depths, poses, strict=True)):
        base = root / f"frame-{k:06d}"
        Path(f"{base}.color{color_ext}").write_bytes(encode(rgb, color_ext))
        Path(f"{base}.depth.png").write_bytes(encode(depth.astype(np.uint16), ".png"))
        Path(f"{base}.pose.txt").write_text(
            "\n".join("\t".join(f"{v:.17g}" for v in row) for row in pose) + "\n"
        )


def write_tum(
    root: Path,
    colors: list[tuple[float, np.ndarray]],
    depths: list[tuple[float, np.ndarray]],
    poses: list[tuple[float, np.ndarray, np.ndarray]],
) -> None:
    """rgb.txt, depth.txt ('stamp file'), groundtruth.txt ('stamp tx ty tz qx qy qz qw'), each
    with TUM's comment header, images under rgb/ and depth/ named by their stamps."""
    for sub in ("rgb", "depth"):
        (root / sub).mkdir(parents=True)
    for name, stream in (("rgb", colors), ("depth", depths)):
        lines = [f"# {name} maps", "# file: 'tiny.bag'", "# timestamp filename"]
        for stamp, image in stream:
            rel = f"{name}/{stamp:.6f}.png"
            (root / rel).write_bytes(encode(image, ".png"))
            lines.append(f"{stamp:.6f} {rel}")
        (root / f"{name}.txt").write_text("\n".join(lines) + "\n")
    lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for stamp, t, q in poses:
        lines.append(f"{stamp:.4f} " + " ".join(f"{v:.17g}" for v in (*t, *q)))
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
