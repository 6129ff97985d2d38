"""The synthetic MS^2 world's geometry: the camera rig (thermal and RGB stereo pairs), random street scenes
(a ground plane and boxes) and the ray casting that renders them."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

CONDITIONS = ("day", "night", "rain")


SPLIT_CONDITIONS: dict[str, tuple[str, ...]] = {
    "train": ("day", "night", "rain", "day", "day", "night", "rain", "day"),
    "val": ("day", "night", "rain"),
    "test_day": ("day",) * 3,
    "test_night": ("night",) * 3,
    "test_rainy": ("rain",) * 3,
}


# MS^2 thermal intrinsics at 640 x 256 and the thermal stereo baseline (public calibration values).
THR_REF_SIZE = (256, 640)


THR_FX, THR_CX, THR_CY = 387.787, 300.82, 151.63


THR_BASELINE = 0.3039


# RGB rig: 1224 x 384 images; the intrinsics, baseline and pose below are plausible made-up values (MS^2 says only
# that the rigs are about 0.66 m and some degrees apart).
RGB_REF_SIZE = (384, 1224)


RGB_FX, RGB_CX, RGB_CY = 760.0, 612.0, 200.0


RGB_BASELINE = 0.30


RGB_CENTER = (-0.20, -0.60, 0.15)  # metres in the left thermal frame (x right, y down, z forward): above, left


RGB_YAW_PITCH_DEG = (3.0, 2.0)  # turned right, looking down


NIR_CENTER = (-0.10, -0.30, 0.10)  # no NIR images are written; its pose only fills the R/T_nir2* calibration keys
THERMAL_LEVELS = {"day": (3100.0, 4600.0), "night": (2950.0, 4050.0), "rain": (3350.0, 4100.0)}


def check_size(size: Sequence[int], name: str) -> tuple[int, int]:
    if len(size) != 2 or not all(isinstance(s, (int, np.integer)) and s > 0 for s in size):
        raise ValueError(f"{name} must be two positive ints (H, W), got {size!r}")
    return int(size[0]), int(size[1])


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: intrinsics ``K``, camera-to-world rotation ``R``, centre (world metres), image (H, W).

    The world frame is the left thermal camera's: x right, y down, z forward.
    """

    K: np.ndarray
    R: np.ndarray
    center: np.ndarray
    size: tuple[int, int]

    def ray_directions(self) -> np.ndarray:
        """``(H, W, 3)`` world directions through the pixel centres, scaled so the camera-frame z is 1.

        A point ``center + t * direction`` then has camera depth (z) ``t``. Pixel ``(u, v)`` has its centre at
        ``(u, v)`` (the OpenCV convention ``K`` is given in).
        """
        H, W = self.size
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        v, u = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
        local = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)
        return local @ self.R.T


@dataclass(frozen=True)
class Rig:
    """The four cameras of a synthetic MS^2 rig."""

    thr_left: Camera
    thr_right: Camera
    rgb_left: Camera
    rgb_right: Camera


def _intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """Camera-to-world rotation: yaw about y (positive turns right), then pitch about x (positive looks down)."""
    yaw, pitch = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    ry = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    rx = np.array([[1, 0, 0], [0, np.cos(pitch), np.sin(pitch)], [0, -np.sin(pitch), np.cos(pitch)]])
    return ry @ rx


def make_rig(thermal_size: Sequence[int] = (256, 640), rgb_size: Sequence[int] = (384, 1224)) -> Rig:
    """The synthetic rig, with the MS^2 intrinsics scaled to the requested image sizes."""
    th, tw = check_size(thermal_size, "thermal_size")
    rh, rw = check_size(rgb_size, "rgb_size")
    sx, sy = tw / THR_REF_SIZE[1], th / THR_REF_SIZE[0]
    # Scale about pixel centres so the same physical rays are kept: c' = (c + 0.5) * s - 0.5.
    K_thr = _intrinsics(THR_FX * sx, THR_FX * sy, (THR_CX + 0.5) * sx - 0.5, (THR_CY + 0.5) * sy - 0.5)
    qx, qy = rw / RGB_REF_SIZE[1], rh / RGB_REF_SIZE[0]
    K_rgb = _intrinsics(RGB_FX * qx, RGB_FX * qy, (RGB_CX + 0.5) * qx - 0.5, (RGB_CY + 0.5) * qy - 0.5)
    eye = np.eye(3)
    R_rgb = _rotation(*RGB_YAW_PITCH_DEG)
    rgb_center = np.array(RGB_CENTER)
    return Rig(
        thr_left=Camera(K_thr, eye, np.zeros(3), (th, tw)),
        thr_right=Camera(K_thr.copy(), eye, np.array([THR_BASELINE, 0.0, 0.0]), (th, tw)),
        rgb_left=Camera(K_rgb, R_rgb, rgb_center, (rh, rw)),
        # The RGB pair is rectified too: the right camera is shifted along the left RGB camera's own x axis.
        rgb_right=Camera(K_rgb.copy(), R_rgb, rgb_center + RGB_BASELINE * R_rgb[:, 0], (rh, rw)),
    )


