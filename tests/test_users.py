"""Users of one service (issue 26): tokens stored only as salted hashes, the `feudalnav users` command, what each role
may do on every mutating route, the api token of before as the first admin, the audit trail and the queue limit."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from hypothesis import given, settings as hsettings, strategies as st

from api.app import create_app
from api.settings import ApiSettings
from api.tokens import TOKEN_PREFIX, hash_secret, new_token, parse_token, verify_secret
from services.cli import main as cli
from tests.conftest import FAST_SCRYPT_N
from tests.test_api_support import TOKEN, api_settings, make_split

ADMIN = {"Authorization": f"Bearer {TOKEN}"}


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def users(settings: ApiSettings, *args: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """`feudalnav users ...` on the settings' data folder (in this process); (exit code, stdout, stderr)."""
    capsys.readouterr()
    code = cli(["users", *args, "--data-dir", str(settings.data_dir)])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture
def settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> ApiSettings:
    s = api_settings(tmp_path)
    make_split(s.episodes_dir, per_cell=2)
    # the command reads the same settings from the environment as the api does
    monkeypatch.setenv("FEUDALNAV_API_TOKEN", TOKEN)
    monkeypatch.setenv("FEUDALNAV_DATABASE_URL", s.resolved_database_url)
    return s


@pytest.fixture
def client(settings: ApiSettings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture
def people(client: TestClient, settings: ApiSettings, capsys: pytest.CaptureFixture[str]) -> dict[str, str]:
    """Tokens of: two submitters, a viewer, a second admin, and a revoked submitter."""
    tokens = {}
    for name, role in (("alice", "submitter"), ("bob", "submitter"), ("vera", "viewer"), ("root2", "admin"), ("gone", "submitter")):
        code, out, _ = users(settings, "add", name, "--role", role, capsys=capsys)
        assert code == 0
        tokens[name] = out.strip()
    assert users(settings, "revoke", "gone", capsys=capsys)[0] == 0
    return tokens


# ---------------------------------------------------------------------------------------------------- tokens


def test_a_hash_keeps_scrypts_interactive_parameters(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.undo()  # the api's own cost, not the suite's FAST_SCRYPT_N (tests/conftest.py)
    stored = hash_secret("a secret")
    assert stored.split("$")[:4] == ["scrypt", "16384", "8", "1"] and verify_secret("a secret", stored)


@given(st.text(min_size=1, max_size=80))
@hsettings(max_examples=15, deadline=None)
def test_a_hash_verifies_its_secret_only(secret: str) -> None:
    stored = hash_secret(secret)
    assert verify_secret(secret, stored) and not verify_secret(secret + "x", stored)
    scheme, n, r, p, salt, digest = stored.split("$")  # nothing but the parameters, the salt and the hash is kept
    assert (scheme, n, r, p) == ("scrypt", str(FAST_SCRYPT_N), "8", "1") and len(bytes.fromhex(salt)) == 16 and len(bytes.fromhex(digest)) == 32
    assert hash_secret(secret) != stored  # salted: the same secret hashes differently each time
    assert not verify_secret(secret, "md5$" + stored.partition("$")[2]) and not verify_secret(secret, "garbage")


def test_token_format() -> None:
    token_id, token = new_token()
    parsed = parse_token(token)
    assert token.startswith(TOKEN_PREFIX) and parsed.token_id == token_id and parsed.secret and len(token) > 50
    assert parse_token("test-token-0123456789").token_id is None  # the api token of before users: hashed whole
    assert parse_token(f"{TOKEN_PREFIX}nothex_abc").token_id is None


# ---------------------------------------------------------------------------------------------------- the command


def test_users_command(settings: ApiSettings, client: TestClient, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = users(settings, "add", "alice", capsys=capsys)
    token = out.strip()
    assert code == 0 and token.startswith(TOKEN_PREFIX) and "\n" not in token and "shown this once" in err
    assert client.get("/me", headers=bearer(token)).json() == {"name": "alice", "role": "submitter"}
    code, out, _ = users(settings, "list", capsys=capsys)
    assert code == 0 and token not in out
    lines = {line.split()[0]: line for line in out.splitlines()}
    assert "(the api token)" in lines["admin"] and " admin " in lines["admin"] and "submitter" in lines["alice"]
    for args, why in ((("add", "alice"), "user 'alice' exists (submitter)"),
                      (("add", "admin"), "'admin' is the api token's user"),
                      (("add", "no spaces"), "user name 'no spaces'"),
                      (("revoke", "nobody"), "no user 'nobody'"),
                      (("rotate", "nobody"), "no user 'nobody'")):
        code, _, err = users(settings, *args, capsys=capsys)
        assert code == 2 and why in err, err
    with pytest.raises(SystemExit):
        cli(["users", "add", "x", "--role", "king", "--data-dir", str(settings.data_dir)])
    assert "invalid choice: 'king'" in capsys.readouterr().err

    # rotate: the old token stops at once in the running api, the new one works
    code, out, _ = users(settings, "rotate", "alice", capsys=capsys)
    rotated = out.strip()
    assert code == 0 and rotated != token
    assert client.get("/me", headers=bearer(token)).status_code == 401
    assert client.get("/me", headers=bearer(rotated)).json()["name"] == "alice"
    # revoke: refused from the next request on, saying so; revoking twice says when it was
    assert users(settings, "revoke", "alice", capsys=capsys)[0] == 0
    r = client.get("/me", headers=bearer(rotated))
    assert r.status_code == 401 and "the token of user alice was revoked at" in r.json()["message"]
    code, _, err = users(settings, "revoke", "alice", capsys=capsys)
    assert code == 2 and "was revoked already" in err
    code, _, err = users(settings, "rotate", "alice", capsys=capsys)
    assert code == 2 and "is revoked" in err
    code, out, _ = users(settings, "list", "--json", capsys=capsys)
    assert '"name": "alice"' in out and '"active": false' in out


def test_the_api_token_is_the_first_admin_and_rotates(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """A token file of before users keeps working, as the admin; `users rotate admin` writes the new token into it, and
    the old one stops in the running api; the api restarted on the rotated file knows it."""
    monkeypatch.delenv("FEUDALNAV_API_TOKEN", raising=False)
    s = api_settings(tmp_path, api_token=None)
    monkeypatch.setenv("FEUDALNAV_DATABASE_URL", s.resolved_database_url)
    make_split(s.episodes_dir, per_cell=1)
    (tmp_path / "api_token").write_text("an-old-token-of-before-users\n")
    old = bearer("an-old-token-of-before-users")
    with TestClient(create_app(s)) as c:
        assert c.get("/me", headers=old).json() == {"name": "admin", "role": "admin"}
        assert c.post("/jobs", json={"agent": "random", "split": "test"}, headers=old).json()["owner"] == "admin"
        code, out, err = users(s, "rotate", "admin", capsys=capsys)
        new = out.strip()
        assert code == 0 and "written into" in err and (tmp_path / "api_token").read_text().strip() == new
        assert (tmp_path / "api_token").stat().st_mode & 0o077 == 0
        r = c.get("/me", headers=old)
        assert r.status_code == 401 and "rotated" in r.json()["message"]
        assert c.get("/me", headers=bearer(new)).json()["name"] == "admin"
    with TestClient(create_app(s)) as c:  # restarted: the token file now holds a user token
        assert c.get("/me", headers=bearer(new)).json()["name"] == "admin"
        assert c.get("/me", headers=old).status_code == 401
    # an operator who replaces the token file by hand, as before users, moves the admin's token with it, if the
    # admin's token is still the file's (here it was rotated: the file's new token is no one's, and is refused)
    (tmp_path / "api_token").write_text("by-hand\n")
    with TestClient(create_app(s)) as c:
        assert c.get("/me", headers=bearer("by-hand")).status_code == 401
        assert c.get("/me", headers=bearer(new)).json()["name"] == "admin"


def test_a_token_file_replaced_by_hand_moves_the_admin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("FEUDALNAV_API_TOKEN", raising=False)
    s = api_settings(tmp_path, api_token=None)
    (tmp_path / "api_token").write_text("first\n")
    with TestClient(create_app(s)) as c:
        assert c.get("/me", headers=bearer("first")).status_code == 200
    (tmp_path / "api_token").write_text("second\n")
    with TestClient(create_app(s)) as c:
        assert c.get("/me", headers=bearer("second")).json()["name"] == "admin"
        assert c.get("/me", headers=bearer("first")).status_code == 401


# ---------------------------------------------------------------------------------------------------- permissions


def _job(client: TestClient, token: str, hf_mode: str = "human") -> dict[str, Any]:
    r = client.post("/jobs", json={"agent": "random", "split": "test", "hf_mode": hf_mode, "max_episodes": 2}, headers=bearer(token))
    assert r.status_code == 201, r.text
    return r.json()


def _intervene(client: TestClient, job: dict[str, Any], headers: dict[str, str]) -> Any:
    key = client.get(f"/jobs/{job['id']}/episodes").json()["items"][0]["episode_key"]
    return client.post(f"/jobs/{job['id']}/interventions", json={"episode_key": key, "node_id": 0, "kind": "toward"}, headers=headers)


CALLERS = ("owner", "other", "viewer", "admin", "none", "revoked")
# what each caller gets on alice's job: submit (a job of its own), cancel alice's job, intervene in it, read the audit
EXPECTED = {
    "owner": (201, 200, 201, 403),
    "other": (201, 403, 403, 403),
    "viewer": (403, 403, 403, 403),
    "admin": (201, 200, 201, 200),
    "none": (401, 401, 401, 401),
    "revoked": (401, 401, 401, 401),
}


@pytest.mark.parametrize("caller", CALLERS)
def test_permission_matrix(caller: str, client: TestClient, people: dict[str, str]) -> None:
    headers = {"owner": bearer(people["alice"]), "other": bearer(people["bob"]), "viewer": bearer(people["vera"]),
               "admin": bearer(people["root2"]), "none": {}, "revoked": bearer(people["gone"])}[caller]
    job = _job(client, people["alice"])
    submit, cancel, intervene, audit = EXPECTED[caller]
    r = client.post("/jobs", json={"agent": "random", "split": "test", "max_episodes": 1}, headers=headers)
    assert r.status_code == submit, r.text
    r_int = _intervene(client, job, headers)
    assert r_int.status_code == intervene, r_int.text
    r_cancel = client.delete(f"/jobs/{job['id']}", headers=headers)
    assert r_cancel.status_code == cancel, r_cancel.text
    assert client.get("/audit", headers=headers).status_code == audit
    for reply in (r, r_int, r_cancel):
        if reply.status_code in (401, 403):
            assert reply.json()["message"]  # every refusal says why
    if caller == "other":
        assert r_cancel.json()["message"] == ("user bob (submitter) may not cancel it: job %d is alice's; only its owner or "
                                              "an admin may cancel it" % job["id"])
        assert "may not send interventions to its episodes" in r_int.json()["message"]
    if caller == "viewer":
        assert r.json()["message"] == "user vera is a viewer: viewers read results and submit no jobs"
        assert r_cancel.json()["message"].endswith("viewers submit and steer no jobs")
    if caller == "revoked":
        assert "the token of user gone was revoked" in r_cancel.json()["message"]
    # reading needs no token, whoever asks
    assert client.get(f"/jobs/{job['id']}", headers=headers).json()["owner"] == "alice"
    assert client.get(f"/jobs/{job['id']}").json()["state"] == ("cancelled" if cancel == 200 else "queued")


def test_the_rest_version_says_users_came(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    assert schema["info"]["version"] == "0.3.0" and {"/me", "/audit"} <= set(schema["paths"])
    assert "owner" in schema["components"]["schemas"]["JobOut"]["properties"]


def test_the_audit_trail_records_every_mutation(client: TestClient, people: dict[str, str]) -> None:
    job = _job(client, people["alice"])
    assert _intervene(client, job, bearer(people["alice"])).status_code == 201
    assert client.delete(f"/jobs/{job['id']}", headers=bearer(people["root2"])).status_code == 200
    assert client.delete(f"/jobs/{job['id']}", headers=bearer(people["root2"])).status_code == 200  # already: no entry
    rows = client.get("/audit", headers=ADMIN, params={"limit": 1000}).json()
    seen = [(r["actor"], r["action"], r["target"]) for r in reversed(rows)]
    local = [a for a, _, _ in seen if a.startswith("local:")]
    assert seen[0] == ("api", "user.added", "user admin")
    assert [(act, t) for a, act, t in seen if a.startswith("local:")] == [
        ("user.added", f"user {n}") for n in ("alice", "bob", "vera", "root2", "gone")] + [("user.revoked", "user gone")]
    assert len(local) == 6
    assert seen[-3:] == [("alice", "job.submitted", f"job {job['id']}"), ("alice", "intervention.sent", f"job {job['id']}"),
                         ("root2", "job.cancelled", f"job {job['id']}")]
    submitted = next(r for r in rows if r["action"] == "job.submitted")
    assert submitted["detail"]["episodes"] == 2 and submitted["detail"]["agent"] == "random"
    only = client.get("/audit", headers=ADMIN, params={"actor": "alice", "action": "intervention.sent"}).json()
    assert [r["action"] for r in only] == ["intervention.sent"] and only[0]["detail"]["kind"] == "toward"
    assert client.get("/audit", headers=ADMIN, params={"action": "job.exploded"}).status_code == 422


def test_tokens_are_never_stored_or_logged_in_plain_text(settings: ApiSettings, client: TestClient, people: dict[str, str],
                                                         caplog: pytest.LogCaptureFixture, capsys: pytest.CaptureFixture[str]) -> None:
    caplog.set_level(logging.DEBUG)
    rotated = users(settings, "rotate", "bob", capsys=capsys)[1].strip()
    for token in (*people.values(), rotated, "a-wrong-one"):
        client.get("/me", headers=bearer(token))
        client.post("/jobs", json={"agent": "random", "split": "test", "max_episodes": 1}, headers=bearer(token))
    secrets = [parse_token(t).secret for t in (*people.values(), rotated)] + [TOKEN]
    stored = b"".join(p.read_bytes() for p in settings.data_dir.glob("feudalnav.sqlite*"))
    assert b"scrypt$" in stored  # the hashes are there ...
    for secret in secrets:  # ... and no token, no secret, in the database files or on the log
        assert secret.encode() not in stored and secret not in caplog.text


def test_queue_limit_per_user(tmp_path: Path) -> None:
    s = api_settings(tmp_path, max_queued_episodes_per_user=15)
    make_split(s.episodes_dir, per_cell=2)  # 12 episodes
    with TestClient(create_app(s)) as c:
        assert c.post("/jobs", json={"agent": "random", "split": "test"}, headers=ADMIN).status_code == 201
        r = c.post("/jobs", json={"agent": "random", "split": "test", "max_episodes": 4}, headers=ADMIN)
        assert r.status_code == 429
        assert r.json()["message"] == ("user admin has 12 episodes queued; 4 more would pass the limit of 15 queued episodes "
                                       "per user (max_queued_episodes_per_user): wait for some to run, or cancel a job")
        assert c.post("/jobs", json={"agent": "random", "split": "test", "max_episodes": 3}, headers=ADMIN).status_code == 201
        assert len(c.get("/jobs").json()) == 2  # the refused job was not stored
