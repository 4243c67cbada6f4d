"""Policy bundles (docs/bundle.md): manifest models, verification and loading.

A bundle is refused, with a message that names the problem, when

- ``manifest.json`` is missing, is not JSON, or does not match the models below
  (the message names the field, e.g. ``cameras.0.crop_hw``);
- ``format`` / ``format_version`` are not ones this runtime reads;
- a file listed in ``files`` is missing or its sha256 differs, or the directory
  holds a file that ``files`` does not list;
- the manifest contradicts itself (graph interfaces vs cameras, crop, state dims,
  n_obs_steps, horizon, action dim, feature dim, attention grid);
- a graph's actual input/output names, dtypes or static dimensions differ from the
  manifest's ``graphs`` (checked on the onnxruntime session, so no ``onnx`` package
  is needed at run time).

The files are hashed before onnxruntime opens them.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationError, field_validator, model_validator

from clients.hashing import sha256_file

FORMAT = "focuspool-bundle"
SUPPORTED_FORMAT_VERSIONS = (1,)
#: the version :func:`write_manifest` writes
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
_NAME_RE = r"^[A-Za-z0-9_]+$"
_SHA_RE = r"^[0-9a-f]{64}$"


class BundleError(ValueError):
    """A bundle that must not be served. ``str(exc)`` names the file or field at fault."""


# ---------------------------------------------------------------------------------------
# manifest models
# ---------------------------------------------------------------------------------------


class _Model(BaseModel):
    model_config = ConfigDict(extra="allow", frozen=True)


class CameraSpec(_Model):
    name: str = Field(pattern=_NAME_RE)
    image_hw: tuple[int, int]
    crop_hw: tuple[int, int]

    @model_validator(mode="after")
    def _crop_fits(self):
        if min(self.image_hw) <= 0 or min(self.crop_hw) <= 0:
            raise ValueError("image_hw and crop_hw must be positive")
        if self.crop_hw[0] > self.image_hw[0] or self.crop_hw[1] > self.image_hw[1]:
            raise ValueError(f"crop_hw {list(self.crop_hw)} is larger than image_hw {list(self.image_hw)}")
        return self


class KeyDim(_Model):
    key: str = Field(pattern=_NAME_RE)
    dim: int = Field(gt=0)


class ActionSpec(_Model):
    dim: int = Field(gt=0)
    layout: list[KeyDim]
    #: the frame of the model's poses, in and out: ``world`` (robosuite's) or ``base`` (the arm's)
    frame: Literal["world", "base"] = "world"
    gripper: str | None = None
    #: the robot the demonstrations came from and the control rate (Hz) the chunk rows are
    #: spaced at; None in bundles from before they were recorded (a robot client refuses
    #: to guess: docs/bundle.md)
    robot: str | None = Field(default=None, min_length=1)
    rate_hz: float | None = Field(default=None, gt=0)

    @model_validator(mode="after")
    def _layout_sums(self):
        total = sum(e.dim for e in self.layout)
        if total != self.dim:
            raise ValueError(f"layout dims sum to {total}, but dim is {self.dim}")
        return self


class SamplerSpec(_Model):
    kind: str
    steps: int | None = None
    #: DDIM's first timestep where the steps are spaced below it (few-step sampling); None:
    #: the leading spacing. Recorded for people and tools: the graph has the steps unrolled
    start: int | None = None
    #: prefix-conditioned sampling (docs/bundle.md): how the sampler graph's ``prefix``
    #: and ``prefix_weight`` inputs guide it; None: the graph has no such inputs
    prefix: Literal["ddim_inpaint", "flow_guidance"] | None = None


class ModelSpec(_Model):
    pooling: str | None = None
    stage: str | None = None
    feature_dim: int = Field(gt=0)
    attention_hw: tuple[int, int] | None = None


class NormalizerSpec(_Model):
    folded_into_graphs: bool = True


class GraphSpec(_Model):
    file: str
    inputs: dict[str, list[int]]
    outputs: dict[str, list[int]]


class GraphsSpec(_Model):
    encoder: GraphSpec
    sampler: GraphSpec


class Manifest(_Model):
    format: Literal["focuspool-bundle"]
    format_version: int
    name: str = Field(min_length=1)
    trained: StrictBool  # "yes" or 1 is a malformed manifest, not a trained model
    created: str | None = None
    cameras: list[CameraSpec] = Field(min_length=1)
    state: list[KeyDim] = Field(min_length=1)
    n_obs_steps: int = Field(gt=0)
    horizon: int = Field(gt=0)
    n_action_steps: int = Field(gt=0)
    action: ActionSpec
    sampler: SamplerSpec | None = None
    model: ModelSpec
    normalizer: NormalizerSpec | None = None
    graphs: GraphsSpec
    provenance: dict[str, Any] | None = None
    files: dict[str, str]

    @field_validator("format_version")
    @classmethod
    def _known_version(cls, v: int) -> int:
        if v not in SUPPORTED_FORMAT_VERSIONS:
            raise ValueError(f"format_version {v} is not supported "
                             f"(this runtime reads {list(SUPPORTED_FORMAT_VERSIONS)})")
        return v

    @field_validator("files")
    @classmethod
    def _hashes(cls, files: dict[str, str]) -> dict[str, str]:
        for name, digest in files.items():
            if not re.match(_SHA_RE, digest):
                raise ValueError(f"{name}: sha256 must be 64 lowercase hex digits")
            p = Path(name)
            if p.is_absolute() or ".." in p.parts or name == MANIFEST or name.strip() != name:
                raise ValueError(f"{name!r} is not a valid bundle file name")
        return files

    @model_validator(mode="after")
    def _unique_names(self):
        cams = [c.name for c in self.cameras]
        if len(set(cams)) != len(cams):
            raise ValueError(f"camera names repeat: {cams}")
        keys = [s.key for s in self.state]
        if len(set(keys)) != len(keys):
            raise ValueError(f"state keys repeat: {keys}")
        return self

    # convenience -------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return sum(s.dim for s in self.state)

    @property
    def supports_prefix(self) -> bool:
        """The sampler graph takes a committed action prefix (prefix-conditioned sampling)."""
        return self.sampler is not None and self.sampler.prefix is not None

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def has_attention(self) -> bool:
        return any(k.startswith("attention_") for k in self.graphs.encoder.outputs)

    @property
    def is_pos_rot6d_gripper(self) -> bool:
        """True when the action is the project's ``pos | rot6d | gripper`` 10-d form."""
        return [(e.key, e.dim) for e in self.action.layout] == [("pos", 3), ("rot6d", 6), ("gripper", 1)]


