"""The safetensors file format, read and written with torch alone (no pickle, no extra dependency).

A file is ``u64 little-endian N | N bytes of JSON header | data``. The header maps each tensor name to
``{"dtype", "shape", "data_offsets": [begin, end]}`` (offsets into the data, which the tensors tile without gaps or
overlap) and may hold ``"__metadata__"``, a ``{str: str}`` map. Files written here are read by the reference
``safetensors`` package and the other way round (``tests/test_artifacts.py`` checks both directions when the
optional ``[safetensors]`` extra is installed).

Reading parses JSON and copies bytes: nothing in a file can run code. Every malformed file is refused with an
:class:`~sdeoc_torch.errors.ArtifactError` that names it.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Mapping
from pathlib import Path

import torch

from .errors import ArtifactError

__all__ = ["SAFETENSORS_DTYPES", "is_safetensors_bytes", "sniff_safetensors", "read_safetensors", "write_safetensors"]

#: safetensors dtype names of the torch dtypes this module stores
SAFETENSORS_DTYPES: dict[torch.dtype, str] = {
    torch.float64: "F64",
    torch.float32: "F32",
    torch.float16: "F16",
    torch.bfloat16: "BF16",
    torch.int64: "I64",
    torch.int32: "I32",
    torch.int16: "I16",
    torch.int8: "I8",
    torch.uint8: "U8",
    torch.bool: "BOOL",
}
_FROM_NAME = {v: k for k, v in SAFETENSORS_DTYPES.items()}

# the reference implementation refuses larger headers; so do we (a hostile length must not allocate gigabytes)
_MAX_HEADER = 100_000_000


def _raw_bytes(t: torch.Tensor) -> bytes:
    flat = t.detach().to("cpu").contiguous().reshape(-1)
    if flat.numel() == 0:
        return b""
    if flat.dtype == torch.bool:
        flat = flat.to(torch.uint8)  # one byte per element, as safetensors stores BOOL
    return flat.view(torch.uint8).numpy().tobytes()


def write_safetensors(path: str | os.PathLike, tensors: Mapping[str, torch.Tensor],
                      metadata: Mapping[str, str] | None = None) -> Path:
    """Write ``tensors`` (CPU copies, any device in) and the string map ``metadata`` to ``path`` atomically.

    The file appears under its final name only when complete (written to ``path.tmp``, then renamed), so a crash
    never leaves a half-written file there. Returns the path.

    Raises:
        ArtifactError: a tensor of a dtype safetensors does not store (complex, ...), a name that is not a string
            or is ``"__metadata__"``, or metadata that is not ``{str: str}``.
    """
    if sys.byteorder != "little":  # safetensors is little-endian; torch tensors are in native order
        raise ArtifactError("writing safetensors needs a little-endian machine")
    meta = dict(metadata or {})
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items()):
        raise ArtifactError("safetensors metadata must map strings to strings")
    header: dict[str, object] = {"__metadata__": meta} if meta else {}
    chunks: list[bytes] = []
    offset = 0
    for name, t in tensors.items():
        if not isinstance(name, str) or name == "__metadata__":
            raise ArtifactError(f"tensor name {name!r} is not allowed in a safetensors file")
        if not isinstance(t, torch.Tensor) or t.dtype not in SAFETENSORS_DTYPES:
            kind = t.dtype if isinstance(t, torch.Tensor) else type(t).__name__
            raise ArtifactError(f"cannot store {name!r} ({kind}) in a safetensors file")
        data = _raw_bytes(t)
        header[name] = {"dtype": SAFETENSORS_DTYPES[t.dtype], "shape": list(t.shape),
                        "data_offsets": [offset, offset + len(data)]}
        chunks.append(data)
        offset += len(data)
    text = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 8)  # the data start 8-byte aligned, as the reference writer pads them
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(len(text).to_bytes(8, "little"))
        f.write(text)
        for data in chunks:
            f.write(data)
    os.replace(tmp, path)
    return path


def is_safetensors_bytes(head: bytes) -> bool:
    """True when ``head`` (the first 9 or more bytes of a file) starts like a safetensors file: a plausible header
    length followed by ``{``. A torch zip (``PK``) or a pickle (``\\x80``) never does."""
    if len(head) < 9:
        return False
    n = int.from_bytes(head[:8], "little")
    return 2 <= n <= _MAX_HEADER and head[8:9] == b"{"


def sniff_safetensors(path: str | os.PathLike) -> bool:
    """True when the file at ``path`` is laid out as safetensors, False when it may be a 0.1 ``torch.save`` file.

    Raises:
        ArtifactError (naming the file): it does not exist or is not a file; or its name ends in ``.safetensors``
            but its content does not start like one (e.g. a pickle renamed): such a file is never unpickled.
    """
    p = Path(path)
    if not p.is_file():
        raise ArtifactError(f"{str(p)!r} does not exist or is not a file")
    with open(p, "rb") as f:
        head = f.read(9)
    if is_safetensors_bytes(head):
        return True
    if p.suffix == ".safetensors":
        looks = "a torch.save zip" if head[:2] == b"PK" else "a pickle" if head[:1] == b"\x80" else "something else"
        raise ArtifactError(f"{p} is not a safetensors file (it starts like {looks}; a .safetensors file is never "
                            f"unpickled)")
    return False


def _tensor_entry(name: str, entry: object, where: str) -> tuple[torch.dtype, list[int], int, int]:
    if not isinstance(entry, dict) or not {"dtype", "shape", "data_offsets"} <= entry.keys():
        raise ArtifactError(f"{where}: header entry {name!r} is malformed (needs dtype, shape, data_offsets)")
    dtype = _FROM_NAME.get(entry["dtype"]) if isinstance(entry["dtype"], str) else None
    if dtype is None:
        raise ArtifactError(f"{where}: tensor {name!r} has an unsupported dtype {entry['dtype']!r}")
    shape, offs = entry["shape"], entry["data_offsets"]
    if not (isinstance(shape, list) and all(type(s) is int and s >= 0 for s in shape)):
        raise ArtifactError(f"{where}: tensor {name!r} has a malformed shape {shape!r}")
    if not (isinstance(offs, list) and len(offs) == 2 and all(type(o) is int and o >= 0 for o in offs)):
        raise ArtifactError(f"{where}: tensor {name!r} has malformed data_offsets {offs!r}")
    begin, end = offs
    numel = 1
    for s in shape:
        numel *= s
    itemsize = torch.empty((), dtype=dtype).element_size()
    if end - begin != numel * itemsize:
        raise ArtifactError(f"{where}: tensor {name!r} of shape {shape} {entry['dtype']} needs "
                            f"{numel * itemsize} bytes, its offsets give {end - begin}")
    return dtype, shape, begin, end


def read_safetensors(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """``(tensors, metadata)`` of a safetensors file: CPU tensors (own memory) and the ``__metadata__`` map.

    Raises:
        ArtifactError (naming the file): missing, a directory, empty, truncated, a header that is not JSON or
            not of the format, an unsupported dtype, offsets that overlap, leave gaps or run past the end.
    """
    p = Path(path)
    if not p.is_file():
        raise ArtifactError(f"{str(p)!r} does not exist or is not a file")
    data = p.read_bytes()
    where = str(p)
    if len(data) < 8:
        raise ArtifactError(f"{where} is not a safetensors file (empty or truncated: {len(data)} bytes)")
    n = int.from_bytes(data[:8], "little")
    if n > _MAX_HEADER or 8 + n > len(data):
        raise ArtifactError(f"{where} is not a safetensors file, or is truncated (header length {n}, file size "
                            f"{len(data)} bytes)")
    try:
        header = json.loads(data[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{where} is not a safetensors file (header is not JSON: {e})") from None
    if not isinstance(header, dict):
        raise ArtifactError(f"{where} is not a safetensors file (header is not a JSON object)")
    meta = header.pop("__metadata__", {})
    if not isinstance(meta, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items()):
        raise ArtifactError(f"{where}: __metadata__ must map strings to strings")
    body = memoryview(data)[8 + n:]
    entries = sorted(((_tensor_entry(k, v, where), k) for k, v in header.items()), key=lambda e: e[0][2:])
    tensors: dict[str, torch.Tensor] = {}
    expected = 0
    for (dtype, shape, begin, end), name in entries:
        if begin != expected:
            raise ArtifactError(f"{where}: tensor {name!r} starts at byte {begin}, expected {expected} (the data "
                                f"overlap or leave a gap)")
        if end > len(body):
            raise ArtifactError(f"{where} is truncated: tensor {name!r} ends at byte {end} of {len(body)}")
        expected = end
        if begin == end:
            tensors[name] = torch.empty(shape, dtype=dtype)
            continue
        raw = torch.frombuffer(bytearray(body[begin:end]), dtype=torch.uint8)
        t = raw.view(torch.uint8 if dtype == torch.bool else dtype).reshape(shape)
        tensors[name] = t.to(torch.bool) if dtype == torch.bool else t
    if expected != len(body):
        raise ArtifactError(f"{where}: {len(body) - expected} bytes after the last tensor (not a safetensors file "
                            f"this library wrote, or corrupt)")
    return tensors, meta
