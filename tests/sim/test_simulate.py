"""Determinism, the turbidity-sweep API, configuration, rig and trajectories, CLI."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from sonar_mast3r.errors import ConfigError
from sonar_mast3r.sim import PRESET_NTU, SimConfig, load_config, preset_ntu
from sonar_mast3r.sim.simulate import Simulator, simulate, simulate_turbidity_sweep
from sonar_mast3r.sim.trajectory import rig_extrinsics

#: Few frames, two objects: exercises every stage in a couple of seconds.
MINI = {
    "camera_frames": 4,
    "sonar_frames": 4,
    "scene.objects": ["brick", "mug"],
    "camera.width": 64,
    "camera.height": 48,
    "sonar.el_rays": 8,
    "sonar.n_beams": 128,
    "optics.backscatter_lut_grid": (16, 12),
    "ground_truth.voxel_size_m": 0.05,
}


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_same_seed_same_bytes_and_sweep_reuse(tmp_path):
    cfg = load_config("tiny", **MINI)
    simulate(cfg, tmp_path / "a")
    simulate(cfg, tmp_path / "b")
    da, db = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert da == db and any(k.startswith("optical/images") for k in da)
    simulate(cfg.with_updates(workers=1), tmp_path / "s")  # threads do not change the frames
    ds1 = _digest(tmp_path / "s")
    assert {k: v for k, v in ds1.items() if k != "meta.json"} == {
        k: v for k, v in da.items() if k != "meta.json"
    }
    other = simulate(cfg.with_updates(seed=1), tmp_path / "c")
    dc = _digest(tmp_path / "c")
    assert dc["acoustic/frames/000000.npz"] != da["acoustic/frames/000000.npz"]
    assert other.metadata["seed"] == 1
    # a sweep shares geometry, poses and sonar; its A equals a stand-alone A byte for byte
    sweep = simulate_turbidity_sweep(cfg, ["A", "H"], tmp_path / "sweep")
    ds = _digest(tmp_path / "sweep" / "A")
    for k, v in da.items():
        if k.startswith(("optical/images", "acoustic/frames", "optical/depth")):
            assert ds[k] == v, k
    a, h = sweep["A"], sweep["H"]
    assert a.acoustic is h.acoustic
    np.testing.assert_array_equal(a.optical.poses(), h.optical.poses())
    assert not np.array_equal(a.optical.frames[0].image, h.optical.frames[0].image)
    assert h.metadata["ntu"] == PRESET_NTU["H"] and h.metadata["preset"] == "H"


def test_negative_seed_works_like_its_32_bit_stream():
    """Every stream takes the seed as 32 bits (scene.stream), the sensor PRNU and the sonar's
    per-device gains too: a negative seed renders (it raised ValueError) and equals 2**32 - 1."""
    mini = {**MINI, "camera_frames": 1, "sonar_frames": 1}
    a = simulate(load_config("tiny", **mini, seed=-1))
    b = simulate(load_config("tiny", **mini, seed=2**32 - 1))
    np.testing.assert_array_equal(a.optical.frames[0].image, b.optical.frames[0].image)
    np.testing.assert_array_equal(a.acoustic.frames[0].image, b.acoustic.frames[0].image)


def test_turbid_gap_only_changes_those_frames():
    cfg = load_config("tiny", **MINI)
    gap = cfg.with_updates(**{"camera.turbid_gaps": [{"start": 1, "stop": 3, "ntu": 12.0}]})
    a = Simulator(cfg).optical_passes([0.5])[0]
    b = Simulator(gap).optical_passes([0.5])[0]
    same = [np.array_equal(x.image, y.image) for x, y in zip(a.frames, b.frames, strict=True)]
    assert same[0] and not same[1] and not same[2]
    # the veil brightens the gap frames' dark parts; depth is untouched
    np.testing.assert_array_equal(a.frames[1].depth, b.frames[1].depth)


def test_config_presets_and_errors(tmp_path):
    assert preset_ntu("h") == 12.39 and SimConfig().water.ntu == 0.5
    with pytest.raises(ConfigError):
        preset_ntu("Z")
    with pytest.raises(ConfigError):
        SimConfig().with_updates(**{"water.nope": 1})
    with pytest.raises(ConfigError):
        load_config("tiny", **{"camera.width": -3})
    bad = tmp_path / "bad.yaml"
    bad.write_text("water: [1, 2\n")
    with pytest.raises(ConfigError):
        load_config(bad)
    assert load_config().model_dump() == SimConfig().model_dump()


def test_rig_matches_spec():
    T_ws, T_wc = rig_extrinsics(SimConfig().rig)
    assert np.allclose(T_ws[:3, :3], np.eye(3))
    # optical axis 60 deg below wrist forward (wrist z is down), image x along wrist y
    z_c = T_wc[:3, 2]
    assert math.isclose(math.degrees(math.acos(z_c[0])), 60.0, abs_tol=1e-6) and z_c[2] > 0
    assert np.allclose(T_wc[:3, 0], [0, 1, 0])
    assert 0.09 < np.linalg.norm(T_wc[:3, 3] - T_ws[:3, 3]) < 0.12


def test_trajectories_visit_objects_and_noise_is_small():
    cfg = load_config("tiny", **{"camera_frames": 200, "sonar_frames": 100})
    sim = Simulator(cfg)
    _, _, cam_true, cam_meas = sim.camera_poses
    _, t_log, son_true, _son_meas = sim.sonar_poses
    assert np.allclose(np.diff(t_log).mean(), 0.1, atol=0.01)
    # sonar: constant height, tilted down; camera: every object approached to ~0.3 m
    assert np.ptp(son_true[:, 2, 3]) < 1e-6 and np.all(son_true[:, 2, 0] < 0)
    for o in sim.scene.objects:
        d = np.linalg.norm(cam_true[:, :3, 3] - o.center, axis=1)
        top = 0.5 * o.extents[2] / math.cos(math.radians(30))
        assert d.min() - top < 0.4, o.name
        assert not o.mesh.contains(cam_true[:, :3, 3]).any(), o.name
    dp = np.linalg.norm(cam_meas[:, :3, 3] - cam_true[:, :3, 3], axis=1)
    assert 1e-4 < np.median(dp) < 0.03


def test_cli_simulate(tmp_path, capsys):
    from sonar_mast3r.cli.main import main

    out = tmp_path / "cli"
    args = [
        "simulate",
        "--preset",
        "C",
        "--seed",
        "3",
        "--out",
        str(out),
        "--camera-frames",
        "3",
        "--sonar-frames",
        "3",
        "--resolution",
        "64x48",
        "--config",
        "tiny",
        "--set",
        "scene.objects=[brick]",
        "--set",
        "sonar.el_rays=8",
    ]
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == 0
    assert (out / "meta.json").is_file() and (out / "contact_sheet.png").is_file()
    from sonar_mast3r.io.native import read_native

    ds = read_native(out)
    assert ds.metadata["ntu"] == 2.61 and ds.optical.frames[0].image.shape == (48, 64, 3)
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--preset", "A", "--ntu", "3", "--out", str(tmp_path / "x")])
    assert e.value.code == 2
    assert "exactly one" in capsys.readouterr().err


def test_cli_simulate_keeps_what_the_config_file_says(tmp_path, capsys):
    """Options not given leave the --config file's values alone (seed, size, frame counts)."""
    from sonar_mast3r.cli.main import main
    from sonar_mast3r.io.native import read_native

    cfg = tmp_path / "mine.yaml"
    cfg.write_text(
        "seed: 5\ncamera_frames: 2\nsonar_frames: 2\ncamera: {width: 64, height: 48}\n"
        "sonar: {el_rays: 8}\nscene: {objects: [brick]}\n"
    )
    out = tmp_path / "ds"
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--preset", "A", "--config", str(cfg), "--out", str(out)])
    assert e.value.code == 0
    ds = read_native(out)
    assert ds.metadata["seed"] == 5 and len(ds.optical.frames) == 2
    assert len(ds.acoustic.frames) == 2 and ds.optical.frames[0].image.shape == (48, 64, 3)
    # an existing dataset is refused before anything is rendered, naming the flag
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--preset", "A", "--config", str(cfg), "--out", str(out)])
    assert e.value.code == 2 and "--overwrite" in " ".join(capsys.readouterr().err.split())
    with pytest.raises(SystemExit) as e:  # --preset all writes OUT/A..H, not into a dataset
        main(["simulate", "--preset", "all", "--config", str(cfg), "--out", str(out)])
    assert e.value.code == 2 and "is a dataset" in " ".join(capsys.readouterr().err.split())


