"""Procedural, seeded, tileable textures for the synthetic town (one texture-array layer each).

Every layer is an (S, S, 4) uint8 RGBA image (sRGB-encoded colour; the renderer squares it to
get linear albedo). Layers tile seamlessly (noise is built on periodic grids, shapes are drawn
with wrap-around), so the mesh can repeat them with world-scaled texture coordinates. The alpha
channel carries a per-layer mask the shaders use (documented per layer in :data:`LAYERS`):

* facades: 1 = wall (takes the building tint), 0 = window glass (specular, lit at night),
  ~0.5 = frames / trim (neither tinted nor glass);
* car atlas: 1 = paint (takes the car colour), 0 = glass, 0.5 = head lamp, 0.25 = tail lamp,
  0.6-0.75 = untinted parts (grille, plate, tyres, skin);
* leaves / hedge: leaf coverage (foliage is cut where coverage < 1 - density);
* asphalt: 1 - crack/joint darkness (the wet shader fills cracks with water);
* noise: R low-frequency, G mid, B high-frequency value noise, A puddle mask.

World scale of one tile (metres, u x v) is in :data:`TILE_M`; the mesh builders use it.
Texture detail is chosen for the camera: at 384x192 with fx = 192 a pixel is ~5 mm per metre of
range, so a 512 px / 4 m asphalt tile (8 mm/texel) still resolves grain at 2 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Layer names in array order. Keep in sync with the shaders' use of the alpha channel.
LAYERS: tuple[str, ...] = (
    "asphalt", "paving", "concrete", "grass", "soil",
    "brick_windows_a", "brick_windows_b", "plaster_windows_a", "plaster_windows_b",
    "office_windows", "shopfront_a", "shopfront_b", "residential_ground",
    "side_wall", "brick_plain", "roof", "bark", "leaves", "hedge", "car", "signs",
    "shop_signs_a", "shop_signs_b", "metal", "paint", "snow", "noise", "cloth", "awning",
)
LAYER: dict[str, int] = {name: i for i, name in enumerate(LAYERS)}

# Metres covered by one repetition of a layer (u, v); facades: one bay x one floor.
TILE_M: dict[str, tuple[float, float]] = {
    "asphalt": (4.0, 4.0), "paving": (4.0, 4.0), "concrete": (2.0, 2.0), "grass": (4.0, 4.0),
    "soil": (2.0, 2.0), "side_wall": (4.0, 4.0), "brick_plain": (3.0, 3.0), "roof": (6.0, 6.0),
    "bark": (1.0, 2.0), "leaves": (1.5, 1.5), "hedge": (1.5, 1.5), "metal": (1.0, 1.0),
    "paint": (2.0, 2.0), "snow": (2.0, 2.0), "noise": (64.0, 64.0), "cloth": (1.0, 1.0),
    "awning": (1.0, 1.0),
    # facades: one window bay (u) x one storey (v)
    "brick_windows_a": (3.0, 3.2), "brick_windows_b": (3.0, 3.2),
    "plaster_windows_a": (3.0, 3.2), "plaster_windows_b": (3.0, 3.2),
    "office_windows": (3.0, 3.2),
    # ground floors: two bays (u) x the ground storey (v)
    "shopfront_a": (6.0, 4.0), "shopfront_b": (6.0, 4.0), "residential_ground": (6.0, 4.0),
}

SIGN_WORDS: tuple[str, ...] = (
    "CAFE", "BAKERY", "PHARMACY", "HOTEL", "BANK", "BOOKS", "PIZZA", "FLOWERS", "MARKET",
    "SALON", "SHOES", "OPTICS", "DELI", "GYM", "TAILOR", "TOYS", "WINE", "SUSHI", "BIKES",
    "DENTIST", "TEA", "NOODLES", "RADIO", "HARDWARE", "BAR", "GALLERY", "KEBAB", "POST",
    "LAUNDRY", "CINEMA", "BAKERY", "FOTO",
)
STREET_NAMES: tuple[str, ...] = ("ELM ST", "OAK AVE", "MAIN ST", "PARK RD", "HILL ST",
                                 "LAKE AVE", "MILL RD", "RIVER ST", "KING ST", "BAY RD")


@dataclass(frozen=True)
class TextureSet:
    """All layers of the town's texture array. images: (L, S, S, 4) uint8, layer order LAYERS."""

    images: np.ndarray

    @property
    def size(self) -> int:
        return int(self.images.shape[1])


# ----------------------------------------------------------------------------------------------
# Tileable noise primitives (all periodic with period S pixels).


def value_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """(S, S) float32 in ~[0, 1]: bicubic value noise on a periodic ``cells`` x ``cells`` grid."""
    cells = max(1, min(cells, size))
    grid = rng.random((cells, cells), dtype=np.float32)
    pad = 2
    padded = np.pad(grid, pad, mode="wrap")
    k = size / cells
    out_n = int(round((cells + 2 * pad) * k))
    big = cv2.resize(padded, (out_n, out_n), interpolation=cv2.INTER_CUBIC)
    o = int(round(pad * k))
    return big[o:o + size, o:o + size]


def fbm(rng: np.random.Generator, size: int, cells: int, octaves: int, gain: float = 0.5
        ) -> np.ndarray:
    """(S, S) float32 fractal sum of value noise, normalized to [0, 1]."""
    acc = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for i in range(octaves):
        acc += amp * value_noise(rng, size, cells * 2**i)
        total += amp
        amp *= gain
    acc /= total
    lo, hi = np.percentile(acc, [0.5, 99.5])
    return np.clip((acc - lo) / max(hi - lo, 1e-6), 0.0, 1.0)


