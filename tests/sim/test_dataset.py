"""The session fixture's dataset: shapes, conventions, ground truth, native round trip."""

from __future__ import annotations

import numpy as np

from sonar_mast3r.io.native import read_native


def test_sim_dataset_shapes_and_truth(sim_dataset):
    ds = sim_dataset
    ac, op, gt = ds.acoustic, ds.optical, ds.ground_truth
    assert ac.geometry.layout == "polar" and ac.geometry.image_shape() == (398, 512)
    assert len(ac.frames) == 60 and ac.frames[0].image.shape == (398, 512)
    assert ac.frames[0].image.dtype == np.uint8
    assert len(op.frames) == 30 and op.frames[0].image.shape == (192, 256, 3)
    assert op.camera.model == "fisheye" and op.camera.width == 256
    d = op.frames[0].depth
    assert d.shape == (192, 256) and np.isfinite(d).mean() > 0.9
    assert np.nanmin(d) > 0.05 and np.nanmax(d) < 3.0
    # frames carry measured poses; ground truth keeps the true ones (mm-level apart)
    err = np.linalg.norm(ac.poses()[:, :3, 3] - gt.sonar_poses[:, :3, 3], axis=1)
    assert 1e-4 < np.median(err) < 0.03
    assert np.all(np.diff(ac.timestamps()) > 0) and np.all(np.diff(op.timestamps()) > 0)
    assert op.timestamps()[0] > ac.timestamps()[-1]
    names = {o.name: o for o in gt.objects}
    assert len(names) == 10
    assert names["stick"].size_definition == "diameter" and names["stick"].size == 0.038
    assert names["rock"].size_definition == "obb_max_extent"
    assert abs(names["rock"].extents.max() - 0.479) < 1e-6
    assert gt.occupancy.occupied.any() and gt.scene_mesh_path.is_file()
    assert ds.metadata["ntu"] == 0.5 and ds.metadata["preset"] == "A"
    assert (ds.root / "contact_sheet.png").is_file()


def test_native_round_trip(sim_dataset):
    back = read_native(sim_dataset.root)
    assert np.array_equal(back.acoustic.frames[5].image, sim_dataset.acoustic.frames[5].image)
    assert np.array_equal(back.optical.frames[3].image, sim_dataset.optical.frames[3].image)
    np.testing.assert_allclose(
        back.ground_truth.camera_poses, sim_dataset.ground_truth.camera_poses
    )


def test_depth_and_true_pose_agree_with_the_written_mesh(sim_dataset):
    """Re-cast the written GT scene mesh from the written true poses along the written
    camera's rays: the stored depth must come back (conventions survive the round trip)."""
    import trimesh

    from sonar_mast3r.sim.raycast import RayCaster

    ds = sim_dataset
    mesh = trimesh.load(ds.ground_truth.scene_mesh_path, process=False)
    caster = RayCaster([mesh])
    rays = ds.optical.camera.rays().numpy().reshape(-1, 3)
    for k in (0, 15, 29):
        T = ds.ground_truth.camera_poses[k]
        d = ds.optical.frames[k].depth.reshape(-1)
        t = caster.cast(T[:3, 3], rays @ T[:3, :3].T).t
        ok = np.isfinite(d)
        assert ok.mean() > 0.9
        assert np.percentile(np.abs(t[ok] - d[ok]), 99) < 1e-3
