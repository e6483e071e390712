"""Depth unprojection, crop box, farthest point sampling and robot removal."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import torchrl_core  # noqa: F401  (chooses the MuJoCo GL backend)
from torchrl_core.envs import (
    DEFAULT_CROP_BOX,
    DepthCamera,
    crop_points,
    farthest_point_sample,
    make_metaworld_env,
    unproject_depth,
)

SIZE = 64
BACKENDS = ("auto", "fpsample", "numpy", "torch")


def _mw(env):
    """The Meta-World env inside a :func:`make_metaworld_env` TorchRL env."""
    return env.base_env._env._mw


@pytest.fixture(scope="module", params=["reach", "drawer-open", "pick-place"])
def scene(request):
    """A reset Meta-World scene (model, data) and a depth camera on it."""
    env = make_metaworld_env(request.param, obs="state", seed=0)
    env.reset()
    mw = _mw(env)
    cam = DepthCamera(mw.model, "corner4", image_size=SIZE)
    yield mw.model, mw.data, cam
    cam.close()
    env.close()


def _in_box(points: np.ndarray, box) -> np.ndarray:
    lo = np.array([b[0] for b in box]) - 1e-6
    hi = np.array([b[1] for b in box]) + 1e-6
    return np.all((points >= lo) & (points <= hi), axis=-1)


class TestUnprojection:
    def test_pinhole_model_on_a_flat_depth(self):
        # fovy 90 deg on a 4x4 image: f = 2 px; pixel (u, v) = (0, 0) at depth 2 is
        # [(0.5 - 2) / 2 * 2, -(0.5 - 2) / 2 * 2, -2] in the camera frame.
        depth = np.full((4, 4), 2.0, dtype=np.float32)
        pos = np.array([1.0, 2.0, 3.0])
        pts = unproject_depth(depth, 90.0, pos, np.eye(3))
        assert pts.shape == (16, 3) and pts.dtype == np.float32
        np.testing.assert_allclose(pts[0], pos + [-1.5, 1.5, -2.0], atol=1e-6)
        np.testing.assert_allclose(pts[3], pos + [1.5, 1.5, -2.0], atol=1e-6)  # row 0, last column
        np.testing.assert_allclose(pts[12], pos + [-1.5, -1.5, -2.0], atol=1e-6)  # last row
        # A rotated camera rotates the points about its position.
        rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        rotated = unproject_depth(depth, 90.0, pos, rot.reshape(-1))
        np.testing.assert_allclose(rotated - pos, (pts - pos) @ rot.T, atol=1e-6)

    def test_matches_mj_ray(self, scene):
        model, data, cam = scene
        cid = model.camera("corner4").id
        depth = cam.depth(data)
        assert depth.shape == (SIZE, SIZE) and depth.dtype == np.float32
        far = model.stat.extent * model.vis.map.zfar * 0.99
        rows, cols = np.nonzero(depth < far)
        assert len(rows) > 0.5 * SIZE * SIZE  # the table fills most of the view
        pts = unproject_depth(
            depth, float(model.cam_fovy[cid]), data.cam_xpos[cid], data.cam_xmat[cid]
        )
        pts = pts.reshape(SIZE, SIZE, 3)

        f = 0.5 * SIZE / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
        rot = data.cam_xmat[cid].reshape(3, 3)
        # Rays see what the renderer draws: the geom groups visible by default (MuJoCo hides
        # groups 3-5, where Meta-World keeps collision geoms); sites are not geoms.
        visible = np.asarray(mujoco.MjvOption().geomgroup, dtype=np.uint8)
        geomid = np.zeros(1, dtype=np.int32)
        errors = []
        for i in np.random.default_rng(0).choice(len(rows), 100, replace=False):
            v, u = rows[i], cols[i]
            ray = rot @ np.array([(u + 0.5 - SIZE / 2) / f, -(v + 0.5 - SIZE / 2) / f, -1.0])
            dist = mujoco.mj_ray(model, data, data.cam_xpos[cid], ray, visible, 1, -1, geomid)
            hit = data.cam_xpos[cid] + dist * ray if dist >= 0 else np.full(3, np.inf)
            errors.append(np.linalg.norm(hit - pts[v, u]))
        errors = np.asarray(errors)
        assert np.median(errors) < 1e-4
        assert np.percentile(errors, 90) < 1e-3


class TestCrop:
    def test_crop_points_mask_is_inclusive(self):
        pts = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5], [1.1, 0.5, 0.5]])
        mask = crop_points(pts, ((0, 1), (0, 1), (0, 1)))
        assert mask.tolist() == [True, True, True, False]

    def test_cloud_inside_default_box(self):
        env = make_metaworld_env("pick-place", obs="point_cloud", num_points=256, image_size=SIZE)
        try:
            td = env.rollout(3)
            for cloud in (td["point_cloud"], td["next", "point_cloud"]):
                flat = cloud.reshape(-1, 3).numpy()
                assert _in_box(flat, DEFAULT_CROP_BOX).all()
                assert flat[:, 2].min() > 0.0  # the table top (z = 0) is cropped away
        finally:
            env.close()

    def test_custom_box_shrinks_the_set(self, scene):
        model, data, cam = scene
        full = cam.points(data)
        half = ((-0.5, 0.0), (0.3, 1.0), (0.005, 0.7))  # the left half of the workspace
        small_cam = DepthCamera(model, "corner4", image_size=SIZE, crop_box=half)
        try:
            part = small_cam.points(data)
        finally:
            small_cam.close()
        assert 0 < len(part) < len(full)
        assert _in_box(part, half).all()
        assert _in_box(full, DEFAULT_CROP_BOX).all()
        # Same render, same unprojection: the smaller set is exactly the full set cropped.
        np.testing.assert_array_equal(part, full[crop_points(full, half)])

    @pytest.mark.parametrize(
        "box",
        [
            ((1.0, 0.0), (0.0, 1.0), (0.0, 1.0)),  # low > high
            ((0.0, 0.0), (0.0, 1.0), (0.0, 1.0)),  # empty extent
            ((0.0, 1.0), (0.0, 1.0)),  # two axes
            ((0.0, 1.0), (0.0, 1.0), (0.0, 1.0, 2.0)),  # ragged
            "abc",
        ],
    )
    def test_invalid_box_raises(self, scene, box):
        model, _, _ = scene
        with pytest.raises(ValueError, match="crop_box"):
            DepthCamera(model, "corner4", image_size=SIZE, crop_box=box)

    @pytest.mark.parametrize("seed", [0, None])
    def test_env_rejects_invalid_box_at_construction(self, seed):
        with pytest.raises(ValueError, match="crop_box"):
            make_metaworld_env(
                "reach",
                obs="point_cloud",
                crop_box=((0.5, -0.5), (0.2, 1.2), (0.0, 0.8)),
                image_size=SIZE,
                seed=seed,
            )


def _covering_radius(points: np.ndarray, idx: np.ndarray) -> float:
    """Largest distance from a point of the cloud to its nearest sample."""
    d = np.linalg.norm(points[:, None, :] - points[None, idx, :], axis=-1)
    return float(d.min(axis=1).max())


def _is_greedy_fps(points: np.ndarray, idx: np.ndarray) -> bool:
    """Each sample after the first is (up to float32 ties) a farthest point from those before."""
    pts = points.astype(np.float64)
    dist = np.linalg.norm(pts - pts[idx[0]], axis=-1)
    for i in idx[1:]:
        if dist[i] < dist.max() * (1 - 1e-5):
            return False
        dist = np.minimum(dist, np.linalg.norm(pts - pts[i], axis=-1))
    return True


@pytest.fixture(scope="module")
def cloud():
    return np.random.default_rng(0).random((1500, 3), dtype=np.float32)


class TestFarthestPointSampling:
    @pytest.mark.parametrize("backend", BACKENDS)
    def test_valid_unique_greedy_indices(self, cloud, backend):
        idx = farthest_point_sample(cloud, 128, backend=backend)
        assert idx.shape == (128,) and idx.dtype == np.int64
        assert idx.min() >= 0 and idx.max() < len(cloud)
        assert len(np.unique(idx)) == 128
        assert _is_greedy_fps(cloud, idx)
        np.testing.assert_array_equal(idx, farthest_point_sample(cloud, 128, backend=backend))

    def test_numpy_and_torch_agree_exactly(self, cloud):
        ref = farthest_point_sample(cloud, 200, backend="numpy")
        assert ref[0] == 0
        np.testing.assert_array_equal(ref, farthest_point_sample(cloud, 200, backend="torch"))

    @pytest.mark.parametrize("backend", ["fpsample", "numpy"])
    def test_covers_better_than_random(self, cloud, backend):
        idx = farthest_point_sample(cloud, 64, backend=backend)
        fps_radius = _covering_radius(cloud, idx)
        rng = np.random.default_rng(1)
        random_radii = [
            _covering_radius(cloud, rng.choice(len(cloud), 64, replace=False)) for _ in range(10)
        ]
        assert fps_radius < min(random_radii)

    @pytest.mark.parametrize("backend", BACKENDS)
    @pytest.mark.parametrize("n_in", [10, 64])
    def test_fewer_points_than_requested_are_repeated(self, backend, n_in):
        pts = np.random.default_rng(2).random((n_in, 3), dtype=np.float32)
        idx = farthest_point_sample(pts, 64, backend=backend)
        assert idx.shape == (64,)
        assert idx.min() >= 0 and idx.max() < n_in
        assert set(idx.tolist()) == set(range(n_in))  # every input point is kept

    @pytest.mark.parametrize("backend", BACKENDS)
    @pytest.mark.parametrize("n_in", [9, 20, 31])
    def test_small_clouds_above_the_request(self, backend, n_in):
        # fpsample's QuickFPS needs at least 2**h = 32 points; smaller clouds must still work.
        pts = np.random.default_rng(3).random((n_in, 3), dtype=np.float32)
        idx = farthest_point_sample(pts, 8, backend=backend)
        assert idx.shape == (8,) and len(np.unique(idx)) == 8 and idx.max() < n_in
        assert _is_greedy_fps(pts, idx)

    @pytest.mark.parametrize("num_points", [0, -5])
    def test_non_positive_num_points_raises(self, cloud, num_points):
        with pytest.raises(ValueError, match="num_points"):
            farthest_point_sample(cloud, num_points)

    def test_empty_cloud_raises(self):
        with pytest.raises(ValueError, match="empty"):
            farthest_point_sample(np.zeros((0, 3), dtype=np.float32), 16)

    def test_unknown_backend_raises(self, cloud):
        with pytest.raises(ValueError, match="backend"):
            farthest_point_sample(cloud, 16, backend="cuda")


class TestRobotRemoval:
    def test_removed_points_are_the_robot(self, scene):
        model, data, cam = scene
        full = cam.points(data)
        kept = cam.points(data, remove_robot=True)
        assert 0 < len(kept) < len(full)
        # Same depth render: removal only deletes rows, it never moves or invents points.
        full_rows = {tuple(p) for p in full.tolist()}
        assert all(tuple(p) in full_rows for p in kept.tolist())
        for body in ("rightpad", "leftpad", "hand"):
            centre = data.body(body).xpos
            assert (np.linalg.norm(full - centre, axis=1) < 0.05).sum() >= 3, body
            assert np.linalg.norm(kept - centre, axis=1).min() > 0.05, body

    def test_segmentation_agrees_with_ray_casting(self, scene):
        model, data, cam = scene
        cid = model.camera("corner4").id
        depth = cam.depth(data)
        robot = cam._segment_robot()
        f = 0.5 * SIZE / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
        rot = data.cam_xmat[cid].reshape(3, 3)
        visible = np.asarray(mujoco.MjvOption().geomgroup, dtype=np.uint8)
        geomid = np.zeros(1, dtype=np.int32)
        rows, cols = np.nonzero(depth < model.stat.extent * model.vis.map.zfar * 0.99)
        agree = []
        for i in np.random.default_rng(0).choice(len(rows), 200, replace=False):
            v, u = rows[i], cols[i]
            ray = rot @ np.array([(u + 0.5 - SIZE / 2) / f, -(v + 0.5 - SIZE / 2) / f, -1.0])
            mujoco.mj_ray(model, data, data.cam_xpos[cid], ray, visible, 1, -1, geomid)
            agree.append(bool(cam._robot_geoms[geomid[0]]) == bool(robot[v, u]))
        assert robot.any()
        assert np.mean(agree) > 0.97

    def test_env_cloud_keeps_away_from_the_gripper(self):
        env = make_metaworld_env(
            "reach", obs="point_cloud", remove_robot=True, num_points=128, image_size=SIZE
        )
        try:
            mw = _mw(env)
            td = env.reset()
            for _ in range(3):
                cloud = td["point_cloud"].numpy()
                for pad in ("rightpad", "leftpad"):
                    assert np.linalg.norm(cloud - mw.data.body(pad).xpos, axis=1).min() > 0.02
                td = env.rand_step(td)
                td = td["next"]
        finally:
            env.close()
