"""Procedural textures that give SIFT something real to hold on to.

Every texture is an sRGB uint8 image with row 0 at the top of the surface, drawn at a fixed texel
size (metres per texel), and comes with a mip pyramid so that distant surfaces are sampled without
aliasing (aliased texture makes keypoints flicker between views). Façades are the main source of
features: bricks or plaster with multi-scale noise, window grids with frames and curtains, shop
signs with text, posters and stains, so that no two metres of wall look alike.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

WORDS = (
    "CAFE",
    "BAKERY",
    "APOTHEKE",
    "HOTEL",
    "PIZZA",
    "BOOKS",
    "BAR",
    "KEBAB",
    "OPTIK",
    "BANK",
    "POST",
    "FLOWERS",
    "SHOES",
    "DOM",
    "MARKT",
    "KINO",
    "TABAK",
    "METZGEREI",
    "BISTRO",
    "SALON",
    "MUSEUM",
    "GALERIE",
    "SUSHI",
    "GELATO",
    "TAXI",
    "HOSTEL",
    "PHOTO",
    "MODE",
    "RATHAUS",
    "BIER",
)
FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def fbm(shape: tuple[int, int], rng: np.random.Generator, min_cell: int = 2, gain=0.6):
    """Multi-scale value noise in about [-1, 1]: octaves from `min_cell` texels to the full size."""
    h, w = shape
    out = np.zeros((h, w), np.float32)
    cell, amp, total = max(min(h, w), 2), 1.0, 0.0
    while cell >= min_cell:
        grid = rng.standard_normal((h // cell + 2, w // cell + 2)).astype(np.float32)
        up = cv2.resize(grid, ((w // cell + 2) * cell, (h // cell + 2) * cell), cv2.INTER_CUBIC)
        out += amp * up[:h, :w]
        total += amp
        cell //= 2
        amp *= gain
    return out / max(total, 1.0)


def _colour(rng: np.random.Generator, sat=(0.1, 0.5), val=(0.45, 0.9), hue=None) -> np.ndarray:
    """A random colour (RGB float in [0, 1]) from an HSV range."""
    h = rng.uniform(0, 180) if hue is None else hue
    hsv = np.uint8([[[h, rng.uniform(*sat) * 255, rng.uniform(*val) * 255]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255


def _to_px(metres: float, texel: float) -> int:
    return int(round(metres / texel))


def _fill(img: np.ndarray, x0: int, y0: int, x1: int, y1: int, colour) -> None:
    img[max(y0, 0) : max(y1, 0), max(x0, 0) : max(x1, 0)] = colour


def _text(img, text: str, box: tuple[int, int, int, int], colour, rng) -> None:
    """Write `text` centred in `box` (x0, y0, x1, y1), as large as fits."""
    x0, y0, x1, y1 = box
    font = FONTS[rng.integers(len(FONTS))]
    thickness = int(rng.integers(1, 4))
    (tw, th), _ = cv2.getTextSize(text, font, 1.0, thickness)
    scale = min((x1 - x0) * 0.9 / tw, (y1 - y0) * 0.75 / th)
    if scale <= 0.05:
        return
    thickness = max(1, int(round(thickness * scale)))
    (tw, th), _ = cv2.getTextSize(text, font, scale, thickness)
    org = (int((x1 - x0 - tw) / 2), int((y1 - y0 + th) / 2))
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)  # putText draws on 8-bit images only
    cv2.putText(mask, text, org, font, scale, 255, thickness, cv2.LINE_AA)
    alpha = (mask.astype(np.float32) / 255)[..., None]
    region = img[y0:y1, x0:x1]
    region[:] = region * (1 - alpha[: region.shape[0], : region.shape[1]]) + alpha[
        : region.shape[0], : region.shape[1]
    ] * np.asarray(colour, np.float32)


def _random_text(rng: np.random.Generator) -> str:
    word = WORDS[rng.integers(len(WORDS))]
    if rng.random() < 0.4:
        word += f" {rng.integers(1, 99)}"
    return word


def _sign(img, box, rng) -> None:
    """A shop sign: a coloured board with a border and a word."""
    x0, y0, x1, y1 = box
    bg = _colour(rng, sat=(0.4, 1.0), val=(0.2, 0.95))
    _fill(img, x0, y0, x1, y1, bg)
    cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), tuple(float(c) for c in 1 - bg), 2)
    fg = np.where(bg.mean() > 0.5, 0.05, 0.95) * np.ones(3, np.float32)
    if rng.random() < 0.5:
        fg = _colour(rng, sat=(0.6, 1.0), val=(0.0, 0.3) if bg.mean() > 0.5 else (0.8, 1.0))
    _text(img, _random_text(rng), box, fg, rng)


def _poster(img, box, rng, photos: list[np.ndarray]) -> None:
    """A poster: a photo from the user's folder, or shapes, stripes and a headline."""
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    if w < 4 or h < 4:
        return
    if photos and rng.random() < 0.7:
        photo = photos[rng.integers(len(photos))]
        img[y0:y1, x0:x1] = cv2.resize(photo, (w, h), interpolation=cv2.INTER_AREA)
        return
    patch = np.empty((h, w, 3), np.float32)
    patch[:] = _colour(rng, sat=(0.0, 0.8), val=(0.6, 1.0))
    for _ in range(int(rng.integers(3, 8))):
        c = tuple(float(v) for v in _colour(rng, sat=(0.5, 1.0), val=(0.1, 1.0)))
        centre = (int(rng.integers(w)), int(rng.integers(h)))
        kind = rng.integers(3)
        if kind == 0:
            axes = (int(rng.integers(2, w // 2 + 3)), int(rng.integers(2, h // 2 + 3)))
            angle = float(rng.uniform(0, 180))
            cv2.ellipse(patch, centre, axes, angle, 0, 360, c, -1, cv2.LINE_AA)
        elif kind == 1:
            pts = rng.integers(0, [w, h], size=(int(rng.integers(3, 6)), 2)).astype(np.int32)
            cv2.fillPoly(patch, [pts], c, cv2.LINE_AA)
        else:
            end = (int(rng.integers(w)), int(rng.integers(h)))
            cv2.line(patch, centre, end, c, int(rng.integers(1, max(2, w // 10))), cv2.LINE_AA)
    _text(patch, _random_text(rng), (0, 0, w, max(h // 4, 2)), (0.05, 0.05, 0.05), rng)
    img[y0:y1, x0:x1] = patch


def _material(h: int, w: int, texel: float, rng: np.random.Generator) -> np.ndarray:
    """Wall material: bricks, stone blocks or plaster, with colour and multi-scale noise."""
    base = _colour(rng, sat=(0.05, 0.55), val=(0.45, 0.9), hue=rng.uniform(0, 35))
    kind = rng.choice(["brick", "stone", "plaster"])
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32) * texel
    img = np.empty((h, w, 3), np.float32)
    img[:] = base
    if kind in ("brick", "stone"):
        bw, bh = (0.3, 0.1) if kind == "brick" else (rng.uniform(0.5, 0.9), rng.uniform(0.25, 0.4))
        row = np.floor(ys / bh).astype(np.int64)
        shift = (row % 2) * 0.5 * bw + (row * 0.37 % 1.0) * (kind == "stone") * bw
        col = np.floor((xs + shift) / bw).astype(np.int64)
        jitter = rng.normal(0, 0.12 if kind == "brick" else 0.07, size=(4096, 3)).astype(np.float32)
        img *= 1 + jitter[(row * 131 + col * 71) % 4096]
        mortar = 1.5 * texel
        joint = ((ys % bh) < mortar) | (((xs + shift) % bw) < mortar)
        img[joint] = img[joint] * 0.55 + 0.35
    img *= (1 + (0.35 if kind == "plaster" else 0.25) * fbm((h, w), rng, min_cell=2))[..., None]
    stains = np.clip(fbm((h, w), rng, min_cell=16) * 2.5, -1, 1)
    img *= (1 - 0.15 * np.abs(stains))[..., None]
    _blotches(img, texel, rng, per_m2=3.0 if kind == "plaster" else 0.8)
    return img


def _blotches(img: np.ndarray, texel: float, rng: np.random.Generator, per_m2: float) -> None:
    """Sparse flakes, patches and marks of 3-20 cm: blobs at every scale that SIFT can hold on
    to, scattered at random so that plain plaster is not a featureless (or repetitive) wall."""
    h, w = img.shape[:2]
    for _ in range(int(per_m2 * h * w * texel**2)):
        centre = (int(rng.integers(w)), int(rng.integers(h)))
        axes = tuple(max(int(rng.uniform(0.015, 0.1) / texel), 1) for _ in range(2))
        tone = img[centre[1], centre[0]] * rng.uniform(0.55, 1.35)
        if rng.random() < 0.05:
            tone = _colour(rng, sat=(0.3, 0.9), val=(0.2, 0.9))
        colour = tuple(float(c) for c in tone)
        cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)


def facade(width: float, height: float, texel: float, rng, photos=()) -> tuple[np.ndarray, list]:
    """A building façade: material, cornices per floor, windows, a shop ground floor.

    Returns the sRGB uint8 texture and the windows as (a0, b0, a1, b1) rectangles in metres
    (a along the width, b up from the ground), which may be lit at night.
    """
    h, w = _to_px(height, texel), _to_px(width, texel)
    img = _material(h, w, texel, rng)
    floor_h = rng.uniform(2.8, 3.6)
    ground_h = rng.uniform(3.2, 4.2)
    spacing = rng.uniform(1.8, 3.2)
    win_w = rng.uniform(0.7, min(1.5, spacing - 0.5))
    win_h = rng.uniform(1.1, min(1.9, floor_h - 0.8))
    frame_col = _colour(rng, sat=(0.0, 0.4), val=(0.1, 1.0))
    mullions = rng.random() < 0.6
    windows = []
    n_cols = int((width - 0.6) // spacing)
    margin = (width - n_cols * spacing) / 2
    b = ground_h
    while b + floor_h <= height + 0.3:
        # cornice: a light band with a dark shadow line under it
        y_top = h - _to_px(b, texel)
        _fill(img, 0, y_top - _to_px(0.12, texel), w, y_top, img[max(y_top - 1, 0), :w] * 1.25)
        _fill(img, 0, y_top, w, y_top + _to_px(0.05, texel), 0.15)
        sill = b + rng.uniform(0.7, 0.9)
        for i in range(n_cols):
            if rng.random() < 0.08:
                continue  # a blind spot in the grid breaks the repetition
            a0 = margin + i * spacing + (spacing - win_w) / 2
            if sill + win_h > height - 0.2:
                continue
            windows.append((a0, sill, a0 + win_w, sill + win_h))
            _window(img, (a0, sill, a0 + win_w, sill + win_h), texel, frame_col, mullions, rng)
        b += floor_h
    _ground_floor(img, width, ground_h, texel, rng, photos)
    # dirt towards the ground, vertical drain pipes
    n_dirt = _to_px(min(1.0, height), texel)
    img[h - n_dirt :] *= np.linspace(1.0, 0.8, n_dirt, dtype=np.float32)[:, None, None]
    for _ in range(int(rng.integers(0, 3))):
        x = int(rng.integers(w))
        _fill(img, x, 0, x + _to_px(0.1, texel), h, _colour(rng, sat=(0, 0.2), val=(0.2, 0.6)))
    return to_uint8(img), windows


def _window(img, rect, texel, frame_col, mullions, rng) -> None:
    h = img.shape[0]
    a0, b0, a1, b1 = rect
    x0, x1 = _to_px(a0, texel), _to_px(a1, texel)
    y0, y1 = h - _to_px(b1, texel), h - _to_px(b0, texel)
    f = max(_to_px(0.07, texel), 1)
    _fill(img, x0 - f, y0 - f, x1 + f, y1 + f, frame_col)
    _fill(img, x0 - 2 * f, y1 + f, x1 + 2 * f, y1 + 3 * f, frame_col * 0.8)  # sill
    gh, gw = y1 - y0, x1 - x0
    glass = np.empty((gh, gw, 3), np.float32)
    sky = _colour(rng, sat=(0.1, 0.5), val=(0.15, 0.55), hue=rng.uniform(95, 120))
    glass[:] = sky * np.linspace(1.3, 0.6, gh, dtype=np.float32)[:, None, None]
    if rng.random() < 0.5:  # curtains, each window its own colour
        cw = int(gw * rng.uniform(0.2, 0.5))
        curtain = _colour(rng, sat=(0.1, 0.8), val=(0.4, 0.95))
        glass[:, :cw] = curtain
        if rng.random() < 0.5:
            glass[:, gw - cw :] = curtain
    if rng.random() < 0.3:  # a plant or object behind the glass
        cv2.circle(
            glass,
            (int(rng.integers(gw)), gh),
            int(gh * rng.uniform(0.2, 0.4)),
            tuple(float(c) for c in _colour(rng, val=(0.1, 0.5))),
            -1,
            cv2.LINE_AA,
        )
    img[y0:y1, x0:x1] = glass
    if mullions:
        m = max(f // 2, 1)
        _fill(img, (x0 + x1) // 2 - m, y0, (x0 + x1) // 2 + m, y1, frame_col)
        ym = y0 + int(gh * 0.35)
        _fill(img, x0, ym - m, x1, ym + m, frame_col)


def _ground_floor(img, width, ground_h, texel, rng, photos) -> None:
    """Shops, doors, signs with text and posters along the bottom storey."""
    h, w = img.shape[:2]
    a = rng.uniform(0.2, 1.0)
    while a < width - 1.0:
        kind = rng.choice(["shop", "door", "posters", "wall"], p=[0.45, 0.2, 0.2, 0.15])
        seg = min(rng.uniform(1.5, 5.0), width - a)
        x0, x1 = _to_px(a, texel), _to_px(a + seg, texel)
        if kind == "shop":
            top = h - _to_px(ground_h - 0.3, texel)
            sign_bottom = top + _to_px(rng.uniform(0.4, 0.7), texel)
            _sign(img, (x0, top, x1, sign_bottom), rng)
            gy = sign_bottom + _to_px(0.15, texel)
            glass = _colour(rng, sat=(0.1, 0.4), val=(0.1, 0.4), hue=rng.uniform(90, 120))
            _fill(img, x0 + 2, gy, x1 - 2, h - _to_px(0.4, texel), glass)
            for _ in range(int(rng.integers(1, 4))):  # goods and stickers behind the glass
                px = int(rng.integers(x0 + 2, max(x1 - 12, x0 + 3)))
                py = int(rng.integers(gy, max(h - _to_px(1.0, texel), gy + 1)))
                s = _to_px(rng.uniform(0.2, 0.6), texel)
                _poster(img, (px, py, min(px + s, x1 - 2), min(py + s, h)), rng, photos)
        elif kind == "door":
            dw = min(_to_px(rng.uniform(1.0, 1.6), texel), x1 - x0)
            top = h - _to_px(rng.uniform(2.1, 2.6), texel)
            _fill(img, x0, top, x0 + dw, h, _colour(rng, sat=(0.2, 0.7), val=(0.1, 0.45)))
            cv2.rectangle(
                img, (x0, top), (x0 + dw, h), (0.9, 0.9, 0.85), max(_to_px(0.05, texel), 1)
            )
            _sign(img, (x0 + dw // 4, top - _to_px(0.3, texel), x0 + 3 * dw // 4, top), rng)
        elif kind == "posters":
            px = x0
            while px < x1 - 10:
                pw = _to_px(rng.uniform(0.5, 1.2), texel)
                top = h - _to_px(rng.uniform(1.6, 2.4), texel)
                bottom = h - _to_px(rng.uniform(0.5, 0.9), texel)
                _poster(img, (px, top, min(px + pw, x1), bottom), rng, photos)
                px += pw + _to_px(rng.uniform(0.05, 0.4), texel)
        a += seg + rng.uniform(0.2, 1.0)


def panel(width: float, height: float, texel: float, rng, photos=()) -> np.ndarray:
    """Side of a kiosk, pillar or wall: material covered with posters, signs and graffiti."""
    h, w = max(_to_px(height, texel), 2), max(_to_px(width, texel), 2)
    img = _material(h, w, texel, rng)
    for _ in range(int(rng.integers(1, 4))):
        pw, ph = int(w * rng.uniform(0.3, 0.9)), int(h * rng.uniform(0.2, 0.6))
        x0, y0 = int(rng.integers(0, max(w - pw, 1))), int(rng.integers(0, max(h - ph, 1)))
        if rng.random() < 0.3:
            _sign(img, (x0, y0, x0 + pw, y0 + max(ph // 3, 3)), rng)
        else:
            _poster(img, (x0, y0, x0 + pw, y0 + ph), rng, photos)
    return to_uint8(img)


def pavement(width: float, depth: float, texel: float, rng) -> np.ndarray:
    """Ground: paving stones with joints and per-stone colour, markings, manholes and stains."""
    h, w = _to_px(depth, texel), _to_px(width, texel)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32) * texel
    size = rng.uniform(0.35, 0.6)
    row = np.floor(ys / size).astype(np.int64)
    shift = (row % 2) * size * 0.5
    col = np.floor((xs + shift) / size).astype(np.int64)
    base = _colour(rng, sat=(0.0, 0.25), val=(0.45, 0.7), hue=rng.uniform(10, 30))
    jitter = rng.normal(0, 0.1, size=(8192, 1)).astype(np.float32)
    img = base * (1 + jitter[(row * 7919 + col * 104729) % 8192])
    img = img * (1 + 0.2 * fbm((h, w), rng, min_cell=2))[..., None]
    joint = ((ys % size) < 1.5 * texel) | (((xs + shift) % size) < 1.5 * texel)
    img[joint] *= 0.5
    img *= (1 - 0.2 * np.abs(np.clip(fbm((h, w), rng, min_cell=32) * 2, -1, 1)))[..., None]
    for _ in range(int(rng.integers(6, 12))):  # manholes, painted marks, patches
        cx, cy = int(rng.integers(w)), int(rng.integers(h))
        kind = rng.integers(3)
        c = tuple(float(v) for v in _colour(rng, sat=(0.0, 0.9), val=(0.2, 0.95)))
        if kind == 0:
            r = _to_px(rng.uniform(0.3, 0.5), texel)
            cv2.circle(img, (cx, cy), r, (0.2, 0.2, 0.22), -1, cv2.LINE_AA)
            for k in range(1, 4):
                cv2.circle(img, (cx, cy), r * k // 4, (0.35, 0.35, 0.35), 2, cv2.LINE_AA)
        elif kind == 1:
            end = (cx + _to_px(rng.uniform(-3, 3), texel), cy + _to_px(rng.uniform(-3, 3), texel))
            cv2.line(img, (cx, cy), end, c, _to_px(rng.uniform(0.08, 0.2), texel), cv2.LINE_AA)
        else:
            axes = (_to_px(rng.uniform(0.3, 1.5), texel), _to_px(rng.uniform(0.3, 1.5), texel))
            cv2.ellipse(
                img,
                (cx, cy),
                axes,
                float(rng.uniform(0, 180)),
                0,
                360,
                tuple(v * 0.5 for v in c),
                -1,
                cv2.LINE_AA,
            )
    return to_uint8(img)


def to_uint8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def mip_pyramid(texture: np.ndarray) -> list[np.ndarray]:
    """Box-filtered halvings down to a few texels, level 0 being the texture itself."""
    levels = [texture]
    while min(levels[-1].shape[:2]) > 4:
        h, w = levels[-1].shape[:2]
        levels.append(cv2.resize(levels[-1], (max(w // 2, 1), max(h // 2, 1)), cv2.INTER_AREA))
    return levels


def load_photos(texture_dir: str | Path | None, max_photos: int = 32) -> list[np.ndarray]:
    """RGB float photos from a user's folder, in sorted order, for posters and billboards."""
    if texture_dir is None:
        return []
    texture_dir = Path(texture_dir)
    if not texture_dir.is_dir():
        raise FileNotFoundError(f"Texture folder {texture_dir} does not exist.")
    paths = sorted(p for p in texture_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise ValueError(f"Texture folder {texture_dir} holds no images ({IMAGE_SUFFIXES}).")
    photos = []
    for path in paths[:max_photos]:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"Cannot read texture image {path}.")
        scale = 512 / max(bgr.shape[:2])
        if scale < 1:
            bgr = cv2.resize(bgr, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        photos.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255)
    return photos
