"""Pydantic request/response models (separate from the ORM models in backend/db)."""
