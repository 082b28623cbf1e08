"""The guard: a mask may not repaint another object it does not plainly correct."""

from __future__ import annotations

import numpy as np
import pytest
from scripted_sam import (
    BOOKS,
    CHAIR,
    DOOR,
    FLOOR,
    LAMP,
    PICTURE,
    SHELF,
    TABLE,
    WALL,
    ScriptedSegmenter,
    anchor,
    class_oracle,
    rgb_for,
    room,
    run,
    scripted,
)

from mapsam.errors import InputError
from mapsam.refinement import (
    Prompt,
    RefineConfig,
    refine_image,
)


# -- the guard ----------------------------------------------------------------------------------
def test_guard_keeps_a_thin_object_that_a_large_mask_half_covers():
    lab = np.full((40, 40), WALL, np.uint8)
    lab[8:32, 20:23] = LAMP  # a thin lamp, right in the pseudo-label
    lamp_part = np.zeros(lab.shape, bool)
    lamp_part[20:32, 20:23] = True  # SAM's own lamp mask covers its lower half only
    table = {WALL: ~lamp_part, LAMP: lamp_part}  # the wall mask runs over the upper half
    plain, _ = run(lab, scripted(table), preset="erd", guard_share=None)
    assert (plain.labels[8:20, 20:23] == WALL).all(), "unguarded, half the lamp turns to wall"
    guarded, _ = run(lab, scripted(table), preset="erd", guard_share=0.2)
    np.testing.assert_array_equal(guarded.labels, lab)
    wall = next(d for d in guarded.decisions if d.label == WALL)
    assert wall.held_back == 12 * 3 and guarded.record()["prompts"][0]["held_back"] == 36


def test_guard_keeps_an_object_whose_own_mask_took_a_neighbours_label():
    lab = np.full((40, 40), WALL, np.uint8)
    lab[10:30, 5:15] = SHELF  # 200 px
    lab[10:30, 15:30] = BOOKS  # 300 px
    lab[32:36, 32:36] = PICTURE  # 16 px, which the wall mask covers whole
    shelf_mask = (lab == SHELF) | (lab == BOOKS)  # SAM takes the books with the shelf
    table = {WALL: lab != SHELF, SHELF: shelf_mask, BOOKS: lab == BOOKS, PICTURE: lab == PICTURE}
    plain, _ = run(lab, scripted(table), preset="erd", guard_share=None)
    assert (plain.labels[10:30, 5:15] == BOOKS).all(), "unguarded, the shelf becomes books"
    guarded, _ = run(lab, scripted(table), preset="erd", guard_share=0.25)
    np.testing.assert_array_equal(guarded.labels, lab)
    pairs = zip(guarded.decisions, guarded.plans, strict=True)
    shelf = next(d for d, p in pairs if p.label == SHELF)
    assert shelf.label == BOOKS and shelf.held_back == 200


def test_guard_keeps_a_strip_that_the_objects_own_mask_covers():
    lab = np.full((40, 40), WALL, np.uint8)
    lab[5:35, 10:20] = SHELF  # 300 px; its side panel, columns 18-19, is 60 px: a fifth
    lab[5:35, 22:28] = DOOR
    strip = np.zeros(lab.shape, bool)
    strip[5:35, 18:20] = True
    door_mask = (lab == DOOR) | strip  # 240 px < the shelf's 300: painted later, it wins
    table = {WALL: lab == WALL, SHELF: lab == SHELF, DOOR: door_mask}
    plain, _ = run(lab, scripted(table), preset="erd", guard_share=None)
    assert (plain.labels[strip] == DOOR).all(), "unguarded, the panel turns to door"
    # a fifth of the shelf is within guard_share: only the shelf's own mask, which covers the
    # strip, keeps the door mask off it
    guarded, _ = run(lab, scripted(table), preset="erd", guard_share=0.25)
    np.testing.assert_array_equal(guarded.labels, lab)
    door = next(d for d in guarded.decisions if d.label == DOOR)
    assert door.held_back == 60


def test_guard_lets_a_mask_that_took_a_neighbours_label_move_no_border():
    lab = np.full((40, 40), WALL, np.uint8)
    lab[10:30, 5:15] = SHELF  # 200 px
    lab[10:30, 15:30] = BOOKS  # 300 px
    lab[5:35, 30:38] = DOOR  # 240 px
    strip = np.zeros(lab.shape, bool)
    strip[5:35, 30:32] = True  # a quarter of the door, which the door's own mask misses
    shelf_mask = (lab == SHELF) | (lab == BOOKS) | strip  # labelled books, by majority
    door_mask = (lab == DOOR) & ~strip
    table = {WALL: lab == WALL, SHELF: shelf_mask, BOOKS: lab == BOOKS, DOOR: door_mask}
    plain, _ = run(lab, scripted(table), preset="erd", guard_share=None)
    assert (plain.labels[strip] == BOOKS).all(), "unguarded, the strip turns to books"
    guarded, _ = run(lab, scripted(table), preset="erd", guard_share=0.25)
    np.testing.assert_array_equal(guarded.labels, lab)
    pairs = zip(guarded.decisions, guarded.plans, strict=True)
    shelf = next(d for d, p in pairs if p.label == SHELF)
    assert shelf.label == BOOKS and shelf.held_back == 200 + 60


