"""Logged transition data: one-step pairs ``(x, u) -> y`` from a plant the library neither resets nor chooses inputs
for, as a first-class input beside the designed sampler of :mod:`sdeoc_torch.data`.

A log holds N transitions of one time step ``dt``: the state ``x`` (N, n), the input ``u`` (N, m) applied over the
step and held constant during it, and the state ``y`` (N, n) one step later, optionally with the episode (run) each
row belongs to. Each state has one successor, so a regression on such data estimates the drift and the diffusion of
the generator together (see docs/LOGGED_DATA.md).

File format (``.npz``, read with ``allow_pickle=False``), either

* ``x``, ``u``, ``y``: ``(N, n)``, ``(N, m)``, ``(N, n)``; ``dt``: a scalar; optional ``episode``: ``(N,)`` integers; or
* ``states``: ``(E, T + 1, n)``, ``inputs``: ``(E, T, m)``, ``dt``: trajectories, episode ids = trajectory index
  (a trajectory cut short is padded with NaN and read with ``nonfinite="drop"``).

Every array is numeric; values are held as float64 tensors (the estimators' precision).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from ._validation import as_box, check_int, check_positive
from .errors import SDEOCWarning, ValidationError

__all__ = [
    "WEIGHT_CAP",
    "uniformising_weights",
    "TransitionData",
    "TransitionDataset",
    "LoggedDataWarning",
    "load_transitions",
    "save_transitions",
    "check_enough",
    "check_box",
    "NONFINITE_MODES",
]

NONFINITE_MODES = ("error", "drop")
_OUTSIDE_SHARE = 0.1  # more than this share of states outside the task's box earns a warning


class LoggedDataWarning(SDEOCWarning):
    """Logged data were changed or look unlike the task (rows dropped, states outside the box)."""


def _as_float_array(value: Any, name: str) -> Tensor:
    """A numeric array or tensor as a float64 tensor; object, string and boolean arrays are refused."""
    if isinstance(value, Tensor):
        if value.dtype == torch.bool or value.is_complex():
            raise ValidationError(f"{name} must hold real numbers, got dtype {value.dtype}")
        return value.detach().to(torch.float64)
    a = np.asarray(value)
    if a.dtype.kind not in "fiu":
        raise ValidationError(f"{name} must be a numeric array (float or int), got dtype {a.dtype}")
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))


def _as_episode(value: Any, N: int) -> Tensor | None:
    """Episode ids as int64; floats are accepted when every value is an integer (logs often store ids as floats)."""
    if value is None:
        return None
    a = value.detach().cpu().numpy() if isinstance(value, Tensor) else np.asarray(value)
    if a.dtype.kind == "f" and np.isfinite(a).all() and (a == np.round(a)).all():
        a = a.astype(np.int64)
    if a.dtype.kind not in "iu":
        raise ValidationError(f"episode must hold integer ids (one per row), got dtype {a.dtype}"
                              + (" with non-integer values" if a.dtype.kind == "f" else ""))
    e = torch.from_numpy(a.astype(np.int64))
    if isinstance(value, Tensor):
        e = e.to(value.device)
    if e.dim() != 1 or e.shape[0] != N:
        raise ValidationError(f"episode must have shape ({N},) (one id per row of x), got {tuple(e.shape)}")
    return e


def _first_nonfinite(arrays: dict[str, Tensor]) -> tuple[str, int] | None:
    """The first (array, row) holding NaN or inf, scanning rows in order."""
    bad = None
    for name, t in arrays.items():
        if t.numel() == 0:
            continue
        rows = (~torch.isfinite(t)).reshape(t.shape[0], -1).any(1).nonzero()
        if rows.numel() and (bad is None or int(rows[0]) < bad[1]):
            bad = (name, int(rows[0]))
    return bad


@dataclass(frozen=True, eq=False)  # identity equality: elementwise tensor == has no single truth value
class TransitionData:
    """N logged transitions ``(x, u) -> y`` of one step ``dt``.

    Args:
        x, y: ``(N, n)`` states before and after the step (converted to float64 tensors).
        u: ``(N, m)`` the input held over the step (a ``(N,)`` vector is read as m = 1).
        dt: the step (> 0).
        episode: ``(N,)`` int64 episode ids, or None (then :meth:`split` cuts contiguous blocks of rows).

    Raises ValidationError naming the array on unequal lengths, zero rows, non-numeric arrays, a non-positive
    ``dt``, or NaN/inf (the message gives the first bad row; :func:`load_transitions` can drop such rows instead).
    """

    x: Tensor
    u: Tensor
    y: Tensor
    dt: float
    episode: Tensor | None = None

    def __post_init__(self) -> None:
        x, u, y = (_as_float_array(v, k) for k, v in (("x", self.x), ("u", self.u), ("y", self.y)))
        if u.dim() == 1:
            u = u.unsqueeze(-1)
        for name, t in (("x", x), ("u", u), ("y", y)):
            if t.dim() != 2:
                raise ValidationError(f"{name} must be 2-D (rows = transitions), got shape {tuple(t.shape)}")
        lengths = {"x": x.shape[0], "u": u.shape[0], "y": y.shape[0]}
        if len(set(lengths.values())) > 1:
            raise ValidationError(f"x, u and y must have one row per transition, got lengths {lengths}: "
                                  "cut them to the same transitions")
        if x.shape[0] == 0:
            raise ValidationError("the transition data have zero rows: log at least one transition")
        if y.shape[1] != x.shape[1]:
            raise ValidationError(f"y must have the n = {x.shape[1]} columns of x, got {y.shape[1]}")
        if x.shape[1] == 0 or u.shape[1] == 0:
            raise ValidationError(f"x and u need at least one column, got shapes {tuple(x.shape)}, {tuple(u.shape)}")
        if self.dt is None:
            raise ValidationError("dt is missing: give the time step of the log (a number > 0)")
        dt = check_positive(self.dt, "dt")
        episode = _as_episode(self.episode, x.shape[0])
        bad = _first_nonfinite({"x": x, "u": u, "y": y})
        if bad is not None:
            raise ValidationError(f"{bad[0]} holds NaN or inf in row {bad[1]} (the first such row): remove those "
                                  "rows, or load with nonfinite='drop'")
        for k, v in (("x", x), ("u", u), ("y", y), ("dt", dt), ("episode", episode)):
            object.__setattr__(self, k, v)

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.x.shape[1])

    @property
    def m(self) -> int:
        """Input dimension."""
        return int(self.u.shape[1])

    @property
    def N(self) -> int:
        """Number of transitions."""
        return int(self.x.shape[0])

    def __len__(self) -> int:
        return self.N

    @classmethod
    def from_trajectories(cls, states: Any, inputs: Any, dt: float, *, nonfinite: str = "error") -> TransitionData:
        """Transitions of E trajectories ``states (E, T + 1, n)`` under ``inputs (E, T, m)``; episode ids are the
        trajectory index. Rows are in trajectory order, then time order. ``nonfinite="drop"`` drops transitions
        holding NaN or inf (e.g. the padding of trajectories cut short) with a warning counting them."""
        columns = _flatten_trajectories(_as_float_array(states, "states"), _as_float_array(inputs, "inputs"))
        x, u, y, episode = _drop_nonfinite(columns, nonfinite, "the trajectories")
        return cls(x, u, y, dt, episode)

    def subset(self, rows: Tensor) -> TransitionData:
        """The transitions at ``rows`` (an index or boolean mask tensor), same dt."""
        rows = rows.to(self.x.device)
        ep = None if self.episode is None else self.episode[rows]
        return TransitionData(self.x[rows], self.u[rows], self.y[rows], self.dt, ep)

    def split(self, held_out: float, seed: int) -> tuple[TransitionData, TransitionData]:
        """``(train, held)``: a random share ``held_out`` in (0, 1) of the episodes (whole episodes, at least one
        each side) is held out. Without episode ids the rows are cut into ``min(N, 20)`` contiguous blocks and that
        share of the blocks is held out, since consecutive rows of a log are usually successive, correlated steps.
        The share counts episodes (blocks), not rows. The same ``seed`` gives the same split."""
        held_out = float(held_out)
        if not 0.0 < held_out < 1.0:
            raise ValidationError(f"held_out must be a share in (0, 1), got {held_out!r}")
        if self.episode is None:
            n_groups = min(self.N, 20)
            group = torch.arange(self.N, device=self.x.device) * n_groups // self.N
        else:
            ids, group = torch.unique(self.episode, return_inverse=True)
            n_groups = int(ids.numel())
        if n_groups < 2:
            what = "episode" if self.episode is not None else "row"
            raise ValidationError(f"a split needs at least 2 {what}s, the data have {n_groups}: log more episodes")
        k = min(max(round(held_out * n_groups), 1), n_groups - 1)
        perm = torch.randperm(n_groups, generator=torch.Generator().manual_seed(int(seed)))
        held = torch.zeros(n_groups, dtype=torch.bool)
        held[perm[:k]] = True
        mask = held.to(group.device)[group]
        return self.subset(~mask), self.subset(mask)

    def chunks(self, size: int) -> Iterator[tuple[Tensor, Tensor, Tensor]]:
        """``(x, u, y)`` views of at most ``size`` consecutive rows each, in row order (for streamed sums)."""
        size = check_int(size, "size")
        for start in range(0, self.N, size):
            yield self.x[start:start + size], self.u[start:start + size], self.y[start:start + size]

    def to(self, device: torch.device | str) -> TransitionData:
        """A copy on ``device`` (float64 kept)."""
        ep = None if self.episode is None else self.episode.to(device)
        return TransitionData(self.x.to(device), self.u.to(device), self.y.to(device), self.dt, ep)

    def as_dataset(self) -> TransitionDataset:
        """A ``torch.utils.data.Dataset`` view (no copy): item i is ``(x[i], u[i], y[i])``."""
        return TransitionDataset(self)


class TransitionDataset(Dataset):
    """A :class:`TransitionData` as a ``torch.utils.data.Dataset``: item i is ``(x[i], u[i], y[i])``."""

    def __init__(self, data: TransitionData) -> None:
        if not isinstance(data, TransitionData):
            raise ValidationError(f"data must be a TransitionData, got {type(data).__name__}")
        self.data = data

    def __len__(self) -> int:
        return self.data.N

    def __getitem__(self, i: int) -> tuple[Tensor, Tensor, Tensor]:
        d = self.data
        return d.x[i], d.u[i], d.y[i]


def _flatten_trajectories(states: Tensor, inputs: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    if states.dim() != 3:
        raise ValidationError(f"states must have shape (E, T + 1, n), got {tuple(states.shape)}")
    if inputs.dim() == 2:
        inputs = inputs.unsqueeze(-1)
    if inputs.dim() != 3:
        raise ValidationError(f"inputs must have shape (E, T, m), got {tuple(inputs.shape)}")
    E, T1, n = states.shape
    if inputs.shape[0] != E or inputs.shape[1] != T1 - 1:
        raise ValidationError(f"inputs must have shape (E, T, m) = ({E}, {T1 - 1}, m) for states of shape "
                              f"{tuple(states.shape)} (one input per step), got {tuple(inputs.shape)}")
    if T1 < 2:
        raise ValidationError(f"states must hold at least 2 times per trajectory, got shape {tuple(states.shape)}")
    x = states[:, :-1].reshape(-1, n)
    y = states[:, 1:].reshape(-1, n)
    u = inputs.reshape(-1, inputs.shape[-1])
    episode = torch.arange(E).repeat_interleave(T1 - 1)
    return x, u, y, episode


# ---------------------------------------------------------------------------------------------------------- files
def _read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every array of the file, refusing pickled content (the file must hold numeric arrays)."""
    if not os.path.isfile(path):
        raise ValidationError(f"transition file {os.fspath(path)!r} does not exist")
    if os.path.getsize(path) == 0:
        raise ValidationError(f"transition file {os.fspath(path)!r} is empty: it must hold the arrays x, u, y, dt "
                              "(or states, inputs, dt)")
    numeric = "it must hold numeric arrays only (save with numpy.savez, no object arrays)"
    try:
        f = np.load(path, allow_pickle=False)
        if not isinstance(f, np.lib.npyio.NpzFile):
            raise ValidationError(f"{os.fspath(path)!r} is a single array, not an .npz archive of x, u, y, dt")
        with f:
            return {k: f[k] for k in f.files}
    except ValueError as e:
        if "pickle" in str(e).lower():
            raise ValidationError(f"{os.fspath(path)!r} holds pickled or object data, which is not read: {numeric}"
                                  ) from None
        raise ValidationError(f"{os.fspath(path)!r} is not a readable .npz archive ({e}): {numeric}") from None
    except (OSError, EOFError) as e:
        raise ValidationError(f"{os.fspath(path)!r} is not a readable .npz archive ({e}): {numeric}") from None


