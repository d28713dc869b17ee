"""The FeudalNav agent: HLM (encoder -> imitator -> MPM), MLM (WayNet + goal matching), LLW (classifier or Det).

One step: the observation is embedded (SMoG encoder, 128-d) and placed in 2-D by the isomap imitator; the visit
is added to the memory proxy map; WayNet reads RGB-D (or RGB, or 3 frames) plus the MPM crop and proposes a
waypoint (its x mode kept to the previous waypoint's side, ``waypoint_hysteresis``). The current view is matched
to the goal image:
- ``matcher="learned"`` (default): the goal head (agent_worker.nn.goalnet) over the encoder's features of both
  views gives P(stop), P(near) and the goal's image column; P(near) >= alpha_k puts the waypoint on that column,
  P(stop) >= alpha_m stops (thresholds stored with the head, chosen on val);
- ``matcher="orb"`` (the paper's shape): with keypoint confidence >= alpha_k the mean of the matched keypoints
  replaces the waypoint; with confidence >= alpha_m and (median depth at the matched keypoints <= 1 m or matched
  area fraction >= psi) the agent stops.
The stop comes once the rule has held ``stop_steps`` steps in a row, after up to ``close_in_steps`` steps toward the
goal estimate where one leads (feudalnav.close_in). Otherwise the worker turns the waypoint (+ depth) into an action.
Deviations from the paper, each kept because val said so (agent README): sightings place the goal point in the
dead-reckoned frame and the waypoint follows it (``homing``), with a turn in place where it puts the goal within reach
(``look_around``) and every ``scan_every_m`` walked without an estimate (feudalnav.start_scan.WalkScan), the closing
in before a stop, and a P(stop) of ``stop_orb_alpha`` or more stopping where ORB matches the goal image
(feudalnav.goal_rules); after ``unstuck_steps`` steps without a view-changing forward move,
an escape (feudalnav.unstuck); a forward move into an obstacle the depth image shows in the step's corridor, or after
a bump, becomes a turn until the corridor is clear (``clearance_m``, feudalnav.clearance).

Per-episode state (MPM, frame history, goal features) lives in the agent instance; networks are shared by all
agents built from the same checkpoint and variant, and ``act_batch`` runs them once for many episodes.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

import cv2
import numpy as np
import torch

from services.agent_options import options_dataclass
from services.agents import Capabilities
from services.det_rule import det_action
from agent_worker.feudalnav.beacon import Beacon
from agent_worker.feudalnav.clearance import Clearance
from agent_worker.feudalnav.close_in import CloseIn
from agent_worker.feudalnav.goal_rules import GoalDecision, mirrored, mirrored_p_stop, orb_decision, orb_second_look
from agent_worker.feudalnav.homing import GoalEstimate, LookAround, x_of_bearing
from agent_worker.feudalnav.landmarks import LandmarkGraph
from agent_worker.feudalnav.not_here import NotHere
from agent_worker.feudalnav.options import AgentOptions
from agent_worker.feudalnav.novelty import VisitMemory
from agent_worker.feudalnav.start_scan import StartScan, WalkScan
from agent_worker.feudalnav.unstuck import Unstuck
from agent_worker.nn.inputs import rgbd_tensor_array
from agent_worker.perception.matching import Features, Matcher
from agent_worker.perception.mpm import MemoryProxyMap
from agent_worker.feudalnav.models import Models, load_models
from agent_worker.nn.goalnet import GoalNet, ViewFeatures
from agent_worker.nn.checkpoints import WEIGHTS_DIR
from agent_worker.nn.worker import WORKER_ACTIONS
from services.nav_types import DEPTH_MAX_M, Action, Observation

DEFAULT_WEIGHTS = WEIGHTS_DIR  # the committed weights (agent_worker/nn/checkpoints.py)
# MPM pixels: a landmark node stands for the region this close to it, which is also what toward/away edit
FEEDBACK_RADIUS_PX = 3.0
# the paper's thresholds, for ORB; the learned matcher's come with its weights (chosen on the val houses)
PAPER_ALPHA = {"alpha_k": 0.7, "alpha_m": 0.7}
GOAL_WAYPOINT_Y = 0.45  # the learned matcher gives the goal's column; a row above the Det rule's 0.6 H line


@dataclass(frozen=True)
class StepInfo:
    """What the last step decided, for logging, dashboards and human feedback."""

    latent_xy: tuple[float, float]
    waynet_waypoint: tuple[float, float]  # normalised (x, y)
    waypoint: tuple[float, float]  # after goal matching
    goal_confidence: float
    goal_area_fraction: float
    goal_depth_m: float | None
    action: Action


@dataclass
class FeudalNavAgent:
    capabilities: ClassVar[Capabilities] = Capabilities(goal_confidence=True, waypoint=True, landmarks=True,
                                                        interventions=True, episode_info=True, batched=True)
    options: AgentOptions
    models: Models
    mpm: MemoryProxyMap = field(init=False)
    last: StepInfo | None = field(init=False, default=None)

    @staticmethod
    def act_batch(agents: Sequence[FeudalNavAgent], observations: Sequence[Observation]) -> list[Action]:
        return act_batch(agents, observations)

    def __post_init__(self) -> None:
        self.mpm = MemoryProxyMap(self.models.mpm_config)
        self.landmarks = LandmarkGraph(self.models.mpm_config.px_per_unit, FEEDBACK_RADIUS_PX)
        self.matcher = Matcher(self.models.calibration, max_side=self.models.manifest.match_side)
        learned = self.options.matcher == "learned" and self.options.goal_matching
        defaults = self.models.goal_alpha if learned else PAPER_ALPHA
        self.alpha_k = self.options.alpha_k if self.options.alpha_k is not None else float(defaults["alpha_k"])
        self.alpha_m = self.options.alpha_m if self.options.alpha_m is not None else float(defaults["alpha_m"])
        self._goal_view: ViewFeatures | None = None
        self._goal_mirrored: ViewFeatures | None = None
        self._goal_orb: Features | None = None
        self._stop_run = 0  # consecutive steps on which the stop rule held
        # WayNet "3rgbd" was trained on frames frame_stride steps apart: keep enough history to match that
        self._stride = max(1, self.models.manifest.frame_stride)
        self._history: deque[np.ndarray] = deque(maxlen=2 * self._stride + 1)
        self._goal: Features | None = None
        self.unstuck = Unstuck(window=self.options.unstuck_steps, stall_m=self.options.escape_stall_m)
        self.home = GoalEstimate(decay=self.options.home_decay, min_weight=self.options.home_min_weight)
        self.look = LookAround(turns=23 if self.options.look_around else 0, max_scans=self.options.look_around_scans,
                               near_m=self.options.look_around_m, confidence_at=self.options.look_around_confidence)
        self.start = StartScan(enabled=self.options.start_scan_best, min_near=self.options.start_scan_near)
        self.walk_scan = WalkScan(self.options.scan_every_m, self.options.scan_every_max)
        self.beacon = Beacon(enabled=self.options.feedback_beacon)
        self.not_here = NotHere(enabled=self.options.feedback_not_here, rule_out=self.options.look_rule_out)
        self.visits = VisitMemory(gain=self.options.novelty_gain)
        self.close_in = CloseIn(steps=self.options.close_in_steps, ahead=self.options.close_in_ahead,
                                confirm=self.options.close_in_confirm > 0, min_m=self.options.close_in_min_m)
        self.clearance = Clearance(half_width_m=self.options.clearance_m,
                                   near_goal_bumps=self.options.clearance_near_goal_bumps,
                                   stall_m=self.options.clearance_stall_m)
        if self.options.threads > 0:
            torch.set_num_threads(self.options.threads)

    # ---- Agent protocol ---------------------------------------------------------------------------------
    def reset(self, goal: Observation, *, seed: int) -> None:
        self.seed = seed  # the agent is deterministic; kept for logs and any future sampling
        self.mpm.reset()
        self.landmarks.reset()
        self._history.clear()
        self.last = None
        self._stop_run = 0
        for part in (self.unstuck, self.home, self.look, self.start, self.walk_scan, self.beacon, self.not_here,
                     self.close_in, self.clearance, self.visits):
            part.reset()
        self.visits.visit(self.home.pose)
        if self.options.matcher == "learned":
            arr = rgbd_tensor_array(goal.rgb, goal.depth, self.models.image_size)
            self._goal_view = self.models.nets.views(arr[None])[0]
            self._goal_mirrored = self.models.nets.views(mirrored(arr[None]))[0] if self.options.stop_mirrored > 0 else None
            self._goal_orb = self.matcher.features(goal.rgb) if self.options.stop_orb > 0 or self.options.stop_orb_alpha > 0 else None
            self._goal = _NO_ORB_FEATURES
        else:
            self._goal = self.matcher.features(goal.rgb)

    def act(self, observation: Observation) -> Action:
        return act_batch([self], [observation])[0]

    def episode_info(self) -> dict[str, Any]:
        """Per-episode diagnostics for in-process results: escapes started, forward moves that were blocked, goal
        sightings that placed the goal point, look-arounds, beacons reached, places the partner ruled out, approaches
        closing in on a stop, forward moves turned aside for clearance."""
        return {"escapes": self.unstuck.escapes, "blocked_moves": self.unstuck.bumps,
                "goal_sightings": self.home.sightings, "look_arounds": self.look.scans,
                "beacons_reached": self.beacon.arrivals, "not_here": len(self.not_here.places),
                "ruled_out": len(self.not_here.unseen),
                "close_ins": self.close_in.started, "clearance_turns": self.clearance.vetoes,
                "bump_turns": self.clearance.bump_vetoes}

    @property
    def last_goal_confidence(self) -> float | None:
        """The goal-match confidence behind the last action (None before the first): evaluation diagnostics."""
        return None if self.last is None or not self.options.goal_matching else float(self.last.goal_confidence)

    @property
    def last_waypoint(self) -> tuple[float, float] | None:
        """The waypoint behind the last action, (x, y) in 0..1 of the image, after goal matching (kept frames)."""
        return None if self.last is None else self.last.waypoint

    # ---- human feedback ---------------------------------------------------------------------------------
    def landmark_view(self) -> tuple[dict[int, tuple[float, float]], int | None]:
        """Node -> dead-reckoned (x, y) in the start frame, and the current node: what the human partner sees."""
        return {n.node_id: n.position_m for n in self.landmarks.nodes}, self.landmarks.current

    def landmark_steps(self) -> dict[int, int]:
        """Node -> the step that made it."""
        return {n.node_id: n.step for n in self.landmarks.nodes}

    def intervene(self, intervention: dict[str, Any]) -> None:
        """An Intervention message (services.messages): ``node_id`` of the landmark graph, ``kind`` toward|away."""
        try:
            node_id, kind = int(intervention["node_id"]), str(intervention["kind"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"intervention needs an integer node_id and a kind: {err}") from None
        node = self.landmarks.node(node_id)
        self.feedback(kind, node.latent_xy)
        if kind == "toward":
            self.beacon.point_to(node_id, node.position_m, self.landmarks.pose, self.home.pose)
        else:
            self.beacon.leave(node_id)
            if node_id == self.landmarks.current and self.not_here.mark(self.home.pose[:2]):
                self.close_in.cancel()
                if self.home.xy is not None and self.not_here.covers(self.home.xy):
                    self.home.drop()

    def feedback(self, kind: str, latent_xy: tuple[float, float], radius_px: float = FEEDBACK_RADIUS_PX) -> None:
        """"toward": forget visits around a landmark (explore it again); "away": fill it in (avoid it)."""
        if kind == "toward":
            self.mpm.remove_region(latent_xy, radius_px)
        elif kind == "away":
            self.mpm.fill_region(latent_xy, radius_px)
        else:
            raise ValueError(f"feedback kind must be 'toward' or 'away', got {kind!r}")

    # ---- one step, split so that act_batch can batch the networks ---------------------------------------
    def _prepare(self, obs: Observation) -> np.ndarray:
        if self._goal is None:
            raise RuntimeError("FeudalNavAgent.act called before reset(goal, seed=...)")
        arr = rgbd_tensor_array(obs.rgb, obs.depth, self.models.image_size)
        self._history.appendleft(arr)
        self.unstuck.observe(obs.depth)
        if self.unstuck.bumped:
            self.home.undo_forward()
        return arr

    def _waynet_input(self) -> np.ndarray:
        v = self.options.variant
        cur = self._history[0]
        if v.inputs == "rgb":
            parts = [cur[:3]]
        elif v.inputs == "rgbd":
            parts = [cur]
        else:
            hist = list(self._history)
            parts = [hist[min(t * self._stride, len(hist) - 1)] for t in range(3)]
        if v.mpm:
            parts.append(self.mpm.render_crop(self.models.image_size))
        return np.concatenate(parts, axis=0)

    def _prev_waypoint_x(self) -> float | None:
        return None if self.last is None else self.last.waynet_waypoint[0]

    def _goal_match(self, obs: Observation) -> MatchResult | None:
        if not self.options.goal_matching or self._goal is None or self.options.matcher != "orb":
            return None
        return self.matcher.match_features(self.matcher.features(obs.rgb), self._goal)

    def _rules(self, obs: Observation, wp: tuple[float, float], head: tuple[float, float, float, float] | None
               ) -> tuple[Action | None, tuple[float, float], float | None, GoalDecision]:
        """The rules above the worker, in priority order: (their action or None for the worker, the waypoint after
        goal matching and the beacon, the goal estimate's distance or None, the goal decision)."""
        decision = GoalDecision(wp, 0.0, 0.0, None, False)
        if head is not None:
            decision = self._learned_decision(*head, wp)
        elif (m := self._goal_match(obs)) is not None:
            decision = orb_decision(m, obs, wp, self.alpha_k, self.alpha_m, self.options.psi, self.options.stop_depth_m)
        final = decision.waypoint
        rel = self.home.relative()  # the goal estimate after this step's sighting, for the rules below
        goal_m = None if rel is None else rel[0]
        if (to := self.beacon.steer(self.home.pose)) is not None and rel is None:
            final = (x_of_bearing(to[1]), GOAL_WAYPOINT_Y)  # the partner's landmark, while no goal estimate steers
        if self.beacon.arrived or (self.options.start_scan and self.last is None):
            self.look.start(self.home.pose)  # the partner's landmark reached, or the episode's first step
        elif self.walk_scan.due(self.home.pose, rel is not None, self.look.active or self.start.active):
            self.look.start(self.home.pose, counted=False)
        self._stop_run = self._stop_run + 1 if decision.stop else 0
        stop_rule = (self._stop_run >= self.options.stop_steps and not self.start.active  # the start scan only looks
                     and not self.not_here.covers(self.home.pose[:2]))
        action = self.close_in.step(stop_rule, rel, self.unstuck.bumped,
                                    decision.confidence >= self.options.close_in_confirm)
        if action is None and self.start.active:
            action = Action.TURN_LEFT
            self.unstuck.hold()
            if (best := self.start.turned()) is not None:  # the turn is complete: its best sighting places the goal
                self.home.measure(best.x, best.range_m, best.p_near, pose=best.pose)
        if action is None and (self.look.active or (head is not None and self.options.homing)):
            action = self.look.step(rel, self.home.pose, decision.confidence, self.home.xy)
            if self.not_here.after_scan(self.look.finished, self.home.xy):
                self.home.drop()
            if action is not None:
                self.unstuck.hold()
        if action is None:
            corridor_blocked = self.options.clearance_escapes and self.clearance.blocked(obs.depth)
            near_goal = goal_m is not None and goal_m < self.clearance.near_goal_m
            action = self.unstuck.override(obs.depth, corridor_blocked, near_goal)
        if action is not None:
            self.clearance.cancel()  # the stop, the closing in, a look-around or an escape took this step
        elif self.options.worker == "det":
            det = det_action((final[0] * obs.width, final[1] * obs.height), obs.depth, obs.width, obs.height)
            action = self.clearance.check(det, obs.depth, final[0], self.unstuck.last_change, goal_m,
                                          self.unstuck.progress)
        return action, final, goal_m, decision

    def _learned_decision(self, p_stop: float, p_near: float, x: float, range_m: float,
                          wp: tuple[float, float]) -> GoalDecision:
        """The learned head: P(near) >= alpha_k steers to the goal's column; P(stop) >= alpha_m stops. With
        homing (and a head with a range output) a sighting places the goal point instead; the agent steers to the
        estimate while it lasts (and stops within home_stop_m of it when that is > 0)."""
        if self.options.near_from_stop:
            p_near = max(p_near, p_stop)  # a view within the stop radius is also near
        stop = p_stop >= self.alpha_m
        if not self.options.homing or not math.isfinite(range_m):
            return GoalDecision((x, GOAL_WAYPOINT_Y) if p_near >= self.alpha_k else wp, p_stop, 0.0, None, stop)
        if p_near >= self.alpha_k:
            if self.start.active:
                self.start.sighting(p_near, x, range_m, self.home.pose)  # placed once the start scan is complete
            else:
                self.home.measure(x, range_m, p_near, veto=self.not_here.covers_sighting)
        rel = self.home.relative()
        if rel is None:
            return GoalDecision(wp, p_stop, 0.0, None, stop)
        dist, bearing = rel
        stop = stop or (dist < self.options.home_stop_m and p_stop >= self.options.home_stop_confidence)
        return GoalDecision((x_of_bearing(bearing), GOAL_WAYPOINT_Y), p_stop, 0.0, None, stop)


_NO_ORB_FEATURES = Features(np.zeros((0, 2), np.float32), None, (0, 0))


def act_batch(agents: Sequence[FeudalNavAgent], observations: Sequence[Observation]) -> list[Action]:
    """One step for each (agent, observation) pair, the networks run once per shared checkpoint."""
    if len(agents) != len(observations):
        raise ValueError(f"{len(agents)} agents but {len(observations)} observations")
    actions: list[Action | None] = [None] * len(agents)
    groups: dict[int, list[int]] = {}
    for i, a in enumerate(agents):
        groups.setdefault(id(a.models), []).append(i)
    for idx in groups.values():
        models = agents[idx[0]].models
        nets = models.nets
        arrs = np.stack([agents[i]._prepare(observations[i]) for i in idx])
        with torch.no_grad():
            views, latent = nets.views(arrs)
            for k, i in enumerate(idx):
                agents[i].mpm.add((float(latent[k, 0]), float(latent[k, 1])))
                agents[i].landmarks.observe((float(latent[k, 0]), float(latent[k, 1])))
            way_logits = nets.waynet(np.stack([agents[i]._waynet_input() for i in idx]))[0]
            prev = [agents[i]._prev_waypoint_x() for i in idx]
            hyst = np.array([agents[i].options.waypoint_hysteresis for i in idx], dtype=np.float32)
            prev_x = np.array([0.5 if p is None else p for p in prev], dtype=np.float32)
            x_w = (np.stack([agents[i].visits.weights(agents[i].home.pose, observations[i].depth, models.waynet.nx)
                             for i in idx])
                   if any(agents[i].visits.gain > 0 for i in idx) else None)
            way = models.waynet.decode(way_logits, prev_x if bool((hyst > 0).any()) else None, hyst, x_w).numpy()
            learned = [k for k, i in enumerate(idx) if agents[i].options.goal_matching
                       and agents[i].options.matcher == "learned" and agents[i]._goal_view is not None]
            heads: dict[int, tuple[float, float, float, float]] = {}
            if learned:
                assert nets.goal is not None  # loaded with need_goal_net for the learned matcher
                cur = views.index(torch.tensor(learned))
                goal = ViewFeatures.cat([agents[idx[k]]._goal_view for k in learned])  # type: ignore[misc]
                out = nets.goal(*(t.numpy() for t in (*cur.parts(), *goal.parts())))[0]
                p_stop, p_near, gx, grange = (t.tolist() for t in GoalNet.decode(torch.from_numpy(out)))
                heads = {k: (p_stop[n], p_near[n], gx[n], grange[n]) for n, k in enumerate(learned)}
                second = [k for k in learned if agents[idx[k]]._goal_mirrored is not None and heads[k][0] >= agents[idx[k]].alpha_m]
                if second:
                    goals = ViewFeatures.cat([agents[idx[k]]._goal_mirrored for k in second])  # type: ignore[misc]
                    for k, p in zip(second, mirrored_p_stop(nets, arrs[second], goals)):
                        if p < agents[idx[k]].options.stop_mirrored:
                            heads[k] = (min(heads[k][0], p), *heads[k][1:])
                for k in learned:
                    if (a := agents[idx[k]])._goal_orb is not None:
                        p = orb_second_look(heads[k][0], a.alpha_m, a.options.stop_orb, a.options.stop_orb_alpha,
                                            a.matcher, observations[idx[k]].rgb, a._goal_orb)
                        heads[k] = (p, *heads[k][1:])
        pending: list[tuple[int, tuple[float, float], np.ndarray, float | None]] = []
        for k, i in enumerate(idx):
            a, obs = agents[i], observations[i]
            wp = (float(way[k, 0]), float(way[k, 1]))
            actions[i], final, goal_m, decision = a._rules(obs, wp, heads.get(k))
            if actions[i] is None:
                pending.append((i, final, _depth_grid(obs.depth, models.manifest.depth_grid), goal_m))
            a.last = StepInfo((float(latent[k, 0]), float(latent[k, 1])), wp, final, decision.confidence,
                              decision.area, decision.depth_m, actions[i] if actions[i] is not None else Action.STOP)
        if pending:
            assert nets.worker is not None  # built with need_worker for the classifier worker
            logits = nets.worker(np.stack([p[2] for p in pending]), np.array([p[1] for p in pending], dtype=np.float32))[0]
            for (i, final, _, goal_m), c in zip(pending, logits.argmax(1).tolist()):
                actions[i] = agents[i].clearance.check(WORKER_ACTIONS[c], observations[i].depth, final[0],
                                                       agents[i].unstuck.last_change, goal_m, agents[i].unstuck.progress)
                agents[i].last = replace(agents[i].last, action=actions[i])  # set just above for this agent
    out = [a if a is not None else Action.STOP for a in actions]
    for a, act in zip(agents, out):
        a.landmarks.advance(act)  # dead reckoning from the agent's own actions
        a.unstuck.record(act)
        a.home.advance(act)
        a.visits.visit(a.home.pose)
    return out


def _depth_grid(depth: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    return (cv2.resize(depth.astype(np.float32), grid, interpolation=cv2.INTER_AREA) / DEPTH_MAX_M).astype(np.float32)


def make_agent(**options: Any) -> FeudalNavAgent:
    """Build a FeudalNav agent; options are the fields of AgentOptions (unknown names are an error)."""
    opts = options_dataclass(AgentOptions, options, "FeudalNav")
    path = Path(opts.checkpoint).expanduser().resolve() if opts.checkpoint else DEFAULT_WEIGHTS
    models = load_models(path, opts.variant.name, opts.worker == "classifier",
                         opts.goal_matching and opts.matcher == "learned", opts.backend, opts.threads)
    return FeudalNavAgent(opts, models)
