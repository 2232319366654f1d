"""Datasets and formats: typed frames, cameras, poses, grids; readers and writers."""

from sonar_mast3r.io.camera import CameraFrame, CameraModel, FisheyeCamera, PinholeCamera
from sonar_mast3r.io.dataset import (
    AcousticPass,
    Calibration,
    Dataset,
    GroundTruth,
    ObjectTruth,
    OpticalPass,
)
from sonar_mast3r.io.grid import OccupancyGrid
from sonar_mast3r.io.loader import detect_layout, load_dataset
from sonar_mast3r.io.sonar import SonarFrame, SonarGeometry

__all__ = [
    "AcousticPass",
    "Calibration",
    "CameraFrame",
    "CameraModel",
    "Dataset",
    "FisheyeCamera",
    "GroundTruth",
    "ObjectTruth",
    "OccupancyGrid",
    "OpticalPass",
    "PinholeCamera",
    "SonarFrame",
    "SonarGeometry",
    "detect_layout",
    "load_dataset",
]
