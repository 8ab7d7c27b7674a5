# A lab deployment (docs/deploy.md): PostgreSQL, Redis, a one-shot migration, the API behind uvicorn
# workers, Celery workers for builds and for recognition, and one bridge per robot. Put a TLS reverse
# proxy in front of `api` and the bridges (docs/deploy.md has an nginx and a Caddy configuration).
#
# Register each robot first (POST /api/v1/robots as an admin, bridge_url: the wss:// address the
# browsers will reach it at) and put its id, token and secret in .env beside this file:
#   CROWDGRASP_SIM_ROBOT_ID=1  CROWDGRASP_SIM_ROBOT_TOKEN=...  CROWDGRASP_SIM_ROBOT_SECRET=...
# Scale workers with: docker compose up --scale worker=4 --scale recognition-worker=2
# Workers on other hosts: the same image and environment, the same blob volume (NFS), docs/deploy.md.
# A real ROS robot's bridge: docker compose --profile ros up ros-bridge.
# A backup into ./backups: docker compose --profile backup run --rm backup.
# tests/test_compose.py keeps every command, option, setting, port and queue here true to the code.

x-crowdgrasp: &crowdgrasp
  build: .
  image: crowdgrasp:latest
  environment: &env
    CROWDGRASP_DATABASE_URL: postgresql+psycopg://crowdgrasp:${POSTGRES_PASSWORD:-crowdgrasp}@postgres:5432/crowdgrasp
    CROWDGRASP_BROKER_URL: redis://redis:6379/0
    CROWDGRASP_RESULT_BACKEND: redis://redis:6379/1
    CROWDGRASP_DATA_DIR: /data
    CROWDGRASP_BLOB_DIR: /data/blobs
    # true behind the TLS proxy (the login cookie is then sent over HTTPS only)
    CROWDGRASP_COOKIE_SECURE: ${CROWDGRASP_COOKIE_SECURE:-false}
  volumes:
    - blobs:/data
  depends_on:
    postgres: {condition: service_healthy}
    redis: {condition: service_healthy}
  restart: unless-stopped

# A bridge talks to the API over HTTP only (grasp records, heartbeats): no database, no broker.
x-bridge: &bridge
  image: crowdgrasp:latest
  restart: unless-stopped
  depends_on:
    api: {condition: service_healthy}

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: crowdgrasp
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-crowdgrasp}
      POSTGRES_DB: crowdgrasp
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "crowdgrasp"]
      interval: 5s
      retries: 20
    restart: unless-stopped

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redisdata:/data]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 20
    restart: unless-stopped

  migrate:
    <<: *crowdgrasp
    command: ["crowdgrasp", "db", "upgrade"]
    restart: "no"

  api:
    <<: *crowdgrasp
    # The app reads X-Forwarded-For itself, from CROWDGRASP_TRUSTED_PROXIES only: uvicorn must not
    # rewrite the client first (with --forwarded-allow-ips '*' it believed any client's header).
    command: ["uvicorn", "backend.asgi:app", "--host", "0.0.0.0", "--port", "8000", "--workers", "4",
              "--no-proxy-headers", "--timeout-keep-alive", "75"]
    environment:
      <<: *env
      # The proxy on this host reaches the container from Docker's gateway (172.16.0.0/12 is Docker's
      # default pool; `docker network inspect` shows yours). Nothing else reaches port 8000.
      CROWDGRASP_TRUSTED_PROXIES: ${CROWDGRASP_TRUSTED_PROXIES:-127.0.0.1,172.16.0.0/12}
    # only the proxy on this host reaches it; browsers come through TLS
    ports: ["127.0.0.1:8000:8000"]
    depends_on:
      migrate: {condition: service_completed_successfully}
    healthcheck:
      # ready: the database (at this release's migration) and the broker answer; robots are monitored apart
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health?deep=true&robots=false', timeout=8)"]
      interval: 10s
      timeout: 10s
      retries: 6

  worker:
    <<: *crowdgrasp
    command: ["crowdgrasp", "worker", "--concurrency", "2", "--queues", "builds,registration"]
    depends_on:
      migrate: {condition: service_completed_successfully}

  recognition-worker:
    <<: *crowdgrasp
    command: ["crowdgrasp", "worker", "--concurrency", "2", "--queues", "recognition"]
    depends_on:
      migrate: {condition: service_completed_successfully}

  sim-bridge:
    <<: *bridge
    command: ["crowdgrasp", "bridge", "--robot-id", "${CROWDGRASP_SIM_ROBOT_ID:-1}", "--sim", "--host", "0.0.0.0",
              "--port", "9090", "--backend-url", "http://api:8000", "--spool-dir", "/spool"]
    environment:
      CROWDGRASP_ROBOT_TOKEN: ${CROWDGRASP_SIM_ROBOT_TOKEN:-}
      CROWDGRASP_ROBOT_SECRET: ${CROWDGRASP_SIM_ROBOT_SECRET:-}
      CROWDGRASP_OBJECTS_DIR: /objects
    volumes:
      - sim-spool:/spool
      # the scanned objects the simulated PR2 picks up (../shared/objects beside the checkout)
      - ${CROWDGRASP_OBJECTS_HOST_DIR:-../shared/objects}:/objects:ro
    ports: ["127.0.0.1:9090:9090"]

  ros-bridge:
    <<: *bridge
    profiles: [ros]
    command: ["crowdgrasp", "bridge", "--robot-id", "${CROWDGRASP_ROS_ROBOT_ID:-2}", "--upstream",
              "ws://${CROWDGRASP_ROS_ROBOT_HOST:-pr2.lab}:9090", "--host", "0.0.0.0", "--port", "9091",
              "--backend-url", "http://api:8000", "--spool-dir", "/spool"]
    environment:
      CROWDGRASP_ROBOT_TOKEN: ${CROWDGRASP_ROS_ROBOT_TOKEN:-}
      CROWDGRASP_ROBOT_SECRET: ${CROWDGRASP_ROS_ROBOT_SECRET:-}
      CROWDGRASP_UPSTREAM_SECRET: ${CROWDGRASP_ROS_UPSTREAM_SECRET:-}
    volumes:
      - ros-spool:/spool
    ports: ["127.0.0.1:9091:9091"]

  backup:
    <<: *crowdgrasp
    profiles: [backup]
    command: ["crowdgrasp", "backup", "create", "--out", "/backups"]
    volumes:
      - blobs:/data
      - ./backups:/backups
    restart: "no"

volumes:
  pgdata:
  redisdata:
  blobs:  # /data: the blob store (and anything else under CROWDGRASP_DATA_DIR)
  sim-spool:
  ros-spool:
