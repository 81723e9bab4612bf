"""Procedural textures for the synthetic scenes: multi-scale value noise and patterns, baked
into 2D texel images (one per surface) and sampled bilinearly.

Everything is defined in metres on the surface, so a texture looks the same at any image
resolution. Content is band-limited on purpose (finest noise lattice 2.5 cm, pattern edges one
texel wide) so that 2x2 supersampled ray casting at 320x240 and above does not alias.

A texture image ``img`` has shape (rows, cols, 3), float32 albedo in [0, 1]; a surface point
with surface coordinates (a, b) metres lies at texel column ``a * scale_a - 0.5`` and row
``b * scale_b - 0.5`` (texel centres at integer coordinates). Textures marked ``wrap`` repeat
along a (cylinders, spheres, capsules: a is the arc length around the axis).
"""

from __future__ import annotations

import colorsys
import math

import numpy as np

#: nominal texel size (metres)
TEXEL_M: float = 0.01
#: noise lattice spacings (metres) and relative amplitudes of the default fractal noise
FBM_SCALES: tuple[float, ...] = (0.8, 0.4, 0.2, 0.1, 0.05, 0.025)
FBM_GAINS: tuple[float, ...] = (1.0, 0.85, 0.75, 0.65, 0.6, 0.55)


# --- noise ------------------------------------------------------------------------------------

#: mean std of Catmull-Rom interpolated unit-Gaussian lattice noise in 2D (~0.87 per axis)
_CR_STD: float = 0.75


def _catmull_rom_taps(n_out: int, step: float, n_lat: int, periodic: bool):
    """Interpolation taps: texel centre i sits at lattice coordinate (i + 0.5) * step (+1 when
    not periodic, so that tap -1 exists) -> (idx (n_out, 4), weights (n_out, 4))."""
    pos = (np.arange(n_out) + 0.5) * step + (0.0 if periodic else 1.0)
    i0 = np.floor(pos).astype(np.int64)
    f = (pos - i0)[:, None]
    f2, f3 = f * f, f * f * f
    w = np.concatenate([-0.5 * f3 + f2 - 0.5 * f,
                        1.5 * f3 - 2.5 * f2 + 1.0,
                        -1.5 * f3 + 2.0 * f2 + 0.5 * f,
                        0.5 * f3 - 0.5 * f2], axis=1).astype(np.float32)
    idx = i0[:, None] + np.arange(-1, 3)[None, :]
    idx = idx % n_lat if periodic else np.clip(idx, 0, n_lat - 1)
    return idx, w


def _interp_rows(lattice: np.ndarray, taps) -> np.ndarray:
    idx, w = taps
    return (lattice[idx[:, 0]] * w[:, 0:1] + lattice[idx[:, 1]] * w[:, 1:2]
            + lattice[idx[:, 2]] * w[:, 2:3] + lattice[idx[:, 3]] * w[:, 3:4])


def value_noise(rng: np.random.Generator, shape: tuple[int, int], texel: tuple[float, float],
                scale: tuple[float, float], wrap: bool = False) -> np.ndarray:
    """(rows, cols) Catmull-Rom interpolated lattice noise, about unit std. texel = (row, col) texel
    size in metres, scale = (row, col) lattice spacing in metres; wrap: periodic along cols
    (the lattice then has a whole number of cells around)."""
    rows, cols = shape
    n_r = int(math.ceil(rows * texel[0] / scale[0])) + 4
    if wrap:
        n_c = max(3, int(round(cols * texel[1] / scale[1])))
        step_c = n_c / cols
    else:
        n_c = int(math.ceil(cols * texel[1] / scale[1])) + 4
        step_c = texel[1] / scale[1]
    lattice = rng.standard_normal((n_r, n_c), dtype=np.float32)
    out = _interp_rows(lattice, _catmull_rom_taps(rows, texel[0] / scale[0], n_r, False))
    out = _interp_rows(np.ascontiguousarray(out.T), _catmull_rom_taps(cols, step_c, n_c, wrap)).T
    # a fixed normalisation (not the sample std, which is unstable on small textures)
    return np.ascontiguousarray(out / _CR_STD, dtype=np.float32)


def fbm(rng: np.random.Generator, shape, texel, wrap: bool = False, scales=FBM_SCALES,
        gains=FBM_GAINS, stretch: float = 1.0) -> np.ndarray:
    """Fractal sum of value noise octaves, about unit std. stretch > 1 elongates features along cols
    (wood grain)."""
    acc = np.zeros(shape, np.float32)
    for s, g in zip(scales, gains):
        acc += g * value_noise(rng, shape, texel, (s, s * stretch), wrap)
    return acc / np.float32(math.sqrt(sum(g * g for g in gains)))


