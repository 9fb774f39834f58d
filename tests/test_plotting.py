"""Plotting: figures draw the functions they are given (data read back from the axes), PNGs are written,
nothing imports pyplot/TensorBoard, bad input raises ValidationError."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from sdeoc_torch.errors import ValidationError
from sdeoc_torch.plotting import (
    figure_to_array,
    plot_density,
    plot_history,
    plot_policy,
    plot_trajectories,
    plot_value,
    plot_value_iterations,
    save_figure,
)


def _cubic(x: torch.Tensor) -> torch.Tensor:
    return -(x**3)


def test_policy_1d_lines_hold_the_function_values(tmp_path):
    fig = plot_policy({"cubic": _cubic, "linear": lambda x: -2 * x}, [(-2.0, 2.0)], num=41)
    ax = fig.axes[0]
    xs, ys = ax.lines[0].get_data()
    np.testing.assert_allclose(xs, np.linspace(-2, 2, 41), atol=1e-12)
    np.testing.assert_allclose(ys, -np.linspace(-2, 2, 41) ** 3, atol=1e-12)
    np.testing.assert_allclose(ax.lines[1].get_ydata(), -2 * np.linspace(-2, 2, 41), atol=1e-12)
    assert ax.get_xlabel() == "x" and ax.get_ylabel() == "u"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["cubic", "linear"]
    p = save_figure(fig, tmp_path / "a" / "p.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = figure_to_array(fig)
    assert img.ndim == 3 and img.shape[2] == 4 and img.dtype == np.uint8
    assert img[..., :3].std() > 10  # something was drawn


def test_policy_2d_and_slice_of_3d():
    f = lambda x: (x[:, :1] - 2 * x[:, 1:2])  # noqa: E731
    fig = plot_policy({"a": f, "b": f}, [(-1, 1), (-2, 2)], num=11)
    mesh = fig.axes[0].collections[0]
    arr = np.asarray(mesh.get_array()).reshape(11, 11)
    a, b = np.meshgrid(np.linspace(-1, 1, 11), np.linspace(-2, 2, 11), indexing="xy")
    np.testing.assert_allclose(arr, a - 2 * b, atol=1e-12)
    g = lambda x: x[:, 2:3] + x[:, :1]  # noqa: E731
    fig3 = plot_policy({"g": g}, [(-1, 1)] * 3, num=5, slice_at=[0.0, 0.0, 0.5])
    arr3 = np.asarray(fig3.axes[0].collections[0].get_array()).reshape(5, 5)
    np.testing.assert_allclose(arr3, np.meshgrid(np.linspace(-1, 1, 5), np.zeros(5))[0] + 0.5, atol=1e-12)
    assert "x3 = 0.5" in fig3.get_suptitle()


def test_value_density_iterations_trajectories_history():
    v = lambda x: (x**2).sum(1)  # noqa: E731
    fig = plot_value({"V": v}, [(-1, 1)], num=21)
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), np.linspace(-1, 1, 21) ** 2, atol=1e-12)
    fig = plot_value_iterations([lambda x, c=c: c * (x**2).sum(1) for c in (0.5, 1.0)], [(-1, 1), (-1, 1)],
                                reference=v, num=11)
    assert len(fig.axes) == 2
    np.testing.assert_allclose(fig.axes[1].lines[2].get_ydata(), np.linspace(-1, 1, 11) ** 2, atol=1e-12)  # reference
    fig = plot_density(lambda x: torch.exp(-x[:, 0] ** 2), [(-3, 3)], num=31, log=True)
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), -np.linspace(-3, 3, 31) ** 2 / np.log(10), atol=1e-12)
    t = torch.linspace(0, 1, 6)
    paths = torch.randn(6, 4, 2, generator=torch.Generator().manual_seed(0))
    fig = plot_trajectories(t, {"k": paths}, max_paths=3)
    assert len(fig.axes) == 2 and fig.axes[0].get_xlabel() == "t [s]"
    np.testing.assert_allclose(fig.axes[1].lines[2].get_ydata(), paths[:, 2, 1].numpy(), atol=1e-12)
    fig = plot_history({"gap": [1.0, 0.1, 0.01]})
    assert fig.axes[0].get_yscale() == "log"


def test_errors():
    with pytest.raises(ValidationError, match="box"):
        plot_policy({"a": _cubic}, [(1.0, -1.0)])
    with pytest.raises(ValidationError, match="controllers"):
        plot_policy({}, [(-1, 1)])
    with pytest.raises(ValidationError, match="input_index"):
        plot_policy({"two": lambda x: torch.cat([x, x], 1)}, [(-1, 1)], input_index=None)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="paths"):
        plot_trajectories(torch.zeros(3), {"k": torch.zeros(4, 2, 1)})
    with pytest.raises(ValidationError, match="slice_at"):
        plot_policy({"a": lambda x: x[:, :1]}, [(-1, 1)] * 3, slice_at=[0.0])


def test_no_pyplot_or_tensorboard_import():
    code = (
        "import sys, sdeoc_torch.plotting, sdeoc_torch.pipelines, sdeoc_torch.artifacts;"
        "mods=('matplotlib.pyplot','tensorboard','lightning','torch.utils.tensorboard');"
        "bad=[m for m in mods if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
