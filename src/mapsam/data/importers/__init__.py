"""Recordings in other layouts written as ScanNet-layout scenes, one module per format.

Every format module defines ``HELP``, ``OPTIONS`` (the dataclass of its CLI flags) and
``open_source(src, options, depth_scale) -> ImportSource``, which reads the recording's index
and checks it (so that bad input fails before anything is written); :func:`write_scene` then
writes the selected frames through the one scene writer.
"""

from mapsam.data.importers.source import ImportOptions, ImportSource, write_scene

FORMATS = {
    "scannet-sens": "mapsam.data.importers.scannet_sens",
    "7scenes": "mapsam.data.importers.sevenscenes",
    "tum": "mapsam.data.importers.tum",
    "folder": "mapsam.data.importers.folder",
}
"""Format name (as ``mapsam import`` takes it) -> module."""

__all__ = ["FORMATS", "ImportOptions", "ImportSource", "write_scene"]
