"""Exact ray casting of the scene's rectangles, day and night shading, and a camera sensor model.

Each pixel's ray (through the pixel centre, COLMAP's convention) is intersected with every
rectangle in closed form; the nearest hit gives the z-depth and the texture coordinates, and
the texture is sampled trilinearly from its mip pyramid at the level of the pixel's footprint.

Night is what makes Aachen's night queries hard, in order: street lamps (mostly sodium orange)
light the scene with an inverse-square falloff from the 3D hit point, so only pools around the
lamps are bright; some windows glow; the camera exposes short and amplifies, so the image has
shot and read noise; lamps glare; hand-held long exposures blur (motion or defocus); and the
result is a low-quality JPEG. `night_level` scales the darkness, noise and blur together.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .scene import Scene

default_render_conf = {
    "night_level": 1.0,
    "day_noise": 1.5,  # std of the day sensor noise, in 8-bit levels
    "day_jpeg_quality": 92,
    "night_jpeg_quality": 75,
    "night_exposure": 0.05,  # mean linear brightness the night auto-exposure aims at (level 1)
    "night_photons": 40.0,  # photo-electrons at full scale at level 1 (lower = noisier)
    "night_read_noise": 2.0,  # electrons
    "night_blur": (1.5, 5.0),  # motion blur length range in pixels at level 1
}


def intrinsics(width: int, height: int, focal: float) -> np.ndarray:
    return np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])


def cast(scene: Scene, K, R, t, width: int, height: int):
    """Nearest hit per pixel: quad index (-1 = sky), z-depth, and hit coordinates (a, b).

    Rays are d = R^T K^-1 (u, v, 1), so the ray parameter at the hit is the z-depth itself.
    """
    M = R.T @ np.linalg.inv(K)
    centre = -R.T @ t
    us = (np.arange(width, dtype=np.float32) + 0.5)[None]
    vs = (np.arange(height, dtype=np.float32) + 0.5)[:, None]

    def linear(w):  # w . d for every pixel, d linear in (u, v)
        c = (w @ M).astype(np.float32)
        return c[0] * us + (c[1] * vs + c[2])

    depth = np.full((height, width), np.inf, np.float32)
    index = np.full((height, width), -1, np.int16)
    coord_a = np.zeros((height, width), np.float32)
    coord_b = np.zeros((height, width), np.float32)
    for i, quad in enumerate(scene.quads):
        cam_corners = quad.corners() @ R.T + t
        if (cam_corners[:, 2] <= 1e-3).all():
            continue
        in_front = cam_corners[cam_corners[:, 2] > 1e-3]
        if (cam_corners[:, 2] > 1e-3).all():  # fully in front: cull if outside the image
            proj = in_front @ K.T
            px = proj[:, :2] / proj[:, 2:]
            if (px[:, 0] < 0).all() or (px[:, 0] > width).all():
                continue
            if (px[:, 1] < 0).all() or (px[:, 1] > height).all():
                continue
        nd = linear(quad.normal)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.float32(quad.normal @ (quad.origin - centre)) / nd
        rel = centre - quad.origin
        a = np.float32(quad.u @ rel) + z * linear(quad.u)
        b = np.float32(quad.v @ rel) + z * linear(quad.v)
        hit = (z > 1e-3) & (z < depth) & (a >= 0) & (a <= quad.size[0])
        hit &= (b >= 0) & (b <= quad.size[1])
        depth[hit] = z[hit]
        index[hit] = i
        coord_a[hit] = a[hit]
        coord_b[hit] = b[hit]
    return index, depth, coord_a, coord_b


def view_is_valid(scene: Scene, R, t, max_sky=0.3, min_depth=1.2, focal=550.0) -> bool:
    """A low-resolution look: little sky and no wall or pillar right in front of the lens."""
    w, h = 64, 48
    _, depth, _, _ = cast(scene, intrinsics(w, h, focal * w / 640), R, t, w, h)
    sky = ~np.isfinite(depth)
    return sky.mean() <= max_sky and np.percentile(depth[~sky], 5) >= min_depth


def _bilinear(texture: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h, w = texture.shape[:2]
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0 = np.clip(x0.astype(np.int64), 0, w - 1)
    y0 = np.clip(y0.astype(np.int64), 0, h - 1)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    flat = texture.reshape(-1, 3)
    top = flat[y0 * w + x0] * (1 - fx) + flat[y0 * w + x1] * fx
    bottom = flat[y1 * w + x0] * (1 - fx) + flat[y1 * w + x1] * fx
    return top * (1 - fy) + bottom * fy


def _sample(quad, a, b, level) -> np.ndarray:
    """Trilinear lookup: bilinear in the two mip levels around `level`, blended."""
    out = np.empty((len(a), 3), np.float32)
    last = len(quad.mips) - 1
    level = np.clip(level, 0, last)
    base = np.minimum(np.floor(level).astype(np.int64), max(last - 1, 0))
    frac = (level - base)[:, None]
    for lvl in np.unique(base):
        sel = base == lvl
        colours = []
        for mip in quad.mips[lvl : lvl + 2]:
            mh, mw = mip.shape[:2]
            x = a[sel] / quad.size[0] * mw - 0.5
            y = (1 - b[sel] / quad.size[1]) * mh - 0.5
            colours.append(_bilinear(mip, x, y))
        if len(colours) == 1:
            out[sel] = colours[0]
        else:
            out[sel] = colours[0] * (1 - frac[sel]) + colours[1] * frac[sel]
    return out


@dataclass
class Surface:
    """What a view sees: per-pixel hit quad (-1 = sky), z-depth, rays, and for the H pixels that
    hit geometry (flattened, in `hit` order) the texture coordinates, linear albedo and normals."""

    index: np.ndarray
    depth: np.ndarray
    rays: np.ndarray
    hit: np.ndarray
    coord_a: np.ndarray
    coord_b: np.ndarray
    albedo: np.ndarray
    normals: np.ndarray
    points: np.ndarray


def look_up(scene: Scene, K, R, t, width: int, height: int) -> Surface:
    """Cast the rays of a view and sample the textures at the hits."""
    index, depth, coord_a, coord_b = cast(scene, K, R, t, width, height)
    M = (R.T @ np.linalg.inv(K)).astype(np.float32)
    us, vs = np.meshgrid(np.arange(width, dtype=np.float32) + 0.5, np.arange(height) + 0.5)
    rays = np.stack([us, vs, np.ones_like(us)], -1) @ M.T
    hit = index >= 0
    hit_index, hit_rays, hit_depth = index[hit], rays[hit], depth[hit]
    coord_a, coord_b = coord_a[hit], coord_b[hit]
    albedo = np.zeros((len(hit_index), 3), np.float32)
    normals = np.zeros((len(hit_index), 3), np.float32)
    focal = np.sqrt(K[0, 0] * K[1, 1])
    for i, quad in enumerate(scene.quads):
        sel = hit_index == i
        if not sel.any():
            continue
        d = hit_rays[sel]
        norm = np.linalg.norm(d, axis=1)
        along = d @ quad.normal.astype(np.float32)
        footprint = hit_depth[sel] * norm / focal / np.sqrt(np.maximum(np.abs(along) / norm, 1e-3))
        level = np.log2(np.maximum(footprint / quad.texel, 1e-6))
        albedo[sel] = _sample(quad, coord_a[sel], coord_b[sel], level)
        normals[sel] = np.where(along[:, None] < 0, 1.0, -1.0) * quad.normal
    points = (-R.T @ t).astype(np.float32) + hit_rays * hit_depth[:, None]
    albedo = (albedo / 255) ** 2.2
    return Surface(index, depth, rays, hit, coord_a, coord_b, albedo, normals, points)


def _sky(rays, night: bool) -> np.ndarray:
    elevation = np.clip(rays[..., 2] / np.linalg.norm(rays, axis=-1), 0, 1)[..., None]
    if night:
        horizon, zenith = np.array([0.02, 0.015, 0.02]), np.array([0.002, 0.003, 0.008])
    else:
        horizon, zenith = np.array([0.75, 0.82, 0.9]), np.array([0.2, 0.4, 0.8])
    return (horizon + (zenith - horizon) * np.sqrt(elevation)).astype(np.float32)


def _compose(surface: Surface, radiance: np.ndarray, night: bool) -> np.ndarray:
    """The full H x W x 3 linear image: `radiance` at the hits, the sky elsewhere."""
    image = _sky(surface.rays, night)
    image[surface.hit] = radiance
    return image


def _to_srgb8(linear: np.ndarray) -> np.ndarray:
    return (np.clip(linear, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()


def _day(scene: Scene, conf: dict, surface: Surface, rng) -> np.ndarray:
    """Sun (direction jittered per image) + sky light, exposure and white balance jitter."""
    azimuth = rng.normal(0, np.radians(6))
    c, s = np.cos(azimuth), np.sin(azimuth)
    sun = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ scene.sun
    light = 0.45 + 0.9 * np.maximum(surface.normals @ sun.astype(np.float32), 0)[:, None]
    gain = rng.uniform(0.85, 1.15) * (1 + rng.normal(0, 0.03, size=3))
    linear = _compose(surface, surface.albedo * light, night=False) * gain.astype(np.float32)
    image = _to_srgb8(linear).astype(np.float32)
    image += rng.normal(0, conf["day_noise"], size=image.shape).astype(np.float32)
    return _jpeg(np.clip(image + 0.5, 0, 255).astype(np.uint8), conf["day_jpeg_quality"])


def _lamp_light(scene: Scene, surface: Surface) -> np.ndarray:
    """Irradiance at the hits: moonlight plus street lamps (shining down, inverse square)."""
    irradiance = np.full(surface.albedo.shape, 0.004, np.float32) * np.float32([0.6, 0.7, 1.0])
    for position, colour in zip(scene.lamps, scene.lamp_colors, strict=True):
        to_lamp = position.astype(np.float32) - surface.points
        dist2 = np.einsum("ij,ij->i", to_lamp, to_lamp)
        dist = np.sqrt(dist2 + 1e-6)
        cos = np.maximum(np.einsum("ij,ij->i", to_lamp, surface.normals), 0) / dist
        downward = np.maximum(to_lamp[:, 2], 0) / dist
        profile = 0.1 + 0.9 * downward**2
        irradiance += (cos * profile / (dist2 + 0.5))[:, None] * colour.astype(np.float32)
    return irradiance


def _window_glow(scene: Scene, surface: Surface, radiance: np.ndarray) -> None:
    """Lit windows replace the reflected light by their own (in place)."""
    hit_index = surface.index[surface.hit]
    for i, quad in enumerate(scene.quads):
        if len(quad.windows) == 0:
            continue
        sel = np.nonzero(hit_index == i)[0]
        a, b = surface.coord_a[sel][:, None], surface.coord_b[sel][:, None]
        w = quad.windows.T
        inside = (a >= w[0]) & (a <= w[2]) & (b >= w[1]) & (b <= w[3])
        lit = inside.any(1)
        glow = inside[lit].astype(np.float32) @ quad.window_colors.astype(np.float32)
        radiance[sel[lit]] = glow * (0.3 + surface.albedo[sel[lit]])


def _glare(scene: Scene, K, R, t, surface: Surface, linear: np.ndarray) -> None:
    """Halos around the lamps the camera sees directly (in place)."""
    height, width = surface.depth.shape
    for position, colour in zip(scene.lamps, scene.lamp_colors, strict=True):
        p = R @ position + t
        if p[2] <= 0.5:
            continue
        u, v = (K @ p)[:2] / p[2]
        sigma = 8.0 * K[0, 0] / 550 / max(p[2] / 5, 0.5)
        radius = int(12 * sigma)
        x0, x1 = max(int(u) - radius, 0), min(int(u) + radius, width)
        y0, y1 = max(int(v) - radius, 0), min(int(v) + radius, height)
        if x0 >= x1 or y0 >= y1:
            continue
        ui, vi = int(np.clip(u, 0, width - 1)), int(np.clip(v, 0, height - 1))
        if np.isfinite(surface.depth[vi, ui]) and surface.depth[vi, ui] < p[2] - 0.3:
            continue  # hidden behind something
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float32) + 0.5
        r2 = ((xs - u) ** 2 + (ys - v) ** 2) / sigma**2
        halo = np.exp(-r2) * 4 + 0.3 / (1 + r2)
        linear[y0:y1, x0:x1] += halo[..., None] * (colour / colour.max()).astype(np.float32)


def _night(scene: Scene, conf: dict, K, R, t, surface: Surface, rng) -> np.ndarray:
    """Lamps, glowing windows, glare; auto-exposure, blur, shot and read noise, JPEG."""
    level = max(conf["night_level"], 1e-3)
    radiance = surface.albedo * _lamp_light(scene, surface)
    _window_glow(scene, surface, radiance)
    linear = _compose(surface, radiance, night=True)
    _glare(scene, K, R, t, surface, linear)
    exposure = conf["night_exposure"] / level / max(float(linear.mean()), 1e-6)
    linear = _blur(linear * np.float32(exposure * rng.uniform(0.8, 1.2)), level, conf, rng)
    photons = conf["night_photons"] / level
    electrons = np.clip(linear, 0, 4) * photons
    noise = np.sqrt(electrons + conf["night_read_noise"] ** 2)
    electrons += noise * rng.standard_normal(electrons.shape, dtype=np.float32)
    return _jpeg(_to_srgb8(electrons / photons), conf["night_jpeg_quality"])


def _blur(linear, level, conf, rng) -> np.ndarray:
    """Hand-held motion blur (a line kernel) or defocus (a Gaussian), one per image."""
    if level <= 0:
        return linear
    if rng.random() < 0.6:
        length = rng.uniform(*conf["night_blur"]) * level
        size = int(np.ceil(length)) | 1
        kernel = np.zeros((size, size), np.float32)
        angle = rng.uniform(0, np.pi)
        c = (size - 1) / 2
        d = np.array([np.cos(angle), np.sin(angle)]) * (length - 1) / 2
        cv2.line(
            kernel,
            (round(c - d[0]), round(c - d[1])),
            (round(c + d[0]), round(c + d[1])),
            1.0,
            1,
            cv2.LINE_AA,
        )
        kernel /= kernel.sum()
        return cv2.filter2D(linear, -1, kernel, borderType=cv2.BORDER_REFLECT)
    sigma = rng.uniform(0.5, 1.2) * level
    return cv2.GaussianBlur(linear, (0, 0), sigma)


def render_view(
    scene: Scene,
    K: np.ndarray,
    cam_from_world: tuple[np.ndarray, np.ndarray],
    width: int,
    height: int,
    night: bool = False,
    rng: np.random.Generator | None = None,
    conf: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one view: an sRGB uint8 H x W x 3 image and its float32 z-depth (0 = sky)."""
    conf = {**default_render_conf, **(conf or {})}
    rng = np.random.default_rng(0) if rng is None else rng
    R, t = (np.asarray(x, float) for x in cam_from_world)
    K = np.asarray(K, float)
    surface = look_up(scene, K, R, t, width, height)
    if night:
        image = _night(scene, conf, K, R, t, surface, rng)
    else:
        image = _day(scene, conf, surface, rng)
    return image, np.where(np.isfinite(surface.depth), surface.depth, 0).astype(np.float32)
