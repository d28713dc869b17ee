"""The furniture catalogue: each item a few boxes and cylinders in its own frame (x = front, y = left), sized at
random; and each room kind's recipe of items (placement, probability, count)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim_worker.house.materials import Materials


@dataclass
class Part:
    """One box or cylinder of a furniture item, in the item's frame (x = front, y = left)."""

    name: str
    kind: str
    dx: float
    dy: float
    z: float
    sx: float
    sy: float
    sz: float
    material: str
    faces: dict[str, str] = field(default_factory=dict)


def box(name: str, dx: float, dy: float, z: float, sx: float, sy: float, sz: float, mat: str, **faces: str) -> Part:
    return Part(name, "box", dx, dy, z, sx, sy, sz, mat, dict(faces))


def cyl(name: str, dx: float, dy: float, z: float, d: float, sz: float, mat: str) -> Part:
    return Part(name, "cylinder", dx, dy, z, d, d, sz, mat)


def furniture_item(kind: str, r: np.random.Generator, style: str, mats: Materials) -> list[Part]:
    """Parts of one furniture item of `kind`, sized at random."""
    wood = mats.pick(f"{style}_wood", "wood")
    if kind == "sofa":
        fab, w = mats.pick(f"{style}_fabric", "fabric"), float(r.uniform(1.6, 2.3))
        return [box("sofa", 0.05, 0, 0, 0.8, w, 0.42, fab), box("sofa_back", -0.35, 0, 0, 0.2, w, 0.85, fab),
                box("sofa_arm", 0.0, w / 2 - 0.08, 0, 0.9, 0.16, 0.6, fab), box("sofa_arm", 0.0, -w / 2 + 0.08, 0, 0.9, 0.16, 0.6, fab)]
    if kind == "armchair":
        fab = mats.pick(f"{style}_fabric", "fabric")
        return [box("armchair", 0.05, 0, 0, 0.7, 0.8, 0.42, fab), box("armchair_back", -0.3, 0, 0, 0.16, 0.8, 0.8, fab)]
    if kind == "bed":
        w, length = float(r.choice([0.9, 1.4, 1.6, 1.8])), 2.0
        bedding = mats.pick(f"{style}_bedding", "fabric")
        return [box("bed", 0, 0, 0, length, w, 0.3, wood), box("mattress", 0.03, 0, 0.3, length - 0.1, w - 0.06, 0.22, bedding),
                box("headboard", -length / 2 + 0.03, 0, 0, 0.06, w + 0.04, 1.0, wood),
                box("pillow", -length / 2 + 0.3, 0, 0.52, 0.35, max(0.5, w - 0.3), 0.12, "ceramic")]
    if kind == "wardrobe":
        return [box("wardrobe", 0, 0, 0, 0.6, float(r.uniform(0.9, 1.8)), 2.0, wood)]
    if kind == "bookcase":
        books = mats.pick(f"{style}_books", "books")
        return [box("bookcase", 0, 0, 0, 0.35, float(r.uniform(0.7, 1.3)), float(r.uniform(1.6, 2.0)), wood, front=books)]
    if kind == "tv":
        w = float(r.uniform(1.2, 1.8))
        return [box("tv_stand", 0, 0, 0, 0.45, w, 0.5, wood), box("tv", -0.1, 0, 0.5, 0.06, min(w - 0.2, 1.3), 0.65, "screen")]
    if kind == "counter":
        top = mats.pick(f"{style}_counter", "stone")
        cab = mats.pick(f"{style}_cabinet", "wood" if r.random() < 0.5 else "paint")
        w = float(r.uniform(1.2, 2.8))
        return [box("counter", 0, 0, 0, 0.6, w, 0.9, cab, top=top), box("wall_cabinet", -0.125, 0, 1.55, 0.35, w, 0.7, cab)]
    if kind == "fridge":
        return [box("fridge", 0, 0, 0, 0.7, 0.7, 1.85, "steel")]
    if kind == "dining":
        tw, td = float(r.uniform(1.2, 1.8)), 0.9
        parts = [box("table", 0, 0, 0.72, td, tw, 0.04, wood)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(box("table_leg", sx * (td / 2 - 0.05), sy * (tw / 2 - 0.05), 0, 0.06, 0.06, 0.72, wood))
            for cy in (-tw / 4, tw / 4):
                cx = sx * (td / 2 + 0.2)
                parts.append(box("chair", cx, cy, 0, 0.42, 0.42, 0.45, wood))
                parts.append(box("chair_back", cx + sx * 0.19, cy, 0.45, 0.04, 0.42, 0.45, wood))
        return parts
    if kind == "coffee_table":
        return [box("coffee_table", 0, 0, 0, 0.55, float(r.uniform(0.8, 1.2)), 0.42, wood)]
    if kind == "desk":
        w = float(r.uniform(1.0, 1.6))
        fab = mats.pick(f"{style}_fabric", "fabric")
        return [box("desk", 0, 0, 0.72, 0.65, w, 0.04, wood), box("desk_side", 0, w / 2 - 0.02, 0, 0.65, 0.04, 0.72, wood),
                box("desk_side", 0, -w / 2 + 0.02, 0, 0.65, 0.04, 0.72, wood),
                box("chair", 0.55, 0, 0, 0.45, 0.45, 0.46, fab), box("chair_back", 0.76, 0, 0.46, 0.05, 0.45, 0.45, fab)]
    if kind == "nightstand":
        return [box("nightstand", 0, 0, 0, 0.4, 0.45, 0.55, wood), cyl("lamp", 0, 0, 0.55, 0.22, 0.35, "lamp")]
    if kind == "plant":
        d = float(r.uniform(0.45, 0.8))
        return [cyl("pot", 0, 0, 0, 0.35, 0.4, "terracotta"), cyl("plant", 0, 0, 0.4, d, float(r.uniform(0.5, 1.1)), "leaves")]
    if kind == "tub":
        return [box("bathtub", 0, 0, 0, 0.75, 1.6, 0.55, "ceramic")]
    if kind == "toilet":
        return [box("toilet", 0.08, 0, 0, 0.5, 0.4, 0.4, "ceramic"), box("toilet_tank", -0.2, 0, 0, 0.18, 0.42, 0.8, "ceramic")]
    if kind == "sink":
        return [box("sink", 0, 0, 0, 0.5, 0.8, 0.85, "ceramic", top="steel"), box("mirror", -0.24, 0, 1.15, 0.02, 0.6, 0.7, "steel")]
    if kind == "sideboard":
        return [box("sideboard", 0, 0, 0, 0.45, float(r.uniform(1.2, 2.0)), 0.85, wood)]
    if kind == "console":
        return [box("console", 0, 0, 0, 0.35, float(r.uniform(0.8, 1.2)), 0.8, wood)]
    if kind == "boxes":
        s = float(r.uniform(0.3, 0.6))
        parts = [box("box", 0, 0, 0, s, s * float(r.uniform(0.7, 1.3)), float(r.uniform(0.25, 0.5)), "cardboard")]
        if r.random() < 0.5:
            parts.append(box("box", 0, 0, parts[0].sz, s * 0.8, s * 0.7, float(r.uniform(0.2, 0.4)), "cardboard"))
        return parts
    raise ValueError(f"unknown furniture kind {kind!r}")


# (kind, placement, probability, max count); placement: wall, centre, corner
RECIPES: dict[str, list[tuple[str, str, float, int]]] = {
    "living": [("sofa", "wall", 1.0, 1), ("tv", "wall", 0.8, 1), ("coffee_table", "centre", 0.8, 1), ("armchair", "wall", 0.7, 2),
               ("bookcase", "wall", 0.6, 2), ("plant", "corner", 0.8, 2), ("sideboard", "wall", 0.3, 1), ("boxes", "wall", 0.3, 1)],
    "kitchen": [("counter", "wall", 1.0, 3), ("fridge", "wall", 0.9, 1), ("dining", "centre", 0.5, 1), ("plant", "corner", 0.3, 1),
                ("boxes", "wall", 0.4, 1)],
    "bedroom": [("bed", "wall", 1.0, 1), ("nightstand", "wall", 0.8, 2), ("wardrobe", "wall", 0.8, 1), ("desk", "wall", 0.4, 1),
                ("bookcase", "wall", 0.3, 1), ("plant", "corner", 0.3, 1), ("boxes", "wall", 0.4, 2)],
    "bath": [("tub", "wall", 0.9, 1), ("toilet", "wall", 1.0, 1), ("sink", "wall", 1.0, 1), ("plant", "corner", 0.2, 1)],
    "office": [("desk", "wall", 1.0, 2), ("bookcase", "wall", 0.9, 3), ("plant", "corner", 0.5, 1), ("boxes", "wall", 0.6, 3),
               ("console", "wall", 0.3, 1)],
    "dining": [("dining", "centre", 1.0, 1), ("sideboard", "wall", 0.8, 1), ("bookcase", "wall", 0.3, 1), ("plant", "corner", 0.7, 2)],
    "corridor": [("plant", "corner", 0.5, 1), ("console", "wall", 0.4, 1), ("boxes", "wall", 0.2, 1)],
}
