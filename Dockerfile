# ActiveFace API image. Models are converted at build time (no network needed at run time).
#
#   docker build -t activeface:0.1.0 .
#   docker run -p 8080:8080 -e ACTIVEFACE_API_KEYS_FILE=/keys/api_keys -v $PWD/keys:/keys:ro activeface:0.1.0
#
# It binds 0.0.0.0, which the service refuses without API keys (ACTIVEFACE_API_KEYS or _FILE). One process
# per container: scale with replicas (deploy/), not workers — every process holds its own in-memory index,
# and with the default in-memory sessions two workers would not see each other's sessions.
# BASE_IMAGE: any Debian-like image with Python >= 3.11 and its venv module. The default is the official
# slim image; CI substitutes a debootstrapped Debian bookworm (no registry is reachable there).
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE} AS runtime

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:$PATH \
    ACTIVEFACE_DATA_DIR=/data \
    ACTIVEFACE_MODEL_CACHE_DIR=/opt/activeface/models \
    ACTIVEFACE_HOST=0.0.0.0 \
    ACTIVEFACE_PORT=8080

# A fixed numeric uid: Kubernetes' runAsNonRoot can only verify a numeric USER (deploy/k8s uses 10001).
RUN groupadd --system --gid 10001 app \
 && useradd --system --uid 10001 --gid app --home-dir /opt/activeface --shell /usr/sbin/nologin app
WORKDIR /opt/activeface
COPY pyproject.toml README.md ./
COPY common ./common
COPY service ./service
COPY gallery ./gallery
COPY clients ./clients
# The operator commands calibrate and eval (activeface calibrate DIR in the container) live here.
COPY evaluation ./evaluation
# A venv, so the same steps work on the slim image and on a distribution Python (Debian's refuses
# system-wide pip installs, PEP 668).
# [scale]: psycopg (and psycopg-pool) and redis-py, without which ACTIVEFACE_GALLERY_URL=postgresql://... and
# ACTIVEFACE_SESSIONS_URL=redis://... cannot be used (the replicas of deploy/ need both).
# The converted models are written once here, owned by root, world-readable (0644) and only read at run
# time by uid 10001, so the root filesystem can be mounted read-only.
RUN python3 -m venv /opt/venv \
 && pip install '.[scale]' \
 && python -c "from pathlib import Path; from service.vision.models import MANIFEST, prepare_model; [prepare_model(s, cache_dir=Path('/opt/activeface/models')) for s in MANIFEST.values()]" \
 && mkdir -p /data && chown -R app:app /data

USER 10001:10001
EXPOSE 8080
VOLUME ["/data"]
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
  CMD python -c "import os,urllib.request; urllib.request.urlopen(f'http://127.0.0.1:{os.environ[\"ACTIVEFACE_PORT\"]}/healthz', timeout=2)"
# python -m service (not the uvicorn CLI): it configures the JSON log lines and turns a configuration
# mistake (e.g. a public bind without keys) into one readable line and exit status 2. Host and port come
# from ACTIVEFACE_HOST / ACTIVEFACE_PORT. SIGTERM starts uvicorn's graceful shutdown.
CMD ["python", "-m", "service"]
