"""Procedural textures for house materials, generated with numpy and cached as PNG files.

A texture depends only on the material's content (kind, colours, seed), so the same house gives the
same pixels on every machine. Repeating textures (everything but "picture") are periodic: the image
tiles without seams, and the renderer repeats it `Material.scale` times per metre. A "picture" is a
framed, painting-like image mapped once onto its face; it is full of corners and edges on purpose,
because wall art is what keypoint matchers latch onto in real homes.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

from sim_worker.house.schema import Material

TEXTURE_PX = 256  # side of every texture image; ~256 px per metre at scale 1, enough for 640x480 views
TEXTURE_VERSION = 1  # bump when the generators change, so that stale cached files are never reused


def _noise(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
    """Periodic 1/f^beta noise in [-1, 1]: filtering white noise in Fourier space makes it tile exactly."""
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    radius = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    radius[0, 0] = 1.0
    spectrum = np.fft.fft2(white) / radius**beta
    spectrum[0, 0] = 0.0
    out = np.real(np.fft.ifft2(spectrum))
    return out / (np.abs(out).max() + 1e-12)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Blend colour a into colour b by weight t (H, W) -> (H, W, 3)."""
    t = np.clip(t, 0.0, 1.0)[..., None]
    return a * (1.0 - t) + b * t


def _shade(rgb: np.ndarray, amount: np.ndarray) -> np.ndarray:
    """Brighten/darken an (H, W, 3) or (3,) colour by a per-pixel factor."""
    return rgb * (1.0 + amount[..., None])


def _wood(m: Material, rng: np.random.Generator, n: int) -> np.ndarray:
    base, grain_col = np.array(m.color), np.array(m.accent)
    planks = int(rng.integers(4, 8))
    y, x = np.mgrid[0:n, 0:n] / n
    row = np.minimum((y * planks).astype(int), planks - 1)
    # each plank has its own tint and its own grain phase; joints are staggered per row
    tint = rng.uniform(-0.12, 0.12, planks)[row]
    warp = _noise(rng, n, 1.6) * 0.6
    rings = np.sin(2 * np.pi * (y * planks * 3 + warp * 2 + row * 0.37)) * 0.5 + 0.5
    fine = _noise(rng, n, 0.6) * 0.08
    img = _shade(_mix(base, grain_col, rings**3 * 0.6), tint + fine)
    seam_y = np.abs((y * planks) - np.round(y * planks)) * n / planks < 1.0
    joints = rng.uniform(0, 1, planks)[row]
    seam_x = np.abs(((x - joints) % 1.0)) * n < 1.5
    img[seam_y | seam_x] *= 0.55
    return img


