"""Seeking the unvisited: a deviation from the paper, an option that is off (agent README, "Tried on val").

The memory proxy map is the paper's way of keeping the agent from going back where it has been; this is the same
aim in the agent's dead-reckoned frame. The agent remembers the floor it has walked over (a disk of ``mark_m``
around each pose, on a grid of ``cell_m``), and before WayNet's x bins are decoded it weights each bin by how
unwalked the floor along that bin's bearing is: the fraction of the points every ``cell_m`` from ``near_m`` out to
what the depth image shows there (at most ``reach_m``) whose cell holds no visit. A bin's weight is 1 + gain * that
fraction; a bearing whose free floor ends before ``near_m`` gets no bonus. The geometry is the service camera's
(HFOV_DEG, level): observations from another camera need ``novelty_gain=0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agent_worker.feudalnav.homing import bearing_of_x


@dataclass
class VisitMemory:
    gain: float = 0.0  # 0 = off: every weight is 1
    cell_m: float = 0.5
    mark_m: float = 0.75  # floor within this of a pose counts as walked over
    near_m: float = 1.25  # the first point looked at along a bearing (nearer floor is the agent's own disk)
    reach_m: float = 4.0
    _cells: set[tuple[int, int]] = field(default_factory=set, init=False, repr=False)

    def reset(self) -> None:
        self._cells = set()

    def visit(self, pose: tuple[float, float, float]) -> None:
        """The agent stands at ``pose`` (dead-reckoned x, y, yaw)."""
        if self.gain <= 0:
            return
        r = int(math.ceil(self.mark_m / self.cell_m))
        ci, cj = self._cell(pose[0], pose[1])
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                if math.hypot(di, dj) * self.cell_m <= self.mark_m:
                    self._cells.add((ci + di, cj + dj))

    def novelty(self, pose: tuple[float, float, float], depth: np.ndarray, n_bins: int) -> np.ndarray:
        """(n_bins,) in [0, 1]: per x bin of the image, the share of unwalked floor points along its bearing."""
        out = np.zeros(n_bins, np.float32)
        h, w = depth.shape[:2]
        band = depth[max(0, h // 2 - 1): h // 2 + 2].astype(np.float32, copy=False)
        free = np.median(band, axis=0)  # planar depth at the horizon, per column
        x0, y0, yaw = pose
        for k in range(n_bins):
            x = (k + 0.5) / n_bins
            b = bearing_of_x(x)
            col = min(w - 1, int(x * w))
            reach = min(self.reach_m, float(free[col]) / max(math.cos(b), 1e-3))
            ds = np.arange(self.near_m, reach + 1e-6, self.cell_m)
            if ds.size == 0:
                continue
            a = yaw + b
            cells = {self._cell(x0 + d * math.cos(a), y0 + d * math.sin(a)) for d in ds}
            out[k] = sum(c not in self._cells for c in cells) / len(cells)
        return out

    def weights(self, pose: tuple[float, float, float], depth: np.ndarray, n_bins: int) -> np.ndarray:
        """(n_bins,) multiplicative weights for WayNet's x bins."""
        if self.gain <= 0:
            return np.ones(n_bins, np.float32)
        return 1.0 + self.gain * self.novelty(pose, depth, n_bins)

    def _cell(self, x: float, y: float) -> tuple[int, int]:
        return int(math.floor(x / self.cell_m)), int(math.floor(y / self.cell_m))
