"""Saving and loading controllers and value functions without pickle.

An artifact is one safetensors file (:mod:`sdeoc_torch.safetensors_io`): the tensors ``t0, t1, ...`` (constructor
tensors and the module's state_dict, CPU, contiguous) and, in the safetensors metadata, the strings::

    {"format": "sdeoc_torch.artifact", "version": "2",
     "spec": "<JSON text>"}     # kind, class names + constructor arguments (recursively), user metadata

Reading one parses JSON and copies bytes: nothing in the file can run code. The classes to rebuild come from an
allow-list (``sdeoc_torch`` submodules named in :data:`ALLOWED_PACKAGES`, plus classes a program registers with
:func:`register_artifact_class`); an import path stored in the file is never imported unless it is on that list.
The library's own classes are checked once more after loading: a state tensor holding NaN or inf is refused.

Version 0.1 wrote the same dict with ``torch.save`` (``.pt``, format version 1). The loaders still read those,
with ``torch.load(weights_only=True)`` (whose restricted unpickler only builds tensors and containers) and a
:class:`DeprecationWarning`; a file named ``.safetensors`` is only ever read as safetensors.

How constructor arguments are found when saving, in order:

1. the module's own ``artifact_config() -> dict`` (a hook a class may define);
2. an extractor registered with :func:`register_artifact_class` (``to_config=``);
3. the ``__init__`` signature, each argument read from the attribute of the same name
   (or ``_name``). Tensors and nested modules are allowed anywhere in the arguments.

After rebuilding, the saved ``state_dict`` is loaded with ``strict=True``, so parameters and
buffers are restored exactly even when a class stores them transformed (e.g. softplus widths).
``save_*(..., example_input=x)`` reloads the file and checks the outputs agree, so a class that
cannot be rebuilt faithfully fails at save time, not at deployment.
"""

from __future__ import annotations

import importlib
import inspect
import json
import math
import os
import sys
import warnings
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .errors import ArtifactError, ValidationError
from .safetensors_io import read_safetensors, sniff_safetensors, write_safetensors

__all__ = [
    "ALLOWED_PACKAGES",
    "FORMAT",
    "VERSION",
    "LEGACY_VERSION",
    "register_artifact_class",
    "module_to_spec",
    "module_from_spec",
    "save_module",
    "load_module",
    "save_controller",
    "load_controller",
    "save_value",
    "load_value",
    "read_artifact_info",
]

FORMAT = "sdeoc_torch.artifact"
#: the safetensors format written since 0.2; 1 was 0.1's torch.save dict (still read, with a DeprecationWarning)
VERSION = 2
LEGACY_VERSION = 1

#: sdeoc_torch submodules whose nn.Module classes may be rebuilt from a file.
ALLOWED_PACKAGES: tuple[str, ...] = (
    "sdeoc_torch.bases",
    "sdeoc_torch.systems",
    "sdeoc_torch.operators",
    "sdeoc_torch.control",
    "sdeoc_torch.reference",
    "sdeoc_torch.evaluation",
    "sdeoc_torch.artifacts",
    "sdeoc_torch.pipelines",
)

# qualified name -> (class, optional extractor returning the constructor kwargs)
_REGISTRY: dict[str, tuple[type[nn.Module], Callable[[nn.Module], dict[str, Any]] | None]] = {}