def _tiles(m: Material, rng: np.random.Generator, n: int) -> np.ndarray:
    base, grout = np.array(m.color), np.array(m.accent)
    count = int(rng.choice([2, 3, 4, 4, 5]))
    checker = rng.random() < 0.3
    y, x = np.mgrid[0:n, 0:n] / n
    ix, iy = (x * count).astype(int), (y * count).astype(int)
    per_tile = rng.uniform(-0.07, 0.07, (count, count))[iy, ix]
    img = np.broadcast_to(base, (n, n, 3)).copy()
    if checker:
        alt = np.clip(1.0 - base * 0.7, 0, 1)
        img[(ix + iy) % 2 == 1] = alt
    img = _shade(img, per_tile + _noise(rng, n, 1.0) * 0.05)
    gw = max(2, n // (count * 22))
    lx = (x * n) % (n / count)
    ly = (y * n) % (n / count)
    img[(lx < gw) | (ly < gw)] = grout
    return img


def _paint(m: Material, rng: np.random.Generator, n: int) -> np.ndarray:
    # bare painted walls are nearly featureless: matchers find little here, as on real plaster
    return _shade(np.broadcast_to(np.array(m.color), (n, n, 3)), _noise(rng, n, 1.8) * 0.05 + _noise(rng, n, 0.3) * 0.015)


def _wallpaper(m: Material, rng: np.random.Generator, n: int) -> np.ndarray:
    base, ink = np.array(m.color), np.array(m.accent)
    y, x = np.mgrid[0:n, 0:n] / n
    style = m.seed % 3
    if style == 0:  # stripes of two widths
        k = int(rng.integers(4, 10))
        phase = (x * k) % 1.0
        wide = rng.uniform(0.2, 0.45)
        mask = (phase < wide).astype(float) + 0.5 * ((phase > 0.6) & (phase < 0.66))
    elif style == 1:  # damask-like: a mirrored motif built from sinusoids, in offset cells
        k = int(rng.integers(2, 4))
        u, v = (x * k) % 1.0, (y * k * 2) % 1.0
        shift = ((y * k * 2).astype(int) % 2) * 0.5
        u = (u + shift) % 1.0
        du, dv = np.abs(u - 0.5) * 2, np.abs(v - 0.5) * 2
        a, b = rng.uniform(2, 5, 2)
        field = np.cos(a * np.pi * du) * np.cos(b * np.pi * dv) + (1 - du**2 - dv**2)
        mask = (field > rng.uniform(0.6, 0.9)).astype(float)
    else:  # dots in offset rows
        k = 2 * int(rng.integers(3, 5))  # an even row count keeps the offset rows periodic
        cy = np.round(y * k)
        cx = np.round(x * k - 0.5 * (cy % 2)) + 0.5 * (cy % 2)
        d = np.hypot(x * k - cx, y * k - cy)
        mask = (d < rng.uniform(0.12, 0.25)).astype(float)
    return _shade(_mix(base, ink, mask * 0.85), _noise(rng, n, 1.5) * 0.03)


def _carpet(m: Material, rng: np.random.Generator, n: int) -> np.ndarray:
    base, fleck = np.array(m.color), np.array(m.accent)
    img = _mix(base, fleck, (rng.random((n, n)) > 0.93).astype(float) * 0.5)
    return _shade(img, _noise(rng, n, 0.2) * 0.12 + _noise(rng, n, 1.4) * 0.08)


def _stone(m: Material, rng: np.random.Generator, n: int) -> np.ndarray:
    base, joint = np.array(m.color), np.array(m.accent)
    k = int(rng.integers(6, 14))
    pts = rng.random((k, 2))
    y, x = np.mgrid[0:n, 0:n] / n
    # toroidal distances make the cell pattern periodic
    dx = np.abs(x[..., None] - pts[:, 0])
    dy = np.abs(y[..., None] - pts[:, 1])
    d = np.hypot(np.minimum(dx, 1 - dx), np.minimum(dy, 1 - dy))
    order = np.sort(d, axis=-1)
    cell = np.argmin(d, axis=-1)
    tint = rng.uniform(-0.15, 0.15, k)[cell]
    img = _shade(np.broadcast_to(base, (n, n, 3)), tint + _noise(rng, n, 1.2) * 0.1)
    edge = (order[..., 1] - order[..., 0]) * n < 2.5
    img[edge] = joint
    return img


def _fabric(m: Material, rng: np.random.Generator, n: int) -> np.ndarray:
    base, thread = np.array(m.color), np.array(m.accent)
    k = int(rng.integers(24, 48))
    y, x = np.mgrid[0:n, 0:n] / n
    weave = (np.sin(2 * np.pi * k * x) * np.sin(2 * np.pi * k * y) > 0).astype(float)
    img = _mix(base, thread, weave * 0.25)
    return _shade(img, _noise(rng, n, 1.3) * 0.08)


def _metal(m: Material, rng: np.random.Generator, n: int) -> np.ndarray:
    streaks = _noise(rng, n, 1.0).mean(axis=0, keepdims=True) * 3.0  # brushed along y
    streaks = np.repeat(np.clip(streaks, -1, 1), n, axis=0) * 0.06
    return _shade(np.broadcast_to(np.array(m.color), (n, n, 3)), streaks + _noise(rng, n, 1.6) * 0.05)


def _plain(m: Material, rng: np.random.Generator, n: int) -> np.ndarray:
    return _shade(np.broadcast_to(np.array(m.color), (n, n, 3)), _noise(rng, n, 1.0) * 0.02)


def _picture(m: Material, rng: np.random.Generator, n: int) -> np.ndarray:
    frame = np.array(m.accent)
    y, x = np.mgrid[0:n, 0:n] / n
    c0, c1 = rng.random(3), rng.random(3)
    ang = rng.uniform(0, 2 * np.pi)
    img = _mix(c0, c1, (np.cos(ang) * x + np.sin(ang) * y + 1) / 2)
    if rng.random() < 0.5:  # a landscape-like horizon
        horizon = rng.uniform(0.4, 0.7) + 0.08 * np.sin(2 * np.pi * x * rng.uniform(1, 3))
        img[y > horizon] = _mix(rng.random(3), rng.random(3), y - horizon)[y > horizon]
    for _ in range(int(rng.integers(4, 12))):
        col = rng.random(3)
        cx, cy = rng.uniform(0.1, 0.9, 2)
        r = rng.uniform(0.04, 0.22)
        shape = rng.integers(0, 4)
        if shape == 0:
            mask = np.hypot(x - cx, y - cy) < r
        elif shape == 1:
            mask = (np.abs(x - cx) < r) & (np.abs(y - cy) < r * rng.uniform(0.3, 1.5))
        elif shape == 2:
            mask = (y > cy - r) & (y < cy + r) & (np.abs(x - cx) < (y - cy + r) / 2)
        else:
            a, b = r, r * rng.uniform(0.2, 0.6)
            mask = ((x - cx) / a) ** 2 + ((y - cy) / b) ** 2 < 1
        img[mask] = col
    img = _shade(img, _noise(rng, n, 0.8) * 0.06)
    border = 0.07
    inner = 0.09
    frame_mask = (x < border) | (x > 1 - border) | (y < border) | (y > 1 - border)
    mat_mask = ~frame_mask & ((x < inner) | (x > 1 - inner) | (y < inner) | (y > 1 - inner))
    img[mat_mask] = 0.92
    img[frame_mask] = _shade(np.broadcast_to(frame, (n, n, 3)), _noise(rng, n, 1.0) * 0.15)[frame_mask]
    return img


def _books(m: Material, rng: np.random.Generator, n: int) -> np.ndarray:
    """A bookcase front: shelf boards (accent) with rows of book spines of random widths and colours."""
    board = np.array(m.accent)
    img = np.broadcast_to(np.array(m.color) * 0.35, (n, n, 3)).copy()  # dark back panel
    shelves = int(rng.integers(3, 6))
    edges = np.linspace(0, n, shelves + 1).astype(int)
    thick = max(3, n // 40)
    for top, bottom in zip(edges[:-1], edges[1:]):
        x = thick
        while x < n - thick:
            w = int(rng.integers(n // 60 + 2, n // 18 + 3))
            if rng.random() < 0.12:  # a gap in the row
                x += w
                continue
            h = int((bottom - top - thick) * rng.uniform(0.6, 0.95))
            col = rng.random(3) * 0.8 + 0.1
            img[bottom - h : bottom, x : min(x + w, n - thick)] = col
            band = bottom - int(h * rng.uniform(0.6, 0.8))
            img[band : band + 2, x : min(x + w, n - thick)] = col * 0.5 + 0.45  # a title band
            x += w
        img[max(0, bottom - thick) : bottom, :] = board
    img[:thick, :] = board
    img[:, :thick] = board
    img[:, n - thick :] = board
    return _shade(img, _noise(rng, n, 1.0) * 0.04)


_GENERATORS: dict[str, Callable[[Material, np.random.Generator, int], np.ndarray]] = {
    "wood": _wood,
    "tiles": _tiles,
    "paint": _paint,
    "wallpaper": _wallpaper,
    "carpet": _carpet,
    "stone": _stone,
    "fabric": _fabric,
    "metal": _metal,
    "picture": _picture,
    "books": _books,
    "plain": _plain,
}


def texture_image(material: Material, size: int = TEXTURE_PX) -> np.ndarray:
    """The material's texture as an (size, size, 3) uint8 array; a pure function of the material."""
    if size < 16:
        raise ValueError(f"texture size must be at least 16 px, got {size}")
    rng = np.random.default_rng([TEXTURE_VERSION, material.seed, zlib.crc32(material.kind.encode())])
    img = _GENERATORS[material.kind](material, rng, size)
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def texture_key(material: Material, size: int = TEXTURE_PX) -> str:
    """Content hash of everything the pixels depend on (scale only changes how often it repeats)."""
    content = material.model_dump(mode="json", exclude={"scale"})
    blob = repr((TEXTURE_VERSION, size, sorted(content.items()))).encode()
    return hashlib.sha256(blob).hexdigest()[:20]


def texture_file(material: Material, cache_dir: Path, size: int = TEXTURE_PX) -> Path:
    """Path of the material's PNG under cache_dir, writing it first if no cached copy exists."""
    cache_dir = Path(cache_dir)
    path = cache_dir / f"{material.kind}-{texture_key(material, size)}.png"
    if path.is_file():
        return path
    cache_dir.mkdir(parents=True, exist_ok=True)
    # write to a unique temporary name, then rename: concurrent renderers never read half a file
    fd, tmp = tempfile.mkstemp(prefix=path.stem, suffix=".png.tmp", dir=cache_dir)
    try:
        with os.fdopen(fd, "wb") as fh:
            # zlib level 1: the same pixels (PNG is lossless), encoded faster than at the default level for slightly
            # larger files; every fresh data folder writes the textures of each house it renders (bench_textures.py)
            Image.fromarray(texture_image(material, size)).save(fh, format="PNG", compress_level=1)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def texture_dir_of(data_dir: Path) -> Path:
    """The texture cache of a data folder: FEUDALNAV_TEXTURE_CACHE where set (one cache for several data folders, as
    the test suite shares), else `<data_dir>/cache/textures`."""
    override = os.environ.get("FEUDALNAV_TEXTURE_CACHE")
    return Path(override) if override else Path(data_dir) / "cache" / "textures"


def default_texture_dir() -> Path:
    """`texture_dir_of` the data folder of the shared settings."""
    from services.settings import CommonSettings

    return texture_dir_of(CommonSettings().data_dir)
