"""Database: engine and sessions (engine.py), ORM models (models.py), queries (crud.py)."""

from backend.db.base import Base
from backend.db.engine import Database, make_engine, normalise_url
from backend.db.migrate import upgrade

__all__ = ["Base", "Database", "make_engine", "normalise_url", "upgrade"]
