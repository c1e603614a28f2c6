"""HTTP API under /api/v1: dependencies (deps.py), error handlers (errors.py), routers (routes/)."""
