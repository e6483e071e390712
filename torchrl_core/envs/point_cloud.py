"""World-frame point clouds from a MuJoCo depth camera.

The recipe (DP3's, made exact): render linear depth in metres with :class:`mujoco.Renderer`,
unproject every pixel through the pinhole model of the camera, move the points to the world
frame, keep those inside a crop box, and reduce them to a fixed count with farthest point
sampling (FPS). The robot can be removed with the segmentation that the depth pass draws anyway.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Literal

from torchrl_core.envs._gl import ensure_offscreen_gl  # (sets MUJOCO_GL before mujoco is imported)
from torchrl_core.errors import InputError, RunError

import mujoco  # isort: skip
import numpy as np

__all__ = [
    "CROP_BOXES",
    "DEFAULT_CROP_BOX",
    "CropBox",
    "TABLE_CROP_BOX",
    "WORKSPACE_CROP_BOX",
    "FPS_BACKENDS",
    "DepthCamera",
    "check_crop_box",
    "crop_points",
    "farthest_point_sample",
    "unproject_depth",
]

# x, y, z bounds (metres, world frame); z > 5 mm drops the table top in both.
#: The whole table and the robot's body above it (the library's default before the point-cloud
#: gate of 2026-12-18): about half of the points are the robot's, and a small object gets ~1% of
#: a farthest-point-sampled cloud.
TABLE_CROP_BOX: tuple[tuple[float, float], ...] = ((-0.6, 0.6), (0.2, 1.2), (0.005, 0.8))
#: Where Meta-World's objects and the gripper are: x in [-0.5, 0.5], y in [0.3, 1.0] (the hand of
#: the scripted experts stays in x [-0.36, 0.49], y [0.40, 0.89] over the 50 tasks) and up to
#: 0.7 m (the shelf of shelf-place reaches 0.66 m, the hand 0.45 m). It drops the robot's base,
#: the table's far edges and most of the arm: the object gets about twice the points.
WORKSPACE_CROP_BOX: tuple[tuple[float, float], ...] = ((-0.5, 0.5), (0.3, 1.0), (0.005, 0.7))
#: The crop box of :func:`~torchrl_core.envs.make_metaworld_env` and the demo generator.
DEFAULT_CROP_BOX = WORKSPACE_CROP_BOX
#: The boxes by name: :func:`check_crop_box` (and every ``crop_box=`` argument) accepts these.
CROP_BOXES: dict[str, tuple[tuple[float, float], ...]] = {
    "workspace": WORKSPACE_CROP_BOX,
    "table": TABLE_CROP_BOX,
}
#: A crop box: a name of :data:`CROP_BOXES`, or ``((x0, x1), (y0, y1), (z0, z1))``.
CropBox = (
    Literal["workspace", "table"]
    | tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
)

FPS_BACKENDS = ("auto", "fpsample", "numpy", "torch")


def _pixel_rays(height: int, width: int, fovy_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame ``x`` and ``y`` of each pixel's ray at unit depth, flat ``[H * W]`` float64."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    u = (np.arange(width, dtype=np.float64) + 0.5 - width / 2) / f
    v = (np.arange(height, dtype=np.float64) + 0.5 - height / 2) / f
    return np.tile(u, height), np.repeat(-v, width)


def _unproject_rows(
    depth: np.ndarray,
    rays: tuple[np.ndarray, np.ndarray],
    cam_pos: np.ndarray,
    cam_mat: np.ndarray,
    buffer: np.ndarray | None = None,
) -> np.ndarray:
    """``[3, H * W]`` float32 world coordinates (one row per axis) of the pixels of ``depth``.

    Computed in float64 and rounded once, like the reference formula; the coordinate-major
    layout keeps every elementwise pass and the crop comparisons on contiguous memory, which
    is 3x faster than building a pixel-major ``[H * W, 3]`` array (and gives the same values).
    """
    d = depth.reshape(-1).astype(np.float64)
    cam = np.empty((3, d.size), dtype=np.float64) if buffer is None else buffer
    np.multiply(rays[0], d, out=cam[0])
    np.multiply(rays[1], d, out=cam[1])
    np.negative(d, out=cam[2])
    world = np.asarray(cam_mat, dtype=np.float64).reshape(3, 3) @ cam
    world += np.asarray(cam_pos, dtype=np.float64).reshape(3, 1)
    return world.astype(np.float32)


def unproject_depth(
    depth: np.ndarray, fovy_deg: float, cam_pos: np.ndarray, cam_mat: np.ndarray
) -> np.ndarray:
    """Turns a linear depth image (metres) into world-frame points, one per pixel.

    A pixel ``(u, v)`` at depth ``d`` is, in the camera frame (MuJoCo cameras look down ``-z``
    with ``y`` up), ``[(u + .5 - cx) d / f, -(v + .5 - cy) d / f, -d]`` with
    ``f = H / (2 tan(fovy / 2))``, ``cx = W / 2``, ``cy = H / 2``; the world point is
    ``cam_mat @ p + cam_pos``.

    Args:
        depth: ``[H, W]`` depth in metres, row 0 at the top of the image.
        fovy_deg: vertical field of view in degrees.
        cam_pos: ``[3]`` camera position in the world frame.
        cam_mat: ``[3, 3]`` (or flat ``[9]``) camera orientation in the world frame.

    Returns:
        ``[H * W, 3]`` float32 world-frame points, in pixel order (row by row).

    Examples:
        A 2x2 image, 90 degrees of field of view, from a camera 1 m above the world origin
        looking straight down (identity orientation: the camera looks down ``-z``): every pixel
        at 1 m of depth lands on the ``z = 0`` plane, the top row at ``+y``:

        >>> depth = np.ones((2, 2), dtype=np.float32)
        >>> unproject_depth(depth, 90.0, cam_pos=np.array([0.0, 0.0, 1.0]), cam_mat=np.eye(3))
        array([[-0.5,  0.5,  0. ],
               [ 0.5,  0.5,  0. ],
               [-0.5, -0.5,  0. ],
               [ 0.5, -0.5,  0. ]], dtype=float32)
    """
    rays = _pixel_rays(*depth.shape, fovy_deg)
    return np.ascontiguousarray(_unproject_rows(depth, rays, cam_pos, cam_mat).T)


def check_crop_box(
    crop_box: str | Sequence[Sequence[float]],
) -> tuple[tuple[float, float], ...]:
    """Validates ``((x0, x1), (y0, y1), (z0, z1))`` (each low < high), or the name of one of
    :data:`CROP_BOXES`, and returns the box as floats.

    Raises:
        ValueError: if ``crop_box`` is not three finite (low, high) pairs with low < high, or
            an unknown name.

    Examples:
        >>> check_crop_box("workspace") == WORKSPACE_CROP_BOX
        True
        >>> check_crop_box(((0, 1), (0, 1), (0, 1)))
        ((0.0, 1.0), (0.0, 1.0), (0.0, 1.0))
    """
    if isinstance(crop_box, str):
        if crop_box not in CROP_BOXES:
            raise InputError(
                f"crop_box: unknown name {crop_box!r}; accepted: {', '.join(CROP_BOXES)}, or "
                "((x0, x1), (y0, y1), (z0, z1)) with each low < high."
            )
        return CROP_BOXES[crop_box]
    try:
        box = np.asarray(crop_box, dtype=np.float64)
    except (TypeError, ValueError):
        box = None
    if box is None or box.shape != (3, 2) or not np.all(box[:, 0] < box[:, 1]):
        raise InputError(
            f"crop_box must be ((x0, x1), (y0, y1), (z0, z1)) with each low < high, got {crop_box!r}."
        )
    return tuple((float(lo), float(hi)) for lo, hi in box)


def crop_points(points: np.ndarray, box: Sequence[Sequence[float]]) -> np.ndarray:
    """Boolean mask of the points inside the axis-aligned ``box`` ``((x0, x1), (y0, y1), (z0, z1))``.

    The bounds are inclusive. ``points`` is ``[N, 3]``; the mask is ``[N]``.

    Examples:
        With the Meta-World workspace box: a point above the table, one on the table top
        (``z = 0``, below ``z0 = 0.005``) and one beyond ``x1 = 0.5``:

        >>> pts = np.array([[0.0, 0.5, 0.1], [0.0, 0.5, 0.0], [1.0, 0.5, 0.1]], dtype=np.float32)
        >>> crop_points(pts, DEFAULT_CROP_BOX)
        array([ True, False, False])
        >>> pts[crop_points(pts, DEFAULT_CROP_BOX)].shape
        (1, 3)
    """
    return _crop_mask(points.T, box)


def _crop_mask(coords: np.ndarray, box: Sequence[Sequence[float]]) -> np.ndarray:
    # coords is [3, N] (one row per axis). Six in-place comparisons of one axis each are ~5x
    # faster than np.all over a [N, 3] boolean array; bounds are cast to the points' dtype so
    # that the comparisons (and the mask) are exactly those of the reference.
    mask = np.ones(coords.shape[1], dtype=bool)
    for axis, (lo, hi) in enumerate(box):
        c = coords[axis]
        mask &= c >= np.asarray(lo, dtype=coords.dtype)
        mask &= c <= np.asarray(hi, dtype=coords.dtype)
    return mask


def _fps_numpy(points: np.ndarray, n: int) -> np.ndarray:
    # Plain O(N n) farthest point sampling from index 0: the reference the fast backends match.
    idx = np.empty(n, dtype=np.int64)
    dist = np.full(points.shape[0], np.inf)
    last = 0
    for i in range(n):
        idx[i] = last
        dist = np.minimum(dist, ((points - points[last]) ** 2).sum(-1))
        last = int(dist.argmax())
    return idx


def _fps_torch(points: np.ndarray, n: int) -> np.ndarray:
    import torch

    pts = torch.as_tensor(points, dtype=torch.float64)
    idx = torch.empty(n, dtype=torch.long)
    dist = torch.full((pts.shape[0],), float("inf"), dtype=torch.float64)
    last = 0
    for i in range(n):
        idx[i] = last
        dist = torch.minimum(dist, ((pts - pts[last]) ** 2).sum(-1))
        last = int(dist.argmax())
    return idx.numpy()


_FPSAMPLE_TREE_HEIGHT = 5
_GOAL_SITE_GROUP = 5  # not drawn by MuJoCo's default visual options


def _fps_fpsample(points: np.ndarray, n: int) -> np.ndarray:
    import fpsample

    if points.shape[0] < 2**_FPSAMPLE_TREE_HEIGHT:
        # QuickFPS asserts that the cloud fills a tree of 2**h buckets; tiny clouds take the
        # plain C++ loop (which starts at index 0, like the numpy reference).
        return fpsample.fps_sampling(points, n, start_idx=0).astype(np.int64)
    # QuickFPS (bucketed kd-tree) is exact FPS and deterministic, but fpsample (1.0.2) reads
    # start_idx in its kd-tree order: the first sample is a fixed point, not index 0.
    return fpsample.bucket_fps_kdline_sampling(
        points, n, h=_FPSAMPLE_TREE_HEIGHT, start_idx=0
    ).astype(np.int64)


def _resolve_fps_backend(backend: str) -> str:
    if backend not in FPS_BACKENDS:
        raise InputError(f"Unknown FPS backend {backend!r}; accepted: {', '.join(FPS_BACKENDS)}.")
    if backend == "auto":
        try:
            import fpsample  # noqa: F401
        except ImportError:
            return "numpy"
        return "fpsample"
    return backend


def farthest_point_sample(
    points: np.ndarray,
    num_points: int,
    *,
    backend: Literal["auto", "fpsample", "numpy", "torch"] = "auto",
) -> np.ndarray:
    """Indices of ``num_points`` points of ``points`` chosen by farthest point sampling.

    Every backend is exact (greedy) FPS and deterministic. ``"numpy"`` and ``"torch"`` start at
    index 0 and agree exactly; ``"fpsample"`` starts at a point fixed by its kd-tree (not index 0),
    so its indices differ from theirs while covering the cloud as well. When fewer than ``num_points``
    points are given, all are kept and the rest repeat them cyclically (max-pooling encoders are
    unaffected by repeats, unlike zero padding which invents points at the origin).

    Args:
        points: ``[N, 3]`` array.
        num_points: how many indices to return (> 0).
        backend: ``"fpsample"`` (C++ QuickFPS, ~1 ms for 2500 -> 512), ``"numpy"`` or ``"torch"``
            (plain loops, ~20-40 ms), or ``"auto"`` (fpsample when installed).

    Returns:
        ``[num_points]`` int64 indices into ``points``.

    Examples:
        >>> pts = np.random.default_rng(0).random((1000, 3), dtype=np.float32)
        >>> farthest_point_sample(pts, 64).shape
        (64,)
    """
    if num_points <= 0:
        raise InputError(f"num_points must be a positive integer, got {num_points}.")
    n_in = points.shape[0]
    if n_in == 0:
        raise InputError("Cannot sample from an empty point cloud (nothing inside the crop box?).")
    if n_in <= num_points:
        return np.resize(np.arange(n_in, dtype=np.int64), num_points)
    fn = {"fpsample": _fps_fpsample, "numpy": _fps_numpy, "torch": _fps_torch}
    return fn[_resolve_fps_backend(backend)](points, num_points)


def _robot_geom_mask(model: mujoco.MjModel, root_body: str = "base") -> np.ndarray:
    """Boolean ``[ngeom]``: the geoms of ``root_body``'s subtree, plus the mocap body."""
    is_robot_body = np.zeros(model.nbody, dtype=bool)
    for b in range(model.nbody):
        name = model.body(b).name
        parent = model.body_parentid[b]
        # Bodies are stored parents first, so one pass propagates the flag down the tree.
        is_robot_body[b] = name in (root_body, "mocap") or (b > 0 and is_robot_body[parent])
    return is_robot_body[model.geom_bodyid]


