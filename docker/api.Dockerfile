# The nr2 API (CPU). Build from the repository root:
#   docker build -f docker/api.Dockerfile -t nr2-api .

# The web dashboard (service/web, locked npm packages) built into /dashboard, served by the API at /.
FROM node:20-slim AS dashboard
WORKDIR /src/web
COPY service/web/package.json service/web/package-lock.json ./
RUN npm ci --no-audit --no-fund --loglevel=error
COPY service/web/ ./
RUN npm run build && test -f ../dashboard/index.html

FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# curl for the health check. No torch and no open3d (nor their shared libraries): the API image installs
# the server extra and sends jobs to the Celery workers (NR2_QUEUE=celery below; the worker images run them).
RUN apt-get update \
    && apt-get install -y --no-install-recommends curl \
    && rm -rf /var/lib/apt/lists/*
RUN useradd --create-home --uid 10001 nr2
WORKDIR /opt/nr2
COPY pyproject.toml README.md* ./
COPY mvs ./mvs
COPY api_schemas ./api_schemas
COPY service ./service
COPY worker ./worker
COPY nr2_cli ./nr2_cli
COPY nr2_client ./nr2_client
COPY --from=dashboard /src/dashboard ./service/dashboard
RUN pip install '.[server]' && mkdir -p /var/lib/nr2 && chown nr2 /var/lib/nr2
USER nr2
ENV NR2_DATA_DIR=/var/lib/nr2 NR2_HOST=0.0.0.0 NR2_PORT=8000 NR2_QUEUE=celery
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=5 \
    CMD curl -fsS http://127.0.0.1:8000/readyz || exit 1
CMD ["nr2", "serve"]
