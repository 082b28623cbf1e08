"""Refinement options on hand-made label images, with a scripted segmenter returning known masks.

Each test changes one option and checks the output changes exactly as the thesis specifies
it. No model is loaded here.
"""

from __future__ import annotations

from itertools import product

import numpy as np
from scripted_sam import (
    CHAIR,
    FLOOR,
    PICTURE,
    TABLE,
    WALL,
    ScriptedSegmenter,
    anchor,
    class_oracle,
    room,
    run,
    scripted,
)

from mapsam.refinement.components import (
    covers_multiple_labels,
    find_components,
    largest_inscribed_rectangle,
    snapped_centroid,
)
from mapsam.refinement.grid import grid_points


# -- components ---------------------------------------------------------------------------------
def test_dilation_groups_nearby_fragments_into_one_component():
    lab = np.zeros((20, 40), np.uint8)
    lab[5:10, 2:8] = CHAIR
    lab[5:10, 12:18] = CHAIR  # 4 px gap: joined by a 7x7 dilation
    lab[5:10, 30:36] = CHAIR  # 12 px gap: separate
    comps = find_components(lab, dilation=7)
    assert sorted(c.area for c in comps) == [30, 60]
    joined = max(comps, key=lambda c: c.area)
    assert joined.bbox == (2, 5, 17, 9)  # the class pixels' box, not the dilated one
    assert len(find_components(lab, dilation=1)) == 3
    assert find_components(np.zeros((5, 5), np.uint8)) == []


def test_centroid_is_moved_onto_the_component():
    ring = np.zeros((21, 21), np.uint8)
    ring[2:19, 2:19] = CHAIR
    ring[6:15, 6:15] = 0  # the centroid (10, 10) falls into the hole
    (comp,) = find_components(ring)
    x, y = snapped_centroid(comp)
    assert ring[y, x] == CHAIR
    assert min(abs(x - 10), abs(y - 10)) == 0 and max(abs(x - 10), abs(y - 10)) == 5
    block = np.zeros((9, 9), np.uint8)
    block[2:7, 2:7] = CHAIR
    assert snapped_centroid(find_components(block)[0]) == (4, 4)


def brute_force_rectangle_area(mask: np.ndarray) -> int:
    h, w = mask.shape
    best = 0
    for y0, x0 in product(range(h), range(w)):
        for y1, x1 in product(range(y0, h), range(x0, w)):
            if mask[y0 : y1 + 1, x0 : x1 + 1].all():
                best = max(best, (y1 - y0 + 1) * (x1 - x0 + 1))
    return best


def test_largest_inscribed_rectangle_matches_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(20):
        mask = rng.random((7, 9)) < 0.7
        x0, y0, x1, y1 = largest_inscribed_rectangle(mask)
        area = (x1 - x0 + 1) * (y1 - y0 + 1) if mask.any() else 0
        if mask.any():
            assert mask[y0 : y1 + 1, x0 : x1 + 1].all()
        assert area == brute_force_rectangle_area(mask)


def l_shape() -> np.ndarray:
    """A thin vertical bar joined to a big square: the centroid and the Ib centre differ."""
    lab = np.zeros((40, 40), np.uint8)
    lab[2:38, 2:6] = TABLE
    lab[20:38, 6:36] = TABLE
    return lab


def test_ib_prompts_the_largest_inscribed_rectangle_centre():
    lab = l_shape()
    _, seg_normal = run(lab, class_oracle(lab), preset="erd")
    _, seg_ib = run(lab, class_oracle(lab), preset="erd+Ib")
    normal, ib = seg_normal.prompts[0].point, seg_ib.prompts[0].point
    assert ib == (18.0, 28.0)  # centre of rows 20..37, cols 2..35 (rounded down)
    assert normal != ib
    assert lab[int(normal[1]), int(normal[0])] == TABLE


# -- region selection ---------------------------------------------------------------------------
def test_ns_drops_components_under_the_area_fraction():
    lab = np.full((100, 100), WALL, np.uint8)  # 10000 px: 0.1% = 10 px
    lab[10:13, 10:13] = CHAIR  # 9 px: dropped
    lab[50:52, 50:55] = TABLE  # 10 px: kept
    _, seg = run(lab, class_oracle(lab), preset="erd+Ns", dilation=1)
    prompted = {lab[int(p.point[1]), int(p.point[0])] for p in seg.prompts}
    assert prompted == {WALL, TABLE}
    _, seg_all = run(lab, class_oracle(lab), preset="erd", dilation=1)
    assert {lab[int(p.point[1]), int(p.point[0])] for p in seg_all.prompts} == {WALL, CHAIR, TABLE}


