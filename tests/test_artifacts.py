"""Artifacts: safetensors save/load of controllers and value functions (no pickle), the 0.1 .pt reader kept for
old files, and refusal of corrupt, foreign and code-running files, each named in the error."""

from __future__ import annotations

import json
import math
import pickle
import warnings
import zipfile

import pytest
import torch
from torch import nn

from sdeoc_torch.artifacts import (
    load_controller,
    load_module,
    load_value,
    module_to_spec,
    read_artifact_info,
    register_artifact_class,
    save_controller,
    save_module,
    save_value,
)
from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.errors import ArtifactError
from sdeoc_torch.operators.generators import TransferGenerators
from sdeoc_torch.safetensors_io import read_safetensors, write_safetensors


class _Affine(nn.Module):
    """u = W x + b, with W a parameter and a nested child; constructor arguments stored as attributes."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, scale: float = 1.0, name: str = "aff") -> None:
        super().__init__()
        self.weight = nn.Parameter(weight.clone())
        self.register_buffer("bias", bias.clone())
        self.scale = scale
        self.name = name

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.scale * (x @ self.weight.T + self.bias)


class _Sat(nn.Module):
    """Nested module: saturates an inner controller; `inner` is a constructor argument."""

    def __init__(self, inner: nn.Module, limit: float) -> None:
        super().__init__()
        self.inner = inner
        self.limit = limit

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.inner(x).clamp(-self.limit, self.limit)


class _Hidden(nn.Module):
    """A constructor argument that is not kept as an attribute: saving must refuse, not guess."""

    def __init__(self, k: float) -> None:
        super().__init__()
        self.register_buffer("kk", torch.tensor(k))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.kk * x


register_artifact_class(_Affine)
register_artifact_class(_Sat)
register_artifact_class(_Hidden)


class _Boom:
    """Unpickling this runs code that creates a marker file (the attack load_controller must refuse)."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def _ctrl() -> _Sat:
    g = torch.Generator().manual_seed(3)
    w = torch.randn(2, 3, generator=g, dtype=torch.float64)
    b = torch.randn(2, generator=g, dtype=torch.float64)
    return _Sat(_Affine(w, b, scale=0.5), limit=0.7)


