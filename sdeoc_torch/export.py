"""Exporting a controller as a program that runs without sdeoc_torch: ``torch.export`` (``.pt2``) or ONNX.

The program maps float64 states ``(B, n)`` to controls ``(B, m)`` for any batch size ``B >= 1``. It is traced from
the controller's :meth:`~sdeoc_torch.unchecked.CheckedModule.unchecked` copy (no per-call validation, so no host
synchronisation and nothing data dependent to trace), its tensors stored as constants::

    prog = torch.export.load("controller.pt2").module()     # torch alone: sdeoc_torch need not be installed
    u = prog(x)                                              # x: float64 (B, n)

ONNX (``format="onnx"``) needs the optional ``[onnx]`` extra (onnx, onnxscript; onnxruntime for the check):
``onnxruntime.InferenceSession(path).run(None, {"x": x_numpy})``. Either way the program's input contract is the
unchecked forward's: finite float64 states (a NaN or inf state gives an unspecified control, not an error).
"""

from __future__ import annotations

import copy
import importlib.util
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .errors import ArtifactError, ValidationError
from .unchecked import unchecked

__all__ = ["EXPORT_FORMATS", "export_controller", "state_dim"]

#: what :func:`export_controller` writes: a torch.export archive or an ONNX model
EXPORT_FORMATS = ("pt2", "onnx")

#: name of the JSON record (class, n, m, user metadata) stored inside a ``.pt2`` archive
INFO_FILE = "sdeoc_torch.json"

# the agreement an export must reach with the library's forward (relative to max(1, |u|))
_CHECK_TOL = 1e-12


def state_dim(controller: nn.Module) -> int | None:
    """The state dimension ``n`` of a library controller (its ``n``, its basis's, its system's, its gain's
    columns, or its pieces'), or None when it cannot be told."""
    n = getattr(controller, "n", None)
    if isinstance(n, int) and not isinstance(n, bool):
        return n
    for attr in ("basis", "system", "global_controller", "local_controller", "local_density", "inner", "fallback",
                 "weight"):
        sub = getattr(controller, attr, None)
        if sub is not None and sub is not controller:
            found = state_dim(sub)
            if found is not None:
                return found
    for attr in ("K", "P"):
        t = getattr(controller, attr, None)
        if isinstance(t, Tensor) and t.dim() == 2:
            return int(t.shape[1])
    return None


def _program(controller: nn.Module) -> nn.Module:
    """A private copy to trace: unchecked, on the CPU, in eval mode, no gradients (its tensors become the program's
    constants; the caller's module is left as it was). The program runs on the CPU; move the loaded module to run
    it elsewhere."""
    prog = copy.deepcopy(unchecked(controller)).to("cpu")
    prog.requires_grad_(False)
    return prog.eval()


def _probe(n: int, batch: int) -> Tensor:
    # fixed states of unit scale: the trace does not depend on the values, the check compares on them
    g = torch.Generator().manual_seed(0)
    return torch.randn(batch, n, generator=g, dtype=torch.float64)


def _trace(prog: nn.Module, x: Tensor) -> torch.export.ExportedProgram:
    batch = torch.export.Dim("batch", min=1)
    try:
        return torch.export.export(prog, (x,), dynamic_shapes=({0: batch},))
    except Exception as e:
        raise ArtifactError(f"torch.export cannot trace {type(prog).__name__}: {type(e).__name__}: {e}") from e


