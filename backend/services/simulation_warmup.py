"""Imported by the batch workers' fork server (``simulations.WORKER_PRELOAD``): does once, in
the server, what each worker's first case would otherwise do for itself.

Every worker forks from that server, so what the server has loaded is there in every worker
at no cost. Importing modules is not all a case needs: the first case of a fresh process also
loads the compiled tick from numba's cache (~0.3–0.5 s; ~6 s when the cache is cold) and
imports numba with it. With two workers both paid it, in parallel, on top of their share of
the cases; a short grid's 2-worker speed-up was held below 2 by it.

Nothing here may stop the server: a warm-up that fails leaves the workers to do it
themselves, as before.
"""

from __future__ import annotations

import contextlib
import io
import logging

log = logging.getLogger(__name__)


def warm_up() -> bool:
    """Load the compiled tick (a one-second legs-free session); True when it ran compiled."""
    try:
        from sim import compiled_tick

        if not compiled_tick.enabled():
            return False
        with contextlib.redirect_stdout(io.StringIO()):
            return compiled_tick.precompile()
    except Exception as exc:  # noqa: BLE001 - a warm-up must never break the fork server
        log.debug("batch worker warm-up skipped: %s", exc)
        return False


WARM: bool = warm_up()