# --- helpers ----------------------------------------------------------------------------------

def _smooth(x: np.ndarray, width: float) -> np.ndarray:
    """Soft step 0 -> 1 around x = 0 over +-width (anti-aliased pattern edges)."""
    return np.clip(0.5 + 0.5 * x / width, 0.0, 1.0)


def random_color(rng: np.random.Generator, sat=(0.25, 0.7), val=(0.35, 0.85),
                 hue: float | None = None) -> np.ndarray:
    h = rng.uniform() if hue is None else hue
    return np.array(colorsys.hsv_to_rgb(h, rng.uniform(*sat), rng.uniform(*val)), np.float32)


def _coords(shape, texel):
    rows, cols = shape
    b = (np.arange(rows, dtype=np.float32) + 0.5) * texel[0]
    a = (np.arange(cols, dtype=np.float32) + 0.5) * texel[1]
    return a[None, :], b[:, None]


def _mix(c0, c1, w):
    w = w[..., None]
    return c0 * (1.0 - w) + c1 * w


def _lum_noise(rng, shape, texel, wrap, amp):
    return 1.0 + amp * fbm(rng, shape, texel, wrap)[..., None]


# --- materials: (rng, shape, texel, wrap, **kw) -> (rows, cols, 3) albedo ----------------------

def _speckle(rng, shape, texel, wrap, scale=0.02, density=1.7):
    """Sparse soft spots (stucco, dirt): 0 background, up to 1 inside a spot."""
    n = value_noise(rng, shape, texel, (scale, scale), wrap)
    return np.clip((n - density) / 0.5, 0.0, 1.0)


def plaster(rng, shape, texel, wrap=False, base=None):
    """Painted wall: two tones mixed by fractal noise, fine grain, dark and light specks."""
    c0 = random_color(rng) if base is None else np.asarray(base, np.float32)
    c1 = np.clip(c0 * rng.uniform(0.55, 0.8) + rng.uniform(-0.12, 0.12, 3), 0.03, 0.97)
    w = _smooth(fbm(rng, shape, texel, wrap), 1.2)
    img = _mix(c0, c1, w) * _lum_noise(rng, shape, texel, wrap, 0.2)
    img *= (1.0 - 0.45 * _speckle(rng, shape, texel, wrap))[..., None]
    img = _mix(img, np.broadcast_to(np.float32(0.92), img.shape), 0.5 * _speckle(rng, shape, texel, wrap, 0.03))
    return img


def bricks(rng, shape, texel, wrap=False, size=(0.24, 0.075), mortar=0.011):
    """Running-bond brick wall: per-brick tone, rough noise, mortar joints."""
    a, b = _coords(shape, texel)
    bw, bh = size
    row = np.floor(b / bh)
    aa = a / bw + 0.5 * (row % 2)
    col = np.floor(aa)
    fa, fb = aa - col, (b / bh) % 1.0
    edge = np.minimum(np.minimum(fa, 1 - fa) * bw, np.minimum(fb, 1 - fb) * bh)
    in_brick = _smooth(edge - mortar / 2.0, texel[0] * 0.7)
    c0 = random_color(rng, sat=(0.45, 0.75), val=(0.4, 0.7), hue=rng.uniform(0.0, 0.08))
    jitter = (np.sin(row * 91.7 + col * 47.3) * 43758.5453) % 1.0  # per-brick hash in [0, 1)
    tone = (0.7 + 0.55 * jitter)[..., None] * c0
    img = tone * _lum_noise(rng, shape, texel, wrap, 0.16)
    img *= (1.0 - 0.4 * _speckle(rng, shape, texel, wrap, 0.02, 1.5))[..., None]
    mortar_c = random_color(rng, sat=(0.0, 0.1), val=(0.6, 0.8))
    return _mix(np.broadcast_to(mortar_c, img.shape) * _lum_noise(rng, shape, texel, wrap, 0.1),
                img, np.broadcast_to(in_brick, shape))


