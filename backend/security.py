"""Passwords (argon2 via pwdlib), bearer tokens (JWT) and the login rate limiter."""

from __future__ import annotations

import threading
import time
from collections import deque
from datetime import UTC, datetime, timedelta
from typing import Any

import jwt
from pwdlib import PasswordHash

_hasher = PasswordHash.recommended()  # argon2id with pwdlib's recommended cost
# Verified when the username is unknown, so a failed login costs the same either way.
_DUMMY_HASH = _hasher.hash("exoclinic-no-such-user")


def hash_password(password: str) -> str:
    return _hasher.hash(password)


def verify_password(password: str, password_hash: str | None) -> bool:
    """True when ``password`` matches; constant work when there is no user (``None``)."""
    if password_hash is None:
        _hasher.verify(password, _DUMMY_HASH)
        return False
    try:
        return bool(_hasher.verify(password, password_hash))
    except Exception:  # a corrupt stored hash is a failed login, not a server error
        return False


class TokenError(ValueError):
    """A bearer token that is malformed, expired or not signed by us."""


def create_access_token(
    *, user_id: int, role: str, secret: str, expire_minutes: int, algorithm: str = "HS256"
) -> tuple[str, int]:
    """A signed JWT for ``user_id``; returns (token, expires_in_s)."""
    now = datetime.now(UTC)
    expires_in_s = int(expire_minutes * 60)
    claims: dict[str, Any] = {
        "sub": str(user_id),
        "role": role,
        "iat": now,
        "exp": now + timedelta(seconds=expires_in_s),
        "typ": "access",
    }
    return jwt.encode(claims, secret, algorithm=algorithm), expires_in_s


def decode_access_token(token: str, *, secret: str, algorithm: str = "HS256") -> int:
    """The user id in a valid token; raises TokenError otherwise."""
    return decode_access_token_claims(token, secret=secret, algorithm=algorithm)[0]


def decode_access_token_claims(
    token: str, *, secret: str, algorithm: str = "HS256"
) -> tuple[int, float]:
    """(user id, expiry as Unix seconds) of a valid token; raises TokenError otherwise."""
    try:
        claims = jwt.decode(
            token,
            secret,
            algorithms=[algorithm],
            options={"require": ["exp", "iat", "sub"]},
        )
    except jwt.ExpiredSignatureError as exc:
        raise TokenError("token expired") from exc
    except jwt.PyJWTError as exc:
        raise TokenError("invalid token") from exc
    if claims.get("typ") != "access":
        raise TokenError("invalid token type")
    sub = claims.get("sub")
    if not isinstance(sub, str) or not sub.isdigit() or len(sub) > 12:
        raise TokenError("invalid token subject")
    return int(sub), float(claims["exp"])


class RateLimiter:
    """Sliding-window limiter: at most ``limit`` hits per key per ``window_s`` seconds."""

    def __init__(self, limit: int, window_s: float = 60.0) -> None:
        self.limit = limit
        self.window_s = window_s
        self._hits: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def _window(self, key: str, now_s: float) -> deque[float]:
        q = self._hits.setdefault(key, deque())
        while q and q[0] <= now_s - self.window_s:
            q.popleft()
        return q

    def retry_after_s(self, key: str, now_s: float | None = None) -> float:
        """0 when another hit is allowed now, else the seconds until it is."""
        now_s = time.monotonic() if now_s is None else now_s
        with self._lock:
            q = self._window(key, now_s)
            if len(q) < self.limit:
                return 0.0
            return max(q[0] + self.window_s - now_s, 0.001)

    def record(self, key: str, now_s: float | None = None) -> None:
        """Count one hit for ``key``."""
        now_s = time.monotonic() if now_s is None else now_s
        with self._lock:
            self._window(key, now_s).append(now_s)
            if len(self._hits) > 100_000:  # bound memory under a spray of usernames
                self._hits = {k: v for k, v in self._hits.items() if v}

    def reset(self, key: str) -> None:
        with self._lock:
            self._hits.pop(key, None)
