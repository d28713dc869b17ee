"""Which agents the service can evaluate, and where: the agents installed beside the api (services.agent_registry)
and those each live agent worker announces (its AgentCatalog, fetched by the bus bridge when its token appears).

- A job may name an agent installed here or one a live agent worker offers (the api need not have a worker's
  plugins installed); its variant is checked against the options the agent declares, here or in the offer.
- Episodes of a non-privileged agent are leased only with an agent worker that serves it. An agent worker whose
  catalog has not arrived (just started, or of a build before catalogs) is taken to serve the built-in agents.
- A job whose agent no live worker serves waits, and says so (`waiting_for`), instead of failing its episodes.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

from sqlalchemy import select
from sqlalchemy.orm import Session

from api.episode_selection import SelectionError
from api.scheduler.base import SchedulerBase
from api.scheduler.records import AgentListing, AgentOffer
from services.agent_options import option_from_json
from services.agent_registry import agent_spec, agents
from services.agents import AgentSpec
from services.builtin_agents import BUILTIN_AGENTS
from services.db.models import Worker
from services.messages import AgentCatalog
from services.states import WorkerKind

log = logging.getLogger("api.scheduler")


def offers_of(catalog: AgentCatalog) -> list[AgentOffer]:
    """The offers of an agent worker's catalog; an agent whose options cannot be read is left out, and logged."""
    out = []
    for agent in catalog.agents:
        try:
            options = tuple(option_from_json(o) for o in agent.options)
        except ValueError as err:
            log.warning("agent worker %s offers agent %s with options that cannot be read (%s): not used",
                        catalog.agent_worker_id, agent.name, err)
            continue
        out.append(AgentOffer(agent.name, agent.version, agent.description, options, agent.checkpoint_digest))
    return out


def waiting_text(agent: str) -> str:
    return f"waiting for a worker that serves {agent}"


class CatalogMixin(SchedulerBase):
    def worker_offers(self, worker_id: str, offers: Sequence[AgentOffer]) -> None:
        """Agent worker `worker_id` serves these agents (its announcement replaces any earlier one)."""
        with self._lock:
            self._offers[worker_id] = {o.name: o for o in offers}

    def offered_digest(self, worker_id: str, agent: str) -> str | None:
        """The digest of the default weights agent worker `worker_id` announced for `agent` (None: none, or unknown)."""
        offer = self._offers.get(worker_id, {}).get(agent)
        return offer.checkpoint_digest if offer is not None else None

    def serves(self, worker_id: str, agent: str) -> bool:
        offered = self._offers.get(worker_id)
        if offered is None:  # no catalog (yet): what every agent worker of this project can build
            return agent in BUILTIN_AGENTS and not BUILTIN_AGENTS[agent].privileged
        return agent in offered

    def agent_spec(self, name: str) -> AgentSpec:
        """The spec of agent `name`: installed here, else as a live agent worker offers it; SelectionError naming
        the agent field when neither."""
        try:
            return agent_spec(name)
        except ValueError as err:
            local_error = str(err)
        with self._lock, self._sessions() as s:
            alive = self._alive_agent_workers(s)
        for worker_id in alive:
            offer = self._offers.get(worker_id, {}).get(name)
            if offer is not None:
                return AgentSpec(name, f"(served by agent worker {worker_id})", False, offer.description, offer.options,
                                 version=offer.version)
        offered = sorted({n for w in alive for n in self._offers.get(w, {})} - set(agents()))
        more = f"; live agent workers also offer {offered}" if offered else ""
        raise SelectionError("agent", local_error + more)

    def waiting_for(self, agent: str, digest: str | None = None) -> str | None:
        """Why a job of `agent` (that ran on weights `digest`) gets no leases although it has queued episodes: no live
        agent worker serves it (with those weights); None when one does."""
        with self._lock, self._sessions() as s:
            return self._waiting_for(s, agent, digest)

    def _waiting_for(self, s: Session, agent: str, digest: str | None = None) -> str | None:
        spec = agents().get(agent)
        if spec is not None and spec.privileged:
            return None  # the sim workers run it
        serving = [w for w in self._alive_agent_workers(s) if self.serves(w, agent)]
        if any(digest is None or self.offered_digest(w, agent) in (None, digest) for w in serving):
            return None
        return waiting_text(agent) + (f" with the weights {digest} it started on" if serving else "")

    def agent_listing(self) -> list[AgentListing]:
        """Every agent a job may name: installed here and/or offered by live agent workers (GET /agents)."""
        with self._lock, self._sessions() as s:
            alive = self._alive_agent_workers(s)
        served: dict[str, list[str]] = {}
        for worker_id in alive:
            offered = self._offers.get(worker_id)
            for name in offered if offered is not None else [n for n in BUILTIN_AGENTS if self.serves(worker_id, n)]:
                served.setdefault(name, []).append(worker_id)
        out = [AgentListing(spec, True, tuple(served.get(name, ()))) for name, spec in agents().items()]
        for name in sorted(set(served) - set(agents())):
            out.append(AgentListing(self.agent_spec(name), False, tuple(served[name])))
        return sorted(out, key=lambda a: a.spec.name)

    @staticmethod
    def _alive_agent_workers(s: Session) -> list[str]:
        return list(s.scalars(select(Worker.id).where(Worker.kind == WorkerKind.AGENT, Worker.alive.is_(True)).order_by(Worker.id)))
