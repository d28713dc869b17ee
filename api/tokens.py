"""Api tokens: made at random, stored only as a salted scrypt hash (the standard library's KDF), checked in constant time.

A user's token is ``fnav_<token id>_<secret>``: the token id (public, unique) finds the user's row without trying
every hash, and only the scrypt hash of the secret is stored. The api token of before users (any other string,
<data_dir>/api_token or FEUDALNAV_API_TOKEN) is hashed whole.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass

TOKEN_PREFIX = "fnav_"
TOKEN_ID_HEX = 12  # 48 bits: enough that ids never collide in one service, and not a secret
# scrypt's interactive parameters (RFC 7914 section 2's guidance): about 0.1 s and 16 MiB per check on this kind of
# CPU; the api checks a token once and then remembers the hash it matched (api/auth.py)
SCRYPT_N, SCRYPT_R, SCRYPT_P, SALT_BYTES, DKLEN = 2**14, 8, 1, 16, 32
SCHEME = "scrypt"


@dataclass(frozen=True)
class ParsedToken:
    token_id: str | None  # None: not a user token (the api token of before users)
    secret: str


def new_token() -> tuple[str, str]:
    """(token id, the whole token): shown once to its holder, never stored."""
    token_id = secrets.token_hex(TOKEN_ID_HEX // 2)
    return token_id, f"{TOKEN_PREFIX}{token_id}_{secrets.token_urlsafe(32)}"


def parse_token(token: str) -> ParsedToken:
    if token.startswith(TOKEN_PREFIX):
        token_id, sep, secret = token[len(TOKEN_PREFIX):].partition("_")
        if sep and len(token_id) == TOKEN_ID_HEX and all(c in "0123456789abcdef" for c in token_id) and secret:
            return ParsedToken(token_id, secret)
    return ParsedToken(None, token)


def hash_secret(secret: str, salt: bytes | None = None) -> str:
    """``scrypt$N$r$p$<salt hex>$<hash hex>``: what the database keeps of a token."""
    salt = secrets.token_bytes(SALT_BYTES) if salt is None else salt
    digest = hashlib.scrypt(secret.encode(), salt=salt, n=SCRYPT_N, r=SCRYPT_R, p=SCRYPT_P, dklen=DKLEN)
    return f"{SCHEME}${SCRYPT_N}${SCRYPT_R}${SCRYPT_P}${salt.hex()}${digest.hex()}"


def verify_secret(secret: str, stored: str) -> bool:
    """Whether ``secret`` hashes to ``stored`` (constant-time comparison); False for a hash of another scheme."""
    try:
        scheme, n, r, p, salt_hex, digest_hex = stored.split("$")
        if scheme != SCHEME:
            return False
        digest = hashlib.scrypt(secret.encode(), salt=bytes.fromhex(salt_hex), n=int(n), r=int(r), p=int(p),
                                dklen=len(digest_hex) // 2)
    except ValueError:
        return False
    return hmac.compare_digest(digest, bytes.fromhex(digest_hex))
