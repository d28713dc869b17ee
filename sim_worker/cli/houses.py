"""`feudalnav houses`, `feudalnav map`, `feudalnav view`: build house splits, draw plans, render views."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import TYPE_CHECKING

from services.episodes import GENERATED_SPLITS

if TYPE_CHECKING:
    from services.settings import CommonSettings
    from sim_worker.house.schema import House


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser(
        "houses",
        help="build the house files of a split and print what was made",
        description="Generate the fixed houses of a split into DATA_DIR/houses/SPLIT/NAME.json "
        "(train 72, val 14, test 14, from fixed seeds). Files that already hold the same house are kept; a file "
        "the generator did not write (hand-made, converted) is never replaced without --force: it refuses and names it.",
    )
    p.add_argument("--split", choices=GENERATED_SPLITS, default="test")
    p.add_argument("--force", action="store_true", help="rewrite every file, also those the generator did not write")
    p.add_argument("--data-dir", type=Path, default=None, help="overrides FEUDALNAV_DATA_DIR")
    p.set_defaults(func=run_houses)
    actions = p.add_subparsers(dest="action", metavar="import")
    imp = actions.add_parser("import", help="convert floor plans into house files (then `feudalnav episodes --houses`)")
    imp.add_argument("--format", choices=("houseexpo",), required=True, help="the plans' format: HouseExpo JSON")
    imp.add_argument("plans", nargs="+", type=Path, metavar="FILE", help="the floor-plan files to convert")
    imp.add_argument("--out", type=Path, required=True, help="the folder the house files are written to")
    imp.add_argument("--force", action="store_true", help="replace house files already in --out")
    imp.set_defaults(func=run_import)

    p = sub.add_parser("map", help="draw the top-down map of a house as a PNG")
    _house_args(p)
    p.add_argument("--out", type=Path, required=True, help="PNG file to write")
    p.add_argument("--px-per-m", type=float, default=40.0, help="pixels per metre")
    p.set_defaults(func=run_map)

    p = sub.add_parser("view", help="render the first-person RGB and depth at a pose as two PNGs")
    _house_args(p)
    p.add_argument("--x", type=float, default=None, help="metres (default: centre of the largest room)")
    p.add_argument("--y", type=float, default=None, help="metres (default: centre of the largest room)")
    p.add_argument("--yaw", type=float, default=0.0, help="radians, 0 = +x, counter-clockwise")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--renderer", choices=("tiny", "egl"), default="tiny")
    p.add_argument("--out-prefix", type=Path, required=True, help="writes PREFIX_rgb.png and PREFIX_depth.png")
    p.set_defaults(func=run_view)


def _house_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--house", default=None, help="house name of a split, e.g. test_000 (generated if its file is missing)")
    p.add_argument("--house-file", type=Path, default=None, help="a house JSON file instead (hand-made or converted)")
    p.add_argument("--data-dir", type=Path, default=None, help="overrides FEUDALNAV_DATA_DIR")


def _settings(args: argparse.Namespace) -> "CommonSettings":
    from services.settings import CommonSettings

    return CommonSettings(data_dir=args.data_dir) if args.data_dir is not None else CommonSettings()


def _resolve_house(args: argparse.Namespace) -> "House":
    from sim_worker.house.schema import load_house
    from sim_worker.house.splits import house_for, house_seed

    if (args.house is None) == (args.house_file is None):
        raise ValueError("give exactly one of --house NAME or --house-file PATH")
    if args.house_file is not None:
        return load_house(args.house_file)
    house_seed(args.house)  # a clear error for names that are not split houses
    path = _settings(args).houses_dir / args.house.rpartition("_")[0] / f"{args.house}.json"
    return load_house(path) if path.is_file() else house_for(args.house)


def run_import(args: argparse.Namespace) -> int:
    """Convert floor plans into house files in --out; a plan that cannot be converted fails the command, naming it,
    and no file is written over without --force."""
    import json

    from sim_worker.house.houseexpo import HouseExpoError, convert_houseexpo
    from sim_worker.house.schema import save_house

    converted = []
    for plan in args.plans:
        try:
            house, report = convert_houseexpo(json.loads(Path(plan).read_text()))
        except (OSError, json.JSONDecodeError, HouseExpoError) as err:
            raise ValueError(f"{plan}: cannot convert: {err}") from None
        converted.append((plan, house, report))
    names = [h.name for _, h, _ in converted]
    if len(set(names)) != len(names):
        raise ValueError(f"two plans convert to one house name: {sorted(n for n in names if names.count(n) > 1)}")
    taken = [str(args.out / f"{n}.json") for n in names if (args.out / f"{n}.json").exists()]
    if taken and not args.force:
        raise ValueError(f"would replace {', '.join(taken)}: pass --force, or another --out")
    for plan, house, report in converted:
        path = save_house(house, args.out / f"{house.name}.json")
        dropped = f"; left out: {', '.join(report.dropped)}" if report.dropped else ""
        print(f"{plan} -> {path}: {report.rooms} rooms, {report.doors} doorways{dropped}")
    return 0


def run_houses(args: argparse.Namespace) -> int:
    from sim_worker.house.schema import load_house
    from sim_worker.house.splits import build_split


    settings = _settings(args)
    t0 = time.perf_counter()
    paths = build_split(args.split, settings.houses_dir, force=args.force)
    elapsed = time.perf_counter() - t0
    print(f"{len(paths)} {args.split} houses in {settings.houses_dir / args.split} ({elapsed:.1f} s)")
    print(f"{'house':<11}{'rooms':>6}{'doors':>6}{'objects':>8}{'floor m2':>9}{'size (m)':>13}  kinds")
    for p in paths:
        h = load_house(p)
        area = sum(r.size[0] * r.size[1] for r in h.rooms)
        x0, y0, x1, y1 = h.bounds
        kinds = ",".join(r.kind for r in h.rooms)
        print(f"{h.name:<11}{len(h.rooms):>6}{len(h.doors):>6}{len(h.objects):>8}{area:>9.1f}{f'{x1 - x0:.1f}x{y1 - y0:.1f}':>13}  {kinds}")
    return 0


def run_map(args: argparse.Namespace) -> int:
    from sim_worker.house.topdown import save_map_png

    house = _resolve_house(args)
    out = save_map_png(house, args.out.expanduser().resolve(), px_per_m=args.px_per_m)
    print(f"map of {house.name} -> {out}")
    return 0


def run_view(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np
    from PIL import Image

    from services.nav_types import DEPTH_MAX_M, Pose
    from sim_worker.house.textures import texture_dir_of
    from sim_worker.world.render import HouseRenderer

    house = _resolve_house(args)
    room = max(house.rooms, key=lambda r: r.size[0] * r.size[1])
    x = args.x if args.x is not None else (room.min[0] + room.max[0]) / 2
    y = args.y if args.y is not None else (room.min[1] + room.max[1]) / 2
    pose = Pose(x, y, args.yaw)
    textures = texture_dir_of(_settings(args).data_dir)
    with HouseRenderer(house, args.width, args.height, renderer=args.renderer, texture_dir=textures) as r:
        obs = r.render(pose)
    prefix = args.out_prefix.expanduser().resolve()
    prefix.parent.mkdir(parents=True, exist_ok=True)
    rgb_path = prefix.with_name(prefix.name + "_rgb.png")
    depth_path = prefix.with_name(prefix.name + "_depth.png")
    Image.fromarray(obs.rgb).save(rgb_path)
    scaled = (np.clip(obs.depth / DEPTH_MAX_M, 0.0, 1.0) * 255).astype(np.uint8)
    colour = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)[:, :, ::-1]  # OpenCV gives BGR
    Image.fromarray(np.ascontiguousarray(colour)).save(depth_path)
    print(f"view of {house.name} at x={x:.2f} y={y:.2f} yaw={args.yaw:.2f}: "
          f"depth {float(obs.depth.min()):.2f}-{float(obs.depth.max()):.2f} m -> {rgb_path}, {depth_path}")
    return 0
