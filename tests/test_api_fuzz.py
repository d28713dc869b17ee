"""Schemathesis over the live OpenAPI schema of a running `feudalnav api` (uvicorn, embedded router), with and
without the bearer token, on a bounded budget: no server error (5xx), every response conforms to the schema
(status code, content type, headers, body), and input the schema forbids is refused with a 4xx.

Before the fuzzing a random-agent job runs to the end on real workers, so that the ids the fuzzer tries (jobs,
episodes from 1 up) find stored results and trajectories, not only 404s.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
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

from tests.test_service_support import TOKEN, Service, make_data

pytestmark = pytest.mark.slow

# cases per operation, auth and generation mode (positive: valid input; negative: input the schema forbids):
# 11 operations x 2 x 2 x 25 stay under a minute on the 2-core VM; FEUDALNAV_FUZZ_EXAMPLES=200 for a deeper run
MAX_EXAMPLES = int(os.environ.get("FEUDALNAV_FUZZ_EXAMPLES", "25"))
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_headers_conformance,
          response_schema_conformance, negative_data_rejection]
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
@pytest.mark.parametrize("token", [True, False], ids=["with-token", "without-token"])
def test_every_operation_answers_without_server_errors_and_as_documented(
    api_schema: schemathesis.BaseSchema, live: Service, mode: GenerationMode, token: bool
) -> None:
    headers = {"Authorization": f"Bearer {TOKEN}"} if token else {}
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
            "/jobs/{job_id}/interventions", "/workers", "/health"} <= paths, paths