# ---------------------------------------------------------------------------------------
# verification
# ---------------------------------------------------------------------------------------


def _format_validation_error(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in err["loc"]) or "(top level)"
        parts.append(f"{loc}: {err['msg']}")
    return "; ".join(parts)


def read_manifest(bundle_dir: str | os.PathLike) -> tuple[Manifest, bytes]:
    """Parse and validate ``manifest.json`` (no file hashing). Returns the model and the raw bytes."""
    bundle_dir = Path(bundle_dir)
    if not bundle_dir.is_dir():
        raise BundleError(f"bundle directory {str(bundle_dir)!r} does not exist")
    path = bundle_dir / MANIFEST
    if not path.is_file():
        raise BundleError(f"{MANIFEST} is missing in {str(bundle_dir)!r}")
    raw = path.read_bytes()
    try:
        data = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{MANIFEST} is not valid JSON: {exc}") from None
    return parse_manifest(data), raw


def parse_manifest(data: Any) -> Manifest:
    """Validate a manifest's content against the models above: the one check that both
    the loader (on reading) and the exporter (before writing) apply."""
    if not isinstance(data, dict):
        raise BundleError(f"{MANIFEST} must hold a JSON object")
    # Say "wrong format" plainly before listing field errors of a format we do not read.
    if data.get("format") != FORMAT:
        raise BundleError(f"{MANIFEST}: not a {FORMAT!r} manifest (its format field differs)")
    if data.get("format_version") not in SUPPORTED_FORMAT_VERSIONS:
        raise BundleError(
            f"{MANIFEST}: format_version {data.get('format_version')!r} is not supported "
            f"(this runtime reads {list(SUPPORTED_FORMAT_VERSIONS)})"
        )
    try:
        return Manifest.model_validate(data)
    except ValidationError as exc:
        raise BundleError(f"{MANIFEST}: {_format_validation_error(exc)}") from None


def verify_files(bundle_dir: str | os.PathLike, manifest: Manifest) -> None:
    """Every listed file exists with its sha256; no file is left unlisted."""
    bundle_dir = Path(bundle_dir)
    present = set()
    for root, dirs, names in os.walk(bundle_dir):
        dirs.sort()
        # os.walk does not descend into linked directories: whatever they hold would go
        # unverified, so a bundle holds plain files and directories only
        links = [n for n in dirs + names if (Path(root) / n).is_symlink()]
        if links:
            rel = ", ".join((Path(root) / n).relative_to(bundle_dir).as_posix() for n in sorted(links))
            raise BundleError(f"symbolic link in bundle (bundles hold plain files only): {rel}")
        for n in names:
            rel = (Path(root) / n).relative_to(bundle_dir).as_posix()
            if rel != MANIFEST:
                present.add(rel)
    unlisted = sorted(present - set(manifest.files))
    if unlisted:
        raise BundleError(f"unlisted file in bundle (not in manifest 'files'): {', '.join(unlisted)}")
    for name, expected in manifest.files.items():
        path = bundle_dir / name
        if not path.is_file():
            raise BundleError(f"file listed in manifest is missing: {name}")
        actual = sha256_file(path)
        if actual != expected:
            raise BundleError(f"sha256 mismatch for {name}: manifest says {expected[:12]}..., file is {actual[:12]}...")
    for role in ("encoder", "sampler"):
        f = getattr(manifest.graphs, role).file
        if f not in manifest.files:
            raise BundleError(f"graphs.{role}.file {f!r} is not listed in manifest 'files'")