def test_ns_area_and_prompt_box_on_the_class_pixels_or_the_dilated_blob():
    lab = np.full((100, 100), WALL, np.uint8)  # Ns threshold: 10 px
    lab[10:13, 10:13] = CHAIR  # 9 px; its 7x7-dilated blob is 9x9 = 81 px
    chair = next(c for c in find_components(lab) if c.label == CHAIR)
    assert (chair.area, chair.blob_area) == (9, 81)
    assert chair.measured_bbox("pixels") == (10, 10, 12, 12)
    assert chair.measured_bbox("blob") == (7, 7, 15, 15)
    _, seg = run(lab, class_oracle(lab), preset="erd+Ns")
    assert prompted_classes(seg, lab) == {WALL}
    _, seg = run(lab, class_oracle(lab), preset="erd+Ns", area_of="blob", box_of="blob")
    assert prompted_classes(seg, lab) == {WALL, CHAIR}
    box = next(p.box for p in seg.prompts if lab[anchor(p)[1], anchor(p)[0]] == CHAIR)
    assert box == (7.0, 7.0, 15.0, 15.0)
    _, seg = run(lab, class_oracle(lab), preset="erd")
    box = next(p.box for p in seg.prompts if lab[anchor(p)[1], anchor(p)[0]] == CHAIR)
    assert box == (10.0, 10.0, 12.0, 12.0)


def test_nm_rejects_components_whose_region_covers_other_labels():
    lab = np.full((40, 40), WALL, np.uint8)
    lab[10:20, 10:20] = PICTURE  # a hole in the wall component
    (wall,) = [c for c in find_components(lab) if c.label == WALL]
    assert covers_multiple_labels(wall, lab)
    _, seg = run(lab, class_oracle(lab), preset="erd+Nm")
    assert [lab[int(p.point[1]), int(p.point[0])] for p in seg.prompts] == [PICTURE]
    _, seg_all = run(lab, class_oracle(lab), preset="erd")
    assert len(seg_all.prompts) == 2
    # a neighbour beside the outline does not count; a chair inside the floor does
    multi = {c.label: covers_multiple_labels(c, room()) for c in find_components(room())}
    assert multi == {WALL: False, FLOOR: True, CHAIR: False}


def test_max_prompts_keeps_the_largest_components():
    lab = room()  # wall 480 px, floor 640, chair 80
    _, seg = run(lab, class_oracle(lab), max_prompts=2)
    assert prompted_classes(seg, lab) == {WALL, FLOOR}


# -- exclusion and direct assignment ------------------------------------------------------------
def prompted_classes(seg: ScriptedSegmenter, lab: np.ndarray) -> set[int]:
    return {int(lab[y, x]) for x, y in map(anchor, seg.prompts)}


def test_nw_and_nwf_never_prompt_wall_and_floor():
    lab = room()
    for preset, expected in (
        ("erd", {WALL, FLOOR, CHAIR}),
        ("erd+nW", {FLOOR, CHAIR}),
        ("erd+nWF", {CHAIR}),
    ):
        _, seg = run(lab, class_oracle(lab), preset=preset)
        assert prompted_classes(seg, lab) == expected, preset


def test_nwm_assigns_the_prompt_class_and_paints_it_first():
    lab = room()
    everything = np.ones(lab.shape, bool)
    floor_mask = lab != WALL  # floor + chair area
    chair_mask = lab == CHAIR
    table = {WALL: everything, FLOOR: floor_mask, CHAIR: chair_mask}
    # Normal fill: the wall's whole-image mask takes the majority (floor) and, being the largest,
    # is painted first; the floor and chair masks then overwrite: the wall area becomes floor.
    normal, _ = run(lab, scripted(table), preset="erd", guard_share=None)
    assert (normal.labels[:12] == FLOOR).all()
    # nWm: the wall mask paints wall (its prompt's class), first; floor and chair overwrite.
    direct, _ = run(lab, scripted(table), preset="erd+nWm", guard_share=None)
    np.testing.assert_array_equal(direct.labels, lab)
    # direct masks go first even when smaller than a normal mask that covers them
    small_wall = np.zeros(lab.shape, bool)
    small_wall[:5] = True
    big_floor = np.ones(lab.shape, bool)
    big_floor[:2] = False
    table2 = {WALL: small_wall, FLOOR: big_floor, CHAIR: chair_mask}
    res, _ = run(lab, scripted(table2), preset="erd+nWm", guard_share=None)
    assert (res.labels[:2] == WALL).all() and (res.labels[2:5] == FLOOR).all()


def test_nwfm_direct_assigns_floor_too():
    lab2 = room()
    lab2[12:18] = WALL  # wall is the majority of the image
    everything = np.ones(lab2.shape, bool)  # the floor prompt's mask spans the whole image
    table = {WALL: lab2 == WALL, FLOOR: everything, CHAIR: lab2 == CHAIR}
    by_majority, _ = run(lab2, scripted(table), preset="erd+nWm", guard_share=None)
    assert not (by_majority.labels == FLOOR).any()  # the floor mask was labelled wall
    direct, _ = run(lab2, scripted(table), preset="erd+nWFm", guard_share=None)
    np.testing.assert_array_equal(direct.labels, lab2)


