# An nr2 Celery worker (CPU). Build from the repository root:
#   docker build -f docker/worker.Dockerfile -t nr2-worker .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 libusb-1.0-0 libgl1 libglib2.0-0 g++ ninja-build \
    && rm -rf /var/lib/apt/lists/*
RUN useradd --create-home --uid 10001 nr2
WORKDIR /opt/nr2
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md* ./
COPY mvs ./mvs
COPY api_schemas ./api_schemas
COPY service ./service
COPY worker ./worker
COPY nr2_cli ./nr2_cli
COPY nr2_client ./nr2_client
RUN pip install '.[worker,sfm]' && mkdir -p /var/lib/nr2 && chown nr2 /var/lib/nr2
# The fused CPU kernels of the depth sweep (mvs/model/cpu_kernels.py), compiled once here, not per container.
ENV NR2_KERNEL_CACHE=/opt/nr2/kernels
RUN python -m mvs.model.cpu_kernels && chmod -R a+rX /opt/nr2/kernels
USER nr2
ENV NR2_DATA_DIR=/var/lib/nr2 NR2_QUEUE=celery NR2_DEVICE=cpu
HEALTHCHECK --interval=30s --timeout=20s --start-period=60s --retries=3 \
    CMD celery -A worker.celery_app inspect ping --destination "nr2@${HOSTNAME}" --timeout 10 || exit 1
# One job at a time per container: scale with `docker compose up --scale worker=N`.
CMD ["nr2", "worker", "--concurrency", "1"]
