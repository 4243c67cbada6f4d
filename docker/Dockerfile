# focuspool policy server: the base package only (numpy, onnxruntime, FastAPI, Zenoh) - no torch.
#
#   docker build -f docker/Dockerfile -t focuspool/policy-server .      (from the repository root)
#   docker compose -f docker/compose.yaml up                           (see docs/serving.md)
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1

WORKDIR /src
# Only what the server needs: the package metadata, service/ (its default bundle included)
# and clients/, home of the wire codec, errors and rotations the server shares with robots.
COPY pyproject.toml README.md ./
COPY service ./service
COPY clients ./clients
# `pip install .` installs the base dependencies only; the train/xarm/dev extras (torch,
# robosuite, ...) are never named. The second step proves that torch is absent.
RUN pip install . \
 && python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)" \
 && rm -rf /src

RUN useradd --system --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin focuspool
USER 10001:10001
WORKDIR /

ENV FOCUSPOOL_HTTP_HOST=0.0.0.0 \
    FOCUSPOOL_HTTP_PORT=8000 \
    FOCUSPOOL_ZENOH_LISTEN=tcp/0.0.0.0:7447
EXPOSE 8000/tcp 7447/tcp

HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('FOCUSPOOL_HTTP_PORT', '8000'), timeout=2)"]

ENTRYPOINT ["focuspool-serve"]
