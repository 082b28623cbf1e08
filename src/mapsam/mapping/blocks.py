"""Voxel blocks allocated only where surfaces are, found through a coarse dense index.

A block is ``R^3`` voxels (R = block_resolution) stored as one row of each field tensor
(``field[slot]`` has shape ``(R^3, ...)``, voxel order x-major: ``(x * R + y) * R + z``). The
index is a dense int64 grid over the blocks' bounding box holding each block's slot (-1 = not
allocated): one cell per block is cheap (a 10 x 10 x 3 m room at 3 cm has ~23k cells), and a
lookup is one gather, with no hashing, on the CPU and on CUDA alike. The index grows (with a
margin) when a frame reaches outside it; field storage doubles, so appends are amortised (each
growth copies the used blocks once). Rows beyond the used ones stay unwritten until a block is
allocated there and zeroed: on the CPU the first write to fresh memory costs about ten times a
later one, so a growing map touches only the blocks it holds.
Global voxel ``g`` (integer) covers ``[g, g + 1) * voxel_size`` in world coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mapsam.errors import InputError
from mapsam.mapping.integrate_kernels import allocate_slots

MAX_INDEX_CELLS = 1 << 22
"""Largest coarse index (e.g. 256 x 256 x 64 blocks: 60 x 60 x 15 m at 3 cm voxels, 32 MiB
plus 128 MiB of half-block stamps); cell numbers stay exact in float32 (ray casting computes
them so), and a larger extent is a bug in the poses."""
GROWTH = 2
INITIAL_BLOCKS = 256
"""Blocks of storage a new grid holds (a room at 5 cm needs about 1000)."""
INDEX_MARGIN = 4
"""Blocks of slack added on each side when the index grows, so that it rarely grows again;
the outermost layer is never allocated, so rays clipped to the inner box need no bounds test."""


def _grown(tensor: torch.Tensor, capacity: int, used: int) -> torch.Tensor:
    """``tensor`` with ``capacity`` rows: its first ``used`` rows copied, the rest unwritten."""
    out = tensor.new_empty((capacity, *tensor.shape[1:]))
    out[:used].copy_(tensor[:used])
    return out


def distinct(values: torch.Tensor, stamp: torch.Tensor) -> torch.Tensor:
    """Distinct entries of ``values`` (indices into ``stamp``, an int32 scratch tensor) in
    O(N), without sorting: each entry remembers the last position that wrote it, and only that
    position survives."""
    order = torch.arange(values.numel(), dtype=torch.int32, device=values.device)
    stamp.index_put_((values,), order)
    return values[stamp.index_select(0, values) == order]


@dataclass(frozen=True)
class Field:
    """One per-voxel quantity: its trailing shape and dtype (storage starts zeroed)."""

    shape: tuple[int, ...]
    dtype: torch.dtype


class BlockGrid:
    """Block storage plus the coarse index from block coordinates to storage slots."""

    def __init__(
        self,
        resolution: int,
        fields: dict[str, Field],
        device: torch.device,
        capacity: int = INITIAL_BLOCKS,
    ) -> None:
        self.resolution = resolution
        self.shift = resolution.bit_length() - 1
        self.voxels_per_block = resolution**3
        self.fields = fields
        self.device = device
        self.count = 0
        self.version = 0
        """Bumped by every change of the voxels, so that derived caches know they are stale."""
        self.coords = torch.zeros((capacity, 3), dtype=torch.int64, device=device)
        self.data = {
            name: torch.zeros(
                (capacity, self.voxels_per_block, *f.shape), dtype=f.dtype, device=device
            )
            for name, f in fields.items()
        }
        self.origin = torch.zeros(3, dtype=torch.int64, device=device)
        self.dims = torch.zeros(3, dtype=torch.int64, device=device)
        self.strides = torch.zeros(3, dtype=torch.int64, device=device)
        self.index = torch.full((0,), -1, dtype=torch.int64, device=device)
        self._origin_list = [0, 0, 0]
        self._dims_list = [0, 0, 0]
        self._stamp = torch.zeros(0, dtype=torch.int32, device=device)
        self._fine_stamp = torch.zeros(0, dtype=torch.int32, device=device)
        self._mark = 0
        """The last mark the compiled loops wrote into the stamps (negative; see below)."""
        r = torch.arange(resolution, device=device)
        x, y, z = torch.meshgrid(r, r, r, indexing="ij")
        self.local = torch.stack([x, y, z], -1).reshape(-1, 3)
        """Voxel coordinates inside a block, (R^3, 3), in storage order."""

    @property
    def capacity(self) -> int:
        return self.coords.shape[0]

    # -- index --------------------------------------------------------------------------
    def contains_box(self, lo: list[int], hi: list[int]) -> bool:
        o, d = self._origin_list, self._dims_list
        return all(o[a] <= lo[a] and hi[a] < o[a] + d[a] for a in range(3))

    def ensure_box(self, lo: list[int], hi: list[int]) -> None:
        """Grow the index so that block coordinates ``lo..hi`` (inclusive) have cells, with at
        least one unallocated layer around them."""
        lo, hi = [v - 1 for v in lo], [v + 1 for v in hi]
        if self.contains_box(lo, hi):
            return
        if self.index.numel():
            o, d = self._origin_list, self._dims_list
            lo = [min(lo[a], o[a]) for a in range(3)]
            hi = [max(hi[a], o[a] + d[a] - 1) for a in range(3)]
        new_origin = [v - INDEX_MARGIN for v in lo]
        new_dims = [hi[a] - lo[a] + 1 + 2 * INDEX_MARGIN for a in range(3)]
        cells = new_dims[0] * new_dims[1] * new_dims[2]
        if cells > MAX_INDEX_CELLS:
            raise InputError(
                f"map extent of {new_dims} blocks ({cells} index cells) is too large: "
                "check the poses (units must be metres) and max_depth"
            )
        index = torch.full(new_dims, -1, dtype=torch.int64, device=self.device)
        if self.count:
            b = self.coords[: self.count] - torch.tensor(new_origin, device=self.device)
            index[b[:, 0], b[:, 1], b[:, 2]] = torch.arange(self.count, device=self.device)
        self._set_box(new_origin, new_dims, index.reshape(-1))

    def _shrink_to(self, origin: list[int], dims: list[int]) -> None:
        """Make the (still empty) index exactly ``origin`` / ``dims``."""
        cells = dims[0] * dims[1] * dims[2]
        self._set_box(origin, dims, torch.full((cells,), -1, dtype=torch.int64, device=self.device))

    def _set_box(self, origin: list[int], dims: list[int], index: torch.Tensor) -> None:
        """Adopt the flat ``index`` of ``dims`` cells from ``origin`` and what derives from it."""
        cells = index.numel()
        self.index = index
        self._origin_list, self._dims_list = list(origin), list(dims)
        self.origin = torch.tensor(origin, dtype=torch.int64, device=self.device)
        self.dims = torch.tensor(dims, dtype=torch.int64, device=self.device)
        self.strides = torch.tensor(
            [dims[1] * dims[2], dims[2], 1], dtype=torch.int64, device=self.device
        )
        self._stamp = torch.zeros(cells, dtype=torch.int32, device=self.device)
        self._fine_stamp = torch.zeros(8 * cells, dtype=torch.int32, device=self.device)

    @property
    def box(self) -> tuple[list[int], list[int]]:
        """The index's (origin, dims) in blocks."""
        return list(self._origin_list), list(self._dims_list)

    def cells_of(self, blocks: torch.Tensor) -> torch.Tensor:
        """Index cells (N,) of block coordinates (N, 3) that lie inside the index."""
        return ((blocks - self.origin) * self.strides).sum(-1)

    def unique_cells(self, cells: torch.Tensor, half_blocks: bool = False) -> torch.Tensor:
        """Distinct values of ``cells`` (index cells, or with ``half_blocks`` the numbers
        ``cell * 8 + octant`` of half-block cells), by :func:`distinct`."""
        return distinct(cells, self._fine_stamp if half_blocks else self._stamp)

    def stamps_for_kernels(self) -> tuple[np.ndarray, np.ndarray, np.int32]:
        """The half-block and block stamps (CPU) and a mark not yet in them, for compiled
        loops that deduplicate cells by stamping: marks count down from -1, below the
        positions (>= 0) that :meth:`unique_cells` writes, so neither mistakes the other's."""
        if self._mark <= np.iinfo(np.int32).min:
            self._stamp.zero_()
            self._fine_stamp.zero_()
            self._mark = 0
        self._mark -= 1
        return self._fine_stamp.numpy(), self._stamp.numpy(), np.int32(self._mark)

    def slots_of_cells(self, cells: torch.Tensor, allocate: bool) -> torch.Tensor:
        """Slots of distinct index cells; unallocated ones get new slots when ``allocate``."""
        slots = self.index[cells]
        if not allocate:
            return slots
        new = slots < 0
        if bool(new.any()):
            fresh = torch.sort(cells[new]).values  # sorted: slot order independent of threads
            first = self.count
            self._reserve(first + fresh.numel())
            ids = torch.arange(first, first + fresh.numel(), device=self.device)
            self.index[fresh] = ids
            self.coords[first : first + fresh.numel()] = self._blocks_of_cells(fresh)
            self._allocated(first + fresh.numel())
            slots = self.index[cells]
        return slots

    def allocate_cells(self, cells: np.ndarray) -> np.ndarray:
        """:meth:`slots_of_cells` with ``allocate`` as one compiled loop (a CPU grid), which
        gives the same slots."""
        while True:
            slots, added = allocate_slots(
                cells, self.index.numpy(), self.coords.numpy(), self.count,
                self.origin.numpy(), self.dims.numpy(),
            )  # fmt: skip
            if added >= 0:
                self._allocated(self.count + added)
                return slots
            self._reserve(self.count - added)

    def _allocated(self, count: int) -> None:
        """Blocks up to ``count`` now hold the cells given them: zero their voxels."""
        if count > self.count:
            for tensor in self.data.values():
                tensor[self.count : count].zero_()
            self.count = count

    def _blocks_of_cells(self, cells: torch.Tensor) -> torch.Tensor:
        sx, sy = self._dims_list[1] * self._dims_list[2], self._dims_list[2]
        x = torch.div(cells, sx, rounding_mode="floor")
        rest = cells - x * sx
        y = torch.div(rest, sy, rounding_mode="floor")
        return torch.stack([x, y, rest - y * sy], -1) + self.origin

    def restore(
        self, coords: torch.Tensor, data: dict[str, torch.Tensor], box: tuple[list[int], list[int]]
    ) -> None:
        """Fill an empty grid with saved blocks, in their saved slot order, and the saved index
        box ``(origin, dims)`` (ray casting works relative to it, so it is part of the map)."""
        n = coords.shape[0]
        origin, dims = box
        if all(d > 0 for d in dims):
            self.ensure_box(origin, [o + d - 1 for o, d in zip(origin, dims, strict=True)])
            self._shrink_to(origin, dims)
        self._reserve(n)
        self.coords[:n] = coords
        for name, tensor in data.items():
            self.data[name][:n] = tensor
        self.count = n
        self.index[self.cells_of(coords)] = torch.arange(n, device=self.device)
        self.version += 1

    def _reserve(self, needed: int) -> None:
        if needed <= self.capacity:
            return
        capacity = max(needed, int(self.capacity * GROWTH) + 1)
        self.coords = _grown(self.coords, capacity, self.count)
        for name, tensor in self.data.items():
            self.data[name] = _grown(tensor, capacity, self.count)

    # -- voxel lookup -------------------------------------------------------------------
    def lookup_voxels(self, voxels: torch.Tensor) -> torch.Tensor:
        """Flat storage positions ``slot * R^3 + local`` of global voxels (..., 3); -1 where
        the voxel's block is not allocated (or outside the index)."""
        blocks = voxels >> self.shift
        rel = blocks - self.origin
        inside = ((rel >= 0) & (rel < self.dims)).all(-1)
        cells = (rel.clamp(min=0) * self.strides).sum(-1).clamp_(max=max(self.index.numel() - 1, 0))
        slots = self.index[cells] if self.index.numel() else torch.full_like(cells, -1)
        slots = torch.where(inside, slots, -1)
        r = self.resolution
        local = voxels - (blocks << self.shift)
        lin = (local[..., 0] * r + local[..., 1]) * r + local[..., 2]
        return torch.where(slots >= 0, slots * self.voxels_per_block + lin, -1)

    def flat(self, name: str) -> torch.Tensor:
        """A field viewed as (capacity * R^3, ...), for lookups by flat storage position."""
        t = self.data[name]
        return t.view(-1, *t.shape[2:])

    # -- bookkeeping --------------------------------------------------------------------
    def voxel_origins(self, slots: torch.Tensor) -> torch.Tensor:
        """Global coordinates of voxel (0, 0, 0) of each slot, (N, 3) int64."""
        return self.coords[slots] << self.shift

    def memory_bytes(self) -> dict[str, int]:
        """Bytes held (capacity), bytes used by allocated blocks, and the index's bytes."""
        per_block = sum(t[0].numel() * t.element_size() for t in self.data.values()) + 24
        return {
            "allocated_bytes": per_block * self.capacity,
            "used_bytes": per_block * self.count,
            "index_bytes": self.index.numel() * 8 + (self._stamp.numel() * 9) * 4,
            "bytes_per_block": per_block,
        }