# -- prompt type --------------------------------------------------------------------------------
def test_prompt_types_normal_obb_op():
    lab = room()
    _, seg = run(lab, class_oracle(lab), preset="erd", dilation=1)
    chair = next(p for p in seg.prompts if lab[anchor(p)[1], anchor(p)[0]] == CHAIR)
    assert chair.kind == "point+box" and chair.box == (5.0, 18.0, 14.0, 25.0)
    _, seg = run(lab, class_oracle(lab), preset="erd+Obb")
    assert {p.kind for p in seg.prompts} == {"box"}
    _, seg = run(lab, class_oracle(lab), preset="erd+Op")
    assert {p.kind for p in seg.prompts} == {"point"}


# -- fill ---------------------------------------------------------------------------------------
def test_erd_inherits_and_max_takes_the_surroundings_majority():
    lab = np.full((20, 30), WALL, np.uint8)
    lab[:, 20:] = FLOOR
    pseudo = lab.copy()
    pseudo[5:10, 5:10] = CHAIR  # a wrong blob inside the wall that SAM's masks leave uncovered
    wall_mask = lab == WALL
    wall_mask[5:10, 5:10] = False
    table = {WALL: wall_mask, FLOOR: lab == FLOOR, CHAIR: np.zeros(lab.shape, bool)}
    erd, _ = run(pseudo, scripted(table), preset="erd")
    assert (erd.labels[5:10, 5:10] == CHAIR).all()
    mx, _ = run(pseudo, scripted(table), preset="max")
    np.testing.assert_array_equal(mx.labels, lab)


# -- painting order and grid --------------------------------------------------------------------
def test_smaller_masks_win_where_masks_overlap():
    lab = np.full((30, 30), WALL, np.uint8)
    lab[10:20, 10:20] = PICTURE
    big = np.ones(lab.shape, bool)  # the wall's mask also covers the picture
    table = {WALL: big, PICTURE: lab == PICTURE}
    res, _ = run(lab, scripted(table), preset="erd")
    np.testing.assert_array_equal(res.labels, lab)
    assert res.record()["prompts"][0]["pixels_won"] == 900 - 100


def test_grid_points_and_majority_vote():
    assert grid_points((320, 240)) == [
        (16 + 32 * i, 16 + 32 * j) for j in range(7) for i in range(10)
    ]
    assert len(grid_points((1296, 968))) == 80
    assert grid_points((40, 30), spacing=20) == [(10, 10), (30, 10)]
    truth = room(30, 40)
    pseudo = truth.copy()
    pseudo[18:26, 5:9] = FLOOR  # part of the chair is floor in the pseudo-label
    res, seg = run(pseudo, class_oracle(truth), strategy="grid", grid_spacing=4, guard_share=None)
    assert {p.kind for p in seg.prompts} == {"point"} and len(seg.prompts) == 10 * 7
    # every chair-point mask is the whole chair, majority chair (48 of 80 px): chair restored
    np.testing.assert_array_equal(res.labels, truth)
    pseudo[18:26, 5:11] = FLOOR  # now floor holds the majority under the chair mask
    res, _ = run(pseudo, class_oracle(truth), strategy="grid", grid_spacing=4, guard_share=None)
    assert (res.labels[18:26, 5:15] == FLOOR).all()


# -- rejection (beyond the thesis) --------------------------------------------------------------
def test_low_predicted_iou_masks_are_rejected_and_the_pseudo_label_kept():
    lab = room()
    chair_big = np.zeros(lab.shape, bool)
    chair_big[17:27, 4:16] = True  # SAM bleeds the chair onto the floor, with a low score
    table = {WALL: lab == WALL, FLOOR: lab == FLOOR, CHAIR: chair_big}
    scores = {WALL: 0.95, FLOOR: 0.95, CHAIR: 0.4}
    # guard off: the floor's own mask covers the bleed, and the guard would hold it back too
    plain, _ = run(lab, scripted(table, scores), preset="erd", guard_share=None)
    assert (plain.labels[17:27, 4:16] == CHAIR).all()
    strict, _ = run(
        lab, scripted(table, scores), preset="erd", min_predicted_iou=0.5, guard_share=None
    )
    np.testing.assert_array_equal(strict.labels, lab)
    rec = strict.record()["prompts"]
    assert [p["rejected"] is not None for p in rec] == [False, False, True]


def test_component_coverage_and_majority_share_rejections():
    lab = room()
    tiny = np.zeros(lab.shape, bool)
    tiny[0:2, 0:2] = True  # the wall prompt returns a sliver elsewhere
    spanning = np.zeros(lab.shape, bool)
    spanning[10:30, :] = True  # the chair prompt returns the floor and a strip of wall
    table = {WALL: tiny, FLOOR: lab == FLOOR, CHAIR: spanning}
    res, _ = run(lab, scripted(table), preset="erd+nWm", min_component_coverage=0.5)
    assert res.decisions[0].rejected and "component" in res.decisions[0].rejected
    assert res.decisions[2].rejected is None
    res, _ = run(lab, scripted(table), preset="erd+nWm", min_majority_share=0.9)
    assert res.decisions[0].rejected is None  # all wall under it: share 1
    assert "share" in res.decisions[2].rejected  # labelled floor, but floor is 80% of it
