"""Matplotlib figures for controllers, value functions, densities, trajectories and convergence.

Figures are built with the object-oriented API on the Agg canvas (``matplotlib.figure.Figure``), so
importing this module never touches pyplot's global state or a display, and nothing here imports
TensorBoard. :func:`figure_to_array` renders a figure to an RGBA array for any logger;
:func:`save_figure` writes a PNG.

Functions passed in are callables on states ``(B, n)`` (float64) returning ``(B, m)`` (a feedback
law; ``(B,)`` is accepted for scalar functions) -- an ``nn.Module`` works as is.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ._validation import as_box
from .errors import ValidationError

__all__ = [
    "figure_to_array",
    "save_figure",
    "plot_policy",
    "plot_value",
    "plot_value_iterations",
    "plot_density",
    "plot_trajectories",
    "plot_history",
]

_Fn = Callable[[torch.Tensor], torch.Tensor]
_STYLES = ("-", "--", "-.", ":")


def _new_figure(ncols: int = 1, nrows: int = 1, width: float = 5.2, height: float = 3.8) -> Figure:
    fig = Figure(figsize=(width * ncols, height * nrows), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_to_array(fig: Figure) -> np.ndarray:
    """Render ``fig`` to an ``(H, W, 4)`` uint8 RGBA array."""
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba()).copy()


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Write ``fig`` as a PNG at ``path`` (parent folders created). Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, format="png")
    return path


def _eval(fn: _Fn, x: torch.Tensor, column: int | None) -> np.ndarray:
    with torch.no_grad():
        y = fn(x)
    y = torch.as_tensor(y).detach().to("cpu", torch.float64)
    if y.dim() == 2:
        if column is None:
            if y.shape[1] != 1:
                raise ValidationError(f"function returned shape {tuple(y.shape)}; pick an output with input_index")
            column = 0
        y = y[:, column]
    if y.dim() != 1 or y.shape[0] != x.shape[0]:
        raise ValidationError(f"function returned shape {tuple(y.shape)} for {x.shape[0]} states")
    return y.numpy()


def _device_of(fn: _Fn) -> torch.device:
    if isinstance(fn, torch.nn.Module):
        for t in (*fn.parameters(), *fn.buffers()):
            return t.device
    return torch.device("cpu")


def _grid_1d(box: torch.Tensor, num: int) -> torch.Tensor:
    return torch.linspace(float(box[0, 0]), float(box[0, 1]), num, dtype=torch.float64)[:, None]


def _grid_2d(
    box: torch.Tensor, num: int, dims: tuple[int, int], slice_at: Sequence[float] | None
) -> tuple[np.ndarray, np.ndarray, torch.Tensor]:
    n = box.shape[0]
    a = np.linspace(float(box[dims[0], 0]), float(box[dims[0], 1]), num)
    b = np.linspace(float(box[dims[1], 0]), float(box[dims[1], 1]), num)
    A, B = np.meshgrid(a, b, indexing="xy")
    base = np.zeros(n) if slice_at is None else np.asarray(slice_at, dtype=np.float64)
    if base.shape != (n,):
        raise ValidationError(f"slice_at must have {n} entries, got {base.shape}")
    X = np.tile(base, (A.size, 1))
    X[:, dims[0]] = A.ravel()
    X[:, dims[1]] = B.ravel()
    return A, B, torch.from_numpy(X)


def _slice_note(n: int, dims: tuple[int, int], slice_at: Sequence[float] | None, names: Sequence[str]) -> str:
    if n <= 2:
        return ""
    base = [0.0] * n if slice_at is None else list(slice_at)
    rest = [f"{names[i]} = {base[i]:g}" for i in range(n) if i not in dims]
    return " (slice " + ", ".join(rest) + ")"


def _names(n: int, state_names: Sequence[str] | None) -> list[str]:
    if state_names is not None:
        if len(state_names) != n:
            raise ValidationError(f"state_names must have {n} entries, got {len(state_names)}")
        return list(state_names)
    return ["x"] if n == 1 else [f"x{i + 1}" for i in range(n)]


def _scalar_field_panels(
    fns: Mapping[str, _Fn],
    box: torch.Tensor,
    num: int,
    column: int | None,
    title: str,
    zlabel: str,
    dims: tuple[int, int],
    slice_at: Sequence[float] | None,
    state_names: Sequence[str] | None,
    shared_scale: bool = True,
) -> Figure:
    n = box.shape[0]
    names = _names(n, state_names)
    if n == 1:
        fig = _new_figure()
        ax = fig.add_subplot(1, 1, 1)
        x = _grid_1d(box, num)
        for i, (label, fn) in enumerate(fns.items()):
            ax.plot(x[:, 0].numpy(), _eval(fn, x.to(_device_of(fn)), column), _STYLES[i % 4], lw=1.8, label=label)
        ax.set_xlabel(names[0])
        ax.set_ylabel(zlabel)
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=9)
        ax.set_title(title)
        return fig
    A, B, X = _grid_2d(box, num, dims, slice_at)
    Z = {label: _eval(fn, X.to(_device_of(fn)), column).reshape(A.shape) for label, fn in fns.items()}
    finite = [z[np.isfinite(z)] for z in Z.values()]
    lo = min((float(f.min()) for f in finite if f.size), default=0.0)
    hi = max((float(f.max()) for f in finite if f.size), default=1.0)
    fig = _new_figure(ncols=len(Z), width=4.6)
    for i, (label, z) in enumerate(Z.items()):
        ax = fig.add_subplot(1, len(Z), i + 1)
        kw: dict[str, Any] = {"vmin": lo, "vmax": hi} if shared_scale and hi > lo else {}
        im = ax.pcolormesh(A, B, z, shading="auto", cmap="viridis", **kw)
        if np.isfinite(z).all() and np.ptp(z) > 0:
            ax.contour(A, B, z, levels=8, colors="k", linewidths=0.5)
        ax.set_xlabel(names[dims[0]])
        ax.set_ylabel(names[dims[1]])
        ax.set_title(label, fontsize=10)
        ax.set_aspect("auto")
        fig.colorbar(im, ax=ax, label=zlabel)
    fig.suptitle(title + _slice_note(n, dims, slice_at, names))
    return fig


def plot_policy(
    controllers: Mapping[str, _Fn],
    box: torch.Tensor | Sequence,
    num: int = 201,
    input_index: int = 0,
    dims: tuple[int, int] = (0, 1),
    slice_at: Sequence[float] | None = None,
    state_names: Sequence[str] | None = None,
    title: str = "feedback law",
) -> Figure:
    """Feedback laws side by side: lines ``u(x)`` in 1-D; colour maps over ``dims`` (a slice) for n >= 2.

    Args:
        controllers: label -> law ``(B, n) -> (B, m)``; e.g. {"learned": k, "HJB optimum": k*, "LQR": k_lqr}.
        box: ``(n, 2)`` plotting domain.
        num: grid points per axis.
        input_index: which input ``u_j`` to plot.
        dims, slice_at: for n >= 3, the two plotted state axes and the values of the others (default 0).
    """
    box = as_box(box, name="box")
    if not controllers:
        raise ValidationError("controllers must not be empty")
    return _scalar_field_panels(
        controllers, box, num, input_index, title, f"u{input_index + 1}" if box.shape[0] > 1 else "u",
        dims, slice_at, state_names,
    )


def plot_value(
    values: Mapping[str, _Fn],
    box: torch.Tensor | Sequence,
    num: int = 151,
    dims: tuple[int, int] = (0, 1),
    slice_at: Sequence[float] | None = None,
    state_names: Sequence[str] | None = None,
    title: str = "value function V(x)",
) -> Figure:
    """Value functions ``(B, n) -> (B,)`` side by side (lines in 1-D, colour maps with a shared scale otherwise)."""
    box = as_box(box, name="box")
    if not values:
        raise ValidationError("values must not be empty")
    return _scalar_field_panels(values, box, num, None, title, "V", dims, slice_at, state_names)


def plot_value_iterations(
    iterates: Sequence[_Fn],
    box: torch.Tensor | Sequence,
    reference: _Fn | None = None,
    num: int = 151,
    state_names: Sequence[str] | None = None,
    title: str = "policy iteration: value function per iteration",
) -> Figure:
    """The value iterates ``W_0, W_1, ...`` (colour from light to dark) against an optional reference.

    In 1-D: ``W_i(x)`` over the box. In n-D: ``W_i`` along each state axis through the origin
    (one panel per axis), which shows convergence without needing one colour map per iteration.
    """
    box = as_box(box, name="box")
    if len(iterates) == 0:
        raise ValidationError("iterates must not be empty")
    n = box.shape[0]
    names = _names(n, state_names)
    fig = _new_figure(ncols=n, width=4.6)
    cmap = colormaps["viridis"]
    for d in range(n):
        ax = fig.add_subplot(1, n, d + 1)
        s = torch.linspace(float(box[d, 0]), float(box[d, 1]), num, dtype=torch.float64)
        X = torch.zeros(num, n, dtype=torch.float64)
        X[:, d] = s
        k = len(iterates)
        for i, fn in enumerate(iterates):
            c = cmap(0.15 + 0.8 * i / max(k - 1, 1))
            lab = f"iter {i}" if (i in (0, k - 1) or k <= 6) else None
            ax.plot(s.numpy(), _eval(fn, X.to(_device_of(fn)), None), color=c, lw=1.4, label=lab)
        if reference is not None:
            ax.plot(s.numpy(), _eval(reference, X.to(_device_of(reference)), None), "r--", lw=1.8,
                    label="reference")
        ax.set_xlabel(names[d] + ("" if n == 1 else " (other states 0)"))
        ax.set_ylabel("V")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    return fig


def plot_density(
    rho: _Fn,
    box: torch.Tensor | Sequence,
    num: int = 201,
    dims: tuple[int, int] = (0, 1),
    slice_at: Sequence[float] | None = None,
    state_names: Sequence[str] | None = None,
    title: str = "occupation density rho(x)",
    log: bool = False,
) -> Figure:
    """A density ``rho: (B, n) -> (B,)``: a line in 1-D, a colour map (slice for n >= 3) otherwise."""
    box = as_box(box, name="box")
    fn = rho
    if log:
        def fn(x: torch.Tensor) -> torch.Tensor:
            return torch.log10(torch.as_tensor(rho(x)).clamp_min(1e-300))
    label = "log10 rho" if log else "rho"
    return _scalar_field_panels({label: fn}, box, num, None, title, label, dims, slice_at, state_names)


def plot_trajectories(
    t: torch.Tensor | np.ndarray,
    paths: Mapping[str, torch.Tensor | np.ndarray],
    max_paths: int = 20,
    state_names: Sequence[str] | None = None,
    title: str = "closed-loop trajectories",
    box: torch.Tensor | Sequence | None = None,
) -> Figure:
    """Sample paths per controller, one panel per state coordinate.

    Args:
        t: ``(S,)`` times in seconds.
        paths: label -> ``(S, P, n)`` recorded states; the first ``max_paths`` paths are drawn.
        box: optional ``(n, 2)`` domain; the y-axes are limited to it widened by 30% (a diverging path leaves
            the frame instead of flattening all others).
    """
    t = np.asarray(torch.as_tensor(t).cpu(), dtype=np.float64)
    if not paths:
        raise ValidationError("paths must not be empty")
    arrays = {k: np.asarray(torch.as_tensor(v).detach().cpu(), dtype=np.float64) for k, v in paths.items()}
    for k, v in arrays.items():
        if v.ndim != 3 or v.shape[0] != t.shape[0]:
            raise ValidationError(f"paths[{k!r}] must have shape (S={t.shape[0]}, P, n), got {v.shape}")
    n = next(iter(arrays.values())).shape[2]
    names = _names(n, state_names)
    fig = _new_figure(ncols=n, width=4.6)
    colors = [f"C{i}" for i in range(10)]
    for d in range(n):
        ax = fig.add_subplot(1, n, d + 1)
        for i, (label, v) in enumerate(arrays.items()):
            sub = v[:, :max_paths, d]
            ax.plot(t, sub, color=colors[i % 10], lw=0.8, alpha=0.6)
            ax.plot([], [], color=colors[i % 10], lw=1.5, label=f"{label} ({min(max_paths, v.shape[1])} paths)")
        ax.axhline(0.0, color="0.4", lw=0.6)
        if box is not None:
            b = as_box(box, n, "box")
            half = 0.65 * float(b[d, 1] - b[d, 0])
            mid = 0.5 * float(b[d, 1] + b[d, 0])
            ax.set_ylim(mid - half, mid + half)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(names[d])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    return fig


def plot_history(
    series: Mapping[str, Sequence[float]],
    xlabel: str = "iteration",
    title: str = "convergence",
    logy: bool = True,
) -> Figure:
    """Convergence curves ``label -> values per iteration`` on one axis (log scale when all positive)."""
    if not series:
        raise ValidationError("series must not be empty")
    fig = _new_figure()
    ax = fig.add_subplot(1, 1, 1)
    allpos = True
    for i, (label, v) in enumerate(series.items()):
        y = np.asarray(list(v), dtype=np.float64)
        allpos &= bool(y.size and np.all(y[np.isfinite(y)] > 0))
        ax.plot(np.arange(y.size), y, _STYLES[i % 4], marker="." if y.size < 50 else None, label=label)
    if logy and allpos:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=9)
    ax.set_title(title)
    return fig
