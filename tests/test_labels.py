import numpy as np
import pytest

from mapsam import labels
from mapsam.errors import InputError


def test_nyu40_ids_and_names_follow_design():
    assert labels.NUM_CLASSES == 40 and len(labels.NAMES) == 41 and labels.PALETTE.shape == (41, 3)
    for name, i in [("wall", 1), ("floor", 2), ("chair", 5), ("ceiling", 22), ("otherprop", 40)]:
        assert labels.ID[name] == i and labels.NAMES[i] == name
    assert len({tuple(c) for c in labels.PALETTE}) == 41, "every class needs its own colour"


def test_colorize_and_channel_mapping():
    img = np.array([[0, 1], [40, 22]], dtype=np.uint8)
    rgb = labels.colorize(img)
    assert rgb.shape == (2, 2, 3) and (rgb[0, 0] == 0).all()
    assert (rgb[1, 0] == labels.PALETTE[40]).all()
    assert labels.class_to_channel(img).tolist() == [[-1, 0], [39, 21]]
    assert labels.channel_to_class(np.array([0, 39])).tolist() == [1, 40]


def test_colorize_rejects_out_of_range_ids():
    with pytest.raises(InputError, match=r"0\.\.40"):
        labels.colorize(np.array([[41]], dtype=np.uint16))


def test_scannet_tsv_mapping(tmp_path):
    tsv = tmp_path / "scannetv2-labels.combined.tsv"
    tsv.write_text("id\traw_category\tcategory\tcount\tnyu40id\tnyu40class\n"
                   "1\twall\twall\t1\t1\twall\n3\tchair\tchair\t1\t5\tchair\n"
                   "7\tthing\tthing\t1\t\t\n")  # fmt: skip
    table = labels.load_scannet_mapping(tsv)
    raw = np.array([[1, 3], [7, 999]], dtype=np.uint16)
    assert labels.map_raw_labels(raw, table).tolist() == [[1, 5], [0, 0]]


@pytest.mark.parametrize(
    "text, match",
    [("id\tfoo\n1\t2\n", "nyu40id"), ("id\tnyu40id\nx\t2\n", r":2: cannot parse"),
     ("id\tnyu40id\n1\t77\n", "out of range"), ("id\tnyu40id\n", "no label rows")],
)  # fmt: skip
def test_scannet_tsv_errors_name_the_file(tmp_path, text, match):
    tsv = tmp_path / "map.tsv"
    tsv.write_text(text)
    with pytest.raises(InputError, match=match) as e:
        labels.load_scannet_mapping(tsv)
    assert "map.tsv" in str(e.value)
