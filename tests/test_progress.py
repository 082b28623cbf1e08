"""Progress: a bar, plain lines for logs (MAPSAM_PROGRESS=0), or nothing."""

from __future__ import annotations

from mapsam.progress import progress


def test_plain_lines_when_bars_are_off(monkeypatch, capsys):
    monkeypatch.setenv("MAPSAM_PROGRESS", "0")
    monkeypatch.setenv("MAPSAM_PROGRESS_SECONDS", "0")
    assert list(progress(range(4), "integrate", status=lambda: "2 failed")) == [0, 1, 2, 3]
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 4
    assert lines[1].startswith("integrate: 2/4 frames (50%), 0 s, ")
    assert lines[-1].endswith("frames/s, 2 failed")


def test_quiet_loops_print_nothing_and_none_silences_all(monkeypatch, capsys):
    monkeypatch.setenv("MAPSAM_PROGRESS", "0")
    monkeypatch.delenv("MAPSAM_PROGRESS_SECONDS", raising=False)
    assert list(progress(iter(range(3)), "render", unit="cell")) == [0, 1, 2]  # under 10 s
    monkeypatch.setenv("MAPSAM_PROGRESS", "none")
    monkeypatch.setenv("MAPSAM_PROGRESS_SECONDS", "0")
    assert list(progress(range(3), "render")) == [0, 1, 2]
    assert capsys.readouterr().err == ""


def test_plain_lines_name_their_unit_in_the_plural(monkeypatch, capsys):
    monkeypatch.setenv("MAPSAM_PROGRESS", "0")
    monkeypatch.setenv("MAPSAM_PROGRESS_SECONDS", "0")
    list(progress(range(2), "segment", unit="batch"))
    assert "segment: 1/2 batches (50%)" in capsys.readouterr().err