def _scalar_dt(arrays: dict[str, np.ndarray], path: str) -> float:
    if "dt" not in arrays:
        raise ValidationError(f"{path!r} has no array 'dt': save the time step of the log as a scalar 'dt' (> 0)")
    dt = arrays["dt"]
    if dt.dtype.kind not in "fiu" or dt.size != 1:
        raise ValidationError(f"dt in {path!r} must be one number > 0, got dtype {dt.dtype}, shape {dt.shape}")
    return check_positive(float(dt.reshape(())), "dt")


def _raw_columns(arrays: dict[str, np.ndarray], path: str) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """x, u, y, episode as tensors, before any finiteness check."""
    if not arrays:
        raise ValidationError(f"{path!r} holds no arrays: it must hold x, u, y, dt (or states, inputs, dt)")
    if {"x", "u", "y"} <= arrays.keys():
        x, u, y = (_as_float_array(arrays[k], k) for k in ("x", "u", "y"))
        if u.dim() == 1:
            u = u.unsqueeze(-1)
        lengths = {k: int(t.shape[0]) if t.dim() else 0 for k, t in (("x", x), ("u", u), ("y", y))}
        if len(set(lengths.values())) > 1:
            raise ValidationError(f"x, u and y in {path!r} must have one row per transition, got lengths {lengths}")
        return x, u, y, _as_episode(arrays.get("episode"), lengths["x"])
    if {"states", "inputs"} <= arrays.keys():
        x, u, y, episode = _flatten_trajectories(_as_float_array(arrays["states"], "states"),
                                                 _as_float_array(arrays["inputs"], "inputs"))
        return x, u, y, episode
    raise ValidationError(f"{path!r} holds the arrays {sorted(arrays)}: it must hold x, u, y, dt (optional "
                          "episode) or states, inputs, dt")


