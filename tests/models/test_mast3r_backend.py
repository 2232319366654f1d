"""Mast3rBackend as a PointmapModel: outputs, caching, batching, dtypes (tiny fixture)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from sonar_mast3r.errors import ConfigError, DeviceError
from sonar_mast3r.models.base import PairPrediction, PointmapModel
from sonar_mast3r.models.mast3r import Mast3rBackend
from tests.models.mast3r_helpers import TOL, rel_err

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def fx(tiny):
    root, model = tiny
    return (
        model,
        load_file(root / "inputs_pairA.safetensors"),
        load_file(root / "ref_pairA.safetensors"),
    )


@pytest.mark.parametrize("channels_last", [True, False])
def test_backend_pair_prediction_matches_reference(fx, channels_last):
    model, inp, ref = fx
    be = Mast3rBackend(model, device="cpu", channels_last=channels_last)
    assert isinstance(be, PointmapModel) and be.name == "mast3r" and not be.needs_pose
    pred = be.predict(inp["view1.img"], inp["view2.img"], T_ij=torch.eye(4)[None])
    assert isinstance(pred, PairPrediction)
    expect = {
        "X_ii": "asym.view1.pts3d",
        "X_ji": "asym.view2.pts3d_in_other_view",
        "C_i": "asym.view1.conf",
        "C_j": "asym.view2.conf",
        "D_i": "asym.view1.desc",
        "D_j": "asym.view2.desc",
        "Q_i": "asym.view1.desc_conf",
        "Q_j": "asym.view2.desc_conf",
    }
    for field, key in expect.items():
        assert rel_err(getattr(pred, field), ref[key]) <= TOL, field
    assert pred.D_i.shape[-1] == be.desc_dim == 24


def test_backend_cached_keyframe_and_batch(fx):
    model, inp, ref = fx
    be = Mast3rBackend(model)
    key = be.encode(inp["view2.img"])
    assert key.features.feat.shape == (1, 12, 24)
    frames = be.encode(torch.cat([inp["view1.img"]] * 3))
    pred = be.predict_encoded(frames, key)  # keyframe broadcast over a batch of 3 frames
    assert pred.X_ii.shape == (3, 48, 64, 3) and pred.C_j.shape == (3, 48, 64)
    for b in range(3):
        assert rel_err(pred[b].X_ji, ref["asym.view2.pts3d_in_other_view"][0]) <= TOL


def test_backend_bf16_autocast_runs_and_stays_close(fx):
    model, inp, ref = fx
    be = Mast3rBackend(model, dtype="bf16")
    pred = be.predict(inp["view1.img"], inp["view2.img"])
    assert pred.X_ii.dtype == torch.float32  # heads always in float32
    assert torch.isfinite(pred.X_ii).all() and torch.isfinite(pred.Q_j).all()
    # bf16 carries ~3 significant digits; the unit descriptors stay close to the fp32 ones.
    assert (pred.D_i * ref["asym.view1.desc"]).sum(-1).mean() > 0.95


def test_backend_rejects_bad_dtype_and_inputs(fx):
    model = fx[0]
    with pytest.raises(ConfigError):
        Mast3rBackend(model, dtype="int8")
    with pytest.raises(DeviceError):
        Mast3rBackend(model, device="cpu", dtype="fp16")
    with pytest.raises(DeviceError):  # before the (missing) weights are read
        Mast3rBackend.from_checkpoint("/no/such/weights.pth", device="cpu", dtype="fp16")
    be = Mast3rBackend(model)
    with pytest.raises(ValueError, match="multiple of the patch size"):
        be.encode(torch.zeros(1, 3, 40, 64))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        be.encode(torch.zeros(3, 48, 64))


def test_backend_different_image_sizes(shared_dir: Path, fx):
    """Portrait view 1 and landscape view 2 (pair B): each encoded on its own grid."""
    model = fx[0]
    root = shared_dir / "fixtures" / "mast3r_tiny"
    inp = load_file(root / "inputs_pairB.safetensors")
    ref = load_file(root / "ref_pairB.safetensors")
    pred = Mast3rBackend(model).predict(inp["view1.img"], inp["view2.img"])
    assert pred.X_ii.shape == (1, 80, 48, 3) and pred.X_ji.shape == (1, 64, 96, 3)
    assert rel_err(pred.X_ji, ref["asym.view2.pts3d_in_other_view"]) <= TOL
    assert rel_err(pred.Q_i, ref["asym.view1.desc_conf"]) <= TOL
