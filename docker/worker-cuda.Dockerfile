# An nr2 Celery worker for an NVIDIA GPU. Build from the repository root:
#   docker build -f docker/worker-cuda.Dockerfile -t nr2-worker-cuda .
# Run with the NVIDIA container toolkit (compose: the worker-gpu service, profile "gpu").
FROM nvidia/cuda:12.6.3-cudnn-runtime-ubuntu24.04

ENV DEBIAN_FRONTEND=noninteractive PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
RUN apt-get update \
    && apt-get install -y --no-install-recommends software-properties-common \
    && add-apt-repository -y ppa:deadsnakes/ppa \
    && apt-get install -y --no-install-recommends python3.11 python3.11-venv libgomp1 libusb-1.0-0 libgl1 \
       libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
RUN python3.11 -m venv /opt/venv && useradd --create-home --uid 10001 nr2
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /opt/nr2
# The CUDA build of the same torch version as the CPU images.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cu126
COPY pyproject.toml README.md* ./
COPY mvs ./mvs
COPY api_schemas ./api_schemas
COPY service ./service
COPY worker ./worker
COPY nr2_cli ./nr2_cli
COPY nr2_client ./nr2_client
RUN pip install '.[worker,sfm]' && mkdir -p /var/lib/nr2 && chown nr2 /var/lib/nr2
USER nr2
ENV NR2_DATA_DIR=/var/lib/nr2 NR2_QUEUE=celery NR2_DEVICE=cuda
HEALTHCHECK --interval=30s --timeout=20s --start-period=60s --retries=3 \
    CMD celery -A worker.celery_app inspect ping --destination "nr2@${HOSTNAME}" --timeout 10 || exit 1
# One job per GPU: each worker process holds one model and one job's activations.
CMD ["nr2", "worker", "--concurrency", "1"]