def wallpaper(rng, shape, texel, wrap=False):
    """Vertical stripes of varying width with a dotted motif and noise."""
    a, b = _coords(shape, texel)
    period = rng.uniform(0.12, 0.2)
    c0, c1 = random_color(rng), random_color(rng)
    phase = (a / period) % 1.0
    stripe = _smooth(np.abs(phase - 0.5)[:, :] - 0.22, 0.5 * texel[1] / period)
    stripe = np.broadcast_to(stripe, shape)
    img = _mix(c0, c1, stripe)
    # dots: a lattice of soft discs, every other row shifted
    dp = period / 2.0
    row = np.floor(b / dp)
    da = ((a / dp + 0.5 * (row % 2)) % 1.0) - 0.5
    db = ((b / dp) % 1.0) - 0.5
    r = np.sqrt(da * da + db * db) * dp
    dot = 1.0 - _smooth(r - 0.018, texel[0])
    dot_c = random_color(rng, val=(0.1, 0.5))
    img = _mix(img, np.broadcast_to(dot_c, img.shape), dot * 0.85)
    return img * _lum_noise(rng, shape, texel, wrap, 0.14)


def tiles(rng, shape, texel, wrap=False, size=None):
    """Square tiles with grout lines, per-tile tone and marbled noise."""
    a, b = _coords(shape, texel)
    size = rng.uniform(0.28, 0.42) if size is None else size
    grout = 0.012
    ia, ib = np.floor(a / size), np.floor(b / size)
    fa, fb = (a / size) % 1.0, (b / size) % 1.0
    edge = np.minimum(np.minimum(fa, 1.0 - fa), np.minimum(fb, 1.0 - fb)) * size
    in_tile = _smooth(edge - grout / 2.0, texel[0] * 0.7)
    palette = np.stack([random_color(rng) for _ in range(3)])
    h = (ia * 73856093.0 + ib * 19349663.0) % 3.0  # deterministic tile index -> palette entry
    tone = palette[h.astype(np.int64)]
    marble = fbm(rng, shape, texel, wrap, stretch=2.0)
    img = tone * (1.0 + 0.22 * marble[..., None])
    grout_c = random_color(rng, sat=(0.0, 0.15), val=(0.15, 0.35))
    return _mix(np.broadcast_to(grout_c, img.shape), img, in_tile)


def wood(rng, shape, texel, wrap=False, plank=None, base=None):
    """Planks along cols: per-plank tone, stretched grain, dark gaps."""
    a, b = _coords(shape, texel)
    plank = rng.uniform(0.1, 0.18) if plank is None else plank
    c0 = random_color(rng, sat=(0.35, 0.65), val=(0.35, 0.75),
                      hue=rng.uniform(0.04, 0.11)) if base is None else np.asarray(base, np.float32)
    ib = np.floor(b / plank)
    fb = (b / plank) % 1.0
    gap = np.minimum(fb, 1.0 - fb) * plank
    tone = 1.0 + 0.25 * np.sin(ib * 12.9898 + 4.1) * np.cos(ib * 78.233)
    grain = fbm(rng, shape, texel, wrap, scales=(0.4, 0.12, 0.05, 0.025),
                gains=(1.0, 0.9, 0.8, 0.7), stretch=6.0)
    img = c0 * tone[..., None] * (1.0 + 0.3 * grain[..., None])
    knots = _speckle(rng, shape, texel, wrap, 0.03, 1.9)
    img *= (1.0 - 0.5 * knots)[..., None]
    img = img * (0.45 + 0.55 * _smooth(gap - 0.004, texel[0] * 0.7))[..., None]
    return np.broadcast_to(img, (*shape, 3)).copy()


def fabric(rng, shape, texel, wrap=False):
    """Woven check (tartan-like crossing stripes) with noise."""
    a, b = _coords(shape, texel)
    p = rng.uniform(0.06, 0.1)
    c0, c1, c2 = random_color(rng), random_color(rng), random_color(rng, val=(0.15, 0.4))
    sa = _smooth(np.abs(((a / p) % 1.0) - 0.5) - 0.25, texel[1] / p)
    sb = _smooth(np.abs(((b / p) % 1.0) - 0.5) - 0.25, texel[0] / p)
    sa, sb = np.broadcast_to(sa, shape), np.broadcast_to(sb, shape)
    img = _mix(_mix(c0, c1, sa), c2, sb * 0.6)
    return img * _lum_noise(rng, shape, texel, wrap, 0.15)


