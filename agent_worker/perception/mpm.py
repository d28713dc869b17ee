"""The memory proxy map (MPM): a density of visits in the imitator's 2-D latent space.

Map units: the imitator outputs standardised isomap coordinates; ``MpmConfig.px_per_unit`` scales them to the
pixels of a fixed ``grid`` x ``grid`` map whose centre is the latent origin. A visit adds a Gaussian marker of
``sigma`` = 1 pixel (truncated at 3 sigma) at the position; positions off the grid add nothing (they are still
tracked, so the crop follows them). The crop is a fixed ``crop`` x ``crop`` window centred on the latest
position; what lies outside the grid reads as zero (zero padding), never as wrapped or clamped content.
Human feedback edits regions: ``remove_region`` ("toward": forget visits there so the agent explores it again)
and ``fill_region`` ("away": mark it as fully explored).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True)
class MpmConfig:
    grid: int = 256
    crop: int = 48
    sigma: float = 1.0
    px_per_unit: float = 40.0  # standardised latent unit -> map pixels (training data spans about +-3 units)
    recency: float = 0.9  # decay per step of the recency channel
    density_scale: float = 4.0  # density value rendered as 1.0 (saturating)


_TINY = float(np.finfo(np.float32).tiny)


@dataclass
class MemoryProxyMap:
    config: MpmConfig = field(default_factory=MpmConfig)

    def __post_init__(self) -> None:
        g = self.config.grid
        self.density = np.zeros((g, g), dtype=np.float32)
        self.recent = np.zeros((g, g), dtype=np.float32)
        self.position: tuple[float, float] | None = None  # latest position, map pixels (col, row)
        self.steps = 0

    def reset(self) -> None:
        self.density[:] = 0
        self.recent[:] = 0
        self.position = None
        self.steps = 0

    def to_pixels(self, latent_xy: tuple[float, float]) -> tuple[float, float]:
        c = self.config
        return (c.grid / 2 + latent_xy[0] * c.px_per_unit, c.grid / 2 + latent_xy[1] * c.px_per_unit)

    def _stamp(self, target: np.ndarray, px: tuple[float, float], value: float = 1.0) -> None:
        s = self.config.sigma
        r = int(np.ceil(3 * s))
        cx, cy = int(round(px[0])), int(round(px[1]))
        g = self.config.grid
        x0, x1, y0, y1 = max(cx - r, 0), min(cx + r + 1, g), max(cy - r, 0), min(cy + r + 1, g)
        if x0 >= x1 or y0 >= y1:
            return  # entirely off the map
        xx, yy = np.arange(x0, x1, dtype=np.float32)[None], np.arange(y0, y1, dtype=np.float32)[:, None]  # broadcast
        target[y0:y1, x0:x1] += value * np.exp(-((xx - px[0]) ** 2 + (yy - px[1]) ** 2) / (2 * s * s))

    def add(self, latent_xy: tuple[float, float]) -> None:
        """Record a visit at a latent (imitator) position and make it the crop centre."""
        px = self.to_pixels(latent_xy)
        self.recent *= self.config.recency
        self._stamp(self.density, px)
        self._stamp(self.recent, px)
        self.position = px
        self.steps += 1

    def _crop(self, source: np.ndarray, centre: tuple[float, float]) -> np.ndarray:
        c = self.config.crop
        g = self.config.grid
        out = np.zeros((c, c), dtype=np.float32)
        x0 = int(round(centre[0])) - c // 2
        y0 = int(round(centre[1])) - c // 2
        sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + c, g), min(y0 + c, g)
        if sx0 < sx1 and sy0 < sy1:
            out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = source[sy0:sy1, sx0:sx1]
        return out

    def render_crop(self, size: tuple[int, int] | None = None) -> np.ndarray:
        """(3, H, W) float32 in [0, 1]: density, recency-weighted density, current marker; size = (W, H)."""
        c = self.config
        centre = self.position if self.position is not None else (c.grid / 2, c.grid / 2)
        dens = np.clip(self._crop(self.density, centre) / c.density_scale, 0, 1)
        rec = np.clip(self._crop(self.recent, centre), 0, 1)
        cur = np.zeros_like(dens)
        if self.position is not None:
            s = c.sigma
            xx = np.arange(c.crop, dtype=np.float32)[None]
            yy = xx.reshape(-1, 1)
            off = (centre[0] - round(centre[0]), centre[1] - round(centre[1]))
            cur = np.exp(-((xx - c.crop // 2 - off[0]) ** 2 + (yy - c.crop // 2 - off[1]) ** 2) / (2 * s * s))
        img = np.stack([dens, rec, cur.astype(np.float32)])
        if size is not None and (size[0], size[1]) != (c.crop, c.crop):
            img = np.stack([cv2.resize(ch, size, interpolation=cv2.INTER_LINEAR) for ch in img])
        img = img.astype(np.float32)
        # Gaussian tails and decayed recency reach subnormal floats, which slow the CPU's convolutions down
        # (bench/bench_agent_step.py shows it); below float32's smallest normal number they add nothing to WayNet's sums
        img[img < _TINY] = 0.0
        return img

    def density_at(self, latent_xy: tuple[float, float]) -> float:
        x, y = self.to_pixels(latent_xy)
        ix, iy = int(round(x)), int(round(y))
        g = self.config.grid
        return float(self.density[iy, ix]) if 0 <= ix < g and 0 <= iy < g else 0.0

    def _disk(self, latent_xy: tuple[float, float], radius_px: float) -> np.ndarray:
        x, y = self.to_pixels(latent_xy)
        yy, xx = np.mgrid[0 : self.config.grid, 0 : self.config.grid]
        return (xx - x) ** 2 + (yy - y) ** 2 <= radius_px**2

    def remove_region(self, latent_xy: tuple[float, float], radius_px: float) -> None:
        """Human feedback "toward": forget the visits around a landmark so it reads as unexplored."""
        mask = self._disk(latent_xy, radius_px)
        self.density[mask] = 0
        self.recent[mask] = 0

    def fill_region(self, latent_xy: tuple[float, float], radius_px: float, value: float | None = None) -> None:
        """Human feedback "away": mark a region as fully explored (saturated density)."""
        mask = self._disk(latent_xy, radius_px)
        self.density[mask] = np.maximum(self.density[mask], self.config.density_scale if value is None else value)
