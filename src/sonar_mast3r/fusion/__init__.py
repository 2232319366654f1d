"""Opti-acoustic fusion: scale estimation, matching, keyframes, factor graph, the pipeline."""