def _drop_nonfinite(columns: tuple[Tensor, Tensor, Tensor, Tensor | None], nonfinite: str,
                    where: str) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """The columns without rows holding NaN or inf (``drop``, with a warning counting them), or an error naming the
    first such row (``error``); ``where`` names the source in messages."""
    if nonfinite not in NONFINITE_MODES:
        raise ValidationError(f"nonfinite must be one of {NONFINITE_MODES}, got {nonfinite!r}")
    x, u, y, episode = columns
    arrays = {"x": x, "u": u, "y": y}
    if any(t.dim() != 2 for t in arrays.values()) or (bad := _first_nonfinite(arrays)) is None:
        return columns  # shapes are refused by TransitionData with the array's name
    if nonfinite == "error":
        raise ValidationError(f"{bad[0]} in {where} holds NaN or inf in row {bad[1]} (the first such row): clean "
                              "the log, or read it with nonfinite='drop' to drop such rows")
    keep = torch.isfinite(x).all(1) & torch.isfinite(u).all(1) & torch.isfinite(y).all(1)
    if not bool(keep.any()):
        raise ValidationError(f"every transition of {where} holds NaN or inf: nothing is left to estimate from")
    warnings.warn(f"dropped {int((~keep).sum())} of {x.shape[0]} transitions of {where} holding NaN or inf",
                  LoggedDataWarning, stacklevel=3)
    return x[keep], u[keep], y[keep], None if episode is None else episode[keep]


