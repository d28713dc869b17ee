"""Hand-made houses for the navigation tests: small, exact, independent of the procedural generator."""

from __future__ import annotations

import math

from sim_worker.house.schema import Door, House, HouseObject, Material, Room, Wall

_MATERIALS = {
    "floor": Material(kind="wood", color=[0.6, 0.4, 0.2]),
    "ceiling": Material(kind="paint", color=[0.9, 0.9, 0.9]),
    "wall": Material(kind="paint", color=[0.8, 0.8, 0.7]),
    "box": Material(kind="fabric", color=[0.2, 0.3, 0.6]),
}


def _room(name: str, x0: float, y0: float, x1: float, y1: float) -> Room:
    return Room(name=name, min=[x0, y0], max=[x1, y1], floor="floor", ceiling="ceiling")


def _door(x: float, y: float, width: float, vertical_wall: bool, rooms: list[str]) -> Door:
    return Door(position=[x, y], width=width, yaw=math.pi / 2 if vertical_wall else 0.0, rooms=rooms)


def _walls_with_gaps(rooms: list[Room], doors: list[Door]) -> list[Wall]:
    """One wall per room edge (on the edge line), cut where a door lies on that edge."""
    walls: list[Wall] = []
    for r in rooms:
        (x0, y0), (x1, y1) = r.min, r.max
        edges = [((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x0, y1), (x1, y1)), ((x0, y0), (x0, y1))]
        for a, b in edges:
            horizontal = a[1] == b[1]
            lo, hi = (a[0], b[0]) if horizontal else (a[1], b[1])
            cuts = []
            for d in doors:
                on_line = abs((d.position[1] - a[1]) if horizontal else (d.position[0] - a[0])) < 1e-6
                c = d.position[0] if horizontal else d.position[1]
                if on_line and lo < c < hi:
                    cuts.append((c - d.width / 2, c + d.width / 2))
            start = lo
            for c0, c1 in sorted(cuts) + [(hi, hi)]:
                if c0 - start > 1e-3:
                    p, q = ((start, a[1]), (c0, a[1])) if horizontal else ((a[0], start), (a[0], c0))
                    walls.append(Wall(start=list(p), end=list(q), material="wall"))
                start = c1
    return walls


def _house(name: str, rooms: list[Room], doors: list[Door], objects: list[HouseObject] | None = None) -> House:
    return House(
        name=name,
        seed=7,
        materials=_MATERIALS,
        rooms=rooms,
        walls=_walls_with_gaps(rooms, doors),
        doors=doors,
        objects=objects or [],
    )


def empty_room(width: float = 8.0, depth: float = 6.0) -> House:
    """One bare rectangular room, [0, width] x [0, depth]."""
    return _house("empty", [_room("room", 0.0, 0.0, width, depth)], [])


def l_shaped_house() -> House:
    """Two rooms meeting in an L: a 6x3 room along x and a 3x5 room above its right end, joined by a door."""
    rooms = [_room("long", 0.0, 0.0, 6.0, 3.0), _room("up", 3.0, 3.0, 6.0, 8.0)]
    doors = [_door(4.5, 3.0, 0.9, vertical_wall=False, rooms=["long", "up"])]
    return _house("lshape", rooms, doors)


def room_with_box() -> House:
    """A 6x6 room with a 1.5 x 1.0 box in the middle, rotated 30 degrees."""
    box = HouseObject(name="sofa", position=[3.0, 3.0, 0.0], size=[1.5, 1.0, 0.8], yaw=math.radians(30), material="box")
    return _house("boxroom", [_room("room", 0.0, 0.0, 6.0, 6.0)], [], [box])


def wall_room() -> House:
    """A 8x6 room split by an interior wall at x = 4 from y = 0 to y = 4.5 (pass round its free end)."""
    house = empty_room()
    inner = Wall(start=[4.0, 0.0], end=[4.0, 4.5], material="wall")
    return house.model_copy(update={"name": "wallroom", "walls": [*house.walls, inner]})


def closed_pocket_room() -> House:
    """A 6x6 room with a closed 1.5 m square of walls in it: the inside is not navigable."""
    house = empty_room(6.0, 6.0)
    ring = [
        Wall(start=[3.0, 3.0], end=[4.5, 3.0], material="wall"),
        Wall(start=[4.5, 3.0], end=[4.5, 4.5], material="wall"),
        Wall(start=[4.5, 4.5], end=[3.0, 4.5], material="wall"),
        Wall(start=[3.0, 4.5], end=[3.0, 3.0], material="wall"),
    ]
    return house.model_copy(update={"name": "pocket", "walls": [*house.walls, *ring]})


def apartment(name: str = "apartment", seed: int = 11) -> House:
    """Long enough for hard episodes: a 12 m corridor with three rooms off it, each with a box."""
    rooms = [
        _room("corridor", 0.0, 0.0, 12.0, 2.0),
        _room("a", 0.0, 2.0, 4.0, 7.0),
        _room("b", 4.0, 2.0, 8.0, 7.0),
        _room("c", 8.0, 2.0, 12.0, 7.0),
    ]
    doors = [
        _door(2.0, 2.0, 0.9, False, ["corridor", "a"]),
        _door(6.5, 2.0, 0.9, False, ["corridor", "b"]),
        _door(10.0, 2.0, 0.9, False, ["corridor", "c"]),
        _door(4.0, 5.5, 0.9, True, ["a", "b"]),
    ]
    objects = [
        HouseObject(name="bed", position=[1.5, 5.5, 0.0], size=[2.0, 1.4, 0.5], material="box"),
        HouseObject(name="table", position=[6.0, 4.5, 0.0], size=[1.2, 0.8, 0.75], yaw=0.4, material="box"),
        HouseObject(name="plant", kind="cylinder", position=[10.5, 5.0, 0.0], size=[0.5, 0.5, 1.0], material="box"),
        HouseObject(name="shelf", position=[9.0, 1.0, 1.6], size=[1.0, 0.3, 0.5], material="box"),  # above the body
    ]
    house = _house(name, rooms, doors, objects)
    return house.model_copy(update={"seed": seed})
