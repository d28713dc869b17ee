"""Typed, versioned messages of the bus, and their binary encoding.

Wire format of every message (little endian):

    b"FNAV" | u16 schema version | u32 header length N | N bytes of UTF-8 JSON header | binary body

The JSON header holds `type` (the message kind) and the message's fields. A message that carries an observation (StepRequest)
describes it in the header as `obs = {"h": H, "w": W, "rgb": "u1", "depth": "<f4"}` and the body is the raw
RGB bytes (H*W*3, uint8, row-major HWC) followed by the raw depth bytes (H*W float32 little endian, metres).
Depth travels losslessly as float32, so that the agent on the far side sees bit for bit the observation that
an in-process agent sees, and service results equal in-process results.

Decoding rejects, with a MessageError naming the problem: a wrong magic, an unknown schema version, an unknown
or unexpected kind, a missing / extra / mistyped field, an observation whose body does not match its header.

Versions: 5 adds the live view's ``goal_confidence`` (V5_FIELDS), sent where the lease's ``live_extras`` option says
the api reads it; a live view without it is encoded as before. 4 adds the kind agent_catalog (V4_KINDS), always
encoded as version 4. 3 adds optional fields (V3_FIELDS: the step request's ``want_waypoint``, the step reply's
``waypoint``, the result report's ``landmarks`` and ``frames``). A message is encoded as version 2 unless it sets one of them, so a
peer of this build that uses none of them talks to a version-2 peer as before; a peer asks for them only where the
other side said it reads them (the lease's ``result_extras`` option, a reset with ``want_waypoint`` that a version-2
agent worker refuses, after which the sim worker resets again without it).
"""

from __future__ import annotations

import json
import struct
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from services.agent_options import AGENT_NAME_PATTERN
from services.nav_types import Action, Observation
from services.partner_options import check_partner
from services.states import HF_MODES, HfMode, InterventionSource  # noqa: F401  (HF_MODES re-exported)


MAGIC = b"FNAV"
# 2: the step messages name the lease `lease_id` (1 called it episode_id, which the REST api uses for its episode ids)
# 3: optional waypoint in step replies, landmark nodes and first-person frames in result reports (V3_FIELDS)
# 4: the agent worker's catalog (AgentCatalog, V4_KINDS), the agents it serves; the other kinds are as in 3
# 5: the agent's goal confidence in the live view a human partner sees (V5_FIELDS)
SCHEMA_VERSION = 5
SUPPORTED_VERSIONS = (2, 3, 4, 5)
V3_FIELDS: dict[str, frozenset[str]] = {
    "step_request": frozenset({"want_waypoint"}),
    "step_reply": frozenset({"waypoint"}),
    "result_report": frozenset({"landmarks", "frames"}),
}
V4_KINDS = frozenset({"agent_catalog"})
V5_FIELDS: dict[str, frozenset[str]] = {"live_view": frozenset({"goal_confidence"})}
MAX_KEEP_FRAMES = 32  # first-person frames a job may keep per episode (the job option keep_frames)
_PREFIX = struct.Struct("<4sHI")
MAX_HEADER_BYTES = 4 << 20


class MessageError(ValueError):
    """A payload that is not a valid message of the expected kind; the text says why."""


class Message(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=False, arbitrary_types_allowed=True, frozen=True)
    KIND: ClassVar[str] = ""


# ---------------------------------------------------------------------------------------------- api <-> sim
class LeaseRequest(Message):
    """Sim worker -> api (get on its Keys.api_key("lease", id)): give me an episode to run."""

    KIND: ClassVar[str] = "lease_request"
    sim_worker_id: str = Field(min_length=1)
    free_slots: int = Field(default=1, ge=1)


