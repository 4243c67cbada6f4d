# Serve a bundle from the host instead of the one inside the image:
#   FOCUSPOOL_TOKEN=... FOCUSPOOL_BUNDLE_DIR=/abs/path/to/bundle \
#     docker compose -f compose.yaml -f compose.bundle.yaml up policy-server
# The directory is mounted read-only; replace its files and send SIGHUP to hot-reload.
# (A relative path is taken relative to this directory, docker/.)
services:
  policy-server:
    environment:
      FOCUSPOOL_BUNDLE: /bundle
      # a hot reload may read only this directory (otherwise its parent, /, would be allowed)
      FOCUSPOOL_BUNDLE_ROOTS: /bundle
    volumes:
      - type: bind
        source: ${FOCUSPOOL_BUNDLE_DIR:?set FOCUSPOOL_BUNDLE_DIR to the bundle directory on the host}
        target: /bundle
        read_only: true
