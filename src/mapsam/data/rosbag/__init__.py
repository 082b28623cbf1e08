"""ROS 1 and ROS 2 bags as mapsam frames, read with the pure-Python ``rosbags`` library."""

from mapsam.data.rosbag.options import BagSync, BagTopics
from mapsam.data.rosbag.source import BagCounts, BagSource, read_bag

__all__ = ["BagCounts", "BagSource", "BagSync", "BagTopics", "read_bag"]
