"""Server settings (pydantic-settings).

Precedence, highest first: command-line flags, environment variables
``FOCUSPOOL_<FIELD>`` (e.g. ``FOCUSPOOL_HTTP_PORT=8000``), a YAML or JSON config file
(``--config FILE`` or ``FOCUSPOOL_CONFIG``; keys are the field names), defaults.
Lists in the environment are JSON (``["tcp/0.0.0.0:7447"]``) or comma-separated.
A bad value stops the server at start with a message naming the field.
"""

from __future__ import annotations

import contextvars
import ipaddress
import json
import os
import re
import socket
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

DEFAULT_BUNDLE_DIR = Path(__file__).resolve().parent / "default_bundle"
#: the xArm7 policy shipped beside it (docs/xarm.md): serve it with --bundle
XARM7_BUNDLE_DIR = Path(__file__).resolve().parent / "xarm7_bundle"
_CONFIG_FILE: contextvars.ContextVar[Path | None] = contextvars.ContextVar("focuspool_config_file", default=None)


class SettingsError(ValueError):
    """A setting is invalid; ``str(exc)`` names the field(s)."""


class FileSource(PydanticBaseSettingsSource):
    """pydantic-settings source: values from a YAML/JSON config file, if one was given
    (unknown top-level names are refused). The server's and training's configs both read
    their ``--config`` files through it."""

    def __init__(self, settings_cls, path: Path | None):
        super().__init__(settings_cls)
        self.data: dict[str, Any] = {}
        if path is None:
            return
        path = Path(path)
        if not path.is_file():
            raise SettingsError(f"config: file {str(path)!r} does not exist")
        text = path.read_text()
        try:
            if path.suffix.lower() == ".json":
                data = json.loads(text)
            else:
                import yaml

                data = yaml.safe_load(text)
        except Exception as exc:
            raise SettingsError(f"config: cannot parse {str(path)!r}: {exc}") from None
        data = data or {}
        if not isinstance(data, dict):
            raise SettingsError(f"config: {str(path)!r} must hold a mapping of setting names to values")
        fields = settings_cls.model_fields
        odd = [k for k in data if not isinstance(k, str)]  # YAML reads `on:` or `1:` as a bool or int key
        if odd:
            raise SettingsError(f"config: setting names must be strings, got {odd!r} in {str(path)!r}")
        unknown = sorted(k for k in data if k.replace("-", "_") not in fields)
        if unknown:
            raise SettingsError(f"config: unknown setting(s) {unknown} in {str(path)!r}")
        self.data = {k.replace("-", "_"): v for k, v in data.items()}

    def get_field_value(self, field, field_name):  # pragma: no cover - __call__ is used
        return self.data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(self.data)


class DictSource(PydanticBaseSettingsSource):
    """pydantic-settings source: values from a mapping (a named preset, a checkpoint's saved
    config), below every other source."""

    def __init__(self, settings_cls, data: dict[str, Any] | None):
        super().__init__(settings_cls)
        self.data = dict(data or {})

    def get_field_value(self, field, field_name):  # pragma: no cover - __call__ is used
        return self.data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(self.data)


