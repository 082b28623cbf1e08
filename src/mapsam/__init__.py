"""mapsam: adapt an indoor segmentation network to a new place without human labels."""

__version__ = "0.1.0"
