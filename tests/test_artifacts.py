"""Artifacts: pickle-free save/load of controllers, refusal of corrupt, foreign and code-running files."""

from __future__ import annotations

import json
import math
import pickle
import zipfile

import pytest
import torch
from torch import nn

from sdeoc_torch.artifacts import (
    load_controller,
    load_module,
    load_value,
    read_artifact_info,
    register_artifact_class,
    save_controller,
    save_module,
    save_value,
)
from sdeoc_torch.errors import ArtifactError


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
    p = save_controller(c, tmp_path / "c.pt", metadata={"n": 3, "m": 2}, example_input=x)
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
    c2 = load_controller(save_controller(c, tmp_path / "c.pt"))
    torch.testing.assert_close(c2.inner.weight, c.inner.weight, rtol=0, atol=0)


def test_kind_is_checked(tmp_path):
    p = save_value(_Affine(torch.eye(1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)), tmp_path / "v.pt")
    assert isinstance(load_value(p), _Affine)
    with pytest.raises(ArtifactError, match="expected a 'controller'"):
        load_controller(p)


def test_unstored_constructor_argument_refused(tmp_path):
    with pytest.raises(ArtifactError, match="'k'"):
        save_module(_Hidden(2.0), tmp_path / "h.pt")


def test_unregistered_class_refused_at_save(tmp_path):
    with pytest.raises(ArtifactError, match="not allowed"):
        save_controller(nn.Linear(2, 1), tmp_path / "l.pt")


def test_pickle_payload_that_runs_code_is_refused(tmp_path):
    marker = tmp_path / "marker.txt"
    evil = tmp_path / "evil.pt"
    # sanity: plain pickle.loads of this payload WOULD create the marker (so the test can fail)
    probe = tmp_path / "probe.txt"
    pickle.loads(pickle.dumps(_Boom(str(probe))))
    assert probe.exists()
    # the attack inside a genuine torch.save zip container, and as a raw legacy pickle
    torch.save({"format": "sdeoc_torch.artifact", "version": 1, "spec": "{}", "x": _Boom(str(marker))}, evil)
    with pytest.raises(ArtifactError):
        load_controller(evil)
    assert not marker.exists()
    raw = tmp_path / "raw.pt"
    raw.write_bytes(pickle.dumps(_Boom(str(marker)), protocol=2))
    with pytest.raises(ArtifactError):
        load_controller(raw)
    assert not marker.exists()


def test_spec_naming_foreign_class_is_refused_without_import(tmp_path):
    """A well-formed file whose spec names os.system (or any class off the allow-list) is refused."""
    spec = {"kind": "controller", "module": {"class": "os.system", "args": {"command": "touch x"}, "state": {}}}
    p = tmp_path / "foreign.pt"
    torch.save({"format": "sdeoc_torch.artifact", "version": 1, "spec": json.dumps(spec), "tensors": {}}, p)
    with pytest.raises(ArtifactError, match="allow-list"):
        load_controller(p)
    spec["module"]["class"] = "sdeoc_torch.errors.ArtifactError"  # in the package but not a rebuildable module
    torch.save({"format": "sdeoc_torch.artifact", "version": 1, "spec": json.dumps(spec), "tensors": {}}, p)
    with pytest.raises(ArtifactError):
        load_controller(p)


def test_truncated_corrupt_and_foreign_files(tmp_path):
    p = save_controller(_ctrl(), tmp_path / "c.pt")
    data = p.read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ArtifactError):
        load_controller(cut)
    flipped = bytearray(data)
    for i in range(len(flipped) // 3, len(flipped) // 3 + 64):
        flipped[i] ^= 0xFF
    bad = tmp_path / "bad.pt"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(ArtifactError):
        load_controller(bad)
    text = tmp_path / "t.pt"
    text.write_text("hello")
    with pytest.raises(ArtifactError):
        load_controller(text)
    foreign = tmp_path / "sd.pt"
    torch.save({"weight": torch.zeros(3)}, foreign)  # a plain state dict from somewhere else
    with pytest.raises(ArtifactError, match="format"):
        load_controller(foreign)
    with pytest.raises(ArtifactError, match="does not exist"):
        load_controller(tmp_path / "missing.pt")
    # a zip that is not a torch file
    z = tmp_path / "z.pt"
    with zipfile.ZipFile(z, "w") as f:
        f.writestr("a.txt", "x")
    with pytest.raises(ArtifactError):
        load_controller(z)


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
        save_controller(m, tmp_path / "d.pt", example_input=torch.ones(3, 2, dtype=torch.float64))


def test_non_finite_and_tuple_arguments(tmp_path):
    c = _Sat(_Affine(torch.eye(1), torch.zeros(1)), limit=math.inf)
    c2 = load_module(save_module(c, tmp_path / "i.pt"))
    assert c2.limit == math.inf
    with pytest.raises(ArtifactError, match="JSON"):
        save_module(_ctrl(), tmp_path / "m.pt", metadata={"bad": object()})
