"""Frames and scenes: reading and writing RGB-D recordings (ScanNet layout, synthetic scenes)."""

from mapsam.data.frame import Frame
from mapsam.data.scannet import Scene, SceneWriter
from mapsam.data.selection import FrameSelection, select_frames

__all__ = ["Frame", "FrameSelection", "Scene", "SceneWriter", "select_frames"]
