"""Readers and writers for other systems' files (the source paper's map, Open3D RGB-D folders)."""

from engine.io.open3d import RGBDFrame, load_open3d_trajectory, load_rgbd_folder
from engine.io.paper import (
    ImportedLandmark,
    MarkerPoint,
    compare_with_paper,
    load_paper_markers,
    load_paper_rectangles,
    observations_from_markers,
    register_markers,
)

__all__ = [
    "ImportedLandmark",
    "MarkerPoint",
    "RGBDFrame",
    "compare_with_paper",
    "load_open3d_trajectory",
    "load_paper_markers",
    "load_paper_rectangles",
    "load_rgbd_folder",
    "observations_from_markers",
    "register_markers",
]