def books(rng, shape, texel, wrap=False, shelf=0.36, board=0.025):
    """Front of a bookshelf: rows of book spines of random width, height and colour."""
    rows, cols = shape
    a, b = _coords(shape, texel)
    a, b = a[0], b[:, 0]
    frame_c = random_color(rng, sat=(0.3, 0.6), val=(0.25, 0.5), hue=0.07)
    img = np.empty((rows, cols, 3), np.float32)
    img[:] = frame_c
    height, width = rows * texel[0], cols * texel[1]
    z = board
    while z < height - board:
        top = min(z + shelf - board, height - board)
        r0, r1 = int(z / texel[0]), min(rows, int(math.ceil(top / texel[0])) + 1)
        img[r0:r1] *= 0.45  # dark back of the shelf between and above the books
        x = board
        while x < width - board:
            w = rng.uniform(0.018, 0.06)
            h = rng.uniform(0.6, 0.95) * (top - z)
            x1 = min(x + w, width - board)
            c0, c1 = int(x / texel[1]), min(cols, int(math.ceil(x1 / texel[1])) + 1)
            aa, bb = a[c0:c1][None, :], b[r0:r1][:, None]
            c = random_color(rng, sat=(0.3, 0.85), val=(0.25, 0.9))
            in_a = _smooth(np.minimum(aa - x, x1 - aa) - 0.002, texel[1] * 0.6)
            in_b = _smooth(np.minimum(bb - z, z + h - bb), texel[0] * 0.6)
            band = (rng.uniform() < 0.5) * _smooth(0.012 - np.abs(bb - (z + 0.75 * h)), texel[0])
            spine = c * (1.0 - 0.45 * band)[..., None]
            m = (in_a * in_b)[..., None]
            sub = img[r0:r1, c0:c1]
            img[r0:r1, c0:c1] = sub * (1.0 - m) + spine * m
            x = x1 + rng.uniform(0.0, 0.006)
        z = top + board
    return img * _lum_noise(rng, shape, texel, wrap, 0.08)


def painted(rng, shape, texel, wrap=False, base=None):
    """Painted metal / plastic: base colour, fine speckle, a few scratches."""
    c0 = random_color(rng, sat=(0.4, 0.8), val=(0.4, 0.85)) if base is None else base
    a, b = _coords(shape, texel)
    img = np.broadcast_to(np.asarray(c0, np.float32), (*shape, 3)) * _lum_noise(rng, shape, texel, wrap, 0.2)
    # diagonal stripes (like a label band)
    p = rng.uniform(0.08, 0.14)
    s = _smooth(np.abs((((a + b) / p) % 1.0) - 0.5) - 0.3, 1.5 * texel[0] / p)
    c1 = random_color(rng)
    return _mix(img, np.broadcast_to(c1, img.shape), np.broadcast_to(s, shape) * 0.7)


def ceiling(rng, shape, texel, wrap=False):
    """Ceiling panels: light tone, grid lines every ~0.6 m, low-contrast noise."""
    a, b = _coords(shape, texel)
    p = 0.6
    fa, fb = (a / p) % 1.0, (b / p) % 1.0
    edge = np.minimum(np.minimum(fa, 1 - fa), np.minimum(fb, 1 - fb)) * p
    line = 1.0 - _smooth(edge - 0.01, texel[0] * 0.7)
    c0 = random_color(rng, sat=(0.02, 0.12), val=(0.75, 0.9))
    img = np.broadcast_to(c0, (*shape, 3)) * _lum_noise(rng, shape, texel, wrap, 0.12)
    return img * (1.0 - 0.45 * line)[..., None]


def poster(rng, shape, texel, wrap=False):
    """A colourful abstract picture: saturated colour noise with discs and bars."""
    a, b = _coords(shape, texel)
    img = np.stack([fbm(rng, shape, texel, wrap, scales=(0.3, 0.15, 0.07, 0.035),
                        gains=(1.0, 0.7, 0.5, 0.4)) for _ in range(3)], axis=-1)
    img = 0.5 + 0.22 * img
    for _ in range(int(rng.integers(4, 8))):
        ca = rng.uniform(0, shape[1] * texel[1])
        cb = rng.uniform(0, shape[0] * texel[0])
        r = rng.uniform(0.04, 0.15)
        d = np.sqrt((a - ca) ** 2 + (b - cb) ** 2)
        m = 1.0 - _smooth(d - r, texel[0])
        img = _mix(img, np.broadcast_to(random_color(rng, sat=(0.6, 1.0)), img.shape), m)
    return img