def _make_renderer(
    model: mujoco.MjModel, image_size: int, *, multisample: bool = True
) -> mujoco.Renderer:
    ensure_offscreen_gl()
    # The offscreen buffer is made from the model's visual settings (640x480, 4x MSAA by
    # default) and cleared whole every frame: sized to the image, and single-sampled when no
    # colour image is wanted, it renders depth ~10% faster under OSMesa, with the same values
    # (checked pixel by pixel: llvmpipe's depth and segmentation ignore the multisampling).
    # The settings are restored at once: the model is shared with the env's own renderers.
    vis = model.vis
    saved = (vis.global_.offwidth, vis.global_.offheight, vis.quality.offsamples)
    vis.global_.offwidth = vis.global_.offheight = image_size
    if not multisample:
        vis.quality.offsamples = 0
    try:
        return mujoco.Renderer(model, image_size, image_size)
    except Exception as err:
        raise RunError(
            "MuJoCo could not create an OpenGL context for offscreen rendering (MUJOCO_GL="
            f"{os.environ.get('MUJOCO_GL')!r} when mujoco was imported). On a machine without a "
            "display, install OSMesa (Debian: apt-get install libosmesa6) and export "
            "MUJOCO_GL=osmesa, or MUJOCO_GL=egl with a GPU, before Python starts; or import "
            "torchrl_core before torchrl/mujoco so it can choose for you."
        ) from err
    finally:
        vis.global_.offwidth, vis.global_.offheight, vis.quality.offsamples = saved