def test_roundtrip_nested_module_exact(tmp_path):
    c = _ctrl()
    x = torch.randn(50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    p = save_controller(c, tmp_path / "c.safetensors", metadata={"n": 3, "m": 2}, example_input=x)
    c2 = load_controller(p)
    assert isinstance(c2, _Sat) and isinstance(c2.inner, _Affine)
    assert c2.limit == 0.7 and c2.inner.scale == 0.5
    # exact equality to an independent closed form: clamp(0.5 (W x + b))
    w, b = c.inner.weight.detach(), c.inner.bias
    expect = (0.5 * (x @ w.T + b)).clamp(-0.7, 0.7)
    torch.testing.assert_close(c2(x), expect, rtol=0, atol=0)
    assert c2(x).shape == (50, 2)
    assert read_artifact_info(p)["metadata"] == {"n": 3, "m": 2}
    assert c2.artifact_metadata == {"n": 3, "m": 2}


def test_state_dict_overrides_constructor_values(tmp_path):
    """Trained parameters (changed after construction) are what gets restored."""
    c = _ctrl()
    with torch.no_grad():
        c.inner.weight.add_(1.25)
    c2 = load_controller(save_controller(c, tmp_path / "c.safetensors"))
    torch.testing.assert_close(c2.inner.weight, c.inner.weight, rtol=0, atol=0)


def test_kind_is_checked(tmp_path):
    v = _Affine(torch.eye(1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
    p = save_value(v, tmp_path / "v.safetensors")
    assert isinstance(load_value(p), _Affine)
    with pytest.raises(ArtifactError, match="expected a 'controller'"):
        load_controller(p)


def test_unstored_constructor_argument_refused(tmp_path):
    with pytest.raises(ArtifactError, match="'k'"):
        save_module(_Hidden(2.0), tmp_path / "h.safetensors")


def test_unregistered_class_refused_at_save(tmp_path):
    with pytest.raises(ArtifactError, match="not allowed"):
        save_controller(nn.Linear(2, 1), tmp_path / "l.safetensors")


def _write_0_1_artifact(module: nn.Module, path, kind: str = "controller", metadata=None) -> None:
    """The writer of version 0.1 (a torch.save dict; kept here only, to test that old files still load)."""
    spec, tensors = module_to_spec(module)
    text = json.dumps({"kind": kind, "module": spec, "metadata": dict(metadata or {})})
    torch.save({"format": "sdeoc_torch.artifact", "version": 1, "spec": text, "tensors": tensors}, path)


def _write_artifact_parts(path, spec: dict, tensors: dict, override: dict | None = None) -> None:
    """A safetensors artifact written by hand (to forge bad ones); ``override`` replaces metadata entries."""
    head = {"format": "sdeoc_torch.artifact", "version": "2", "spec": json.dumps(spec), **(override or {})}
    write_safetensors(path, tensors, head)


def test_file_is_safetensors_with_the_spec_in_its_metadata(tmp_path):
    c = _ctrl()
    p = save_controller(c, tmp_path / "c.safetensors", metadata={"system": "toy"})
    data = p.read_bytes()
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])  # the layout of the format, read without the library
    meta = header["__metadata__"]
    assert meta["format"] == "sdeoc_torch.artifact" and meta["version"] == "2"
    spec = json.loads(meta["spec"])
    assert spec["kind"] == "controller" and spec["metadata"] == {"system": "toy"}
    assert spec["module"]["class"].endswith("_Sat")
    assert {k for k in header if k != "__metadata__"} == {f"t{i}" for i in range(len(header) - 1)}
    assert not data.startswith(b"PK") and b"\x80\x02" not in data[:2]  # not a torch zip, not a pickle


def test_reference_safetensors_package_reads_and_writes_the_same_files(tmp_path):
    st = pytest.importorskip("safetensors.torch", reason="the optional [safetensors] extra is not installed")
    from safetensors import safe_open

    c = _ctrl()
    p = save_controller(c, tmp_path / "c.safetensors")
    tensors = st.load_file(str(p))
    ours, meta = read_safetensors(p)
    assert tensors.keys() == ours.keys() and all(torch.equal(tensors[k], ours[k]) for k in ours)
    with safe_open(str(p), "pt") as f:
        assert f.metadata() == meta
    # and the other way: a file the reference writer made (its own ordering and padding) loads here
    again = tmp_path / "ref.safetensors"
    st.save_file(tensors, str(again), metadata=meta)
    x = torch.randn(9, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(load_controller(again)(x), c(x), rtol=0, atol=0)
    odd = {"b": torch.tensor([True, False]), "i": torch.arange(4, dtype=torch.int32), "e": torch.zeros(0, 3),
           "h": torch.ones(2, dtype=torch.bfloat16), "s": torch.tensor(3.5, dtype=torch.float64)}
    st.save_file(odd, str(tmp_path / "odd.safetensors"))
    back, _ = read_safetensors(tmp_path / "odd.safetensors")
    assert all(back[k].dtype == v.dtype and torch.equal(back[k], v) for k, v in odd.items())


def test_version_0_1_file_loads_with_a_deprecation_warning(tmp_path):
    c = _ctrl()
    old = tmp_path / "controller.pt"
    _write_0_1_artifact(c, old, metadata={"n": 3})
    x = torch.randn(5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
    with pytest.warns(DeprecationWarning, match="0.1"):
        back = load_controller(old)
    torch.testing.assert_close(back(x), c(x), rtol=0, atol=0)
    assert back.artifact_metadata == {"n": 3}
    with pytest.warns(DeprecationWarning):
        assert read_artifact_info(old)["kind"] == "controller"
    # value functions too, and re-saving gives the new format
    v = _Affine(torch.eye(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
    _write_0_1_artifact(v, tmp_path / "value.pt", kind="value")
    with pytest.warns(DeprecationWarning):
        vb = load_value(tmp_path / "value.pt")
    new = save_value(vb, tmp_path / "value.safetensors")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new file reads without any warning
        assert isinstance(load_value(new), _Affine)


def test_pickle_payload_that_runs_code_is_refused(tmp_path):
    marker = tmp_path / "marker.txt"
    evil = tmp_path / "evil.pt"
    # sanity: plain pickle.loads of this payload WOULD create the marker (so the test can fail)
    probe = tmp_path / "probe.txt"
    pickle.loads(pickle.dumps(_Boom(str(probe))))
    assert probe.exists()
    # the attack inside a genuine torch.save zip container, and as a raw legacy pickle (the 0.1 reader refuses)
    torch.save({"format": "sdeoc_torch.artifact", "version": 1, "spec": "{}", "x": _Boom(str(marker))}, evil)
    with pytest.raises(ArtifactError, match=r"evil\.pt"):
        load_controller(evil)
    assert not marker.exists()
    raw = tmp_path / "raw.pt"
    raw.write_bytes(pickle.dumps(_Boom(str(marker)), protocol=2))
    with pytest.raises(ArtifactError, match=r"raw\.pt"):
        load_controller(raw)
    assert not marker.exists()
    # renamed .safetensors: never unpickled at all, not even by the restricted unpickler
    for src in (evil, raw):
        renamed = tmp_path / f"{src.stem}.safetensors"
        renamed.write_bytes(src.read_bytes())
        with pytest.raises(ArtifactError, match=rf"{src.stem}\.safetensors is not a safetensors file"):
            load_controller(renamed)
    assert not marker.exists()
    # and a genuine 0.1 artifact renamed .safetensors is refused the same way (the name promises no pickle)
    _write_0_1_artifact(_ctrl(), tmp_path / "old.safetensors")
    with pytest.raises(ArtifactError, match="never unpickled"):
        load_controller(tmp_path / "old.safetensors")


def test_spec_naming_foreign_class_is_refused_without_import(tmp_path):
    """A well-formed file whose spec names os.system (or any class off the allow-list) is refused."""
    spec = {"kind": "controller", "module": {"class": "os.system", "args": {"command": "touch x"}, "state": {}}}
    p = tmp_path / "foreign.safetensors"
    _write_artifact_parts(p, spec, {})
    with pytest.raises(ArtifactError, match=r"foreign\.safetensors.*allow-list"):
        load_controller(p)
    spec["module"]["class"] = "sdeoc_torch.errors.ArtifactError"  # in the package but not a rebuildable module
    _write_artifact_parts(p, spec, {})
    with pytest.raises(ArtifactError, match=r"foreign\.safetensors"):
        load_controller(p)
    spec["module"]["class"] = "sdeoc_torch.control.NoSuchController"
    _write_artifact_parts(p, spec, {})
    with pytest.raises(ArtifactError, match=r"foreign\.safetensors"):
        load_controller(p)
    # the same through the 0.1 reader
    old = tmp_path / "foreign.pt"
    torch.save({"format": "sdeoc_torch.artifact", "version": 1, "spec": json.dumps(spec), "tensors": {}}, old)
    with pytest.raises(ArtifactError, match=r"foreign\.pt"), pytest.warns(DeprecationWarning):
        load_controller(old)


def test_wrong_metadata_is_refused_naming_the_file(tmp_path):
    c = _ctrl()
    spec, tensors = module_to_spec(c)
    full = {"kind": "controller", "module": spec, "metadata": {}}
    cases = {
        "no_tag.safetensors": lambda p: write_safetensors(p, tensors, {"spec": json.dumps(full)}),
        "other_tag.safetensors": lambda p: write_safetensors(p, tensors, {"format": "x", "spec": json.dumps(full)}),
        "version.safetensors": lambda p: write_safetensors(p, tensors, {"format": "sdeoc_torch.artifact",
                                                                        "version": "9", "spec": json.dumps(full)}),
        "bad_json.safetensors": lambda p: _write_artifact_parts(p, {}, tensors, {"spec": "{not json"}),
        "no_module.safetensors": lambda p: _write_artifact_parts(p, {"kind": "controller"}, tensors),
        "missing_tensor.safetensors": lambda p: _write_artifact_parts(p, full, {}),
        "plain_tensors.safetensors": lambda p: write_safetensors(p, tensors),
    }
    for name, make in cases.items():
        make(tmp_path / name)
        with pytest.raises(ArtifactError, match=name.replace(".", r"\.")):
            load_controller(tmp_path / name)


def test_nan_state_of_a_library_class_is_refused(tmp_path):
    from sdeoc_torch.control.lqr import LinearFeedback

    spec, tensors = module_to_spec(LinearFeedback(torch.tensor([[1.0, 2.0]], dtype=torch.float64)))
    key = spec["state"]["K"]
    tensors[key] = torch.tensor([[float("nan"), 2.0]], dtype=torch.float64)
    _write_artifact_parts(tmp_path / "nan.safetensors", {"kind": "controller", "module": spec, "metadata": {}},
                          tensors)
    with pytest.raises(ArtifactError, match=r"nan\.safetensors.*LinearFeedback state 'K' holds NaN"):
        load_controller(tmp_path / "nan.safetensors")


def test_truncated_corrupt_and_foreign_files(tmp_path):
    p = save_controller(_ctrl(), tmp_path / "c.safetensors")
    data = p.read_bytes()
    for k, size in enumerate((0, 5, 8, 40, len(data) // 2, len(data) - 1)):
        cut = tmp_path / f"cut{k}.safetensors"
        cut.write_bytes(data[:size])
        with pytest.raises(ArtifactError, match=f"cut{k}"):
            load_controller(cut)
    flipped = bytearray(data)
    for i in range(16, 80):  # inside the JSON header
        flipped[i] ^= 0xFF
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(ArtifactError, match="bad"):
        load_controller(bad)
    longer = tmp_path / "longer.safetensors"
    longer.write_bytes(data + b"\0" * 8)
    with pytest.raises(ArtifactError, match="after the last tensor"):
        load_controller(longer)
    text = tmp_path / "t.safetensors"
    text.write_text("hello")
    with pytest.raises(ArtifactError, match=r"t\.safetensors"):
        load_controller(text)
    with pytest.raises(ArtifactError, match="does not exist"):
        load_controller(tmp_path / "missing.safetensors")
    with pytest.raises(ArtifactError, match="not a file"):
        load_controller(tmp_path)
    # 0.1-style names: a plain state dict from somewhere else, a zip that is not a torch file, text
    foreign = tmp_path / "sd.pt"
    torch.save({"weight": torch.zeros(3)}, foreign)
    with pytest.raises(ArtifactError, match="format"):
        load_controller(foreign)
    z = tmp_path / "z.pt"
    with zipfile.ZipFile(z, "w") as f:
        f.writestr("a.txt", "x")
    with pytest.raises(ArtifactError, match=r"z\.pt"):
        load_controller(z)
    (tmp_path / "t.pt").write_text("hello")
    with pytest.raises(ArtifactError, match=r"t\.pt"):
        load_controller(tmp_path / "t.pt")


def test_hostile_headers_are_refused(tmp_path):
    """Offsets that overlap, leave gaps, run past the end, or a header length of gigabytes."""
    good = {"a": {"dtype": "F64", "shape": [2], "data_offsets": [0, 16]}}
    forged = {
        "overlap": ({**good, "b": {"dtype": "F64", "shape": [1], "data_offsets": [8, 16]}}, 16),
        "gap": ({"a": {"dtype": "F64", "shape": [1], "data_offsets": [8, 16]}}, 16),
        "past_end": (good, 8),
        "size_mismatch": ({"a": {"dtype": "F64", "shape": [3], "data_offsets": [0, 16]}}, 16),
        "dtype": ({"a": {"dtype": "Q7", "shape": [2], "data_offsets": [0, 16]}}, 16),
        "shape": ({"a": {"dtype": "F64", "shape": [-2], "data_offsets": [0, 16]}}, 16),
    }
    for name, (header, nbytes) in forged.items():
        text = json.dumps(header).encode()
        (tmp_path / f"{name}.safetensors").write_bytes(len(text).to_bytes(8, "little") + text + b"\0" * nbytes)
        with pytest.raises(ArtifactError, match=name):
            read_safetensors(tmp_path / f"{name}.safetensors")
    huge = tmp_path / "huge.safetensors"
    huge.write_bytes((10**12).to_bytes(8, "little") + b"{}")
    with pytest.raises(ArtifactError, match="huge"):
        load_controller(huge)


def test_transfer_generators_safetensors_and_0_1_files(tmp_path):
    g = torch.Generator().manual_seed(0)
    basis = GaussianRBF.grid([[-1.0, 1.0]], 4)
    tg = TransferGenerators(M0=torch.randn(4, 4, generator=g, dtype=torch.float64),
                            Mg=torch.randn(1, 4, 4, generator=g, dtype=torch.float64), kind="pf", dt=0.01,
                            estimator="gedmd", basis_spec=basis.spec(), metadata={"cond": float("nan"), "N": 3})
    p = tmp_path / "gens.safetensors"
    tg.save(p)
    assert p.read_bytes()[8:9] == b"{"
    back = TransferGenerators.load(p)
    assert torch.equal(back.M0, tg.M0) and torch.equal(back.Mg, tg.Mg)
    assert back.kind == "pf" and back.dt == 0.01 and back.estimator == "gedmd" and back.metadata["N"] == 3
    assert math.isnan(back.metadata["cond"]) and back.basis().K == 4
    # a 0.1 file (its writer, kept here only)
    meta = {"format": "sdeoc_torch.TransferGenerators", "version": 1, "kind": "pf", "dt": 0.01, "estimator": "edmd",
            "basis_spec": None, "metadata": {}}
    torch.save({"M0": tg.M0, "Mg": tg.Mg, "meta": json.dumps(meta)}, tmp_path / "gens.pt")
    with pytest.warns(DeprecationWarning, match="0.1"):
        old = TransferGenerators.load(tmp_path / "gens.pt")
    assert torch.equal(old.M0, tg.M0) and old.estimator == "edmd"
    # bad files name themselves
    write_safetensors(tmp_path / "other.safetensors", {"M0": tg.M0}, {"format": "nope"})
    with pytest.raises(ArtifactError, match=r"other\.safetensors"):
        TransferGenerators.load(tmp_path / "other.safetensors")
    (tmp_path / "pickle.safetensors").write_bytes((tmp_path / "gens.pt").read_bytes())
    with pytest.raises(ArtifactError, match=r"pickle\.safetensors"):
        TransferGenerators.load(tmp_path / "pickle.safetensors")
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(p.read_bytes()[:-9])
    with pytest.raises(ArtifactError, match=r"cut\.safetensors"):
        TransferGenerators.load(cut)
    write_safetensors(tmp_path / "nometa.safetensors", {"M0": tg.M0, "Mg": tg.Mg},
                      {"format": "sdeoc_torch.TransferGenerators", "version": "2",
                       "meta": json.dumps({"kind": "pf"})})
    with pytest.raises(ArtifactError, match=r"nometa\.safetensors"):
        TransferGenerators.load(tmp_path / "nometa.safetensors")


def test_roundtrip_check_catches_unfaithful_rebuild(tmp_path):
    class _Drift(_Affine):
        def __init__(self, weight, bias, scale=1.0, name="aff"):
            super().__init__(weight, bias, scale, name)
            self.scale = scale * 2  # stored attribute differs from the constructor argument

        def forward(self, x):
            return self.scale * x @ self.weight.T

    register_artifact_class(_Drift)
    m = _Drift(torch.eye(2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ArtifactError, match="round-trip"):
        save_controller(m, tmp_path / "d.safetensors", example_input=torch.ones(3, 2, dtype=torch.float64))


def test_non_finite_and_tuple_arguments(tmp_path):
    c = _Sat(_Affine(torch.eye(1), torch.zeros(1)), limit=math.inf)
    c2 = load_module(save_module(c, tmp_path / "i.safetensors"))
    assert c2.limit == math.inf
    with pytest.raises(ArtifactError, match="JSON"):
        save_module(_ctrl(), tmp_path / "m.safetensors", metadata={"bad": object()})
