"""The labelled zero surface of the map: marching cubes per chunk of blocks, PLY export.

The TSDF is sampled densely chunk by chunk (CHUNK_BLOCKS^3 blocks plus a one-voxel apron
shared with the next chunk), so memory stays bounded however large the map. As in Voxblox's
mesher, a cube with an unobserved corner makes no faces. Seam vertices computed by two chunks
are merged. Each vertex takes the fused label of the voxel holding it and its NYU40 colour.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mapsam import labels as nyu40
from mapsam.errors import InputError
from mapsam.io import atomic_path
from mapsam.mapping.blocks import BlockGrid
from mapsam.mapping.semantics import MeasurementModel

PLY_VERTEX = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
              ("blue", "u1"), ("label", "u1")]  # fmt: skip
PLY_FACE = [("n", "u1"), ("v", "<i4", (3,))]
_PLY_TYPE = {"<f4": "float", "|u1": "uchar", "<u2": "ushort"}
CONFIDENCE_SCALE = 65535
"""A vertex's posterior is stored in 1/65535ths: the fused posterior sits near 1, where a
byte's 1/255 would tell 0.996 from 1 and nothing finer."""
CHUNK_BLOCKS = 8
"""Blocks per chunk edge: 8 blocks of 8 voxels make a 65^3 sample grid (1 MiB of float32)."""


@dataclass
class Mesh:
    """Triangle mesh in world metres with one NYU40 label per vertex (0 = no label)."""

    vertices: np.ndarray
    """(V, 3) float32."""
    faces: np.ndarray
    """(F, 3) int32 vertex indices, counter-clockwise seen from the free side."""
    labels: np.ndarray
    """(V,) uint8 NYU40 ids."""
    confidence: np.ndarray | None = None
    """(V,) float32 posterior of each vertex's label in [0, 1] (None when not known)."""

    @property
    def colors(self) -> np.ndarray:
        """(V, 3) uint8 RGB from the NYU40 palette."""
        return nyu40.PALETTE[self.labels]

    def write_ply(self, path: str | Path) -> None:
        """Binary PLY with per-vertex colour, label and confidence (0-65535) when known (trimesh,
        Open3D, MeshLab read it)."""
        extra = [] if self.confidence is None else [("confidence", "<u2")]
        vertex = np.empty(len(self.vertices), dtype=PLY_VERTEX + extra)
        vertex["x"], vertex["y"], vertex["z"] = self.vertices.T
        colors = self.colors
        vertex["red"], vertex["green"], vertex["blue"] = colors.T
        vertex["label"] = self.labels
        if self.confidence is not None:
            vertex["confidence"] = np.round(np.clip(self.confidence, 0, 1) * CONFIDENCE_SCALE)
        face = np.empty(len(self.faces), dtype=PLY_FACE)
        face["n"] = 3
        face["v"] = self.faces
        header = "\n".join(
            [
                "ply",
                "format binary_little_endian 1.0",
                "comment mapsam semantic TSDF mesh, NYU40 vertex colours and labels",
                f"element vertex {len(vertex)}",
                *(f"property {_PLY_TYPE[vertex.dtype[n].str]} {n}" for n in vertex.dtype.names),
                f"element face {len(face)}",
                "property list uchar int vertex_indices",
                "end_header",
            ]
        )
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            f.write(header.encode("ascii") + b"\n")
            f.write(vertex.tobytes())
            f.write(face.tobytes())

    @classmethod
    def read_ply(cls, path: str | Path) -> Mesh:
        """A mesh ``write_ply`` wrote (with or without confidence); InputError on anything
        else, naming the file."""
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as e:
            raise InputError(f"{path}: cannot read the mesh ({e.strerror})") from e
        end = data.find(b"end_header\n")
        lines = data[: max(end, 0)].decode("ascii", "replace").splitlines()
        try:
            counts = {ln.split()[1]: int(ln.split()[2]) for ln in lines if ln.startswith("element")}
            names = [ln.split()[-1] for ln in lines if ln.startswith("property ")]
            names = names[: names.index("vertex_indices")]
            types = [ln.split()[1] for ln in lines if ln.startswith("property ")][: len(names)]
            scale = {"uchar": 255, "ushort": CONFIDENCE_SCALE}.get(types[-1], 0)
            conf = {255: "u1", CONFIDENCE_SCALE: "<u2"}.get(scale)
            dtype = PLY_VERTEX + ([("confidence", conf)] if "confidence" in names else [])
            if (
                end < 0
                or lines[1] != "format binary_little_endian 1.0"
                or ([n for n, _ in dtype] != names)
            ):
                raise ValueError("not a mesh mapsam wrote")
            start = end + len(b"end_header\n")
            vertex = np.frombuffer(data, dtype, counts["vertex"], start)
            face = np.frombuffer(data, PLY_FACE, counts["face"], start + vertex.nbytes)
        except (ValueError, KeyError, IndexError) as e:
            raise InputError(f"{path}: not a mesh mapsam wrote, or cut short ({e})") from e
        verts = np.stack([vertex["x"], vertex["y"], vertex["z"]], 1).astype(np.float32)
        conf = vertex["confidence"] / np.float32(scale) if "confidence" in names else None
        return cls(verts, face["v"].astype(np.int32), vertex["label"].copy(), conf)