class DepthCamera:
    """Renders depth (and optionally RGB) from one MuJoCo camera and turns it into point clouds.

    Owns one :class:`mujoco.Renderer`; call :meth:`close` when done (under OSMesa a renderer that
    is garbage-collected after a newer one was created corrupts the newer one).

    Args:
        model: the MuJoCo model.
        camera: camera name (see :attr:`camera_names`).
        image_size: height and width of the render in pixels.
        crop_box: world-frame ``((x0, x1), (y0, y1), (z0, z1))`` kept in the cloud.
        hide_sites: hide the site markers (Meta-World draws its goal, and markers on the robot,
            as sites). ``False`` draws every site of groups 0-2, as DP3's mujoco-py renderer does.
        goal_marker: draw the task's ``"goal"`` site (a 2 cm sphere, 5 mm for some tasks) even
            when the other sites are hidden: the cloud then shows where the goal is, which in
            most Hard tasks is drawn at random per episode. Tasks without a goal site (e.g.
            button-press) are unchanged. The site is moved to its own site group (5) of
            ``model`` for this, which changes nothing else.
        robot_root: name of the body whose subtree is the robot (for robot removal).
        multisample: render into a multisampled (antialiased) buffer, as MuJoCo does by
            default. Only :meth:`rgb` needs it; a depth-only camera renders ~10% faster without
            (same depth and segmentation under OSMesa; with a GPU driver, depth at geometry edges
            is then the pixel centre's instead of one sub-sample's).

    Examples:
        >>> from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE as GO
        >>> env = GO["reach-v3-goal-observable"](seed=0)
        >>> cam = DepthCamera(env.model, "corner4", image_size=64)
        >>> cloud = cam.point_cloud(env.data, num_points=128)
        >>> cloud.shape
        (128, 3)
        >>> cam.close()
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: str = "corner4",
        *,
        image_size: int = 128,
        crop_box: Sequence[Sequence[float]] = DEFAULT_CROP_BOX,
        hide_sites: bool = True,
        goal_marker: bool = False,
        robot_root: str = "base",
        multisample: bool = True,
    ) -> None:
        names = self.camera_names(model)
        if camera not in names:
            raise InputError(f"Unknown camera {camera!r}; this model has: {', '.join(names)}.")
        if not isinstance(image_size, int) or image_size <= 0:
            raise InputError(f"image_size must be a positive integer, got {image_size!r}.")
        self.model = model
        self.camera = camera
        self.image_size = image_size
        self.crop_box = check_crop_box(crop_box)
        self._cam_id = model.camera(camera).id
        self._renderer = _make_renderer(model, image_size, multisample=multisample)
        self._option = mujoco.MjvOption()
        if hide_sites:
            self._option.sitegroup[:] = 0
        self.goal_marker = bool(goal_marker)
        if goal_marker:
            goal = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")
            if goal >= 0:
                model.site_group[goal] = _GOAL_SITE_GROUP
                self._option.sitegroup[_GOAL_SITE_GROUP] = 1
        self._robot_geoms = _robot_geom_mask(model, robot_root)
        self._seg_rgb = np.empty((image_size, image_size, 3), dtype=np.uint8)
        # Per-pixel rays and the float64 work buffer are the same every frame: made once.
        self._rays_fovy: float | None = None
        self._rays: tuple[np.ndarray, np.ndarray] | None = None
        self._cam_buffer = np.empty((3, image_size * image_size), dtype=np.float64)

    @staticmethod
    def camera_names(model: mujoco.MjModel) -> list[str]:
        """Names of the cameras defined in ``model``."""
        return [model.camera(i).name for i in range(model.ncam)]

    def depth(self, data: mujoco.MjData) -> np.ndarray:
        """``[H, W]`` float32 linear depth in metres."""
        r = self._renderer
        r.enable_depth_rendering()
        r.update_scene(data, camera=self._cam_id, scene_option=self._option)
        return r.render()

    def _segment_robot(self) -> np.ndarray:
        """``[H, W]`` bool robot mask of the frame just rendered by :meth:`depth`.

        The depth pass draws every geom in a unique segmentation colour (MuJoCo does so for depth
        accuracy), so the colour buffer already holds the segmentation: reading it back costs a
        few milliseconds instead of a second render. Uses the renderer's context and viewport,
        which :class:`mujoco.Renderer` keeps as private attributes.
        """
        r = self._renderer
        mujoco.mjr_readPixels(self._seg_rgb, None, r._rect, r._mjr_context)
        rgb = np.flipud(self._seg_rgb).astype(np.uint32)
        seg = rgb[..., 0] + (rgb[..., 1] << 8) + (rgb[..., 2] << 16)  # segid + 1, 0 = background
        scene = r.scene
        lut = np.zeros(scene.ngeom + 1, dtype=bool)
        geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)
        for i in range(scene.ngeom):
            g = scene.geoms[i]
            if g.segid >= 0 and g.objtype == geom_type and self._robot_geoms[g.objid]:
                lut[g.segid + 1] = True
        return lut[np.minimum(seg, scene.ngeom)]

    def points(self, data: mujoco.MjData, *, remove_robot: bool = False) -> np.ndarray:
        """All world-frame points of the current frame inside the crop box, ``[M, 3]``."""
        pts, _ = self._points(data, remove_robot=remove_robot, label_robot=False)
        return pts

    def labelled_points(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """The points of :meth:`points` and ``[M]`` bool: which of them are the robot's.

        For diagnostics (how much of a cloud is the robot, what a crop keeps): the labels come
        from the segmentation the depth pass draws anyway.
        """
        return self._points(data, remove_robot=False, label_robot=True)

    def _points(
        self, data: mujoco.MjData, *, remove_robot: bool, label_robot: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        depth = self.depth(data)
        keep = depth.reshape(-1) < self.model.stat.extent * self.model.vis.map.zfar * 0.99
        robot = self._segment_robot().reshape(-1) if (remove_robot or label_robot) else None
        if remove_robot:
            keep &= ~robot
        fovy = float(self.model.cam_fovy[self._cam_id])
        if fovy != self._rays_fovy:  # (re)computed only if someone edits the model's fovy
            self._rays, self._rays_fovy = _pixel_rays(*depth.shape, fovy), fovy
        coords = _unproject_rows(
            depth,
            self._rays,
            data.cam_xpos[self._cam_id],
            data.cam_xmat[self._cam_id],
            self._cam_buffer,
        )
        # One gather of the points that are both rendered and inside the box (the same set,
        # in the same pixel order, as filtering on depth first and on the box second).
        keep &= _crop_mask(coords, self.crop_box)
        pts = np.ascontiguousarray(coords[:, keep].T)
        return pts, (robot[keep] if label_robot else None)

    def point_cloud(
        self,
        data: mujoco.MjData,
        num_points: int,
        *,
        remove_robot: bool = False,
        fps_backend: str = "auto",
    ) -> np.ndarray:
        """``[num_points, 3]`` float32 world-frame cloud: crop, then farthest point sampling."""
        pts = self.points(data, remove_robot=remove_robot)
        if pts.shape[0] == 0:
            raise InputError(
                f"no point of camera {self.camera!r} lies inside the crop box {self.crop_box} "
                f"(remove_robot={remove_robot}): the cloud would be empty. Widen crop_box (x, y, "
                "z bounds in metres, world frame) or choose another camera."
            )
        if not np.isfinite(pts).all():
            raise InputError(
                f"camera {self.camera!r} produced {int((~np.isfinite(pts)).any(-1).sum())} "
                "non-finite points (NaN/inf depth): the OpenGL depth buffer is broken."
            )
        return pts[farthest_point_sample(pts, num_points, backend=fps_backend)]

    def rgb(self, data: mujoco.MjData) -> np.ndarray:
        """``[H, W, 3]`` uint8 image, shadows and reflections off (4-5x faster under OSMesa)."""
        r = self._renderer
        r.disable_depth_rendering()
        r.update_scene(data, camera=self._cam_id, scene_option=self._option)
        flags = r.scene.flags
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            flags[flag] = 0
        return r.render()

    def close(self) -> None:
        """Frees the OpenGL context. Safe to call twice."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: the GL library may be gone already
            pass
