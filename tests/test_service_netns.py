"""Across hosts: the api + router, a sim worker and an agent worker in three network namespaces joined by veth
links (tests/netns_support.py): a random-agent job over the links, whose sim worker's link is cut mid-job for longer
than the lease that notices it (Zenoh's link lease, 4 s here; the api's lease_timeout_s is kept above the longest
episode, see netns_support) and restored. The job completes with one result per episode, equal to the in-process
run, and the same sim worker process serves again.

Needs root (or CAP_SYS_ADMIN) for `ip netns`; skipped, with the reason, where a namespace cannot be made.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.netns_support import CUT_S, LEASE_TIMEOUT_S, MAX_STEPS, SEED, NetnsService, build_job, netns_lab, netns_unavailable, run_cut_scenario
from tests.test_service_faults import check_exactly_once
from tests.test_service_support import in_process_results

_WHY_NOT = netns_unavailable()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(_WHY_NOT is not None, reason=f"network namespaces unavailable: {_WHY_NOT}")]


@pytest.fixture(scope="module")
def job_data(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("svc-netns")
    episodes = build_job(d)
    return d, in_process_results(d, episodes, "random", seed=SEED, max_steps=MAX_STEPS)


def test_a_cut_sim_link_requeues_its_leases_and_the_reconnected_worker_serves_again(job_data, tmp_path: Path) -> None:
    data_dir, reference = job_data
    with netns_lab() as lab:
        svc = NetnsService(data_dir=data_dir, log_dir=tmp_path, lab=lab)
        try:
            job, fig = run_cut_scenario(svc)
            assert fig.leased_at_cut, f"nothing was leased when the link went down: {fig}"
            # every lease the cut-off worker held went back to the queue while the link was down
            assert sorted(fig.cut_to_requeue_s) == fig.leased_at_cut, (fig, svc.logs())
            assert max(fig.cut_to_requeue_s.values()) < CUT_S
            assert all("timed out" in r or "disappeared" in r for r in fig.requeue_reasons.values()), fig.requeue_reasons
            # the job completes after the link is back: one result per episode, each equal to the in-process run
            check_exactly_once(svc, job, reference)
            # ... served by the same sim worker process, which reconnected by itself
            assert svc.procs["sim-0"].alive()
            assert fig.results_after_restore >= len(fig.leased_at_cut)
            rows = svc.episodes(job)
            assert {r["sim_worker"] for r in rows} == {"sim-0"}
            with svc.client() as c:
                workers = {w["id"]: w for w in c.get("/workers").json()}
            assert workers["sim-0"]["alive"] and workers["agent-0"]["alive"], workers
            print(f"lease timeout {LEASE_TIMEOUT_S:g} s, link down {CUT_S:g} s: cut to requeue {fig.cut_to_requeue_s} s")
        finally:
            svc.stop()
