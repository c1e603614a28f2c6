"""The FastAPI application: ``create_app(settings)`` builds one with every router.

On creation it applies the Alembic migrations; on start-up (lifespan) it builds the server's
services — the session runner, the stream hub (live charts), the viewer manager (3D views) and
the simulation job manager — marks sessions a previous process left running as ``interrupted``
and stores what the runner recovered of them; on shutdown it ends the streams and views, stops
the simulation jobs and then every session safely. Routes reach the services only through the
dependencies of ``backend.api.deps``.
"""

from __future__ import annotations

import asyncio
import gc
import logging
from collections.abc import AsyncIterator, Awaitable, Callable, MutableMapping
from contextlib import asynccontextmanager
from typing import Any, cast

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

from backend.api.deps import API_PREFIX
from backend.api.errors import install_error_handlers
from backend.api.principal import PrincipalCache
from backend.config import Settings, load_settings
from backend.db.engine import Database
from backend.db.migrate import upgrade
from backend.db.session_sink import DbSessionSink
from backend.security import RateLimiter
from backend.services import SessionRunner, sessions
from backend.services.simulations import JobLimits, JobManager
from backend.services.streaming import StreamHub, TelemetrySource
from backend.services.viewer import ViewerManager

log = logging.getLogger("backend")

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
ASGIApp = Callable[[Scope, Callable[[], Awaitable[Message]], Callable[[Message], Awaitable[None]]], Awaitable[None]]  # fmt: skip


class BodySizeLimit:
    """413 for a request whose declared body is larger than ``max_bytes`` (before parsing)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(
        self,
        scope: Scope,
        receive: Callable[[], Awaitable[Message]],
        send: Callable[[Message], Awaitable[None]],
    ) -> None:
        if scope["type"] == "http":
            for name, value in scope.get("headers", ()):
                if name == b"content-length":
                    try:
                        too_big = int(value) > self.max_bytes
                    except ValueError:
                        too_big = True
                    if too_big:
                        body = b'{"detail":"request body too large"}'
                        await send(
                            {
                                "type": "http.response.start",
                                "status": 413,
                                "headers": [
                                    (b"content-type", b"application/json"),
                                    (b"content-length", str(len(body)).encode()),
                                ],
                            }
                        )
                        await send({"type": "http.response.body", "body": body})
                        return
        await self.app(scope, receive, send)


def default_runner(settings: Settings) -> SessionRunner:
    """The product's runner (backend/services/runner.py): one worker process per session."""
    from backend.services.runner import make_runner

    runner: SessionRunner = make_runner(settings)
    return runner


def default_jobs(
    settings: Settings, *, limits: JobLimits | None = None, execute: bool | None = None
) -> JobManager:
    """The simulation job manager (state under ``data_dir/simulations``). A server started
    without a runner (``start_runner=False``) runs no simulations either unless ``execute``."""
    return JobManager(
        settings.data_dir / "simulations",
        limits=limits,
        execute=settings.start_runner if execute is None else execute,
    )


class NoLiveSessions:
    """The stream hub's source in a server without a runner: no session is live."""

    def subscribe(self, session_id: int, *, max_queue: int = 64) -> Any:
        raise KeyError(session_id)

    def live_status(self, session_id: int) -> dict[str, Any] | None:
        return None


def create_app(
    settings: Settings | None = None,
    *,
    runner_factory: Callable[[Settings], SessionRunner] | None = None,
    jobs_factory: Callable[[Settings], JobManager] | None = None,
) -> FastAPI:
    """The ExoClinic API. ``settings`` default to the environment (``EXO_*``); the factories
    build the session runner (when ``settings.start_runner``) and the simulation job manager
    (tests pass fakes here, or override the dependencies of ``backend.api.deps``)."""
    settings = settings or load_settings()
    database = Database(settings.resolved_database_url)
    if settings.run_migrations:
        upgrade(database.engine)
    make_runner = runner_factory or default_runner
    make_jobs = jobs_factory or default_jobs

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        runner = make_runner(settings) if settings.start_runner else None
        app.state.runner = runner
        # the hub and the views read the runner's telemetry on their own threads and post
        # to this (the server's) event loop
        source = NoLiveSessions() if runner is None else cast(TelemetrySource, runner)
        hub = StreamHub(source, asyncio.get_running_loop())
        viewers = ViewerManager()
        jobs = make_jobs(settings)
        app.state.stream_hub = hub
        app.state.viewer_manager = viewers
        app.state.simulations = jobs
        sessions.recover_orphans(app.state.db, runner)
        # Start-up objects (modules, models, routes: ~175k) live as long as the server: keep
        # them out of the collector's full passes, which otherwise stall the event loop for
        # 30-130 ms every few seconds under load (bench_api p99). Unfrozen at shutdown, so a
        # process that builds many apps (tests) can still collect the old ones.
        gc.freeze()
        try:
            yield
        finally:
            gc.unfreeze()
            # Browsers' streams end (close 1000) and the 3D views stop — their threads joined,
            # unsubscribed — before the runner itself shuts down; batches stop with the server.
            await asyncio.to_thread(hub.close)
            await asyncio.to_thread(viewers.close)
            jobs.close()
            sessions.shutdown_choices_worker()
            if runner is not None:
                runner.shutdown()
            app.state.runner = None
            app.state.db.dispose()  # closes pooled connections; the engine reconnects if reused

    app = FastAPI(
        title="ExoClinic",
        summary="Exoskeleton therapy for the legs: records, sessions, telemetry.",
        version="0.1.0",
        lifespan=lifespan,
        openapi_url="/openapi.json",
    )
    app.state.settings = settings
    app.state.db = database
    app.state.runner = None
    app.state.session_sink = DbSessionSink(database)
    app.state.parameter_locks = sessions.SessionLocks()
    app.state.principals = PrincipalCache(settings.principal_cache_s)
    app.state.login_limiter = RateLimiter(settings.login_rate_limit_per_minute, 60.0)

    if settings.cors_origins:  # closed unless origins are configured
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.cors_origins),
            allow_methods=["GET", "POST", "PATCH", "DELETE"],
            allow_headers=["Authorization", "Content-Type", "If-Match"],
            expose_headers=["ETag"],
        )
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    install_error_handlers(app)
    _include_routers(app)
    return app


def _include_routers(app: FastAPI) -> None:
    """Every router. Other parts add their ``include_router`` line here."""
    from backend.api.routes import auth, devices, health, patients, plans, sessions, therapy, users

    app.include_router(health.router, prefix=API_PREFIX)
    app.include_router(auth.router, prefix=API_PREFIX)
    app.include_router(users.router, prefix=API_PREFIX)
    app.include_router(devices.router, prefix=API_PREFIX)
    app.include_router(therapy.router, prefix=API_PREFIX)
    app.include_router(patients.router, prefix=API_PREFIX)
    app.include_router(plans.router, prefix=API_PREFIX)
    app.include_router(sessions.router, prefix=API_PREFIX)
    from backend.api.routes import exports  # session exports

    app.include_router(exports.router, prefix=API_PREFIX)
    from backend.api.routes import dashboard, stream, viewer  # the dashboard, live views

    app.include_router(stream.router, prefix=API_PREFIX)
    app.include_router(viewer.router, prefix=API_PREFIX)
    app.include_router(dashboard.router)
    from backend.api.routes import simulations  # simulation jobs for researchers

    app.include_router(simulations.router, prefix=API_PREFIX)