def expected_interfaces(manifest: Manifest) -> dict[str, dict[str, dict[str, list[int]]]]:
    """The graph interfaces the rest of the manifest implies (attention outputs are
    optional and checked separately)."""
    f = manifest.model.feature_dim
    enc_in = {f"image_{c.name}": [-1, 3, c.crop_hw[0], c.crop_hw[1]] for c in manifest.cameras}
    enc_in["state"] = [-1, manifest.state_dim]
    smp_in = {"features": [-1, manifest.n_obs_steps, f], "noise": [-1, manifest.horizon, manifest.action.dim]}
    if manifest.supports_prefix:
        smp_in["prefix"] = [-1, manifest.horizon, manifest.action.dim]
        smp_in["prefix_weight"] = [-1, manifest.horizon]
    return {
        "encoder": {"inputs": enc_in, "outputs": {"features": [-1, f]}},
        "sampler": {"inputs": smp_in, "outputs": {"action": [-1, manifest.horizon, manifest.action.dim]}},
    }


def verify_consistency(manifest: Manifest) -> None:
    """The manifest's ``graphs`` agree with its cameras, crop, state, horizon, dims."""
    if manifest.n_action_steps > manifest.horizon:
        raise BundleError(f"n_action_steps {manifest.n_action_steps} exceeds horizon {manifest.horizon}")
    expected = expected_interfaces(manifest)
    for role in ("encoder", "sampler"):
        graph = getattr(manifest.graphs, role)
        for kind in ("inputs", "outputs"):
            declared = getattr(graph, kind)
            want = expected[role][kind]
            for name, shape in want.items():
                if name not in declared:
                    raise BundleError(f"graphs.{role}.{kind} lacks {name!r} (expected shape {shape})")
                if list(declared[name]) != shape:
                    raise BundleError(
                        f"graphs.{role}.{kind}.{name} is {list(declared[name])}, but the manifest's "
                        f"cameras/state/n_obs_steps/horizon/action/model imply {shape}"
                    )
            extra = [n for n in declared if n not in want]
            if role == "encoder" and kind == "outputs":
                att = {f"attention_{c.name}" for c in manifest.cameras}
                bad = [n for n in extra if n not in att]
                if bad:
                    raise BundleError(f"graphs.encoder.outputs has unexpected output(s) {bad}")
                if extra and set(extra) != att:
                    raise BundleError(
                        f"graphs.encoder.outputs has attention for {sorted(extra)} but not for every camera "
                        f"{sorted(att)}"
                    )
                for n in extra:
                    shape = declared[n]
                    if len(shape) != 3 or shape[0] != -1 or min(shape[1:]) <= 0:
                        raise BundleError(f"graphs.encoder.outputs.{n} must be [-1, grid_h, grid_w], got {shape}")
                    if manifest.model.attention_hw is not None and list(shape[1:]) != list(manifest.model.attention_hw):
                        raise BundleError(
                            f"graphs.encoder.outputs.{n} grid {shape[1:]} differs from model.attention_hw "
                            f"{list(manifest.model.attention_hw)}"
                        )
            elif extra:
                raise BundleError(f"graphs.{role}.{kind} has unexpected entries {extra}")


def bundle_files(bundle_dir: str | os.PathLike) -> list[str]:
    """Every file of a bundle directory but the manifest, as ``files`` names them."""
    root = Path(bundle_dir)
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and p.name != MANIFEST)