def load_transitions(path: str | os.PathLike, *, nonfinite: str = "error", m: int | None = None,
                     box: Any = None) -> TransitionData:
    """Read a log (the module docstring gives the format) as :class:`TransitionData`.

    Args:
        path: an ``.npz`` file of numeric arrays (read with ``allow_pickle=False``; pickled or object content is
            refused).
        nonfinite: ``"error"`` refuses a row holding NaN or inf, naming the array and the first such row;
            ``"drop"`` drops such rows and warns (:class:`LoggedDataWarning`) with their count.
        m: the task's input dimension: an ``u`` with another number of columns is refused.
        box: the task's box ``(n, 2)``: a log of another n is refused, and more than 10% of states ``x`` outside
            the box earns a :class:`LoggedDataWarning` with the share (:func:`check_box`).

    Raises ValidationError naming the array and what to change.
    """
    if nonfinite not in NONFINITE_MODES:
        raise ValidationError(f"nonfinite must be one of {NONFINITE_MODES}, got {nonfinite!r}")
    where = os.fspath(path)
    arrays = _read_npz(path)
    columns = _raw_columns(arrays, where)
    dt = _scalar_dt(arrays, where)
    x, u, y, episode = _drop_nonfinite(columns, nonfinite, repr(where))
    data = TransitionData(x, u, y, dt, episode)
    if m is not None and data.m != check_int(m, "m"):
        raise ValidationError(f"u in {where!r} has {data.m} columns, the task has m = {m} inputs: log one column "
                              "per input (or fix the task's m)")
    if box is not None:
        check_box(data, box)
    return data


