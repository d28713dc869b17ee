"""The house data file: a documented JSON format that the generator writes and the world loads.

Coordinates are metres in a right-handed world frame, z up, floor at z = 0. Yaw is radians about +z,
0 along +x. Rooms are axis-aligned floor rectangles (corridors are rooms of kind "corridor"); the
navigable floor is the union of the rooms minus everything that blocks motion. Walls are explicit
segments: doorways are gaps the writer leaves between segments, described again in `doors` so that
tools can find them. Files drawn by hand or converted from real floor plans use the same format.
"""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from services.episodes import CUSTOM_SPLIT, HOUSE_SPLITS
from services.floorplan import blocks_motion, object_footprint, wall_outline

FORMAT_NAME = "feudalnav-house"
FORMAT_VERSION = 1

Vec2 = Annotated[list[float], Field(min_length=2, max_length=2)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Color = Annotated[list[float], Field(min_length=3, max_length=3)]


class HouseFormatError(ValueError):
    """A house file that cannot be used; the message names the file and the offending field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Material(_Strict):
    """A procedural surface appearance; the renderer turns it into a texture deterministically."""

    kind: Literal[
        "wood", "tiles", "paint", "wallpaper", "carpet", "stone", "fabric", "metal", "picture", "books", "plain"
    ] = Field(description="pattern family; 'picture' and 'books' are decals, mapped once onto each face")
    color: Color = Field(description="base colour, RGB in [0, 1]")
    accent: Color = Field(default=[0.5, 0.5, 0.5], description="second colour (grain, grout, pattern)")
    scale: float = Field(default=1.0, gt=0, description="texture repeats per metre")
    seed: int = Field(default=0, ge=0, description="seed of the pattern, for reproducible textures")

    @field_validator("color", "accent")
    @classmethod
    def _unit_rgb(cls, v: list[float]) -> list[float]:
        if any(not (0.0 <= c <= 1.0) for c in v):
            raise ValueError(f"colour components must be within [0, 1], got {v}")
        return v


class Room(_Strict):
    name: str = Field(min_length=1)
    kind: str = Field(default="room", description="e.g. living, kitchen, bedroom, bath, corridor")
    min: Vec2 = Field(description="lower-left floor corner [x, y]")
    max: Vec2 = Field(description="upper-right floor corner [x, y]")
    floor: str = Field(description="material name of the floor")
    ceiling: str = Field(description="material name of the ceiling")

    @model_validator(mode="after")
    def _ordered(self) -> "Room":
        if not (self.max[0] > self.min[0] and self.max[1] > self.min[1]):
            raise ValueError(f"room {self.name!r}: max {self.max} must exceed min {self.min} in x and y")
        return self

    @property
    def size(self) -> tuple[float, float]:
        return self.max[0] - self.min[0], self.max[1] - self.min[1]


class Wall(_Strict):
    start: Vec2
    end: Vec2
    thickness: float = Field(default=0.1, gt=0, le=1.0)
    height: float | None = Field(default=None, gt=0, description="defaults to the house wall_height")
    material: str

    @model_validator(mode="after")
    def _not_degenerate(self) -> "Wall":
        if math.dist(self.start, self.end) < 1e-3:
            raise ValueError(f"wall from {self.start} to {self.end} has zero length")
        return self

    @property
    def length(self) -> float:
        return math.dist(self.start, self.end)


class Door(_Strict):
    """A doorway: a gap in the walls, width measured across the passage."""

    position: Vec2 = Field(description="centre of the gap [x, y]")
    width: float = Field(gt=0.3, le=3.0)
    yaw: float = Field(description="direction of the wall the gap is in")
    rooms: list[str] = Field(default_factory=list, description="the rooms it connects")
    frame_material: str | None = None


FACE_NAMES = ("front", "back", "left", "right", "top", "bottom")  # local +x, -x, +y, -y, +z, -z


class HouseObject(_Strict):
    """Furniture, clutter and wall decorations. Boxes are oriented by yaw; cylinders ignore it."""

    name: str = Field(default="object")
    kind: Literal["box", "cylinder"] = "box"
    position: Vec3 = Field(description="centre of the footprint [x, y] and the bottom height z")
    size: Vec3 = Field(description="extent [sx, sy, sz]; for cylinders sx = sy = diameter")
    yaw: float = 0.0
    material: str
    faces_material: dict[str, str] = Field(
        default_factory=dict,
        description="optional per-face material: front/back = +/- local x, left/right = +/- local y, top/bottom",
    )

    @field_validator("faces_material")
    @classmethod
    def _face_names(cls, v: dict[str, str]) -> dict[str, str]:
        unknown = sorted(set(v) - set(FACE_NAMES))
        if unknown:
            raise ValueError(f"unknown face names {unknown}: expected some of {list(FACE_NAMES)}")
        return v

    @field_validator("size")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if any(s <= 0 for s in v):
            raise ValueError(f"sizes must be > 0, got {v}")
        return v

    @property
    def blocks_motion(self) -> bool:
        return blocks_motion(self.position, self.size)

    def footprint(self) -> np.ndarray:
        """Floor-plane outline as an (N, 2) polygon (boxes: 4 corners; cylinders: 16-gon)."""
        return object_footprint(self.kind, self.position, self.size, self.yaw)


class House(_Strict):
    format: Literal["feudalnav-house"] = FORMAT_NAME
    version: Literal[1] = FORMAT_VERSION
    name: str = Field(min_length=1)
    split: Literal[HOUSE_SPLITS] = CUSTOM_SPLIT  # type: ignore[valid-type]
    seed: int | None = Field(default=None, description="generator seed, if generated")
    wall_height: float = Field(default=2.7, gt=1.6, le=6.0)
    materials: dict[str, Material]
    rooms: list[Room] = Field(min_length=1)
    walls: list[Wall]
    doors: list[Door] = Field(default_factory=list)
    objects: list[HouseObject] = Field(default_factory=list)

    @model_validator(mode="after")
    def _references(self) -> "House":
        known = set(self.materials)

        def need(field: str, name: str | None) -> None:
            if name is not None and name not in known:
                raise ValueError(f"{field}: unknown material {name!r} (not in 'materials')")

        for i, r in enumerate(self.rooms):
            need(f"rooms[{i}].floor", r.floor)
            need(f"rooms[{i}].ceiling", r.ceiling)
        for i, w in enumerate(self.walls):
            need(f"walls[{i}].material", w.material)
        for i, d in enumerate(self.doors):
            need(f"doors[{i}].frame_material", d.frame_material)
        for i, o in enumerate(self.objects):
            need(f"objects[{i}].material", o.material)
            for face, m in o.faces_material.items():
                need(f"objects[{i}].faces_material.{face}", m)
        names = [r.name for r in self.rooms]
        if len(set(names)) != len(names):
            raise ValueError(f"rooms: room names must be unique, got {names}")
        return self

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of rooms and walls together."""
        xs = [v for r in self.rooms for v in (r.min[0], r.max[0])]
        ys = [v for r in self.rooms for v in (r.min[1], r.max[1])]
        for w in self.walls:
            xs += [w.start[0] - w.thickness, w.end[0] + w.thickness, w.start[0] + w.thickness, w.end[0] - w.thickness]
            ys += [w.start[1] - w.thickness, w.end[1] + w.thickness, w.start[1] + w.thickness, w.end[1] - w.thickness]
        return min(xs), min(ys), max(xs), max(ys)

    def wall_polygon(self, index: int) -> np.ndarray:
        """The floor-plane outline (4, 2) of wall `index` including its thickness."""
        w = self.walls[index]
        return wall_outline(w.start, w.end, w.thickness)

    def blocking_polygons(self) -> list[np.ndarray]:
        """Every floor-plane outline that the agent's body cannot enter (walls and blocking objects)."""
        polys = [self.wall_polygon(i) for i in range(len(self.walls))]
        polys += [o.footprint() for o in self.objects if o.blocks_motion]
        return polys


def _format_validation_error(path: str, err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in e["loc"]).lstrip(".")
        parts.append(f"{loc or '<root>'}: {e['msg']}")
    return f"invalid house file {path}: " + "; ".join(parts)


def parse_house(data: object, source: str = "<data>") -> House:
    """Validate a decoded JSON object as a house; raises HouseFormatError naming the field."""
    if not isinstance(data, dict):
        raise HouseFormatError(f"invalid house file {source}: top level must be an object, got {type(data).__name__}")
    if data.get("format", FORMAT_NAME) != FORMAT_NAME:
        raise HouseFormatError(f"invalid house file {source}: format: expected {FORMAT_NAME!r}, got {data.get('format')!r}")
    try:
        return House.model_validate(data)
    except ValidationError as err:
        raise HouseFormatError(_format_validation_error(source, err)) from None


def load_house(path: str | Path) -> House:
    """Read a house file (.json or .json.gz)."""
    path = Path(path)
    try:
        raw = gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_bytes()
        data = json.loads(raw)
    except FileNotFoundError:
        raise HouseFormatError(f"house file not found: {path}") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise HouseFormatError(f"invalid house file {path}: not valid JSON ({err})") from None
    return parse_house(data, str(path))


def save_house(house: House, path: str | Path) -> Path:
    """Write a house file; keys in a fixed order so that the same house gives the same bytes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(house.model_dump(mode="json"), indent=1, sort_keys=False)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text + "\n")
    tmp.replace(path)
    return path
