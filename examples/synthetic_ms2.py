"""Write a synthetic dataset in exactly the MS^2 layout, with scenes whose depth can be learned.

Every frame is a small street scene ray-cast with numpy: a ground plane at the thermal camera's height (jittered per
frame) and a few axis-aligned boxes (cars, pedestrians, buildings) standing on it at random positions and sizes. The
same scene is rendered by four pinhole cameras laid out as the MS^2 rig:

- the thermal stereo pair (left = the world frame, right shifted by the 0.3039 m baseline, rectified), 16-bit PNGs of
  raw counts around 3000-6000: a smooth temperature per object with a vertical gradient, a face offset, a mild
  distance falloff, a faint surface texture (fixed in world coordinates, so the two views agree; its fine 0.2-0.25 m
  component is what stereo matching can lock onto) and sensor noise;
- the RGB stereo pair, a separate rig about 0.66 m and a few degrees away from the thermal one (so RGB is not
  pixel-aligned with thermal, as in MS^2), 8-bit PNGs: textured road, lane markings, grass, coloured boxes with
  windows or stripes, Lambertian sun light; ``night`` is dark and low-contrast (headlights only), ``rain`` overcast,
  hazy, streaked and blurred.

The ground truth is the exact z depth of the left thermal camera (``proj_depth/<seq>/thr/depth_filtered``, uint16
metres * 256), with lidar-like holes: sky, beyond ``max_depth``, and random dropout. The right thermal view is the
same scene seen from the right camera, so ``disparity = baseline * fx / depth`` holds between the views.

Splits: train 8 sequences (a day/night/rain mix), val 3 (one of each), test_day, test_night and test_rainy 3 each.
Everything is deterministic given ``seed`` (one generator per frame, so frames do not depend on each other).

Example:
    >>> import tempfile
    >>> info = write_synthetic_ms2(tempfile.mkdtemp(), thermal_size=(32, 80), rgb_size=(48, 152), frames_per_seq=2)
    >>> sorted(p.name for p in info.root.glob("*_list.txt"))
    ['test_day_list.txt', 'test_night_list.txt', 'test_rainy_list.txt', 'train_list.txt', 'val_list.txt']
    >>> len(info.splits["train"]), info.conditions[info.splits["test_night"][0]]
    (8, 'night')

Command line::

    python examples/synthetic_ms2.py OUT_DIR --thermal-size 128 320 --rgb-size 192 612 --frames-per-seq 10
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

__all__ = [
    "CONDITIONS",
    "SPLIT_CONDITIONS",
    "Camera",
    "RayHits",
    "Rig",
    "Scene",
    "SyntheticMS2",
    "cast_rays",
    "encode_depth",
    "main",
    "make_rig",
    "render_rgb",
    "render_thermal",
    "rig_calibration",
    "sample_scene",
    "write_synthetic_ms2",
]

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

# Raw thermal counts by condition: (sky, ground near the camera), per-sequence jitter is added.
THERMAL_LEVELS = {"day": (3100.0, 4600.0), "night": (2950.0, 4050.0), "rain": (3350.0, 4100.0)}
THERMAL_MAX_COUNT = 2**14 - 1


# --------------------------------------------------------------------------------------------------- cameras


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
    th, tw = _check_size(thermal_size, "thermal_size")
    rh, rw = _check_size(rgb_size, "rgb_size")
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


# --------------------------------------------------------------------------------------------------- scenes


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


# --------------------------------------------------------------------------------------------------- rendering


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """A fixed pseudo-random value in [0, 1) per integer lattice point (a splitmix-style integer hash)."""
    with np.errstate(over="ignore"):
        h = ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        h ^= iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F) + np.uint64(seed & 0xFFFFFFFF)
        h ^= h >> np.uint64(31)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(29)
    return (h >> np.uint64(11)).astype(np.float64) / float(2**53)


def _value_noise(x: np.ndarray, y: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth noise in [-1, 1] fixed in world coordinates (lattice spacing ``scale`` metres)."""
    gx, gy = x / scale, y / scale
    ix, iy = np.floor(gx), np.floor(gy)
    fx, fy = gx - ix, gy - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    v00, v10 = _hash01(ix, iy, seed), _hash01(ix + 1, iy, seed)
    v01, v11 = _hash01(ix, iy + 1, seed), _hash01(ix + 1, iy + 1, seed)
    top, bottom = v00 + (v10 - v00) * fx, v01 + (v11 - v01) * fx
    return 2.0 * (top + (bottom - top) * fy) - 1.0