def extract_mesh(grid: BlockGrid, voxel_size: float, model: MeasurementModel | None) -> Mesh:
    """Marching cubes over every chunk of allocated blocks of ``grid``; vertex labels from
    ``model``'s fused scores (0 everywhere without one)."""
    from skimage.measure import marching_cubes

    vertices, faces, count = [], [], 0
    for start, volume, seen in _chunk_volumes(grid):
        if not (volume.min() < 0 < volume.max()):
            continue
        verts, tris, _, _ = marching_cubes(volume, 0.0)
        side = volume.shape[0]
        cubes = np.ones((side - 1,) * 3, dtype=bool)
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    cubes &= seen[dx : side - 1 + dx, dy : side - 1 + dy, dz : side - 1 + dz]
        cube = np.floor(verts[tris].mean(1)).astype(np.int64).clip(0, side - 2)
        tris = tris[cubes[cube[:, 0], cube[:, 1], cube[:, 2]]]
        if len(tris):
            vertices.append((verts + 0.5 + start) * voxel_size)
            faces.append(tris + count)
            count += len(verts)
    if not faces:
        return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros(0, np.uint8))
    verts, tris = _merge(np.concatenate(vertices), np.concatenate(faces), voxel_size)
    labels, confidence = _vertex_labels(grid, voxel_size, model, verts)
    return Mesh(verts.astype(np.float32), tris.astype(np.int32), labels, confidence)


def _chunk_volumes(grid: BlockGrid) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per chunk: its corner voxel (3,) and its dense TSDF (+1 where unobserved) and
    observed mask, both (CHUNK_BLOCKS * R + 1)^3, copied block by block."""
    if grid.count == 0:
        return
    res, c = grid.resolution, CHUNK_BLOCKS
    side = (c + 1) * res  # the chunk plus one block of apron, cropped to one voxel below
    coords = grid.coords[: grid.count]
    chunk_of = torch.div(coords, c, rounding_mode="floor")
    local = grid.local
    in_block = (local[:, 0] * side + local[:, 1]) * side + local[:, 2]
    tsdf_all, weight_all = grid.data["tsdf"], grid.data["weight"]
    for chunk in torch.unique(chunk_of, dim=0):
        rel = coords - chunk * c
        mine = ((rel >= 0) & (rel <= c)).all(1).nonzero().squeeze(1)
        rel = rel[mine] * res
        base = (rel[:, 0] * side + rel[:, 1]) * side + rel[:, 2]
        where = (base[:, None] + in_block).view(-1)
        volume = torch.ones(side**3, device=grid.device)
        seen = torch.zeros(side**3, dtype=torch.bool, device=grid.device)
        observed = weight_all[mine] > 0
        volume[where] = torch.where(observed, tsdf_all[mine], 1.0).view(-1)
        seen[where] = observed.view(-1)
        n = c * res + 1
        volume = volume.view(side, side, side)[:n, :n, :n].cpu().numpy()
        seen = seen.view(side, side, side)[:n, :n, :n].cpu().numpy()
        yield (chunk * c * res).cpu().numpy(), np.ascontiguousarray(volume), seen


def _merge(verts: np.ndarray, tris: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than voxel / 1000 (chunk seams); drop unused ones."""
    keys = np.round(verts / (voxel * 1e-3)).astype(np.int64)
    unique, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    tris = inverse.reshape(-1)[tris]
    a, b, c = tris.T
    tris = tris[(a != b) & (b != c) & (a != c)]
    used = np.unique(tris)
    remap = np.full(len(unique), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return verts[first[used]], remap[tris]


def _vertex_labels(
    grid: BlockGrid, voxel_size: float, model: MeasurementModel | None, verts: np.ndarray
) -> tuple[np.ndarray, np.ndarray | None]:
    """Each vertex's fused label and its posterior (None without a model)."""
    if model is None or len(verts) == 0:
        return np.zeros(len(verts), np.uint8), None
    out = np.zeros(len(verts), np.uint8)
    confidence = np.zeros(len(verts), np.float32)
    step = 1 << 16
    for i in range(0, len(verts), step):
        pts = torch.from_numpy(verts[i : i + step]).to(grid.device)
        pos = grid.lookup_voxels(torch.floor(pts / voxel_size).long())
        scores = grid.flat("scores")[pos.clamp(min=0)]
        label, conf = model.label_and_confidence(scores)
        out[i : i + step] = torch.where(pos >= 0, label, 0).cpu().numpy().astype(np.uint8)
        confidence[i : i + step] = torch.where(pos >= 0, conf, 0).cpu().numpy()
    return out, confidence
