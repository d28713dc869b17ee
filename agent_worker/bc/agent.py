"""The behaviour-cloning baseline agent (`bc`): the paper's "BC w/ ResNet + GRU", trained by `feudalnav train`
(stage ``bc``, agent_worker/training/bc.py) on the same demonstrations as FeudalNav.

Each step the current RGB-D view and the goal image go through the ResNet-18 (siamese or stacked channels, as the
checkpoint's bc.json says), the GRU carries the episode from a zero state at reset, and the 4-way head chooses
stop, forward, left or right (its most likely action; with ``stop_threshold`` set, stop exactly when P(stop)
reaches it, else the most likely motion). Networks are shared by every agent built from the same checkpoint;
``act_batch`` runs them once for many episodes (the agent worker batches through it).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agent_worker.nn.inputs import rgbd_tensor_array
from agent_worker.nn.bcnet import BC_CONFIG, BC_FORMAT, BC_WEIGHTS, BCNet
from agent_worker.nn.backends import BACKENDS, Net, compile_net, export_key
from agent_worker.nn.checkpoints import WEIGHTS_DIR, bc_digest
from services.agent_options import DEFAULT_BACKEND, options_dataclass
from services.agents import Capabilities
from services.nav_types import Action, Observation

# the committed weights (agent_worker/weights): one definition for every agent that loads them
DEFAULT_WEIGHTS = WEIGHTS_DIR


@dataclass(frozen=True)
class BcOptions:
    checkpoint: str | None = None  # folder written by `feudalnav train` (bc.pt + bc.json); None = the packaged weights
    # None: the head's most likely of the 4 actions; a number: stop exactly when P(stop) >= it
    stop_threshold: float | None = None
    threads: int = 0  # torch threads; 0 = leave torch's default
    backend: str = DEFAULT_BACKEND  # where the network runs (agent_worker.nn.backends): torch, or ONNX Runtime

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        t = self.stop_threshold
        if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t)
                              or not 0.0 <= t <= 1.0):
            raise ValueError(f"stop_threshold must be a finite number in [0, 1] or None, got {t!r}")
        if isinstance(self.threads, bool) or not isinstance(self.threads, int):
            raise ValueError(f"threads must be an integer, got {self.threads!r}")
        if self.checkpoint is not None and not isinstance(self.checkpoint, str):
            raise ValueError(f"checkpoint must be a folder path or None, got {self.checkpoint!r}")


class _GoalCode(torch.nn.Module):
    def __init__(self, net: BCNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, goal: torch.Tensor) -> torch.Tensor:
        return self.net.goal_code(goal)


class _Step(torch.nn.Module):
    """One step as probabilities: views, goal codes, hidden -> P(action) (B, 4), new hidden."""

    def __init__(self, net: BCNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, views: torch.Tensor, code: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits, h_new = self.net.step(views, code, h)
        return torch.softmax(logits, dim=1), h_new


@dataclass(frozen=True)
class BcModels:
    path: Path
    config: dict[str, Any]
    net: BCNet
    goal_code: Net  # the network's parts on the chosen backend
    step: Net

    @property
    def image_size(self) -> tuple[int, int]:
        w, h = self.config["image_size"]
        return int(w), int(h)


@lru_cache(maxsize=8)
def load_bc(path: Path, backend: str = DEFAULT_BACKEND, threads: int = 0) -> BcModels:
    cfg_path, weights = path / BC_CONFIG, path / BC_WEIGHTS
    if not cfg_path.is_file() or not weights.is_file():
        raise FileNotFoundError(
            f"no BC weights at {path} ({BC_WEIGHTS} + {BC_CONFIG}): run `feudalnav train --preset full --demos DIR "
            f"--out DIR` (its stage bc), then pass checkpoint=<that folder>")
    config = json.loads(cfg_path.read_text())
    if config.get("format") != BC_FORMAT:
        raise ValueError(f"{cfg_path}: BC weights of format {config.get('format')!r}, this code reads {BC_FORMAT}")
    net = BCNet(str(config["input"]), int(config["width"]), int(config["hidden"]))
    state = torch.load(weights, map_location="cpu", weights_only=True)
    net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    net.eval()
    net.to(memory_format=torch.channels_last)
    w, h = (int(v) for v in config["image_size"])
    key = export_key(bc_digest(str(path)) or str(path), "bc", f"{w}x{h}") if backend != "torch" else ""
    goal = np.zeros((1, 4, h, w), np.float32)
    with torch.no_grad():
        code = net.goal_code(torch.from_numpy(goal)).numpy()
    goal_code = compile_net(_GoalCode(net), [goal], backend=backend, key=key, name="bc_goal", outputs=("code",), threads=threads)
    step = compile_net(_Step(net), [goal, code, np.zeros((1, net.hidden), np.float32)], backend=backend, key=key,
                       name="bc_step", outputs=("probs", "hidden"), threads=threads)
    return BcModels(path, config, net, goal_code, step)


class BcAgent:
    """One episode at a time; the GRU state, the goal's code and the last P(stop) are per episode."""

    capabilities = Capabilities(goal_confidence=True, batched=True)

    @staticmethod
    def act_batch(agents: Sequence[BcAgent], observations: Sequence[Observation]) -> list[Action]:
        return act_batch(agents, observations)

    def __init__(self, options: BcOptions, models: BcModels) -> None:
        self.options, self.models = options, models
        self._goal: np.ndarray | None = None
        self.hidden = np.zeros(models.net.hidden, np.float32)
        self.p_stop: float | None = None
        self.steps = 0
        if options.threads > 0:
            torch.set_num_threads(options.threads)

    def reset(self, goal: Observation, *, seed: int) -> None:
        self.seed = seed  # deterministic; kept for logs
        arr = rgbd_tensor_array(goal.rgb, goal.depth, self.models.image_size)
        self._goal = self.models.goal_code(arr[None])[0][0]
        self.hidden = np.zeros(self.models.net.hidden, np.float32)
        self.p_stop, self.steps = None, 0

    def act(self, observation: Observation) -> Action:
        return act_batch([self], [observation])[0]

    @property
    def last_goal_confidence(self) -> float | None:
        """P(stop) behind the last action (None before the first): the evaluation's goal-confidence diagnostic."""
        return self.p_stop

    def decide(self, probs: np.ndarray) -> Action:
        t = self.options.stop_threshold
        if t is None:
            return Action(int(probs.argmax()))
        if probs[int(Action.STOP)] >= t:
            return Action.STOP
        return Action(1 + int(probs[1:].argmax()))


def act_batch(agents: Sequence[BcAgent], observations: Sequence[Observation]) -> list[Action]:
    """One step for each (agent, observation) pair; the network runs once per shared checkpoint."""
    if len(agents) != len(observations):
        raise ValueError(f"{len(agents)} agents but {len(observations)} observations")
    out: list[Action | None] = [None] * len(agents)
    groups: dict[int, list[int]] = {}
    for i, a in enumerate(agents):
        if a._goal is None:
            raise RuntimeError("BcAgent.act called before reset(goal, seed=...)")
        groups.setdefault(id(a.models), []).append(i)
    for idx in groups.values():
        models = agents[idx[0]].models
        views = np.stack([rgbd_tensor_array(observations[i].rgb, observations[i].depth, models.image_size) for i in idx])
        probs, hidden = models.step(views, np.stack([agents[i]._goal for i in idx]),  # type: ignore[misc]
                                    np.stack([agents[i].hidden for i in idx]))
        for k, i in enumerate(idx):
            a = agents[i]
            a.hidden, a.p_stop, a.steps = hidden[k].copy(), float(probs[k, int(Action.STOP)]), a.steps + 1
            out[i] = a.decide(probs[k])
    return [a if a is not None else Action.STOP for a in out]


def make_agent(**options: Any) -> BcAgent:
    """Build a BC agent; options are the fields of BcOptions (unknown names are an error)."""
    opts = options_dataclass(BcOptions, options, "BC")
    path = Path(opts.checkpoint).expanduser().resolve() if opts.checkpoint else DEFAULT_WEIGHTS
    return BcAgent(opts, load_bc(path, opts.backend, opts.threads))
