"""Export without the library: torch.export programs (.pt2) run in a process where sdeoc_torch cannot be imported,
ONNX models run by onnxruntime, and the fast path (unchecked()) they are traced from."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
import torch

import sdeoc_torch as sc
from sdeoc_torch.control import BlendedController, DensityController, LocalDensity, PolynomialPolicy
from sdeoc_torch.control.lqr import LinearFeedback
from sdeoc_torch.errors import ArtifactError, ValidationError
from sdeoc_torch.export import INFO_FILE, export_controller, state_dim
from sdeoc_torch.kpi_basis import KPIDictionary
from sdeoc_torch.systems import DuffingPF, ScalarPF

F64 = torch.float64
BATCHES = (1, 7, 4096)
# one call per state costs a program call each (about a millisecond): B = 1 runs on the first states only, B = 7 and
# B = 4096 on all 1e4
ROWS_AT_B1 = 500


def _density_law(system, num: int, seed: int) -> DensityController:
    """A density-ratio law on an RBF grid over 1.5 x the system's box: positive v, signed W (the shape of a P-F
    solution; the export is under test here, not the program)."""
    g = torch.Generator().manual_seed(seed)
    box = (1.5 * system.box).tolist()
    basis = sc.GaussianRBF.grid(box, num)
    v = torch.rand(basis.K, generator=g, dtype=F64) + 0.05
    W = torch.randn(basis.K, system.m, generator=g, dtype=F64)
    return DensityController(basis, v, W)


def _scattered_law(system) -> DensityController:
    g = torch.Generator().manual_seed(4)
    basis = sc.GaussianRBF.random((1.5 * system.box).tolist(), 60, 0.5, generator=g)
    return DensityController(basis, torch.rand(60, generator=g, dtype=F64) + 0.05,
                             torch.randn(60, system.m, generator=g, dtype=F64))


def _controllers() -> dict[str, tuple[torch.nn.Module, object]]:
    """One controller of every exportable library class, with its system (for the state domain D)."""
    duff, scalar = DuffingPF(), ScalarPF()
    dc = _density_law(duff, 11, 0)
    lqr = sc.lqr_of_linearization(duff)
    blend = BlendedController(dc, lqr, LocalDensity.from_radius(lqr.P, 0.5))
    mono = sc.Monomials(2, degree=(1, 4))
    poly = PolynomialPolicy(mono, torch.randn(mono.K, 1, generator=torch.Generator().manual_seed(1), dtype=F64))
    stacked = KPIDictionary().build(duff)  # KPI's default law: monomials stacked with RBFs
    dictionary_law = PolynomialPolicy(stacked, 0.1 * torch.randn(stacked.K, 1, dtype=F64,
                                                                 generator=torch.Generator().manual_seed(3)))
    return {
        "DensityController": (dc, duff),
        "BlendedController": (blend, duff),
        "BlendedController_scalar": (BlendedController(_density_law(scalar, 41, 2), sc.lqr_of_linearization(scalar),
                                                       LocalDensity.from_radius(torch.ones(1, 1, dtype=F64), 0.5)),
                                     scalar),
        "DensityController_random_centres": (_scattered_law(duff), duff),  # the (B, K) path, not the grid one
        "PolynomialPolicy": (poly, duff),
        "PolynomialPolicy_dictionary": (dictionary_law, duff),
        "LinearFeedback": (lqr, duff),
    }


def _states(system, count: int = 10_000, seed: int = 0) -> torch.Tensor:
    """``count`` states uniform in 1.5 x D (D scaled about its centre), plus the origin (rho_L = inf there)."""
    box = system.box.to(F64)
    mid, half = box.mean(dim=1), 0.75 * (box[:, 1] - box[:, 0])
    u = torch.rand(count, system.n, generator=torch.Generator().manual_seed(seed), dtype=F64)
    x = mid + (2 * u - 1) * half
    x[0] = 0.0
    return x


def _within_tolerance(got: torch.Tensor, ref: torch.Tensor) -> bool:
    return got.shape == ref.shape and bool(((got - ref).abs() <= 1e-12 * ref.abs().clamp(min=1.0)).all())


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Every controller exported once as .pt2, with 1e4 states in 1.5 x D and the library's (validated) outputs."""
    root = tmp_path_factory.mktemp("export")
    out = {}
    for name, (ctrl, system) in _controllers().items():
        x = _states(system)
        with torch.no_grad():
            u = ctrl(x)
        path = export_controller(ctrl, root / f"{name}.pt2", metadata={"system": system.name})
        out[name] = (ctrl, path, x, u)
    return root, out