def periodic_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur with wrap-around borders (FFT), any trailing channels."""
    if sigma <= 0:
        return img.astype(np.float32)
    h, w = img.shape[:2]
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    transfer = np.exp(-2.0 * (np.pi * sigma) ** 2 * (fx**2 + fy**2)).astype(np.float32)
    if img.ndim == 3:
        transfer = transfer[..., None]
    spec = np.fft.rfft2(img, axes=(0, 1)) * transfer
    return np.fft.irfft2(spec, s=(h, w), axes=(0, 1)).astype(np.float32)


def grain(rng: np.random.Generator, size: int, sigma: float) -> np.ndarray:
    """(S, S) zero-mean, unit-std blurred white noise (fine grain), periodic."""
    g = periodic_blur(rng.standard_normal((size, size), dtype=np.float32), sigma)
    return (g - g.mean()) / max(float(g.std()), 1e-6)


def _wrap_polyline(canvas: np.ndarray, pts: np.ndarray, value: float | tuple, thickness: int
                   ) -> None:
    """Draw an open polyline on a tileable canvas (copies shifted by +-S cover the wrap)."""
    s = canvas.shape[0]
    for dx in (-s, 0, s):
        for dy in (-s, 0, s):
            p = np.round(pts + np.array([dx, dy])).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(canvas, [p], False, value, thickness, lineType=cv2.LINE_AA)


def _crack(rng: np.random.Generator, size: int, n: int, length: float, wiggle: float
           ) -> np.ndarray:
    """(S, S) float32 crack intensity in [0, 1] from n random-walk cracks."""
    canvas = np.zeros((size, size), np.float32)
    for _ in range(n):
        p = rng.uniform(0, size, 2)
        ang = rng.uniform(0, 2 * np.pi)
        steps = max(int(length / 4), 3)
        pts = [p.copy()]
        for _s in range(steps):
            ang += rng.normal(0, wiggle)
            p = p + 4.0 * np.array([np.cos(ang), np.sin(ang)])
            pts.append(p.copy())
        _wrap_polyline(canvas, np.array(pts), 1.0, int(rng.integers(1, 3)))
    return np.clip(canvas, 0, 1)


def _to_u8(rgb: np.ndarray, alpha: np.ndarray | float = 1.0) -> np.ndarray:
    """float RGB (S,S,3) in [0,1] + alpha (S,S) or scalar -> (S,S,4) uint8."""
    s = rgb.shape[0]
    a = np.broadcast_to(np.asarray(alpha, np.float32), (s, s))
    out = np.concatenate([np.clip(rgb, 0, 1), a[..., None]], axis=-1)
    return (out * 255.0 + 0.5).astype(np.uint8)


def _rect(img: np.ndarray, x0: float, y0: float, x1: float, y1: float, value) -> None:
    """Fill an axis-aligned rectangle given in [0, 1] tile coordinates (y down)."""
    s = img.shape[0]
    a, b = int(round(y0 * s)), int(round(y1 * s))
    c, d = int(round(x0 * s)), int(round(x1 * s))
    img[max(a, 0):min(b, s), max(c, 0):min(d, s)] = value


# ----------------------------------------------------------------------------------------------
# Ground.


def asphalt(rng: np.random.Generator, s: int, cracks: int = 5, patches: int = 1) -> np.ndarray:
    """Asphalt: grain, aggregate stones, ``cracks`` random-walk cracks, ``patches`` repaired
    rectangles with sealed seams, stains."""
    base = 0.34 + 0.05 * (fbm(rng, s, 4, 4) - 0.5)
    fine = 0.045 * grain(rng, s, 0.6) + 0.02 * grain(rng, s, 1.6)
    # Aggregate: sparse light and dark stones a few texels across.
    stones = rng.random((s, s)) < 0.012
    stone_val = np.where(rng.random((s, s)) < 0.5, 0.16, -0.12).astype(np.float32)
    agg = periodic_blur(np.where(stones, stone_val, 0.0).astype(np.float32), 0.7) * 2.5
    crack_map = _crack(rng, s, cracks, s * 0.5, 0.35)
    patch = np.zeros((s, s), np.float32)
    for _ in range(patches):  # repaired rectangles, darker with a sealed seam
        x0, y0 = rng.uniform(0, 0.7, 2)
        w, h = rng.uniform(0.12, 0.3, 2)
        _rect(patch, x0, y0, x0 + w, y0 + h, 1.0)
    seam = cv2.morphologyEx(patch, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    stain = np.clip(fbm(rng, s, 8, 3) - 0.8, 0, 1) * 0.35
    v = base + fine + agg - 0.04 * patch - 0.16 * crack_map - 0.10 * seam - stain
    rgb = np.stack([v, v * 1.0, v * 1.03], -1)
    return _to_u8(rgb, 1.0 - np.clip(crack_map + seam, 0, 1))


def paving(rng: np.random.Generator, s: int, n: int = 8) -> np.ndarray:
    """Sidewalk: square slabs (``n`` per 4 m tile edge) with joints, per-slab shade, wear, cracks."""
    cell = s // n
    shade = rng.normal(0.0, 0.035, (n, n)).astype(np.float32)
    idx = np.arange(s) // cell
    slab = shade[idx[:, None] % n, idx[None, :] % n]
    yy, xx = np.mgrid[0:s, 0:s] % cell
    joint = ((yy < 2) | (xx < 2)).astype(np.float32)
    joint = periodic_blur(joint, 0.6)
    v = 0.60 + slab + 0.035 * grain(rng, s, 0.8) + 0.05 * (fbm(rng, s, 4, 4) - 0.5)
    v -= 0.22 * joint
    v -= 0.15 * _crack(rng, s, 3, cell * 1.5, 0.6)
    gum = (rng.random((s, s)) < 0.0008).astype(np.float32)
    v -= 0.25 * np.clip(periodic_blur(gum, 1.2) * 12, 0, 1)
    rgb = np.stack([v * 1.02, v, v * 0.96], -1)
    return _to_u8(rgb, 1.0)


def concrete(rng: np.random.Generator, s: int) -> np.ndarray:
    v = 0.66 + 0.05 * (fbm(rng, s, 4, 5) - 0.5) + 0.04 * grain(rng, s, 0.7)
    pits = (rng.random((s, s)) < 0.004).astype(np.float32)
    v -= 0.3 * np.clip(periodic_blur(pits, 0.8) * 6, 0, 1)
    rgb = np.stack([v, v, v * 0.98], -1)
    return _to_u8(rgb, 1.0)


def grass(rng: np.random.Generator, s: int) -> np.ndarray:
    patch = fbm(rng, s, 8, 5)
    # Blades: anisotropic (vertically stretched) noise.
    blades = periodic_blur(rng.standard_normal((s, s), dtype=np.float32), 0.5)
    blades = cv2.resize(cv2.resize(blades, (s, s // 4)), (s, s))
    g = 0.35 + 0.12 * patch + 0.07 * blades + 0.05 * grain(rng, s, 0.6)
    rgb = np.stack([g * 0.55 + 0.08 * (1 - patch), g, g * 0.35], -1)
    dry = np.clip(fbm(rng, s, 2, 3) - 0.6, 0, 1) * 1.5
    rgb = rgb * (1 - dry[..., None]) + dry[..., None] * np.array([0.55, 0.5, 0.3])
    return _to_u8(rgb, 1.0)


def soil(rng: np.random.Generator, s: int) -> np.ndarray:
    v = 0.30 + 0.08 * (fbm(rng, s, 8, 4) - 0.5) + 0.05 * grain(rng, s, 0.8)
    rgb = np.stack([v * 1.15, v * 0.92, v * 0.7], -1)
    return _to_u8(rgb, 1.0)


# ----------------------------------------------------------------------------------------------
# Facades.


def _brick_field(rng: np.random.Generator, s: int, rows: int, cols: int, base: np.ndarray,
                 var: float) -> np.ndarray:
    """(S,S,3) running-bond brickwork with mortar; rows/cols per tile; base RGB."""
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32)
    row = np.floor(yy / s * rows).astype(int)
    u = xx / s * cols + 0.5 * (row % 2)
    col = np.floor(u).astype(int) % cols
    fu = u - np.floor(u)
    fv = yy / s * rows - row
    mortar_u, mortar_v = 0.05, 0.14
    mortar = ((fu < mortar_u) | (fv < mortar_v)).astype(np.float32)
    mortar = periodic_blur(mortar, 0.5)
    shade = rng.normal(0, var, (rows, cols, 3)).astype(np.float32)
    shade += rng.normal(0, var, (rows, cols, 1)).astype(np.float32)
    brick = base[None, None] + shade[row % rows, col]
    brick += 0.03 * grain(rng, s, 0.7)[..., None]
    mortar_rgb = np.array([0.62, 0.6, 0.56], np.float32)
    return brick * (1 - mortar[..., None]) + mortar_rgb * mortar[..., None]


def _glass(rng: np.random.Generator, h: int, w: int, tint: np.ndarray, curtains: bool = True
           ) -> np.ndarray:
    """(h,w,3) window glass: sky-reflection gradient, curtains or dark interior."""
    yy = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
    rgb = tint[None, None] * (0.55 + 0.5 * (1 - yy)) + 0.03 * rng.standard_normal((h, w, 1))
    if curtains and rng.random() < 0.5:
        bands = 0.5 + 0.5 * np.sin(np.linspace(0, rng.uniform(6, 20), w))[None, :, None]
        cur = np.array([rng.uniform(0.5, 0.9), rng.uniform(0.45, 0.85), rng.uniform(0.4, 0.8)])
        side = rng.uniform(0.15, 0.45)
        mask = np.zeros((1, w, 1), np.float32)
        mask[:, : int(w * side)] = 1
        mask[:, w - int(w * side * rng.uniform(0.4, 1.0)):] = 1
        rgb = rgb * (1 - 0.8 * mask) + 0.8 * mask * cur * (0.7 + 0.3 * bands)
    return rgb.astype(np.float32)


def _window(rng: np.random.Generator, rgb: np.ndarray, alpha: np.ndarray, x0: float, y0: float,
            x1: float, y1: float, frame: np.ndarray, glass_tint: np.ndarray, mull_x: int = 1,
            mull_y: int = 1, frame_w: float = 0.012, sill: bool = True) -> None:
    """A framed window with mullions into the facade tile (tile coords, y down)."""
    s = rgb.shape[0]
    X0, X1, Y0, Y1 = (int(round(v * s)) for v in (x0, x1, y0, y1))
    fw = max(int(round(frame_w * s)), 2)
    rgb[Y0:Y1, X0:X1] = frame
    alpha[Y0:Y1, X0:X1] = 0.5
    gx0, gx1, gy0, gy1 = X0 + fw, X1 - fw, Y0 + fw, Y1 - fw
    rgb[gy0:gy1, gx0:gx1] = _glass(rng, gy1 - gy0, gx1 - gx0, glass_tint)
    alpha[gy0:gy1, gx0:gx1] = 0.0
    for k in range(1, mull_x + 1):  # vertical mullions
        xm = gx0 + (gx1 - gx0) * k // (mull_x + 1)
        rgb[gy0:gy1, xm - fw // 2:xm + fw // 2 + 1] = frame
        alpha[gy0:gy1, xm - fw // 2:xm + fw // 2 + 1] = 0.5
    for k in range(1, mull_y + 1):
        ym = gy0 + (gy1 - gy0) * k // (mull_y + 1)
        rgb[ym - fw // 2:ym + fw // 2 + 1, gx0:gx1] = frame
        alpha[ym - fw // 2:ym + fw // 2 + 1, gx0:gx1] = 0.5
    if sill:  # stone sill below, casting a thin shadow line
        sy = Y1
        rgb[sy:sy + fw * 2, X0 - fw:X1 + fw] = np.array([0.75, 0.73, 0.7])
        alpha[sy:sy + fw * 2, X0 - fw:X1 + fw] = 0.5
        rgb[sy + fw * 2:sy + fw * 3, X0 - fw:X1 + fw] *= 0.6


BRICK_COLORS = ((0.55, 0.24, 0.16), (0.72, 0.6, 0.42))  # sRGB-ish base of the two brick facades


def brick_windows(rng: np.random.Generator, s: int, variant: int,
                  colors: tuple[tuple[float, float, float], ...] = BRICK_COLORS) -> np.ndarray:
    base = np.array(colors[variant], np.float32)
    rgb = _brick_field(rng, s, rows=42, cols=14, base=base, var=0.04)
    alpha = np.ones((s, s), np.float32)
    grime = fbm(rng, s, 4, 3)[..., None]
    rgb *= 0.9 + 0.15 * grime
    frame = np.array([[0.92, 0.92, 0.9], [0.25, 0.22, 0.2]][variant], np.float32)
    glass = np.array([0.22, 0.27, 0.32], np.float32)
    if variant == 0:
        _window(rng, rgb, alpha, 0.3, 0.22, 0.7, 0.78, frame, glass, mull_x=1, mull_y=1)
        rgb[int(0.17 * s):int(0.22 * s), int(0.28 * s):int(0.72 * s)] *= 0.8  # soldier lintel
    else:
        _window(rng, rgb, alpha, 0.18, 0.25, 0.46, 0.8, frame, glass, mull_x=0, mull_y=2)
        _window(rng, rgb, alpha, 0.54, 0.25, 0.82, 0.8, frame, glass, mull_x=0, mull_y=2)
    # A darker band (floor line) at the bottom of each storey.
    rgb[int(0.96 * s):] *= 0.8
    return _to_u8(rgb, alpha)


def plaster_windows(rng: np.random.Generator, s: int, variant: int) -> np.ndarray:
    v = 0.82 + 0.05 * (fbm(rng, s, 4, 5) - 0.5) + 0.025 * grain(rng, s, 1.0)
    rgb = np.repeat(v[..., None], 3, -1)
    streaks = periodic_blur(cv2.resize(rng.random((4, s), dtype=np.float32), (s, s)), 2.0)
    rgb *= (0.93 + 0.08 * streaks)[..., None]
    alpha = np.ones((s, s), np.float32)
    frame = np.array([0.95, 0.95, 0.93], np.float32)
    glass = np.array([0.2, 0.25, 0.3], np.float32)
    # Cornice band between storeys.
    rgb[int(0.92 * s):int(0.97 * s)] = 0.92
    alpha[int(0.92 * s):int(0.97 * s)] = 0.5
    rgb[int(0.97 * s):] *= 0.75
    if variant == 0:
        _window(rng, rgb, alpha, 0.32, 0.2, 0.68, 0.78, frame, glass, mull_x=1, mull_y=0)
        # Surround moulding.
        rgb[int(0.16 * s):int(0.2 * s), int(0.28 * s):int(0.72 * s)] = 0.9
    else:
        _window(rng, rgb, alpha, 0.34, 0.18, 0.66, 0.8, frame, glass, mull_x=1, mull_y=2)
        shutter = np.array([0.2, 0.35, 0.25], np.float32) * rng.uniform(0.7, 1.3)
        for xa, xb in ((0.2, 0.33), (0.67, 0.8)):
            X0, X1 = int(xa * s), int(xb * s)
            Y0, Y1 = int(0.18 * s), int(0.8 * s)
            slats = 0.85 + 0.15 * (np.arange(Y1 - Y0) % 8 < 4)[:, None, None]
            rgb[Y0:Y1, X0:X1] = shutter * slats
            alpha[Y0:Y1, X0:X1] = 0.5
    return _to_u8(rgb, alpha)


def office_windows(rng: np.random.Generator, s: int) -> np.ndarray:
    """Curtain wall: a spandrel band and a continuous glass band split by mullions."""
    rgb = np.zeros((s, s, 3), np.float32)
    alpha = np.ones((s, s), np.float32)
    spandrel = np.array([0.55, 0.57, 0.6], np.float32) + 0.02 * grain(rng, s, 1.0)[..., None]
    rgb[:] = spandrel
    g0, g1 = int(0.12 * s), int(0.8 * s)
    glass = _glass(rng, g1 - g0, s, np.array([0.25, 0.33, 0.4], np.float32))
    rgb[g0:g1] = glass
    alpha[g0:g1] = 0.0
    for xm in (0, s // 2):  # mullions every 1.5 m
        rgb[g0:g1, xm:xm + 6] = 0.3
        alpha[g0:g1, xm:xm + 6] = 0.5
    rgb[g0 + (g1 - g0) * 2 // 3: g0 + (g1 - g0) * 2 // 3 + 4] = 0.3
    alpha[g0 + (g1 - g0) * 2 // 3: g0 + (g1 - g0) * 2 // 3 + 4] = 0.5
    return _to_u8(rgb, alpha)


def shopfront(rng: np.random.Generator, s: int, variant: int) -> np.ndarray:
    """Two bays (6 m) of ground floor (4 m): a display window, a door, a fascia band for signs."""
    base = [np.array([0.3, 0.3, 0.32]), np.array([0.6, 0.45, 0.3])][variant].astype(np.float32)
    rgb = np.empty((s, s, 3), np.float32)
    rgb[:] = base
    rgb += 0.03 * grain(rng, s, 1.0)[..., None]
    alpha = np.full((s, s), 0.5, np.float32)
    # Fascia (sign band) at the top, wall-tinted.
    rgb[: int(0.2 * s)] = 0.8 + 0.03 * grain(rng, s, 1.0)[: int(0.2 * s), :, None]
    alpha[: int(0.2 * s)] = 1.0
    frame = np.array([0.15, 0.15, 0.16], np.float32) if variant == 0 else \
        np.array([0.85, 0.85, 0.82], np.float32)
    glass = np.array([0.18, 0.22, 0.26], np.float32)
    _window(rng, rgb, alpha, 0.04, 0.25, 0.62, 0.88, frame, glass, mull_x=2, mull_y=0,
            frame_w=0.01, sill=False)
    # Goods behind the glass: coloured blobs.
    X0, X1, Y0, Y1 = int(0.06 * s), int(0.6 * s), int(0.6 * s), int(0.86 * s)
    for _ in range(12):
        cx, cy = rng.integers(X0, X1), rng.integers(Y0, Y1)
        col = rng.uniform(0.2, 0.9, 3)
        cv2.rectangle(rgb, (int(cx), int(cy)), (int(cx + rng.integers(8, 30)), int(Y1)),
                      tuple(float(c) for c in col), -1)
    # Door with a glass pane.
    _window(rng, rgb, alpha, 0.7, 0.28, 0.92, 1.0, frame, glass * 0.8, mull_x=0, mull_y=0,
            frame_w=0.02, sill=False)
    rgb[int(0.62 * s):int(0.64 * s), int(0.88 * s):int(0.9 * s)] = 0.8  # handle
    rgb[int(0.97 * s):] = 0.5  # step
    return _to_u8(rgb, alpha)


def residential_ground(rng: np.random.Generator, s: int) -> np.ndarray:
    v = 0.78 + 0.05 * (fbm(rng, s, 4, 4) - 0.5) + 0.02 * grain(rng, s, 1.0)
    rgb = np.repeat(v[..., None], 3, -1)
    alpha = np.ones((s, s), np.float32)
    # Rusticated base course.
    rgb[int(0.85 * s):] *= 0.8
    for yl in np.arange(0.2, 0.85, 0.08):
        rgb[int(yl * s):int(yl * s) + 2] *= 0.85
    frame = np.array([0.9, 0.9, 0.88], np.float32)
    glass = np.array([0.2, 0.24, 0.28], np.float32)
    _window(rng, rgb, alpha, 0.08, 0.3, 0.32, 0.75, frame, glass, mull_x=0, mull_y=1)
    _window(rng, rgb, alpha, 0.68, 0.3, 0.92, 0.75, frame, glass, mull_x=0, mull_y=1)
    door = np.array([rng.uniform(0.1, 0.5), rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.3)])
    X0, X1, Y0, Y1 = int(0.42 * s), int(0.58 * s), int(0.25 * s), int(0.95 * s)
    rgb[Y0 - 8:Y1, X0 - 8:X1 + 8] = 0.92
    alpha[Y0 - 8:Y1, X0 - 8:X1 + 8] = 0.5
    panels = 0.85 + 0.15 * ((np.arange(Y1 - Y0) // 20) % 3 == 1)[:, None, None]
    rgb[Y0:Y1, X0:X1] = door * panels
    rgb[int(0.6 * s):int(0.62 * s), int(0.55 * s):int(0.57 * s)] = 0.85
    rgb[int(0.95 * s):] = 0.6  # steps
    return _to_u8(rgb, alpha)


def side_wall(rng: np.random.Generator, s: int) -> np.ndarray:
    v = 0.7 + 0.08 * (fbm(rng, s, 2, 5) - 0.5) + 0.03 * grain(rng, s, 1.0)
    rain = periodic_blur(cv2.resize(rng.random((2, s), dtype=np.float32), (s, s)), 1.5)
    v *= 0.9 + 0.12 * rain
    rgb = np.repeat(v[..., None], 3, -1)
    # Formwork joints every 1 m.
    for k in range(4):
        rgb[:, k * s // 4:k * s // 4 + 2] *= 0.8
        rgb[k * s // 4:k * s // 4 + 2] *= 0.85
    return _to_u8(rgb, 1.0)


def brick_plain(rng: np.random.Generator, s: int) -> np.ndarray:
    rgb = _brick_field(rng, s, rows=40, cols=13, base=np.array([0.5, 0.26, 0.18], np.float32),
                       var=0.05)
    rgb *= (0.88 + 0.2 * fbm(rng, s, 2, 4))[..., None]
    return _to_u8(rgb, 1.0)


def roof(rng: np.random.Generator, s: int) -> np.ndarray:
    v = 0.38 + 0.05 * grain(rng, s, 0.6) + 0.06 * (fbm(rng, s, 4, 4) - 0.5)
    rgb = np.stack([v, v * 0.98, v * 0.95], -1)
    return _to_u8(rgb, 1.0)


# ----------------------------------------------------------------------------------------------
# Vegetation.


def bark(rng: np.random.Generator, s: int) -> np.ndarray:
    ridges = cv2.resize(rng.random((s // 8, 24), dtype=np.float32), (s, s),
                        interpolation=cv2.INTER_CUBIC)
    ridges = np.roll(ridges, 0, 0)
    v = 0.3 + 0.12 * ridges + 0.04 * grain(rng, s, 0.8)
    rgb = np.stack([v * 1.0, v * 0.82, v * 0.66], -1)
    return _to_u8(rgb, 1.0)


def leaves(rng: np.random.Generator, s: int, dense: bool = False) -> np.ndarray:
    """Grey-green leaves (tinted per tree by the season's palette); alpha = leaf coverage."""
    lum: np.ndarray = np.zeros((s, s), np.float32)
    cover = np.zeros((s, s), np.float32)
    n = 900 if not dense else 1400
    for _ in range(n):
        cx, cy = rng.uniform(0, s, 2)
        ln, wd = rng.uniform(0.025, 0.05) * s, rng.uniform(0.012, 0.025) * s
        ang = rng.uniform(0, 180)
        shade = rng.uniform(0.55, 1.0)
        for dx in (-s, 0, s):
            for dy in (-s, 0, s):
                c = (int(cx + dx), int(cy + dy))
                if -ln < c[0] < s + ln and -ln < c[1] < s + ln:
                    cv2.ellipse(lum, c, (int(ln), int(wd)), ang, 0, 360, shade, -1)
                    cv2.ellipse(cover, c, (int(ln), int(wd)), ang, 0, 360, 1.0, -1)
    lum = lum * (0.85 + 0.3 * fbm(rng, s, 4, 3))
    v = 0.35 + 0.65 * lum
    rgb = np.stack([v * 0.95, v, v * 0.85], -1) * np.maximum(cover, 0.25)[..., None]
    if dense:
        return _to_u8(rgb, cover)
    # Alpha is a continuous "leaf cluster" field (leaf mask times fractal noise) so that the
    # shader's density threshold thins a crown progressively: clusters vanish one by one.
    clusters = 0.12 + 0.88 * fbm(rng, s, 4, 3)
    return _to_u8(rgb, cover * clusters)


# ----------------------------------------------------------------------------------------------
# Objects.


# Car atlas regions (u0, v0, u1, v1) in tile coordinates; the car meshes map into them.
CAR_REGIONS: dict[str, tuple[float, float, float, float]] = {
    "paint": (0.0, 0.0, 0.5, 0.25),
    "side_windows": (0.0, 0.25, 1.0, 0.5),
    "windshield": (0.5, 0.0, 0.75, 0.25),
    "rear_window": (0.75, 0.0, 1.0, 0.25),
    "front": (0.0, 0.5, 0.5, 0.75),
    "rear": (0.5, 0.5, 1.0, 0.75),
    "tyre": (0.0, 0.75, 0.25, 1.0),
    "underside": (0.25, 0.75, 0.5, 1.0),
    "skin": (0.5, 0.75, 0.75, 1.0),
    "cloth": (0.75, 0.75, 1.0, 1.0),
}


def car_atlas(rng: np.random.Generator, s: int) -> np.ndarray:
    rgb = np.zeros((s, s, 3), np.float32)
    alpha = np.ones((s, s), np.float32)

    def region(name: str) -> tuple[slice, slice]:
        u0, v0, u1, v1 = CAR_REGIONS[name]
        return slice(int(v0 * s), int(v1 * s)), slice(int(u0 * s), int(u1 * s))

    ys, xs = region("paint")
    rgb[ys, xs] = 0.85 + 0.02 * grain(rng, s, 2.0)[ys, xs, None]
    for name in ("windshield", "rear_window"):
        ys, xs = region(name)
        h, w = ys.stop - ys.start, xs.stop - xs.start
        rgb[ys, xs] = _glass(rng, h, w, np.array([0.12, 0.14, 0.16], np.float32), False) * 0.7
        alpha[ys, xs] = 0.0
        rgb[ys, xs][:4] = 0.05
        rgb[ys, xs][-4:] = 0.05
    ys, xs = region("side_windows")  # paint below a belt line, glass above with pillars
    h, w = ys.stop - ys.start, xs.stop - xs.start
    block = np.full((h, w, 3), 0.85, np.float32)
    a = np.ones((h, w), np.float32)
    g0, g1 = int(0.12 * h), int(0.9 * h)
    block[g0:g1] = 0.1
    a[g0:g1] = 0.0
    for xp in (0.0, 0.3, 0.62, 0.97):  # pillars
        block[g0:g1, int(xp * w):int(xp * w) + 8] = 0.85
        a[g0:g1, int(xp * w):int(xp * w) + 8] = 1.0
    rgb[ys, xs] = block
    alpha[ys, xs] = a
    ys, xs = region("front")
    h, w = ys.stop - ys.start, xs.stop - xs.start
    block = np.full((h, w, 3), 0.85, np.float32)
    a = np.ones((h, w), np.float32)
    block[int(0.45 * h):int(0.75 * h), int(0.3 * w):int(0.7 * w)] = 0.08  # grille
    a[int(0.45 * h):int(0.75 * h), int(0.3 * w):int(0.7 * w)] = 0.75
    for x0 in (0.04, 0.76):  # head lamps
        block[int(0.3 * h):int(0.5 * h), int(x0 * w):int((x0 + 0.2) * w)] = 0.95
        a[int(0.3 * h):int(0.5 * h), int(x0 * w):int((x0 + 0.2) * w)] = 0.5
    block[int(0.8 * h):int(0.92 * h), int(0.38 * w):int(0.62 * w)] = 0.95  # plate
    a[int(0.8 * h):int(0.92 * h), int(0.38 * w):int(0.62 * w)] = 0.6
    rgb[ys, xs] = block
    alpha[ys, xs] = a
    ys, xs = region("rear")
    block = np.full((h, w, 3), 0.85, np.float32)
    a = np.ones((h, w), np.float32)
    for x0 in (0.03, 0.79):  # tail lamps
        block[int(0.25 * h):int(0.45 * h), int(x0 * w):int((x0 + 0.18) * w)] = (0.7, 0.05, 0.04)
        a[int(0.25 * h):int(0.45 * h), int(x0 * w):int((x0 + 0.18) * w)] = 0.25
    block[int(0.55 * h):int(0.7 * h), int(0.36 * w):int(0.64 * w)] = 0.95
    a[int(0.55 * h):int(0.7 * h), int(0.36 * w):int(0.64 * w)] = 0.6
    block[int(0.85 * h):] = 0.12  # bumper
    a[int(0.85 * h):] = 0.6
    rgb[ys, xs] = block
    alpha[ys, xs] = a
    ys, xs = region("tyre")
    h, w = ys.stop - ys.start, xs.stop - xs.start
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(yy - h / 2, xx - w / 2) / (h / 2)
    tyre = np.where(r < 0.55, 0.6, 0.07).astype(np.float32)
    tyre = np.where((r < 0.55) & (((np.arctan2(yy - h / 2, xx - w / 2) * 5 / np.pi) % 2) < 0.4),
                    0.25, tyre)
    rgb[ys, xs] = tyre[..., None]
    alpha[ys, xs] = 0.6
    ys, xs = region("underside")
    rgb[ys, xs] = 0.05
    alpha[ys, xs] = 0.6
    ys, xs = region("skin")
    rgb[ys, xs] = np.array([0.8, 0.62, 0.5]) + 0.02 * grain(rng, s, 1.0)[ys, xs, None]
    alpha[ys, xs] = 0.6
    ys, xs = region("cloth")  # tintable fabric with a weave
    weave = 0.85 + 0.08 * ((np.add.outer(np.arange(s), np.arange(s)) % 6) < 3)
    rgb[ys, xs] = (weave[ys, xs] + 0.05 * grain(rng, s, 1.0)[ys, xs])[..., None]
    alpha[ys, xs] = 1.0
    return _to_u8(rgb, alpha)


def _sign_cell(cell: int, kind: int, rng: np.random.Generator) -> np.ndarray:
    """One (cell, cell, 3) traffic sign face on a grey backing."""
    img = np.full((cell, cell, 3), 140, np.uint8)  # cv2 text needs 8-bit canvases
    c = cell // 2
    r = int(cell * 0.46)
    red, white, blue = (190, 15, 15), (242, 242, 242), (13, 50, 150)
    black, green, yellow = (5, 5, 5), (13, 90, 38), (230, 190, 13)
    font = cv2.FONT_HERSHEY_SIMPLEX
    if kind == 0:  # stop
        pts = np.array([[c + r * np.cos(a), c + r * np.sin(a)] for a in
                        np.arange(8) * np.pi / 4 + np.pi / 8], np.int32)
        cv2.fillPoly(img, [pts], red)
        cv2.polylines(img, [pts], True, white, 3)
        cv2.putText(img, "STOP", (int(cell * 0.16), int(cell * 0.6)), font, cell / 130, white, 3)
    elif kind == 1:  # yield
        pts = np.array([[c - r, c - r * 0.7], [c + r, c - r * 0.7], [c, c + r]], np.int32)
        cv2.fillPoly(img, [pts], red)
        inner = ((pts - c) * 0.65 + c).astype(np.int32)
        cv2.fillPoly(img, [inner], white)
    elif kind in (2, 3):  # speed limits
        cv2.circle(img, (c, c), r, white, -1)
        cv2.circle(img, (c, c), r, red, max(cell // 10, 2))
        txt = ["30", "50"][kind - 2]
        cv2.putText(img, txt, (int(cell * 0.24), int(cell * 0.65)), font, cell / 80, black, 4)
    elif kind == 4:  # no entry
        cv2.circle(img, (c, c), r, red, -1)
        cv2.rectangle(img, (c - int(r * 0.7), c - r // 5), (c + int(r * 0.7), c + r // 5), white, -1)
    elif kind == 5:  # parking
        cv2.rectangle(img, (c - r, c - r), (c + r, c + r), blue, -1)
        cv2.putText(img, "P", (int(cell * 0.3), int(cell * 0.75)), font, cell / 45, white, 8)
    elif kind == 6:  # crossing
        cv2.rectangle(img, (c - r, c - r), (c + r, c + r), blue, -1)
        pts = np.array([[c - r * 0.8, c + r * 0.7], [c + r * 0.8, c + r * 0.7], [c, c - r * 0.8]],
                       np.int32)
        cv2.fillPoly(img, [pts], white)
        cv2.circle(img, (c, c - r // 6), r // 8, black, -1)
        cv2.line(img, (c, c), (c - r // 4, c + r // 2), black, 4)
    elif kind == 7:  # warning triangle
        pts = np.array([[c, c - r], [c + r, c + r * 0.75], [c - r, c + r * 0.75]], np.int32)
        cv2.fillPoly(img, [pts], red)
        cv2.fillPoly(img, [((pts - c) * 0.7 + c).astype(np.int32)], white)
        cv2.putText(img, "!", (c - cell // 16, c + r // 2), font, cell / 60, black, 5)
    elif kind == 8:  # one way arrow
        cv2.rectangle(img, (2, c - r // 2), (cell - 3, c + r // 2), black, -1)
        pts = np.array([[8, c - 6], [cell - 30, c - 6], [cell - 30, c - 16], [cell - 8, c],
                        [cell - 30, c + 16], [cell - 30, c + 6], [8, c + 6]], np.int32)
        cv2.fillPoly(img, [pts], white)
    elif kind == 9:  # bus stop
        cv2.circle(img, (c, c), r, yellow, -1)
        cv2.putText(img, "BUS", (int(cell * 0.2), int(cell * 0.6)), font, cell / 110, green, 3)
    else:  # street-name plates (green, white text)
        cv2.rectangle(img, (2, c - r // 2), (cell - 3, c + r // 2), green, -1)
        name = STREET_NAMES[(kind - 10) % len(STREET_NAMES)]
        cv2.putText(img, name, (6, c + r // 6), font, cell / 280, white, 2)
    return img.astype(np.float32) / 255.0


def signs(rng: np.random.Generator, s: int) -> np.ndarray:
    """4x4 atlas of traffic-sign faces (see _sign_cell for the order)."""
    cell = s // 4
    rgb = np.zeros((s, s, 3), np.float32)
    for k in range(16):
        r, c = divmod(k, 4)
        rgb[r * cell:(r + 1) * cell, c * cell:(c + 1) * cell] = _sign_cell(cell, k, rng)
    return _to_u8(rgb, 1.0)


def shop_signs(rng: np.random.Generator, s: int, words: tuple[str, ...]) -> np.ndarray:
    """4x4 atlas of shop fascia signs (4:1 panels with words, stripes, logos)."""
    cell = s // 4
    rgb = np.zeros((s, s, 3), np.float32)
    font_faces = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX,
                  cv2.FONT_HERSHEY_COMPLEX)
    for k in range(16):
        r, c = divmod(k, 4)
        bg = rng.uniform(0.05, 0.9, 3)
        fg = 1.0 - bg if rng.random() < 0.7 else rng.uniform(0.0, 1.0, 3)
        if np.abs(fg - bg).sum() < 0.8:
            fg = np.where(bg > 0.5, 0.05, 0.95)
        img = np.empty((cell, cell, 3), np.uint8)  # cv2 text needs 8-bit canvases
        img[:] = (bg * 255).astype(np.uint8)
        if rng.random() < 0.4:  # stripes
            for y in range(0, cell, 16):
                img[y:y + 4] = (bg * 0.7 * 255).astype(np.uint8)
        fg8 = tuple(int(v * 255) for v in fg)
        word = words[k % len(words)]
        face = font_faces[int(rng.integers(len(font_faces)))]
        scale = 1.0
        (tw, th), _ = cv2.getTextSize(word, face, scale, 2)
        scale = min(0.9 * cell / tw, 0.55 * cell / th)
        (tw, th), _ = cv2.getTextSize(word, face, scale, 2)
        org = ((cell - tw) // 2, (cell + th) // 2)
        cv2.putText(img, word, org, face, scale, fg8,
                    max(int(scale * 2), 2), lineType=cv2.LINE_AA)
        if rng.random() < 0.5:  # a logo disc
            cv2.circle(img, (int(cell * 0.12), cell // 2), cell // 10, fg8, -1)
        rgb[r * cell:(r + 1) * cell, c * cell:(c + 1) * cell] = img.astype(np.float32) / 255.0
    return _to_u8(rgb, 1.0)


def metal(rng: np.random.Generator, s: int) -> np.ndarray:
    v = 0.55 + 0.05 * grain(rng, s, 1.5) + 0.08 * (fbm(rng, s, 2, 4) - 0.5)
    rust = np.clip(fbm(rng, s, 4, 3) - 0.75, 0, 1) * 2
    rgb = np.stack([v, v, v * 1.02], -1) * (1 - rust[..., None]) + rust[..., None] * \
        np.array([0.45, 0.25, 0.12])
    return _to_u8(rgb, 1.0)


def paint(rng: np.random.Generator, s: int) -> np.ndarray:
    """Road paint (white; the mesh tints yellow lines), worn where the aggregate shows."""
    wear = fbm(rng, s, 8, 4)
    v = 0.88 - 0.35 * np.clip(wear - 0.55, 0, 1) * 2 + 0.03 * grain(rng, s, 0.7)
    holes = (rng.random((s, s)) < 0.02).astype(np.float32)
    v -= 0.4 * np.clip(periodic_blur(holes, 0.6) * 3, 0, 1)
    rgb = np.repeat(v[..., None], 3, -1)
    return _to_u8(rgb, 1.0)


def snow(rng: np.random.Generator, s: int) -> np.ndarray:
    v = 0.9 + 0.04 * (fbm(rng, s, 4, 5) - 0.5) + 0.02 * grain(rng, s, 0.8)
    sparkle = (rng.random((s, s)) < 0.003).astype(np.float32) * 0.1
    rgb = np.stack([v * 0.97, v * 0.99, v], -1) + sparkle[..., None]
    return _to_u8(rgb, 1.0)


def noise_layer(rng: np.random.Generator, s: int) -> np.ndarray:
    """R low, G mid, B high frequency noise; A puddle mask (thresholded low noise)."""
    low = fbm(rng, s, 2, 3)
    mid = fbm(rng, s, 8, 3)
    high = fbm(rng, s, 32, 2)
    puddle = np.clip((fbm(rng, s, 4, 4) - 0.55) * 6, 0, 1)
    out = np.stack([low, mid, high, puddle], -1)
    return (out * 255 + 0.5).astype(np.uint8)


def cloth(rng: np.random.Generator, s: int) -> np.ndarray:
    weave = 0.85 + 0.08 * ((np.add.outer(np.arange(s), np.arange(s)) % 6) < 3)
    v = weave + 0.05 * grain(rng, s, 1.0)
    return _to_u8(np.repeat(v[..., None], 3, -1), 1.0)


def awning(rng: np.random.Generator, s: int) -> np.ndarray:
    """Striped canvas; white stripes keep white, coloured stripes take the building's tint."""
    x = np.arange(s)
    stripe = ((x // (s // 8)) % 2 == 0)[None, :].repeat(s, 0)
    v = 0.85 + 0.04 * grain(rng, s, 1.0)
    rgb = np.repeat(v[..., None], 3, -1)
    alpha = np.where(stripe, 1.0, 0.5).astype(np.float32)
    rgb[int(0.88 * s):] *= 0.8  # valance hem
    return _to_u8(rgb, alpha)


def build_textures(seed: int, size: int = 512, asphalt_cracks: int = 5, asphalt_patches: int = 1,
                   paving_slabs: int = 8,
                   brick_colors: tuple[tuple[float, float, float], ...] = BRICK_COLORS) -> TextureSet:
    """All layers, deterministic in ``seed``; ``size`` a power of two >= 64. The other arguments
    are the town style's texture families (TownConfig keys of the same names)."""
    if size < 64 or size & (size - 1):
        raise ValueError(f"texture size must be a power of two >= 64, got {size}")
    makers = {
        "asphalt": lambda r, s: asphalt(r, s, asphalt_cracks, asphalt_patches),
        "paving": lambda r, s: paving(r, s, paving_slabs), "concrete": concrete, "grass": grass, "soil": soil,
        "brick_windows_a": lambda r, s: brick_windows(r, s, 0, brick_colors),
        "brick_windows_b": lambda r, s: brick_windows(r, s, 1, brick_colors),
        "plaster_windows_a": lambda r, s: plaster_windows(r, s, 0),
        "plaster_windows_b": lambda r, s: plaster_windows(r, s, 1),
        "office_windows": office_windows,
        "shopfront_a": lambda r, s: shopfront(r, s, 0),
        "shopfront_b": lambda r, s: shopfront(r, s, 1),
        "residential_ground": residential_ground, "side_wall": side_wall,
        "brick_plain": brick_plain, "roof": roof, "bark": bark,
        "leaves": lambda r, s: leaves(r, s, False), "hedge": lambda r, s: leaves(r, s, True),
        "car": car_atlas, "signs": signs,
        "shop_signs_a": lambda r, s: shop_signs(r, s, SIGN_WORDS[:16]),
        "shop_signs_b": lambda r, s: shop_signs(r, s, SIGN_WORDS[16:]),
        "metal": metal, "paint": paint, "snow": snow, "noise": noise_layer, "cloth": cloth,
        "awning": awning,
    }
    out = np.empty((len(LAYERS), size, size, 4), np.uint8)
    for i, name in enumerate(LAYERS):
        # One child generator per layer: a layer's look does not depend on the others.
        rng = np.random.default_rng([seed, i])
        out[i] = makers[name](rng, size)
    return TextureSet(out)