class LeaseReply(Message):
    """Api -> sim worker: a lease, or no work (lease_id None) with a hint when to ask again."""

    KIND: ClassVar[str] = "lease_reply"
    lease_id: str | None = None
    job_id: int | None = None
    episode_key: str | None = None
    episode: dict[str, Any] | None = None  # Episode.to_record()
    agent_name: str | None = None
    agent_options: dict[str, Any] = Field(default_factory=dict)
    agent_worker_id: str | None = None  # None when the agent is privileged and runs inside the sim worker
    seed: int = 0  # the run's seed: the episode's own seed plus the job's seed
    max_steps: int = Field(default=500, ge=1)
    hf_mode: str = HfMode.NONE  # the job's human-feedback mode (services.states.HfMode)
    attempt: int = Field(default=1, ge=1)
    options: dict[str, Any] = Field(default_factory=dict)  # RunOptions.as_options(): camera size, pace
    retry_after_s: float = Field(default=0.5, ge=0.0)


@dataclass(frozen=True)
class RunOptions:
    """How a sim worker runs every episode the api leases (`feudalnav api --width/--height/--human-step-ms`);
    None: the sim worker's own setting. On the wire, LeaseReply.options holds `as_options()`."""

    width: int | None = None  # camera width in pixels
    height: int | None = None
    human_step_ms: float | None = None  # in human-feedback jobs, at most one step per this many ms
    # the api reads ResultReport's version-3 fields (landmarks, frames): send them; None: it does not
    result_extras: bool | None = None
    live_extras: bool | None = None  # the api reads LiveView's version-5 field (goal_confidence): send it
    keep_frames: int | None = None  # the job's option: first-person frames to keep per episode (0 or None: none)
    # the job's option: the simulated partner's parameters (services.partner_options; None: its defaults). A sim
    # worker of a build before it ignores the option (from_options) and runs the default partner
    partner: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 8):
                raise MessageError(f"run option {name}: must be an integer of at least 8 pixels, got {value!r}")
        ms = self.human_step_ms
        if ms is not None and (isinstance(ms, bool) or not isinstance(ms, (int, float)) or not 0.0 <= ms <= 60_000.0):
            raise MessageError(f"run option human_step_ms: must be a number of milliseconds in 0..60000, got {ms!r}")
        k = self.keep_frames
        if k is not None and (isinstance(k, bool) or not isinstance(k, int) or not 0 <= k <= MAX_KEEP_FRAMES):
            raise MessageError(f"run option keep_frames: must be an integer in 0..{MAX_KEEP_FRAMES}, got {k!r}")
        for name in ("result_extras", "live_extras"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, bool):
                raise MessageError(f"run option {name}: must be true or false, got {value!r}")
        if self.partner is not None:
            if not isinstance(self.partner, Mapping):
                raise MessageError(f"run option partner: must be an object, got {self.partner!r}")
            try:
                check_partner(self.partner)
            except ValueError as err:
                raise MessageError(f"run option {err}") from None

    def as_options(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v is not None}

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> RunOptions:
        """The run options of a lease; options this build does not know (a newer api's) are ignored."""
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in options.items() if k in known})


class ResultReport(Message):
    """Sim worker -> api (get on its Keys.api_key("result", id)), repeated until a ResultAck with stored=True comes back."""

    KIND: ClassVar[str] = "result_report"
    lease_id: str = Field(min_length=1)
    job_id: int
    episode_key: str = Field(min_length=1)
    sim_worker_id: str = Field(min_length=1)
    metrics: dict[str, Any]
    trajectory: list[Any]  # EpisodeRun.result_dict()["trajectory"]: [x, y, yaw, action, collided] per step
    cancelled: bool = False
    interventions: list[dict[str, Any]] = Field(default_factory=list)  # the simulated human's: node_id, kind, step
    # per-step goal-match confidence and within-1 m flags (services.metrics.goal_trace); None: the agent gives none
    goal_trace: dict[str, list[Any]] | None = None
    # version 3 (sent where the lease's result_extras says the api reads them): the agent's landmark-graph nodes as
    # [node_id, step, x_m, y_m], the world pose at the step that made each one; first-person frames kept
    # (sim_worker.service.frames.FrameKeeper.report: step, w, h, jpeg as base64, waypoint [x, y] in 0..1 or None)
    landmarks: list[list[int | float]] | None = None
    frames: list[dict[str, Any]] | None = Field(default=None, max_length=MAX_KEEP_FRAMES)


