"""python-control interop: the library's Riccati solvers against control.lqr / control.dlqr on the same matrices,
the StateSpace forms of fitted models, systems and feedback laws, and the stochastic LQR python-control lacks."""

from __future__ import annotations

import contextlib
import io
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sdeoc_torch.control.lqr import LinearFeedback, LocalLinearModel, design_local_lqr, fit_local_linear_model
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.riccati import dlqr, lqr, noise_operator_from_matrices
from sdeoc_torch.systems import DuffingPF, LinearSDE, ScalarPF

control = pytest.importorskip("control")
interop = pytest.importorskip("sdeoc_torch.interop")


def _random_problem(seed: int, n: int = 3, m: int = 2) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    M = rng.normal(size=(n, n))
    N = rng.normal(size=(m, m))
    return A, B, M @ M.T + np.eye(n), N @ N.T + np.eye(m)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lqr_equals_control_lqr(seed: int) -> None:
    A, B, Q, R = _random_problem(seed)
    K_ref, S_ref, _ = control.lqr(A, B, Q, R)
    K, P = lqr(A, B, Q, R)  # no noise operator: the ordinary CARE
    np.testing.assert_allclose(K.numpy(), K_ref, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(P.numpy(), S_ref, rtol=1e-9, atol=1e-10)
    K2, P2 = interop.lqr_gain(control.ss(A, B, np.eye(3), 0), Q, R)
    np.testing.assert_allclose(K2.numpy(), K_ref, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(P2.numpy(), S_ref, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dlqr_equals_control_dlqr(seed: int) -> None:
    A, B, Q, R = _random_problem(seed)
    A = 0.9 * A / np.abs(np.linalg.eigvals(A)).max()  # any A works; a stable one keeps the numbers tame
    K_ref, S_ref, _ = control.dlqr(A, B, Q, R)
    K, P = dlqr(A, B, Q, R)
    np.testing.assert_allclose(K.numpy(), K_ref, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(P.numpy(), S_ref, rtol=1e-9, atol=1e-10)
    K2, P2 = interop.lqr_gain(control.ss(A, B, np.eye(3), 0, 0.05), Q, R)
    np.testing.assert_allclose(K2.numpy(), K_ref, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(P2.numpy(), S_ref, rtol=1e-9, atol=1e-10)


def test_scalar_lqr_closed_form() -> None:
    """Both sides against the root of the scalar CARE 2 a P + q - b^2 P^2 / r = 0:
    P = r (a + sqrt(a^2 + b^2 q / r)) / b^2, K = b P / r."""
    a, b, q, r = 0.3, 2.0, 1.5, 0.7
    P_true = r * (a + math.sqrt(a * a + b * b * q / r)) / (b * b)
    K, P = interop.lqr_gain(control.ss([[a]], [[b]], [[1.0]], 0), q, r)
    K_ref, S_ref, _ = control.lqr([[a]], [[b]], [[q]], [[r]])
    assert float(P) == pytest.approx(P_true, rel=1e-12)
    assert float(S_ref[0, 0]) == pytest.approx(P_true, rel=1e-12)
    assert float(K_ref[0, 0]) == pytest.approx(b * P_true / r, rel=1e-12)
    assert float(K) == pytest.approx(b * P_true / r, rel=1e-12)


def _fitted_model() -> LocalLinearModel:
    system = LinearSDE(A=[[0.0, 1.0], [-1.0, -0.5]], B=[[0.0], [1.0]], sigma=0.2)
    return fit_local_linear_model(system, dt=0.01, radius=0.5, n_states=64, n_realizations=16, seed=3)


def test_fitted_model_as_statespace() -> None:
    model = _fitted_model()
    cont = interop.to_statespace(model)
    Ac, Bc = model.continuous()
    assert cont.dt == 0 and control.isctime(cont, strict=True)
    np.testing.assert_array_equal(cont.A, Ac.numpy())
    np.testing.assert_array_equal(cont.B, Bc.numpy())
    np.testing.assert_array_equal(cont.C, np.eye(2))
    np.testing.assert_array_equal(cont.D, np.zeros((2, 1)))
    disc = interop.to_statespace(model, "discrete")
    assert disc.dt == model.dt
    np.testing.assert_array_equal(disc.A, model.A.numpy())
    np.testing.assert_array_equal(disc.B, model.B.numpy())
    assert cont.input_labels == ["u[0]"] and cont.output_labels == ["x[0]", "x[1]"]
    back = interop.from_statespace(disc)
    assert back.dt == model.dt
    torch.testing.assert_close(back.A, model.A, rtol=0, atol=0)
    back_c = interop.from_statespace(cont, dt=model.dt)  # the Euler map, the inverse of continuous()
    torch.testing.assert_close(back_c.A, model.A, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(back_c.B, model.B, rtol=1e-12, atol=1e-13)


def test_local_lqr_gains_equal_python_control() -> None:
    model = _fitted_model()
    Q, r = np.eye(2), 1.0
    local_c = design_local_lqr(model, Q, r, method="continuous")
    K_ref, S_ref, _ = control.lqr(interop.to_statespace(local_c), Q, r)
    np.testing.assert_allclose(local_c.K.numpy(), K_ref, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(local_c.P.numpy(), S_ref, rtol=1e-9, atol=1e-10)
    local_d = design_local_lqr(model, Q, r, method="discrete")  # lqrd-style: dlqr(A_d, B_d, Q dt, r dt)
    Kd_ref, Sd_ref, _ = control.dlqr(interop.to_statespace(model, "discrete"), Q * model.dt, r * model.dt)
    np.testing.assert_allclose(local_d.K.numpy(), Kd_ref, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(local_d.P.numpy(), Sd_ref, rtol=1e-9, atol=1e-10)
    Kd, _ = interop.lqr_gain(model, Q * model.dt, r * model.dt, form="discrete")
    np.testing.assert_allclose(Kd.numpy(), Kd_ref, rtol=1e-9, atol=1e-10)


def test_stochastic_lqr_has_no_python_control_counterpart() -> None:
    """scalar_pf's linearisation (a = 0, b = 1, noise 0.5 x dW, q = r = 1): the stochastic CARE
    s^2 P + 1 - P^2 = 0 gives P = (s^2 + sqrt(s^4 + 4)) / 2; control.lqr ignores the noise and gives P = 1."""
    system = ScalarPF()
    s = 0.5
    Pi = noise_operator_from_matrices(system.noise_linearization())
    K, P = interop.lqr_gain(system, 1.0, 1.0, noise_operator=Pi)
    assert float(P) == pytest.approx((s * s + math.sqrt(s**4 + 4)) / 2, rel=1e-10)
    _, S_ref, _ = control.lqr(interop.to_statespace(system), 1.0, 1.0)
    assert float(S_ref[0, 0]) == pytest.approx(1.0, rel=1e-12)
    K_sys, _ = system.stochastic_lqr()
    torch.testing.assert_close(K, K_sys, rtol=1e-10, atol=1e-12)


def test_system_linearisation_forms() -> None:
    A = [[0.0, 1.0], [-2.0, -0.3]]
    B = [[0.0], [1.5]]
    system = LinearSDE(A=A, B=B)
    cont = interop.to_statespace(system)
    np.testing.assert_array_equal(cont.A, np.array(A))
    np.testing.assert_array_equal(cont.B, np.array(B))
    disc = interop.to_statespace(system, "discrete", dt=0.1)
    assert disc.dt == 0.1
    np.testing.assert_allclose(disc.A, np.eye(2) + 0.1 * np.array(A), rtol=0, atol=1e-15)
    np.testing.assert_allclose(disc.B, 0.1 * np.array(B), rtol=0, atol=1e-15)
    # duffing_pf: x2' = x1 - x1^3 - 0.5 x2 + u linearises to A = [[0, 1], [1, -0.5]], B = e2
    duff = interop.to_statespace(DuffingPF())
    np.testing.assert_allclose(duff.A, [[0.0, 1.0], [1.0, -0.5]], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(duff.B, [[0.0], [1.0]])


def test_feedback_law_closes_the_loop() -> None:
    system = DuffingPF()
    K, _ = interop.lqr_gain(system, np.eye(2), 1.0)
    plant = interop.to_statespace(system)
    law = interop.to_statespace(LinearFeedback(K))
    assert law.nstates == 0 and law.dt is None
    np.testing.assert_array_equal(law.D, -K.numpy())
    A, B = (t.numpy() for t in system.linearization())
    expected = np.sort_complex(np.linalg.eigvals(A - B @ K.numpy()))
    by_sign = np.sort_complex(control.feedback(plant, law, sign=1).poles())
    by_name = np.sort_complex(control.interconnect([plant, law], inplist=[], outlist=plant.output_labels).poles())
    np.testing.assert_allclose(by_sign, expected, rtol=1e-10)
    np.testing.assert_allclose(by_name, expected, rtol=1e-10)
    assert (expected.real < 0).all()
    disc = control.feedback(interop.to_statespace(system, "discrete", dt=0.01), law, sign=1)
    assert disc.dt == 0.01  # the static law has no timebase of its own


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: interop.to_statespace("duffing_pf"), "obj"),
        (lambda: interop.to_statespace(DuffingPF(), "zoh"), "form"),
        (lambda: interop.to_statespace(DuffingPF(), "discrete"), "dt"),
        (lambda: interop.to_statespace(_fitted_model(), "discrete", dt=0.5), "dt"),
        (lambda: interop.lqr_gain(control.ss([[0.5]], [[1.0]], [[1.0]], 0, 0.1), 1.0, 1.0,
                                  noise_operator=np.eye(1)), "noise_operator"),
        (lambda: interop.lqr_gain(control.ss([[0.5]], [[1.0]], [[1.0]], 0), 1.0, 1.0, form="discrete"), "form"),
        (lambda: interop.from_statespace(control.ss([[0.5]], [[1.0]], [[1.0]], 0)), "dt"),
        (lambda: interop.from_statespace(control.ss([[0.5]], [[1.0]], [[1.0]], 0, 0.1), dt=0.2), "dt"),
        (lambda: interop.from_statespace(np.eye(2)), "plant"),
    ],
    ids=["to_statespace-type", "to_statespace-form", "to_statespace-dt", "to_statespace-model-dt",
         "lqr_gain-noise-discrete", "lqr_gain-form", "from_statespace-dt", "from_statespace-other-dt",
         "from_statespace-type"],
)
def test_bad_input(call, name: str) -> None:
    with pytest.raises(ValidationError, match=name):
        call()


def test_package_imports_without_the_extras() -> None:
    """``import sdeoc_torch`` must not need python-control or gymnasium (both blocked in a fresh interpreter)."""
    code = ("import sys; sys.modules['control'] = None; sys.modules['gymnasium'] = None\n"
            "import sdeoc_torch\n"
            "try:\n    import sdeoc_torch.interop\nexcept ImportError:\n    print('interop-needs-control')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "interop-needs-control" in out.stdout



def test_readme_python_control_example_runs() -> None:
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    blocks = [b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "from sdeoc_torch.interop import" in b]
    assert len(blocks) == 1
    ns: dict = {}
    with contextlib.redirect_stdout(io.StringIO()):
        exec(compile(blocks[0], "README.md", "exec"), ns)
    K_ref, _, _ = control.lqr(ns["plant"], np.eye(2), 1.0)  # the README's claim: lqr_gain equals control.lqr
    np.testing.assert_allclose(ns["K"].numpy(), K_ref, rtol=1e-9)
    assert (ns["loop"].poles().real < 0).all()
