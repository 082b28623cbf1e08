"""The semantic TSDF map: Kimera's fusion, ray-cast accuracy on an exact scene, persistence,
mesh export, memory, bad input and the smoothing of the rendered posterior."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
import torch

from mapsam import labels as nyu40
from mapsam.errors import InputError
from mapsam.mapping import MapConfig, SemanticMap
from mapsam.mapping.blocks import BlockGrid, Field
from mapsam.mapping.mesh import Mesh
from mapsam.mapping.semantics import RENORM_AT
from mapsam.testing.analytic_scene import (
    box_surface_points,
    furnished_room,
    look_at,
    orbit_poses,
    pinhole,
)

SIZE = (96, 72)
K = pinhole(SIZE)


def wall_frame(size=(16, 12), depth=1.0):
    """A camera at the origin looking along +z at a wall ``depth`` away."""
    return np.full((size[1], size[0]), depth, np.float32), pinhole(size), np.eye(4)


def wall_point(depth=1.0):
    """A world point on the wall straight ahead (its voxel is in the band)."""
    return np.array([[0.01, 0.01, depth]])


@pytest.fixture(scope="module")
def room_map():
    """The furnished room integrated at 5 cm from 36 exact frames with GT labels."""
    room = furnished_room()
    smap = SemanticMap(MapConfig(voxel_size=0.05))
    for f in room.frames(orbit_poses(room, 36), K, SIZE):
        assert smap.integrate(f.depth, f.K_depth, f.pose, labels=f.gt)
    return room, smap


# -- fusion ---------------------------------------------------------------------------------
def test_fusion_matches_hand_computed_bayes():
    p = 0.8
    smap = SemanticMap(MapConfig(voxel_size=0.05, measurement_probability=p))
    depth, Kw, pose = wall_frame()
    h, w = depth.shape
    for label in (5, 5, 7):
        smap.integrate(depth, Kw, pose, labels=np.full((h, w), label, np.uint8))
    smap.integrate(depth, Kw, pose, labels=np.zeros((h, w), np.uint8))  # unknown: no change
    L = smap.voxel_log_probs(wall_point()).double().numpy()[0]
    counts = np.zeros(40)
    counts[5 - 1], counts[7 - 1] = 2, 1
    expected = math.log(1 / 40) + counts * math.log(p) + (3 - counts) * math.log(1 - p)
    np.testing.assert_allclose(L, expected, atol=1e-4)
    # the posterior Kimera reads: p(5) = 0.8^2 0.2 / (0.8^2 0.2 + 0.8 0.2^2 + 38 * 0.2^3)
    r = smap.render(Kw, pose, (w, h))
    assert (r.label == 5).all()
    expected_conf = 0.8**2 * 0.2 / (0.8**2 * 0.2 + 0.8 * 0.2**2 + 38 * 0.2**3)
    np.testing.assert_allclose(r.confidence, expected_conf, rtol=1e-5)


def test_conflicting_labels_resolve_by_counts():
    smap = SemanticMap(MapConfig(voxel_size=0.05))
    depth, Kw, pose = wall_frame()
    h, w = depth.shape
    for label in (3, 8, 3, 8, 3):
        smap.integrate(depth, Kw, pose, labels=np.full((h, w), label, np.uint8))
    assert (smap.render(Kw, pose, (w, h)).label == 3).all()  # 3 votes to 2
    for _ in range(2):
        smap.integrate(depth, Kw, pose, labels=np.full((h, w), 8, np.uint8))
    assert (smap.render(Kw, pose, (w, h)).label == 8).all()  # 4 votes to 3


def test_soft_probabilities_generalise_hard_labels_and_low_confidence_is_ignored():
    depth, Kw, pose = wall_frame()
    h, w = depth.shape
    hard = SemanticMap(MapConfig(voxel_size=0.05, semantic_dtype="float32"))
    soft = SemanticMap(MapConfig(voxel_size=0.05, semantic_dtype="float32"))
    onehot = np.zeros((h, w, 40), np.float32)
    onehot[..., 11 - 1] = 1
    hard.integrate(depth, Kw, pose, labels=np.full((h, w), 11, np.uint8))
    soft.integrate(depth, Kw, pose, probs=onehot)
    np.testing.assert_allclose(
        soft.voxel_log_probs(wall_point()), hard.voxel_log_probs(wall_point()), atol=1e-5
    )
    gated = SemanticMap(MapConfig(voxel_size=0.05, min_confidence=0.5))
    unsure = np.full((h, w, 40), 0.6 / 39, np.float32)
    unsure[..., 2 - 1] = 0.4  # the most likely class, but below the threshold
    gated.integrate(depth, Kw, pose, probs=unsure)
    conf = np.full((h, w), 0.3, np.float32)
    gated.integrate(depth, Kw, pose, labels=np.full((h, w), 4, np.uint8), confidence=conf)
    r = gated.render(Kw, pose, (w, h))
    assert r.hit.all() and (r.label == 0).all() and (r.confidence == 0).all()


def test_scores_stay_exact_past_float16_range():
    """~1100 measurements of one voxel: the float16 scores are shifted, the decision is not."""
    smap = SemanticMap(MapConfig(voxel_size=0.05))
    depth, Kw, pose = wall_frame(size=(4, 3))
    h, w = depth.shape
    for i in range(int(RENORM_AT) + 80):
        label = 6 if i % 3 else 9  # 2 : 1
        smap.integrate(depth, Kw, pose, labels=np.full((h, w), label, np.uint8))
    L = smap.voxel_log_probs(wall_point()).double().numpy()[0]
    n = int(RENORM_AT) + 80
    n9 = len(range(0, n, 3))
    log_odds = math.log(0.8 / 0.2)
    assert L.argmax() == 6 - 1
    assert L[6 - 1] - L[9 - 1] == pytest.approx((n - 2 * n9) * log_odds, rel=1e-3)
    assert (smap.render(Kw, pose, (w, h)).label == 6).all()


# -- ray casting ----------------------------------------------------------------------------
def test_render_depth_and_labels_match_the_exact_scene(room_map):
    room, smap = room_map
    vs = smap.config.voxel_size
    errors, correct, hits, pixels = [], 0, 0, 0
    for pose in orbit_poses(room, 7)[1:]:  # poses between the integrated ones
        depth, gt = room.render(K, pose, SIZE)
        r = smap.render(K, pose, SIZE)
        both = r.hit & (depth < smap.config.max_depth)
        errors.append(np.abs(r.depth[both] - depth[both]))
        correct += int((r.label[both] == gt[both]).sum())
        hits += int(both.sum())
        pixels += int((depth < smap.config.max_depth).sum())
    assert np.median(np.concatenate(errors)) < 0.25 * vs
    assert hits / pixels > 0.97
    assert correct / hits >= 0.98


def test_render_any_camera_size_and_the_distribution(room_map):
    room, smap = room_map
    pose = orbit_poses(room, 7)[2]
    big = (1296, 968)
    K_big = pinhole(big)
    r = smap.render(K_big, pose, big, with_probs=True)
    assert r.depth.shape == r.label.shape == r.confidence.shape == (968, 1296)
    assert r.probs.shape == (968, 1296, 40)
    depth, gt = room.render(K_big, pose, big)
    both = r.hit & (depth < smap.config.max_depth)
    assert both.mean() > 0.95
    assert (r.label[both] == gt[both]).mean() >= 0.98
    labelled = r.label > 0
    np.testing.assert_allclose(r.probs[labelled].sum(-1), 1, atol=1e-4)
    np.testing.assert_array_equal(r.probs[labelled].argmax(-1) + 1, r.label[labelled])
    np.testing.assert_allclose(r.probs[labelled].max(-1), r.confidence[labelled], rtol=1e-5)
    # looking out of the room through a wall from outside: nothing mapped faces this way
    away = look_at(np.array([3.0, -4.0, 1.5]), np.array([3.0, -9.0, 1.5]))
    r = smap.render(K, away, SIZE)
    assert not r.hit.any() and not r.label.any()


def test_float16_scores_decide_as_float32(room_map):
    room, smap16 = room_map
    smap32 = SemanticMap(MapConfig(voxel_size=0.05, semantic_dtype="float32"))
    for f in room.frames(orbit_poses(room, 36), K, SIZE):
        smap32.integrate(f.depth, f.K_depth, f.pose, labels=f.gt)
    pose = orbit_poses(room, 7)[3]
    a, b = smap16.render(K, pose, SIZE), smap32.render(K, pose, SIZE)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert (a.label == b.label).mean() > 0.999


# -- persistence and export -----------------------------------------------------------------
def test_save_load_is_exact(room_map, tmp_path):
    room, smap = room_map
    smap.save(tmp_path / "map.npz")
    back = SemanticMap.load(tmp_path / "map.npz")
    assert back.config == smap.config
    assert back.counters == smap.counters
    for name, tensor in smap.grid.data.items():
        assert torch.equal(back.grid.data[name][: back.grid.count], tensor[: smap.grid.count])
    pose = orbit_poses(room, 7)[4]
    a, b = smap.render(K, pose, SIZE), back.render(K, pose, SIZE)
    for field in ("depth", "label", "confidence"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a mapsam map"):
        SemanticMap.load(tmp_path / "junk.npz")


def test_mesh_is_a_labelled_ply_that_trimesh_opens(room_map, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    room, smap = room_map
    mesh = smap.to_mesh()
    mesh.write_ply(tmp_path / "mesh.ply")
    loaded = trimesh.load(tmp_path / "mesh.ply", process=False)
    assert len(loaded.faces) == len(mesh.faces) > 1000
    lo, hi = loaded.bounds
    assert (lo > -0.1).all() and (hi < np.asarray(room.size) + 0.1).all()
    np.testing.assert_array_equal(loaded.visual.vertex_colors[:, :3], nyu40.PALETTE[mesh.labels])
    floor = loaded.triangles_center[:, 2] < 0.03
    assert loaded.face_normals[floor, 2].mean() > 0.9  # faces look into the free space
    present = set(np.unique(mesh.labels)) - {0}
    assert {nyu40.ID["wall"], nyu40.ID["floor"], nyu40.ID["table"]} <= present
    # mapsam reads its own mesh back, confidence (quantised to 1/65535) included.
    back = Mesh.read_ply(tmp_path / "mesh.ply")
    np.testing.assert_array_equal(back.vertices, mesh.vertices)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_array_equal(back.labels, mesh.labels)
    assert 0.5 < mesh.confidence.mean() <= 1
    np.testing.assert_allclose(back.confidence, mesh.confidence, atol=0.5 / 65535 + 1e-6)
    cut = tmp_path / "cut.ply"
    cut.write_bytes((tmp_path / "mesh.ply").read_bytes()[:-100])
    with pytest.raises(InputError, match=r"cut\.ply: not a mesh mapsam wrote, or cut short"):
        Mesh.read_ply(cut)


# -- memory ---------------------------------------------------------------------------------
def test_memory_follows_surface_not_volume():
    """Only surface blocks exist: a 10 x 10 x 3 m room at 3 cm with 40 classes stays well
    under 1.5 GB (a dense grid over it is ~2.5x larger); twice the height adds area, not
    volume."""
    smap = SemanticMap(MapConfig(voxel_size=0.03))
    smap.reserve(box_surface_points((10.0, 10.0, 3.0), 0.03))
    stats = smap.memory_stats()
    print(f"10x10x3 m room, 3 cm, 40 classes: {stats['used_bytes'] / 2**30:.2f} GiB")
    assert stats["used_bytes"] < 1.5e9
    assert stats["dense_bytes"] > 2 * stats["used_bytes"]
    low, tall = (SemanticMap(MapConfig(voxel_size=0.03, semantics=False)) for _ in range(2))
    n_low = low.reserve(box_surface_points((10.0, 10.0, 3.0), 0.03))
    n_tall = tall.reserve(box_surface_points((10.0, 10.0, 6.0), 0.03))
    area = (2 * 100 + 4 * 60) / (2 * 100 + 4 * 30)
    assert n_tall / n_low == pytest.approx(area, rel=0.1)  # volume would say 2.0


# -- bad input ------------------------------------------------------------------------------
def test_bad_input_is_rejected_or_skipped_and_counted():
    smap = SemanticMap(MapConfig(voxel_size=0.05))
    depth, Kw, pose = wall_frame()
    h, w = depth.shape
    with pytest.raises(InputError, match="labels: size"):
        smap.integrate(depth, Kw, pose, labels=np.ones((h + 1, w), np.uint8))
    with pytest.raises(InputError, match=r"0\.\.40"):
        smap.integrate(depth, Kw, pose, labels=np.full((h, w), 41, np.int32))
    with pytest.raises(InputError, match="probs"):
        smap.integrate(depth, Kw, pose, probs=np.ones((h, w, 3), np.float32))
    with pytest.raises(InputError, match="not both"):
        smap.integrate(depth, Kw, pose, labels=np.ones((h, w), np.uint8), probs=np.ones((h, w, 40)))
    with pytest.raises(InputError, match="depth"):
        smap.integrate(np.ones(5, np.float32), Kw, pose)
    with pytest.raises(InputError, match="rotation"):
        smap.integrate(depth, Kw, np.diag([2.0, 1, 1, 1]))
    bad_pose = np.full((4, 4), np.nan)
    assert not smap.integrate(depth, Kw, bad_pose)
    assert not smap.integrate(np.zeros_like(depth), Kw, pose)  # no usable depth
    holes = depth.copy()
    holes[:, ::2] = np.nan  # NaN pixels are just missing
    assert smap.integrate(holes, Kw, pose, labels=np.full((h, w), 2, np.uint8))
    assert smap.counters == {"skipped_pose": 1, "skipped_empty": 1, "integrated": 1}
    with pytest.raises(InputError, match="voxel_size"):
        SemanticMap(MapConfig(voxel_size=0))


def test_an_empty_map_renders_nothing_and_round_trips(tmp_path):
    smap = SemanticMap(MapConfig(voxel_size=0.05))
    r = smap.render(K, np.eye(4), SIZE, with_probs=True)
    assert not r.hit.any() and not r.label.any() and r.probs.shape == (*SIZE[::-1], 40)
    assert len(smap.to_mesh().faces) == 0
    smap.save(tmp_path / "empty.npz")
    assert SemanticMap.load(tmp_path / "empty.npz").grid.count == 0


# -- smoothing of the rendered posterior --------------------------------------------------------
def two_class_render(h=20, w=30):
    """Wall (left) and chair (right) posteriors with a lone chair pixel, a hole, and a border."""
    from mapsam.mapping import RenderResult

    label = np.full((h, w), 1, np.uint8)
    label[:, w // 2 :] = 5
    label[6, 6] = 5  # one pixel off
    label[12:16, 3:7] = 0  # nothing hit
    probs = np.zeros((h, w, 40), np.float32)
    for c in (1, 5):
        probs[label == c, c - 1] = 0.9
        probs[label == c, (6 - c) - 1] = 0.1  # the other class
    conf = probs.max(-1)
    return RenderResult(np.where(label > 0, 2.0, 0).astype(np.float32), label, conf, probs)


def test_smoothing_blurs_the_whole_posterior_then_takes_the_argmax():
    from scipy import ndimage

    from mapsam.mapping import RenderResult
    from mapsam.mapping.smoothing import smooth_render

    r = two_class_render()
    assert smooth_render(r, 0) is r
    s = smooth_render(r, 1.0)
    expected = ndimage.gaussian_filter(r.probs, (1, 1, 0), mode="mirror", truncate=4)
    np.testing.assert_allclose(s.probs, expected, atol=1e-6)
    hit = r.label > 0
    np.testing.assert_array_equal(s.label[hit], expected[hit].argmax(-1) + 1)
    clean = r.label.copy()
    clean[6, 6] = 1  # the lone pixel takes its surroundings' class; the border stays put
    np.testing.assert_array_equal(s.label, clean)  # and the hole stays unknown
    total = expected[hit].sum(-1)
    np.testing.assert_allclose(s.confidence[hit], expected[hit].max(-1) / total, rtol=1e-5)
    with pytest.raises(InputError, match="posterior"):
        smooth_render(RenderResult(r.depth, r.label, r.confidence), 1.0)
    with pytest.raises(InputError, match="smoothing_sigma"):
        smooth_render(r, -1)


def test_render_smoothing_is_exact_on_the_map_posterior(room_map):
    from scipy import ndimage

    from mapsam.mapping import RenderConfig

    room, smap = room_map
    pose = orbit_poses(room, 7)[1]
    plain = smap.render(K, pose, SIZE, with_probs=True)
    smooth = smap.render(K, pose, SIZE, smoothing_sigma=1.0)
    assert smooth.probs is None
    blurred = ndimage.gaussian_filter(plain.probs, (1, 1, 0), mode="mirror", truncate=4)
    hit = plain.label > 0
    np.testing.assert_array_equal(smooth.label[hit], blurred[hit].argmax(-1) + 1)
    np.testing.assert_array_equal(smooth.label > 0, hit)
    assert 0 < (smooth.label != plain.label).sum() < 0.05 * hit.sum()
    with pytest.raises(InputError, match="smoothing_sigma"):
        RenderConfig(smoothing_sigma=float("nan"))


def test_storage_reserved_up_front_gives_the_same_map():
    room = furnished_room()
    frames = room.frames(orbit_poses(room, 4), pinhole(SIZE), SIZE)
    grown, reserved = SemanticMap(), SemanticMap(initial_blocks=5000)
    assert reserved.grid.capacity == 5000
    for m in (grown, reserved):
        for f in frames:
            m.integrate(f.depth, f.K_depth, f.pose, labels=f.gt)
    n = grown.grid.count
    assert reserved.grid.count == n and reserved.grid.capacity == 5000  # it never grew
    for name, tensor in grown.grid.data.items():
        assert torch.equal(tensor[:n], reserved.grid.data[name][:n]), name
    with pytest.raises(InputError, match="initial_blocks"):
        SemanticMap(initial_blocks=0)


def test_compiled_block_allocation_gives_the_torch_slots():
    """New blocks take slots in ascending cell order either way, also when storage is full."""
    fields = {"tsdf": Field((), torch.float32)}
    grids = [BlockGrid(8, fields, torch.device("cpu"), capacity=1) for _ in range(2)]
    for g in grids:
        g.ensure_box([0, 0, 0], [9, 9, 9])
    rng = np.random.default_rng(0)
    for _ in range(3):
        cells = rng.permutation(np.unique(rng.integers(0, grids[0].index.numel(), 60)))
        a = grids[0].slots_of_cells(torch.from_numpy(cells), allocate=True)
        b = grids[1].allocate_cells(cells)
        assert torch.equal(a, torch.from_numpy(b))
    assert grids[0].count == grids[1].count > 60 and grids[1].capacity >= grids[1].count
    n = grids[0].count
    assert torch.equal(grids[0].coords[:n], grids[1].coords[:n])
    assert torch.equal(grids[0].index, grids[1].index)


@pytest.mark.parametrize("compiled", [False, True])
def test_blocks_are_zeroed_when_allocated(compiled):
    """Storage beyond the used blocks is left unwritten when it grows; allocation zeroes it."""
    grid = BlockGrid(8, {"tsdf": Field((), torch.float32)}, torch.device("cpu"), capacity=4)
    grid.ensure_box([0, 0, 0], [3, 3, 3])
    cells = np.array([5, 9, 2])
    grid.data["tsdf"].fill_(7.0)  # what reused memory may hold
    if compiled:
        grid.allocate_cells(cells)
    else:
        grid.slots_of_cells(torch.from_numpy(cells), allocate=True)
    assert grid.count == 3 and (grid.data["tsdf"][:3] == 0).all()
    assert (grid.data["tsdf"][3:] == 7).all()  # not yet allocated: untouched


def test_more_threads_give_the_same_map_and_renders():
    room = furnished_room()
    frames = room.frames(orbit_poses(room, 3), pinhole(SIZE), SIZE)
    maps = [SemanticMap(threads=t) for t in (1, min(2, numba.config.NUMBA_NUM_THREADS))]
    for m in maps:
        for f in frames:
            m.integrate(f.depth, f.K_depth, f.pose, labels=f.gt)
    a, b = (m.grid for m in maps)
    assert a.count == b.count > 0
    for name in a.data:
        assert torch.equal(a.data[name][: a.count], b.data[name][: b.count]), name
    ra, rb = (m.render(frames[1].K_color, frames[1].pose, SIZE) for m in maps)
    assert ra.hit.mean() > 0.5
    assert np.array_equal(ra.depth, rb.depth) and np.array_equal(ra.label, rb.label)
    with pytest.raises(InputError, match="threads"):
        SemanticMap(threads=0)


def test_map_updates_leave_torch_thread_count_as_it_was():
    """numba's OpenMP layer shares its thread count with torch: a map update must not hand a
    process that chose one torch thread all the cores (its training would spin beside others)."""
    room = furnished_room()
    frame = room.frames(orbit_poses(room, 1), pinhole(SIZE), SIZE)[0]
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        SemanticMap(threads=1).integrate(frame.depth, frame.K_depth, frame.pose, labels=frame.gt)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
