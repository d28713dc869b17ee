"""An episode's kept first-person frames as plain data for the episode template: the JPEG inline (a data URI, so
the page stands alone), the waypoint in the frame's pixels, and what the job's frame cap dropped."""

from __future__ import annotations

import base64
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

SHOWN_WIDTH = 320  # frames are stored at most 160 px wide (the test camera's 64): shown this wide


@dataclass(frozen=True)
class FrameView:
    step: int
    width: int  # the stored image's pixels (the SVG's viewBox)
    height: int
    src: str | None  # data:image/jpeg;base64,...; None: dropped by the job's frame cap
    waypoint: tuple[float, float] | None  # in the image's pixels
    waypoint_norm: tuple[float, float] | None  # as the agent gave it, 0..1

    @property
    def shown_width(self) -> int:
        return SHOWN_WIDTH

    @property
    def shown_height(self) -> int:
        return round(SHOWN_WIDTH * self.height / self.width)

    @property
    def mark_r(self) -> float:
        """The waypoint mark's radius in the image's pixels: the same size on the page whatever the image's."""
        return round(6.0 * self.width / SHOWN_WIDTH, 2)


def frame_views(frames: Sequence[Any]) -> list[FrameView]:
    out = []
    for f in frames:
        wp = f.waypoint
        out.append(FrameView(
            step=int(f.step), width=int(f.width), height=int(f.height),
            src=None if f.jpeg is None else "data:image/jpeg;base64," + base64.b64encode(f.jpeg).decode("ascii"),
            waypoint=None if wp is None else (round(wp[0] * f.width, 1), round(wp[1] * f.height, 1)),
            waypoint_norm=None if wp is None else (float(wp[0]), float(wp[1])),
        ))
    return out
