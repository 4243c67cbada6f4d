"""``focuspool-router``: a Zenoh router for a fleet, from the eclipse-zenoh package the
server already depends on (no separate zenohd binary). Robots and server replicas
connect to it; it routes queries, stream samples and liveliness tokens between them
(docs/serving.md, "Fleet").

    focuspool-router --listen tcp/0.0.0.0:7447
    focuspool-router --listen tls/0.0.0.0:7447 --tls-certificate router.pem --tls-private-key router.key

With TLS, the router presents the certificate on its ``tls/`` endpoints; peers check
it against their root CA (``clients.zenoh_client.zenoh_tls_config``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def router_config(listen: list[str], *, certificate: str | None = None, private_key: str | None = None,
                  root_ca: str | None = None, mutual: bool = False):
    """The router's Zenoh config: router mode, listening on ``listen``, no multicast
    scouting (the fleet is configured, not discovered), and the TLS files for ``tls/``
    endpoints (``mutual``: peers must present a certificate chaining to ``root_ca``)."""
    import zenoh

    from clients.zenoh_client import ZenohTls

    if any(e.startswith("tls/") for e in listen) and not certificate:
        raise ValueError("a tls/ endpoint needs --tls-certificate and --tls-private-key")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("router"))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if certificate or private_key or root_ca:
        ZenohTls(root_ca=root_ca, certificate=certificate, private_key=private_key, mutual=mutual).apply(cfg)
    return cfg


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="focuspool-router", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", action="append", default=None,
                    help="Zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    ap.add_argument("--tls-certificate", help="PEM certificate for tls/ endpoints")
    ap.add_argument("--tls-private-key", help="PEM private key of that certificate")
    ap.add_argument("--tls-root-ca", help="PEM CA that peers' certificates must chain to")
    ap.add_argument("--tls-mutual", action="store_true", help="require peers to present such a certificate")
    args = ap.parse_args(argv)
    import zenoh

    try:
        cfg = router_config(args.listen or ["tcp/127.0.0.1:7447"], certificate=args.tls_certificate,
                            private_key=args.tls_private_key, root_ca=args.tls_root_ca, mutual=args.tls_mutual)
        session = zenoh.open(cfg)
    except Exception as exc:  # a bad file, an endpoint taken
        print(f"focuspool-router: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"focuspool-router: routing on {args.listen or ['tcp/127.0.0.1:7447']} (zid {session.zid()})", flush=True)
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