def test_motion_blur_spans_the_exposure_at_the_arm_s_speed():
    """The tiny config squeezes the tour into 30 frames; the blur must not grow with it."""
    from sonar_mast3r.sim import load_config
    from sonar_mast3r.sim.simulate import Simulator

    cfg = load_config("tiny", **{"camera.motion_blur_subframes": 4, "sonar_frames": 3})
    sim = Simulator(cfg)
    true = sim.camera_poses[2]
    sub = sim._blur_poses(5, 4)
    moved = np.linalg.norm(sub[-1][:3, 3] - true[5][:3, 3])
    assert 0 < moved < 0.005  # 30 ms at a few cm/s; the squeezed path moved 50 mm


def test_random_layout_places_all_ten_objects_within_the_constraints():
    import math

    from sonar_mast3r.sim import load_config
    from sonar_mast3r.sim.scene import (
        OBJECT_SIZES,
        _footprint,
        _polygon_gap,
        build_object,
        random_layout,
    )

    scene = load_config("tiny").scene
    names = list(OBJECT_SIZES)
    meshes = {n: build_object(n, scene, 0)[0] for n in names}
    for seed in range(4):
        layout = random_layout(names, meshes, seed)
        assert layout == random_layout(names, meshes, seed)  # deterministic
        fps = {
            n: _footprint(meshes[n], x, y, math.radians(yaw)) for n, (x, y, yaw) in layout.items()
        }
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                small = min(OBJECT_SIZES[a], OBJECT_SIZES[b]) < 0.25
                assert _polygon_gap(fps[a], fps[b]) >= (0.05 if small else 0.03) - 1e-9
        assert max(np.hypot(f[:, 0], f[:, 1]).max() for f in fps.values()) <= 0.85
        assert all(0.58 <= math.hypot(x + 0.6, y) <= 1.17 for x, y, _ in layout.values())
    # the gap of two unit squares 0.5 apart, and of overlapping ones
    sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert _polygon_gap(sq, sq + np.array([1.5, 0.0])) == pytest.approx(0.5)
    assert _polygon_gap(sq, sq + np.array([0.5, 0.5])) == 0.0


