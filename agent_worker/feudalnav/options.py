"""FeudalNav's options (`make_agent`'s keyword arguments): what each part of the agent does, and their checks.

The api checks jobs' options without torch from services/agent_options.py's OptionSpecs, which state the same
defaults and ranges; tests/test_agent_options.py keeps the two in step.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.agent_options import DEFAULT_BACKEND, check_field_types
from agent_worker.nn.backends import BACKENDS
from agent_worker.nn.waynet import INPUTS, WayNetVariant

WORKERS = ("classifier", "det")
MATCHERS = ("learned", "orb")


@dataclass(frozen=True)
class AgentOptions:
    checkpoint: str | None = None  # folder written by `feudalnav train`; None = the packaged weights
    mpm: bool = True  # feed the memory proxy map to WayNet ("no MPM" ablation: False)
    waynet_input: str = "rgbd"  # rgb | rgbd | 3rgbd
    worker: str = "classifier"  # classifier | det
    goal_matching: bool = True
    matcher: str = "learned"  # learned (goal head over the encoder) | orb (keypoints, the paper's shape)
    alpha_k: float | None = None  # goal-match confidence that overrides the waypoint; None = the matcher's default
    alpha_m: float | None = None  # goal-match confidence needed to stop; None = the matcher's default
    psi: float = 0.85  # matched area fraction that allows a stop (orb)
    stop_depth_m: float = 1.0  # median depth at the matched keypoints that allows a stop (orb)
    # WayNet's x mode keeps to the previous waypoint's side unless the other side is (1 + this) times as likely
    # (agent_worker.nn.waynet.side_weights); 0 = the plain mode, as trained. It stops left-right dithering between
    # the bins head's two modes (agent README, "Dithering")
    waypoint_hysteresis: float = 1.0
    # stop once the stop rule has held on this many consecutive steps (1 = the paper: at the first)
    stop_steps: int = 1
    # after this many steps without a forward move that changed the view, turn to the freer side and move on
    # (agent_worker.feudalnav.unstuck, a deviation from the paper); 0 = never
    unstuck_steps: int = 12
    # learned matcher with a range output: place the goal point in the dead-reckoned frame from the head's column and
    # range, steer to it while it lasts (feudalnav.homing, a deviation); also stop within home_stop_m of it (0: off)
    homing: bool = True
    home_stop_m: float = 0.0
    home_stop_confidence: float = 0.0  # and that stop also needs P(stop) >= this; 0 = the estimate alone
    home_decay: float = 0.85  # the weight an earlier sighting keeps per step in the goal estimate
    home_min_weight: float = 0.0  # the estimate steers once its sightings' weight has reached this (0: at the first)
    # with homing: turn in place once where the estimate puts the goal point within look_around_m (the stop rule sees
    # the goal only facing its way); at most look_around_scans times an episode, 1 m apart
    look_around: bool = True
    look_around_scans: int = 3
    look_around_m: float = 0.75
    look_around_confidence: float = 0.0  # also where this step's P(stop) is at least this, below the stop's (0: off)
    # with homing: the episode starts with a turn in place (one of the look-arounds), so that a goal in sight from the
    # start is placed before the first move
    start_scan: bool = False
    start_scan_best: bool = False  # a full turn first, whose best sighting alone places the goal (start_scan.py)
    start_scan_near: float = 0.0  # ... where its P(near) reaches this (0: any sighting that passed alpha_k)
    # a look-around once this many metres have been walked since the last, where no goal estimate steers (WalkScan, a
    # deviation kept because val said so: agent README, "Looking around on the way"), at most scan_every_max an
    # episode, beside the look_around_scans; 0 = off
    scan_every_m: float = 2.0
    scan_every_max: int = 3
    # with homing: where the stop rule holds, first take up to this many forward steps toward the goal estimate
    # where one leads (agent_worker.feudalnav.close_in, a deviation); 0 = stop where the rule holds
    close_in_steps: int = 2
    # closing in without a usable estimate (none, within a step, off to the side): straight ahead (False: stop)
    close_in_ahead: bool = False
    # closing in ends in a stop only where the view there has P(stop) >= this (else the hierarchy goes on; at most
    # close_in.MAX_UNCONFIRMED times an episode); 0 = stop regardless
    close_in_confirm: float = 0.0
    # closing in leads only to an estimate farther than this (m), and ends once the estimate is this near (0.25: a step)
    close_in_min_m: float = 0.25
    # a forward move of the hierarchy whose swept corridor (this half-width, m) holds an obstacle point of the depth
    # image becomes a turn away from it (agent_worker.feudalnav.clearance, a deviation); 0 = off
    clearance_m: float = 0.15
    # the escape's forward moves (unstuck_steps) also wait for a clear corridor: it turns on while one is blocked
    clearance_escapes: bool = False
    # within 1.5 m of the goal estimate, where the corridor check is off, a bump still turns the agent aside
    clearance_near_goal_bumps: bool = True
    # the learned head's P(near) is taken as at least its P(stop): a goal within the stop radius is near too (the two
    # outputs are trained apart and need not agree)
    near_from_stop: bool = False
    # WayNet's x bins weighted by 1 + this x the share of unwalked floor along their bearing (dead-reckoned visits;
    # agent_worker.feudalnav.novelty, a deviation); 0 = off
    novelty_gain: float = 0.0
    # a forward move whose forward part (read from the frames) is under this many metres counts as a bump (0: off)
    clearance_stall_m: float = 0.0
    # the same for the escape (unstuck_steps): such a move counts as one that did not move (0: off)
    escape_stall_m: float = 0.0
    # a partner's "toward" click also makes the node the waypoint's target until reached, then a turn in place
    # (agent_worker.feudalnav.beacon, a deviation from the paper's MPM edit alone, kept because val said so)
    feedback_beacon: bool = True
    # a partner's "away" on the agent's own node also says "not here" (agent_worker.feudalnav.not_here, a deviation)
    feedback_not_here: bool = True
    # a look-around whose best P(stop) stays below this rules its goal estimate's place out (feudalnav.not_here); 0 = off
    look_rule_out: float = 0.0
    # a stop also needs the goal head's P(stop) >= this on the mirrored pair, both views flipped left-right
    # (feudalnav.goal_rules.mirrored_p_stop); where it falls short, P(stop) is the mirrored pair's; 0 = off
    stop_mirrored: float = 0.0
    stop_orb: float = 0.0  # a stop also needs ORB's calibrated match confidence with the goal image >= this (0 = off)
    # a P(stop) of at least this, below alpha_m, also stops where ORB keypoints match the goal image (a second cue,
    # independent of the head: feudalnav.goal_rules.orb_second_look; agent README, "ORB's word at the stop"); 0 = off
    stop_orb_alpha: float = 0.9
    threads: int = 0  # torch threads; 0 = leave torch's default
    # where the networks run (agent_worker.nn.backends): torch eager, or ONNX Runtime on graphs exported from the
    # same weights into the data folder's cache at first use; onnx-int8: WayNet quantized (agent_worker.nn.int8)
    backend: str = DEFAULT_BACKEND

    def __post_init__(self) -> None:
        check_field_types(self)
        for name, allowed in (("backend", BACKENDS), ("waynet_input", INPUTS), ("worker", WORKERS), ("matcher", MATCHERS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.stop_steps < 1:
            raise ValueError(f"stop_steps must be >= 1, got {self.stop_steps}")
        for name in ("stop_depth_m", "home_stop_m", "look_around_scans", "look_around_m", "clearance_m", "clearance_stall_m",
                     "escape_stall_m", "close_in_steps", "close_in_min_m", "scan_every_m", "scan_every_max", "unstuck_steps", "waypoint_hysteresis", "novelty_gain", "home_min_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("alpha_k", "alpha_m", "psi", "close_in_confirm", "home_decay", "home_stop_confidence", "look_rule_out",
                     "look_around_confidence", "stop_mirrored", "start_scan_near", "stop_orb", "stop_orb_alpha"):
            v = getattr(self, name)
            if v is not None and not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")

    @property
    def variant(self) -> WayNetVariant:
        return WayNetVariant(self.waynet_input, self.mpm)