def _face_coordinates(hits: RayHits) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) surface coordinates: (x, z) on horizontal faces, (x or z, y) on vertical ones."""
    p, n = hits.points, hits.normals
    horizontal = np.abs(n[..., 1]) > 0.5
    u = np.where(np.abs(n[..., 0]) > 0.5, p[..., 2], p[..., 0])
    v = np.where(horizontal, p[..., 2], p[..., 1])
    return u, v


def _per_box(values: np.ndarray, hits: RayHits) -> np.ndarray:
    """Gather a per-box property to the pixels that see a box (0 elsewhere)."""
    if values.shape[0] == 0:
        return np.zeros(hits.surface.shape + values.shape[1:])
    index = np.clip(hits.surface - 1, 0, None)
    gathered = values[index]
    mask = (hits.surface >= 1).reshape(hits.surface.shape + (1,) * (values.ndim - 1))
    return np.where(mask, gathered, 0.0)


def render_thermal(
    scene: Scene, camera: Camera, hits: RayHits, rng: np.random.Generator, *, noise: float = 12.0
) -> np.ndarray:
    """Raw thermal counts, ``(H, W)`` uint16: smooth per-object temperatures, a faint texture, sensor noise.

    The temperature is a function of the world point (plus a mild falloff with this camera's distance), so two
    cameras see the same values on the same surface; only the noise (``noise`` counts std and a column pattern)
    differs between views.
    """
    p = hits.points
    seed = scene.texture_seed
    sky, ground_near = scene.sky_temperature, scene.ground_temperature
    # Ground: apparent temperature falls towards the reflected sky at grazing angles (far away), plus a faint
    # world-fixed pattern (patches of sun, wet and dry asphalt; the 0.25 m one is grain that stereo can match:
    # without it a pure matching network reached only 0.19 val AbsRel against 0.13 with it, docs/ms2.md).
    z = np.where(np.isfinite(hits.depth), hits.depth, 0.0)
    ground = sky + (ground_near - sky) * (0.55 + 0.45 * np.exp(-z / 25.0))
    ground += (
        80.0 * _value_noise(p[..., 0], p[..., 2], 2.5, seed)
        + 35.0 * _value_noise(p[..., 0], p[..., 2], 0.7, seed + 1)
        + 60.0 * _value_noise(p[..., 0], p[..., 2], 0.25, seed + 3)
    )
    temperature = np.where(hits.surface == 0, ground, sky)
    if scene.num_boxes:
        box_top, box_bottom = _per_box(scene.boxes_lo[:, 1], hits), _per_box(scene.boxes_hi[:, 1], hits)
        rel = np.clip((p[..., 1] - box_top) / np.maximum(box_bottom - box_top, 1e-6), 0.0, 1.0) - 0.5
        u, v = _face_coordinates(hits)
        box = (
            _per_box(scene.box_temperature, hits)
            + _per_box(scene.box_gradient, hits) * rel
            + _per_box(scene.box_side_offset, hits) * (np.abs(hits.normals[..., 0]) > 0.5)
            + 20.0 * _value_noise(u, v, 0.5, seed + 2)
            + 50.0 * _value_noise(u, v, 0.2, seed + 4)
        )
        temperature = np.where(hits.surface >= 1, box, temperature)
    # Air between the camera and the surface pulls the reading towards an ambient level (stronger in rain).
    attenuation = 70.0 if scene.condition == "rain" else 250.0
    ambient = 0.5 * (sky + ground_near)
    visibility = np.exp(-z / attenuation)
    temperature = np.where(hits.surface >= 0, temperature * visibility + ambient * (1 - visibility), temperature)
    if noise > 0:
        temperature = temperature + rng.normal(0.0, noise, size=temperature.shape)
        temperature = temperature + rng.normal(0.0, noise / 3, size=(1, temperature.shape[1]))
    return np.clip(np.round(temperature), 0, THERMAL_MAX_COUNT).astype(np.uint16)


def _box_blur(image: np.ndarray, radius: int) -> np.ndarray:
    """Separable mean filter of width ``2 * radius + 1`` over the first two axes, edges replicated."""
    if radius <= 0:
        return image
    for axis in (0, 1):
        pad = [(0, 0)] * image.ndim
        pad[axis] = (radius + 1, radius)
        c = np.cumsum(np.pad(image, pad, mode="edge"), axis=axis)
        n = image.shape[axis]
        hi = np.take(c, np.arange(2 * radius + 1, 2 * radius + 1 + n), axis=axis)
        lo = np.take(c, np.arange(0, n), axis=axis)
        image = (hi - lo) / (2 * radius + 1)
    return image


def render_rgb(scene: Scene, camera: Camera, hits: RayHits, rng: np.random.Generator) -> np.ndarray:
    """An 8-bit colour image ``(H, W, 3)`` of the scene lit for its condition (day, night or rain)."""
    H, W = camera.size
    p, n = hits.points, hits.normals
    seed = scene.texture_seed + 100
    x_road = p[..., 0] - scene.road_offset
    fine = _value_noise(p[..., 0], p[..., 2], 0.25, seed)
    asphalt = 0.28 + 0.05 * fine + 0.03 * _value_noise(p[..., 0], p[..., 2], 1.5, seed + 1)
    lane = (np.abs(np.abs(x_road) - 1.75) < 0.08) & (np.mod(p[..., 2], 6.0) < 3.0)
    edge = np.abs(np.abs(x_road) - 4.8) < 0.1
    road = np.where(lane | edge, 0.85, asphalt)[..., None] * np.ones(3)
    grass = np.array([0.22, 0.42, 0.15]) * (1.0 + 0.25 * fine)[..., None]
    albedo = np.where((np.abs(x_road) < 5.2)[..., None], road, grass)
    if scene.num_boxes:
        u, v = _face_coordinates(hits)
        color = _per_box(scene.box_color, hits)
        pattern = _per_box(scene.box_pattern.astype(np.float64), hits)
        windows = (np.mod(u, 1.2) > 0.3) & (np.mod(u, 1.2) < 0.9) & (np.mod(v, 1.4) > 0.35) & (np.mod(v, 1.4) < 1.0)
        stripes = np.mod(v, 0.5) < 0.25
        darken = np.where((pattern == 1) & windows, 0.35, np.where((pattern == 2) & stripes, 0.7, 1.0))
        box = color * (darken * (1.0 + 0.08 * _value_noise(u, v, 0.3, seed + 2)))[..., None]
        albedo = np.where((hits.surface >= 1)[..., None], box, albedo)

    z = np.where(np.isfinite(hits.depth), hits.depth, 0.0)
    rows = (np.arange(H, dtype=np.float64) / max(H - 1, 1))[:, None, None]
    if scene.condition == "day":
        shade = 0.35 + 0.75 * np.clip(n @ scene.sun, 0.0, None)
        sky = (1 - rows) * np.array([0.30, 0.50, 0.88]) + rows * np.array([0.65, 0.78, 0.95])
        haze, haze_color, sigma = 300.0, np.array([0.75, 0.8, 0.9]), 1.0
    elif scene.condition == "rain":
        shade = 0.45 + 0.15 * np.clip(n @ scene.sun, 0.0, None)
        sky = np.broadcast_to(np.array([0.55, 0.57, 0.60]), (H, 1, 3))
        haze, haze_color, sigma = 45.0, np.array([0.55, 0.57, 0.60]), 2.0
        gray = albedo.mean(axis=-1, keepdims=True)
        albedo = 0.6 * albedo + 0.4 * gray
    else:  # night: headlights below the thermal camera and a little ambient light
        light = np.array([0.0, scene.camera_height - 0.7, 0.0])
        to_light = light - p
        distance = np.linalg.norm(to_light, axis=-1) + 1e-9
        to_light = to_light / distance[..., None]
        forward = np.array([0.0, 0.05, 1.0]) / np.linalg.norm([0.0, 0.05, 1.0])
        cos_beam = -(to_light @ forward)
        beam = np.clip((cos_beam - np.cos(np.deg2rad(35))) / (np.cos(np.deg2rad(15)) - np.cos(np.deg2rad(35))), 0, 1)
        lambert = np.clip(np.sum(n * to_light, axis=-1), 0.0, None)
        shade = 0.05 + 30.0 * beam * lambert / (distance**2 + 4.0)
        sky = np.broadcast_to(np.array([0.02, 0.02, 0.045]), (H, 1, 3))
        haze, haze_color, sigma = 1e9, np.zeros(3), 3.0
    lit = albedo * shade[..., None]
    fog = np.exp(-z / haze)[..., None]
    lit = lit * fog + haze_color * (1 - fog)
    image = np.where((hits.surface >= 0)[..., None], lit, np.broadcast_to(sky, (H, W, 3)))

    if scene.condition == "rain":
        streaks = np.zeros((H, W))
        count = max(1, int(0.003 * H * W))
        length = rng.uniform(0.04, 0.12, size=count) * H
        angle = np.deg2rad(rng.normal(80.0, 4.0, size=count))
        x0, y0 = rng.uniform(0, W, size=count), rng.uniform(-0.1 * H, H, size=count)
        steps = np.linspace(0.0, 1.0, max(2, int(0.12 * H)))
        xs = (x0[:, None] + np.cos(angle)[:, None] * length[:, None] * steps).round().astype(np.int64)
        ys = (y0[:, None] + np.sin(angle)[:, None] * length[:, None] * steps).round().astype(np.int64)
        inside = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
        np.add.at(streaks, (ys[inside], xs[inside]), 0.35)
        image = image + np.clip(streaks, 0, 0.6)[..., None]
        image = _box_blur(image, max(1, round(W / 300)))
    image = image + rng.normal(0.0, sigma / 255.0, size=image.shape)
    return np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)


def encode_depth(
    hits: RayHits, rng: np.random.Generator, *, max_depth: float = 80.0, dropout: float = 0.3
) -> np.ndarray:
    """The MS^2 ground-truth PNG content, ``(H, W)`` uint16 = round(depth * 256), 0 where there is no lidar return:
    sky, beyond ``max_depth``, and a random ``dropout`` fraction of the pixels."""
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout}")
    valid = (hits.surface >= 0) & (hits.depth < max_depth)
    valid &= rng.random(hits.depth.shape) >= dropout
    encoded = np.round(np.where(valid, hits.depth, 0.0) * 256.0)
    return np.clip(encoded, 0, 65535).astype(np.uint16)


# --------------------------------------------------------------------------------------------------- writer


@dataclass
class SyntheticMS2:
    """What ``write_synthetic_ms2`` wrote: the root, the sequences of each split, each sequence's condition and frame
    names, the rig, and every frame's ``Scene`` (keyed by ``(seq, frame)``) for tests and inspection."""

    root: Path
    splits: dict[str, list[str]]
    conditions: dict[str, str]
    frames: dict[str, list[str]]
    rig: Rig
    scenes: dict[tuple[str, str], Scene]


def _check_size(size: Sequence[int], name: str) -> tuple[int, int]:
    if len(size) != 2 or not all(isinstance(s, (int, np.integer)) and s > 0 for s in size):
        raise ValueError(f"{name} must be two positive ints (H, W), got {size!r}")
    return int(size[0]), int(size[1])


def _sequence_name(rng: np.random.Generator, number: int, condition: str) -> str:
    """``_YYYY-MM-DD-HH-MM-SS`` as MS^2; a different day per sequence keeps names unique, hours match the condition."""
    hour = int(rng.integers(20, 24)) if condition == "night" else int(rng.integers(9, 17))
    when = dt.datetime(2021, 8, 1) + dt.timedelta(
        days=number, hours=hour, minutes=int(rng.integers(60)), seconds=int(rng.integers(60))
    )
    return when.strftime("_%Y-%m-%d-%H-%M-%S")


def _save_png(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # compress_level 1: a few times faster than the default and only slightly larger files.
    Image.fromarray(array).save(path, compress_level=1)


def write_synthetic_ms2(
    root: str | os.PathLike[str],
    *,
    seed: int = 0,
    thermal_size: Sequence[int] = (256, 640),
    rgb_size: Sequence[int] = (384, 1224),
    frames_per_seq: int | Mapping[str, int] = 10,
    num_boxes: tuple[int, int] = (2, 7),
    thermal_noise: float = 12.0,
    depth_dropout: float = 0.3,
    max_depth: float = 80.0,
    depth_folder: str = "depth_filtered",
) -> SyntheticMS2:
    """Write a synthetic MS^2 tree under ``root`` (created if needed) and describe it.

    Args:
        root: output folder; existing files of the same names are overwritten.
        seed: everything written is a function of the seed and the arguments.
        thermal_size: ``(H, W)`` of the thermal images and the depth ground truth (MS^2: 256 x 640).
        rgb_size: ``(H, W)`` of the RGB images (MS^2: 384 x 1224).
        frames_per_seq: frames per sequence, one int or a dict by split name (splits left out get 10).
            The reader keeps every 3rd val frame and every 10th test frame by default.
        num_boxes: (min, max) boxes per frame.
        thermal_noise: std of the thermal sensor noise in counts (0 for noise-free images).
        depth_dropout: fraction of valid ground-truth pixels dropped at random (lidar sparsity).
        max_depth: ground truth beyond this depth (m) is missing, as a lidar's range.
        depth_folder: the ground-truth folder name under ``proj_depth/<seq>/thr/``.

    Returns:
        A ``SyntheticMS2`` with the root, splits, conditions, frame names, rig and scenes.
    """
    root = Path(root)
    thermal_size = _check_size(thermal_size, "thermal_size")
    rgb_size = _check_size(rgb_size, "rgb_size")
    if isinstance(frames_per_seq, Mapping):
        unknown = set(frames_per_seq) - set(SPLIT_CONDITIONS)
        if unknown:
            raise ValueError(f"frames_per_seq has unknown splits {sorted(unknown)}; splits: {tuple(SPLIT_CONDITIONS)}")
        counts = {split: int(frames_per_seq.get(split, 10)) for split in SPLIT_CONDITIONS}
    else:
        counts = {split: int(frames_per_seq) for split in SPLIT_CONDITIONS}
    if min(counts.values()) < 1:
        raise ValueError(f"frames_per_seq must be >= 1 for every split, got {counts}")
    if thermal_noise < 0:
        raise ValueError(f"thermal_noise must be >= 0, got {thermal_noise}")
    if not 0.0 <= depth_dropout < 1.0:
        raise ValueError(f"depth_dropout must be in [0, 1), got {depth_dropout}")
    if not max_depth > 0:
        raise ValueError(f"max_depth must be positive, got {max_depth}")
    if not (len(num_boxes) == 2 and 0 <= num_boxes[0] <= num_boxes[1]):
        raise ValueError(f"num_boxes must be (min, max) with 0 <= min <= max, got {num_boxes!r}")

    rig = make_rig(thermal_size, rgb_size)
    calib = rig_calibration(rig)
    names_rng = np.random.default_rng([seed, 7919])
    info = SyntheticMS2(root=root, splits={}, conditions={}, frames={}, rig=rig, scenes={})
    number = 0
    root.mkdir(parents=True, exist_ok=True)
    for split_index, (split, conditions) in enumerate(SPLIT_CONDITIONS.items()):
        info.splits[split] = []
        for seq_index, condition in enumerate(conditions):
            seq = _sequence_name(names_rng, number, condition)
            number += 1
            info.splits[split].append(seq)
            info.conditions[seq] = condition
            seq_rng = np.random.default_rng([seed, split_index, seq_index])
            sky_t, ground_t = THERMAL_LEVELS[condition]
            sky_t += float(seq_rng.uniform(-100, 100))
            ground_t += float(seq_rng.uniform(-250, 250))
            sync = root / "sync_data" / seq
            sync.mkdir(parents=True, exist_ok=True)
            np.save(sync / "calib.npy", np.array(calib, dtype=object), allow_pickle=True)
            frames = [f"{i:06d}" for i in range(counts[split])]
            info.frames[seq] = frames
            for frame_index, frame in enumerate(frames):
                rng = np.random.default_rng([seed, split_index, seq_index, frame_index])
                scene = sample_scene(
                    rng,
                    condition,
                    rig.thr_left,
                    num_boxes=num_boxes,
                    sky_temperature=sky_t,
                    ground_temperature=ground_t,
                )
                info.scenes[(seq, frame)] = scene
                left = cast_rays(scene, rig.thr_left)
                name = f"{frame}.png"
                _save_png(
                    sync / "thr" / "img_left" / name,
                    render_thermal(scene, rig.thr_left, left, rng, noise=thermal_noise),
                )
                right = cast_rays(scene, rig.thr_right)
                _save_png(
                    sync / "thr" / "img_right" / name,
                    render_thermal(scene, rig.thr_right, right, rng, noise=thermal_noise),
                )
                for side, camera in (("img_left", rig.rgb_left), ("img_right", rig.rgb_right)):
                    _save_png(sync / "rgb" / side / name, render_rgb(scene, camera, cast_rays(scene, camera), rng))
                depth = encode_depth(left, rng, max_depth=max_depth, dropout=depth_dropout)
                _save_png(root / "proj_depth" / seq / "thr" / depth_folder / name, depth)
        (root / f"{split}_list.txt").write_text("".join(f"{seq}\n" for seq in info.splits[split]), encoding="utf-8")
    return info


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: write a synthetic MS^2 tree and print what was written."""
    parser = argparse.ArgumentParser(description="Write a synthetic dataset in the MS^2 layout.")
    parser.add_argument("root", type=Path, help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--thermal-size", type=int, nargs=2, default=(256, 640), metavar=("H", "W"))
    parser.add_argument("--rgb-size", type=int, nargs=2, default=(384, 1224), metavar=("H", "W"))
    parser.add_argument("--frames-per-seq", type=int, default=10)
    parser.add_argument("--thermal-noise", type=float, default=12.0, help="sensor noise std, raw counts")
    parser.add_argument("--depth-dropout", type=float, default=0.3)
    args = parser.parse_args(argv)
    start = time.perf_counter()
    info = write_synthetic_ms2(
        args.root,
        seed=args.seed,
        thermal_size=tuple(args.thermal_size),
        rgb_size=tuple(args.rgb_size),
        frames_per_seq=args.frames_per_seq,
        thermal_noise=args.thermal_noise,
        depth_dropout=args.depth_dropout,
    )
    frames = sum(len(f) for f in info.frames.values())
    print(
        f"wrote {frames} frames in {len(info.frames)} sequences to {info.root} in {time.perf_counter() - start:.1f} s"
    )
    for split, seqs in info.splits.items():
        print(f"  {split:<11} {', '.join(f'{s} ({info.conditions[s]})' for s in seqs)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