def _relative(a_R: np.ndarray, a_C: np.ndarray, b_R: np.ndarray, b_C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, T in mm) with ``X_b = R @ X_a + T`` for points in the frames of cameras a and b."""
    return b_R.T @ a_R, (b_R.T @ (a_C - b_C)) * 1000.0


def rig_calibration(rig: Rig) -> dict[str, np.ndarray]:
    """The ``calib.npy`` dict of MS^2 for a rig: ``K_*``, ``R_*R``/``T_*R`` (left -> right), ``R/T_nir2rgb``,
    ``R/T_nir2thr``; translations in millimetres, ``T_*`` of shape (3, 1).

    Example:
        >>> calib = rig_calibration(make_rig())
        >>> round(abs(float(calib["T_thrR"][0, 0])) * 1e-3, 4), round(float(calib["K_thrL"][0, 0]), 3)
        (0.3039, 387.787)
    """
    calib: dict[str, np.ndarray] = {}
    nir_R, nir_C = _rotation(1.5, 1.0), np.array(NIR_CENTER)
    for name, left_R, left_C, right_C, K in (
        ("thr", rig.thr_left.R, rig.thr_left.center, rig.thr_right.center, rig.thr_left.K),
        ("rgb", rig.rgb_left.R, rig.rgb_left.center, rig.rgb_right.center, rig.rgb_left.K),
        ("nir", nir_R, nir_C, nir_C + 0.30 * nir_R[:, 0], rig.rgb_left.K),
    ):
        R, T = _relative(left_R, left_C, left_R, right_C)
        calib[f"K_{name}L"] = K.copy()
        calib[f"K_{name}R"] = K.copy()
        calib[f"R_{name}R"] = R
        calib[f"T_{name}R"] = T.reshape(3, 1)
    for target, camera in (("rgb", rig.rgb_left), ("thr", rig.thr_left)):
        R, T = _relative(nir_R, nir_C, camera.R, camera.center)
        calib[f"R_nir2{target}"] = R
        calib[f"T_nir2{target}"] = T.reshape(3, 1)
    return calib


@dataclass(frozen=True)
class Scene:
    """One frame's world: the ground plane ``y = camera_height`` and ``N`` boxes standing on it.

    Boxes are ``[lo, hi]`` corners (metres, world frame); temperatures are raw thermal counts.
    """

    condition: str
    camera_height: float
    boxes_lo: np.ndarray  # (N, 3)
    boxes_hi: np.ndarray  # (N, 3)
    box_temperature: np.ndarray  # (N,) counts at the box's vertical middle
    box_gradient: np.ndarray  # (N,) counts from the box's top to its bottom
    box_side_offset: np.ndarray  # (N,) counts added on faces looking sideways (x normals)
    box_color: np.ndarray  # (N, 3) albedo in [0, 1]
    box_pattern: np.ndarray  # (N,) 0 plain, 1 windows, 2 stripes
    sky_temperature: float
    ground_temperature: float  # near the camera; it falls towards the sky's at grazing angles
    road_offset: float  # x of the road's centre line
    sun: np.ndarray  # (3,) unit vector towards the sun (world frame)
    texture_seed: int

    @property
    def num_boxes(self) -> int:
        return int(self.boxes_lo.shape[0])


def sample_scene(
    rng: np.random.Generator,
    condition: str,
    camera: Camera,
    *,
    num_boxes: tuple[int, int] = (2, 7),
    sky_temperature: float | None = None,
    ground_temperature: float | None = None,
) -> Scene:
    """Draw a random scene for ``condition`` seen by ``camera`` (boxes are placed inside its field of view)."""
    if condition not in CONDITIONS:
        raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")
    low, high = num_boxes
    if not 0 <= low <= high:
        raise ValueError(f"num_boxes must be (min, max) with 0 <= min <= max, got {num_boxes!r}")
    sky_t, ground_t = THERMAL_LEVELS[condition]
    sky_t = sky_t if sky_temperature is None else sky_temperature
    ground_t = ground_t if ground_temperature is None else ground_temperature
    height = float(rng.uniform(1.5, 1.9))
    n = int(rng.integers(low, high + 1))
    half_fov = (camera.size[1] / 2) / camera.K[0, 0]  # tan of the half horizontal field of view

    kind = rng.choice(3, size=n, p=[0.5, 0.25, 0.25])  # car, pedestrian, building
    dims = np.where(
        (kind == 0)[:, None],
        rng.uniform([1.6, 1.3, 3.6], [2.0, 1.8, 4.8], size=(n, 3)),
        np.where(
            (kind == 1)[:, None],
            rng.uniform([0.4, 1.5, 0.3], [0.7, 1.9, 0.6], size=(n, 3)),
            rng.uniform([3.0, 3.0, 3.0], [9.0, 9.0, 9.0], size=(n, 3)),
        ),
    )
    z_near = np.where(kind == 2, rng.uniform(15.0, 55.0, size=n), rng.uniform(4.0, 35.0, size=n))
    x_mid = rng.uniform(-0.9, 0.9, size=n) * half_fov * (z_near + dims[:, 2] / 2)
    lo = np.stack([x_mid - dims[:, 0] / 2, height - dims[:, 1], z_near], axis=-1)
    hi = np.stack([x_mid + dims[:, 0] / 2, np.full(n, height), z_near + dims[:, 2]], axis=-1)

    # Objects stay clearly apart from the ground in thermal (most warmer, some colder), so depth edges are visible.
    sign = np.where(rng.random(n) < 0.75, 1.0, -1.0)
    box_t = np.clip(ground_t + sign * rng.uniform(350.0, 1400.0, size=n), 3200.0, 6000.0)
    elevation, azimuth = np.deg2rad(rng.uniform(25, 60)), rng.uniform(-np.pi, np.pi)
    sun = np.array([np.cos(elevation) * np.sin(azimuth), -np.sin(elevation), np.cos(elevation) * np.cos(azimuth)])
    return Scene(
        condition=condition,
        camera_height=height,
        boxes_lo=lo,
        boxes_hi=hi,
        box_temperature=box_t,
        box_gradient=rng.uniform(-300.0, 300.0, size=n),
        box_side_offset=rng.uniform(-120.0, 120.0, size=n),
        box_color=rng.uniform(0.08, 0.9, size=(n, 3)),
        box_pattern=np.where(kind == 2, 1, rng.choice([0, 2], size=n, p=[0.7, 0.3])),
        sky_temperature=float(sky_t),
        ground_temperature=float(ground_t),
        road_offset=float(rng.uniform(-2.0, 2.0)),
        sun=sun,
        texture_seed=int(rng.integers(0, 2**31)),
    )


@dataclass(frozen=True)
class RayHits:
    """What each pixel of a camera sees: camera z ``depth`` (inf for sky), ``surface`` (-1 sky, 0 ground, k >= 1
    box k - 1), world ``points`` and unit ``normals`` (both (H, W, 3))."""

    depth: np.ndarray
    surface: np.ndarray
    points: np.ndarray
    normals: np.ndarray


def _screen_rect(camera: Camera, lo: np.ndarray, hi: np.ndarray) -> tuple[slice, slice] | None:
    """Pixel rectangle holding a box's projection (boxes are convex: the hull of the corners), or None if off
    screen; the whole image when a corner is behind the camera."""
    H, W = camera.size
    corners = np.stack(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij"), axis=-1).reshape(-1, 3)
    local = (corners - camera.center) @ camera.R  # world -> camera: R^T (X - C), row-wise
    if np.any(local[:, 2] <= 1e-3):
        return slice(0, H), slice(0, W)
    u = camera.K[0, 0] * local[:, 0] / local[:, 2] + camera.K[0, 2]
    v = camera.K[1, 1] * local[:, 1] / local[:, 2] + camera.K[1, 2]
    u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, W)
    v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, H)
    if u0 >= u1 or v0 >= v1:
        return None
    return slice(v0, v1), slice(u0, u1)


def cast_rays(scene: Scene, camera: Camera) -> RayHits:
    """Intersect every pixel's ray with the ground plane and the boxes (slab test), keeping the nearest hit."""
    d = camera.ray_directions()  # (H, W, 3), camera z = 1
    origin = camera.center
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(d[..., 1] > 1e-9, (scene.camera_height - origin[1]) / d[..., 1], np.inf)
    surface = np.where(np.isfinite(depth), 0, -1)
    normal_axis = np.full(depth.shape, 1)
    normal_sign = np.full(depth.shape, -1.0)  # the ground faces up (-y)
    inverse = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
    for k in range(scene.num_boxes):
        # Only the pixels of the box's screen rectangle can hit it: much less work than the whole image.
        rect = _screen_rect(camera, scene.boxes_lo[k], scene.boxes_hi[k])
        if rect is None:
            continue
        inv = inverse[rect]
        t1 = (scene.boxes_lo[k] - origin) * inv
        t2 = (scene.boxes_hi[k] - origin) * inv
        t_enter_axes = np.minimum(t1, t2)
        t_enter = t_enter_axes.max(axis=-1)
        t_exit = np.maximum(t1, t2).min(axis=-1)
        closer = (t_exit >= t_enter) & (t_enter > 1e-6) & (t_enter < depth[rect])
        axis = t_enter_axes.argmax(axis=-1)
        direction_on_axis = np.take_along_axis(d[rect], axis[..., None], axis=-1)[..., 0]
        depth[rect] = np.where(closer, t_enter, depth[rect])
        surface[rect] = np.where(closer, k + 1, surface[rect])
        normal_axis[rect] = np.where(closer, axis, normal_axis[rect])
        normal_sign[rect] = np.where(closer, -np.sign(direction_on_axis), normal_sign[rect])
    normals = np.zeros(depth.shape + (3,))
    np.put_along_axis(normals, normal_axis[..., None], normal_sign[..., None], axis=-1)
    finite = np.isfinite(depth)
    points = origin + np.where(finite, depth, 0.0)[..., None] * d
    return RayHits(depth=depth, surface=surface, points=points, normals=normals)


# Raw thermal counts by condition: (sky, ground near the camera), per-sequence jitter is added.
