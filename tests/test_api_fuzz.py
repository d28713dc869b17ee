"""Schemathesis over the live OpenAPI schema of a running `feudalnav api` (uvicorn, embedded router), with the token of
each role (admin, submitter, viewer) and without one, on a bounded budget: no server error (5xx), every response conforms to the schema
(status code, content type, headers, body), and input the schema forbids is refused with a 4xx.

Before the fuzzing a random-agent job runs to the end on real workers, so that the ids the fuzzer tries (jobs,
episodes from 1 up) find stored results and trajectories, not only 404s.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from urllib.parse import quote

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings, strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.schemas import APIOperation
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.test_service_support import TOKEN, Service, make_data, tls

pytestmark = pytest.mark.slow

# cases per operation, auth and generation mode (positive: valid input; negative: input the schema forbids):
# 15 operations x 4 roles x 2 x 25; FEUDALNAV_FUZZ_EXAMPLES=200 for a deeper run
MAX_EXAMPLES = int(os.environ.get("FEUDALNAV_FUZZ_EXAMPLES", "25"))
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_headers_conformance,
          response_schema_conformance, negative_data_rejection]
ROLE_TOKENS: dict[str, str] = {}  # role -> token of a user the live service was given (admin: the api token)
BUDGET = settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    data = tmp_path_factory.mktemp("fuzz")
    make_data(data, houses=1, per_cell=1)
    svc = Service(data_dir=data, log_dir=tmp_path_factory.mktemp("fuzz-logs"))
    try:
        svc.start_api()
        svc.start_agent()
        svc.start_sim("sim-0", 2)
        job = svc.submit(agent="random", seed=1)
        assert svc.wait_job(job["id"], timeout=120)["state"] == "done", svc.logs()
        svc.procs.pop("sim-0").stop()  # nothing runs while the fuzzer submits jobs
        for name, role in (("sub", "submitter"), ("view", "viewer")):
            added = subprocess.run([sys.executable, "-m", "services.cli", "users", "add", name, "--role", role, "--data-dir",
                                    str(data)], env=svc.env(), capture_output=True, text=True, check=True)
            ROLE_TOKENS[role] = added.stdout.strip()
        yield svc
    finally:
        svc.stop()


@pytest.fixture(scope="module")
def api_schema(live: Service) -> schemathesis.BaseSchema:
    return schemathesis.openapi.from_url(f"{live.url}/openapi.json")  # the schema the running api serves


def fuzz_operation(operation: APIOperation, mode: GenerationMode, headers: dict[str, str]) -> None:
    """MAX_EXAMPLES cases of `mode` against one operation; raises (schemathesis's own report) at the first failure."""

    @BUDGET
    @given(case=operation.as_strategy(generation_mode=mode))
    def run(case: schemathesis.Case) -> None:
        case.call_and_validate(headers=headers, checks=CHECKS)

    run()


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE], ids=str)
@pytest.mark.parametrize("role", ["admin", "submitter", "viewer", "no-token"])
def test_every_operation_answers_without_server_errors_and_as_documented(
    api_schema: schemathesis.BaseSchema, live: Service, mode: GenerationMode, role: str
) -> None:
    token = TOKEN if role == "admin" else ROLE_TOKENS.get(role)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    operations = [result.ok() for result in api_schema.get_all_operations()]
    assert len(operations) >= 11, [op.label for op in operations]
    if mode == GenerationMode.NEGATIVE:  # an operation that takes no input has no input the schema forbids
        raw = api_schema.raw_schema["paths"]
        operations = [op for op in operations if {"parameters", "requestBody"} & set(raw[op.path][op.method.lower()])]
        assert len(operations) >= 9, [op.label for op in operations]
    failures = []
    for operation in operations:
        try:
            fuzz_operation(operation, mode, headers)
        except (Exception, BaseExceptionGroup) as err:  # every operation is fuzzed; all failures reported together
            failures.append(f"{operation.label}: {err}")
    assert not failures, "\n\n".join(failures) + "\n" + live.logs()[-4000:]


def test_the_schema_lists_every_rest_operation(api_schema: schemathesis.BaseSchema) -> None:
    paths = set(api_schema.raw_schema["paths"])
    assert {"/jobs", "/jobs/{job_id}", "/jobs/{job_id}/results", "/jobs/{job_id}/episodes", "/episodes/{episode_id}",
            "/jobs/{job_id}/interventions", "/workers", "/health", "/agents", "/leaderboard"} <= paths, paths


# ---------------------------------------------------------------------------------------------- the dashboard
# Its pages are not in the OpenAPI schema (include_in_schema=False), so the routes are read from the app itself and
# their path and query parameters fuzzed with hypothesis: any text, numbers of any size and sign, repeated and
# unknown parameters; no answer may be a server error.
ANY_VALUE = st.one_of(st.integers(-(2**70), 2**70).map(str), st.text(max_size=40), st.sampled_from(["", "0", "1", "-1", "all",
                      "smoke", "svc", "1,2", "../..", "%00", "1e309", "nan"]))


def dashboard_routes() -> list[tuple[str, list[str], list[str]]]:
    """(path template, path parameters, query parameters) of every dashboard page."""
    from fastapi.routing import APIRoute

    from api.dashboard import router

    routes = []
    for route in router(None).routes:  # type: ignore[arg-type]  (the routes only, never called)
        if isinstance(route, APIRoute) and "GET" in route.methods:
            routes.append((route.path, [p.name for p in route.dependant.path_params], [q.alias for q in route.dependant.query_params]))
    return routes


def test_every_dashboard_page_answers_any_parameters_without_a_server_error(live: Service) -> None:
    routes = dashboard_routes()
    assert {"/dashboard", "/dashboard/jobs/{job_id}", "/dashboard/compare", "/dashboard/episodes/{episode_id}",
            "/dashboard/leaderboard"} <= {r[0] for r in routes}, routes
    failures: list[str] = []
    seen: dict[str, set[int]] = {}
    with httpx.Client(base_url=live.url, timeout=30.0, verify=tls()) as client:
        for path, path_params, query_params in routes:
            names = st.sampled_from([*query_params, "x", "jobs", "offset"]) if query_params else st.sampled_from(["x", "offset"])

            @BUDGET
            @given(values=st.fixed_dictionaries({p: st.one_of(st.sampled_from(["1", "2", "3"]), ANY_VALUE) for p in path_params}),
                   query=st.lists(st.tuples(names, ANY_VALUE), max_size=4))
            def run(values: dict[str, str], query: list[tuple[str, str]]) -> None:
                url = path.format(**{k: quote(v, safe="") or "0" for k, v in values.items()})
                response = client.get(url, params=query)
                seen.setdefault(path, set()).add(response.status_code)
                if response.status_code >= 500:
                    failures.append(f"GET {url} {query}: {response.status_code} {response.text[:300]}")

            run()
    assert not failures, "\n".join(failures[:20]) + "\n" + live.logs()[-4000:]
    # the fuzz reached the pages themselves, not only their refusals
    assert all(codes & {200} for path, codes in seen.items() if path != "/dashboard/static/{name}"), seen
