"""Procedural textures (pure numpy), so rendered images are not flat colours.

Every function returns an ``uint8`` array of shape ``(size, size, 3)`` in row-major image order
(row 0 is the top of the image). Textures tile seamlessly where noted; they are mapped with UVs in
metres divided by the texture's physical tile size (see :data:`TILE_SIZE_M`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from traj_vln_mj.errors import UnknownNameError

RGB = tuple[int, int, int]


def _value_noise(size: int, cells: int, rng: np.random.Generator) -> np.ndarray:
    """Tileable smooth value noise in [0, 1], shape (size, size), ``cells`` lattice cells a side."""
    lattice = rng.random((cells, cells))
    t = np.arange(size) * cells / size
    i0 = np.floor(t).astype(int)
    f = t - i0
    f = f * f * (3.0 - 2.0 * f)
    i1 = (i0 + 1) % cells
    rows0 = lattice[i0][:, i0] * (1 - f)[None, :] + lattice[i0][:, i1] * f[None, :]
    rows1 = lattice[i1][:, i0] * (1 - f)[None, :] + lattice[i1][:, i1] * f[None, :]
    return rows0 * (1 - f)[:, None] + rows1 * f[:, None]


def fractal_noise(size: int, seed: int, octaves: int = 4, base_cells: int = 4) -> np.ndarray:
    """Tileable fractal (fBm) value noise in [0, 1], shape (size, size)."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((size, size))
    amp, total = 1.0, 0.0
    for o in range(octaves):
        acc += amp * _value_noise(size, base_cells * 2**o, rng)
        total += amp
        amp *= 0.5
    return acc / total


def _tint(gray: np.ndarray, color: RGB, contrast: float) -> np.ndarray:
    """Map gray in [0, 1] to colour * (1 + contrast * (gray - 0.5)), clipped to uint8."""
    c = np.asarray(color, float)[None, None, :]
    img = c * (1.0 + contrast * (gray[..., None] - 0.5))
    return np.clip(img, 0, 255).astype(np.uint8)


def wood_floor(size: int = 512, color: RGB = (150, 105, 65), seed: int = 0) -> np.ndarray:
    """Wood planks: 4 planks across the tile, staggered joints, grain streaks, dark seams."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    planks = 4
    plank = np.floor(y * planks).astype(int)
    offset = rng.random(planks)[plank]
    along = (x + offset) % 1.0
    grain = fractal_noise(size, seed + 1, octaves=3, base_cells=4)
    streak = 0.5 + 0.5 * np.sin(2 * np.pi * (y * planks * 6 + 3 * grain))
    shade = rng.uniform(0.8, 1.15, planks)[plank]
    gray = 0.55 * streak + 0.45 * grain
    img = _tint(gray, color, 0.6).astype(float) * shade[..., None]
    seam = ((y * planks) % 1.0 < 0.03) | (np.abs(along - 0.5) < 0.006)
    img[seam] *= 0.45
    return np.clip(img, 0, 255).astype(np.uint8)


def tiles(size: int = 512, color: RGB = (205, 205, 198), n: int = 4, seed: int = 0) -> np.ndarray:
    """Square tiles (``n`` x ``n`` per texture) with grout lines and per-tile colour variation."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    ti, tj = np.floor(y * n).astype(int), np.floor(x * n).astype(int)
    var = rng.uniform(0.88, 1.08, (n, n))[ti, tj]
    noise = fractal_noise(size, seed + 2, octaves=3, base_cells=8)
    img = _tint(noise, color, 0.25).astype(float) * var[..., None]
    grout = ((y * n) % 1.0 < 0.025) | ((x * n) % 1.0 < 0.025)
    img[grout] = (120, 118, 112)
    return np.clip(img, 0, 255).astype(np.uint8)


