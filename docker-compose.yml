# The pipeline as a team runs it: PostgreSQL -> Prefect server (UI on http://localhost:4200) -> the pipeline
# serving the workspace's deployments (`bliss serve`: inbox ingest every minute, a round nightly or when
# enough new scans are pending), with a Dask scheduler and workers for the round's per-scan tasks.
#
#   PREFECT_AUTH=admin:a-long-secret POSTGRES_PASSWORD=another-secret docker compose up -d --scale dask-worker=4
#
# Drop scans into the volume's workspace/inbox/ (e.g. `docker compose cp scan.ply pipeline:/app/data/workspace/inbox/`).
# Every command below is a `bliss` or `dask` command that tests/ops runs natively (test_compose.py checks it).

x-bliss-env: &bliss-env
  PREFECT_API_URL: http://prefect-server:4200/api
  PREFECT_API_AUTH_STRING: ${PREFECT_AUTH:-admin:change-me}
  PREFECT_HOME: /app/data/prefect
  PREFECT_SERVER_ANALYTICS_ENABLED: "false"
  ANNY_CACHE_DIR: /app/data/cache/anny
  WARP_CACHE_PATH: /app/data/cache/warp
  OMP_NUM_THREADS: "1"

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: prefect
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-prefect}
      POSTGRES_DB: prefect
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U prefect -d prefect"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  prefect-server:
    build: .
    image: bliss-pipeline:latest
    command: ["bliss", "server", "--host", "0.0.0.0", "--port", "4200"]
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:${POSTGRES_PASSWORD:-prefect}@postgres:5432/prefect
      PREFECT_SERVER_API_AUTH_STRING: ${PREFECT_AUTH:-admin:change-me}
      PREFECT_UI_API_URL: ${PREFECT_UI_API_URL:-http://localhost:4200/api}
    ports:
      - "4200:4200"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:4200/api/health')"]
      interval: 5s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  workspace-init:
    image: bliss-pipeline:latest
    command: ["bliss", "init", "/app/data/workspace"]
    environment: *bliss-env
    volumes:
      - bliss-data:/app/data
    depends_on:
      prefect-server:
        condition: service_healthy

  pipeline:
    image: bliss-pipeline:latest
    command: ["bliss", "serve", "/app/data/workspace", "--interval", "60", "--settle", "30", "--round-at", "10",
              "--round-cron", "0 2 * * *", "--dask", "tcp://dask-scheduler:8786"]
    environment: *bliss-env
    volumes:
      - bliss-data:/app/data
    depends_on:
      workspace-init:
        condition: service_completed_successfully
      dask-scheduler:
        condition: service_started
    stop_signal: SIGTERM
    stop_grace_period: 60s
    restart: unless-stopped

  dask-scheduler:
    image: bliss-pipeline:latest
    command: ["dask", "scheduler", "--port", "8786", "--dashboard-address", ":8787"]
    ports:
      - "8787:8787"
    restart: unless-stopped

  dask-worker:
    image: bliss-pipeline:latest
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nthreads", "1", "--nworkers", "1"]
    environment: *bliss-env
    volumes:
      - bliss-data:/app/data
    depends_on:
      - dask-scheduler
    deploy:
      replicas: 2
    restart: unless-stopped

volumes:
  postgres-data: {}
  bliss-data: {}
