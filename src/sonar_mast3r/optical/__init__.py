"""Optical preprocessing: fisheye rectification + resizing, colour correction of outputs."""

from sonar_mast3r.optical.color import correct_colors
from sonar_mast3r.optical.rectify import RectifiedFrame, Rectifier, RectifyConfig

__all__ = ["RectifiedFrame", "Rectifier", "RectifyConfig", "correct_colors"]
