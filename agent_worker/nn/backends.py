"""Inference backends for the agent's networks: torch (eager, as trained) or ONNX Runtime's CPU provider.

Torch stays the training framework; at inference a network is a function of numpy arrays (``Net``). With
``backend="onnx"`` each network is exported once from its torch module (the TorchScript exporter, opset 17, the
batch axis dynamic) into the data folder's cache, <data_dir>/cache/onnx/<key>/<name>.onnx, where the key names the
weights' digest, the variant and the versions that shape the graph, so a checkpoint is exported once per machine
and never committed twice; later agents and processes load the file. An export that fails says which network and
why, and names backend=torch as the way around it. ``backend="onnx-int8"`` runs the same exports, but for the
networks the checkpoint has int8 ranges for (agent_worker/nn/int8.py), whose quantized graphs are cached beside them.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from agent_worker.nn.atomic import written_atomically
from agent_worker.nn.int8 import quantize
from services.agent_options import INFERENCE_BACKENDS

BACKENDS = INFERENCE_BACKENDS  # one definition, in services (the api checks a job's backend without torch)
EXPORT_VERSION = 1  # bump when a wrapper module below changes what it computes
OPSET = 17


class Net(Protocol):
    def __call__(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]: ...


class TorchNet:
    """A torch module as a function of arrays (its outputs a tuple, as ONNX Runtime gives them)."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.module = module

    def __call__(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        with torch.no_grad():
            out = self.module(*(torch.from_numpy(np.ascontiguousarray(x)) for x in inputs))
        return tuple(o.numpy() for o in (out if isinstance(out, tuple) else (out,)))


class OrtNet:
    """An exported network in an ONNX Runtime session (CPU provider)."""

    def __init__(self, path: Path, threads: int) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        # with several threads, ORT's workers otherwise spin between runs and take the cores that the renderer in the
        # same process (feudalnav eval) or the sim workers beside it need (docs/agents.md, "Inference backends")
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        self.inputs = [i.name for i in self.session.get_inputs()]

    def __call__(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        feed = {name: np.ascontiguousarray(x, dtype=np.float32) for name, x in zip(self.inputs, inputs)}
        return tuple(self.session.run(None, feed))


def cache_dir() -> Path:
    """FEUDALNAV_ONNX_CACHE where set (one cache for several data folders, as the test suite shares), else
    <data_dir>/cache/onnx."""
    override = os.environ.get("FEUDALNAV_ONNX_CACHE")
    if override:
        return Path(override)
    from services.settings import CommonSettings

    return CommonSettings().data_dir / "cache" / "onnx"


def export_key(*parts: str) -> str:
    """A cache folder name for one checkpoint's exports: the given parts (its digest, variant) and the versions."""
    import onnxruntime

    text = "|".join([*parts, f"torch={torch.__version__}", f"ort={onnxruntime.__version__}", f"export={EXPORT_VERSION}"])
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def export(module: torch.nn.Module, examples: Sequence[np.ndarray], path: Path, outputs: Sequence[str]) -> Path:
    """``module`` exported to ``path`` (once: an existing file is reused), written atomically."""
    if path.is_file():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    names = [f"in{i}" for i in range(len(examples))]
    axes = {n: {0: "batch"} for n in [*names, *outputs]}
    with written_atomically(path, f"exporting {path.stem} to ONNX", "backend=torch") as tmp, torch.no_grad(), \
            warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # shape checks frozen at the traced size: as meant
        # the TorchScript exporter is deprecated since torch 2.9; the dynamo one needs onnxscript, which this
        # project does not install (docs/agents.md, "Inference backends")
        warnings.simplefilter("ignore", DeprecationWarning)
        # about GRUs traced at another batch size: the hidden state is an input here, so any batch runs
        warnings.filterwarnings("ignore", message=".*batch_size other than 1.*", category=UserWarning)
        torch.onnx.export(module, tuple(torch.from_numpy(x) for x in examples), str(tmp), input_names=names,
                          output_names=list(outputs), dynamic_axes=axes, opset_version=OPSET, dynamo=False)
    return path


def compile_net(module: torch.nn.Module, examples: Sequence[np.ndarray], *, backend: str, key: str, name: str,
                outputs: Sequence[str], threads: int = 0,
                int8_ranges: Mapping[str, tuple[float, float]] | None = None) -> Net:
    """The network on ``backend``; ``examples``: one input of each (batch of 1), for the export's trace.
    ``threads``: ONNX Runtime's intra-op threads (0: torch's current setting, which the agent worker sets).
    ``int8_ranges``: with backend onnx-int8, the network's tensor ranges; without them it runs as on onnx."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "torch":
        return TorchNet(module)
    path = export(module, examples, cache_dir() / key / f"{name}.onnx", outputs)
    if backend == "onnx-int8" and int8_ranges:
        path = quantize(path, int8_ranges, path.with_name(f"{name}.int8.onnx"))
    return OrtNet(path, threads or torch.get_num_threads())
