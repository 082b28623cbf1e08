from conftest import write_tiny_scene
from mapsam.data import Scene, select_frames
from mapsam.data.selection import split_valid


def test_every_k_skips_bad_poses_and_splits_valid_frames(tmp_path):
    write_tiny_scene(tmp_path / "s", n=12, bad_pose=(3,), empty_gt=(5, 8))
    scene = Scene(tmp_path / "s", size=(32, 24))
    sel = select_frames(scene)
    assert sel.skipped_pose == [3]
    assert sel.frames == [0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 11]
    assert sel.valid == [0, 1, 2, 4, 6, 7, 9, 10, 11]  # no pose or no labelled GT pixel: invalid
    assert sel.evaluation == [0, 1, 2, 4, 6, 7, 9] and sel.validation == [10, 11]
    sel2 = select_frames(scene, every=3)
    assert sel2.frames == [0, 6, 9] and sel2.skipped_pose == [3]
    assert select_frames(scene, read_gt=False).valid == []


def test_split_is_first_80_percent():
    assert split_valid(list(range(10))) == (list(range(8)), [8, 9])
    assert split_valid([]) == ([], [])
    assert split_valid([1]) == ([1], [])
