"""What a house's textures cost where no cached copy exists: generation, PNG encoding, pybullet's load.

Every data folder keeps its own texture cache (`<data_dir>/cache/textures`, or FEUDALNAV_TEXTURE_CACHE), so each
fresh one, as every service test makes, writes the textures of each house it renders once. For the materials of
the first --houses test houses: per texture the CPU of `texture_image` (numpy), of PIL's PNG encoding at zlib level
6 (PIL's default) and level 1 (what `texture_file` writes), the files' sizes, and pybullet's `loadTexture` of each
file (decoding); then a house renderer built on an empty cache against one built on the filled cache. Thread CPU
time, on the current machine; records bench/results/textures.json.
Run: python bench/bench_textures.py [--houses 4]
"""

from __future__ import annotations

import argparse
import io
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchlib import machine_info, record  # noqa: E402


def cpu_ms(fn, *args, **kwargs):  # type: ignore[no-untyped-def]
    t = time.thread_time()
    out = fn(*args, **kwargs)
    return (time.thread_time() - t) * 1e3, out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--houses", type=int, default=4, help="test houses whose materials are measured")
    args = ap.parse_args()
    if args.houses < 1:
        ap.error("--houses must be >= 1")

    import pybullet
    from PIL import Image

    from sim_worker.house.splits import house_for, split_house_names
    from sim_worker.house.textures import texture_image
    from sim_worker.world.render import HouseRenderer

    houses = [house_for(n) for n in split_house_names("test")[: args.houses]]
    materials = {m.model_dump_json(exclude={"scale"}): m for h in houses for m in h.materials.values()}
    gen, enc6, enc1, load6, load1, size6, size1 = [], [], [], [], [], [], []
    cid = pybullet.connect(pybullet.DIRECT)
    with tempfile.TemporaryDirectory() as tmp:
        for i, m in enumerate(materials.values()):
            ms, img = cpu_ms(texture_image, m)
            gen.append(ms)
            for level, enc, load, size in ((6, enc6, load6, size6), (1, enc1, load1, size1)):
                buf = io.BytesIO()
                ms, _ = cpu_ms(Image.fromarray(img).save, buf, format="PNG", compress_level=level)
                enc.append(ms)
                path = Path(tmp) / f"t{i}-{level}.png"
                path.write_bytes(buf.getvalue())
                size.append(path.stat().st_size)
                ms, tex = cpu_ms(pybullet.loadTexture, str(path), physicsClientId=cid)
                assert tex >= 0, path
                load.append(ms)
        pybullet.disconnect(cid)

        cold, warm = [], []
        for h in houses:
            cache = Path(tmp) / f"cache-{h.name}"
            for runs in (cold, warm):  # the first build fills the empty cache, the second reads it
                ms, r = cpu_ms(HouseRenderer, h, 120, 90, texture_dir=cache)
                r.close()
                runs.append(ms)

    def mean(xs: list[float]) -> float:
        return round(statistics.fmean(xs), 2)

    result = {
        "machine": machine_info(("numpy", "pybullet", "pillow")),
        "houses": [h.name for h in houses],
        "textures": len(materials),
        "per_texture_cpu_ms": {"generate": mean(gen), "png_level6": mean(enc6), "png_level1": mean(enc1),
                               "load_level6": mean(load6), "load_level1": mean(load1)},
        "per_texture_kb": {"png_level6": round(statistics.fmean(size6) / 1e3, 1), "png_level1": round(statistics.fmean(size1) / 1e3, 1)},
        "renderer_build_cpu_ms": {"empty_cache": mean(cold), "filled_cache": mean(warm)},
    }
    path = record("textures", result)
    p, kb, b = result["per_texture_cpu_ms"], result["per_texture_kb"], result["renderer_build_cpu_ms"]
    print(f"{result['textures']} textures of {len(houses)} test houses, CPU ms per texture:")
    print(f"  generate {p['generate']:.1f}; PNG level 6 {p['png_level6']:.1f} ({kb['png_level6']:.0f} KB), "
          f"level 1 {p['png_level1']:.1f} ({kb['png_level1']:.0f} KB); pybullet load {p['load_level6']:.1f} / {p['load_level1']:.1f}")
    print(f"house renderer (120x90) built on an empty cache {b['empty_cache']:.0f} ms CPU, on the filled one {b['filled_cache']:.0f} ms")
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
