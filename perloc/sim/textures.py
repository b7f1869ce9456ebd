"""Procedural textures for the synthetic city, drawn with OpenCV from a seed.

Rich in corners and blobs on purpose, so that local features find hundreds of
stable keypoints per view: window grids with frames and curtains, doors,
brick and stone, shop signs with text, logos, road and sidewalk materials.
"""

from __future__ import annotations

import cv2
import numpy as np

SIZE = 256  # pixels per texture side

FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX,
         cv2.FONT_HERSHEY_COMPLEX)
WORDS = ("CAFE", "BAKERY", "HOTEL", "PHARMACY", "BOOKS", "BAR", "MARKET", "BANK", "SHOES",
         "PIZZA", "FLOWERS", "OPTIC", "SALON", "TAXI", "KIOSK", "DELI", "GALLERY", "MUSIC")


def _noise(rng: np.random.Generator, size: int, scale: int, amp: float) -> np.ndarray:
    small = rng.normal(0, 1, (max(2, size // scale), max(2, size // scale))).astype(np.float32)
    return cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC) * amp


def _base(rng: np.random.Generator, colour: np.ndarray, grain: float = 10) -> np.ndarray:
    img = np.empty((SIZE, SIZE, 3), np.float32)
    img[:] = colour
    img += _noise(rng, SIZE, 8, grain)[..., None]
    img += rng.normal(0, grain / 3, (SIZE, SIZE, 1))
    return _finish(img)


def _finish(img: np.ndarray) -> np.ndarray:
    return np.clip(img, 0, 255).astype(np.uint8)


def _wall_material(rng: np.random.Generator,
                   size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A building's wall: plaster, brick, stone blocks or panels, with weathering.

    Returns the image (float32) and the wall colour.
    """
    h, w = size
    wall = rng.uniform(90, 220, 3)
    wall = 0.5 * wall + 0.5 * wall.mean()  # real walls are muted
    img = np.empty((h, w, 3), np.float32)
    img[:] = wall
    img += cv2.resize(rng.normal(0, 1, (max(2, h // 8), max(2, w // 8))).astype(np.float32),
                      (w, h), interpolation=cv2.INTER_CUBIC)[..., None] * 12
    img += rng.normal(0, 4, (h, w, 1))
    dark = tuple(float(c) for c in wall * rng.uniform(0.6, 0.8))
    kind = rng.choice(4, p=[0.35, 0.3, 0.2, 0.15])
    if kind == 1:  # brick courses
        course = int(rng.choice([12, 16, 20]))
        for y in range(0, h, course):
            cv2.line(img, (0, y), (w, y), dark, 1)
            off = 0 if (y // course) % 2 else course
            for x in range(off, w, 2 * course):
                cv2.line(img, (x, y), (x, y + course), dark, 1)
    elif kind == 2:  # stone blocks
        bh, bw = int(rng.integers(24, 40)), int(rng.integers(48, 90))
        for y in range(0, h, bh):
            cv2.line(img, (0, y), (w, y), dark, 2)
            off = int(rng.integers(0, bw))
            for x in range(off % bw, w, bw):
                cv2.line(img, (x, y), (x, y + bh), dark, 2)
    elif kind == 3:  # horizontal panels
        step = int(rng.integers(20, 48))
        for y in range(0, h, step):
            cv2.line(img, (0, y), (w, y), dark, 2)
    # stains: a few soft blotches, different on every building
    for _ in range(int(rng.integers(2, 7))):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(10, 60)), int(rng.integers(10, 60)))
        blot = np.zeros((h, w), np.float32)
        cv2.ellipse(blot, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
        img *= (1 - 0.12 * cv2.GaussianBlur(blot, (0, 0), 8))[..., None]
    return img, wall


def _window(rng: np.random.Generator, img: np.ndarray, emit: np.ndarray,
            box: tuple[int, int, int, int], style: dict) -> None:
    """One window of a building's style, with what makes it differ from its neighbours:
    curtains, blinds, plants, an open shutter, a light left on."""
    x0, y0, ww, wh = box
    f = style["frame_width"]
    cv2.rectangle(img, (x0 - f, y0 - f), (x0 + ww + f, y0 + wh + f), style["frame"], -1)
    if style["arched"]:
        cv2.ellipse(img, (x0 + ww // 2, y0), (ww // 2 + f, ww // 3 + f), 0, 180, 360,
                    style["frame"], -1)
        cv2.ellipse(img, (x0 + ww // 2, y0), (ww // 2, ww // 3), 0, 180, 360, style["glass"], -1)
    glass = [float(c) * rng.uniform(0.8, 1.2) for c in style["glass"]]
    cv2.rectangle(img, (x0, y0), (x0 + ww, y0 + wh), glass, -1)
    if rng.random() < 0.7:
        cv2.rectangle(emit, (x0, y0), (x0 + ww, y0 + wh), 255, -1)
    r = rng.random()
    if r < 0.35:  # curtain drawn to one side
        cx = x0 + int(rng.uniform(0.1, 0.6) * ww)
        cv2.rectangle(img, (x0, y0), (cx, y0 + wh), rng.uniform(110, 235, 3).tolist(), -1)
    elif r < 0.6:  # blinds half down
        by = y0 + int(rng.uniform(0.2, 0.8) * wh)
        shade = rng.uniform(150, 230, 3).tolist()
        cv2.rectangle(img, (x0, y0), (x0 + ww, by), shade, -1)
        for y in range(y0, by, 5):
            cv2.line(img, (x0, y), (x0 + ww, y), [c * 0.8 for c in shade], 1)
    if rng.random() < 0.2:  # a plant on the sill
        cv2.circle(img, (x0 + int(rng.uniform(0.2, 0.8) * ww), y0 + wh - 6),
                   int(rng.integers(5, 11)), rng.uniform(20, 120, 3).tolist(), -1)
    if style["panes"] == 2:
        cv2.line(img, (x0 + ww // 2, y0), (x0 + ww // 2, y0 + wh), style["frame"], 3)
    elif style["panes"] == 4:
        cv2.line(img, (x0 + ww // 2, y0), (x0 + ww // 2, y0 + wh), style["frame"], 3)
        cv2.line(img, (x0, y0 + wh // 3), (x0 + ww, y0 + wh // 3), style["frame"], 3)
    cv2.rectangle(img, (x0 - f - 4, y0 + wh + f), (x0 + ww + f + 4, y0 + wh + f + 6),
                  style["sill"], -1)
    if style["shutters"]:
        sw = ww // 3
        for side, open_ in ((-1, rng.random() < 0.8), (1, rng.random() < 0.8)):
            if open_:
                xa = x0 - f - sw if side < 0 else x0 + ww + f
                cv2.rectangle(img, (xa, y0 - f), (xa + sw, y0 + wh + f), style["shutter"], -1)
                for y in range(y0, y0 + wh, 6):
                    cv2.line(img, (xa, y), (xa + sw, y), [c * 0.75 for c in style["shutter"]], 1)
    if style["balcony"] and rng.random() < 0.8:
        by = y0 + int(wh * 0.7)
        cv2.rectangle(img, (x0 - f - 6, by), (x0 + ww + f + 6, by + 4), style["rail"], -1)
        for x in range(x0 - f - 6, x0 + ww + f + 7, 8):
            cv2.line(img, (x, by), (x, y0 + wh + f + 10), style["rail"], 1)


def facade(rng: np.random.Generator, bays: int = 2,
           storeys: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """A building's facade module: ``bays`` x ``storeys`` windows of one style.

    Each building draws its own (wall material, window shape, frames, shutters,
    balconies, cornices); each window differs from its neighbours as real ones
    do (curtains, blinds, plants, which are lit at night), so that a facade
    repeats its style but no two places show the same pixels.
    Returns the image and its emission mask (the window glass, lit at night).
    """
    img, wall = _wall_material(rng, (SIZE, SIZE))
    emit = np.zeros((SIZE, SIZE), np.uint8)
    cw, ch = SIZE // bays, SIZE // storeys
    style = {
        "frame": rng.uniform(20, 240, 3).tolist(),
        "glass": rng.uniform(30, 90, 3).tolist(),
        "sill": (wall * 0.6).tolist(),
        "shutter": rng.uniform(20, 200, 3).tolist(),
        "rail": rng.uniform(10, 80, 3).tolist(),
        "frame_width": int(rng.integers(2, 6)) * max(1, 4 // bays),
        "arched": rng.random() < 0.2,
        "panes": int(rng.choice([1, 2, 4])),
        "shutters": rng.random() < 0.25,
        "balcony": rng.random() < 0.3,
    }
    ww = int(rng.uniform(0.3, 0.5 if style["shutters"] else 0.6) * cw)
    wh = int(rng.uniform(0.45, 0.65) * ch)
    top = int(ch * rng.uniform(0.15, 0.25))
    cornice = rng.random() < 0.5
    for j in range(storeys):
        if cornice:
            cv2.rectangle(img, (0, j * ch), (SIZE, j * ch + 4), (wall * 0.75).tolist(), -1)
        for i in range(bays):
            box = (i * cw + (cw - ww) // 2, j * ch + top, ww, wh)
            _window(rng, img, emit, box, style)
    return _finish(img), emit


def shopfront(rng: np.random.Generator, word: str | None = None,
              colour: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A ground-floor shop: a sign board with text, a display window and a door.

    Returns the image and its emission mask (sign and display window at night).
    """
    wall = rng.uniform(60, 200, 3)
    img = _base(rng, wall, grain=8)
    board = colour if colour is not None else rng.uniform(0, 255, 3)
    cv2.rectangle(img, (0, 10), (SIZE, 70), board.tolist(), -1)
    word = word or WORDS[int(rng.integers(len(WORDS)))]
    font = FONTS[int(rng.integers(len(FONTS)))]
    scale = min(1.6, 7.5 / max(len(word), 1))
    text_colour = (255 - board).tolist()
    (tw, th), _ = cv2.getTextSize(word, font, scale, 3)
    cv2.putText(img, word, ((SIZE - tw) // 2, 40 + th // 2), font, scale, text_colour, 3,
                cv2.LINE_AA)
    cv2.rectangle(img, (14, 88), (150, 240), rng.uniform(20, 70, 3).tolist(), -1)
    for _ in range(int(rng.integers(3, 8))):  # goods in the window
        x, y = int(rng.integers(20, 140)), int(rng.integers(150, 235))
        cv2.circle(img, (x, y), int(rng.integers(4, 14)), rng.uniform(0, 255, 3).tolist(), -1)
    cv2.rectangle(img, (172, 96), (236, 256), rng.uniform(20, 120, 3).tolist(), -1)
    cv2.circle(img, (226, 180), 4, (40, 200, 230), -1)
    emit = np.zeros((SIZE, SIZE), np.uint8)
    emit[10:70] = 200
    emit[88:240, 14:150] = 255
    return _finish(img), emit


def logo_shopfront(colour: np.ndarray, word: str, seed: int) -> np.ndarray:
    """The chain store that repeats across the city (a confuser): identical everywhere."""
    rng = np.random.default_rng(seed)
    img, emit = shopfront(rng, word=word, colour=colour)
    cv2.circle(img, (200, 150), 30, colour.tolist(), -1)
    cv2.circle(img, (200, 150), 18, (255, 255, 255), -1)
    cv2.line(img, (182, 150), (218, 150), colour.tolist(), 5)
    return img, emit


def asphalt(rng: np.random.Generator, patches: int = 0) -> np.ndarray:
    """Road surface; ``patches`` repaired rectangles and cracks make one street's differ."""
    tone = float(rng.uniform(62, 92))
    img = _base(rng, np.array([tone, tone, tone + 3]), grain=14).astype(np.float32)
    for _ in range(40):
        x, y = rng.integers(0, SIZE, 2)
        cv2.circle(img, (int(x), int(y)), int(rng.integers(1, 4)), rng.uniform(40, 120, 3).tolist(),
                   -1)
    for _ in range(patches):
        x, y = (int(v) for v in rng.integers(0, SIZE, 2))
        w, h = (int(v) for v in rng.integers(30, 120, 2))
        img[y:y + h, x:x + w] *= rng.uniform(0.75, 1.25)
        cv2.rectangle(img, (x, y), (x + w, y + h), (tone * 0.6,) * 3, 1)
    for _ in range(patches):  # cracks
        pts = np.cumsum(rng.normal(0, 12, (6, 2)), 0) + rng.integers(0, SIZE, 2)
        cv2.polylines(img, [pts.astype(np.int32)], False, (tone * 0.5,) * 3, 1)
    return _finish(img)


def sidewalk(rng: np.random.Generator, pattern: int = 0) -> np.ndarray:
    """Paving: square slabs (pattern 0) of several sizes, running bond bricks (1),
    cobblestones (2) or plain concrete with joints (3)."""
    colour = rng.uniform(140, 190, 3)
    img = _base(rng, 0.4 * colour + 0.6 * colour.mean(), grain=10).astype(np.float32)
    joint = tuple(float(c) for c in rng.uniform(70, 110, 3))
    if pattern == 0:
        step = int(rng.choice([32, 43, 64]))
        for i in range(0, SIZE, step):
            cv2.line(img, (i, 0), (i, SIZE), joint, 2)
            cv2.line(img, (0, i), (SIZE, i), joint, 2)
    elif pattern == 1:
        for k, y in enumerate(range(0, SIZE, 16)):
            cv2.line(img, (0, y), (SIZE, y), joint, 1)
            for x in range(16 * (k % 2), SIZE, 32):
                cv2.line(img, (x, y), (x, y + 16), joint, 1)
    elif pattern == 2:
        img[:] *= 0.8
        for y in range(0, SIZE, 12):
            for x in range(int(rng.integers(0, 12)), SIZE, 12):
                cv2.circle(img, (x, y), 5, (rng.uniform(110, 200),) * 3, -1)
    else:
        for i in range(0, SIZE, 128):
            cv2.line(img, (i, 0), (i, SIZE), joint, 1)
        for _ in range(8):
            x, y = (int(v) for v in rng.integers(0, SIZE, 2))
            cv2.circle(img, (x, y), int(rng.integers(4, 16)), joint, -1)  # old stains
    return _finish(img)


def zebra(rng: np.random.Generator) -> np.ndarray:
    img = asphalt(rng)
    img[:, : SIZE // 2] = _finish(225 + rng.normal(0, 6, (SIZE, SIZE // 2, 1)))
    return _finish(img)


def foliage(rng: np.random.Generator, season: float = 0.0) -> np.ndarray:
    """Tree crown: green in summer (season 0) turning orange/bare towards 1."""
    green = np.array([40, 120, 50]) * (1 - season) + np.array([30, 110, 190]) * season
    img = _base(rng, green, grain=25)
    for _ in range(300):
        x, y = rng.integers(0, SIZE, 2)
        cv2.circle(img, (int(x), int(y)), int(rng.integers(2, 7)),
                   (green * rng.uniform(0.6, 1.4)).tolist(), -1)
    return _finish(img)


def car(rng: np.random.Generator) -> np.ndarray:
    body = rng.uniform(20, 230, 3)
    img = _base(rng, np.array([110, 110, 110]), grain=4)
    cv2.rectangle(img, (0, 90), (SIZE, 220), body.tolist(), -1)
    cv2.rectangle(img, (40, 20), (216, 95), body.tolist(), -1)
    cv2.rectangle(img, (55, 30), (200, 88), (60, 50, 40), -1)
    for cx in (60, 196):
        cv2.circle(img, (cx, 215), 34, (20, 20, 20), -1)
        cv2.circle(img, (cx, 215), 14, (160, 160, 160), -1)
    return _finish(img)


def poster(rng: np.random.Generator) -> np.ndarray:
    """An advertising poster: big shapes and a word; it changes between captures."""
    img = _base(rng, rng.uniform(30, 230, 3), grain=5)
    for _ in range(int(rng.integers(2, 5))):
        centre = (int(rng.integers(20, SIZE - 20)), int(rng.integers(60, SIZE - 20)))
        cv2.circle(img, centre, int(rng.integers(15, 60)), rng.uniform(0, 255, 3).tolist(), -1)
    word = WORDS[int(rng.integers(len(WORDS)))]
    cv2.putText(img, word, (12, 48), FONTS[int(rng.integers(len(FONTS)))], 1.1,
                rng.uniform(0, 255, 3).tolist(), 3, cv2.LINE_AA)
    cv2.rectangle(img, (0, 0), (SIZE - 1, SIZE - 1), (240, 240, 240), 6)
    return img


def traffic_sign(kind: int) -> np.ndarray:
    """A traffic sign on a grey backing; identical wherever it stands (a confuser)."""
    img = np.full((SIZE, SIZE, 3), 120, np.uint8)
    c = (SIZE // 2, SIZE // 2)
    if kind % 3 == 0:  # no entry
        cv2.circle(img, c, 110, (30, 30, 210), -1)
        cv2.rectangle(img, (50, 110), (206, 146), (255, 255, 255), -1)
    elif kind % 3 == 1:  # give way
        pts = np.array([[20, 30], [236, 30], [128, 230]], np.int32)
        cv2.fillPoly(img, [pts], (30, 30, 210))
        cv2.fillPoly(img, [((pts - c) * 0.7 + c).astype(np.int32)], (255, 255, 255))
    else:  # parking
        cv2.rectangle(img, (20, 20), (236, 236), (170, 80, 20), -1)
        cv2.putText(img, "P", (70, 200), cv2.FONT_HERSHEY_DUPLEX, 6, (255, 255, 255), 14)
    return img


def metal(rng: np.random.Generator) -> np.ndarray:
    """Painted metal for posts and poles."""
    return _base(rng, np.array([60, 65, 60]), grain=6)


def bark(rng: np.random.Generator) -> np.ndarray:
    img = _base(rng, np.array([40, 60, 80]), grain=20)
    for x in range(0, SIZE, 9):
        cv2.line(img, (x, 0), (x + int(rng.integers(-6, 6)), SIZE), (25, 40, 55), 2)
    return img


def marking(rng: np.random.Generator) -> np.ndarray:
    """White road paint."""
    return _base(rng, np.array([225, 228, 230]), grain=5)


class TextureBook:
    """Collects textures (with optional emission masks) and numbers them for the atlas."""

    def __init__(self) -> None:
        self._images: list[np.ndarray] = []
        self._emission: list[np.ndarray] = []

    def add(self, texture: np.ndarray | tuple[np.ndarray, np.ndarray]) -> int:
        image, emit = texture if isinstance(texture, tuple) else (texture, None)
        self._images.append(image)
        self._emission.append(emit if emit is not None else np.zeros(image.shape[:2], np.uint8))
        return len(self._images) - 1

    def __len__(self) -> int:
        return len(self._images)

    def copy(self) -> TextureBook:
        """A book with the same textures, to which more can be added independently."""
        other = TextureBook()
        other._images, other._emission = list(self._images), list(self._emission)
        return other

    def atlas(self) -> np.ndarray:
        return _grid(self._images)

    def emission(self) -> np.ndarray:
        return _grid(self._emission)


ATLAS_COLUMNS = 16  # textures per atlas row (OpenCV's remap wants sides < 32767)


def _grid(tiles: list[np.ndarray]) -> np.ndarray:
    """Lay square tiles out row by row, ATLAS_COLUMNS to a row: tile k at (k % C, k // C)."""
    size = tiles[0].shape[0]
    rows = -(-len(tiles) // ATLAS_COLUMNS)
    out = np.zeros((rows * size, ATLAS_COLUMNS * size, *tiles[0].shape[2:]), tiles[0].dtype)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, ATLAS_COLUMNS)
        out[r * size:(r + 1) * size, c * size:(c + 1) * size] = tile
    return out
