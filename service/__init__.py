"""focuspool policy server: torch-free bundle loading, inference runtime and the
HTTP + Zenoh server.

Importing this package is cheap and pulls in neither torch nor the training code;
the submodules are imported on use:

- ``service.rotation``  numpy rotation conversions (rot6d, axis-angle, quaternions)
- ``service.bundle``    manifest models, bundle verification and loading
- ``service.runtime``   ``PolicyRuntime``: onnxruntime sessions + per-session history
- ``service.protocol``  wire format helpers for clients (msgpack / JSON, Zenoh keys)
- ``service.server``    the FastAPI + Zenoh server, ``service.cli`` its entry point
"""

__version__ = "0.1.0"
PROTOCOL_VERSION = 1

__all__ = ["__version__", "PROTOCOL_VERSION"]
