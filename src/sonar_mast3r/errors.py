"""Typed exceptions. Every error a user can cause derives from :class:`SonarMast3rError`.

The CLI prints the message of these errors without a traceback, so messages must say what
was wrong, where (a file, a key, a frame), and what to do about it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


class SonarMast3rError(Exception):
    """Base class of all errors a user can act on."""


class DatasetError(SonarMast3rError):
    """A dataset file or folder is missing, malformed or inconsistent."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class PoseError(DatasetError):
    """A pose is not a finite rigid 4x4 transform (or timestamps are not monotonic)."""


class UnsafePickleError(DatasetError):
    """A pickle file holds something other than plain lists, tuples and numbers."""


class ConfigError(SonarMast3rError):
    """A configuration file or option is invalid."""


class CheckpointError(SonarMast3rError):
    """A model checkpoint cannot be loaded (unsafe, wrong keys, wrong shapes, unreadable)."""


class RecordingError(SonarMast3rError):
    """A ROS bag or sonar log cannot be imported."""


class DeviceError(SonarMast3rError):
    """The requested compute device is not available."""


def validation_problems(exc: Any) -> str:
    """A pydantic ``ValidationError`` as one line: ``key.path: problem; ...``."""
    return "; ".join(
        f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}" for e in exc.errors()
    )


def yaml_problem(exc: Exception) -> str:
    """A PyYAML error as one line: ``line L, column C: problem`` (its own text has carets)."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or " ".join(str(exc).split())
    if mark is None:
        return str(problem)
    return f"line {mark.line + 1}, column {mark.column + 1}: {problem}"
