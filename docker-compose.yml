# Production layout: PostgreSQL, Redis, the API behind uvicorn workers, Celery workers, one bridge per robot.
# Register each robot first (POST /api/v1/robots as an admin) and put its token and secret in .env:
#   CROWDGRASP_SIM_ROBOT_ID=1  CROWDGRASP_SIM_ROBOT_TOKEN=...  CROWDGRASP_SIM_ROBOT_SECRET=...
# Scale workers with: docker compose up --scale worker=4

x-crowdgrasp: &crowdgrasp
  build: .
  image: crowdgrasp:latest
  environment: &env
    CROWDGRASP_DATABASE_URL: postgresql+psycopg://crowdgrasp:crowdgrasp@postgres:5432/crowdgrasp
    CROWDGRASP_BROKER_URL: redis://redis:6379/0
    CROWDGRASP_RESULT_BACKEND: redis://redis:6379/1
    CROWDGRASP_DATA_DIR: /data
    CROWDGRASP_BLOB_DIR: /data/blobs
    CROWDGRASP_COOKIE_SECURE: ${CROWDGRASP_COOKIE_SECURE:-false}
  volumes:
    - blobs:/data
  depends_on:
    postgres: {condition: service_healthy}
    redis: {condition: service_healthy}

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: crowdgrasp
      POSTGRES_PASSWORD: crowdgrasp
      POSTGRES_DB: crowdgrasp
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "crowdgrasp"]
      interval: 5s
      retries: 20

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redisdata:/data]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 20

  migrate:
    <<: *crowdgrasp
    command: ["crowdgrasp", "db", "upgrade"]
    restart: "no"

  backend:
    <<: *crowdgrasp
    command: ["uvicorn", "backend.asgi:app", "--host", "0.0.0.0", "--port", "8000", "--workers", "4",
              "--proxy-headers"]
    ports: ["8000:8000"]
    depends_on:
      migrate: {condition: service_completed_successfully}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health')"]
      interval: 10s

  worker:
    <<: *crowdgrasp
    command: ["crowdgrasp", "worker", "--concurrency", "2"]
    depends_on:
      migrate: {condition: service_completed_successfully}

  sim-bridge:
    <<: *crowdgrasp
    command: ["crowdgrasp", "bridge", "--robot-id", "${CROWDGRASP_SIM_ROBOT_ID:-1}", "--sim", "--host", "0.0.0.0",
              "--port", "9090", "--backend-url", "http://backend:8000", "--spool-dir", "/data/bridge-spool"]
    environment:
      <<: *env
      CROWDGRASP_ROBOT_TOKEN: ${CROWDGRASP_SIM_ROBOT_TOKEN:-}
      CROWDGRASP_ROBOT_SECRET: ${CROWDGRASP_SIM_ROBOT_SECRET:-}
    ports: ["9090:9090"]
    depends_on:
      backend: {condition: service_healthy}

volumes:
  pgdata:
  redisdata:
  blobs:
