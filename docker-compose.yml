# fabloop on one Docker host: PostgreSQL, a one-shot migration, 2 server replicas, N simulation workers.
#
# Configuration comes from the environment (or a .env file next to this one). Two secrets are required
# and the file refuses to start without them:
#   POSTGRES_PASSWORD      the database password
#   FABLOOP_WORKER_TOKEN   a worker API token (create one as shown below)
# First start (docs/runbook.md, "Docker Compose"):
#   echo "POSTGRES_PASSWORD=$(openssl rand -hex 24)" > .env
#   echo "FABLOOP_WORKER_TOKEN=not-yet" >> .env        # placeholder until the real token exists
#   docker compose up -d db && docker compose run --rm migrate
#   docker compose run --rm api token create --role admin --name lab-admin
#   docker compose run --rm api token create --role worker --name compose-workers   # put it in .env
#   docker compose up -d --scale worker=4
# Migrations run once, in `migrate`, before any replica starts (docs/runbook.md §3, §9).

name: fabloop

x-fabloop-image: &fabloop-image
  image: ${FABLOOP_IMAGE:-fabloop:latest}
  build:
    context: .
    dockerfile: Dockerfile

x-server-env: &server-env
  FABLOOP_DATABASE_URL: postgresql+psycopg://${POSTGRES_USER:-fabloop}:${POSTGRES_PASSWORD:?POSTGRES_PASSWORD is not set (the database password)}@db:5432/${POSTGRES_DB:-fabloop}
  FABLOOP_REAPER_ENABLED: "true"
  FABLOOP_REAPER_INTERVAL_S: ${FABLOOP_REAPER_INTERVAL_S:-2}
  FABLOOP_POOL_SIZE: ${FABLOOP_POOL_SIZE:-10}
  FABLOOP_DB_RETRIES: ${FABLOOP_DB_RETRIES:-3}
  OPENBLAS_NUM_THREADS: "1"
  OMP_NUM_THREADS: "1"
  MKL_NUM_THREADS: "1"

services:
  db:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-fabloop}
      POSTGRES_DB: ${POSTGRES_DB:-fabloop}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?POSTGRES_PASSWORD is not set (the database password)}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U $${POSTGRES_USER} -d $${POSTGRES_DB}"]
      interval: 5s
      timeout: 5s
      retries: 12
      start_period: 10s

  # One-shot: bring the schema to head, then exit (an advisory lock guards a concurrent run).
  migrate:
    <<: *fabloop-image
    command: ["db", "upgrade", "--yes"]  # back the database up first (runbook §9)
    environment: *server-env
    restart: "no"
    depends_on:
      db:
        condition: service_healthy

  # The REST server and dashboard, 2 replicas on the same database. Each runs a lease reaper; reaping
  # and wafer planning are guarded by database locks, so replicas need no coordination of their own.
  # Inside the compose network `api` resolves to every replica; from the host they are on 8000-8001.
  api:
    <<: *fabloop-image
    command: ["serve", "--host", "0.0.0.0", "--port", "8000", "--no-migrate"]
    environment: *server-env
    restart: unless-stopped
    ports:
      - "${FABLOOP_API_PORTS:-8000-8001}:8000"
    deploy:
      replicas: 2
    depends_on:
      db:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=3).status != 200)"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s

  # Simulation workers: `docker compose up -d --scale worker=N`. A SIGTERM (docker stop) posts the
  # trial in progress and releases the robot, within stop_grace_period.
  worker:
    <<: *fabloop-image
    command: ["worker", "--evaluator", "sim", "--log-json", "--no-progress"]
    environment:
      FABLOOP_WORKER_SERVER_URL: ${FABLOOP_WORKER_SERVER_URL:-http://api:8000}
      FABLOOP_WORKER_TOKEN: ${FABLOOP_WORKER_TOKEN:?FABLOOP_WORKER_TOKEN is not set (docker compose run --rm api token create --role worker)}
      FABLOOP_WORKER_CONCURRENCY: ${FABLOOP_WORKER_CONCURRENCY:-1}
      FABLOOP_WORKER_BACKOFF_MAX_S: ${FABLOOP_WORKER_BACKOFF_MAX_S:-30}
      OPENBLAS_NUM_THREADS: "1"
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
    restart: unless-stopped
    stop_grace_period: 30s
    deploy:
      replicas: 2
    depends_on:
      api:
        condition: service_healthy

volumes:
  pgdata:
