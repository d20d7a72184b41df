"""gencorres: dense, consistent correspondences across deformable shape collections."""

__version__ = "0.1.0"
