# PostgreSQL + the ExoClinic service (simulated device).
#   EXO_SECRET_KEY=$(python -c "import secrets; print(secrets.token_urlsafe(48))") docker compose up
#   docker compose exec app exo users create --username admin --role admin --password '...'
services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: exo
      POSTGRES_PASSWORD: ${EXO_DB_PASSWORD:-exo}
      POSTGRES_DB: exoclinic
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U exo -d exoclinic"]
      interval: 5s
      timeout: 3s
      retries: 10

  app:
    build: .
    depends_on:
      db:
        condition: service_healthy
    environment:
      EXO_DATABASE_URL: postgresql+psycopg://exo:${EXO_DB_PASSWORD:-exo}@db:5432/exoclinic
      EXO_SECRET_KEY: ${EXO_SECRET_KEY:?set EXO_SECRET_KEY (32+ random characters)}
      EXO_DEVICE: ${EXO_DEVICE:-sim}
      EXO_CORS_ORIGINS: ${EXO_CORS_ORIGINS:-}
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - appdata:/var/lib/exoclinic
    # SCHED_FIFO and locked memory for the 1 kHz session workers and the host witness (the
    # unprivileged user gets them from these limits); without them sessions run at nice -5
    # and a watchdog stop carries no host verdict. `exo host-check` inside the container
    # tells whether the host keeps 1 kHz.
    ulimits:
      rtprio: 99
      memlock: -1

volumes:
  pgdata:
  appdata:
