"""Optical preprocessing: fisheye rectification, resizing for the backend, colour correction."""