_ISOLATED = textwrap.dedent(
    """
    import importlib.util, json, sys
    sys.path[:0] = [SITE]  # torch's folder only: no .pth file runs, so the editable sdeoc_torch install is not seen
    result = {"sdeoc_torch_spec": str(importlib.util.find_spec("sdeoc_torch"))}
    try:
        import sdeoc_torch  # noqa: F401
        result["import_sdeoc_torch"] = "succeeded"
    except ImportError as e:
        result["import_sdeoc_torch"] = "ImportError: " + str(e)
    import torch
    data = torch.load("cases.pt", weights_only=True)
    for name, x in data.items():
        prog = torch.export.load(name + ".pt2").module()
        outs = {}
        for B in BATCHES:
            rows = x[:ROWS_AT_B1] if B == 1 else x
            outs[str(B)] = torch.cat([prog(rows[i:i + B]) for i in range(0, rows.shape[0], B)])
        torch.save(outs, name + ".out.pt")
    result["modules"] = sorted(m for m in sys.modules if m.split(".")[0] == "sdeoc_torch")
    print(json.dumps(result))
    """
)


def test_pt2_runs_where_sdeoc_torch_cannot_be_imported(exported):
    """A fresh interpreter that cannot import sdeoc_torch runs every program on 1e4 states in 1.5 x D in batches of
    1, 7 and 4096; the outputs equal the library's validated forward to 1e-12 max(1, |u|)."""
    root, cases = exported
    torch.save({name: x for name, (_, _, x, _) in cases.items()}, root / "cases.pt")
    site = str(Path(torch.__file__).resolve().parents[1])
    code = f"SITE = {site!r}\nBATCHES = {BATCHES!r}\nROWS_AT_B1 = {ROWS_AT_B1}\n" + _ISOLATED
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    # -I: no user site, no PYTHONPATH, no script folder on sys.path; -S: no site-packages (.pth files) at all
    proc = subprocess.run([sys.executable, "-I", "-S", "-c", code], cwd=root, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["sdeoc_torch_spec"] == "None" and result["import_sdeoc_torch"].startswith("ImportError")
    assert result["modules"] == []
    for name, (_, _, _, u) in cases.items():
        outs = torch.load(root / f"{name}.out.pt", weights_only=True)
        for B in BATCHES:
            got, ref = outs[str(B)], (u[:ROWS_AT_B1] if B == 1 else u)
            assert got.dtype == F64 and got.shape == ref.shape, (name, B)
            assert _within_tolerance(got, ref), (name, B, float((got - ref).abs().max()))


def test_pt2_in_process_agrees_and_records_its_contract(exported):
    _, cases = exported
    for name, (ctrl, path, x, u) in cases.items():
        prog = torch.export.load(path).module()
        for B in BATCHES:
            assert _within_tolerance(prog(x[:B]), u[:B]), (name, B)
        with zipfile.ZipFile(path) as z:
            info_name = next(n for n in z.namelist() if n.endswith(INFO_FILE))
            info = json.loads(z.read(info_name))
        assert info["n"] == x.shape[1] and info["m"] == u.shape[1] and info["dtype"] == "float64"
        assert info["class"] == f"{type(ctrl).__module__}.{type(ctrl).__qualname__}"
        assert info["metadata"]["system"] in ("duffing_pf", "scalar_pf")


@pytest.mark.skipif(importlib.util.find_spec("onnxscript") is None or importlib.util.find_spec("onnx") is None,
                    reason="the optional [onnx] extra (onnx, onnxscript) is not installed")
@pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None,
                    reason="onnxruntime (in the [onnx] extra) is not installed: nothing to run the model with")
