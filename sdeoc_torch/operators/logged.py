"""Control generators from logged transitions: one successor per state, inputs chosen by the plant, not by us.

For a control-affine SDE the Koopman generator under a constant input ``u`` is ``L_u = L_0 + sum_j u_j L_j``, so
a log of N transitions ``(x_i, u_i) -> y_i`` of step ``dt`` (any inputs, any states, one successor each) gives
``L_0`` and the ``L_j`` by one least-squares regression (gEDMD with control): with ``psi`` the basis ``(K,)``,

    z_i = [psi(x_i), u_i1 psi(x_i), ..., u_im psi(x_i)]        ((m + 1) K regressors),
    d_i = (psi(y_i) - psi(x_i)) / dt                           (estimator "edmd"), or
    d_i = (J(x_i) e_i + 1/2 H(x_i) : e_i e_i') / dt,  e_i = y_i - x_i   (estimator "gedmd", Ito-Taylor form),
    [L_0; L_1; ...; L_m] = (E[z z'] + reg I)^-1 E[z d'],

so that ``psi(x)' (L_0 + sum_j u_j L_j) c`` approximates ``L_u (psi'c)(x)``. What one successor per state estimates:
``E[psi(y) - psi(x) | x, u] / dt = L_u psi(x) + O(dt)`` holds the drift term ``b . grad psi`` *and* the diffusion
term ``1/2 a : H psi`` of Ito's formula together -- the second-order term sits inside the expected increment, so
nothing is dropped and no per-state covariance is needed (the "gedmd" form keeps it as ``1/2 H : e e' / dt``, whose
mean is ``1/2 H : a + O(dt)``). Both forms have an ``O(dt)`` bias (the semigroup over one step is not its
generator) and a Monte Carlo error that falls like ``1 / sqrt(N dt)`` for the drift.

The sums are streamed in chunks into float64 accumulators (:class:`TransitionAccumulator`, exactly mergeable),
so the memory does not grow with N. The P-F forms on density coefficients are the duals ``Lam^-1 L' Lam``
(``Lam = basis.gram()``) exactly as the designed-data estimators produce them, and the mass correction is
:func:`~sdeoc_torch.operators.mass_correct` with ``basis.integral()``.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from typing import Any

import torch

from .._validation import check_int, check_positive
from ..errors import IllConditionedWarning, ValidationError
from ..options import EstimationOptions
from .edmd import pf_from_koopman
from .generators import TransferGenerators, _spec_of, mass_correct
from .gram import _is_plain_rbf

__all__ = ["LOGGED_ESTIMATORS", "TransitionAccumulator", "generators_from_transitions", "solve_transition_moments"]

#: the regression targets from one successor per state (see the module docstring)
LOGGED_ESTIMATORS = ("edmd", "gedmd")
_WARN_COND = 1e10  # as edmd: above this the stacked Gram earns an IllConditionedWarning
_MAX_COND = 1e14  # above this (float64 has ~16 digits) the stacked Gram counts as rank deficient


class TransitionAccumulator:
    """Streaming sums of the regression of :mod:`~sdeoc_torch.operators.logged`, float64, exactly mergeable.

    Args:
        basis: ``(B, n) -> (B, K)`` module (with ``jacobian`` and ``hessian`` for ``estimator="gedmd"``).
        m: number of inputs. dt: the step of the log (> 0).
        estimator: "edmd" (finite difference of the features) or "gedmd" (Ito-Taylor form), see the module.
        max_elements: bound on the entries of one block's regressors (working memory).

    Attributes: ``C`` ``((m + 1) K, (m + 1) K)`` ``sum w z z' / sum w``; ``D`` ``((m + 1) K, K)`` ``sum w z d' / sum w``
    (``w``: the transitions' regression weights, 1 unless given); ``n_pairs`` (N); ``weight_sum``; ``K``.
    """

    def __init__(self, basis: Any, m: int, dt: float, estimator: str = "edmd", max_elements: int = 2**22) -> None:
        if not callable(basis):
            raise ValidationError(f"basis must be callable (B, n) -> (B, K), got {type(basis).__name__}")
        if estimator not in LOGGED_ESTIMATORS:
            raise ValidationError(f"estimator for logged transitions must be one of {LOGGED_ESTIMATORS}, got "
                                  f"{estimator!r} (the NSDMD estimators fit designed input modes one by one)")
        if estimator == "gedmd":
            for attr in ("jacobian", "hessian"):
                if not callable(getattr(basis, attr, None)):
                    raise ValidationError(f"estimator 'gedmd' needs basis.{attr}(x); use estimator 'edmd' for "
                                          f"{type(basis).__name__}")
        self.basis = basis
        self.m = check_int(m, "m")
        self.dt = check_positive(dt, "dt")
        self.estimator = estimator
        self.max_elements = check_int(max_elements, "max_elements")
        self.K: int | None = int(basis.K) if hasattr(basis, "K") else None
        self.S_zz: torch.Tensor | None = None
        self.S_zd: torch.Tensor | None = None
        self.n_pairs = 0
        self.weight_sum = 0.0

    def _check(self, x: torch.Tensor, u: torch.Tensor, y: torch.Tensor) -> None:
        for t, nm in ((x, "x"), (u, "u"), (y, "y")):
            if not isinstance(t, torch.Tensor) or not t.is_floating_point() or t.dim() != 2:
                raise ValidationError(f"{nm} must be a 2-D floating torch.Tensor (rows = transitions), got "
                                      f"{getattr(t, 'shape', type(t).__name__)}")
        if not x.shape[0] == u.shape[0] == y.shape[0] or x.shape != y.shape:
            raise ValidationError(f"x (B, n), u (B, m) and y (B, n) must match, got {tuple(x.shape)}, "
                                  f"{tuple(u.shape)}, {tuple(y.shape)}")
        if u.shape[1] != self.m:
            raise ValidationError(f"u must have m = {self.m} columns, got {u.shape[1]}")
        for t, nm in ((x, "x"), (u, "u"), (y, "y")):
            if not bool(torch.isfinite(t).all()):
                raise ValidationError(f"{nm} holds NaN or inf: remove those transitions from the log")

    def _targets(self, x: torch.Tensor, y: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
        """``d`` ``(B, K)`` of the estimator (the module docstring)."""
        if self.estimator == "edmd":
            return (self.basis(y).to(torch.float64) - P) / self.dt
        e = (y - x).to(torch.float64)
        if _is_plain_rbf(self.basis):
            return _rbf_ito_taylor(self.basis, x.to(torch.float64), e, P) / self.dt
        J = self.basis.jacobian(x).to(torch.float64)  # (B, K, n)
        H = self.basis.hessian(x).to(torch.float64)  # (B, K, n, n)
        return (torch.einsum("bkn,bn->bk", J, e) + 0.5 * torch.einsum("bkij,bi,bj->bk", H, e, e)) / self.dt

    @torch.no_grad()
    def update(self, x: torch.Tensor, u: torch.Tensor, y: torch.Tensor, weight: torch.Tensor | None = None) -> None:
        """Add transitions ``x`` ``(B, n)``, ``u`` ``(B, m)``, ``y`` ``(B, n)``, each with the regression weight
        ``weight`` ``(B,)`` (>= 0; None: 1)."""
        self._check(x, u, y)
        if weight is not None:
            weight = torch.as_tensor(weight, dtype=torch.float64, device=x.device).reshape(-1)
            if weight.shape[0] != x.shape[0] or not bool(((weight >= 0) & torch.isfinite(weight)).all()):
                raise ValidationError(f"weight must be ({x.shape[0]},) finite values >= 0")
        n = x.shape[1]
        per_row = (self.K or 1) * (self.m + 1 + (n * n if self.estimator == "gedmd" else 0))
        rows = max(1, self.max_elements // per_row)
        for r0 in range(0, x.shape[0], rows):
            xb, ub, yb = x[r0:r0 + rows], u[r0:r0 + rows].to(torch.float64), y[r0:r0 + rows]
            P = self.basis(xb).to(torch.float64)
            if P.dim() != 2 or P.shape[0] != xb.shape[0] or (self.K is not None and P.shape[1] != self.K):
                raise ValidationError(f"basis must map (B, n) -> (B, K = {self.K}); got {tuple(P.shape)}")
            K = self.K = P.shape[1]
            z = torch.cat([P, (ub.unsqueeze(2) * P.unsqueeze(1)).reshape(P.shape[0], self.m * K)], dim=1)
            d = self._targets(xb, yb, P)
            if weight is not None:
                root = weight[r0:r0 + rows].sqrt().unsqueeze(1)
                z, d = z * root, d * root
            if self.S_zz is None or self.S_zd is None:
                self.S_zz = torch.zeros(z.shape[1], z.shape[1], dtype=torch.float64, device=z.device)
                self.S_zd = torch.zeros(z.shape[1], K, dtype=torch.float64, device=z.device)
            self.S_zz.addmm_(z.t(), z)
            self.S_zd.addmm_(z.t(), d)
        self.n_pairs += x.shape[0]
        self.weight_sum += float(x.shape[0]) if weight is None else float(weight.sum())

    def _ready(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self.S_zz is None or self.S_zd is None or self.n_pairs == 0:
            raise ValidationError("TransitionAccumulator has no transitions yet (call update first)")
        return self.S_zz, self.S_zd

    @property
    def C(self) -> torch.Tensor:
        """``((m + 1) K, (m + 1) K)`` ``(1/N) sum z z'`` (symmetric)."""
        S = self._ready()[0] / self.weight_sum
        return 0.5 * (S + S.t())

    @property
    def D(self) -> torch.Tensor:
        """``((m + 1) K, K)`` ``(1/N) sum z d'``."""
        return self._ready()[1] / self.weight_sum

    def merge(self, other: TransitionAccumulator) -> TransitionAccumulator:
        """Add another accumulator's sums into this one (in place; returns self): same m, dt, estimator, K."""
        if not isinstance(other, TransitionAccumulator):
            raise ValidationError(f"other must be a TransitionAccumulator, got {type(other).__name__}")
        mine, theirs = (self.m, self.dt, self.estimator), (other.m, other.dt, other.estimator)
        if mine != theirs:
            raise ValidationError(f"cannot merge accumulators with (m, dt, estimator) {mine} and {theirs}")
        if other.S_zz is None or other.S_zd is None:
            return self
        if self.S_zz is None or self.S_zd is None:
            self.K, self.S_zz, self.S_zd = other.K, other.S_zz.clone(), other.S_zd.clone()
        elif other.K != self.K:
            raise ValidationError(f"cannot merge accumulators with K = {self.K} and K = {other.K}")
        else:
            self.S_zz += other.S_zz.to(self.S_zz)
            self.S_zd += other.S_zd.to(self.S_zd)
        self.n_pairs += other.n_pairs
        self.weight_sum += other.weight_sum
        return self

    def solve(self, reg: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
        """``(L0 (K, K), Lg (m, K, K), diagnostics)``: :func:`solve_transition_moments` of these sums."""
        return solve_transition_moments(self.C, self.D, self.m, reg, n_pairs=self.n_pairs)


def _rbf_ito_taylor(basis: Any, x: torch.Tensor, e: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """``J(x) e + 1/2 e'H(x) e`` ``(B, K)`` of a Gaussian RBF basis in closed form, without its ``(B, K, n, n)``
    Hessian: with ``a_k = W_k (x - c_k)``, ``W_k = diag(1 / s_k^2)``, ``J_k e = -psi_k a_k'e`` and
    ``e'H_k e = psi_k ((a_k'e)^2 - e'W_k e)``; ``a_k'e`` and ``e'W_k e`` are ``(B, 2n) x (2n, K)`` products."""
    c = basis.centers.detach().to(dtype=torch.float64, device=x.device)
    w = basis.widths.detach().to(dtype=torch.float64, device=x.device).reciprocal().square()  # (K, n)
    ref = 0.5 * (c.amax(dim=0) + c.amin(dim=0))  # shift: a_k'e depends on x - c only; keeps the terms small
    ae = torch.cat([(x - ref) * e, e], dim=1) @ torch.cat([w, -(c - ref) * w], dim=1).t()  # (B, K)
    ewe = (e * e) @ w.t()
    return P * (0.5 * (ae * ae - ewe) - ae)


def solve_transition_moments(C: torch.Tensor, D: torch.Tensor, m: int, reg: float = 0.0, *,
                             n_pairs: int | None = None) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """``(L0 (K, K), Lg (m, K, K), diagnostics)`` from ``C = E[z z']`` ``((m + 1) K, (m + 1) K)`` and
    ``D = E[z d']`` ``((m + 1) K, K)``: ``[L0; Lg_1; ...] = (C + reg I)^-1 D`` by Cholesky.

    Raises ValidationError when ``n_pairs < (m + 1) K`` (fewer transitions than unknowns per observable) or when
    ``C + reg I`` with a given ``reg > 0`` is rank deficient (condition number above 1e14, as float64 resolves
    it); with ``reg = 0`` a rank-deficient ``C`` gets the smallest ridge that brings its condition number to 1e10
    (``lambda_max / 1e10``, with an IllConditionedWarning; ``diagnostics["reg_auto"]``). Warns
    (IllConditionedWarning) above 1e10. diagnostics: ``cond`` (of the matrix solved)."""
    m = check_int(m, "m")
    reg = check_positive(reg, "reg", allow_zero=True)
    if (C.dim() != 2 or C.shape[0] != C.shape[1] or C.shape[0] % (m + 1)
            or D.shape != (C.shape[0], C.shape[0] // (m + 1))):
        raise ValidationError(f"C must be ((m + 1) K, (m + 1) K) and D ((m + 1) K, K) with m = {m}, got "
                              f"{tuple(C.shape)} and {tuple(D.shape)}")
    size = C.shape[0]
    K = size // (m + 1)
    if n_pairs is not None:
        _check_count(n_pairs, K, m)
    eye = torch.eye(size, dtype=torch.float64, device=C.device)
    Cs = C.to(torch.float64) + reg * eye
    ev = torch.linalg.eigvalsh(Cs)
    cond = float(ev[-1] / ev[0]) if float(ev[0]) > 0 else float("inf")
    diag: dict[str, Any] = {}
    silent = [j for j in range(m) if not float(C[(j + 1) * K:(j + 2) * K].abs().max()) > 0]
    if silent:
        raise ValidationError(f"input(s) {silent} are zero in every transition of the log, so it carries nothing "
                              "about their effect (their L_j cannot be estimated): log transitions whose inputs vary")
    if not cond <= _MAX_COND and reg == 0.0:
        # no ridge asked for and none would do without one: the smallest that brings cond to the warning level
        diag["reg_auto"] = float(ev[-1]) / _WARN_COND
        warnings.warn(f"the stacked Gram E[z z'] of z = [psi(x), u_j psi(x)] ((m + 1) K = {size}) is rank "
                      f"deficient (cond = {cond:.3e}): the regression uses the ridge {diag['reg_auto']:.3e} "
                      f"(lambda_max / {_WARN_COND:g}); set estimation.reg to choose another", IllConditionedWarning,
                      stacklevel=3)
        Cs = Cs + diag["reg_auto"] * eye
        ev = torch.linalg.eigvalsh(Cs)
        cond = float(ev[-1] / ev[0]) if float(ev[0]) > 0 else float("inf")
    if not cond <= _MAX_COND:
        raise ValidationError(
            f"the stacked Gram E[z z'] of z = [psi(x), u_j psi(x)] ((m + 1) K = {size}) is rank deficient: "
            f"cond = {cond:.3e} with reg = {reg:g}. Use more transitions (covering the box), inputs that vary "
            "independently of the state, fewer basis functions, or a larger estimation.reg")
    if cond > _WARN_COND and "reg_auto" not in diag:  # the automatic ridge warned already
        warnings.warn(f"the stacked Gram E[z z'] is ill-conditioned: cond = {cond:.3e} with reg = {reg:g}",
                      IllConditionedWarning, stacklevel=3)
    W = torch.cholesky_solve(D.to(torch.float64), torch.linalg.cholesky(Cs))  # ((m + 1) K, K)
    return W[:K].contiguous(), W[K:].reshape(m, K, K).contiguous(), {"cond": cond, **diag}


def _check_count(N: int, K: int, m: int) -> None:
    if N < (m + 1) * K:
        raise ValidationError(f"N = {N} transitions are too few for K = {K} basis functions and m = {m} inputs: the "
                              f"regression on [psi, u_j psi] has (m + 1) K = {(m + 1) * K} unknowns per observable; "
                              "log more transitions or use fewer basis functions")


def _chunks(data: Any, size: int) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    if callable(getattr(data, "chunks", None)):
        yield from data.chunks(size)
        return
    for s in range(0, int(data.x.shape[0]), size):
        yield data.x[s:s + size], data.u[s:s + size], data.y[s:s + size]


def _check_data(data: Any) -> tuple[int, int, float]:
    """``(N, m, dt)`` of a transition log (x (N, n), u (N, m), y (N, n), dt)."""
    for attr in ("x", "u", "y", "dt"):
        if not hasattr(data, attr):
            raise ValidationError(f"data must be transition data with x (N, n), u (N, m), y (N, n) and dt "
                                  f"(sdeoc_torch.transitions.TransitionData); missing {attr!r}")
    u = data.u
    if not isinstance(u, torch.Tensor) or u.dim() != 2:
        raise ValidationError(f"data.u must be a (N, m) tensor, got {getattr(u, 'shape', type(u).__name__)}")
    return int(data.x.shape[0]), int(u.shape[1]), check_positive(data.dt, "data.dt")


def _from_recipe(options: Any, name: str) -> bool:
    """Whether ``options.name`` was filled by its recipe rather than given (False for options without recipes)."""
    filled = getattr(options, "recipe_filled", None)
    return bool(filled(name)) if callable(filled) else False


def _pf_forms(L0: torch.Tensor, Lg: torch.Tensor, basis: Any, correct: bool,
              diag: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """The P-F generators on density coefficients (as the designed-data estimators give them), mass-corrected."""
    if not callable(getattr(basis, "gram", None)):
        raise ValidationError(f"P-F generators need the basis Gram matrix Lam = ∫ Psi Psi' (basis.gram()), which "
                              f"{type(basis).__name__} lacks: use kind='koopman' or a basis with gram()")
    Lam = basis.gram().detach().to(dtype=torch.float64, device=L0.device)
    M = pf_from_koopman(torch.cat([L0.unsqueeze(0), Lg]), Lam)  # linear: Mg_j = Lam^-1 Lg_j' Lam
    M0, Mg = M[0], M[1:]
    if correct:
        mass = basis.integral().detach().to(dtype=torch.float64, device=L0.device)
        diag["mass_defect_before"] = float((mass @ M0).abs().max())
        M0, Mg = mass_correct(M0, mass), mass_correct(Mg, mass)
    return M0, Mg


def generators_from_transitions(data: Any, basis: Any, *, kind: str = "pf",
                                estimation: EstimationOptions | None = None,
                                chunk_size: int = 65536, weights: torch.Tensor | None = None) -> TransferGenerators:
    """Control generators from a log of transitions (the regression of :mod:`~sdeoc_torch.operators.logged`).

    data: transitions with ``x`` ``(N, n)``, ``u`` ``(N, m)``, ``y`` ``(N, n)`` tensors and ``dt``
    (:class:`~sdeoc_torch.transitions.TransitionData`; its ``chunks(size)`` is used when present). basis:
    ``(B, n) -> (B, K)`` module (``gram()`` for kind "pf", ``integral()`` for the mass correction,
    ``jacobian``/``hessian`` for estimator "gedmd"). kind: "pf" (``M0``, ``Mg`` on density coefficients, the
    duals ``Lam^-1 L' Lam``) or "koopman" (``L0``, ``Lg``). estimation: the estimator ("edmd": finite difference,
    or "gedmd": Ito-Taylor form), ``reg`` (Tikhonov term on the stacked Gram) and ``mass_correction`` (kind "pf").
    chunk_size: transitions per streamed chunk. weights: ``(N,)`` regression weights of the transitions in the
    order of ``data`` (None: equal), e.g. :func:`~sdeoc_torch.transitions.uniformising_weights`.

    Returns :class:`TransferGenerators` (``metadata["n_transitions"]``, ``["diagnostics"]["cond"]``). Raises
    ValidationError when N < (m + 1) K or the stacked Gram is rank deficient (the message says what to change).
    """
    estimation = EstimationOptions() if estimation is None else estimation
    if not isinstance(estimation, EstimationOptions):
        raise ValidationError(f"estimation must be an EstimationOptions, got {type(estimation).__name__}")
    if estimation.generators != "data":
        raise ValidationError("generators_from_transitions estimates from data (estimation.generators = 'data')")
    if kind not in ("pf", "koopman"):
        raise ValidationError(f"kind must be 'pf' or 'koopman', got {kind!r}")
    correct = bool(estimation.mass_correction) and kind == "pf"
    if estimation.mass_correction and kind != "pf" and not _from_recipe(estimation, "mass_correction"):
        raise ValidationError("mass correction applies to P-F generators (kind 'pf'): set "
                              "estimation.mass_correction = False for kind 'koopman'")
    N, m, dt = _check_data(data)
    acc = TransitionAccumulator(basis, m, dt, str(estimation.estimator))
    if acc.K is not None:  # before the data pass
        _check_count(N, acc.K, m)
    if weights is not None and int(torch.as_tensor(weights).numel()) != N:
        raise ValidationError(f"weights must have one entry per transition (N = {N})")
    start = 0
    for x, u, y in _chunks(data, check_int(chunk_size, "chunk_size")):
        acc.update(x, u, y, None if weights is None else weights[start:start + x.shape[0]])
        start += x.shape[0]
    L0, Lg, diag = acc.solve(estimation.reg)
    M0, Mg = (L0, Lg) if kind == "koopman" else _pf_forms(L0, Lg, basis, correct, diag)
    meta = {"data": "transitions", "n_transitions": N, "n_states": N, "reg": estimation.reg,
            "weighted": weights is not None, "mass_correction": correct, "diagnostics": diag}
    return TransferGenerators(M0=M0, Mg=Mg, kind=kind, dt=dt,
                              estimator=f"{estimation.estimator}_transitions"
                              + ("+mass" if correct else ""),
                              basis_spec=_spec_of(basis), metadata=meta)

