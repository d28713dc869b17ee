"""The options (variant flags) an agent takes, as data: names, types, defaults, allowed values; each registered
agent's spec (services.agents.AgentSpec.options) carries its own.

The api checks a job's `variant` against these at submission, so that a job whose options cannot build its
agent is refused at the door (422 naming the option and what it accepts) instead of failing later at a worker.
This room imports neither torch nor pybullet, so the schemas are written here by hand; the agent and sim sides
test that they agree with the classes that really take the options (tests/test_agent_options.py).
A job's checkpoint is its own field (`checkpoint`), never a variant option.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, TypeVar

from services.nav_types import FORWARD_STEP_M

# agent names travel in URLs, bus messages and database rows (services.agent_registry, services.messages)
AGENT_NAME_PATTERN = re.compile(r"^[a-z][a-z0-9_.-]{0,63}$")
TYPE_NAMES = {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}


@dataclass(frozen=True)
class OptionSpec:
    """One option: its type, default, and the values it accepts (choices, or a numeric range)."""

    name: str
    type: type  # bool | int | float | str
    default: Any
    description: str
    choices: tuple[str, ...] | None = None  # str options: the accepted values
    minimum: float | None = None  # numeric options: inclusive lower bound (exclusive with exclusive_minimum)
    maximum: float | None = None  # numeric options: inclusive upper bound
    exclusive_minimum: bool = False
    nullable: bool = False  # null means "the agent's own default"

    def accepts(self) -> str:
        """What the option accepts, in words (for error messages)."""
        if self.choices is not None:
            text = f"one of {list(self.choices)}"
        else:
            text = TYPE_NAMES[self.type]
            if self.type is float:
                text = "a finite number"
            low = None if self.minimum is None else f"{'>' if self.exclusive_minimum else '>='} {self.minimum:g}"
            high = None if self.maximum is None else f"<= {self.maximum:g}"
            if low and high and not self.exclusive_minimum:
                text += f" in [{self.minimum:g}, {self.maximum:g}]"
            elif low or high:
                text += " " + " and ".join(p for p in (low, high) if p)
        return text + (" or null (the default)" if self.nullable else "")

    def problem(self, value: Any) -> str | None:
        """Why `value` is refused, or None when the option accepts it."""
        if value is None:
            return None if self.nullable else f"expected {self.accepts()}, got null"
        if not self._type_ok(value):
            return f"expected {self.accepts()}, got {value!r} ({_json_type(value)})"
        if self.choices is not None and value not in self.choices:
            return f"expected {self.accepts()}, got {value!r}"
        if self.type in (int, float):
            bad = (self.type is float and not math.isfinite(value)) or (
                self.minimum is not None and (value <= self.minimum if self.exclusive_minimum else value < self.minimum)
            ) or (self.maximum is not None and value > self.maximum)
            if bad:
                return f"expected {self.accepts()}, got {value!r}"
        return None

    def _type_ok(self, value: Any) -> bool:
        if self.type is bool:
            return isinstance(value, bool)
        if isinstance(value, bool):  # JSON true is no number
            return False
        if self.type is float:
            return isinstance(value, (int, float))
        return isinstance(value, self.type)


TYPES_BY_NAME = {"boolean": bool, "integer": int, "number": float, "string": str}


def option_json(spec: OptionSpec) -> dict[str, Any]:
    """An option as JSON data (GET /agents, an agent worker's announcement): type is boolean|integer|number|string."""
    out: dict[str, Any] = {"name": spec.name, "type": TYPE_NAMES[spec.type].split()[-1], "default": spec.default,
                           "description": spec.description, "accepts": spec.accepts()}
    for key in ("choices", "minimum", "maximum"):
        if getattr(spec, key) is not None:
            out[key] = list(spec.choices) if key == "choices" else getattr(spec, key)  # type: ignore[arg-type]
    if spec.exclusive_minimum:
        out["exclusive_minimum"] = True
    if spec.nullable:
        out["nullable"] = True
    return out


def option_from_json(data: Mapping[str, Any]) -> OptionSpec:
    """The OptionSpec of option_json's data; a ValueError names what is wrong with it."""
    if not isinstance(data, Mapping) or not isinstance(data.get("name"), str) or data.get("type") not in TYPES_BY_NAME:
        raise ValueError(f"an option must be an object with a name and a type of {sorted(TYPES_BY_NAME)}, got {data!r}")
    choices = data.get("choices")
    bounds = {k: data.get(k) for k in ("minimum", "maximum")}
    if choices is not None and not (isinstance(choices, list) and all(isinstance(c, str) for c in choices)):
        raise ValueError(f"option {data['name']!r}: choices must be a list of strings, got {choices!r}")
    for key, value in bounds.items():
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ValueError(f"option {data['name']!r}: {key} must be a number, got {value!r}")
    return OptionSpec(data["name"], TYPES_BY_NAME[data["type"]], data.get("default"), str(data.get("description", "")),
                      tuple(choices) if choices is not None else None, bounds["minimum"], bounds["maximum"],
                      bool(data.get("exclusive_minimum", False)), bool(data.get("nullable", False)))


def _json_type(value: Any) -> str:
    for t, name in TYPE_NAMES.items():
        if isinstance(value, t):
            return name.split()[-1]
    return type(value).__name__


class OptionError(ValueError):
    """Options an agent cannot be built with; `problems` maps each option at fault to why. `field` is the job field
    they came in: "variant" (an agent's options) or "partner" (services.partner_options)."""

    def __init__(self, agent: str, problems: Mapping[str, str], field: str = "variant") -> None:
        self.agent = agent
        self.problems = dict(problems)
        self.field = field
        super().__init__("; ".join(f"{field}.{name}: {why}" for name, why in self.problems.items()))


# where a learned agent's networks run (agent_worker/nn/backends.py); the api checks a job's choice without torch
INFERENCE_BACKENDS = ("torch", "onnx", "onnx-int8")
DEFAULT_BACKEND = "onnx"  # verified against torch: bench/results/backends.json (no action differed on smoke and val dev)
# onnx-int8 is as good on val and test, but no faster in the service at `up`'s defaults, and its int8 kernels differ by
# CPU: not a default (docs/agents.md, "Inference backends")
BACKEND_OPTION = OptionSpec("backend", str, DEFAULT_BACKEND, "where the networks run: ONNX Runtime on graphs "
                            "exported from the same weights, or torch; onnx-int8: as onnx, but the networks the "
                            "weights have int8 ranges for (FeudalNav's WayNet) run quantized", choices=INFERENCE_BACKENDS)


def _feudalnav_deviations() -> tuple[OptionSpec, ...]:
    """FeudalNav's rules that the paper does not have: homing, looking around, closing in, keeping clear, escapes
    (agent_worker/README.md, "Making it navigate")."""
    return (
        OptionSpec("homing", bool, True, "steer to the goal point estimated from the goal head's range"),
        OptionSpec("home_stop_m", float, 0.0, "also stop within this distance of the estimate (0: off)", minimum=0.0),
        OptionSpec("home_stop_confidence", float, 0.0, "that stop also needs P(stop) >= this (0: the estimate alone)",
                   minimum=0.0, maximum=1.0),
        OptionSpec("home_decay", float, 0.85, "the weight an earlier sighting keeps per step in the goal estimate",
                   minimum=0.0, maximum=1.0),
        OptionSpec("home_min_weight", float, 0.0, "the goal estimate steers once its sightings' summed, decayed "
                   "confidence has reached this (0: from the first sighting)", minimum=0.0),
        OptionSpec("look_around", bool, True, "turn in place once where the estimate puts the goal"),
        OptionSpec("look_around_scans", int, 3, "at most this many look-arounds an episode", minimum=0),
        OptionSpec("look_around_m", float, 0.75, "a look-around starts where the estimate puts the goal point within "
                   "this (m)", minimum=0.0),
        OptionSpec("look_around_confidence", float, 0.0, "a look-around also starts where the step's P(stop) is at "
                   "least this (0: off)", minimum=0.0, maximum=1.0),
        OptionSpec("start_scan", bool, False, "start the episode with a look-around (one of look_around_scans)"),
        OptionSpec("start_scan_best", bool, False, "start the episode with a full turn in place whose best sighting "
                   "alone places the goal point"),
        OptionSpec("scan_every_m", float, 2.0, "a look-around once this many metres have been walked since the last, "
                   "where no goal estimate steers (0: off)", minimum=0.0),
        OptionSpec("scan_every_max", int, 3, "at most this many of those an episode (beside look_around_scans)",
                   minimum=0),
        OptionSpec("start_scan_near", float, 0.0, "with start_scan_best: the best sighting places the goal point only "
                   "where its P(near) reaches this (0: any that passed alpha_k)", minimum=0.0, maximum=1.0),
        OptionSpec("close_in_steps", int, 2, "where the stop rule holds, first this many forward steps toward the "
                   "goal estimate (0: stop there)", minimum=0),
        OptionSpec("close_in_ahead", bool, False, "closing in without a usable goal estimate: straight ahead "
                   "(False: stop at once)"),
        OptionSpec("close_in_confirm", float, 0.0, "closing in ends in a stop only where that view's P(stop) is at "
                   "least this, else the agent goes on (0: stop regardless)", minimum=0.0, maximum=1.0),
        OptionSpec("close_in_min_m", float, 0.25, "closing in leads only to a goal estimate farther than this, and "
                   "ends once the estimate is this near (m)", minimum=0.0),
        OptionSpec("clearance_m", float, 0.15, "turn a forward move aside when the depth image shows an obstacle "
                   "in the corridor of this half-width it would sweep (m; 0: off)", minimum=0.0),
        OptionSpec("clearance_escapes", bool, False, "the escape's forward moves also wait for a clear corridor "
                   "(clearance_m)"),
        OptionSpec("clearance_near_goal_bumps", bool, True, "near the goal estimate, where the corridor check is "
                   "off, a bump still turns the agent aside"),
        OptionSpec("near_from_stop", bool, False, "the learned head's P(near) is taken as at least its P(stop)"),
        OptionSpec("clearance_stall_m", float, 0.0, "a forward move whose forward part, as the frames show it, is "
                   "under this (m) counts as a bump: the next forward move turns aside (0: off)", minimum=0.0),
        OptionSpec("escape_stall_m", float, 0.0, "a forward move whose forward part is under this (m) counts as "
                   "blocked for the escape (unstuck_steps; 0: off)", minimum=0.0),
        OptionSpec("novelty_gain", float, 0.0, "weight WayNet's x bins by 1 + this x the share of unwalked floor "
                   "along their bearing (0: off)", minimum=0.0),
        OptionSpec("feedback_beacon", bool, True, "a partner's toward click also makes the node a place to go "
                   "(False: the paper's MPM edit alone)"),
        OptionSpec("feedback_not_here", bool, True, "a partner's away click on the node the agent is at also says "
                   "the goal is not here: no stop within 1 m of that place"),
        OptionSpec("look_rule_out", float, 0.0, "a look-around whose best P(stop) stays below this rules its goal "
                   "estimate's place out: the estimate dropped, later sightings there ignored (0: off)",
                   minimum=0.0, maximum=1.0),
    )


def _feudalnav() -> tuple[OptionSpec, ...]:
    unit = {"minimum": 0.0, "maximum": 1.0}
    return (
        OptionSpec("mpm", bool, True, "feed the memory proxy map to WayNet (False: the no-MPM ablation)"),
        OptionSpec("waynet_input", str, "rgbd", "WayNet's input frames", choices=("rgb", "rgbd", "3rgbd")),
        OptionSpec("worker", str, "classifier", "the low-level worker: learned classifier or the Det rule",
                   choices=("classifier", "det")),
        OptionSpec("goal_matching", bool, True, "match the view to the goal image"),
        OptionSpec("matcher", str, "learned", "goal matcher: the learned goal head, or ORB keypoints (the paper)",
                   choices=("learned", "orb")),
        OptionSpec("alpha_k", float, None, "goal-match confidence that overrides the waypoint (null: the matcher's)",
                   nullable=True, **unit),
        OptionSpec("alpha_m", float, None, "goal-match confidence needed to stop (null: the matcher's)",
                   nullable=True, **unit),
        OptionSpec("psi", float, 0.85, "matched area fraction that allows a stop (orb)", **unit),
        OptionSpec("stop_depth_m", float, 1.0, "median depth at the matched keypoints that allows a stop (orb)",
                   minimum=0.0),
        OptionSpec("waypoint_hysteresis", float, 1.0, "keep WayNet's x mode to the previous side (0: plain mode)",
                   minimum=0.0),
        OptionSpec("stop_steps", int, 1, "stop once the stop rule has held this many steps in a row", minimum=1),
        OptionSpec("unstuck_steps", int, 12, "steps without progress before turning to the freer side (0: never)",
                   minimum=0),
        *_feudalnav_deviations(),
        OptionSpec("stop_orb", float, 0.0, "a stop also needs ORB's calibrated keypoint match confidence with the goal "
                   "image to reach this (0: off)", minimum=0.0, maximum=1.0),
        OptionSpec("stop_orb_alpha", float, 0.9, "a P(stop) of at least this, below alpha_m, also stops where ORB "
                   "keypoints match the goal image (0: off)", minimum=0.0, maximum=1.0),
        OptionSpec("stop_mirrored", float, 0.0, "a stop also needs the goal head's P(stop) to reach this on the "
                   "mirrored pair, both views flipped left-right (0: off)", minimum=0.0, maximum=1.0),
        OptionSpec("threads", int, 0, "torch threads (0 or less: torch's default)"),
        BACKEND_OPTION,
    )


# The built-in agents' options; each AgentSpec of services.agents carries its agent's (an agent declares its
# options with itself, so that no agent can be registered without them).
RANDOM_OPTIONS = (OptionSpec("stop_probability", float, 0.01, "probability of stopping at each step", minimum=0.0, maximum=1.0),)
ORACLE_OPTIONS = (OptionSpec("goal_radius", float, FORWARD_STEP_M, "stop within this distance of the goal (m)",
                             minimum=0.0, exclusive_minimum=True),)
FEUDALNAV_OPTIONS = _feudalnav()
BC_OPTIONS = (OptionSpec("stop_threshold", float, None, "stop when P(stop) reaches this (null: the most likely of the 4 actions)",
                         nullable=True, minimum=0.0, maximum=1.0),
              OptionSpec("threads", int, 0, "torch threads (0 or less: torch's default)"), BACKEND_OPTION)


def check_options(agent: str, specs: Mapping[str, OptionSpec], options: Mapping[str, Any]) -> None:
    """Raise OptionError naming every option of `options` that agent `agent`, whose options are `specs` (by
    name), cannot be built with; an agent that declares none takes none."""
    problems: dict[str, str] = {}
    for name, value in options.items():
        spec = specs.get(name)
        if name == "checkpoint":
            problems[name] = "not a variant option: give the checkpoint as the job's own `checkpoint` field"
        elif spec is None:
            known = ", ".join(sorted(specs)) or "none"
            problems[name] = f"agent {agent!r} has no option {name!r}; its options are: {known}"
        elif (why := spec.problem(value)) is not None:
            problems[name] = why
    if problems:
        raise OptionError(agent, problems)


def check_field_types(options: Any) -> None:
    """Each field of an options dataclass has its declared type (bool is not a number, a number is finite); None
    only where the type allows it. Raises ValueError naming the field."""
    for f in fields(options):
        v, kind = getattr(options, f.name), str(f.type)
        if v is None and kind.endswith("| None"):
            continue
        base = kind.removesuffix(" | None")
        ok = {"bool": isinstance(v, bool), "str": isinstance(v, str),
              "int": isinstance(v, int) and not isinstance(v, bool),
              "float": isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}.get(base, True)
        if not ok:
            what = {"float": "a finite number", "int": "an integer", "bool": "true or false", "str": "a string"}[base]
            raise ValueError(f"{f.name} must be {what}{' or None' if kind.endswith('| None') else ''}, got {v!r}")


T = TypeVar("T")


def options_dataclass(cls: type[T], options: Mapping[str, Any], agent: str) -> T:
    """An agent's options dataclass built from keyword options; a name that is not one of its fields is a
    ValueError naming it and the known ones (an agent factory's first check)."""
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"unknown {agent} options {unknown}: expected some of {sorted(known)}")
    return cls(**options)
