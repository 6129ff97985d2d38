"""The synthetic MS^2 world's images: raw thermal counts, RGB by day / night / rain, and depth PNGs."""

from __future__ import annotations

import numpy as np

from rgbhs.synthetic.scene import Camera, RayHits, Scene

THERMAL_MAX_COUNT = 2**14 - 1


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