def settings_error(exc: ValidationError, secret: tuple[str, ...] = ()) -> SettingsError:
    """One line naming every bad field and the value given (never for the fields in
    ``secret``): the error both the server's and training's configurations raise."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in err["loc"]) or "settings"
        if loc == "settings":
            parts.append(err["msg"])
        elif loc in secret:
            parts.append(f"{loc}: {err['msg']}")  # never echo a secret
        else:
            parts.append(f"{loc}: {err['msg']} (got {err.get('input')!r})")
    return SettingsError("invalid setting " + "; ".join(parts))


# a DNS name (a trailing dot allowed), or *. and a DNS suffix
_LABEL = r"[A-Za-z0-9]([A-Za-z0-9-]*[A-Za-z0-9])?"
_HOST_PATTERN = re.compile(rf"(\*\.)?{_LABEL}(\.{_LABEL})*\.?")


def _split_list(v: Any) -> Any:
    if isinstance(v, str):
        s = v.strip()
        if s.startswith("["):
            return json.loads(s)
        return [p.strip() for p in s.split(",") if p.strip()]
    return v


class ServeSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="FOCUSPOOL_", extra="forbid", validate_default=True,
                                      case_sensitive=False)

    # model
    bundle: Path | None = Field(None, description="Bundle directory; default: the bundle shipped in "
                                                  "service/default_bundle/")
    intra_op_threads: int = Field(1, ge=1, le=256, description="onnxruntime intra-op threads (the inference "
                                                               "thread budget)")
    inter_op_threads: int = Field(1, ge=1, le=64, description="onnxruntime inter-op threads")
    allow_spinning: bool = Field(False, description="Let onnxruntime's idle threads spin (burns CPU shared "
                                                    "with the transports)")
    thread_pool: Literal["per-session", "global"] = Field("per-session", description="onnxruntime thread "
                                                          "pools: one per graph session, or one global pool")
    warmup_runs: int = Field(3, ge=0, le=1000, description="Warm-up runs per batch size before ready")
    seed: int | None = Field(None, ge=0, description="Seed of the server's noise generator")

    # inference core
    batch_window_ms: float = Field(2.0, ge=0, le=1000, description="Longest wait for more requests "
                                                                   "to batch with the first")
    max_batch: int = Field(8, ge=1, le=256, description="Most requests in one inference batch")
    max_queue: int = Field(64, ge=1, le=100000, description="Requests queued beyond this are refused "
                                                            "(overloaded)")
    max_sessions: int = Field(1024, ge=1, description="Session histories kept (least recently used evicted)")
    session_ttl_s: float = Field(600.0, ge=0, description="A session idle this long is forgotten (0: never)")
    request_timeout_s: float = Field(5.0, gt=0, le=600, description="HTTP: longest wait for a result")
    shutdown_timeout_s: float = Field(10.0, ge=0, le=600, description="On SIGTERM: longest wait for the requests "
                                                                     "in flight to finish (readyz is 503 and new "
                                                                     "requests are refused meanwhile)")

    # validation / security
    max_age_s: float = Field(1.0, ge=0, description="Refuse requests whose client timestamp is older (or "
                                                    "further in the future) than this; 0 disables")
    max_payload_bytes: int = Field(2 * 1024 * 1024, ge=1024, description="Largest HTTP body / Zenoh payload")
    require_history: bool = Field(False, description="Refuse requests without their earlier frames (`history`, "
                                                     "docs/protocol.md) for a model of more than one frame: "
                                                     "on for replicas, where a robot's requests may reach "
                                                     "different servers and a stored history would be wrong")
    token: SecretStr | None = Field(None, description="If set, every request needs it (HTTP bearer token, "
                                                      "Zenoh attachment)")
    metrics_require_token: bool = Field(False, description="Also require the token on /metrics")
    admin_token: SecretStr | None = Field(None, description="Token of the admin API (POST /v1/admin/reload); "
                                                            "unset: the admin API is off over the network "
                                                            "(SIGHUP still reloads). Must differ from token")
    bundle_roots: Annotated[list[Path], NoDecode] = Field([], description="Directories a hot reload may load "
                                                                          "bundles from (default: the "
                                                                          "directory holding the bundle)")

    # HTTP
    http_enabled: bool = Field(True, description="Serve HTTP")
    http_host: str = Field("127.0.0.1", description="HTTP bind address")
    http_port: int = Field(8000, ge=0, le=65535, description="HTTP port")
    http_request_deadline_s: float = Field(10.0, gt=0, le=600, description="HTTP: a client must send each whole "
                                           "request (headers and body) within this long of opening the "
                                           "connection or starting the request, or it is closed")
    http_max_connections: int = Field(512, ge=1, le=100000, description="HTTP: most connections open at once "
                                      "(beyond it: 503 and close)")
    allowed_hosts: Annotated[list[str], NoDecode] = Field(
        [], description="Host headers HTTP answers besides loopback names (names, addresses or *.suffix "
                        "patterns; * for any). Empty: loopback names only when http_host is a loopback "
                        "address (against DNS rebinding), any name otherwise")

    # Zenoh
    zenoh_enabled: bool = Field(True, description="Serve Zenoh")
    zenoh_mode: Literal["peer", "client", "router"] = Field("peer", description="Zenoh session mode")
    zenoh_listen: Annotated[list[str], NoDecode] = Field(["tcp/127.0.0.1:7447"],
                                                          description="Zenoh listen endpoints")
    zenoh_connect: Annotated[list[str], NoDecode] = Field([], description="Zenoh endpoints to connect to "
                                                                            "(e.g. a router)")
    zenoh_tls_root_ca: Path | None = Field(None, description="PEM CA that the certificates of tls/ peers (the "
                                                             "router, or robots with zenoh_tls_mutual) must chain to")
    zenoh_tls_certificate: Path | None = Field(None, description="PEM certificate this server presents on tls/ "
                                                                 "endpoints (listening, and to a router)")
    zenoh_tls_private_key: Path | None = Field(None, description="PEM private key of zenoh_tls_certificate")
    zenoh_tls_mutual: bool = Field(False, description="Ask peers connecting over tls/ for a certificate "
                                                      "(mutual TLS, against zenoh_tls_root_ca)")
    zenoh_multicast_scouting: bool = Field(False, description="Zenoh multicast scouting")
    zenoh_config_file: Path | None = Field(None, description="A Zenoh JSON5 config to start from "
                                                             "(TLS, ACL, ...)")
    namespace: str = Field("default", pattern=r"^[A-Za-z0-9_.-]{1,64}$", description="Key-expression "
                                                                                      "namespace")
    server_id: str = Field(default_factory=lambda: f"{socket.gethostname()}-{os.getpid()}"[:64],
                           pattern=r"^[A-Za-z0-9_.:-]{1,64}$", description="Liveliness token id")

    # the operator page
    ui: bool = Field(True, description="Serve the operator page at /ui (live frames, attention, chunks, "
                                       "latency; its data needs the token)")
    ui_rate_hz: float = Field(2.0, gt=0, le=20, description="Updates per second of the operator page's event "
                                                            "stream")
    ui_sessions: int = Field(8, ge=1, le=64, description="Sessions the operator page shows (the most recent)")

    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="Log level")

    @field_validator("zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _lists(cls, v: Any) -> Any:
        return _split_list(v)

    @field_validator("zenoh_listen", "zenoh_connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for e in v:
            if "/" not in e:
                raise ValueError(f"{e!r} is not a Zenoh endpoint (like tcp/127.0.0.1:7447)")
        return v

    @field_validator("zenoh_tls_root_ca", "zenoh_tls_certificate", "zenoh_tls_private_key")
    @classmethod
    def _tls_file(cls, v: Path | None) -> Path | None:
        if v is not None and not Path(v).is_file():
            raise ValueError(f"{str(v)!r} is not a file")
        return v

    @model_validator(mode="after")
    def _tls_complete(self):
        if (self.zenoh_tls_certificate is None) != (self.zenoh_tls_private_key is None):
            raise ValueError("zenoh_tls_certificate and zenoh_tls_private_key go together")
        if any(e.startswith("tls/") for e in self.zenoh_listen) and self.zenoh_tls_certificate is None \
                and self.zenoh_config_file is None:
            raise ValueError("zenoh_listen has a tls/ endpoint: set zenoh_tls_certificate and zenoh_tls_private_key")
        if any(e.startswith("tls/") for e in self.zenoh_connect) and self.zenoh_tls_root_ca is None \
                and self.zenoh_config_file is None:
            raise ValueError("zenoh_connect has a tls/ endpoint: set zenoh_tls_root_ca (the CA of its certificate)")
        if self.zenoh_tls_mutual and (self.zenoh_tls_root_ca is None or self.zenoh_tls_certificate is None):
            raise ValueError("zenoh_tls_mutual needs zenoh_tls_root_ca and zenoh_tls_certificate")
        return self

    @field_validator("bundle_roots", mode="before")
    @classmethod
    def _roots(cls, v: Any) -> Any:
        return _split_list(v)

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _hosts_list(cls, v: Any) -> Any:
        return _split_list(v)

    @field_validator("allowed_hosts")
    @classmethod
    def _hosts(cls, v: list[str]) -> list[str]:
        for h in v:
            try:
                ipaddress.ip_address(h)
                continue  # an address literal (IPv6 without brackets)
            except ValueError:
                pass
            if h != "*" and not _HOST_PATTERN.fullmatch(h):
                raise ValueError(f"{h!r} is not a host name (like robots.lab, *.lab or 10.0.0.5; * for any)")
        return v

    @field_validator("token", "admin_token")
    @classmethod
    def _token(cls, v: SecretStr | None) -> SecretStr | None:
        if v is not None:
            t = v.get_secret_value()
            # printable ASCII: HTTP carries header bytes as latin-1, so a token beyond ASCII
            # could not be matched by a UTF-8 client (or sent at all by some)
            if not t or not all("!" <= c <= "~" for c in t):
                raise ValueError("must be a non-empty string of printable ASCII without whitespace")
        return v

    @field_validator("server_id", mode="before")
    @classmethod
    def _clean_id(cls, v: Any) -> Any:
        if isinstance(v, str) and v and not v.isascii():
            raise ValueError("must be ASCII")
        return v

    @model_validator(mode="after")
    def _something_served(self):
        if not self.http_enabled and not self.zenoh_enabled:
            raise ValueError("http_enabled and zenoh_enabled are both false: nothing would be served")
        if self.admin_token is not None and self.token is not None and \
                self.admin_token.get_secret_value() == self.token.get_secret_value():
            raise ValueError("admin_token must differ from token (a robot's token must not reload bundles)")
        return self

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        return (init_settings, env_settings, FileSource(settings_cls, _CONFIG_FILE.get()))

    # ------------------------------------------------------------------------------
    @property
    def bundle_dir(self) -> Path:
        return self.bundle if self.bundle is not None else DEFAULT_BUNDLE_DIR

    @property
    def token_value(self) -> str | None:
        return None if self.token is None else self.token.get_secret_value()

    @property
    def admin_token_value(self) -> str | None:
        return None if self.admin_token is None else self.admin_token.get_secret_value()

    @property
    def reload_roots(self) -> list[Path]:
        """Where a hot reload may load from: ``bundle_roots``, else the served bundle's parent."""
        roots = self.bundle_roots or [self.bundle_dir.parent]
        return [Path(r).resolve() for r in roots]

    def public_dict(self) -> dict:
        d = self.model_dump(mode="json")
        d["token"] = "***" if self.token else None
        d["admin_token"] = "***" if self.admin_token else None
        return d


def load_settings(overrides: dict[str, Any] | None = None, config_file: str | os.PathLike | None = None
                  ) -> ServeSettings:
    """Build settings from flags (``overrides``), environment and config file. Raises
    ``SettingsError`` naming every bad field."""
    if config_file is None:
        env_cfg = os.environ.get("FOCUSPOOL_CONFIG")
        config_file = env_cfg or None
    token = _CONFIG_FILE.set(Path(config_file) if config_file else None)
    try:
        return ServeSettings(**(overrides or {}))
    except ValidationError as exc:
        raise settings_error(exc, secret=("token", "admin_token")) from None
    finally:
        _CONFIG_FILE.reset(token)