class FailureReport(Message):
    """Sim worker -> api (get on its Keys.api_key("failure", id)): the lease could not be completed, and why."""

    KIND: ClassVar[str] = "failure_report"
    lease_id: str = Field(min_length=1)
    job_id: int | None = None
    episode_key: str = ""
    sim_worker_id: str = Field(min_length=1)
    reason: str = Field(min_length=1)
    # the worker is stopping, not failing: the episode goes back to the queue without using one of its attempts
    handed_back: bool = False


class ResultAck(Message):
    """Api -> sim worker: stored=True once the result (or failure) is in the database (again, if a duplicate)."""

    KIND: ClassVar[str] = "result_ack"
    lease_id: str
    stored: bool  # the api has it (stored now, or already stored: duplicate); the worker stops resending
    duplicate: bool = False
    rejected: bool = False  # not storable; the worker stops resending too, `message` says why
    message: str = ""


class Intervention(Message):
    """Api or simulated human -> sim worker running the lease (Keys.episode_intervention)."""

    KIND: ClassVar[str] = "intervention"
    lease_id: str = Field(min_length=1)
    intervention_id: str = Field(min_length=1)
    node_id: int = Field(ge=0)  # the landmark-graph node the person (or simulated human) points at
    kind: Literal["toward", "away"]  # toward: explore there again (MPM points removed); away: fill it in
    source: str = InterventionSource.HUMAN  # services.states.InterventionSource


class Cancel(Message):
    """Api -> sim worker running the lease (Keys.episode_cancel): stop the episode."""

    KIND: ClassVar[str] = "cancel"
    lease_id: str = Field(min_length=1)
    reason: str = "cancelled"


class LiveView(Message):
    """Sim worker -> api (put on Keys.live_view), each step of a human-feedback episode: what the partner sees.

    The current first-person view and the goal image (JPEG, base64), the agent's landmark graph so far as
    ``[node_id, x_m, y_m]`` (dead-reckoned from the start, the agent's own estimate) and the node it is at.
    """

    KIND: ClassVar[str] = "live_view"
    lease_id: str = Field(min_length=1)
    step_index: int = Field(ge=0)
    landmarks: list[list[float]] = Field(default_factory=list)
    landmark_current: int | None = None
    view_jpeg: str = Field(min_length=1, max_length=1 << 20)
    goal_jpeg: str = Field(min_length=1, max_length=1 << 20)
    # version 5 (sent where the lease's live_extras says the api reads it): the agent's goal confidence behind its
    # last action, as its step reply gave it
    goal_confidence: float | None = Field(default=None, allow_inf_nan=False)


# ---------------------------------------------------------------------------------------------- sim <-> agent
class StepRequest(Message):
    """Sim worker -> agent worker (get on Keys.agent_step).

    op "describe": what agent `agent_name` needs (the reply's uses_observations); no episode state is made.
    op "reset": start the episode of lease `lease_id` with agent `agent_name`/`agent_options`/`seed`;
    `observation` is the goal image. op "step": `observation` is the current view; the reply is the action.
    For an agent that ignores images (uses_observations False) both come without an observation.
    op "end": forget the episode. `step_index` counts steps from 0 (reset is -1); a repeated request with the
    index already answered gets the same reply again, so the sender may retry safely.
    """

    KIND: ClassVar[str] = "step_request"
    op: Literal["describe", "reset", "step", "end", "intervention"]
    lease_id: str = Field(min_length=1)  # the episode's lease: the agent worker keeps an episode's state by it
    step_index: int = Field(ge=-1)
    agent_name: str | None = None
    agent_options: dict[str, Any] = Field(default_factory=dict)
    seed: int = 0
    intervention: dict[str, Any] | None = None
    observation: Observation | None = Field(default=None, exclude=True)
    # version 3, on reset: put the agent's waypoint in every step reply of this episode (frames are kept)
    want_waypoint: bool = False