def _write_pt2(ep: torch.export.ExportedProgram, path: Path, info: Mapping[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp.pt2")  # torch.export.save warns about names not ending in .pt2
    torch.export.save(ep, tmp, extra_files={INFO_FILE: json.dumps(dict(info))})
    os.replace(tmp, path)  # atomic: never a half-written program under the final name


def _write_onnx(ep: torch.export.ExportedProgram, path: Path) -> Any:
    missing = [m for m in ("onnx", "onnxscript") if importlib.util.find_spec(m) is None]
    if missing:
        raise ArtifactError(f"format='onnx' needs {', '.join(missing)}: pip install 'sdeoc_torch[onnx]'")
    tmp = path.with_name(path.name + ".tmp")
    try:
        onnx_program = torch.onnx.export(ep, f=str(tmp), dynamo=True, external_data=False, verbose=False,
                                         input_names=["x"], output_names=["u"])
    except Exception as e:
        raise ArtifactError(f"ONNX export of the traced controller failed: {type(e).__name__}: {e}") from e
    os.replace(tmp, path)
    return onnx_program


def _agree(reference: Tensor, got: Any, where: str) -> None:
    got = torch.as_tensor(got, dtype=torch.float64)
    if got.shape != reference.shape:
        raise ArtifactError(f"{where}: the exported program gives shape {tuple(got.shape)}, the controller "
                            f"{tuple(reference.shape)}")
    tol = _CHECK_TOL * reference.abs().clamp(min=1.0)
    if not bool(((got - reference).abs() <= tol).all()):
        raise ArtifactError(f"{where}: the exported program disagrees with the controller (max |du| "
                            f"{float((got - reference).abs().max()):.3g})")


def _check(path: Path, fmt: str, controller: nn.Module, states: Tensor) -> None:
    """Reload what was written and compare it with the controller's own (validated) forward."""
    with torch.no_grad():
        ref = controller(states).to(torch.float64)
    if fmt == "pt2":
        prog = torch.export.load(path).module()
        with torch.no_grad():
            _agree(ref, prog(states), str(path))
        return
    if importlib.util.find_spec("onnxruntime") is None:
        return  # documented: without onnxruntime the ONNX file is written unchecked
    # optional dependency (the [onnx] extra): imported only to check an ONNX export
    import onnxruntime

    sess = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    _agree(ref, sess.run(None, {sess.get_inputs()[0].name: states.numpy()})[0], str(path))


def export_controller(
    controller: nn.Module,
    path: str | os.PathLike,
    format: str = "pt2",
    *,
    n: int | None = None,
    metadata: Mapping[str, Any] | None = None,
    example_input: Tensor | None = None,
    check: bool = True,
) -> Path:
    """Write ``controller`` as a program that maps float64 ``(B, n)`` to ``(B, m)``, for any ``B >= 1``,
    without sdeoc_torch. Returns the path.

    Args:
        controller: a feedback law ``(B, n) -> (B, m)``: any library controller (its
            :meth:`~sdeoc_torch.unchecked.CheckedModule.unchecked` copy is traced), or a module ``torch.export``
            can trace.
        path: output file (``.pt2`` or ``.onnx`` by convention); parent folders are created; written atomically.
        format: ``"pt2"`` (``torch.export.save``; load with ``torch.export.load(path).module()``) or ``"onnx"``
            (the ``[onnx]`` extra; input ``"x"``, output ``"u"``).
        n: the state dimension, when :func:`state_dim` cannot tell it.
        metadata: JSON-able information stored with a ``.pt2`` program (in its ``sdeoc_torch.json`` record).
        example_input: float64 ``(B, n)`` states for the check (default: 7 fixed unit-scale states).
        check: reload the file and require ``max |du| <= 1e-12 max(1, |u|)`` against ``controller(states)``
            (for ONNX only when onnxruntime is installed).

    Raises:
        ValidationError: unknown ``format``, no ``n``, or the controller does not map ``(B, n)`` to ``(B, m)``.
        ArtifactError: the controller cannot be traced or translated, or the written program disagrees with it.
    """
    if format not in EXPORT_FORMATS:
        raise ValidationError(f"format must be one of {EXPORT_FORMATS}, got {format!r}")
    if not isinstance(controller, nn.Module):
        raise ValidationError(f"controller must be an nn.Module, got {type(controller).__name__}")
    dim = n if n is not None else state_dim(controller)
    if not isinstance(dim, int) or isinstance(dim, bool) or dim < 1:
        raise ValidationError(f"n: cannot tell the state dimension of {type(controller).__name__}; pass n=")
    prog = _program(controller)
    x = _probe(dim, 8)  # a trace batch above 1: torch.export specialises sizes 0 and 1
    with torch.no_grad():
        u = prog(x)
    if not isinstance(u, Tensor) or u.dim() != 2 or u.shape[0] != x.shape[0]:
        shape = tuple(u.shape) if isinstance(u, Tensor) else type(u).__name__
        raise ValidationError(f"controller must map (B, {dim}) to (B, m), got {shape} for B = {x.shape[0]}")
    info = {"class": f"{type(controller).__module__}.{type(controller).__qualname__}", "n": dim,
            "m": int(u.shape[1]), "dtype": "float64", "metadata": dict(metadata or {})}
    try:
        json.dumps(info, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValidationError(f"metadata must be JSON-serialisable: {e}") from None
    ep = _trace(prog, x)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    if format == "pt2":
        _write_pt2(ep, out, info)
    else:
        _write_onnx(ep, out)
    if check:
        states = _probe(dim, 7) if example_input is None else example_input.to(torch.float64)
        _check(out, format, controller, states)
    return out
