# ExoClinic service image: `docker compose up` (see docker-compose.yml) or
#   docker build -t exoclinic . && docker run -p 8000:8000 -e EXO_SECRET_KEY=... exoclinic
FROM node:20-slim AS web
WORKDIR /web
COPY frontend_static/package.json frontend_static/package-lock.json ./
RUN npm ci --omit=dev --no-audit --no-fund

FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    EXO_DATA_DIR=/var/lib/exoclinic \
    MUJOCO_GL=egl

RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libegl1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md alembic.ini ./
COPY therapy ./therapy
COPY sim ./sim
COPY hardware ./hardware
COPY backend ./backend
COPY migrations ./migrations
COPY frontend_static ./frontend_static
COPY --from=web /web/node_modules ./frontend_static/node_modules
# the compiled tick is built once here (numba's cache beside the installed module), not by the
# first session of every container
RUN pip install . \
    && python -m sim.compiled_tick \
    && useradd --system --home-dir /var/lib/exoclinic --create-home exo
USER exo
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --retries=5 \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health')"
# Migrations run on start; without EXO_SECRET_KEY the service refuses to start (exit 2).
CMD ["exo", "serve", "--host", "0.0.0.0", "--port", "8000"]
