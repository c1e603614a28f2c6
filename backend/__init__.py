"""ExoClinic's FastAPI service: records, sessions, streaming, exports, CLI."""

import therapy  # noqa: F401  (first: its BLAS thread default must precede numpy)