def write_manifest(bundle_dir: str | os.PathLike, fields: dict[str, Any], *, created: str | None = None) -> Manifest:
    """The one manifest writer (the exporter's and the synthetic test bundles'): adds
    ``format``, ``format_version``, ``created`` (now, unless given) and ``files`` (the
    sha256 of every file in ``bundle_dir``) to ``fields``, checks the result with the
    loader's own models and consistency checks, so that a writer's bug fails here,
    naming the field, rather than at a server, and writes ``manifest.json`` through a
    temporary file (a reader never finds half of one)."""
    bundle_dir = Path(bundle_dir)
    data = {  # name, trained and created first, as a reader of the file expects to find them
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": fields.get("name"),
        "trained": fields.get("trained"),
        "created": created or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **{k: v for k, v in fields.items() if k not in ("format", "format_version", "created", "files")},
        "files": {f: sha256_file(bundle_dir / f) for f in bundle_files(bundle_dir)},
    }
    data = json.loads(json.dumps(data))  # what a reader will see: tuples as lists, numpy scalars refused
    manifest = parse_manifest(data)
    verify_consistency(manifest)
    # beside the directory, not in it: a leftover would be an unlisted file
    tmp = bundle_dir.parent / f".{bundle_dir.name}.{MANIFEST}.partial-{os.getpid()}"
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(bundle_dir / MANIFEST)
    return manifest


def _dims(shape) -> list[int]:
    """onnxruntime reports symbolic dims as str or None; the manifest writes them as -1."""
    return [d if isinstance(d, int) and d >= 0 else -1 for d in shape]


def verify_session_io(manifest: Manifest, role: str, session) -> None:
    """The graph's actual inputs/outputs equal ``manifest.graphs.<role>``."""
    graph = getattr(manifest.graphs, role)
    for kind, actual_list in (("inputs", session.get_inputs()), ("outputs", session.get_outputs())):
        declared = getattr(graph, kind)
        actual = {a.name: a for a in actual_list}
        missing = sorted(set(declared) - set(actual))
        extra = sorted(set(actual) - set(declared))
        if missing or extra:
            raise BundleError(
                f"{graph.file}: graph {kind} {sorted(actual)} differ from manifest graphs.{role}.{kind} "
                f"{sorted(declared)} (missing in graph: {missing}, not in manifest: {extra})"
            )
        for name, arg in actual.items():
            if arg.type != "tensor(float)":
                raise BundleError(f"{graph.file}: {kind[:-1]} {name!r} has type {arg.type}, expected tensor(float)")
            dims = _dims(arg.shape)
            if dims != list(declared[name]):
                raise BundleError(
                    f"{graph.file}: {kind[:-1]} {name!r} has shape {dims} in the graph, "
                    f"but manifest graphs.{role}.{kind}.{name} says {list(declared[name])}"
                )


def verify_bundle(bundle_dir: str | os.PathLike) -> Manifest:
    """Manifest + files + self-consistency, without opening the graphs."""
    manifest, _ = read_manifest(bundle_dir)
    verify_files(bundle_dir, manifest)
    verify_consistency(manifest)
    return manifest


# ---------------------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------------------


@dataclass
class Bundle:
    """A verified bundle with its two onnxruntime sessions."""

    path: Path
    manifest: Manifest
    manifest_sha256: str
    encoder: Any  # onnxruntime.InferenceSession
    sampler: Any

    @property
    def version(self) -> str:
        """Identifies the exact bundle: the manifest pins every file's sha256."""
        return self.manifest_sha256[:16]


def load_bundle(bundle_dir: str | os.PathLike, session_options=None, providers=None) -> Bundle:
    """Verify a bundle completely and open its graphs with onnxruntime.

    ``session_options`` is an ``onnxruntime.SessionOptions`` (or a callable returning
    one, called once per graph); ``providers`` defaults to the CPU provider.
    """
    import onnxruntime as ort

    bundle_dir = Path(bundle_dir).resolve()
    manifest, raw = read_manifest(bundle_dir)
    verify_files(bundle_dir, manifest)
    verify_consistency(manifest)
    providers = providers or ["CPUExecutionProvider"]
    sessions = {}
    for role in ("encoder", "sampler"):
        graph = getattr(manifest.graphs, role)
        opts = session_options() if callable(session_options) else session_options
        try:
            sess = ort.InferenceSession(str(bundle_dir / graph.file), sess_options=opts, providers=providers)
        except Exception as exc:  # onnxruntime raises its own exception types
            raise BundleError(f"{graph.file}: onnxruntime cannot load the graph: {exc}") from None
        verify_session_io(manifest, role, sess)
        sessions[role] = sess
    # onnxruntime opened the graphs by path, after they were hashed: an export or a copy
    # landing in between (focuspool-export replaces the directory) would pair the old
    # manifest with other graphs. Hash again now that they are open.
    try:
        if read_manifest(bundle_dir)[1] != raw:
            raise BundleError(f"{MANIFEST} was rewritten")
        verify_files(bundle_dir, manifest)
    except BundleError as exc:
        raise BundleError(f"the bundle changed while it was being loaded ({exc}); load it again once it is "
                          "complete") from None
    return Bundle(bundle_dir, manifest, hashlib.sha256(raw).hexdigest(), sessions["encoder"], sessions["sampler"])
