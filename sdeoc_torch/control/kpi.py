"""Koopman policy iteration (KPI): data-driven policy iteration for the stochastic HJB equation.

For ``dx = (f(x) + g(x) u) dt + sigma n(x) dW`` and cost ``J = E int q(x) + r |u|^2 dt`` the HJB equation splits
into policy evaluation and improvement (paper, Sec. V-B and VI-C):

* evaluation: ``A_c V = -(q + r |k|^2)`` with ``A_c`` the Koopman generator of the closed loop ``u = k(x)``;
* improvement: ``k_j = -(1/2r) g_j . grad V`` (one row per input ``j``).

Finite-dimensional version on a polynomial basis ``Phi`` ``(K,)`` (:class:`~sdeoc_torch.bases.Monomials`):
``V = Phi'W``, ``q + r|k|^2 ~ Phi'b`` (least squares on the sample states), and EDMD generators estimated from
one-step Euler-Maruyama data:

* ``L0`` from zero-input data, ``L1_j`` from unit-step data on input ``j``, ``Lg_j = L1_j - L0`` (the generator of
  the vector field ``g_j``: ``Phi' Lg_j c ~ g_j . grad (Phi'c)``);
* the closed-loop generator ``Lc`` either from fresh data under the current policy (``closed_loop="data"``, the
  paper's main algorithm) or **projected** (``closed_loop="projected"``, the paper's remark: only the part
  ``g k`` changes). With data-driven ``Lg_j`` the closed loop is *not* ``L0 + sum_j k_j Lg_j`` in coefficient space:
  ``k_j (g_j . grad phi)`` is a product of two functions, so it is projected back onto the basis with the
  multiplication operator ``Pi(k_j) = G^{-1} E[Phi k_j Phi']``, giving ``Lc = L0 + sum_j Pi(k_j) Lg_j``
  (``G = E[Phi Phi']`` over the sample states). No new data is needed per iteration.

Policy evaluation solves ``(Lc - lambda I) W = -b`` subject to ``V(0) = Phi(0)'W = 0`` and (``zero_gradient``,
default) ``grad V(0) = 0`` -- true for every value of a stabilising policy, since ``V >= 0`` with ``V(0) = 0`` has its
minimum at the origin; it keeps constant and linear terms, which sample asymmetry otherwise puts into ``W`` and
``k(0) = -(1/2r) g(0)'grad V(0)``, out. ``W = N z`` on the null space ``N`` of the constraint rows, then

* ``"lstsq"`` (default): least squares of the evaluation residual in function space on the sample states,
  ``min (M N z + b)' G (M N z + b)`` with ``M = Lc - lambda I``;
* ``"solve"``: exact solve when there are no constraints (``Phi(0) = 0`` and no gradient rows), otherwise least
  squares in coefficient space (the basis-dependent weighting of the paper's ``Lc W = -b``);
* ``"series"``: the paper's truncated Neumann series ``W = dt sum_{l=0}^{M} Kc^l b`` with
  ``Kc = I + dt (Lc - lambda I)`` and ``M = 15 n`` by default, then projected onto the constraints. SPEC error 8:
  with ``dt = 0.01`` this covers a horizon of ``0.16 n`` seconds, not an infinite horizon; it is kept for
  reproduction and is not the default.

Measured (``benchmarks/KPI.md``): on ``scalar_kpi`` with the paper's basis ``x^0..x^3`` "lstsq" gave a value within
7.6% of the (Richardson-extrapolated) grid HJB optimum where "solve" was 25% off (it fits a spurious ``x^3``); on
``luo2d_kpi`` and the LQ check both agree to 4 digits; "series" is 50-83% low. The 7.6% is the basis: the optimum
is ``V ~ 0.3166 x^2 + 5.2e-4 x^4`` on ``[-5, 5]`` (its L2 projection onto ``{x^2, x^3}`` alone is already 2.9% off).
With ``x^0..x^4`` what remains is the Euler-Maruyama one-step bias of ``(K - I)/dt``: for ``V = p x^2`` under
``u = a_c x`` it estimates ``A x^2`` as ``(2 a_c + s^2 + a_c^2 dt) x^2``, so V comes out ``a_c^2 dt / |2 a_c + s^2|``
too large (1.6% at ``dt = 0.01``, measured 1.56%). ``x^0..x^4``, N = 5000, ``dt = 0.0025`` is within 1.1% on 9 seeds.

Improvement: ``k_j = -(1/2r) Phi' Lg_j W``. This lies in the value basis, so by default the policy basis *is* the
value basis and the policy coefficients are exactly ``C[:, j] = -(1/2r) Lg_j W`` ``(K, m)``. A different policy basis
``Phi_p`` (``policy_basis=...``, e.g. linear monomials for an LQ problem) gets the least-squares fit of that function
on the sample states: ``C_p = G_p^{-1} E[Phi_p Phi'] C``.

**Robustness (discount continuation).** The paper needs a stabilising initial policy; for ``luo2d_kpi`` its
``k0 = 0`` does not stabilise the whole box (SPEC error 9), the closed-loop EDMD generator has eigenvalues with
positive real part, the undiscounted evaluation returns an indefinite "value", and plain policy iteration wanders.
Each iteration computes the spectrum of ``Lc`` (the trivial eigenvalue 0 of the constant function removed). If the
policy is not stabilising (spectral abscissa ``s >= 0``) the evaluation is discounted, ``(Lc - lambda I) W = -b``,
which is the value ``E int e^{-lambda t} (q + r|k|^2) dt`` and is well posed for ``lambda > s``. ``lambda`` starts
above ``s`` and is multiplied by ``discount_decay`` (0.6) per iteration, but never below ``s + lambda_margin``
while the policy is not stabilising, and is set to 0 once under ``lambda_floor``. Only undiscounted iterations can
declare convergence.

What the algorithm guarantees: every returned policy has finite coefficients; the last evaluated policy had a
closed-loop generator with spectral abscissa ``< 0`` and the evaluation was undiscounted (``lambda = 0``); the
returned (improved) policy's projected generator is stable too; with ``mc_paths > 0`` at most ``mc_max_diverged``
of Monte Carlo paths from ``x0 ~ U(box)`` blew up. Otherwise :class:`~sdeoc_torch.errors.DivergenceError` is raised
with a diagnosis (``err.diagnosis``: iteration, spectrum, spectral abscissa, lambda, history) -- never a NaN
controller. What it does **not** guarantee: a stable finite-dimensional generator is a projection on the data
distribution, not a proof of stochastic stability of the true closed loop (the box edge and the region outside the
box are only weakly constrained); convergence of policy iteration itself is only known for exact evaluation, not for
EDMD-projected evaluation; the discounted iterations are policy iteration for a different (discounted) problem, and
nothing guarantees that they reach a stabilising policy -- if they do not by ``max_iter`` the run raises.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .._validation import as_states, check_int, check_positive
from ..bases import Basis
from ..errors import ConvergenceWarning, DivergenceError, ValidationError

__all__ = [
    "KoopmanPolicyIteration",
    "KPIResult",
    "PolynomialPolicy",
    "ValueFunction",
]

_EVALUATIONS = ("solve", "lstsq", "series")
_CLOSED_LOOP = ("data", "projected")
_DISCOUNTS = ("auto", "continuation", "none")
_BATCH = 65536  # rows of Phi(X) evaluated at once when forming moments (memory bound, not a tuning knob)

InfoCallback = Callable[[dict[str, Any]], None]


# ---------------------------------------------------------------------------------------------------- modules
class PolynomialPolicy(nn.Module):
    """Feedback law ``u = Phi(x)' C``: ``x: (B, n) -> (B, m)``.

    Holds the basis (an ``nn.Module``) and the coefficient buffer ``coef`` ``(K, m)``. Saved without pickle by
    :meth:`save` (basis spec + state_dict through :mod:`sdeoc_torch.artifacts`).
    """

    coef: Tensor

    def __init__(self, basis: Basis, coef: Tensor) -> None:
        super().__init__()
        if not isinstance(basis, Basis):
            raise ValidationError(f"basis must be a sdeoc_torch Basis, got {type(basis).__name__}")
        if not isinstance(coef, Tensor) or not coef.is_floating_point():
            raise ValidationError("coef must be a floating tensor of shape (K, m)")
        if coef.dim() == 1:
            coef = coef[:, None]
        if coef.dim() != 2 or coef.shape[0] != basis.K:
            raise ValidationError(f"coef must have shape (K, m) with K = {basis.K}, got {tuple(coef.shape)}")
        if not bool(torch.isfinite(coef).all()):
            raise ValidationError("coef contains NaN or inf")
        self.basis = basis
        self.register_buffer("coef", coef.detach().clone())

    @property
    def n(self) -> int:
        return self.basis.n

    @property
    def m(self) -> int:
        return int(self.coef.shape[1])

    def forward(self, x: Tensor) -> Tensor:
        """``x: (B, n) -> (B, m)``; computed in the coefficient dtype on ``x``'s device, returned in ``x``'s dtype."""
        x = as_states(x, self.n, "x")
        return (self.basis(x.to(self.coef.dtype)) @ self.coef.to(x.device)).to(x.dtype)

    def save(self, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
        """Save without pickle (:func:`sdeoc_torch.artifacts.save_controller`: basis spec + state_dict, checked by
        a reload); load with :func:`sdeoc_torch.artifacts.load_controller`."""
        from ..artifacts import save_controller

        x = torch.zeros(2, self.n, dtype=self.coef.dtype, device=self.coef.device)
        x[1] = 0.5
        return save_controller(self, path, metadata=metadata, example_input=x)


class ValueFunction(nn.Module):
    """Value function ``V(x) = Phi(x)' W``: ``x: (B, n) -> (B,)``; buffer ``W`` ``(K,)``. Saved like the policy."""

    W: Tensor

    def __init__(self, basis: Basis, W: Tensor) -> None:  # noqa: N803 -- the paper's symbol
        super().__init__()
        if not isinstance(basis, Basis):
            raise ValidationError(f"basis must be a sdeoc_torch Basis, got {type(basis).__name__}")
        if not isinstance(W, Tensor) or not W.is_floating_point() or W.shape != (basis.K,):
            raise ValidationError(f"W must be a floating tensor of shape (K,) = ({basis.K},)")
        if not bool(torch.isfinite(W).all()):
            raise ValidationError("W contains NaN or inf")
        self.basis = basis
        self.register_buffer("W", W.detach().clone())

    @property
    def n(self) -> int:
        return self.basis.n

    def forward(self, x: Tensor) -> Tensor:
        """``x: (B, n) -> (B,)`` (on ``x``'s device)."""
        x = as_states(x, self.n, "x")
        return (self.basis(x.to(self.W.dtype)) @ self.W.to(x.device)).to(x.dtype)

    def gradient(self, x: Tensor) -> Tensor:
        """``grad V``: ``x: (B, n) -> (B, n)``."""
        x = as_states(x, self.n, "x")
        return torch.einsum("bkn,k->bn", self.basis.jacobian(x.to(self.W.dtype)), self.W.to(x.device)).to(x.dtype)

    def save(self, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
        """Save without pickle (:func:`sdeoc_torch.artifacts.save_value`); load with
        :func:`sdeoc_torch.artifacts.load_value`."""
        from ..artifacts import save_value

        x = torch.zeros(2, self.n, dtype=self.W.dtype, device=self.W.device)
        x[1] = 0.5
        return save_value(self, path, metadata=metadata, example_input=x)


# ---------------------------------------------------------------------------------------------------- result
@dataclass
class KPIResult:
    """Outcome of :meth:`KoopmanPolicyIteration.fit`; ``I`` = number of iterations run.

    Attributes:
        W: ``(K,)`` value coefficients of the last evaluated policy.
        policy_coef: ``(Kp, m)`` coefficients of the returned (last improved) policy.
        values: ``(I, K)`` ``W_i``, the value of policy ``k_i`` (discounted while ``lambdas[i] > 0``).
        policies: ``(I + 1, Kp, m)`` ``k_0 .. k_I`` (``k_0`` = the projected initial policy).
        lambdas, spectral_abscissa, changes, residuals: ``(I,)`` per-iteration discount, max real part of the
            closed-loop spectrum (trivial constant mode removed), relative change of ``W``, relative evaluation
            residual ``|(Lc - lambda I) W + b| / |b|``.
        spectra: list of ``I`` complex tensors, the closed-loop spectrum per iteration.
        converged: the convergence test passed (``lambda = 0`` and ``change < tol``).
        final_spectral_abscissa: of the returned policy's projected closed-loop generator.
        mc: Monte Carlo check of the returned policy (``None`` when ``mc_paths = 0``).
    """

    basis: Basis
    policy_basis: Basis
    W: Tensor
    policy_coef: Tensor
    values: Tensor
    policies: Tensor
    lambdas: Tensor
    spectral_abscissa: Tensor
    changes: Tensor
    residuals: Tensor
    spectra: list[Tensor]
    converged: bool
    final_spectral_abscissa: float
    mc: dict[str, float] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def iterations(self) -> int:
        return int(self.values.shape[0])

    def policy(self, i: int = -1) -> PolynomialPolicy:
        """Policy ``k_i`` as an ``nn.Module`` ``(B, n) -> (B, m)`` (default: the returned policy)."""
        return PolynomialPolicy(self.policy_basis, self.policies[i])

    def value_function(self, i: int = -1) -> ValueFunction:
        """Value ``V_i`` as an ``nn.Module`` ``(B, n) -> (B,)`` (default: the last evaluated)."""
        return ValueFunction(self.basis, self.values[i])

    def history_on(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Per-iteration values and policies on states ``x`` ``(B, n)``: ``(V (I, B), U (I + 1, B, m))``."""
        x = as_states(x, self.basis.n, "x").to(self.values.dtype)
        phi = self.basis(x)
        phi_p = self.policy_basis(x)
        return self.values @ phi.T, torch.einsum("bk,ikm->ibm", phi_p, self.policies)

    def summary(self) -> dict[str, Any]:
        """JSON-able summary (lists of floats)."""
        return {
            "iterations": self.iterations,
            "converged": self.converged,
            "W": self.W.tolist(),
            "policy_coef": self.policy_coef.tolist(),
            "lambdas": self.lambdas.tolist(),
            "spectral_abscissa": self.spectral_abscissa.tolist(),
            "changes": self.changes.tolist(),
            "residuals": self.residuals.tolist(),
            "final_spectral_abscissa": self.final_spectral_abscissa,
            "mc": self.mc,
            "value_names": self.basis.names,
            "policy_names": self.policy_basis.names,
        }


# ---------------------------------------------------------------------------------------------------- algorithm
class KoopmanPolicyIteration:
    """Data-driven Koopman policy iteration (see the module docstring for the algorithm and its guarantees).

    Args:
        system: a :class:`~sdeoc_torch.systems.ControlAffineSDE` (``n``, ``m``, ``r``, ``box``, ``q``); only used
            as a simulator (data) and for the cost ``q``, ``r`` -- never its ``f``/``g`` directly.
        basis: value basis ``Phi`` with ``K`` features; must represent ``q`` (ValidationError otherwise).
        dt: sampling step of the one-step data (> 0).
        n_states, n_realizations: ``N`` initial states ``x ~ U(box)`` and ``R`` EM successors per state and input.
        policy_basis: basis of the policy (default: ``basis``, in which the improved policy is exact).
        closed_loop: ``"data"`` (fresh one-step data under each policy, the paper) or ``"projected"``
            (``Lc = L0 + sum_j Pi(k_j) Lg_j``, no new data).
        evaluation: ``"lstsq"`` (default) | ``"solve"`` | ``"series"`` (see module docstring).
        series_terms: ``M`` of the truncated series (default ``15 n``, the paper's).
        discount: ``"auto"`` (continuation only if ``k0`` is not stabilising), ``"continuation"`` (always start at
            ``lambda0``), ``"none"`` (plain policy iteration; a non-stabilising policy raises DivergenceError when
            ``strict``, otherwise it is evaluated as is).
        lambda0: first discount (default: ``max(2 s0, s0 + lambda_margin)`` for a non-stabilising ``k0`` with
            spectral abscissa ``s0``; 3.0 for ``"continuation"``).
        discount_decay: factor per iteration (0 < . < 1). lambda_margin: ``lambda >= s + margin`` while ``s >= 0``.
        lambda_floor: a discount below it is set to 0.
        max_iter: iteration budget. tol: convergence test on ``|W_i - W_{i-1}| / max(1, |W_i|)``.
        reg: Tikhonov term added to Gram matrices (EDMD and projections).
        common_noise: same Wiener increments for every input mode and every policy (common random numbers; a
            simulator can do this, a real plant cannot). False: fresh noise per input mode and per iteration. The
            initial states are the same fixed sample either way.
        seed: seed of all data. q_tol: relative residual above which ``q`` counts as not representable.
        zero_gradient: also enforce ``grad V(0) = 0`` (default True; see module docstring).
        strict: with ``discount="none"``, raise on a non-stabilising policy (False: evaluate it anyway, for studies).
        mc_paths: Monte Carlo paths for the final check (0 = off), horizon ``mc_T``, step ``mc_dt`` (default
            ``dt``); DivergenceError if more than ``mc_max_diverged`` of them diverge.
        callbacks: callables ``info -> None`` called after every iteration with ``iteration``, ``W`` ``(K,)``,
            ``k`` ``(Kp, m)`` (the improved policy), ``change``, ``spectral_abscissa``, ``lambda``, ``stabilising``,
            ``residual``.
        max_chunk_elements, device: passed to the data sampler.
    """

    def __init__(
        self,
        system: Any,
        basis: Basis,
        dt: float,
        n_states: int,
        n_realizations: int,
        *,
        policy_basis: Basis | None = None,
        closed_loop: str = "data",
        evaluation: str = "lstsq",
        series_terms: int | None = None,
        discount: str = "auto",
        lambda0: float | None = None,
        discount_decay: float = 0.6,
        lambda_margin: float = 0.25,
        lambda_floor: float = 1e-3,
        max_iter: int = 30,
        tol: float = 1e-4,
        reg: float = 0.0,
        common_noise: bool = True,
        seed: int = 0,
        q_tol: float = 1e-6,
        zero_gradient: bool = True,
        strict: bool = True,
        mc_paths: int = 0,
        mc_T: float = 20.0,  # noqa: N803
        mc_dt: float | None = None,
        mc_max_diverged: float = 0.01,
        callbacks: Sequence[InfoCallback] = (),
        max_chunk_elements: int = 2**22,
        device: torch.device | str | None = None,
    ) -> None:
        for attr in ("n", "m", "r", "box", "q"):
            if not hasattr(system, attr):
                raise ValidationError(f"system must be a ControlAffineSDE (missing attribute {attr!r})")
        if not isinstance(basis, Basis):
            raise ValidationError(f"basis must be a sdeoc_torch Basis, got {type(basis).__name__}")
        if basis.n != system.n:
            raise ValidationError(f"basis.n = {basis.n} does not match system.n = {system.n}")
        if policy_basis is not None:
            if not isinstance(policy_basis, Basis):
                raise ValidationError(f"policy_basis must be a sdeoc_torch Basis, got {type(policy_basis).__name__}")
            if policy_basis.n != system.n:
                raise ValidationError(f"policy_basis.n = {policy_basis.n} does not match system.n = {system.n}")
        self.system = system
        self.r = check_positive(system.r, "system.r")
        self.basis = basis
        self.policy_basis = basis if policy_basis is None else policy_basis
        self._same_basis = policy_basis is None or policy_basis is basis or policy_basis.spec() == basis.spec()
        self.dt = check_positive(dt, "dt")
        self.n_states = check_int(n_states, "n_states")
        self.n_realizations = check_int(n_realizations, "n_realizations")
        if closed_loop not in _CLOSED_LOOP:
            raise ValidationError(f"closed_loop must be one of {_CLOSED_LOOP}, got {closed_loop!r}")
        if evaluation not in _EVALUATIONS:
            raise ValidationError(f"evaluation must be one of {_EVALUATIONS}, got {evaluation!r}")
        if discount not in _DISCOUNTS:
            raise ValidationError(f"discount must be one of {_DISCOUNTS}, got {discount!r}")
        self.closed_loop = closed_loop
        self.evaluation = evaluation
        self.series_terms = 15 * system.n if series_terms is None else check_int(series_terms, "series_terms", 0)
        self.discount = discount
        self.lambda0 = None if lambda0 is None else check_positive(lambda0, "lambda0", allow_zero=True)
        self.discount_decay = check_positive(discount_decay, "discount_decay")
        if self.discount_decay >= 1.0:
            raise ValidationError(f"discount_decay must be in (0, 1), got {discount_decay!r}")
        self.lambda_margin = check_positive(lambda_margin, "lambda_margin")
        self.lambda_floor = check_positive(lambda_floor, "lambda_floor", allow_zero=True)
        self.max_iter = check_int(max_iter, "max_iter")
        self.tol = check_positive(tol, "tol")
        self.reg = check_positive(reg, "reg", allow_zero=True)
        self.common_noise = bool(common_noise)
        self.seed = check_int(seed, "seed", minimum=0)
        self.q_tol = check_positive(q_tol, "q_tol")
        self.zero_gradient = bool(zero_gradient)
        self.strict = bool(strict)
        self.mc_paths = check_int(mc_paths, "mc_paths", minimum=0)
        self.mc_T = check_positive(mc_T, "mc_T")
        self.mc_dt = self.dt if mc_dt is None else check_positive(mc_dt, "mc_dt")
        self.mc_max_diverged = check_positive(mc_max_diverged, "mc_max_diverged", allow_zero=True)
        for cb in callbacks:
            if not callable(cb):
                raise ValidationError(f"callbacks must be callables, got {type(cb).__name__}")
        self.callbacks = list(callbacks)
        self.max_chunk_elements = check_int(max_chunk_elements, "max_chunk_elements")
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = torch.float64
        self._identified = False

    # ------------------------------------------------------------------ data and generators
    def _sampler(self, seed: int) -> Any:  # the states x0 ~ U(box) are fixed by the seed
        from ..data import OneStepSampler  # local import: data.py is a sibling module written in parallel

        return OneStepSampler(
            self.system,
            self.dt,
            self.n_states,
            self.n_realizations,
            seed=seed,
            max_chunk_elements=self.max_chunk_elements,
            dtype=self.dtype,
            device=self.device,
        )

    def _generator_from(
        self, inputs: Any, noise_stream: str | None = None, keep_states: bool = False
    ) -> tuple[Tensor, Tensor | None]:
        """EDMD generator ``(K, K)`` from one pass of one-step data with the given input mode (same initial states
        for every mode; noise common to all modes, or the named fresh stream when ``common_noise`` is False)."""
        from ..operators import GramAccumulator, edmd, koopman_generator

        acc = GramAccumulator(self.basis, dtype=self.dtype)
        xs: list[Tensor] = []
        chunks = self._sampler(self.seed).chunks(
            inputs=inputs, common_noise=self.common_noise, noise_stream=None if self.common_noise else noise_stream
        )
        for chunk in chunks:
            acc.update(chunk)
            if keep_states and chunk.new_states:
                xs.append(chunk.x.to(self.dtype))
        what = inputs if isinstance(inputs, (str, tuple)) else f"policy ({noise_stream or 'common noise'})"
        where = {"iteration": None, "inputs": what, "box": torch.as_tensor(self.system.box).tolist(), "dt": self.dt}
        bad = [nm for nm, M in (("G", acc.G), ("A", acc.A)) if not bool(torch.isfinite(M).all())]
        if bad:
            # finite states whose features overflow (e.g. high-degree monomials on a huge box, or a policy that
            # throws the one-step successors far out): edmd would only say "G contains NaN", a matrix the
            # caller never passed
            raise DivergenceError(
                f"KPI data for input {what}: the feature moments {' and '.join(bad)} (E[Phi Phi'], E[Phi(x) Phi(y)']) "
                f"are not finite: the basis features of the one-step data overflow (box {self.system.box}, dt "
                f"{self.dt}); use a smaller box, a lower-degree basis, or a policy that keeps the successors bounded",
                diagnosis={**where, "stage": "data", "non_finite": bad},
            )
        L = koopman_generator(edmd(acc.G, acc.A, reg=self.reg), self.dt)  # noqa: N806
        if not bool(torch.isfinite(L).all()):
            raise DivergenceError(
                f"EDMD generator for input {what} is not finite (data blew up?)",
                diagnosis={**where, "stage": "generator", "non_finite": ["L"]},
            )
        return L, (torch.cat(xs) if keep_states else None)

    def identify(self) -> None:
        """Estimate ``L0`` ``(K, K)``, ``Lg`` ``(m, K, K)`` and the sample moments. Called by :meth:`fit`."""
        L0, X = self._generator_from("zero", keep_states=True)  # noqa: N806
        assert X is not None
        Lg = [self._generator_from(("step", j))[0] - L0 for j in range(self.system.m)]  # noqa: N806
        self.L0, self.Lg, self.X = L0, torch.stack(Lg), X
        K = self.basis.K  # noqa: N806
        eye = torch.eye(K, dtype=self.dtype, device=X.device)
        # moments over the fixed sample states (the paper's "fixed data set uniformly distributed")
        self.G = self._moment(lambda phi, x: phi.T @ phi) + self.reg * eye
        self._G_chol = _cholesky(self.G, "G = E[Phi Phi'] over the sample states")
        self._check_q()
        if not self._same_basis:
            Kp = self.policy_basis.K  # noqa: N806
            gp = self._moment(lambda phi, x: self.policy_basis(x).T @ self.policy_basis(x))
            self.Gp = gp + self.reg * torch.eye(Kp, dtype=self.dtype, device=X.device)
            self._Gp_chol = _cholesky(self.Gp, "G_p = E[Phi_p Phi_p'] over the sample states")
            self.Cpv = self._moment(lambda phi, x: self.policy_basis(x).T @ phi)  # (Kp, K)
        # V(0) = Phi(0)'W = 0 and (zero_gradient) grad V(0) = J(0)'W = 0: W = N z with N an orthonormal basis of the
        # null space of the constraint rows (N = None when the rows vanish, e.g. monomials of degree >= 2)
        zero = torch.zeros(1, self.system.n, dtype=self.dtype, device=X.device)
        rows = [self.basis(zero)]
        if self.zero_gradient:
            rows.append(self.basis.jacobian(zero)[0].T)  # (n, K)
        C = torch.cat(rows)  # noqa: N806
        self._constraints = C
        if float(C.abs().max()) > 0:
            _, S, Vh = torch.linalg.svd(C)
            rank = int((S > 1e-12 * S.max()).sum())
            self._null = Vh[rank:].T.contiguous()  # (K, K - rank)
        else:
            self._null = None
        # the constant function, if representable, is an exact zero mode of every EDMD generator; remove it from
        # stability tests (it says nothing about the closed loop)
        c1 = torch.cholesky_solve(self._moment(lambda phi, x: phi.sum(0, keepdim=True).T), self._G_chol)[:, 0]
        res = self._moment(lambda phi, x: ((phi @ c1 - 1.0) ** 2).sum().reshape(1, 1))[0, 0].sqrt()
        if float(res) < 1e-8:
            Q, _ = torch.linalg.qr((c1 / c1.norm())[:, None], mode="complete")  # noqa: N806
            self._deflate = Q
        else:
            self._deflate = None
        self._identified = True

    def _moment(self, fn: Callable[[Tensor, Tensor], Tensor]) -> Tensor:
        """``(1/N) sum_batches fn(Phi(x_b), x_b)`` over the sample states."""
        out: Tensor | None = None
        for s in range(0, self.X.shape[0], _BATCH):
            x = self.X[s : s + _BATCH]
            v = fn(self.basis(x), x)
            out = v if out is None else out + v
        assert out is not None
        return out / self.X.shape[0]

    def _check_q(self) -> None:
        qx = self._moment(lambda phi, x: (phi * self.system.q(x)[:, None]).sum(0, keepdim=True).T)
        bq = torch.cholesky_solve(qx, self._G_chol)[:, 0]
        num = self._moment(lambda phi, x: ((phi @ bq - self.system.q(x)) ** 2).sum().reshape(1, 1))[0, 0]
        den = self._moment(lambda phi, x: (self.system.q(x) ** 2).sum().reshape(1, 1))[0, 0]
        rel = float((num / den.clamp_min(1e-300)).sqrt())
        if not rel <= self.q_tol:
            raise ValidationError(
                f"basis cannot represent q: relative least-squares residual {rel:.3g} > q_tol = {self.q_tol:g} "
                f"on the sample states (a quadratic cost needs the degree-2 terms)"
            )

    # ------------------------------------------------------------------ steps
    def initial_policy(self, k0: Tensor | Callable[[Tensor], Tensor] | None) -> Tensor:
        """Policy coefficients ``(Kp, m)`` from ``k0``: None (zero), a coefficient tensor ``(Kp, m)`` (``(Kp,)``
        when m = 1), or a callable ``(B, n) -> (B, m)`` fitted by least squares on the sample states."""
        Kp, m = self.policy_basis.K, self.system.m  # noqa: N806
        if k0 is None:
            return torch.zeros(Kp, m, dtype=self.dtype, device=self.X.device)
        if isinstance(k0, Tensor) and not isinstance(k0, nn.Module):
            c = k0.to(dtype=self.dtype, device=self.X.device)
            if c.dim() == 1 and m == 1:
                c = c[:, None]
            if c.shape != (Kp, m):
                raise ValidationError(f"k0 coefficients must have shape (Kp, m) = ({Kp}, {m}), got {tuple(k0.shape)}")
            if not bool(torch.isfinite(c).all()):
                raise ValidationError("k0 coefficients contain NaN or inf")
            return c.clone()
        if not callable(k0):
            raise ValidationError(f"k0 must be None, a coefficient tensor or a callable, got {type(k0).__name__}")
        u = k0(self.X)
        if not isinstance(u, Tensor):
            raise ValidationError(f"k0 must return a tensor (B, m), got {type(u).__name__}")
        u = u.to(self.dtype)
        if u.dim() == 1 and m == 1:
            u = u[:, None]
        if u.shape != (self.X.shape[0], m):
            raise ValidationError(f"k0 must map (B, n) -> (B, m = {m}), got output shape {tuple(u.shape)}")
        if not bool(torch.isfinite(u).all()):
            bad = int((~torch.isfinite(u)).any(dim=1).sum())
            raise ValidationError(f"k0 returned NaN or inf at {bad} of {u.shape[0]} sample states")
        phi_p = torch.cat([self.policy_basis(self.X[s : s + _BATCH]) for s in range(0, self.X.shape[0], _BATCH)])
        gp = phi_p.T @ phi_p / u.shape[0] + self.reg * torch.eye(Kp, dtype=self.dtype, device=u.device)
        c = torch.linalg.solve(gp, phi_p.T @ u / u.shape[0])
        rel = float((phi_p @ c - u).norm() / u.norm().clamp_min(1e-300))
        if rel > 1e-3:
            warnings.warn(
                f"k0 is not representable in the policy basis (relative residual {rel:.3g}); using its projection",
                ConvergenceWarning,
                stacklevel=2,
            )
        return c

    def _policy_values(self, coef: Tensor, x: Tensor, phi: Tensor) -> Tensor:
        """``k(x)`` ``(B, m)``."""
        return (phi if self._same_basis else self.policy_basis(x)) @ coef

    def cost_coefficients(self, coef: Tensor) -> Tensor:
        """``b`` ``(K,)``: least-squares fit of ``q + r |k|^2`` on the sample states."""
        rhs = self._moment(
            lambda phi, x: phi.T @ (self.system.q(x) + self.r * (self._policy_values(coef, x, phi) ** 2).sum(1))
        )
        return torch.cholesky_solve(rhs[:, None], self._G_chol)[:, 0]

    def projected_generator(self, coef: Tensor) -> Tensor:
        """``Lc = L0 + sum_j Pi(k_j) Lg_j`` ``(K, K)`` with ``Pi(k_j) = G^{-1} E[Phi k_j Phi']``."""
        Lc = self.L0.clone()  # noqa: N806
        for j in range(self.system.m):
            mk = self._moment(lambda phi, x, j=j: (phi * self._policy_values(coef, x, phi)[:, j : j + 1]).T @ phi)
            Lc = Lc + torch.cholesky_solve(mk, self._G_chol) @ self.Lg[j]  # noqa: N806
        return Lc

    def closed_loop_generator(self, coef: Tensor, iteration: int) -> Tensor:
        """Closed-loop generator ``(K, K)`` of ``u = Phi_p' coef``: fresh data or projection (``closed_loop``)."""
        if self.closed_loop == "projected":
            return self.projected_generator(coef)
        policy = PolynomialPolicy(self.policy_basis, coef)
        return self._generator_from(policy, noise_stream=f"kpi-policy-{iteration}")[0]

    def spectrum(self, Lc: Tensor) -> Tensor:  # noqa: N803
        """Eigenvalues of ``Lc`` (complex ``(K,)``, or ``(K-1,)`` with the constant's zero mode removed)."""
        if self._deflate is not None:
            T = self._deflate.T @ Lc @ self._deflate  # noqa: N806 -- first column ~ 0 (constant mode)
            return torch.linalg.eigvals(T[1:, 1:])
        return torch.linalg.eigvals(Lc)

    def evaluate(self, Lc: Tensor, b: Tensor, lam: float = 0.0) -> tuple[Tensor, float]:  # noqa: N803
        """Policy evaluation: ``W`` ``(K,)`` with ``(Lc - lam I) W = -b`` and ``Phi(0)'W = 0``; returns
        ``(W, relative residual)``."""
        K = Lc.shape[0]  # noqa: N806
        M = Lc - lam * torch.eye(K, dtype=Lc.dtype, device=Lc.device)  # noqa: N806
        N = self._null  # noqa: N806
        if self.evaluation == "solve":
            if N is None:
                W = _solve(M, -b)  # noqa: N806
            else:
                W = N @ torch.linalg.lstsq(M @ N, -b[:, None]).solution[:, 0]  # noqa: N806
        elif self.evaluation == "lstsq":
            R = self._G_chol.T  # noqa: N806 -- G = R'R, so (MW + b)'G(MW + b) = |R(MW + b)|^2
            A = R @ M if N is None else R @ M @ N  # noqa: N806
            z = torch.linalg.lstsq(A, -(R @ b)[:, None]).solution[:, 0]
            W = z if N is None else N @ z  # noqa: N806
        else:
            Kc = torch.eye(K, dtype=Lc.dtype, device=Lc.device) + self.dt * M  # noqa: N806
            term = b.clone()
            acc = b.clone()
            for _ in range(self.series_terms):
                term = Kc @ term
                acc = acc + term
            W = self.dt * acc  # noqa: N806
            if N is not None:  # orthogonal projection onto the constraint set
                W = N @ (N.T @ W)  # noqa: N806
        res = float((M @ W + b).norm() / b.norm().clamp_min(1e-300))
        return W, res

    def improve(self, W: Tensor) -> Tensor:  # noqa: N803
        """Policy improvement ``(Kp, m)``: ``C[:, j] = -(1/2r) Lg_j W`` (projected onto the policy basis)."""
        C = -(self.Lg @ W).T / (2.0 * self.r)  # noqa: N806 -- (K, m)
        if self._same_basis:
            return C
        return torch.cholesky_solve(self.Cpv @ C, self._Gp_chol)

    # ------------------------------------------------------------------ main loop
    def fit(
        self,
        k0: Tensor | Callable[[Tensor], Tensor] | None = None,
        callback: InfoCallback | None = None,
    ) -> KPIResult:
        """Run policy iteration from ``k0`` (None = zero policy). Returns a :class:`KPIResult`.

        Raises DivergenceError (with ``.diagnosis``) when the iteration cannot produce a stabilising, finite
        policy; ValidationError for bad input (basis cannot represent q, bad k0)."""
        if not self._identified:
            self.identify()
        callbacks = self.callbacks + ([callback] if callback is not None else [])
        coef = self.initial_policy(k0)
        values: list[Tensor] = []
        policies = [coef]
        lambdas: list[float] = []
        abscissae: list[float] = []
        changes: list[float] = []
        residuals: list[float] = []
        spectra: list[Tensor] = []
        converged = False
        sched = 0.0

        def fail(msg: str, it: int, spec: Tensor | None, lam: float) -> DivergenceError:
            return DivergenceError(msg, diagnosis={
                "iteration": it,
                "stage": "policy iteration",
                "spectrum": None if spec is None else spec.detach().cpu(),
                "spectral_abscissa": None if spec is None else float(spec.real.max()),
                "lambda": lam,
                "values": torch.stack(values) if values else None,
                "policies": torch.stack(policies),
                "lambdas": list(lambdas),
                "spectral_abscissae": list(abscissae),
            })

        for it in range(self.max_iter):
            Lc = self.closed_loop_generator(coef, it)  # noqa: N806
            if not bool(torch.isfinite(Lc).all()):
                raise fail(f"KPI iteration {it}: closed-loop generator is not finite", it, None, sched)
            spec = self.spectrum(Lc)
            s = float(spec.real.max())
            stabilising = s < 0.0
            if self.discount == "none":
                lam = 0.0
                if not stabilising and self.strict:
                    raise fail(
                        f"KPI iteration {it}: policy is not stabilising (closed-loop generator spectral abscissa "
                        f"{s:.4g} >= 0); plain policy iteration needs a stabilising policy. Use discount='auto'.",
                        it,
                        spec,
                        lam,
                    )
            else:
                if it == 0:
                    if self.lambda0 is not None:
                        sched = self.lambda0 if (self.discount == "continuation" or not stabilising) else 0.0
                    elif self.discount == "continuation":
                        sched = 3.0
                    else:
                        sched = 0.0 if stabilising else max(2.0 * s, s + self.lambda_margin)
                lam = max(sched, s + self.lambda_margin) if not stabilising else sched
            b = self.cost_coefficients(coef)
            W, res = self.evaluate(Lc, b, lam)  # noqa: N806
            if not bool(torch.isfinite(W).all()) or float(W.abs().max()) > 1e12:
                wmax = float(W.abs().max())
                raise fail(f"KPI iteration {it}: value coefficients blew up (|W|max = {wmax:.3g})", it, spec, lam)
            new_coef = self.improve(W)
            if not bool(torch.isfinite(new_coef).all()):
                raise fail(f"KPI iteration {it}: improved policy is not finite", it, spec, lam)
            change = math.inf if not values else float((W - values[-1]).norm() / max(1.0, float(W.norm())))
            values.append(W)
            policies.append(new_coef)
            lambdas.append(lam)
            abscissae.append(s)
            changes.append(change)
            residuals.append(res)
            spectra.append(spec.detach().cpu())
            info = {
                "iteration": it,
                "W": W,
                "k": new_coef,
                "change": change,
                "spectral_abscissa": s,
                "lambda": lam,
                "stabilising": stabilising,
                "residual": res,
            }
            for cb in callbacks:
                cb(info)
            coef = new_coef
            if lam == 0.0 and stabilising and change < self.tol:
                converged = True
                break
            sched = self.discount_decay * lam
            if sched < self.lambda_floor:
                sched = 0.0

        if not converged:
            if lambdas[-1] > 0.0 or abscissae[-1] >= 0.0:
                raise fail(
                    f"KPI did not reach a stabilising undiscounted policy in {self.max_iter} iterations "
                    f"(last lambda {lambdas[-1]:.4g}, spectral abscissa {abscissae[-1]:.4g})",
                    len(values) - 1,
                    spectra[-1],
                    lambdas[-1],
                )
            warnings.warn(
                f"KPI stopped at max_iter = {self.max_iter} with change {changes[-1]:.3g} >= tol = {self.tol:g}",
                ConvergenceWarning,
                stacklevel=2,
            )
        final_spec = self.spectrum(self.projected_generator(coef))
        final_s = float(final_spec.real.max())
        if final_s >= 0.0:
            raise fail(
                f"KPI: the returned policy's projected closed-loop generator is not stable (abscissa {final_s:.4g})",
                len(values),
                final_spec,
                0.0,
            )
        result = KPIResult(
            basis=self.basis,
            policy_basis=self.policy_basis,
            W=values[-1],
            policy_coef=coef,
            values=torch.stack(values),
            policies=torch.stack(policies),
            lambdas=torch.tensor(lambdas, dtype=self.dtype),
            spectral_abscissa=torch.tensor(abscissae, dtype=self.dtype),
            changes=torch.tensor(changes, dtype=self.dtype),
            residuals=torch.tensor(residuals, dtype=self.dtype),
            spectra=spectra,
            converged=converged,
            final_spectral_abscissa=final_s,
            meta={
                "closed_loop": self.closed_loop,
                "evaluation": self.evaluation,
                "discount": self.discount,
                "n_states": self.n_states,
                "n_realizations": self.n_realizations,
                "dt": self.dt,
                "common_noise": self.common_noise,
                "seed": self.seed,
            },
        )
        if self.mc_paths > 0:
            result.mc = self.monte_carlo_check(result.policy())
            if result.mc["diverged_share"] > self.mc_max_diverged:
                raise fail(
                    f"KPI: Monte Carlo check failed, {100 * result.mc['diverged_share']:.2f}% of {self.mc_paths} "
                    f"closed-loop paths diverged (allowed {100 * self.mc_max_diverged:.2f}%)",
                    len(values),
                    final_spec,
                    0.0,
                )
        return result

    def monte_carlo_check(self, policy: nn.Module) -> dict[str, float]:
        """Simulate the closed loop on the true SDE from ``x0 ~ U(box)`` (``mc_paths`` paths, horizon ``mc_T``):
        share of diverged paths, share ending within 5% of the box size of the origin, mean cost."""
        from ..data import simulate

        gen = torch.Generator(device="cpu").manual_seed(self.seed + 7919)
        box = torch.as_tensor(self.system.box, dtype=self.dtype)
        u = torch.rand(self.mc_paths, self.system.n, generator=gen, dtype=self.dtype)
        x0 = (box[:, 0] + u * (box[:, 1] - box[:, 0])).to(self.device)
        with torch.no_grad():
            sim = simulate(self.system, policy, x0, self.mc_T, self.mc_dt, seed=self.seed + 7919)
        diverged = sim.diverged.to(torch.bool)
        radius = 0.05 * float((box[:, 1] - box[:, 0]).max())
        xf = torch.nan_to_num(sim.x_final, nan=math.inf)
        near = (xf.norm(dim=1) < radius) & ~diverged
        cost = sim.cost[~diverged]
        return {
            "paths": float(self.mc_paths),
            "diverged_share": float(diverged.double().mean()),
            "near_origin_share": float(near.double().mean()),
            "mean_cost": float(cost.mean()) if cost.numel() else math.inf,
        }


def _cholesky(G: Tensor, what: str) -> Tensor:  # noqa: N803
    L, info = torch.linalg.cholesky_ex(G)  # noqa: N806
    if int(info) != 0:
        raise ValidationError(
            f"{what} is singular (basis functions linearly dependent on the data?); pass reg > 0 or more states"
        )
    return L


def _solve(M: Tensor, rhs: Tensor) -> Tensor:  # noqa: N803
    try:
        return torch.linalg.solve(M, rhs)
    except RuntimeError:  # exactly singular: fall back to the minimum-norm least-squares solution
        return torch.linalg.lstsq(M, rhs[:, None]).solution[:, 0]
