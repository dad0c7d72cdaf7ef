"""The scene: a plaza in metres made of textured rectangles, its lamps, and plausible cameras.

World frame: x east, y north, z up, the ground at z = 0. Cameras follow COLMAP: `cam_from_world`
maps a world point X to R @ X + t in a frame with x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import textures

UP = np.array([0.0, 0.0, 1.0])


@dataclass
class Quad:
    """A textured rectangle: origin + a * u + b * v for 0 <= a <= size[0], 0 <= b <= size[1].

    Its normal u x v points to the side it is lit from. The texture's row 0 lies at b = size[1]
    and its columns run along u. `windows` are (a0, b0, a1, b1) rectangles in metres that glow
    at night with `window_colors` (linear RGB radiance).
    """

    name: str
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    size: tuple[float, float]
    mips: list[np.ndarray]
    texel: float
    windows: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    window_colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.u, self.v)

    def corners(self) -> np.ndarray:
        a, b = self.size
        return self.origin + np.array([[0, 0], [a, 0], [a, b], [0, b]]) @ np.stack([self.u, self.v])

    def describe(self) -> dict:
        return {
            "name": self.name,
            "origin": self.origin.tolist(),
            "u": self.u.tolist(),
            "v": self.v.tolist(),
            "size": list(self.size),
            "texture_size": list(self.mips[0].shape[:2]),
            "num_lit_windows": len(self.windows),
        }


@dataclass
class Scene:
    """Everything needed to render any view: geometry, textures, sun and street lamps."""

    quads: list[Quad]
    sun: np.ndarray  # unit vector towards the sun
    lamps: np.ndarray  # L x 3 lamp positions
    lamp_colors: np.ndarray  # L x 3 linear RGB intensity (at 1 m)
    plaza: tuple[float, float]  # half sizes of the walkable plaza in x and y
    obstacles: np.ndarray  # K x 5 boxes (cx, cy, half_x, half_y, yaw) cameras must stay out of
    seed: int
    conf: dict

    def describe(self) -> dict:
        return {
            "quads": [q.describe() for q in self.quads],
            "sun": self.sun.tolist(),
            "lamps": self.lamps.tolist(),
            "lamp_colors": self.lamp_colors.tolist(),
            "plaza_half_size": list(self.plaza),
        }


default_scene_conf = {
    "plaza_size": (30.0, 24.0),  # x, y extent of the open square, jittered by +-10%
    "buildings_per_side": (2, 4),
    "building_height": (8.0, 15.0),
    "texel": 0.02,  # metres per texel of façades and ground
    "num_pillars": 3,
    "num_kiosks": 2,
    "num_lamps": 6,
    "lit_window_fraction": 0.3,
    "texture_dir": None,  # optional folder of photos pasted as posters
}


def _rect(name, origin, u, v, size, texture, texel, windows=(), window_colors=()) -> Quad:
    return Quad(
        name=name,
        origin=np.asarray(origin, float),
        u=np.asarray(u, float),
        v=np.asarray(v, float),
        size=(float(size[0]), float(size[1])),
        mips=textures.mip_pyramid(texture),
        texel=texel,
        windows=np.asarray(windows, float).reshape(-1, 4),
        window_colors=np.asarray(window_colors, float).reshape(-1, 3),
    )


def _box_quads(name, centre, half, height, yaw, texel, rng, photos, top: bool) -> list[Quad]:
    """The four sides (normals outwards) and optionally the top of a box standing on the ground."""
    c, s = np.cos(yaw), np.sin(yaw)
    ex, ey = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    centre = np.array([centre[0], centre[1], 0.0])
    quads = []
    for k, (n, half_n, half_t) in enumerate(
        [
            (ex, half[0], half[1]),
            (ey, half[1], half[0]),
            (-ex, half[0], half[1]),
            (-ey, half[1], half[0]),
        ]
    ):
        u = np.cross(UP, n)  # so that u x up = n
        origin = centre + n * half_n - u * half_t
        tex = textures.panel(2 * half_t, height, texel, rng, photos)
        quads.append(_rect(f"{name}_side{k}", origin, u, UP, (2 * half_t, height), tex, texel))
    if top:
        origin = centre - ex * half[0] - ey * half[1] + UP * height
        tex = textures.panel(2 * half[0], 2 * half[1], texel, rng, ())
        quads.append(_rect(f"{name}_top", origin, ex, ey, (2 * half[0], 2 * half[1]), tex, texel))
    return quads


def build_scene(seed: int = 0, conf: dict | None = None) -> Scene:
    """Draw the plaza of `seed`: façades around it, pillars, kiosks, lamps; textures included."""
    conf = {**default_scene_conf, **(conf or {})}
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    photos = textures.load_photos(conf["texture_dir"])
    texel = conf["texel"]
    hx, hy = (s / 2 * rng.uniform(0.9, 1.1) for s in conf["plaza_size"])
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    quads: list[Quad] = []
    lit_colour = np.array([1.0, 0.75, 0.45])
    for side in range(4):
        p0, p1 = corners[side], corners[(side + 1) % 4]
        k = int(rng.integers(conf["buildings_per_side"][0], conf["buildings_per_side"][1] + 1))
        cuts = np.sort(rng.uniform(0.15, 0.85, size=k - 1))
        fractions = np.concatenate([[0.0], cuts, [1.0]])
        inward = np.array([-(p1 - p0)[1], (p1 - p0)[0]]) / np.linalg.norm(p1 - p0)
        offsets = np.concatenate([[0.0], rng.uniform(-0.8, 0.8, size=k - 1), [0.0]])
        points = p0 + fractions[:, None] * (p1 - p0) + offsets[:, None] * inward
        for i in range(k):
            a, b = points[i], points[i + 1]
            width = float(np.linalg.norm(b - a))
            height = rng.uniform(*conf["building_height"])
            u = np.array([*(b - a) / width, 0.0])
            if np.cross(u, UP)[:2] @ inward < 0:  # normal must face the plaza
                a, u = b, -u
            tex, windows = textures.facade(width, height, texel, rng, photos)
            lit = rng.random(len(windows)) < conf["lit_window_fraction"]
            colours = lit_colour * rng.uniform(0.3, 1.0, size=(int(lit.sum()), 1))
            quads.append(
                _rect(
                    f"facade{side}_{i}",
                    [*a, 0.0],
                    u,
                    UP,
                    (width, height),
                    tex,
                    texel,
                    np.asarray(windows).reshape(-1, 4)[lit],
                    colours,
                )
            )
    obstacles = []
    for kind, count in (("pillar", conf["num_pillars"]), ("kiosk", conf["num_kiosks"])):
        for i in range(count):
            if kind == "pillar":
                half, height = np.full(2, rng.uniform(0.3, 0.6)), rng.uniform(2.5, 4.0)
            else:
                half, height = rng.uniform([0.8, 0.6], [1.8, 1.2]), rng.uniform(1.2, 2.8)
            for _ in range(100):  # away from the walls, from each other and from the centre
                centre = rng.uniform([-hx + 4, -hy + 4], [hx - 4, hy - 4])
                clear = all(np.hypot(*(centre - o[:2])) > max(half) + o[2] + 3 for o in obstacles)
                if clear and np.hypot(*centre) > 3:
                    break
            yaw = rng.uniform(0, np.pi)
            obstacles.append([*centre, *half, yaw])
            quads += _box_quads(
                f"{kind}{i}", centre, half, height, yaw, texel, rng, photos, top=height < 2.2
            )
    ground = textures.pavement(2 * hx + 2, 2 * hy + 2, texel, rng)
    quads.append(
        _rect(
            "ground",
            [-hx - 1, -hy - 1, 0],
            [1, 0, 0],
            [0, 1, 0],
            (2 * hx + 2, 2 * hy + 2),
            ground,
            texel,
        )
    )
    azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(25), np.radians(55))
    sun = np.array(
        [
            np.cos(azimuth) * np.cos(elevation),
            np.sin(azimuth) * np.cos(elevation),
            np.sin(elevation),
        ]
    )
    n_lamps = conf["num_lamps"]
    angles = np.linspace(0, 2 * np.pi, n_lamps, endpoint=False) + rng.uniform(0, 2 * np.pi)
    radius = rng.uniform(0.55, 0.8, size=n_lamps)
    lamps = np.stack(
        [
            np.cos(angles) * hx * radius,
            np.sin(angles) * hy * radius,
            rng.uniform(3.5, 5.0, size=n_lamps),
        ],
        axis=1,
    )
    sodium, led = np.array([1.0, 0.55, 0.2]), np.array([0.85, 0.9, 1.0])
    is_led = rng.random(n_lamps) < 0.25
    lamp_colors = np.where(is_led[:, None], led, sodium) * rng.uniform(15, 30, size=(n_lamps, 1))
    return Scene(
        quads, sun, lamps, lamp_colors, (hx, hy), np.array(obstacles).reshape(-1, 5), seed, conf
    )


def look(position, yaw: float, pitch: float = 0.0, roll: float = 0.0):
    """cam_from_world (R, t) of a camera at `position` looking along yaw/pitch (radians)."""
    f = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    r = np.cross(f, UP)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    c, s = np.cos(roll), np.sin(roll)
    r, d = c * r + s * d, -s * r + c * d
    R = np.stack([r, d, f])
    return R, -R @ np.asarray(position, float)


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return -R.T @ t


def inside_obstacle(scene: Scene, xy: np.ndarray, margin: float = 0.5) -> bool:
    for cx, cy, half_x, half_y, yaw in scene.obstacles:
        d = xy - (cx, cy)
        local = (d[0] * np.cos(yaw) + d[1] * np.sin(yaw), -d[0] * np.sin(yaw) + d[1] * np.cos(yaw))
        if abs(local[0]) < half_x + margin and abs(local[1]) < half_y + margin:
            return True
    return False


def scene_path_poses(scene: Scene, n: int, rng: np.random.Generator) -> list[tuple]:
    """Database cameras in sequences: an outer loop along the façades looking across the plaza
    and an inner loop looking out at them, about 1-2 m apart, so that neighbours overlap."""
    hx, hy = scene.plaza
    n_outer = n // 2
    loops = [("outer", n_outer, 0.72, np.radians(110)), ("inner", n - n_outer, 0.35, 0.0)]
    poses = []
    for _, count, frac, turn in loops:
        phase = rng.uniform(0, 2 * np.pi)
        for k in range(count):
            theta = phase + 2 * np.pi * k / count
            pos = np.array([np.cos(theta) * hx * frac, np.sin(theta) * hy * frac])
            outward = np.arctan2(np.sin(theta) * hx, np.cos(theta) * hy)  # normal of the ellipse
            yaw = outward + turn + np.radians(25) * np.sin(3 * theta) + rng.normal(0, 0.1)
            poses.append((pos, yaw))
    return poses


def sample_camera_poses(
    scene: Scene,
    n: int,
    rng: np.random.Generator,
    *,
    near: list[tuple[np.ndarray, np.ndarray]] | None = None,
    offset: tuple[float, float] = (0.5, 2.5),
    max_angle: float = 12.0,
    check=None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """`n` plausible cameras (R, t) at eye height that see structure, not sky or a wall up close.

    Without `near`, positions are drawn anywhere on the plaza with any heading; with `near` (a
    list of (R, t)), each is a random reference pose moved by `offset` metres and turned by up to
    `max_angle` degrees. `check(R, t) -> bool` (by default a low-resolution depth test from the
    renderer) rejects bad views.
    """
    from .render import view_is_valid

    check = check or (lambda R, t: view_is_valid(scene, R, t))
    hx, hy = scene.plaza
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(200 * n):
        if len(poses) == n:
            return poses
        height = rng.uniform(1.45, 1.8)
        if near is None:
            xy = rng.uniform([-hx + 1.5, -hy + 1.5], [hx - 1.5, hy - 1.5])
            yaw, pitch = rng.uniform(-np.pi, np.pi), np.radians(rng.uniform(-5, 15))
            roll = np.radians(rng.normal(0, 1.5))
        else:
            R0, t0 = near[rng.integers(len(near))]
            c0 = camera_center(R0, t0)
            heading = rng.uniform(0, 2 * np.pi)
            xy = c0[:2] + rng.uniform(*offset) * np.array([np.cos(heading), np.sin(heading)])
            f0 = R0[2]
            turn = np.radians(max_angle)
            yaw = np.arctan2(f0[1], f0[0]) + rng.uniform(-turn, turn)
            pitch = np.arcsin(np.clip(f0[2], -1, 1)) + rng.uniform(-turn, turn) / 3
            roll = np.radians(rng.normal(0, 1.0))
        if abs(xy[0]) > hx - 1.0 or abs(xy[1]) > hy - 1.0 or inside_obstacle(scene, xy):
            continue
        R, t = look([*xy, height], yaw, pitch, roll)
        if check(R, t):
            poses.append((R, t))
    raise RuntimeError(f"Could only place {len(poses)} of {n} cameras in scene {scene.seed}.")