def _qualname(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def register_artifact_class(
    cls: type[nn.Module], to_config: Callable[[nn.Module], dict[str, Any]] | None = None
) -> type[nn.Module]:
    """Allow ``cls`` to be saved and rebuilt (usable as a decorator).

    Args:
        cls: an ``nn.Module`` subclass, e.g. a user's own controller class.
        to_config: optional ``module -> dict`` of constructor keyword arguments (JSON values,
            tensors, nested modules); default: read from the ``__init__`` signature.
    """
    if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
        raise ValidationError(f"cls must be an nn.Module subclass, got {cls!r}")
    _REGISTRY[_qualname(cls)] = (cls, to_config)
    return cls


def _is_allowed_name(name: str) -> bool:
    if name in _REGISTRY:
        return True
    mod, _, attr = name.rpartition(".")
    return bool(attr) and attr.isidentifier() and any(mod == p or mod.startswith(p + ".") for p in ALLOWED_PACKAGES)


def _resolve_class(name: str) -> type[nn.Module]:
    """Class for a stored name, only from the allow-list (the name is checked before any import)."""
    if not isinstance(name, str) or not _is_allowed_name(name):
        raise ArtifactError(f"artifact names class {name!r}, which is not on the allow-list of rebuildable classes")
    if name in _REGISTRY:
        return _REGISTRY[name][0]
    mod_name, _, attr = name.rpartition(".")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as e:
        raise ArtifactError(f"artifact class {name!r}: module {mod_name!r} is not available ({e})") from None
    cls = getattr(mod, attr, None)
    if not (isinstance(cls, type) and issubclass(cls, nn.Module)) or cls.__module__ != mod_name:
        raise ArtifactError(f"artifact class {name!r} is not an nn.Module class defined in {mod_name}")
    return cls


# ---------------------------------------------------------------------------------------------
# encoding of constructor arguments
# ---------------------------------------------------------------------------------------------


class _Encoder:
    def __init__(self) -> None:
        self.tensors: dict[str, torch.Tensor] = {}

    def tensor(self, t: torch.Tensor) -> str:
        key = f"t{len(self.tensors)}"
        # detach + cpu + contiguous: the file is device independent; the loader moves it.
        self.tensors[key] = t.detach().to("cpu").contiguous().clone()
        return key

    def value(self, v: Any, where: str) -> Any:
        if isinstance(v, nn.Module):
            return {"__module__": self.module(v, where)}
        if isinstance(v, torch.Tensor):
            return {"__tensor__": self.tensor(v)}
        if isinstance(v, torch.dtype):
            return {"__dtype__": str(v).removeprefix("torch.")}
        if v is None or isinstance(v, (bool, int, str)):
            return v
        if isinstance(v, float):
            if not math.isfinite(v):
                return {"__float__": repr(v)}
            return v
        if isinstance(v, tuple):
            return {"__tuple__": [self.value(x, f"{where}[{i}]") for i, x in enumerate(v)]}
        if isinstance(v, list):
            return [self.value(x, f"{where}[{i}]") for i, x in enumerate(v)]
        if isinstance(v, Mapping):
            out = {}
            for k, x in v.items():
                if not isinstance(k, str) or k.startswith("__"):
                    raise ArtifactError(f"cannot save {where}: dict keys must be plain strings, got {k!r}")
                out[k] = self.value(x, f"{where}.{k}")
            return out
        raise ArtifactError(
            f"cannot save {where}: value of type {type(v).__name__} is not a tensor, module or JSON value"
        )

    def module(self, m: nn.Module, where: str = "module") -> dict[str, Any]:
        cls = type(m)
        name = _qualname(cls)
        if not _is_allowed_name(name):
            raise ArtifactError(
                f"cannot save {where}: class {name} is not allowed; register it with register_artifact_class"
            )
        config = _module_config(m, where)
        args = {k: self.value(v, f"{where}.{k}") for k, v in config.items()}
        state = {k: self.tensor(v) for k, v in m.state_dict().items()}
        return {"class": name, "args": args, "state": state}


def _module_config(m: nn.Module, where: str) -> dict[str, Any]:
    hook = getattr(m, "artifact_config", None)
    if callable(hook):
        hooked = hook()
        if not isinstance(hooked, Mapping):
            raise ArtifactError(f"{where}.artifact_config() must return a dict, got {type(hooked).__name__}")
        return dict(hooked)
    entry = _REGISTRY.get(_qualname(type(m)))
    if entry is not None and entry[1] is not None:
        return dict(entry[1](m))
    sig = inspect.signature(type(m).__init__)
    cfg: dict[str, Any] = {}
    for i, (pname, p) in enumerate(sig.parameters.items()):
        if i == 0:  # self
            continue
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        for attr in (pname, "_" + pname):
            try:
                val = getattr(m, attr)
            except AttributeError:
                continue
            if callable(val) and not isinstance(val, nn.Module):
                continue  # a method of the same name, not the stored argument
            cfg[pname] = val
            break
        else:
            if p.default is inspect.Parameter.empty:
                raise ArtifactError(
                    f"cannot save {where}: constructor argument {pname!r} of {type(m).__name__} is not stored as "
                    f"an attribute; give the class an artifact_config() method or register a to_config extractor"
                )
    return cfg


def module_to_spec(module: nn.Module) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Encode ``module`` as ``(spec, tensors)``: a JSON-able dict and a flat dict of CPU tensors."""
    if not isinstance(module, nn.Module):
        raise ValidationError(f"module must be an nn.Module, got {type(module).__name__}")
    enc = _Encoder()
    spec = enc.module(module)
    return spec, enc.tensors


class _Decoder:
    def __init__(self, tensors: Mapping[str, torch.Tensor], device: torch.device | str | None) -> None:
        self.tensors = tensors
        self.device = device

    def tensor(self, key: Any) -> torch.Tensor:
        if not isinstance(key, str) or key not in self.tensors:
            raise ArtifactError(f"artifact refers to a missing tensor {key!r}")
        t = self.tensors[key]
        if not isinstance(t, torch.Tensor):
            raise ArtifactError(f"artifact entry {key!r} is not a tensor")
        return t.to(self.device) if self.device is not None else t.clone()

    def value(self, v: Any) -> Any:
        if isinstance(v, dict):
            if "__module__" in v:
                return self.module(v["__module__"])
            if "__tensor__" in v:
                return self.tensor(v["__tensor__"])
            if "__dtype__" in v:
                dt = getattr(torch, str(v["__dtype__"]), None)
                if not isinstance(dt, torch.dtype):
                    raise ArtifactError(f"artifact has an unknown dtype {v['__dtype__']!r}")
                return dt
            if "__float__" in v:
                return float(v["__float__"])
            if "__tuple__" in v:
                return tuple(self.value(x) for x in v["__tuple__"])
            return {k: self.value(x) for k, x in v.items()}
        if isinstance(v, list):
            return [self.value(x) for x in v]
        return v

    def module(self, spec: Any) -> nn.Module:
        if not isinstance(spec, dict) or not {"class", "args", "state"} <= spec.keys():
            raise ArtifactError("artifact module spec is malformed (needs class, args, state)")
        cls = _resolve_class(spec["class"])
        if not isinstance(spec["args"], dict) or not isinstance(spec["state"], dict):
            raise ArtifactError(f"artifact spec of {spec['class']} is malformed")
        kwargs = {k: self.value(v) for k, v in spec["args"].items()}
        try:
            m = cls(**kwargs)
        except Exception as e:
            raise ArtifactError(f"could not rebuild {spec['class']} from the artifact: {type(e).__name__}: {e}") from e
        state = {k: self.tensor(key) for k, key in spec["state"].items()}
        try:
            m.load_state_dict(state, strict=True)
        except Exception as e:
            raise ArtifactError(f"state of {spec['class']} does not fit the rebuilt module: {e}") from e
        return m


def module_from_spec(
    spec: Mapping[str, Any], tensors: Mapping[str, torch.Tensor], device: torch.device | str | None = None
) -> nn.Module:
    """Rebuild a module encoded by :func:`module_to_spec` (allow-listed classes only)."""
    return _Decoder(tensors, device).module(dict(spec))


# ---------------------------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------------------------


def save_module(
    module: nn.Module,
    path: str | os.PathLike,
    kind: str = "module",
    metadata: Mapping[str, Any] | None = None,
    example_input: torch.Tensor | None = None,
    rtol: float = 1e-10,
    atol: float = 1e-12,
) -> Path:
    """Save ``module`` to ``path`` as safetensors (no pickle). Returns the path.

    Args:
        module: an allow-listed ``nn.Module``.
        path: output file (``.safetensors`` by convention); parent folders are created; written atomically.
        kind: a label stored in the file ("controller", "value", ...), checked by the typed loaders.
        metadata: JSON-able extra information (system name, n, m, config excerpt, metrics).
        example_input: optional states ``(B, n)``; when given, the file is reloaded and the outputs
            compared (``rtol``, ``atol``), raising :class:`ArtifactError` on disagreement.
    """
    spec, tensors = module_to_spec(module)
    meta = dict(metadata or {})
    try:
        spec_text = json.dumps({"kind": kind, "module": spec, "metadata": meta}, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ArtifactError(f"metadata is not JSON-serialisable: {e}") from None
    path = write_safetensors(path, tensors, {"format": FORMAT, "version": str(VERSION), "spec": spec_text})
    if example_input is not None:
        _check_round_trip(module, load_module(path, kind=kind), example_input, rtol, atol)
    return path


def _check_round_trip(module: nn.Module, again: nn.Module, x: torch.Tensor, rtol: float, atol: float) -> None:
    p: torch.Tensor | None = next(iter(module.parameters()), None)
    if p is None:
        p = next(iter(module.buffers()), None)
    dev = p.device if p is not None else x.device
    with torch.no_grad():
        a = module(x.to(dev))
        b = again.to(dev)(x.to(dev))
    if a.shape != b.shape or not torch.allclose(a, b, rtol=rtol, atol=atol, equal_nan=True):
        raise ArtifactError(
            f"{type(module).__name__} does not round-trip through the artifact (max diff "
            f"{(a - b).abs().max().item() if a.shape == b.shape else 'shape ' + str(tuple(b.shape))}); "
            f"give it an artifact_config() method"
        )


def _parse_spec(path: Path, text: Any) -> dict[str, Any]:
    if not isinstance(text, str):
        raise ArtifactError(f"{path} is malformed (no spec)")
    try:
        spec = json.loads(text)
    except json.JSONDecodeError as e:
        raise ArtifactError(f"{path} has a corrupt spec: {e}") from None
    if not isinstance(spec, dict) or "module" not in spec:
        raise ArtifactError(f"{path} has a malformed spec")
    return spec


def _caller_stacklevel() -> int:
    """The ``stacklevel`` of the first frame outside this module, so the warning names the user's line (and shows
    by default when that line is in ``__main__``)."""
    level, frame = 1, sys._getframe(1)
    while frame.f_code.co_filename == __file__ and frame.f_back is not None:
        level, frame = level + 1, frame.f_back
    return level


def _read_legacy_payload(path: Path) -> dict[str, Any]:
    """A 0.1 artifact: a ``torch.save`` dict read by the restricted unpickler (``weights_only=True``)."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile, AttributeError, ImportError) as e:
        raise ArtifactError(f"{path} is not a readable sdeoc_torch artifact (corrupt, truncated or unsafe): {e}") from e
    except Exception as e:
        raise ArtifactError(f"{path} was refused by the safe loader: {type(e).__name__}: {e}") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ArtifactError(f"{path} is not an sdeoc_torch artifact (format tag missing)")
    if payload.get("version") != LEGACY_VERSION:
        raise ArtifactError(f"{path} has artifact version {payload.get('version')!r}; this library reads "
                            f"{VERSION} (safetensors) and {LEGACY_VERSION} (torch.save, deprecated)")
    if not isinstance(payload.get("tensors"), dict):
        raise ArtifactError(f"{path} is malformed (spec/tensors)")
    spec = _parse_spec(path, payload.get("spec"))
    warnings.warn(f"{path} is a version 0.1 (torch.save) artifact; reading it is deprecated: save it again "
                  f"(save_controller(load_controller(path), 'controller.safetensors'))", DeprecationWarning,
                  stacklevel=_caller_stacklevel())
    return {"spec": spec, "tensors": payload["tensors"]}