def save_transitions(path: str | os.PathLike, data: TransitionData) -> None:
    """Write ``data`` as an ``.npz`` of x, u, y, dt (and episode when present) that :func:`load_transitions`
    reads back. numpy appends ``.npz`` to a path without that suffix."""
    if not isinstance(data, TransitionData):
        raise ValidationError(f"data must be a TransitionData, got {type(data).__name__}")
    arrays = {k: getattr(data, k).cpu().numpy() for k in ("x", "u", "y")}
    arrays["dt"] = np.asarray(data.dt, dtype=np.float64)
    if data.episode is not None:
        arrays["episode"] = data.episode.cpu().numpy()
    np.savez(path, **arrays)


def check_box(data: TransitionData, box: Any, *, max_share: float = _OUTSIDE_SHARE) -> float:
    """The share of states ``x`` outside ``box`` (``(n, 2)``); warns (:class:`LoggedDataWarning`) when it exceeds
    ``max_share``, since the basis and the program live on the box and see little of such a log."""
    b = as_box(box, None, "box")
    if b.shape[0] != data.n:
        raise ValidationError(f"box has {b.shape[0]} rows, the log's states have n = {data.n}: give one "
                              "[low, high] row per state coordinate")
    b = b.to(data.x.device)
    outside = ((data.x < b[:, 0]) | (data.x > b[:, 1])).any(1)
    share = float(outside.double().mean())
    if share > max_share:
        warnings.warn(f"{100 * share:.1f}% of the logged states lie outside the box {b.tolist()} (more than "
                      f"{100 * max_share:.0f}%): widen the box or log states inside it", LoggedDataWarning,
                      stacklevel=2)
    return share


def check_enough(data: TransitionData, K: int, *, minimum: int | None = None) -> int:
    """Return N if the log has enough transitions for a basis of K functions, else raise ValidationError naming
    N and K. The regression on ``[psi(x), u_1 psi(x), ..., u_m psi(x)]`` has ``(m + 1) K`` unknowns per observable,
    so at least that many transitions are needed (``minimum`` overrides the count)."""
    K = check_int(K, "K")
    need = (data.m + 1) * K if minimum is None else check_int(minimum, "minimum")
    if data.N < need:
        raise ValidationError(f"N = {data.N} transitions are too few for a basis of K = {K} functions: the "
                              f"regression needs at least {need} ((m + 1) K with m = {data.m}); log more "
                              "transitions or use a smaller basis")
    return data.N


#: the largest regression weight :func:`uniformising_weights` gives (relative to the median cell's)
WEIGHT_CAP = 20.0


def uniformising_weights(x: Tensor, box: Any, cells: int = 576, cap: float = WEIGHT_CAP) -> Tensor:
    """``(N,)`` regression weights that make the states ``x`` ``(N, n)`` look uniform on ``box`` ``(n, 2)``:
    ``w_i = min(cap, c_med / c(x_i))`` normalised to mean 1, with ``c(x_i)`` the number of states in ``x_i``'s cell of
    a grid of about ``cells`` equal cells on ``box`` (states outside count in the nearest cell) and ``c_med`` the
    median count of the occupied cells.

    Why: a regression on logged states projects in the log's state density, while the P-F generators on density
    coefficients are the duals ``Lam^-1 L' Lam`` under the Lebesgue measure on the basis' box; reweighting the
    regression towards the uniform measure makes the two agree where the log crowds some regions and thins others
    (a stabilising base policy, a pendulum that falls). ``cap`` bounds the variance the rare cells add."""
    x = torch.as_tensor(x, dtype=torch.float64)
    b = torch.as_tensor(box, dtype=torch.float64).to(x.device)
    if x.dim() != 2 or b.shape != (x.shape[1], 2) or not bool((b[:, 1] > b[:, 0]).all()):
        raise ValidationError(f"x must be (N, n) and box (n, 2) with low < high, got {tuple(x.shape)} and "
                              f"{tuple(b.shape)}")
    n = x.shape[1]
    per_dim = max(2, round(float(cells) ** (1.0 / n)))
    idx = ((x - b[:, 0]) / (b[:, 1] - b[:, 0]) * per_dim).floor().clamp(0, per_dim - 1).long()
    flat = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
    for d in range(n):
        flat = flat * per_dim + idx[:, d]
    per_cell = torch.bincount(flat, minlength=per_dim**n).to(torch.float64)
    w = (per_cell[per_cell > 0].median() / per_cell[flat]).clamp(max=float(cap))
    return w / w.mean()

