"""focuspool policy server: torch-free bundle loading, inference runtime and the
HTTP + Zenoh server. The wire codec it speaks is ``clients.protocol``.

Importing this package is cheap and pulls in neither torch nor the training code;
the submodules are imported on use:

- ``service.bundle``    manifest models, bundle verification and loading
- ``service.runtime``   ``PolicyRuntime``: onnxruntime sessions + per-session history
- ``service.local_policy``  the bundle runtime behind the clients' policy interface
- ``service.server``    the FastAPI + Zenoh server, ``service.cli`` its entry point
"""

from clients import PROTOCOL_VERSION  # the codec, errors and rotations live in clients/

__version__ = "0.1.0"

__all__ = ["__version__", "PROTOCOL_VERSION"]
