#!/usr/bin/env bash
# One-command set-up on a fresh machine: creates .venv, installs the CPU build of
# torch first (so no dependency can pull a CUDA build), then the project with
# every extra needed to train, serve and test.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet torch==2.13.0
EXTRAS=${FOCUSPOOL_EXTRAS:-train,dev}
.venv/bin/python -m pip install --quiet -e ".[${EXTRAS}]"
# nginx, the proxy of docker/nginx.conf, which tests/test_service_proxy.py runs for real
if ! command -v nginx >/dev/null 2>&1 && [ -x /usr/sbin/nginx ]; then
  :
elif ! command -v nginx >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    # never fatal: without nginx only tests/test_service_proxy.py is skipped
    timeout 300 apt-get install -y -qq nginx-light >/dev/null 2>&1 \
      || { timeout 300 apt-get update -qq >/dev/null 2>&1 && timeout 300 apt-get install -y -qq nginx-light >/dev/null 2>&1; } \
      || echo "note: could not install nginx-light; tests/test_service_proxy.py will be skipped" >&2
  else
    echo "note: nginx is not installed (apt-get install nginx-light); tests/test_service_proxy.py needs it" >&2
  fi
fi
# Debian's chromium and its driver, which tests/test_operator_page.py drives headless
if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    # never fatal: without them only the browser test is skipped, with the reason
    timeout 600 env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null 2>&1 \
      || { timeout 300 apt-get update -qq >/dev/null 2>&1 \
           && timeout 600 env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver \
              >/dev/null 2>&1; } \
      || echo "note: could not install chromium; tests/test_operator_page.py's browser test will be skipped" >&2
  else
    echo "note: chromium and chromium-driver are not installed; the operator page's browser test needs them" >&2
  fi
fi
echo "focuspool installed in .venv (extras: ${EXTRAS})"
