"""The REST surface of the running service refuses bad input and missing or wrong tokens, with clear errors."""

from __future__ import annotations


import httpx
import pytest

from tests.test_service_support import SPLIT, TOKEN, Service, make_data, tls


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("svc-rest")
    make_data(d, houses=1, per_cell=1)
    svc = Service(data_dir=d, log_dir=tmp_path_factory.mktemp("svc-rest-logs"))
    try:
        svc.start_api()
        yield svc
    finally:
        svc.stop()


def post(svc: Service, body: dict, token: str | None = TOKEN) -> httpx.Response:
    headers = {"Authorization": f"Bearer {token}"} if token is not None else {}
    return httpx.post(f"{svc.url}/jobs", json=body, headers=headers, timeout=30, verify=tls())


def test_missing_and_wrong_token_are_refused(service: Service) -> None:
    body = {"agent": "random", "split": SPLIT}
    r = post(service, body, token=None)
    assert r.status_code == 401 and "token" in r.text
    r = post(service, body, token="not-the-token")
    assert r.status_code == 401 and "invalid bearer token: unknown token" in r.text
    r = httpx.delete(f"{service.url}/jobs/1", timeout=30, verify=tls())
    assert r.status_code == 401
    assert httpx.get(f"{service.url}/jobs", timeout=30, verify=tls()).status_code == 200  # reading needs no token


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"agent": "nobody", "split": SPLIT}, "agent"),
        ({"split": SPLIT}, "agent"),
        ({"agent": "random", "split": "no-such-split"}, "split"),
        ({"agent": "random", "split": "../etc"}, "split"),
        ({"agent": "random", "split": SPLIT, "max_episodes": 0}, "max_episodes"),
        ({"agent": "random", "split": SPLIT, "curvatures": ["wiggly"]}, "curvatures"),
        ({"agent": "random", "split": SPLIT, "hf_mode": "telepathy"}, "hf_mode"),
        ({"agent": "random", "split": SPLIT, "bogus": 1}, "bogus"),
    ],
)
def test_bad_job_input_names_the_field(service: Service, body: dict, field: str) -> None:
    r = post(service, body)
    assert 400 <= r.status_code < 500, r.text
    assert field in r.json()["message"], r.json()


def test_unknown_ids_are_404(service: Service) -> None:
    assert httpx.get(f"{service.url}/jobs/999999", timeout=30, verify=tls()).status_code == 404
    assert httpx.get(f"{service.url}/episodes/999999", timeout=30, verify=tls()).status_code == 404
    assert httpx.get(f"{service.url}/jobs/0", timeout=30, verify=tls()).status_code == 422
