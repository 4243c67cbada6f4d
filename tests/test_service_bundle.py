"""Bundle verification: tampered, missing, unlisted files and inconsistent manifests
are refused at load, with messages that name the problem."""

import json
import shutil

import pytest

from service.bundle import BundleError, load_bundle, read_manifest, verify_bundle
from training.synthetic_bundle import read_manifest as read_json
from training.synthetic_bundle import rehash, write_manifest, write_test_bundle


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = tmp_path_factory.mktemp("bundles")
    return {
        "plain": write_test_bundle(root / "plain"),
        "external": write_test_bundle(root / "external", external_data=True),
        "small_crop": write_test_bundle(root / "small_crop", cameras=(("agentview", (84, 84), (72, 72)),
                                                                       ("robot0_eye_in_hand", (84, 84), (72, 72)))),
    }


@pytest.fixture
def bundle(pristine, tmp_path):
    def copy(kind="plain"):
        dst = tmp_path / kind
        shutil.copytree(pristine[kind].path, dst)
        return dst
    return copy


def refused(path, *needles):
    with pytest.raises(BundleError) as exc:
        load_bundle(path)
    msg = str(exc.value)
    for n in needles:
        assert n in msg, f"{n!r} not in {msg!r}"
    return msg


def test_valid_bundles_load(pristine):
    for kind in ("plain", "external"):
        b = load_bundle(pristine[kind].path)
        assert b.manifest.name == "service_test_bundle" and b.manifest.trained is False
        assert [i.name for i in b.encoder.get_inputs()] == ["image_agentview", "image_robot0_eye_in_hand", "state"]
        assert len(b.version) == 16
    m = verify_bundle(pristine["external"].path)
    assert set(m.files) == {"encoder.onnx", "encoder.onnx.data", "sampler.onnx", "sampler.onnx.data"}


def test_tampered_file_is_refused(bundle):
    p = bundle("external")
    data = bytearray((p / "encoder.onnx.data").read_bytes())
    data[10] ^= 0xFF
    (p / "encoder.onnx.data").write_bytes(bytes(data))
    refused(p, "sha256 mismatch", "encoder.onnx.data")


def test_a_bundle_replaced_while_its_graphs_open_is_refused(bundle):
    # onnxruntime opens the graphs by path after hashing: a file rewritten in between (as an
    # export landing mid-load would) must not be served under the manifest read before it
    import onnxruntime as ort

    p = bundle("external")
    calls = []

    def options():
        calls.append(1)
        if len(calls) == 2:  # the encoder is open; the sampler's data changes before it opens
            data = bytearray((p / "sampler.onnx.data").read_bytes())
            data[10] ^= 0xFF
            (p / "sampler.onnx.data").write_bytes(bytes(data))
        return ort.SessionOptions()

    with pytest.raises(BundleError, match=r"changed while it was being loaded \(sha256 mismatch for sampler"):
        load_bundle(p, session_options=options)
    assert len(calls) == 2


def test_missing_file_is_refused(bundle):
    p = bundle("external")
    (p / "sampler.onnx.data").unlink()
    refused(p, "missing", "sampler.onnx.data")


def test_unlisted_file_is_refused(bundle):
    p = bundle()
    (p / "notes.txt").write_text("hello")
    refused(p, "unlisted", "notes.txt")
    (p / "notes.txt").unlink()
    (p / "sub").mkdir()
    (p / "sub" / "x.bin").write_bytes(b"1")
    refused(p, "unlisted", "sub/x.bin")


def test_missing_or_broken_manifest(bundle, tmp_path):
    p = bundle()
    (p / "manifest.json").write_text("{not json")
    refused(p, "manifest.json", "not valid JSON")
    (p / "manifest.json").unlink()
    refused(p, "manifest.json is missing")
    refused(tmp_path / "nowhere", "does not exist")


@pytest.mark.parametrize("edit,needles", [
    (lambda m: m.update(format="other"), ["format", "focuspool-bundle"]),  # the foreign value is not echoed
    (lambda m: m.update(format_version=2), ["format_version", "2"]),
    (lambda m: m.pop("horizon"), ["horizon", "Field required"]),
    (lambda m: m["cameras"][0].update(crop_hw=[90, 90]), ["cameras.0", "crop_hw"]),
    (lambda m: m["action"].update(dim=11), ["action", "dim"]),
    (lambda m: m["files"].update({"encoder.onnx": "abc"}), ["files", "sha256"]),
    (lambda m: m["files"].update({"../evil": "0" * 64}), ["files", "../evil"]),
])
def test_invalid_manifest_fields_are_named(bundle, edit, needles):
    p = bundle()
    m = read_json(p)
    edit(m)
    write_manifest(p, m)
    refused(p, *needles)


