"""The authenticated principal of a bearer token, cached for a few seconds.

Decoding the JWT and loading the user row on every request costs a hot read more than its
work: for the hot reads (``GET /patients``) the route needs only who the caller is (id,
username, role) and that the account is active; :class:`PrincipalCache` keeps that per token for at most ``ttl_s`` seconds
and never past the token's own expiry.

Invalidation: any change to a ``users`` row in this process (role, ``is_active``, password:
the ORM flush and again the commit) bumps :data:`USERS_EPOCH`, which empties the cache, so a
deactivated or demoted user is refused at their next request. A change made by another process
(``exo users`` CLI) is seen within ``ttl_s`` (default 2 s).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

from sqlalchemy import event
from sqlalchemy.orm import Session

from backend.db.models import User


@dataclass(frozen=True, slots=True)
class Principal:
    """Who sent the request: enough for authorization and the audit row."""

    id: int
    username: str
    role: str
    is_active: bool = True


class _Epoch:
    """A counter bumped whenever a users row changes (flush and commit) in this process."""

    def __init__(self) -> None:
        self.value = 0
        self._lock = threading.Lock()

    def bump(self) -> None:
        with self._lock:
            self.value += 1


USERS_EPOCH = _Epoch()
_DIRTY_KEY = "exo_users_changed"


@event.listens_for(User, "after_update")
@event.listens_for(User, "after_insert")
@event.listens_for(User, "after_delete")
def _user_changed(_mapper: Any, _connection: Any, _target: Any) -> None:
    USERS_EPOCH.bump()


@event.listens_for(Session, "after_commit")
def _after_commit(session: Session) -> None:
    # Bump again once the change is visible to other transactions: a request that read the
    # old row between the flush and the commit must not keep it.
    if session.info.pop(_DIRTY_KEY, False):
        USERS_EPOCH.bump()


@event.listens_for(Session, "after_flush")
def _after_flush(session: Session, _ctx: Any) -> None:
    for obj in list(session.dirty) + list(session.deleted) + list(session.new):
        if isinstance(obj, User):
            session.info[_DIRTY_KEY] = True
            return


class PrincipalCache:
    """Token → :class:`Principal`, bounded, thread-safe, invalidated by :data:`USERS_EPOCH`."""

    def __init__(self, ttl_s: float = 2.0, max_entries: int = 10_000) -> None:
        self.ttl_s = ttl_s
        self.max_entries = max_entries
        self._entries: dict[str, tuple[Principal, float, int]] = {}
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, token: str, now_s: float | None = None) -> Principal | None:
        if self.ttl_s <= 0:
            return None
        now_s = time.monotonic() if now_s is None else now_s
        entry = self._entries.get(token)
        if entry is None or entry[1] <= now_s or entry[2] != USERS_EPOCH.value:
            self.misses += 1
            return None
        self.hits += 1
        return entry[0]

    def put(self, token: str, principal: Principal, token_exp_unix_s: float, epoch: int) -> None:
        """Remember ``principal`` (read while the epoch was ``epoch``) until the TTL or the
        token's expiry, whichever comes first."""
        if self.ttl_s <= 0 or not principal.is_active:
            return
        now_mono = time.monotonic()
        valid_s = min(self.ttl_s, token_exp_unix_s - time.time())
        if valid_s <= 0:
            return
        with self._lock:
            if len(self._entries) >= self.max_entries:
                self._entries = {
                    k: v for k, v in self._entries.items() if v[1] > now_mono and v[2] == epoch
                }
                if len(self._entries) >= self.max_entries:
                    self._entries.clear()
            self._entries[token] = (principal, now_mono + valid_s, epoch)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