def test_cli_simulate_layout(tmp_path, capsys):
    """--layout random moves the objects off the default layout; --layout default keeps them."""
    from sonar_mast3r.cli.main import main
    from sonar_mast3r.io.native import read_native
    from sonar_mast3r.sim.scene import DEFAULT_LAYOUT

    tiny = ["--preset", "A", "--config", "tiny", "--camera-frames", "1", "--sonar-frames", "1"]
    tiny += ["--resolution", "32x24", "--set", "scene.objects=[brick,mug]"]
    tiny += ["--set", "sonar.el_rays=8", "--set", "ground_truth.voxel_size_m=0.05"]
    centres = {}
    for layout in ("default", "random"):
        out = tmp_path / layout
        with pytest.raises(SystemExit) as e:
            main(["simulate", *tiny, "--layout", layout, "--out", str(out)])
        assert e.value.code == 0
        ds = read_native(out)
        assert ds.metadata["sim"]["config"]["scene"]["layout"] == layout
        centres[layout] = {o.name: o.center[:2] for o in ds.ground_truth.objects}
    assert sorted(centres["random"]) == ["brick", "mug"]
    for name in ("brick", "mug"):
        home = np.array(DEFAULT_LAYOUT[name][:2])
        assert np.linalg.norm(centres["default"][name] - home) < 0.02, name
        assert np.linalg.norm(centres["random"][name] - home) > 0.05, name
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["simulate", *tiny, "--layout", "grid", "--out", str(tmp_path / "bad")])
    assert e.value.code == 2 and "--layout" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
