"""Request and response models of the REST api (they are also its OpenAPI documentation)."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, field_validator

from api.episode_selection import NAME_PATTERN
from services.agent_registry import NAME_PATTERN as AGENT_NAME_PATTERN
from services.messages import MAX_KEEP_FRAMES
from services.states import AuditAction, HfMode, InterventionKind, InterventionSource, JobState, Role, TaskState

Curvature = Literal["straight", "curved"]
Difficulty = Literal["easy", "medium", "hard"]
# ids, offsets and other integers the database stores or compares: SQLite's (and PostgreSQL's bigint) range;
# past it the driver overflows (a 500 before this bound, found by tests/test_api_fuzz.py)
DB_INT_MAX = 2**63 - 1
FlagValue = bool | int | float | str | None  # null: the option's default (where the option allows it)


class JobIn(BaseModel):
    """A job: an agent (name, variant flags, checkpoint) x a set of episodes (split, subset, filters) x options."""

    model_config = ConfigDict(extra="forbid")

    agent: str = Field(pattern=AGENT_NAME_PATTERN.pattern, description="agent name: one installed beside the api or offered by a "
                       "live agent worker (GET /agents lists them)", examples=["random"])
    variant: dict[str, FlagValue] = Field(
        default_factory=dict, max_length=64, description="agent variant flags, passed to the agent as options"
    )
    checkpoint: str | None = Field(default=None, max_length=1024, description="checkpoint path on the agent workers")
    split: str = Field(pattern=NAME_PATTERN.pattern, description="episode split (a folder of <data_dir>/episodes)")
    subset: str | None = Field(
        default=None, pattern=NAME_PATTERN.pattern, description="named subset of the split (<split>/subsets/<name>.json)"
    )
    curvatures: list[Curvature] | None = Field(default=None, min_length=1, description="only these curvatures")
    difficulties: list[Difficulty] | None = Field(default=None, min_length=1, description="only these difficulties")
    max_episodes: int | None = Field(default=None, ge=1, le=1_000_000, description="cap on the number of episodes")
    hf_mode: HfMode = Field(default=HfMode.NONE, description="human-feedback mode")
    seed: int = Field(default=0, ge=0, le=2**31 - 1, description="seed passed to the agent")
    priority: int = Field(default=0, ge=-100, le=100, description="higher runs first; equal priorities share fairly")
    failures_of: int | None = Field(
        default=None, ge=1, le=DB_INT_MAX, description="only the episodes job N did not succeed on (rerun the failures with human feedback)"
    )
    keep_frames: int = Field(
        default=0, ge=0, le=MAX_KEEP_FRAMES, strict=True,
        description="first-person frames to keep per episode, with the agent's waypoint, for the episode page's replay "
                    "(JPEG, 1 to 5 kB each, up to the api's frames_max_bytes_per_job per job); 0: none. Agents that ignore "
                    "images keep none",
    )
    partner: dict[str, StrictBool | StrictInt | StrictFloat] = Field(
        default_factory=dict, max_length=32,
        description="the simulated partner's parameters (hf_mode simulated only), as GET /partner lists them; the rest "
                    "keep their defaults",
    )


class JobOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    state: JobState
    agent: str
    variant: dict[str, Any]
    checkpoint: str | None
    split: str
    subset: str | None
    filters: dict[str, Any]
    max_episodes: int | None
    hf_mode: str
    seed: int
    priority: int
    keep_frames: int = Field(default=0, description="first-person frames kept per episode (0: none)")
    partner: dict[str, Any] = Field(default_factory=dict, description="the simulated partner's parameters the job set")
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    total: int = Field(description="episodes in the job")
    counts: dict[str, int] = Field(description="episodes per state: queued, leased, done, failed, cancelled")
    progress: float = Field(description="finished episodes / total, 0..1")
    eta_s: float | None = Field(description="seconds until done at the rate so far; null until an episode finished")
    checkpoint_digest: str | None = Field(default=None, description="digest of the default weights the job runs on, as its "
                                          "agent workers announced them; null: a checkpoint of its own, or an agent without weights")
    owner: str | None = Field(default=None, description="the user who submitted it")
    waiting_for: str | None = Field(default=None, description="why queued episodes get no lease, e.g. \"waiting for a worker "
                                    "that serves NAME\" while no live agent worker serves the job's agent; null otherwise")


class EpisodeOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    job_id: int
    episode_key: str
    scene_id: str
    curvature: str
    difficulty: str
    state: TaskState
    attempts: int
    last_error: str | None
    sim_worker: str | None
    agent_worker: str | None
    lease_expires_at: datetime | None
    finished_at: datetime | None
    success: float | None
    spl: float | None


class EpisodePageOut(BaseModel):
    items: list[EpisodeOut]
    total: int
    limit: int
    offset: int
    next_offset: int | None = Field(description="offset of the next page; null on the last page")


class EpisodeDetailOut(BaseModel):
    episode: EpisodeOut
    record: dict[str, Any] = Field(description="the episode in the habitat layout")
    metrics: dict[str, Any] | None = Field(description="the stored result's metrics; null until done")
    trajectory: list[Any] | None
    goal_trace: dict[str, Any] | None = Field(
        default=None,
        description="per step: the agent's goal-match confidence ('confidence', null where none) and whether the pose the "
                    "observation was taken at lay within 1 m of the goal ('within', 1/0); null for agents without a confidence",
    )
    interventions: list["InterventionOut"] = Field(default_factory=list, description="human or simulated-human nudges, oldest first")
    landmarks: list[list[int | float]] | None = Field(
        default=None, description="the agent's landmark-graph nodes as [node_id, step, x_m, y_m]: the world pose at the step "
                                  "that made each node; null: the agent has no landmark graph (or the result predates them)")
    frames: list[dict[str, Any]] = Field(
        default_factory=list, description="first-person frames kept (the job's keep_frames): step, width, height, waypoint "
                                          "([x, y] in 0..1 of the image, or null) and dropped (over the job's frame cap); "
                                          "the images are on the dashboard's episode page")


class LandmarkOut(BaseModel):
    node_id: int
    x_m: float = Field(description="dead-reckoned position in the start frame (the agent's own estimate), metres")
    y_m: float


class LiveViewOut(BaseModel):
    """What the human partner sees of a running human-feedback episode."""

    episode_id: int
    job_id: int
    episode_key: str
    step_index: int = Field(description="steps taken before this view")
    age_s: float = Field(description="seconds since the sim worker published it")
    landmarks: list[LandmarkOut] = Field(description="the agent's landmark graph: the nodes an intervention may name")
    current_node: int | None
    view_jpeg: str = Field(description="the current first-person RGB view, JPEG, base64")
    goal_jpeg: str = Field(description="the goal image, JPEG, base64")
    goal_confidence: float | None = Field(
        default=None, description="the agent's goal-match confidence behind its last action (FeudalNav: P(stop), "
                                  "which stops it at alpha_m); null where the agent gives none")


class CellOut(BaseModel):
    """One cell of Table 1: percentages for success/SPL/soft-SPL and the rates, means for the rest; null: undefined."""

    model_config = ConfigDict(from_attributes=True)

    curvature: str
    difficulty: str = Field(description="easy, medium, hard, or average (mean of the difficulty cells)")
    episodes: int
    success: float | None
    spl: float | None
    soft_spl: float | None
    distance_to_goal: float | None
    num_steps: float | None
    collisions: float | None
    reach: float | None = Field(default=None, description="% of episodes whose path came within 1 m of the goal (any pose)")
    min_euclidean_to_goal: float | None = Field(default=None, description="mean closest approach to the goal, metres")
    stop_precision: float | None = Field(default=None, description="% of the episodes that stopped that stopped within 1 m; null: none stopped")
    false_stop_rate: float | None = Field(default=None, description="% of episodes that stopped farther than 1 m from the goal")
    goal_auc: float | None = Field(
        default=None,
        description="ROC AUC of the per-step goal-match confidence against 'within 1 m of the goal', pooled over the steps "
                    "of the cell (of the curvature for the average row); null: no confidence, or one class only",
    )
    stops: int = Field(default=0, description="episodes that stopped")
    goal_steps: int = Field(default=0, description="steps with a goal confidence (what goal_auc pools)")

    @field_validator("success", "spl", "soft_spl", "distance_to_goal", "num_steps", "collisions", "reach", "min_euclidean_to_goal",
                     "stop_precision", "false_stop_rate", "goal_auc", mode="before")
    @classmethod
    def _finite(cls, value: Any) -> Any:
        return None if isinstance(value, float) and not math.isfinite(value) else value


class ResultsOut(BaseModel):
    job_id: int
    state: JobState
    episodes: int = Field(description="results included (after filters)")
    filters: dict[str, list[str] | None]
    table: list[CellOut] = Field(description="Table 1 layout: per curvature, easy/medium/hard then average")
    goal_auc: float | None = Field(default=None, description="goal-confidence ROC AUC pooled over every step of the results; null: undefined")
    goal_steps: int = Field(default=0, description="steps goal_auc pools")
    text: str = Field(description="the same table as text")


class OptionOut(BaseModel):
    name: str
    type: Literal["boolean", "integer", "number", "string"]
    default: Any = None
    description: str
    accepts: str = Field(description="the values it accepts, in words")
    choices: list[str] | None = None
    minimum: float | None = None
    maximum: float | None = None
    exclusive_minimum: bool = False
    nullable: bool = Field(default=False, description="null means the agent's own default")


class AgentOut(BaseModel):
    name: str
    description: str
    privileged: bool = Field(description="needs ground truth: the sim workers run it (no human feedback)")
    version: str | None = Field(description="version of the package that registers it (installed here, or as a worker offers it)")
    distribution: str | None = Field(description="the package that registers it; null when only a worker offers it")
    installed: bool = Field(description="installed beside the api; false: known only from the agent workers that offer it")
    served_by: list[str] = Field(description="live agent workers that serve it (a privileged agent: every sim worker runs it)")
    options: list[OptionOut] = Field(description="what a job's variant may set (POST /jobs refuses anything else with 422)")


class LeaderboardRowOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    agent: str
    variant: dict[str, Any]
    checkpoint: str | None = Field(description="the job's checkpoint (a path on the agent workers); null: the default weights")
    checkpoint_digest: str | None = Field(description="digest of the default weights the job ran on (null: unknown, or a checkpoint path)")
    job_id: int
    job: str = Field(description="the job's REST path")
    owner: str | None = Field(default=None, description="the user who submitted the job")
    finished_at: datetime | None
    episodes: int
    success: float = Field(description="% of the episodes")
    success_ci: tuple[float, float] = Field(description="95 % Wilson interval of success, %")
    spl: float = Field(description="mean SPL, %")
    spl_ci: tuple[float, float] = Field(description="95 % normal-approximation interval of the mean SPL, %")
    averages: dict[str, dict[str, float]] = Field(description="per curvature, Table 1's Average column: success and SPL, %")


class LeaderboardTableOut(BaseModel):
    episode_set: str = Field(description="digest of the episode keys the table's jobs ran: tables never mix episode sets")
    episodes: int
    rows: list[LeaderboardRowOut] = Field(description="one per agent, variant and checkpoint, its latest done job; by success")


class LeaderboardOut(BaseModel):
    split: str
    subset: str | None
    tables: list[LeaderboardTableOut] = Field(description="one per episode set, the largest first")


class SplitOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    name: str
    episodes: int
    houses: int = Field(description="distinct houses (scenes) of its episodes")
    house_files: int = Field(description="house files in DATA/houses/<name>/")
    cells: dict[str, int] = Field(description="episodes per curvature_difficulty cell; a cell its houses could not fill is 0 or absent")
    subsets: list[str] = Field(description="named subsets a job may ask for")
    problem: str | None = Field(default=None, description="why some of its files could not be read")


class WorkerOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    kind: str
    host: str | None
    first_seen: datetime
    last_seen: datetime
    alive: bool
    leases: int = Field(description="episodes it holds now")


class HealthOut(BaseModel):
    status: Literal["ok", "degraded"]
    database: str
    bridge: str = Field(description="'none' when the api runs without a bus bridge, else running/stopped")


class InterventionIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    episode_key: str = Field(min_length=1, max_length=256, description="the episode, 'scene/episode_id'")
    node_id: int = Field(ge=0, le=DB_INT_MAX, description="landmark / graph node the person points at")
    kind: InterventionKind
    source: InterventionSource = InterventionSource.HUMAN


class InterventionOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    job_id: int
    episode_key: str
    node_id: int
    kind: str
    source: str
    created_at: datetime
    delivered: bool


class ErrorOut(BaseModel):
    detail: Any
    message: str = Field(description="one line naming the field at fault")


class MeOut(BaseModel):
    name: str = Field(description="the user of the bearer token")
    role: Role = Field(description="admin: everything; submitter: submit, cancel and steer its own jobs; viewer: read")


class AuditOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    at: datetime
    actor: str = Field(description="the user who did it (\"api\": the api itself; \"local:NAME\": `feudalnav users` run by NAME)")
    action: AuditAction
    target: str = Field(description="what it was done to, e.g. \"job 3\" or \"user alice\"")
    detail: dict[str, Any]
