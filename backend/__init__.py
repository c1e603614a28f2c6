"""ExoClinic's FastAPI service: records, sessions, streaming, exports, CLI."""
