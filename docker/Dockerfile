# focuspool policy server: the base package only (numpy, onnxruntime, FastAPI, Zenoh) - no torch.
#
#   docker build -f docker/Dockerfile -t focuspool/policy-server .      (from the repository root)
#   cd docker && FOCUSPOOL_TOKEN=... docker compose up policy-server   (see docs/serving.md)
#
# Build arguments, for machines without a container registry or a package index
# (scripts/container_prereqs.sh makes both):
#   BASE_IMAGE   an image with python3 (3.10+) and its venv module; default python:3.11-slim
#   WHEELHOUSE   a directory in the build context; when it holds wheels, pip installs from it
#                alone (--no-index); when it holds none (the committed docker/wheelhouse has
#                only a README), pip uses the package index
ARG BASE_IMAGE=python:3.11-slim

# --- build stage: a virtual environment with the server in it ------------------------------
FROM ${BASE_IMAGE} AS build
ARG WHEELHOUSE=docker/wheelhouse
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
COPY ${WHEELHOUSE} /wheelhouse
# Only what the server needs: the package metadata, service/ (its default bundle included)
# and clients/, home of the wire codec, errors and rotations the server shares with robots.
COPY pyproject.toml README.md ./
COPY service ./service
COPY clients ./clients
# `pip install .` installs the base dependencies only; the train/xarm/dev extras (torch,
# robosuite, ...) are never named. The last step proves that torch is absent.
RUN python3 -m venv /opt/focuspool \
 && if ls /wheelhouse/*.whl >/dev/null 2>&1; then \
        echo "installing offline from the wheelhouse"; \
        /opt/focuspool/bin/pip install --no-index --find-links /wheelhouse . ; \
    else \
        /opt/focuspool/bin/pip install . ; \
    fi \
 && /opt/focuspool/bin/python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)" \
 && /opt/focuspool/bin/pip uninstall --yes --quiet pip setuptools
# (pip and setuptools are build tools: 26 MB the server never runs)

# --- final stage: the base and the environment, nothing of the build ----------------------
FROM ${BASE_IMAGE}
COPY --from=build /opt/focuspool /opt/focuspool
# A fixed unprivileged uid; written directly so the base needs no useradd (a debootstrap
# minbase has none).
RUN echo "focuspool:x:10001:10001:focuspool:/nonexistent:/usr/sbin/nologin" >> /etc/passwd \
 && echo "focuspool:x:10001:" >> /etc/group
USER 10001:10001
WORKDIR /

ENV PATH=/opt/focuspool/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    FOCUSPOOL_HTTP_HOST=0.0.0.0 \
    FOCUSPOOL_HTTP_PORT=8000 \
    FOCUSPOOL_ZENOH_LISTEN=tcp/0.0.0.0:7447
EXPOSE 8000/tcp 7447/tcp

HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('FOCUSPOOL_HTTP_PORT', '8000'), timeout=2)"]

# With no FOCUSPOOL_BUNDLE, the server serves the default bundle inside the package.
ENTRYPOINT ["focuspool-serve"]
