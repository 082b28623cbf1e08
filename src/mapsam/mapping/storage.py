"""Saving and loading a map exactly: one .npz (written atomically) holding the config, the
block coordinates in slot order and every per-voxel field, so a loaded map renders bit for bit
like the saved one."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from mapsam.config import from_args, to_dict
from mapsam.errors import InputError
from mapsam.io import atomic_path
from mapsam.mapping.config import MapConfig

if TYPE_CHECKING:
    from mapsam.mapping.semantic_map import SemanticMap

FORMAT = "mapsam-semantic-map/1"


def save_map(smap: SemanticMap, path: str | Path) -> None:
    grid = smap.grid
    n = grid.count
    arrays = {name: tensor[:n].cpu().numpy() for name, tensor in grid.data.items()}
    origin, dims = grid.box
    meta = {
        "format": FORMAT,
        "config": to_dict(smap.config),
        "counters": dict(smap.counters),
        "index_origin": origin,
        "index_dims": dims,
    }
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(
            f,
            meta=np.array(json.dumps(meta)),
            coords=grid.coords[:n].cpu().numpy(),
            **{f"field_{name}": a for name, a in arrays.items()},
        )


def load_map(path: str | Path, device: str | torch.device = "cpu") -> SemanticMap:
    from mapsam.mapping.semantic_map import SemanticMap

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: map file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            files = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise InputError(f"{path}: not a mapsam map (.npz) ({e})") from None
    if "meta" not in files or "coords" not in files:
        raise InputError(f"{path}: not a mapsam map (missing meta / coords)")
    meta = json.loads(str(files["meta"]))
    if meta.get("format") != FORMAT:
        raise InputError(f"{path}: map format {meta.get('format')!r}, expected {FORMAT!r}")
    smap = SemanticMap(from_args(MapConfig, meta["config"]), device)
    grid = smap.grid
    coords = torch.from_numpy(files["coords"]).to(device)
    data = {}
    for name, field in grid.fields.items():
        key = f"field_{name}"
        expected = (coords.shape[0], grid.voxels_per_block, *field.shape)
        if key not in files or files[key].shape != expected:
            got = files[key].shape if key in files else None
            raise InputError(f"{path}: field {name!r} has shape {got}, expected {expected}")
        data[name] = torch.from_numpy(files[key]).to(device=device, dtype=field.dtype)
    box = (meta.get("index_origin", [0, 0, 0]), meta.get("index_dims", [0, 0, 0]))
    grid.restore(coords, data, box)
    smap.counters.update(meta.get("counters", {}))
    return smap
