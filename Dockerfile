# One image for the API, the Celery workers, the robot bridges and the backups (docs/deploy.md).
FROM node:20-bookworm-slim AS frontend
WORKDIR /src/frontend
COPY frontend/package.json frontend/package-lock.json ./
RUN npm ci --no-audit --no-fund
COPY frontend/ ./
RUN npm run build

FROM python:3.11-slim-bookworm
# postgresql-client: pg_dump, pg_restore and psql for `crowdgrasp backup` (Debian 12's 15, as the compose server)
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 postgresql-client \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md alembic.ini ./
COPY backend backend
COPY worker worker
COPY robot_bridge robot_bridge
COPY crowdgrasp crowdgrasp
COPY migrations migrations
RUN pip install --no-cache-dir -e .
COPY --from=frontend /src/frontend/dist frontend/dist
RUN useradd --create-home crowdgrasp && mkdir -p /data && chown crowdgrasp /data
USER crowdgrasp
ENV CROWDGRASP_DATA_DIR=/data
EXPOSE 8000 9090
# --no-proxy-headers: the app reads X-Forwarded-For itself, from CROWDGRASP_TRUSTED_PROXIES only
CMD ["uvicorn", "backend.asgi:app", "--host", "0.0.0.0", "--port", "8000", "--workers", "4", "--no-proxy-headers"]