class StepReply(Message):
    """Agent worker -> sim worker: the action (an Action value), or an error text."""

    KIND: ClassVar[str] = "step_reply"
    lease_id: str
    step_index: int
    action: int | None = None
    error: str | None = None
    uses_observations: bool | None = None  # answer to "describe" (and to "reset"): does the agent look at images
    # landmark-graph nodes the agent made since its previous reply, [node_id, x_m, y_m] (dead-reckoned, start
    # frame), and the node it is at: what a human partner (or the simulated one) sees
    landmarks: list[list[float]] | None = None
    landmark_current: int | None = None
    # the agent's goal-match confidence behind this action (its `last_goal_confidence`); None: it exposes none
    goal_confidence: float | None = None
    # version 3, when the reset asked for it: the waypoint behind this action, (x, y) in 0..1 of the image
    waypoint: list[float] | None = Field(default=None, min_length=2, max_length=2)

    def to_action(self) -> Action:
        if self.error is not None or self.action is None:
            raise MessageError(f"agent worker error for lease {self.lease_id} step {self.step_index}: {self.error}")
        return Action.parse(self.action)


class AgentOfferData(BaseModel):
    """One agent an agent worker serves: its name, the version of the package that registers it, and its options
    (services.agent_options.option_json: name, type boolean|integer|number|string, default, choices, minimum, ...)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field(pattern=AGENT_NAME_PATTERN.pattern)
    version: str | None = Field(default=None, max_length=128)
    description: str = Field(default="", max_length=2000)
    options: list[dict[str, Any]] = Field(default_factory=list, max_length=256)
    checkpoint_digest: str | None = Field(default=None, max_length=128)  # of the weights it loads without a checkpoint


class AgentCatalog(Message):
    """Agent worker -> api (reply to a get on Keys.agent_catalog(id), asked when its liveliness token appears): the
    agents it serves. Version 4."""

    KIND: ClassVar[str] = "agent_catalog"
    agent_worker_id: str = Field(min_length=1)
    agents: list[AgentOfferData] = Field(max_length=1024)


KINDS: dict[str, type[Message]] = {
    cls.KIND: cls
    for cls in (LeaseRequest, LeaseReply, ResultReport, FailureReport, ResultAck, Intervention, Cancel, LiveView, StepRequest,
                StepReply, AgentCatalog)
}


# ---------------------------------------------------------------------------------------------- codec
def _versioned_header(msg: Message) -> tuple[int, dict[str, Any]]:
    """The header and the version it needs: 4 for a kind of version 4, 5 where a version-5 field is set, else 2
    unless a version-3 field is set (optional fields at their default are left out)."""
    header = msg.model_dump(mode="json")
    v3, v5 = V3_FIELDS.get(msg.KIND, frozenset()), V5_FIELDS.get(msg.KIND, frozenset())
    for name in v3 | v5:
        if header.get(name) == type(msg).model_fields[name].get_default(call_default_factory=True):
            header.pop(name, None)
    header["type"] = msg.KIND
    if v5 & header.keys():
        return 5, header
    if msg.KIND in V4_KINDS:
        return 4, header
    return (3 if v3 & header.keys() else 2), header


def encode(msg: Message) -> bytes | bytearray:
    """The message's wire bytes; an observation is copied once, straight into the output buffer."""
    version, header = _versioned_header(msg)
    obs = getattr(msg, "observation", None)
    if obs is None:
        head = json.dumps(header, separators=(",", ":"), allow_nan=True).encode()
        return _PREFIX.pack(MAGIC, version, len(head)) + head
    h, w = obs.height, obs.width
    header["obs"] = {"h": h, "w": w, "rgb": "u1", "depth": "<f4"}
    head = json.dumps(header, separators=(",", ":"), allow_nan=True).encode()
    start = _PREFIX.size + len(head)
    n_rgb = h * w * 3
    out = bytearray(start + n_rgb + h * w * 4)
    _PREFIX.pack_into(out, 0, MAGIC, version, len(head))
    out[_PREFIX.size : start] = head
    np.frombuffer(out, dtype=np.uint8, count=n_rgb, offset=start).reshape(h, w, 3)[...] = obs.rgb
    np.frombuffer(out, dtype="<f4", count=h * w, offset=start + n_rgb).reshape(h, w)[...] = obs.depth
    return out


