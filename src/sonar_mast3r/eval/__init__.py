"""Evaluation: reconstruction accuracy and completeness, object sizes, trajectories, reports."""
