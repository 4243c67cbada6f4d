# docker compose -f docker/compose.yaml up -d
#   FOCUSPOOL_TOKEN      required: the token every client sends (HTTP bearer / Zenoh attachment)
#   FOCUSPOOL_BUNDLE_DIR bundle directory on the host (default ../bundles/default)
# Hot reload after replacing the bundle on the host:
#   docker compose -f docker/compose.yaml kill -s SIGHUP policy-server
# HTTP robots on other machines go through the proxy (port 8080; docker/nginx.conf:
# slow-client timeouts, a bound on connections); the server's own HTTP port is
# published on the host's loopback only. Zenoh robots connect to port 7447.
name: focuspool

services:
  policy-server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: focuspool/policy-server:0.1.0
    restart: unless-stopped
    environment:
      FOCUSPOOL_TOKEN: ${FOCUSPOOL_TOKEN:?set FOCUSPOOL_TOKEN to the token clients must send}
      FOCUSPOOL_BUNDLE: /bundle
      FOCUSPOOL_HTTP_HOST: 0.0.0.0
      FOCUSPOOL_HTTP_PORT: "8000"
      FOCUSPOOL_ZENOH_MODE: peer
      FOCUSPOOL_ZENOH_LISTEN: tcp/0.0.0.0:7447
      FOCUSPOOL_NAMESPACE: ${FOCUSPOOL_NAMESPACE:-default}
      FOCUSPOOL_MAX_PAYLOAD_BYTES: "1048576"
      FOCUSPOOL_MAX_AGE_S: "1.0"
      FOCUSPOOL_BATCH_WINDOW_MS: "2"
      FOCUSPOOL_MAX_BATCH: "8"
      FOCUSPOOL_INTRA_OP_THREADS: ${FOCUSPOOL_INTRA_OP_THREADS:-2}
    ports:
      - "127.0.0.1:8000:8000/tcp"   # HTTP, this host only (others: the proxy)
      - "7447:7447/tcp"   # Zenoh (robots connect to tcp/<host>:7447)
    volumes:
      - type: bind
        source: ${FOCUSPOOL_BUNDLE_DIR:-../bundles/default}
        target: /bundle
        read_only: true
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true
    cap_drop:
      - ALL
    stop_grace_period: 10s

  proxy:
    image: nginx:1.27-alpine
    restart: unless-stopped
    depends_on:
      - policy-server
    ports:
      - "8080:8080/tcp"   # HTTP for robots on the network
    volumes:
      - type: bind
        source: ./nginx.conf
        target: /etc/nginx/nginx.conf
        read_only: true
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true
    cap_drop:
      - ALL
    cap_add:
      - SETUID   # nginx's master drops its workers to an unprivileged user
      - SETGID
