"""Shared test fixtures: where ``shared/`` (data, fixtures, docs) lives."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _find_shared() -> Path:
    env = os.environ.get("SONAR_MAST3R_SHARED")
    if env:
        return Path(env)
    for cand in (REPO.parent / "shared", REPO / "shared"):
        if cand.is_dir():
            return cand
    return REPO.parent / "shared"


SHARED = _find_shared()


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The read-only ``shared/`` folder beside the clone (CI has a copy there)."""
    if not SHARED.is_dir():
        pytest.skip(f"shared/ not found at {SHARED} (set SONAR_MAST3R_SHARED)")
    return SHARED


@pytest.fixture(scope="module")
def one_thread():
    """Run a module on one torch thread: the test tensors are small, and on a busy 2-core host
    intra-op threads mostly wait on each other."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def oasis_tank(shared_dir: Path) -> Path:
    """The real OASIS tank recording."""
    return shared_dir / "data" / "oasis_tank"


# --------------------------------------------------------------------------- simulator


class SimFactory:
    """Makes small simulated datasets once per test session (cached by arguments).

    ``make(preset="A", ntu=None, seed=0, camera_frames=30, sonar_frames=60,
    resolution=(256, 192), turbid_gap=None, pose_noise=True, layout="default",
    **config_updates)`` returns a :class:`sonar_mast3r.io.Dataset` written as a native dataset
    under the session's temporary folder (``dataset.root``), ground truth included.
    ``turbid_gap=(start, stop, ntu)`` renders camera frames ``[start, stop)`` at ``ntu``;
    ``config_updates`` are dotted SimConfig keys with ``.`` written as ``__``
    (``sonar__el_rays=16``).
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        self._cache: dict = {}

    def config(
        self,
        preset: str | None = "A",
        ntu: float | None = None,
        seed: int = 0,
        camera_frames: int = 30,
        sonar_frames: int = 60,
        resolution: tuple[int, int] = (256, 192),
        turbid_gap: tuple[int, int, float] | None = None,
        pose_noise: bool = True,
        layout: str = "default",
        **config_updates,
    ):
        from sonar_mast3r.sim import load_config, preset_ntu

        level = float(ntu) if ntu is not None else preset_ntu(preset or "A")
        updates = {
            "seed": seed,
            "camera_frames": camera_frames,
            "sonar_frames": sonar_frames,
            "camera.width": int(resolution[0]),
            "camera.height": int(resolution[1]),
            "water.ntu": level,
            "pose_noise.enabled": bool(pose_noise),
            "scene.layout": layout,
        }
        if turbid_gap is not None:
            s, e, n = turbid_gap
            updates["camera.turbid_gaps"] = [{"start": int(s), "stop": int(e), "ntu": float(n)}]
        updates.update({k.replace("__", "."): v for k, v in config_updates.items()})
        return load_config("tiny", **updates)

    def __call__(self, **kwargs):
        from sonar_mast3r.sim import simulate

        cfg = self.config(**kwargs)
        key = cfg.model_dump_json()
        if key not in self._cache:
            out = self.root / f"sim_{len(self._cache):03d}"
            self._cache[key] = simulate(cfg, out)
        return self._cache[key]


@pytest.fixture(scope="session")
def sim_factory(tmp_path_factory: pytest.TempPathFactory) -> SimFactory:
    """Factory of small simulated datasets (see :class:`SimFactory`)."""
    return SimFactory(tmp_path_factory.mktemp("sim"))


@pytest.fixture(scope="session")
def sim_dataset(sim_factory: SimFactory):
    """A small simulated dataset in clear water (preset A, seed 0): 60 sonar pings (polar
    398 x 512), 30 fisheye camera frames at 256 x 192 with GT depth, measured poses on the
    frames and true poses, objects and occupancy (2 cm) in ``ground_truth``; written as a
    native dataset at ``sim_dataset.root``."""
    return sim_factory()
