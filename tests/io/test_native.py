"""Native dataset format: exact round trip, atomic writes, and every kind of bad input."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from sonar_mast3r.errors import DatasetError, PoseError
from sonar_mast3r.io import (
    AcousticPass,
    Calibration,
    CameraFrame,
    Dataset,
    FisheyeCamera,
    GroundTruth,
    ObjectTruth,
    OccupancyGrid,
    OpticalPass,
    PinholeCamera,
    SonarFrame,
    SonarGeometry,
    load_dataset,
)
from sonar_mast3r.io.dataset import FloorHeightfield
from sonar_mast3r.io.native import _umask, read_native, write_native

HAS_GT_POSES = "sonar_poses" in {f.name for f in dataclasses.fields(GroundTruth)}


def _rigid(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    T = np.eye(4)
    T[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    T[:3, 3] = rng.normal(size=3)
    return T


def make_dataset(
    tmp_path: Path,
    *,
    n_sonar: int = 4,
    n_cam: int = 3,
    sonar_dtype=np.uint8,
    layout: str = "polar",
    fisheye: bool = True,
) -> Dataset:
    rng = np.random.default_rng(42)
    geom = SonarGeometry(n_beams=16, n_ranges=12, layout=layout, cartesian_width=None)
    if layout == "polar":
        geom = dataclasses.replace(
            geom,
            beam_angles_table=np.sort(rng.uniform(-1.1, 1.1, 16)),
            ranges_table=np.linspace(0.1, 2.0, 12),
        )
    shape = geom.image_shape()
    sonar = []
    for i in range(n_sonar):
        img = rng.integers(0, 255, shape).astype(sonar_dtype)
        if sonar_dtype == np.float32:
            img = rng.random(shape, dtype=np.float32)
        sonar.append(SonarFrame(img, 0.1 * i + 1e-7 * i, _rigid(rng), index=10 + 2 * i))
    cam = (
        FisheyeCamera(20, 14, 9.0, 9.5, 9.5, 6.5, (0.1, -0.02, 0.003, -0.0004))
        if fisheye
        else PinholeCamera(20, 14, 9.0, 9.5, 9.5, 6.5)
    )
    frames = []
    for i in range(n_cam):
        depth = rng.uniform(0.2, 3.0, (14, 20)).astype(np.float32)
        depth[0, :5] = np.nan
        frames.append(
            CameraFrame(
                rng.integers(0, 255, (14, 20, 3), dtype=np.uint8),
                0.05 + 0.1 * i,
                _rigid(rng),
                index=i,
                depth=depth if i != 1 else None,
            )
        )
    mesh = tmp_path / "src_scene.ply"
    mesh.write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    obj_mesh = tmp_path / "src_crate.obj"
    obj_mesh.write_text("v 0 0 0\n")
    grid = OccupancyGrid(
        rng.random((4, 5, 6)) > 0.5,
        np.array([-0.5, -1.0, 0.0]),
        0.01,
        rng.integers(0, 9, (4, 5, 6)).astype(np.int32),
        rng.integers(0, 3, (4, 5, 6)).astype(np.int32),
    )
    gt_kwargs = {}
    if HAS_GT_POSES:
        gt_kwargs = {
            "sonar_poses": np.stack([_rigid(rng) for _ in range(n_sonar)]),
            "camera_poses": np.stack([_rigid(rng) for _ in range(n_cam)]),
        }
    gt = GroundTruth(
        scene_mesh_path=mesh,
        objects=[
            ObjectTruth(
                "crate", 0.42, "obb_max_extent", np.array([0.1, 0.2, 0.05]),
                _rigid(rng)[:3, :3], np.array([0.42, 0.3, 0.1]), None, obj_mesh,
            ),
            ObjectTruth(
                "stick", 0.038, "diameter", np.zeros(3), np.eye(3),
                np.array([0.45, 0.038, 0.038]), 1, None,
            ),
        ],
        occupancy=grid,
        **gt_kwargs,
    )  # fmt: skip
    return Dataset(
        root=tmp_path,
        name="unit",
        acoustic=AcousticPass(geom, sonar),
        optical=OpticalPass(cam, frames),
        calibration=Calibration(T_wrist_sonar=_rigid(rng), T_wrist_camera=None),
        ground_truth=gt,
        metadata={
            "ntu": 12.39,
            "seed": 1234,
            "source": "unit-test",
            "nested": {"a": [1, 2]},
            "vis": math.inf,
        },
    )


def assert_same(a: Dataset, b: Dataset) -> None:
    assert a.name == b.name and a.metadata == b.metadata
    ga, gb = a.acoustic.geometry, b.acoustic.geometry
    for f in dataclasses.fields(SonarGeometry):
        va, vb = getattr(ga, f.name), getattr(gb, f.name)
        if isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            np.testing.assert_array_equal(va, vb)
        else:
            assert va == vb, f.name
    for fa, fb in zip(a.acoustic.frames, b.acoustic.frames, strict=True):
        assert fa.image.dtype == fb.image.dtype
        np.testing.assert_array_equal(fa.image, fb.image)
        np.testing.assert_array_equal(fa.pose, fb.pose)
        assert fa.timestamp == fb.timestamp and fa.index == fb.index
    assert (a.optical is None) == (b.optical is None)
    if a.optical is not None:
        assert a.optical.camera == b.optical.camera
    for fa, fb in zip(
        a.optical.frames if a.optical else [], b.optical.frames if b.optical else [], strict=True
    ):
        np.testing.assert_array_equal(fa.image, fb.image)
        np.testing.assert_array_equal(fa.pose, fb.pose)
        assert fa.timestamp == fb.timestamp and fa.index == fb.index
        if fa.depth is None:
            assert fb.depth is None
        else:
            np.testing.assert_array_equal(fa.depth, fb.depth)
    for key in ("T_wrist_sonar", "T_wrist_camera"):
        va, vb = getattr(a.calibration, key), getattr(b.calibration, key)
        assert (va is None) == (vb is None)
        if va is not None:
            np.testing.assert_array_equal(va, vb)


def test_round_trip_is_exact(tmp_path):
    ds = make_dataset(tmp_path)
    out = write_native(ds, tmp_path / "native")
    back = read_native(out)
    assert_same(ds, back)
    assert back.root == out
    assert out.stat().st_mode & 0o777 == 0o777 & ~_umask()
    gt = back.ground_truth
    assert gt.scene_mesh_path == out / "gt" / "scene.ply" and gt.scene_mesh_path.is_file()
    assert [o.name for o in gt.objects] == ["crate", "stick"]
    crate, stick = gt.objects
    np.testing.assert_array_equal(crate.rotation, ds.ground_truth.objects[0].rotation)
    assert crate.mesh_path.read_text() == "v 0 0 0\n" and crate.mesh_path.suffix == ".obj"
    assert stick.size_definition == "diameter" and stick.size_axis == 1 and stick.mesh_path is None
    np.testing.assert_array_equal(gt.occupancy.occupied, ds.ground_truth.occupancy.occupied)
    np.testing.assert_array_equal(gt.occupancy.obs_count, ds.ground_truth.occupancy.obs_count)
    assert (out / "gt" / "occupancy_10mm.npz").is_file()
    if HAS_GT_POSES:
        np.testing.assert_array_equal(gt.sonar_poses, ds.ground_truth.sonar_poses)
        np.testing.assert_array_equal(gt.camera_poses, ds.ground_truth.camera_poses)
    # load_dataset detects the layout, from the folder or from meta.json
    assert_same(ds, load_dataset(out))
    assert load_dataset(out / "meta.json").name == "unit"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["format"] == "sonar-mast3r-dataset" and meta["version"] == 1
    assert meta["units"]["length"] == "m"


@pytest.mark.parametrize("layout", ["polar", "cartesian"])
def test_round_trip_variants(tmp_path, layout):
    ds = make_dataset(tmp_path, sonar_dtype=np.float32, layout=layout, fisheye=False)
    ds.ground_truth = None
    back = read_native(write_native(ds, tmp_path / "n"))
    assert_same(ds, back)
    assert back.ground_truth is None and isinstance(back.optical.camera, PinholeCamera)
    # default tables are not turned into explicit ones
    if layout == "cartesian":
        assert back.acoustic.geometry.beam_angles_table is None


def test_jpeg_and_empty_passes(tmp_path):
    ds = make_dataset(tmp_path)
    ds.ground_truth = None
    back = read_native(write_native(ds, tmp_path / "j", image_format="jpg"))
    assert (tmp_path / "j" / "optical" / "images" / "000000.jpg").is_file()
    err = np.abs(back.optical.frames[0].image.astype(int) - ds.optical.frames[0].image).mean()
    assert err < 60  # lossy, but the same picture size and roughly the same values
    ds2 = Dataset(root=tmp_path, name="only-sonar", acoustic=AcousticPass(SonarGeometry(), []))
    back2 = read_native(write_native(ds2, tmp_path / "e"))
    assert back2.acoustic.frames == [] and back2.optical is None


def test_overwrite_and_atomicity(tmp_path):
    ds = make_dataset(tmp_path)
    target = tmp_path / "n"
    write_native(ds, target)
    with pytest.raises(DatasetError, match="already exists"):
        write_native(ds, target)
    ds.name = "second"
    write_native(ds, target, overwrite=True)
    assert read_native(target).name == "second"
    # invalid input: nothing written, the old dataset survives, no temp folder left
    ds.acoustic.frames[2].pose = ds.acoustic.frames[2].pose.copy()
    ds.acoustic.frames[2].pose[0, 0] = np.nan
    with pytest.raises(PoseError, match="acoustic frame 2"):
        write_native(ds, target, overwrite=True)
    assert read_native(target).name == "second"
    with pytest.raises(PoseError):
        write_native(ds, tmp_path / "fresh")
    assert not (tmp_path / "fresh").exists()
    # a failure half-way (missing GT mesh is only noticed while copying) leaves no trace
    ds = make_dataset(tmp_path)
    ds.ground_truth.scene_mesh_path = tmp_path / "nope.ply"
    with pytest.raises(DatasetError, match=r"nope\.ply"):
        write_native(ds, tmp_path / "half")
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
    # refuses to replace a folder that is not a dataset
    other = tmp_path / "photos"
    other.mkdir()
    (other / "x.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="not a native dataset"):
        write_native(ds, other, overwrite=True)
    assert (other / "x.txt").read_text() == "keep me"


def test_writer_rejects_bad_frames(tmp_path):
    ds = make_dataset(tmp_path)
    ds.acoustic.frames[1].timestamp = ds.acoustic.frames[0].timestamp
    with pytest.raises(PoseError, match="strictly increasing"):
        write_native(ds, tmp_path / "a")
    ds = make_dataset(tmp_path)
    ds.optical.frames[0].image = ds.optical.frames[0].image[:, :-1]
    with pytest.raises(DatasetError, match="camera image"):
        write_native(ds, tmp_path / "b")
    ds = make_dataset(tmp_path)
    ds.acoustic.frames[0].image = ds.acoustic.frames[0].image.astype(np.int16)
    with pytest.raises(DatasetError, match="uint8 or float32"):
        write_native(ds, tmp_path / "c")
    ds = make_dataset(tmp_path)
    ds.metadata["bad"] = object()
    with pytest.raises(DatasetError, match="JSON"):
        write_native(ds, tmp_path / "d")
    ds = make_dataset(tmp_path)  # a geometry the reader would refuse cannot even be built
    with pytest.raises(DatasetError, match="elevation_aperture"):
        dataclasses.replace(ds.acoustic.geometry, elevation_aperture=-0.1)


# --- bad files ---------------------------------------------------------------------------


@pytest.fixture
def native_dir(tmp_path) -> Path:
    return write_native(make_dataset(tmp_path), tmp_path / "native")


def _edit_meta(root: Path, fn) -> None:
    meta = json.loads((root / "meta.json").read_text())
    fn(meta)
    (root / "meta.json").write_text(json.dumps(meta))


def _edit_csv_cell(path: Path, row: int, col: int, value: str) -> None:
    lines = path.read_text().splitlines()
    cells = lines[row].split(",")
    cells[col] = value
    lines[row] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


def test_truncated_npz(native_dir):
    f = native_dir / "acoustic" / "frames" / "000002.npz"
    f.write_bytes(f.read_bytes()[:40])
    with pytest.raises(DatasetError, match=r"000002\.npz.*truncated or corrupt"):
        read_native(native_dir)


def test_wrong_shape(native_dir):
    np.savez(native_dir / "acoustic" / "frames" / "000001.npz", image=np.zeros((12, 15), np.uint8))
    with pytest.raises(DatasetError, match=r"000001\.npz.*shape \(12, 15\)"):
        read_native(native_dir)


def test_wrong_dtype_and_missing_key(native_dir):
    np.savez(native_dir / "acoustic" / "frames" / "000001.npz", image=np.zeros((12, 16)))
    with pytest.raises(DatasetError, match="dtype float64"):
        read_native(native_dir)
    np.savez(native_dir / "acoustic" / "frames" / "000001.npz", img=np.zeros((12, 16)))
    with pytest.raises(DatasetError, match="missing arrays"):
        read_native(native_dir)


def test_nan_pose(native_dir):
    _edit_csv_cell(native_dir / "acoustic" / "poses.csv", 2, 5, "nan")
    with pytest.raises(PoseError, match=r"acoustic.poses\.csv.*row 2 \(line 3\).*NaN"):
        read_native(native_dir)


def test_non_orthonormal_rotation(native_dir):
    _edit_csv_cell(native_dir / "optical" / "poses.csv", 1, 2, "1.5")
    with pytest.raises(PoseError, match="orthonormal"):
        read_native(native_dir)


def test_non_monotonic_timestamps(native_dir):
    _edit_csv_cell(native_dir / "acoustic" / "poses.csv", 3, 1, "0.0")
    with pytest.raises(PoseError, match="strictly increasing"):
        read_native(native_dir)


def test_unknown_version_and_format(native_dir):
    _edit_meta(native_dir, lambda m: m.update(version=2))
    with pytest.raises(DatasetError, match="unsupported format version 2"):
        read_native(native_dir)
    _edit_meta(native_dir, lambda m: m.update(version=1, format="something-else"))
    with pytest.raises(DatasetError, match="'format'"):
        read_native(native_dir)


def test_bad_meta_schema(native_dir):
    _edit_meta(native_dir, lambda m: m["acoustic"]["geometry"].update(n_beams=-3))
    with pytest.raises(DatasetError, match=r"acoustic\.geometry\.n_beams"):
        read_native(native_dir)
    _edit_meta(native_dir, lambda m: m["acoustic"]["geometry"].update(n_beams=16, colour="red"))
    with pytest.raises(DatasetError, match="colour"):
        read_native(native_dir)
    (native_dir / "meta.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        read_native(native_dir)


def test_missing_files(native_dir):
    (native_dir / "optical" / "images" / "000002.png").unlink()
    with pytest.raises(DatasetError, match=r"000002\.png.*not found"):
        read_native(native_dir)


def test_missing_gt_and_row_count(tmp_path):
    root = write_native(make_dataset(tmp_path), tmp_path / "a")
    (root / "gt" / "objects" / "crate.obj").unlink()
    with pytest.raises(DatasetError, match=r"crate\.obj.*missing"):
        read_native(root)
    root = write_native(make_dataset(tmp_path), tmp_path / "b")
    lines = (root / "acoustic" / "poses.csv").read_text().splitlines()
    (root / "acoustic" / "poses.csv").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DatasetError, match=r"3 pose rows, meta\.json says 4"):
        read_native(root)
    root = write_native(make_dataset(tmp_path), tmp_path / "c")
    (root / "meta.json").unlink()
    with pytest.raises(DatasetError, match="unknown dataset layout"):
        load_dataset(root)


def test_bad_depth_and_objects(tmp_path):
    root = write_native(make_dataset(tmp_path), tmp_path / "a")
    np.savez(root / "optical" / "depth" / "000000.npz", depth=np.full((14, 20), -1, np.float32))
    with pytest.raises(DatasetError, match=">= 0 metres or NaN"):
        read_native(root)
    root = write_native(make_dataset(tmp_path), tmp_path / "b")
    objs = json.loads((root / "gt" / "objects.json").read_text())
    objs["objects"][0]["rotation"] = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]
    (root / "gt" / "objects.json").write_text(json.dumps(objs))
    with pytest.raises(PoseError, match="reflection"):
        read_native(root)
    objs["objects"][0]["size_definition"] = "volume"
    (root / "gt" / "objects.json").write_text(json.dumps(objs))
    with pytest.raises(DatasetError, match="size_definition"):
        read_native(root)


def test_tables_validated(native_dir):
    np.savez(
        native_dir / "acoustic" / "tables.npz",
        beam_angles=np.linspace(1, -1, 16),
        ranges=np.linspace(0.1, 2, 12),
    )
    with pytest.raises(DatasetError, match="beam_angles table is not strictly increasing"):
        read_native(native_dir)
    np.savez(native_dir / "acoustic" / "tables.npz", beam_angles=["a"] * 16, ranges=np.ones(12))
    with pytest.raises(DatasetError, match="'beam_angles' must hold numbers"):
        read_native(native_dir)


def test_geometry_radians_preserved(tmp_path):
    ds = make_dataset(tmp_path)
    back = read_native(write_native(ds, tmp_path / "n"))
    assert back.acoustic.geometry.azimuth_fov == math.radians(130.0)


def test_max_frames(tmp_path):
    ds = make_dataset(tmp_path)
    root = write_native(ds, tmp_path / "n")
    part = read_native(root, max_frames=2)
    assert len(part.acoustic.frames) == 2 and len(part.optical.frames) == 2
    np.testing.assert_array_equal(part.acoustic.frames[1].image, ds.acoustic.frames[1].image)
    if HAS_GT_POSES:
        assert part.ground_truth.sonar_poses.shape == (2, 4, 4)
    empty = read_native(root, max_frames=0)
    assert len(empty.acoustic.frames) == 0
    # an empty pass (convert --max-frames 0) still writes, ground-truth poses included
    assert len(read_native(write_native(empty, tmp_path / "empty")).acoustic.frames) == 0


def _with_floor(ds):
    xs = np.linspace(-0.5, 0.5, 11)
    ys = np.linspace(-0.4, 0.4, 9)
    h = 0.01 * np.sin(ys[:, None] * 7) * np.cos(xs[None, :] * 5)
    ds.ground_truth.floor = FloorHeightfield(xs, ys, h)
    return ds


def test_floor_heightfield_round_trip_and_validation(tmp_path):
    ds = _with_floor(make_dataset(tmp_path))
    out = write_native(ds, tmp_path / "native")
    fl = read_native(out).ground_truth.floor
    np.testing.assert_array_equal(fl.height, ds.ground_truth.floor.height)
    np.testing.assert_array_equal(fl.xs, ds.ground_truth.floor.xs)
    # bilinear: grid points exact, midpoints the mean of their neighbours
    assert fl.sample(fl.xs[3], fl.ys[2]) == pytest.approx(fl.height[2, 3])
    mid = fl.sample(0.5 * (fl.xs[3] + fl.xs[4]), fl.ys[2])
    assert mid == pytest.approx(0.5 * (fl.height[2, 3] + fl.height[2, 4]))
    assert (
        read_native(write_native(make_dataset(tmp_path), tmp_path / "b")).ground_truth.floor is None
    )
    # bad files are refused with the file and the problem named
    np.savez(out / "gt" / "floor_height.npz", xs=fl.xs[::-1], ys=fl.ys, height=fl.height)
    with pytest.raises(DatasetError, match=r"floor_height\.npz.*xs must be evenly increasing"):
        read_native(out)
    np.savez(out / "gt" / "floor_height.npz", xs=fl.xs, ys=fl.ys, height=fl.height.T)
    with pytest.raises(DatasetError, match=r"height must be finite with shape"):
        read_native(out)
    np.savez(out / "gt" / "floor_height.npz", xs=fl.xs, height=fl.height)
    with pytest.raises(DatasetError, match="not a floor heightfield"):
        read_native(out)
    np.savez(out / "gt" / "floor_height.npz", xs=fl.xs, ys=fl.ys, height=fl.height)
    data = (out / "gt" / "floor_height.npz").read_bytes()
    (out / "gt" / "floor_height.npz").write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(DatasetError, match="not a floor heightfield"):
        read_native(out)
    bad = _with_floor(make_dataset(tmp_path))
    bad.ground_truth.floor.height[0, 0] = np.nan
    with pytest.raises(DatasetError, match="height must be finite"):
        write_native(bad, tmp_path / "c")
    assert not (tmp_path / "c").exists()


def test_occupancy_file_validated(tmp_path):
    from sonar_mast3r.io.grid import OccupancyGrid

    good = dict(occupied=np.zeros((2, 3, 4), bool), origin=np.zeros(3), voxel_size=np.float64(0.05))
    np.savez(tmp_path / "occupancy.npz", **good)
    assert OccupancyGrid.load(tmp_path).shape == (2, 3, 4)
    for key, value, match in [
        ("voxel_size", np.array([0.05, 0.05, 0.05]), "'voxel_size' must be one positive number"),
        ("voxel_size", np.array("x"), "'voxel_size' must be one positive number"),
        ("voxel_size", np.float64(-1.0), "'voxel_size' must be one positive number"),
        ("origin", np.array(["a", "b", "c"]), "'origin' must be 3 finite numbers"),
        ("origin", np.zeros(2), "'origin' must be 3 finite numbers"),
    ]:
        np.savez(tmp_path / "occupancy.npz", **{**good, key: value})
        with pytest.raises(DatasetError, match=match):
            OccupancyGrid.load(tmp_path)


def test_duplicate_frame_indices_are_refused(tmp_path):
    """Outputs are keyed by frame index (frames.jsonl, render-depth's depth_<index>.png):
    two frames of a pass with one index are refused on writing and on reading."""
    ds = make_dataset(tmp_path)
    root = write_native(ds, tmp_path / "n")
    csv = root / "acoustic" / "poses.csv"
    lines = csv.read_text().splitlines()
    second = lines[2].split(",")
    lines[2] = ",".join([lines[1].split(",")[0], *second[1:]])
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"frame index \d+ is used by 2 frames"):
        read_native(root)
    ds.acoustic.frames[1].index = ds.acoustic.frames[0].index
    with pytest.raises(DatasetError, match="needs its own index"):
        write_native(ds, tmp_path / "dup")
    assert not (tmp_path / "dup").exists()
