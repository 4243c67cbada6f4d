# HTTPS at the proxy and Zenoh over TLS, on top of compose.fleet.yaml:
#   FOCUSPOOL_TOKEN=... FOCUSPOOL_TLS_DIR=/abs/path/to/tls \
#     docker compose -f compose.fleet.yaml -f compose.tls.yaml up --scale policy-server=3
# FOCUSPOOL_TLS_DIR holds server.pem / server.key (the certificate robots see, for the
# proxy and the router: its names must cover the host name robots use and "router", the
# name the replicas use) and ca.pem (its CA, which the replicas check the router against).
# Robots: https://<host>:8443 (HTTP) and tls/<host>:7447 (Zenoh, FOCUSPOOL_TLS_ROOT_CA=ca.pem).
services:
  proxy:
    ports:
      - "8443:8443/tcp"
    volumes:
      - type: bind
        source: ./nginx-tls.conf
        target: /etc/nginx/focuspool-tls.conf
        read_only: true
      - type: bind
        source: ${FOCUSPOOL_TLS_DIR:?set FOCUSPOOL_TLS_DIR to the directory of server.pem, server.key, ca.pem}
        target: /etc/nginx/tls
        read_only: true
  router:
    command: ["--listen", "tls/0.0.0.0:7447",
              "--tls-certificate", "/tls/server.pem", "--tls-private-key", "/tls/server.key"]
    volumes:
      - type: bind
        source: ${FOCUSPOOL_TLS_DIR}
        target: /tls
        read_only: true
  policy-server:
    environment:
      FOCUSPOOL_ZENOH_CONNECT: tls/router:7447
      FOCUSPOOL_ZENOH_TLS_ROOT_CA: /tls/ca.pem
    volumes:
      - type: bind
        source: ${FOCUSPOOL_TLS_DIR}
        target: /tls
        read_only: true