def test_onnx_export_agrees_under_onnxruntime(tmp_path):
    import onnxruntime

    for name, (ctrl, system) in _controllers().items():
        path = export_controller(ctrl, tmp_path / f"{name}.onnx", format="onnx")
        sess = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        assert [i.name for i in sess.get_inputs()] == ["x"]
        x = _states(system, 4096 + 7 + 1, seed=3)
        with torch.no_grad():
            u = ctrl(x)
        start = 0
        for B in BATCHES:
            got = torch.from_numpy(sess.run(None, {"x": x[start:start + B].numpy()})[0])
            assert _within_tolerance(got, u[start:start + B]), (name, B, float((got - u[start:start + B]).abs().max()))
            start += B


def test_a_program_is_not_an_artifact(exported):
    _, cases = exported
    _, path, _, _ = cases["LinearFeedback"]
    with pytest.raises(ArtifactError, match=r"torch\.export program"):
        sc.load_controller(path)


def test_export_refusals(tmp_path):
    ctrl = LinearFeedback(torch.tensor([[1.0, 2.0]], dtype=F64))
    with pytest.raises(ValidationError, match="format"):
        export_controller(ctrl, tmp_path / "c.x", format="tflite")
    with pytest.raises(ValidationError, match="n"):
        export_controller(torch.nn.Identity(), tmp_path / "i.pt2")

    class _Branchy(torch.nn.Module):
        def forward(self, x):
            return x[:, :1] if bool(x.sum() > 0) else -x[:, :1]  # a data-dependent branch cannot be traced

    with pytest.raises(ArtifactError, match="cannot trace"):
        export_controller(_Branchy(), tmp_path / "b.pt2", n=2)
    assert not (tmp_path / "b.pt2").exists()


def test_state_dim_of_the_library_controllers():
    for name, (ctrl, system) in _controllers().items():
        assert state_dim(ctrl) == system.n, name


# ---------------------------------------------------------------------------------------------- the fast path
def test_unchecked_same_outputs_shared_tensors_original_still_checks():
    for name, (ctrl, system) in _controllers().items():
        fast = ctrl.unchecked()
        x = _states(system, 500, seed=4)
        torch.testing.assert_close(fast(x), ctrl(x), rtol=0, atol=0, msg=name)
        assert all(a is b for a, b in zip(ctrl.parameters(), fast.parameters(), strict=True))
        assert all(a is b for a, b in zip(ctrl.buffers(), fast.buffers(), strict=True))
        assert ctrl.checks_inputs and not fast.checks_inputs
        bad = x[:3].clone()
        bad[1, 0] = float("nan")
        if not isinstance(ctrl, LinearFeedback):  # u = -Kx never checked finiteness (no host read)
            with pytest.raises(ValidationError, match="NaN"):
                ctrl(bad)
        out = fast(bad)  # no check, no error: the NaN row's control is unspecified, the others are exact
        assert out.shape == (3, 1)
        torch.testing.assert_close(out[[0, 2]], ctrl(x[[0, 2]]), rtol=0, atol=0)


def test_unchecked_traces_whole_under_torch_compile():
    # fullgraph=True raises on any graph break, so a host read (bool(), .item()) in the forward would fail here
    for name, (ctrl, system) in _controllers().items():
        compiled = torch.compile(ctrl.unchecked(), backend="eager", fullgraph=True, dynamic=True)
        x = _states(system, 300, seed=5)
        torch.testing.assert_close(compiled(x), ctrl(x), rtol=1e-13, atol=1e-13, msg=name)


def test_unchecked_shares_training_updates():
    ctrl, _ = _controllers()["LinearFeedback"]
    fast = ctrl.unchecked()
    with torch.no_grad():
        ctrl.K.mul_(2.0)
    x = torch.tensor([[1.0, -1.0]], dtype=F64)
    torch.testing.assert_close(fast(x), ctrl(x), rtol=0, atol=0)
