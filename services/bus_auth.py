"""Who may join the Zenoh bus: Zenoh's own user/password authentication (`transport/auth/usrpwd`).

The router (the api's embedded one) is given a dictionary file of `user:password` lines
(`transport/auth/usrpwd/dictionary_file`); every client (workers, an api connecting to an external router) is
given one user and password (`transport/auth/usrpwd/user`, `password`). A session without them, or with wrong
ones, is refused at the handshake: it cannot open at all, so it can neither ask for a lease, nor report a
result or failure, nor publish an intervention or cancel.

Settings (environment FEUDALNAV_*, or the CLI flags `add_cli_arguments` adds to `api`, `sim-worker` and
`agent-worker`):
- `zenoh_auth_dictionary`: router side, the dictionary file;
- `zenoh_credentials_file`: client side, a file whose first line is `user:password` (a dictionary file with one
  line is one, so `feudalnav up --bus-auth` gives the same file to both sides);
- `zenoh_user` / `zenoh_password`: client side, given directly instead of the file;
- `zenoh_bind_worker_ids`: router side, with a dictionary: each user may act only as the worker whose id is its
  user name (or name.N), through the access control services/bus_acl.py makes from the dictionary.

TLS (`tls/HOST:PORT` endpoints: the traffic encrypted, the router's identity checked): the router is given a
certificate and its private key (`zenoh_tls_cert`, `zenoh_tls_key`: `transport/link/tls/listen_certificate`,
`listen_private_key`), every client the CA that signed it (`zenoh_tls_ca`: `transport/link/tls/root_ca_certificate`).
The certificate must name the host the clients connect to (DNS or IP subject alternative name).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import secrets
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import Field

from services.bus_acl import access_control, check_user
from services.settings import CommonSettings

CREDENTIALS_FILE_NAME = "zenoh_credentials"  # what `feudalnav up --bus-auth` writes in the data folder
DEFAULT_USER = "feudalnav"


ZENOH_LEASE_RANGE_S = (1.0, 3600.0)  # the link lease's bounds: keep-alives four times a lease, 250 ms apart at the least


class BusAuthSettings(CommonSettings):
    zenoh_user: str | None = Field(default=None, description="Zenoh user this client authenticates as")
    zenoh_password: str | None = Field(default=None, repr=False, description="its password (or zenoh_credentials_file)")
    zenoh_credentials_file: Path | None = Field(default=None, description="file whose first line is user:password")
    zenoh_auth_dictionary: Path | None = Field(
        default=None, description="router: file of user:password lines that may connect; unset: anyone may"
    )
    zenoh_bind_worker_ids: bool = Field(
        default=False, description="router: each dictionary user may act only as the worker whose id is its user name (or name.N)"
    )
    zenoh_tls_ca: Path | None = Field(default=None, description="client: CA certificate (PEM) the router's TLS certificate is checked against")
    zenoh_tls_cert: Path | None = Field(default=None, description="router: TLS certificate (PEM) of its tls/ listen endpoints")
    zenoh_tls_key: Path | None = Field(default=None, description="router: the certificate's private key (PEM)")
    # not authentication, but read by every process on the bus as the fields above are (api, sim and agent workers)
    zenoh_lease_s: float = Field(
        default=10.0, ge=ZENOH_LEASE_RANGE_S[0], le=ZENOH_LEASE_RANGE_S[1],
        description="Zenoh link lease: a peer not heard from for this long is dropped (a sim worker's leases are requeued "
                    "when its session goes); keep-alives go four times a lease. Zenoh's default, 10 s",
    )


def read_credentials(path: Path, what: str = "zenoh credentials file") -> tuple[str, str]:
    """(user, password) from the first non-empty line `user:password` of `path`; a clear error otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist")
    for line in path.read_text().splitlines():
        if line.strip():
            user, sep, password = line.strip().partition(":")
            if not sep or not user or not password:
                raise ValueError(f"{what} {path}: the first line must be user:password")
            return user, password
    raise ValueError(f"{what} {path} is empty: it must hold a line user:password")


