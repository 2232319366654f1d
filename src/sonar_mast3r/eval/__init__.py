"""Evaluation: reconstruction accuracy and completeness, object sizes, trajectories, reports.

Entry points: :func:`sonar_mast3r.eval.evaluate.evaluate_run` (a run directory against a
dataset's ground truth), :class:`~sonar_mast3r.eval.evaluate.PreparedGroundTruth` (GT surface
samples, reusable across runs), :func:`sonar_mast3r.eval.report.write_report`. Submodules are
imported on use so that ``import sonar_mast3r.eval`` stays light.
"""