def _decode_observation(desc: Any, body: memoryview) -> Observation:
    if not isinstance(desc, dict) or set(desc) != {"h", "w", "rgb", "depth"}:
        raise MessageError(f"field 'obs' must be an object with h, w, rgb, depth, got {desc!r}")
    h, w = desc["h"], desc["w"]
    if not (isinstance(h, int) and isinstance(w, int) and 0 < h <= 8192 and 0 < w <= 8192):
        raise MessageError(f"field 'obs': h and w must be integers in 1..8192, got {h!r} x {w!r}")
    if desc["rgb"] != "u1" or desc["depth"] != "<f4":
        raise MessageError(f"field 'obs': unsupported dtypes rgb={desc['rgb']!r} depth={desc['depth']!r} (expected 'u1', '<f4')")
    n_rgb, n_depth = h * w * 3, h * w * 4
    if len(body) != n_rgb + n_depth:
        raise MessageError(f"observation body is {len(body)} bytes, header says {h}x{w} needs {n_rgb + n_depth}")
    rgb = np.frombuffer(body, dtype=np.uint8, count=n_rgb).reshape(h, w, 3).copy()
    depth = np.frombuffer(body, dtype="<f4", count=h * w, offset=n_rgb).reshape(h, w).astype(np.float32, copy=True)
    return Observation(rgb=rgb, depth=depth)


def decode(data: bytes | bytearray | memoryview, expected: type[Message] | tuple[type[Message], ...] | None = None) -> Message:
    """Parse one message; `expected` restricts the kinds accepted. Raises MessageError with the reason."""
    view = memoryview(data)
    if len(view) < _PREFIX.size:
        raise MessageError(f"payload of {len(view)} bytes is too short for a message header")
    magic, version, n_head = _PREFIX.unpack_from(view)
    if magic != MAGIC:
        raise MessageError(f"not a feudalnav message (magic {bytes(magic)!r}, expected {MAGIC!r})")
    if version not in SUPPORTED_VERSIONS:
        raise MessageError(f"unsupported schema version {version} (this build speaks {list(SUPPORTED_VERSIONS)})")
    if n_head > MAX_HEADER_BYTES or _PREFIX.size + n_head > len(view):
        raise MessageError(f"header length {n_head} exceeds the payload of {len(view)} bytes")
    try:
        header = json.loads(bytes(view[_PREFIX.size : _PREFIX.size + n_head]))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise MessageError(f"header is not JSON: {err}") from None
    if not isinstance(header, dict):
        raise MessageError("header must be a JSON object")
    kind = header.pop("type", None)
    cls = KINDS.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise MessageError(f"unknown message kind {kind!r} (known: {sorted(KINDS)})")
    if kind in V4_KINDS and version < 4:
        raise MessageError(f"a {kind} message needs schema version 4, got {version}")
    too_new = sorted(V3_FIELDS.get(kind, frozenset()) & header.keys()) if version < 3 else []
    if too_new:
        raise MessageError(f"a version {version} {kind} message carries {too_new}, which need schema version 3")
    if version < 5 and (too_new := sorted(V5_FIELDS.get(kind, frozenset()) & header.keys())):
        raise MessageError(f"a version {version} {kind} message carries {too_new}, which need schema version 5")
    allowed = (expected,) if isinstance(expected, type) else expected
    if allowed is not None and cls not in allowed:
        raise MessageError(f"unexpected message kind {kind!r} here (expected {[c.KIND for c in allowed]})")
    body = view[_PREFIX.size + n_head :]
    obs_desc = header.pop("obs", None)
    if obs_desc is not None:
        if "observation" not in cls.model_fields:
            raise MessageError(f"a {kind} message carries no observation")
        header["observation"] = _decode_observation(obs_desc, body)
    elif len(body):
        raise MessageError(f"{kind} message has {len(body)} unexpected body bytes")
    try:
        return cls.model_validate(header)
    except ValidationError as err:
        problems = "; ".join(f"field {'.'.join(str(p) for p in e['loc']) or '?'}: {e['msg']}" for e in err.errors())
        raise MessageError(f"invalid {kind} message: {problems}") from None