def check_dictionary(path: Path) -> Path:
    """The router's dictionary file, checked: it exists and every line is user:password."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"zenoh auth dictionary {path} does not exist")
    lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    if not lines:
        raise ValueError(f"zenoh auth dictionary {path} is empty: it needs one line user:password per client")
    for n, line in enumerate(lines, 1):
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ValueError(f"zenoh auth dictionary {path}: line {n} must be user:password")
    return path


def dictionary_users(path: Path) -> list[str]:
    """The user names of a dictionary file, each checked to be usable as a worker id (services/bus_acl.py)."""
    users = {ln.partition(":")[0].strip() for ln in check_dictionary(path).read_text().splitlines() if ln.strip()}
    return sorted(check_user(u, f"zenoh auth dictionary {path}") for u in users)


def ensure_credentials(path: Path, user: str = DEFAULT_USER) -> Path:
    """A credentials file `user:<random>` at `path`, mode 0600, written atomically if it is not there yet."""
    path = Path(path)
    if path.is_file():
        read_credentials(path)
        if path.stat().st_mode & 0o077:
            os.chmod(path, 0o600)
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(f"{user}:{secrets.token_urlsafe(32)}\n")
    os.replace(tmp, path)
    return path


@dataclass(frozen=True)
class BusAuth:
    """What one process adds to its Zenoh config: its credentials (client) and/or the dictionary (router)."""

    user: str | None = None
    password: str | None = field(default=None, repr=False)
    dictionary_file: Path | None = None
    tls_ca: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    bind_worker_ids: bool = False

    @classmethod
    def from_settings(cls, settings: Any) -> BusAuth:
        """From any settings object with the BusAuthSettings fields (missing fields: unset); checks the files."""
        user, password = getattr(settings, "zenoh_user", None), getattr(settings, "zenoh_password", None)
        cred_file, dictionary = getattr(settings, "zenoh_credentials_file", None), getattr(settings, "zenoh_auth_dictionary", None)
        if cred_file is not None:
            if user or password:
                raise ValueError("zenoh credentials: give either zenoh_credentials_file or zenoh_user/zenoh_password, not both")
            user, password = read_credentials(Path(cred_file))
        elif bool(user) != bool(password):
            raise ValueError("zenoh credentials: zenoh_user and zenoh_password go together (one of them is unset)")
        if user is not None and ":" in user:
            raise ValueError(f"zenoh user {user!r} must not contain ':'")
        tls = {name: _pem(getattr(settings, f"zenoh_{name}", None), f"zenoh_{name}") for name in ("tls_ca", "tls_cert", "tls_key")}
        if (tls["tls_cert"] is None) != (tls["tls_key"] is None):
            raise ValueError("zenoh TLS: zenoh_tls_cert and zenoh_tls_key go together (one of them is unset)")
        bind = bool(getattr(settings, "zenoh_bind_worker_ids", False))  # (a router's setting: clients ignore it)
        dictionary_file = check_dictionary(Path(dictionary)) if dictionary is not None else None
        if bind and dictionary_file is not None:
            dictionary_users(dictionary_file)  # every user name must be usable as a worker id: say so at start
        return cls(user or None, password or None, dictionary_file, **tls, bind_worker_ids=bind)

    @classmethod
    def from_environment(cls) -> BusAuth:
        return cls.from_settings(BusAuthSettings())

    @property
    def has_credentials(self) -> bool:
        return self.user is not None

    def check_endpoints(self, endpoints: Sequence[str], mode: str) -> None:
        """A router cannot listen on tls/ without its certificate and key, nor bind ids without a dictionary: say
        so before Zenoh does."""
        if mode != "client" and self.tls_cert is None and any(str(e).startswith("tls/") for e in endpoints):
            raise ValueError("zenoh TLS: a tls/ listen endpoint needs a certificate and key (--zenoh-tls-cert, --zenoh-tls-key)")
        if mode != "client" and self.bind_worker_ids and self.dictionary_file is None:
            raise ValueError("zenoh_bind_worker_ids binds worker ids to the users of a dictionary: give zenoh_auth_dictionary "
                             "(--zenoh-auth-dictionary) too")

    def apply(self, conf: Any, mode: str) -> None:
        """Insert the usrpwd and TLS keys into a zenoh.Config: the dictionary and certificate for a router, the
        credentials and CA always."""
        if self.tls_ca is not None:
            conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(self.tls_ca)))
        if self.tls_cert is not None and mode != "client":
            conf.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(self.tls_cert)))
            conf.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(self.tls_key)))
        if self.user is not None:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(self.user))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(self.password))
        if self.dictionary_file is not None and mode != "client":
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(self.dictionary_file)))
            if self.bind_worker_ids:
                conf.insert_json5("access_control", json.dumps(access_control(dictionary_users(self.dictionary_file))))


def _pem(path: Any, what: str) -> Path | None:
    if path is None:
        return None
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist")
    if "-----BEGIN " not in path.read_text(errors="replace"):
        raise ValueError(f"{what} {path} is not a PEM file")
    return path


def is_loopback(endpoint: str) -> bool:
    """Whether a listen endpoint (tcp/HOST:PORT, unixsock-stream/PATH) is reachable from this host only."""
    proto, _, rest = str(endpoint).partition("/")
    if proto.startswith("unixsock"):
        return True
    host = rest.split("#", 1)[0].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name or an interface: assume the network can reach it


def open_listen_warning(listen: Sequence[str], auth: BusAuth) -> str | None:
    """The warning to print when a router listens beyond loopback with no authentication; None when it need not."""
    exposed = [e for e in listen if not is_loopback(e)]
    if not exposed or auth.dictionary_file is not None:
        return None
    return (f"WARNING: the Zenoh router listens on {', '.join(exposed)} without authentication: anyone who can reach it "
            "can take leases, report results and failures, and send cancels and interventions. Pass "
            "--zenoh-auth-dictionary FILE (user:password lines; the workers get --zenoh-credentials) or listen on 127.0.0.1 "
            "(docs/service.md, Security)")


# ------------------------------------------------------------------------------------------------ CLI
CLI_FLAGS = {  # flag -> environment variable the settings read
    "zenoh_credentials": "FEUDALNAV_ZENOH_CREDENTIALS_FILE",
    "zenoh_auth_dictionary": "FEUDALNAV_ZENOH_AUTH_DICTIONARY",
    "zenoh_tls_ca": "FEUDALNAV_ZENOH_TLS_CA",
    "zenoh_tls_cert": "FEUDALNAV_ZENOH_TLS_CERT",
    "zenoh_tls_key": "FEUDALNAV_ZENOH_TLS_KEY",
    "zenoh_bind_worker_ids": "FEUDALNAV_ZENOH_BIND_WORKER_IDS",
    "zenoh_lease": "FEUDALNAV_ZENOH_LEASE_S",
}


def add_cli_arguments(parser: argparse.ArgumentParser, *, router: bool) -> None:
    """Add the bus authentication flags to a subcommand (the router's dictionary only where it embeds one)."""
    parser.add_argument("--zenoh-credentials", type=Path, metavar="FILE",
                        help="authenticate to the Zenoh router as the user:password on FILE's first line "
                             "(FEUDALNAV_ZENOH_CREDENTIALS_FILE; or FEUDALNAV_ZENOH_USER and FEUDALNAV_ZENOH_PASSWORD)")
    parser.add_argument("--zenoh-tls-ca", type=Path, metavar="PEM",
                        help="CA certificate that signed the router's TLS certificate, for tls/ connect endpoints (FEUDALNAV_ZENOH_TLS_CA)")
    parser.add_argument("--zenoh-lease", type=float, metavar="SECONDS",
                        help="Zenoh link lease this process announces: its peer drops the link after that long without a "
                             "message from it (FEUDALNAV_ZENOH_LEASE_S; default 10, Zenoh's)")
    if router:
        parser.add_argument("--zenoh-auth-dictionary", type=Path, metavar="FILE",
                            help="the embedded router admits only the user:password lines of FILE (FEUDALNAV_ZENOH_AUTH_DICTIONARY)")
        parser.add_argument("--zenoh-tls-cert", type=Path, metavar="PEM",
                            help="TLS certificate of the embedded router's tls/ listen endpoints (FEUDALNAV_ZENOH_TLS_CERT)")
        parser.add_argument("--zenoh-tls-key", type=Path, metavar="PEM", help="its private key (FEUDALNAV_ZENOH_TLS_KEY)")
        parser.add_argument("--zenoh-bind-worker-ids", action="store_true", default=None,
                            help="with --zenoh-auth-dictionary: each user may act only as the worker whose id is its user "
                                 "name (or name.N); the router denies the rest (FEUDALNAV_ZENOH_BIND_WORKER_IDS)")


def export_cli_arguments(args: argparse.Namespace) -> None:
    """Put the flags given into the environment, where every settings class (and runner process) reads them;
    files are checked first, so that a bad path fails here with its name rather than inside Zenoh."""
    for name, env in CLI_FLAGS.items():
        value = getattr(args, name, None)
        if value is None:
            continue
        if name == "zenoh_bind_worker_ids":
            if getattr(args, "zenoh_auth_dictionary", None) is None and not os.environ.get(CLI_FLAGS["zenoh_auth_dictionary"]):
                raise ValueError("--zenoh-bind-worker-ids binds worker ids to the users of a dictionary: give "
                                 "--zenoh-auth-dictionary FILE too")
            os.environ[env] = "1"
            continue
        if name == "zenoh_lease":
            low, high = ZENOH_LEASE_RANGE_S
            if not low <= value <= high:
                raise ValueError(f"--zenoh-lease must be between {low:g} and {high:g} seconds, got {value:g}")
        elif name == "zenoh_credentials":
            read_credentials(value)
        elif name == "zenoh_auth_dictionary":
            check_dictionary(value)
        else:
            _pem(value, f"--{name.replace('_', '-')}")
        os.environ[env] = str(Path(value).resolve()) if isinstance(value, Path) else str(value)
