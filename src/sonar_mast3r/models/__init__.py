"""Pointmap backends: our MASt3R implementation and a classical dense-stereo backend."""

from sonar_mast3r.models.base import EncodedImage, PairPrediction, PointmapModel

__all__ = ["EncodedImage", "PairPrediction", "PointmapModel"]
