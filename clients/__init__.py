"""focuspool's robot side: what runs beside the robot and talks to a policy server.

Installs on its own (``pip install ./clients``: numpy, msgpack, eclipse-zenoh) and
never imports onnxruntime, FastAPI, uvicorn or torch. Importing this package is
cheap; the submodules are imported on use:

- ``clients.protocol``      the wire codec (docs/protocol.md), shared with the server
- ``clients.errors``        the protocol's error codes as exceptions
- ``clients.rotation``      numpy rotation conversions (rot6d, axis-angle, quaternions)
- ``clients.http_client``   ``HttpPolicyClient``: keep-alive HTTP/1.1 on the standard library
- ``clients.zenoh_client``  ``ZenohPolicyClient``: Zenoh query and stream modes
- ``clients.policy``        the one policy interface: ``reset()``, ``act(observation) -> Chunk``
- ``clients.remote``        that interface over HTTP, Zenoh query and Zenoh stream
- ``clients.executor``      ``ChunkExecutor``: fixed-rate control loop between a policy and a robot
- ``clients.stats``         success intervals, rate-ratio intervals and percentiles for reports
- ``clients.files``         files written whole or not at all (a temporary sibling, then a rename)
- ``clients.lifetime``      worker processes that die with their parent
- ``clients.sim``           the robosuite simulator (``sim`` extra) and ``focuspool-sim``
"""

__version__ = "0.1.0"
#: The wire protocol version (docs/protocol.md, "Versioning").
PROTOCOL_VERSION = 1

__all__ = ["__version__", "PROTOCOL_VERSION"]