def clothes(rng, shape, texel, wrap=True, height=1.8, skin=None):
    """A person-like capsule, rows = height above the feet (b), cols = around (a): shoes,
    trousers, a striped shirt; (the head is its own part)."""
    a, b = _coords(shape, texel)
    b = np.broadcast_to(b, shape)
    trousers = random_color(rng, sat=(0.2, 0.6), val=(0.15, 0.45))
    shirt0, shirt1 = random_color(rng, sat=(0.4, 0.9)), random_color(rng, sat=(0.2, 0.6))
    shoes = random_color(rng, sat=(0.0, 0.3), val=(0.05, 0.25))
    p = rng.uniform(0.05, 0.09)
    stripes = _smooth(np.abs(((b / p) % 1.0) - 0.5) - 0.25, texel[0] / p)
    shirt = _mix(shirt0, shirt1, stripes)
    waist = 0.52 * height
    img = _mix(np.broadcast_to(trousers, (*shape, 3)), shirt, _smooth(b - waist, texel[0]))
    img = _mix(np.broadcast_to(shoes, img.shape), img, _smooth(b - 0.08 * height, texel[0]))
    # a front logo patch (around a = 0) for rotation cues
    perim = shape[1] * texel[1]
    da = np.minimum(a, perim - a)
    logo = (1.0 - _smooth(da - 0.06, texel[1])) * (1.0 - _smooth(np.abs(b - 0.7 * height) - 0.06, texel[0]))
    img = _mix(img, np.broadcast_to(random_color(rng, sat=(0.7, 1.0), val=(0.7, 1.0)), img.shape),
               np.broadcast_to(logo, shape))
    return img * _lum_noise(rng, shape, texel, wrap, 0.18)


def head(rng, shape, texel, wrap=True):
    """Head: skin tone, hair on top and back, darker eye band at the front."""
    a, b = _coords(shape, texel)
    b = np.broadcast_to(b, shape)
    h = shape[0] * texel[0]
    perim = shape[1] * texel[1]
    skin = random_color(rng, sat=(0.3, 0.55), val=(0.45, 0.85), hue=rng.uniform(0.03, 0.09))
    hair = random_color(rng, sat=(0.2, 0.7), val=(0.05, 0.35), hue=rng.uniform(0.0, 0.12))
    da = np.minimum(a, perim - a)  # arc distance from the front
    hair_line = np.where(da < 0.25 * perim, 0.72 * h, 0.35 * h)
    img = _mix(np.broadcast_to(skin, (*shape, 3)), hair, _smooth(b - hair_line, 0.02))
    eyes = (1.0 - _smooth(np.abs(b - 0.55 * h) - 0.012, texel[0])) * (1.0 - _smooth(da - 0.07, texel[1]))
    img = _mix(img, np.broadcast_to(skin * 0.4, img.shape), eyes)
    return img * _lum_noise(rng, shape, texel, wrap, 0.1)


def ball(rng, shape, texel, wrap=True):
    """A football-like ball: bold coloured patches (for visible rolling)."""
    img = np.stack([fbm(rng, shape, texel, wrap, scales=(0.12, 0.06, 0.03), gains=(1, 0.6, 0.4))
                    for _ in range(2)], axis=-1)
    c0, c1, c2 = random_color(rng, sat=(0.6, 1.0)), random_color(rng, sat=(0.6, 1.0)), random_color(rng)
    w0 = _smooth(img[..., 0], 0.15)
    w1 = _smooth(img[..., 1] - 0.3, 0.15)
    return _mix(_mix(np.broadcast_to(c0, (*shape, 3)), c1, w0), c2, w1)


MATERIALS = {
    "plaster": plaster, "bricks": bricks, "wallpaper": wallpaper, "tiles": tiles, "wood": wood, "fabric": fabric,
    "books": books, "painted": painted, "ceiling": ceiling, "poster": poster,
    "clothes": clothes, "head": head, "ball": ball,
}


def paste(img: np.ndarray, patch: np.ndarray, a0: float, b0: float, texel) -> None:
    """Paste ``patch`` (rows, cols, 3) into ``img`` with its corner at surface coords (a0, b0)
    metres, with a thin dark frame (pictures on walls)."""
    r0 = int(round(b0 / texel[0]))
    c0 = int(round(a0 / texel[1]))
    r1 = min(r0 + patch.shape[0], img.shape[0])
    c1 = min(c0 + patch.shape[1], img.shape[1])
    if r1 <= r0 or c1 <= c0:
        return
    p = patch[: r1 - r0, : c1 - c0].copy()
    p[:2], p[-2:], p[:, :2], p[:, -2:] = 0.08, 0.08, 0.08, 0.08
    img[r0:r1, c0:c1] = p


