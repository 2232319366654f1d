"""The rerun recording puts pixels where rerun draws them (pixel centres at +0.5 there)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from sonar_mast3r.io.camera import PinholeCamera
from sonar_mast3r.viz.rerun import RerunObserver

rr = pytest.importorskip("rerun")


class _Recording:
    def __init__(self) -> None:
        self.logged: dict[str, list] = {}

    def log(self, path, entity, **_kw) -> None:
        self.logged.setdefault(path, []).append(entity)

    def set_time(self, *_a, **_kw) -> None:
        pass


def test_frustum_and_match_lines_use_rerun_pixel_centres():
    W, H = 8, 6
    cam = PinholeCamera(W, H, 10.0, 10.0, (W - 1) / 2, (H - 1) / 2)  # OpenCV: centre 3.5, 2.5
    rec = _Recording()
    obs = RerunObserver(rec)
    pipeline = SimpleNamespace(camera=cam, W=W, H=H, results=[])
    img = np.zeros((H, W, 3), np.uint8)
    info = SimpleNamespace(
        image=img,
        D_A=None,
        reference_image=img,
        matches_ref=torch.tensor([0, W + 2]),  # pixels (0, 0) and (2, 1)
        matches_frame=torch.tensor([1, 3 * W]),  # pixels (1, 0) and (0, 3)
    )
    obs.on_frame(pipeline, SimpleNamespace(index=0, pose=np.eye(4)), info)
    pin = next(e for e in rec.logged["world/camera"] if isinstance(e, rr.Pinhole))
    K = np.asarray(pin.image_from_camera.as_arrow_array().to_pylist()[0]).reshape(3, 3).T
    # rerun's own centred pinhole has its principal point at (W / 2, H / 2)
    np.testing.assert_allclose(K[:2, 2], [W / 2, H / 2])
    strips = rec.logged["matches/lines"][0].strips.as_arrow_array().to_pylist()
    np.testing.assert_allclose(
        np.asarray(strips), [[[0.5, 0.5], [W + 1.5, 0.5]], [[2.5, 1.5], [W + 0.5, 3.5]]]
    )
