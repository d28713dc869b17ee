"""The manifest of exported weights (manifest.json): what the networks were built with, so that a loader
rebuilds them. Written by the trainer, read by the agents and the tools that load a checkpoint."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from agent_worker.perception.mpm import MpmConfig

MANIFEST = "manifest.json"
# 2: WayNet bins head over the flattened last feature map (manifest "waynet_head"), worker waypoint in [-1, 1]
FORMAT_VERSION = 2

_MANIFEST_ORDER = ("format_version", "preset", "image_size", "width", "match_side", "mpm", "depth_grid", "waynet_variants",
                   "imitator_hidden", "frame_stride", "seed", "waynet_head", "worker_waypoint")


@dataclass(frozen=True)
class WeightsManifest:
    """manifest.json of exported weights: what the networks were built with, so that a loader rebuilds them.

    Manifests written before a field existed lack it; `from_dict` gives such a field the value that older
    weights were trained with (so those weights keep loading as they did).
    """

    preset: str
    image_size: tuple[int, int]  # (W, H) the networks see
    width: int  # ResNet-18 first-stage channels
    mpm: MpmConfig
    depth_grid: tuple[int, int]
    waynet_variants: tuple[str, ...]
    format_version: int = 1
    match_side: int = 320
    imitator_hidden: int = 256
    frame_stride: int = 1
    seed: int = 0
    waynet_head: dict[str, Any] = field(default_factory=lambda: {"kind": "regression"})  # kind, x_bins, y_bins
    worker_waypoint: str = "centred"  # how the worker's waypoint input is scaled: "centred" or "pm1" ([-1, 1])

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "manifest") -> WeightsManifest:
        """A manifest read back; a missing required field or a malformed value is a ValueError naming it."""
        required = ("preset", "image_size", "width", "mpm", "depth_grid", "waynet_variants")
        missing = [k for k in required if k not in data]
        if missing:
            raise ValueError(f"{source}: missing {missing} (not a FeudalNav weights manifest?)")
        try:
            w, h = (int(v) for v in data["image_size"])
            gw, gh = (int(v) for v in data["depth_grid"])
            optional = {k: data[k] for k in ("format_version", "match_side", "imitator_hidden", "frame_stride", "seed",
                                             "waynet_head", "worker_waypoint") if k in data}
            return cls(preset=str(data["preset"]), image_size=(w, h), width=int(data["width"]),
                       mpm=MpmConfig(**data["mpm"]), depth_grid=(gw, gh),
                       waynet_variants=tuple(str(v) for v in data["waynet_variants"]), **optional)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{source}: malformed manifest: {err}") from None

    @classmethod
    def load(cls, path: Path) -> WeightsManifest:
        return cls.from_dict(json.loads(path.read_text()), str(path))

    def to_dict(self) -> dict[str, Any]:
        """JSON-able, in the order manifests have always had their keys."""
        out = asdict(self)
        out["image_size"], out["depth_grid"] = list(self.image_size), list(self.depth_grid)
        out["waynet_variants"] = list(self.waynet_variants)
        return {k: out[k] for k in _MANIFEST_ORDER}

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_dict(), indent=2))