# --- atlas ------------------------------------------------------------------------------------

class TextureAtlas:
    """All texture images of a scene in one flat texel array, sampled bilinearly by id.

    ``add(img, extent_a, extent_b, wrap)`` registers an image that spans extent_a metres along
    its cols and extent_b along its rows and returns its id; ``finalize()`` packs them.
    """

    def __init__(self):
        self._imgs: list[np.ndarray] = []
        self._meta: list[tuple[float, float, bool]] = []
        self.texels = None

    def add(self, img: np.ndarray, extent_a: float, extent_b: float, wrap: bool = False) -> int:
        img = np.clip(np.asarray(img, np.float32), 0.0, 1.0)
        self._imgs.append(img)
        self._meta.append((img.shape[1] / extent_a, img.shape[0] / extent_b, wrap))
        return len(self._imgs) - 1

    def prefilter(self, sigma_m: float) -> None:
        """Gaussian-blur every image by sigma_m metres (for low image resolutions)."""
        import cv2

        for i, img in enumerate(self._imgs):
            sa, sb, _ = self._meta[i]
            if sigma_m * min(sa, sb) > 0.35:
                self._imgs[i] = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma_m * sa,
                                                 sigmaY=sigma_m * sb,
                                                 borderType=cv2.BORDER_REFLECT)

    def finalize(self) -> "TextureAtlas":
        """Pack: every image gets a one-texel border (edge copies, or the opposite column for
        wrapped textures) so that bilinear taps never need clamping or wrapping, and is stored
        as RGBA float32 viewed as complex128 (one 16-byte gather per tap)."""
        padded = []
        for img, (_, _, wrap) in zip(self._imgs, self._meta):
            p = np.pad(img, ((1, 1), (0, 0), (0, 0)), mode="edge")
            if wrap:
                p = np.concatenate([p[:, -1:], p, p[:, :1]], axis=1)
            else:
                p = np.pad(p, ((0, 0), (1, 1), (0, 0)), mode="edge")
            padded.append(p)
        sizes = [p.shape[0] * p.shape[1] for p in padded]
        self.offset = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32)
        self.stride = np.array([p.shape[1] for p in padded], np.int32)
        self.rows = np.array([p.shape[0] - 2 for p in padded], np.int32)
        self.cols = np.array([p.shape[1] - 2 for p in padded], np.int32)
        self.scale_a = np.array([m[0] for m in self._meta], np.float32)
        self.scale_b = np.array([m[1] for m in self._meta], np.float32)
        self.wrap = np.array([m[2] for m in self._meta], bool)
        rgba = np.zeros((sum(sizes), 4), np.float32)
        rgba[:, :3] = np.concatenate([p.reshape(-1, 3) for p in padded])
        self.texels = rgba
        self._packed = rgba.view(np.complex128).ravel()
        self._imgs = []
        return self

    def sample(self, tid: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(N,) texture ids and surface coords (metres; for wrapped textures a in [0, extent])
        -> (N, 3) bilinear albedo. Coordinates outside the image repeat its edge."""
        tid = np.asarray(tid)
        x = np.asarray(a, np.float32) * self.scale_a[tid] + np.float32(0.5)
        y = np.asarray(b, np.float32) * self.scale_b[tid] + np.float32(0.5)
        cols = self.cols[tid]
        x = np.clip(x, 0.0, cols + 0.999).astype(np.float32)
        y = np.clip(y, 0.0, self.rows[tid] + 0.999).astype(np.float32)
        xf = np.floor(x)
        yf = np.floor(y)
        fx = (x - xf)[:, None]
        fy = (y - yf)[:, None]
        x0 = xf.astype(np.int32)
        y0 = yf.astype(np.int32)
        stride = self.stride[tid]
        i00 = self.offset[tid] + y0 * stride + x0
        i10 = i00 + stride
        t = self._packed
        g00 = np.take(t, i00).view(np.float32).reshape(-1, 4)
        g01 = np.take(t, i00 + 1).view(np.float32).reshape(-1, 4)
        g10 = np.take(t, i10).view(np.float32).reshape(-1, 4)
        g11 = np.take(t, i10 + 1).view(np.float32).reshape(-1, 4)
        top = g00 + (g01 - g00) * fx
        bot = g10 + (g11 - g10) * fx
        return (top + (bot - top) * fy)[:, :3]