def _read_payload(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    if not sniff_safetensors(path):
        if path.suffix == ".pt2":  # the exported program of a run folder, not an artifact
            raise ArtifactError(f"{path} is a torch.export program (export_controller), not a safetensors artifact: "
                                f"run it with torch.export.load(path).module(), or load controller.safetensors")
        return _read_legacy_payload(path)
    tensors, meta = read_safetensors(path)
    if meta.get("format") != FORMAT:
        raise ArtifactError(f"{path} is a safetensors file but not an sdeoc_torch artifact (format tag "
                            f"{meta.get('format')!r})")
    if meta.get("version") != str(VERSION):
        raise ArtifactError(f"{path} has artifact version {meta.get('version')!r}; this library reads {VERSION}")
    return {"spec": _parse_spec(path, meta.get("spec")), "tensors": tensors}


def read_artifact_info(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON part of an artifact (kind, module spec, metadata) without rebuilding anything."""
    return _read_payload(path)["spec"]


def _check_library_state(m: nn.Module, path: Path) -> None:
    """The library's classes check their tensors when constructed; a file's state_dict replaces them afterwards,
    so it is checked here once (the forward, and its unchecked() fast path, rely on it)."""
    for sub_name, sub in m.named_modules():
        if not type(sub).__module__.startswith("sdeoc_torch."):
            continue
        for name, t in list(sub.named_parameters(recurse=False)) + list(sub.named_buffers(recurse=False)):
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                where = f"{sub_name}.{name}" if sub_name else name
                raise ArtifactError(f"{path}: {type(sub).__name__} state {where!r} holds NaN or inf")


def load_module(
    path: str | os.PathLike, kind: str | None = None, device: torch.device | str | None = None
) -> nn.Module:
    """Rebuild a module saved by :func:`save_module`; ``kind`` (if given) must match. Returned in eval mode.

    Raises:
        ArtifactError (naming the file): missing, corrupt, truncated or foreign file, a class off the allow-list,
            a state that does not fit or holds NaN/inf, the wrong kind, or (0.1 files) a pickle that would run
            code (refused by ``torch.load(weights_only=True)``).
    """
    payload = _read_payload(path)
    spec = payload["spec"]
    if kind is not None and spec.get("kind") != kind:
        raise ArtifactError(f"{path} holds a {spec.get('kind')!r}, expected a {kind!r}")
    try:
        m = module_from_spec(spec["module"], payload["tensors"], device=device)
    except ArtifactError as e:
        raise ArtifactError(f"{path}: {e}") from e
    _check_library_state(m, Path(path))
    m.eval()
    m.artifact_metadata = spec.get("metadata", {})
    return m


def save_controller(
    controller: nn.Module,
    path: str | os.PathLike,
    metadata: Mapping[str, Any] | None = None,
    example_input: torch.Tensor | None = None,
) -> Path:
    """Save a feedback law ``u = k(x)`` (an allow-listed module mapping ``(B, n) -> (B, m)``) as safetensors."""
    return save_module(controller, path, kind="controller", metadata=metadata, example_input=example_input)


def load_controller(path: str | os.PathLike, device: torch.device | str | None = None) -> nn.Module:
    """Load a controller saved by :func:`save_controller`: an ``nn.Module`` mapping ``(B, n) -> (B, m)``.

    Reads safetensors files, and 0.1 ``.pt`` files with a :class:`DeprecationWarning`.

    Raises:
        ArtifactError: as :func:`load_module`, or the file holds something other than a controller.
    """
    return load_module(path, kind="controller", device=device)


def save_value(
    value: nn.Module,
    path: str | os.PathLike,
    metadata: Mapping[str, Any] | None = None,
    example_input: torch.Tensor | None = None,
) -> Path:
    """Save a value function ``V(x)`` (an allow-listed module mapping ``(B, n) -> (B,)``) as safetensors."""
    return save_module(value, path, kind="value", metadata=metadata, example_input=example_input)


def load_value(path: str | os.PathLike, device: torch.device | str | None = None) -> nn.Module:
    """Load a value function saved by :func:`save_value`: ``(B, n) -> (B,)`` (0.1 ``.pt`` files with a
    :class:`DeprecationWarning`)."""
    return load_module(path, kind="value", device=device)
