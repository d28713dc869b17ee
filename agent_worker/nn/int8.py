"""Int8 graphs for the onnx-int8 backend: a network's exported ONNX graph statically quantized (QDQ, int8 weights per
output channel, uint8 activations) from value ranges recorded beside the checkpoint's weights.

The ranges are measured once, on the agent's own inputs in train-split episodes (`bench/bench_int8.py
--calibrate`), as the min and max of every float tensor of the fp32 graph, and committed in the checkpoint folder
(RANGES_FILE, a few KB; part of the weights' digest, since what this backend computes depends on them). At first
use the quantized graph is made from the cached fp32 export with those ranges, so it needs no images and is the
same wherever the same versions run; a range file that does not name every tensor of the graph is refused, since
ONNX Runtime would otherwise fill the gap from the one dummy input it calibrates on.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from agent_worker.nn.atomic import written_atomically

if TYPE_CHECKING:
    import onnx

RANGES_FILE = "int8_ranges.json"
RANGES_FORMAT = 1
Ranges = dict[str, tuple[float, float]]


def float_tensors(model: "onnx.ModelProto") -> list[str]:
    """The graph's float inputs and the outputs of its nodes: what the quantizer may ask a range for."""
    import onnx

    graph = model.graph
    weights = {init.name for init in graph.initializer}
    inferred = onnx.shape_inference.infer_shapes(model)
    floats = {v.name for v in [*inferred.graph.value_info, *inferred.graph.input, *inferred.graph.output]
              if v.type.tensor_type.elem_type == onnx.TensorProto.FLOAT}
    names = [i.name for i in graph.input if i.name not in weights]
    names += [out for node in graph.node if node.op_type != "Constant" for out in node.output]
    return [n for n in dict.fromkeys(names) if n in floats]


def measure_ranges(model_path: Path, samples: Iterable[Sequence[np.ndarray]]) -> Ranges:
    """The min and max of every float tensor of the fp32 graph over ``samples`` (each one input list)."""
    import onnx
    import onnxruntime as ort

    model = onnx.load(str(model_path))
    names = float_tensors(model)
    outputs = {o.name for o in model.graph.output}
    for name in names:
        if name not in outputs:
            model.graph.output.append(onnx.ValueInfoProto(name=name))
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    inputs = [i.name for i in session.get_inputs()]
    lo = {n: np.inf for n in names}
    hi = {n: -np.inf for n in names}
    count = 0
    for sample in samples:
        values = session.run(names, {k: np.asarray(x, np.float32) for k, x in zip(inputs, sample)})
        for name, value in zip(names, values):
            lo[name] = min(lo[name], float(np.min(value)))
            hi[name] = max(hi[name], float(np.max(value)))
        count += 1
    if count == 0:
        raise ValueError("no calibration samples")
    return {n: (lo[n], hi[n]) for n in names}


def read_ranges(folder: Path) -> dict[str, Ranges]:
    """The checkpoint's ranges per network name (empty when the folder has no RANGES_FILE)."""
    path = folder / RANGES_FILE
    if not path.is_file():
        return {}
    try:
        body = json.loads(path.read_text())
        if body.get("format") != RANGES_FORMAT:
            raise ValueError(f"format {body.get('format')!r}, expected {RANGES_FORMAT}")
        return {net: {t: (float(r[0]), float(r[1])) for t, r in tensors.items()} for net, tensors in body["nets"].items()}
    except (ValueError, KeyError, TypeError, IndexError, AttributeError) as err:
        raise ValueError(f"{path}: not an int8 range file ({type(err).__name__}: {err})") from None


def write_ranges(folder: Path, nets: Mapping[str, Ranges], about: Mapping[str, object]) -> Path:
    path = folder / RANGES_FILE
    body = {"format": RANGES_FORMAT, **about,
            "nets": {net: {t: [round(lo, 6), round(hi, 6)] for t, (lo, hi) in sorted(r.items())} for net, r in nets.items()}}
    path.write_text(json.dumps(body, indent=1) + "\n")
    return path


def quantize(fp32_path: Path, ranges: Mapping[str, tuple[float, float]], out_path: Path) -> Path:
    """The int8 graph of ``fp32_path`` (made once: an existing file is reused), written atomically."""
    if out_path.is_file():
        return out_path
    import onnx
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)

    model = onnx.load(str(fp32_path))
    missing = [n for n in float_tensors(model) if n not in ranges]
    if missing:
        raise ValueError(f"the int8 ranges for {fp32_path.stem} lack {len(missing)} of its tensors ({missing[:3]}...): "
                         f"they were measured on another graph; measure them again (bench/bench_int8.py --calibrate) "
                         f"or use backend=onnx")

    class OneZeroInput(CalibrationDataReader):
        # quantize_static calibrates on a reader; every range it finds is then replaced by the recorded one
        def __init__(self) -> None:
            shapes = [[d.dim_value or 1 for d in i.type.tensor_type.shape.dim] for i in model.graph.input]
            self.feeds = iter([{i.name: np.zeros(s, np.float32) for i, s in zip(model.graph.input, shapes)}])

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self.feeds, None)

    overrides = {name: [{"rmin": np.float32(lo), "rmax": np.float32(hi)}] for name, (lo, hi) in ranges.items()}
    root = logging.getLogger()  # the quantizer logs its advice to pre-process (shape inference) on the root logger
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        with written_atomically(out_path, f"quantizing {fp32_path.stem} to int8", "backend=onnx") as tmp:
            quantize_static(str(fp32_path), str(tmp), OneZeroInput(), quant_format=QuantFormat.QDQ, per_channel=True,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            calibrate_method=CalibrationMethod.MinMax,
                            extra_options={"TensorQuantOverrides": overrides})
    finally:
        root.setLevel(level)
    return out_path