def test_guard_still_lets_masks_fix_wrong_blobs_and_moved_borders():
    truth = np.full((40, 40), WALL, np.uint8)
    truth[:, 30:] = DOOR
    pseudo = truth.copy()
    pseudo[:, 28:30] = DOOR  # the door bled 2 columns into the wall: 1/6 of its component
    pseudo[5:9, 5:9] = CHAIR  # a wrong blob that the wall mask covers whole
    table = {WALL: truth == WALL, DOOR: truth == DOOR, CHAIR: truth == WALL}
    for share in (None, 0.2, 0.5):
        res, _ = run(pseudo, scripted(table), preset="erd", guard_share=share)
        np.testing.assert_array_equal(res.labels, truth)
    # a larger share of the door under the wall mask is held back, and stays door
    res, _ = run(pseudo, scripted(table), preset="erd", guard_share=0.1)
    assert (res.labels[:, 28:30] == DOOR).all() and (res.labels[5:9, 5:9] == WALL).all()
    with pytest.raises(InputError, match="guard_share"):
        RefineConfig(guard_share=0.95)


def test_guard_rim_trims_the_rim_an_objects_own_mask_leaves_out():
    """On real frames the background's mask covers every object, so no border moved."""
    truth = np.full((40, 40), WALL, np.uint8)
    truth[10:30, 10:30] = TABLE
    pseudo = truth.copy()
    pseudo[7:33, 7:33] = TABLE  # the table grown 3 px over the wall, as a coarse map renders it
    # the wall's prompt box spans the image, so its mask covers everything (as on real
    # frames); the table's own mask outlines the true table
    table = {WALL: np.ones(truth.shape, bool), TABLE: truth == TABLE}
    # without guard_rim the wall mask, covering the whole component, moves no border
    kept, _ = run(pseudo, scripted(table), preset="erd", guard_rim=None)
    np.testing.assert_array_equal(kept.labels, pseudo)
    trimmed, _ = run(pseudo, scripted(table), preset="erd", guard_rim=10)
    np.testing.assert_array_equal(trimmed.labels, truth)
    # only the rim within guard_rim of the pseudo-label's edge moves: by default 1 px, the
    # pseudo-label's edge and the pixel inside it (rows 7-8 of 7-9)
    shallow, _ = run(pseudo, scripted(table), preset="erd")
    assert (shallow.labels[7:9, 15] == WALL).all() and shallow.labels[9, 15] == TABLE
    with pytest.raises(InputError, match="guard_rim"):
        RefineConfig(guard_rim=0)


def test_guard_rim_counts_pseudo_label_pixels_at_another_sam_size():
    truth = np.full((40, 40), WALL, np.uint8)
    truth[10:30, 10:30] = TABLE
    pseudo = truth.copy()
    pseudo[7:33, 7:33] = TABLE  # a 3 px rim: 6 px at the SAM size below
    table = {WALL: np.ones(truth.shape, bool), TABLE: truth == TABLE}
    twice = np.ones((2, 2), np.uint8)

    def respond(prompt: Prompt, size: tuple[int, int]) -> tuple[np.ndarray, float]:
        x, y = anchor(prompt)
        return np.kron(table[int(np.kron(pseudo, twice)[y, x])], twice).astype(bool), 0.9

    cfg = RefineConfig(preset="erd", sam_size=(80, 80), guard_rim=3)
    res = refine_image(ScriptedSegmenter(respond), rgb_for(np.kron(truth, twice)), pseudo, cfg)
    np.testing.assert_array_equal(res.labels, truth)


def test_guard_depth_limits_how_far_a_border_moves():
    truth = np.full((40, 40), WALL, np.uint8)
    truth[10:30, 10:30] = TABLE
    bled = truth.copy()
    bled[10:30, 2:10] = TABLE  # 8 columns of wall labelled table: 2/7 of the component
    table = {WALL: truth == WALL, TABLE: truth == TABLE}
    res, _ = run(bled, scripted(table), preset="erd", guard_depth=4)
    assert (res.labels[15:25, 2:7] == WALL).all() and (res.labels[15:25, 7:10] == TABLE).all()
    res, _ = run(bled, scripted(table), preset="erd")  # default: any depth
    np.testing.assert_array_equal(res.labels, truth)
    with pytest.raises(InputError, match="guard_depth"):
        RefineConfig(guard_depth=0)


def test_confidence_gating_lets_sam_change_only_unsure_pixels():
    truth = room()
    pseudo = truth.copy()
    pseudo[18:26, 5:15] = FLOOR  # the map missed the chair
    pseudo[0:4, 0:4] = CHAIR  # and hallucinated one on the wall
    respond = class_oracle(truth)
    confidence = np.ones(truth.shape, np.float32)
    confidence[0:4, 0:4] = 0.2  # the map is unsure only about the hallucination
    seg = ScriptedSegmenter(respond)
    cfg = RefineConfig(preset="erd", confidence_threshold=0.5)
    res = refine_image(seg, rgb_for(pseudo), pseudo, cfg, confidence=confidence)
    assert (res.labels[0:4, 0:4] == WALL).all()  # fixed where unsure
    assert (res.labels[18:26, 5:15] == FLOOR).all()  # kept where sure
    with pytest.raises(InputError, match="confidence"):
        refine_image(seg, rgb_for(pseudo), pseudo, cfg, confidence=confidence[:10])
    with pytest.raises(InputError, match="no confidence map"):
        refine_image(seg, rgb_for(pseudo), pseudo, cfg)