@pytest.mark.parametrize("edit,needles", [
    # graphs section contradicts the rest of the manifest
    (lambda m: m.update(horizon=12), ["graphs.sampler.inputs.noise", "[-1, 12, 10]"]),
    (lambda m: m.update(n_obs_steps=3), ["graphs.sampler.inputs.features", "[-1, 3, 32]"]),
    (lambda m: m["state"][2].update(dim=2), ["graphs.encoder.inputs.state", "[-1, 11]"]),
    (lambda m: m["cameras"][1].update(name="wrist"), ["graphs.encoder.inputs", "image_wrist"]),
    (lambda m: m["model"].update(feature_dim=64), ["graphs.encoder.outputs.features", "[-1, 64]"]),
    (lambda m: m["model"].update(attention_hw=[5, 5]), ["attention_agentview", "attention_hw"]),
    (lambda m: m.update(n_action_steps=17), ["n_action_steps", "horizon"]),
    (lambda m: m["graphs"]["encoder"]["outputs"].pop("attention_agentview"), ["attention", "every camera"]),
])
def test_inconsistent_manifest_is_refused(bundle, edit, needles):
    p = bundle()
    m = read_json(p)
    edit(m)
    write_manifest(p, m)
    refused(p, *needles)


def test_graph_disagreeing_with_manifest_is_refused(bundle, pristine):
    """The manifest is self-consistent (crop 76) but the graph takes 72x72 crops."""
    p = bundle("small_crop")
    m = read_json(p)
    for cam in m["cameras"]:
        cam["crop_hw"] = [76, 76]
    for name in ("image_agentview", "image_robot0_eye_in_hand"):
        m["graphs"]["encoder"]["inputs"][name] = [-1, 3, 76, 76]
    write_manifest(p, m)
    refused(p, "encoder.onnx", "image_agentview", "[-1, 3, 72, 72]", "[-1, 3, 76, 76]")


def test_graph_with_other_output_names_is_refused(bundle, pristine):
    """Swap in a sampler whose interface is a different model's (another horizon)."""
    p = bundle()
    other = write_test_bundle(p.parent / "other", horizon=8)
    shutil.copy(other.path / "sampler.onnx", p / "sampler.onnx")
    rehash(p)
    refused(p, "sampler.onnx", "noise", "[-1, 8, 10]", "[-1, 16, 10]")


def test_read_manifest_returns_raw_bytes(pristine):
    m, raw = read_manifest(pristine["plain"].path)
    assert json.loads(raw)["name"] == m.name


def test_the_one_manifest_writer_lists_every_file_and_refuses_a_writers_bug(bundle):
    """service.bundle.write_manifest (the exporter's and the synthetic bundles'): it fills
    format, version, created and the hash of every file; a field the loader would refuse
    fails the writer, naming the field, and leaves the manifest as it was."""
    from service.bundle import FORMAT_VERSION
    from service.bundle import write_manifest as write_checked

    path = bundle()
    fields = {k: v for k, v in read_json(path).items() if k not in ("format", "format_version", "files")}
    (path / "notes.txt").write_text("kept with the graphs")
    written = write_checked(path, fields, created="2026-12-24T00:00:00Z")
    assert written.format_version == FORMAT_VERSION and written.created == "2026-12-24T00:00:00Z"
    assert set(written.files) == {"encoder.onnx", "sampler.onnx", "notes.txt"}
    verify_bundle(path)  # hashes match and nothing is unlisted
    before = (path / "manifest.json").read_bytes()
    bad = {**fields, "cameras": [{**fields["cameras"][0], "crop_hw": [90, 90]}, *fields["cameras"][1:]]}
    with pytest.raises(BundleError, match="cameras.0"):
        write_checked(path, bad)
    assert (path / "manifest.json").read_bytes() == before
    assert [p.name for p in path.parent.iterdir() if "partial" in p.name] == []