def wallpaper(size: int = 256, color: RGB = (220, 210, 185), seed: int = 0) -> np.ndarray:
    """Wallpaper: vertical stripes plus soft noise and a small repeating dot pattern."""
    y, x = np.mgrid[0:size, 0:size] / size
    noise = fractal_noise(size, seed + 3, octaves=4, base_cells=4)
    stripes = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * x * 8))
    dots = ((((x * 8) % 1.0) - 0.5) ** 2 + (((y * 8) % 1.0) - 0.5) ** 2) < 0.02
    gray = 0.35 * stripes + 0.5 * noise + 0.15 * dots
    return _tint(gray, color, 0.35)


def fabric(size: int = 256, color: RGB = (90, 110, 150), seed: int = 0) -> np.ndarray:
    """Woven fabric: fine cross-hatch weave modulated by noise."""
    y, x = np.mgrid[0:size, 0:size] / size
    weave = 0.5 + 0.25 * np.sin(2 * np.pi * x * 64) + 0.25 * np.sin(2 * np.pi * y * 64)
    noise = fractal_noise(size, seed + 4, octaves=3, base_cells=4)
    return _tint(0.5 * weave + 0.5 * noise, color, 0.5)


def rug(size: int = 256, color: RGB = (150, 40, 45), seed: int = 0) -> np.ndarray:
    """Rug: border bands and a diamond pattern (one texture spans the whole rug)."""
    y, x = np.mgrid[0:size, 0:size] / size
    edge = np.minimum(np.minimum(x, 1 - x), np.minimum(y, 1 - y))
    diamond = (np.abs(x - 0.5) + np.abs(y - 0.5)) * 6 % 1.0 < 0.5
    noise = fractal_noise(size, seed + 5, octaves=3, base_cells=8)
    gray = 0.3 + 0.4 * diamond + 0.3 * noise
    img = _tint(gray, color, 0.8).astype(float)
    band = (edge < 0.08) & (edge > 0.04)
    img[band] = (225, 200, 140)
    return np.clip(img, 0, 255).astype(np.uint8)


def stone(size: int = 256, color: RGB = (130, 125, 120), seed: int = 0) -> np.ndarray:
    """Stone/brick blocks (for the fireplace): staggered bricks with mortar and noise."""
    y, x = np.mgrid[0:size, 0:size] / size
    rows = 8
    r = np.floor(y * rows).astype(int)
    xs = (x * 4 + 0.5 * (r % 2)) % 1.0
    noise = fractal_noise(size, seed + 6, octaves=4, base_cells=8)
    img = _tint(noise, color, 0.7).astype(float)
    mortar = ((y * rows) % 1.0 < 0.08) | (xs < 0.03)
    img[mortar] = (190, 185, 175)
    return np.clip(img, 0, 255).astype(np.uint8)


def plain_noise(size: int = 128, color: RGB = (200, 200, 200), seed: int = 0) -> np.ndarray:
    """Subtle noise around a base colour (painted surfaces, plastic, leaves)."""
    return _tint(fractal_noise(size, seed + 7, octaves=4, base_cells=4), color, 0.35)


TEXTURES: dict[str, Callable[..., np.ndarray]] = {
    "wood": wood_floor,
    "tiles": tiles,
    "wallpaper": wallpaper,
    "fabric": fabric,
    "rug": rug,
    "stone": stone,
    "noise": plain_noise,
}

TILE_SIZE_M: dict[str, float] = {
    "wood": 1.6,
    "tiles": 1.2,
    "wallpaper": 1.0,
    "fabric": 0.5,
    "rug": 0.0,  # 0: the texture spans the whole face (UV 0..1)
    "stone": 1.0,
    "noise": 1.0,
}
"""Physical size (metres) of one texture repeat per pattern; 0 = stretch over the face."""


def make_texture(pattern: str, color: RGB, seed: int = 0, size: int | None = None) -> np.ndarray:
    """Build the named procedural texture (``TEXTURES`` keys) tinted with ``color``."""
    if pattern not in TEXTURES:
        raise UnknownNameError("texture pattern", pattern, TEXTURES)
    kwargs: dict = {"color": tuple(int(c) for c in color), "seed": seed}
    if size is not None:
        kwargs["size"] = size
    return TEXTURES[pattern](**kwargs)
