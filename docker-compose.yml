# The distributed nr2 stack: API, Celery workers, Redis (broker), PostgreSQL (job store) and an
# S3-compatible object store (MinIO). tests/service/test_service_compose.py starts the same
# processes without containers (compose cannot run on the build machines).
#
#   docker compose up -d --build
#   docker compose exec api nr2 keys create me      # clients on other machines need a key
#   docker compose up -d --scale worker=4           # more CPU workers
#   docker compose --profile gpu up -d worker-gpu   # a GPU worker (NVIDIA container toolkit)

x-nr2-env: &nr2-env
  NR2_DATABASE_URL: postgresql+psycopg2://nr2:nr2@postgres:5432/nr2
  NR2_STORAGE_URL: s3://nr2/objects
  NR2_S3_ENDPOINT: http://minio:9000
  NR2_S3_PUBLIC_ENDPOINT: http://localhost:9000
  NR2_S3_ALLOW_HTTP: "true"
  NR2_S3_REGION: us-east-1
  AWS_ACCESS_KEY_ID: nr2-access
  AWS_SECRET_ACCESS_KEY: nr2-secret-change-me
  NR2_QUEUE: celery
  NR2_BROKER_URL: redis://redis:6379/0
  NR2_CELERY_QUEUE: nr2
  NR2_LOG_JSON: "true"
  NR2_MAX_ATTEMPTS: "3"
  NR2_VISIBILITY_TIMEOUT_SECONDS: "172800"

services:
  api:
    build:
      context: .
      dockerfile: docker/api.Dockerfile
    command: ["nr2", "serve"]
    environment:
      <<: *nr2-env
      NR2_HOST: 0.0.0.0
      NR2_PORT: "8000"
    ports:
      - "8000:8000"
    volumes:
      - api-data:/var/lib/nr2
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
      createbucket:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/readyz"]
      interval: 10s
      timeout: 5s
      start_period: 20s
      retries: 5
    restart: unless-stopped

  worker:
    build:
      context: .
      dockerfile: docker/worker.Dockerfile
    command: ["nr2", "worker", "--concurrency", "1"]
    environment:
      <<: *nr2-env
      NR2_DEVICE: cpu
    volumes:
      - worker-data:/var/lib/nr2
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.celery_app inspect ping --destination nr2@$${HOSTNAME} --timeout 10"]
      interval: 30s
      timeout: 20s
      start_period: 60s
      retries: 3
    # A late-acknowledged job must survive a restart: give the running view time to finish.
    stop_grace_period: 5m
    restart: unless-stopped

  worker-gpu:
    profiles: ["gpu"]
    build:
      context: .
      dockerfile: docker/worker-cuda.Dockerfile
    command: ["nr2", "worker", "--concurrency", "1"]
    environment:
      <<: *nr2-env
      NR2_DEVICE: cuda
    volumes:
      - worker-data:/var/lib/nr2
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.celery_app inspect ping --destination nr2@$${HOSTNAME} --timeout 10"]
      interval: 30s
      timeout: 20s
      start_period: 60s
      retries: 3
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    stop_grace_period: 5m
    restart: unless-stopped

  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: nr2
      POSTGRES_PASSWORD: nr2
      POSTGRES_DB: nr2
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U nr2 -d nr2"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: nr2-access
      MINIO_ROOT_PASSWORD: nr2-secret-change-me
    ports:
      - "9000:9000"
    volumes:
      - minio-data:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  createbucket:
    image: minio/mc:latest
    depends_on:
      minio:
        condition: service_healthy
    entrypoint: ["/bin/sh", "-c"]
    command:
      - mc alias set local http://minio:9000 nr2-access nr2-secret-change-me && mc mb --ignore-existing local/nr2

volumes:
  api-data:
  worker-data:
  redis-data:
  postgres-data:
  minio-data:
