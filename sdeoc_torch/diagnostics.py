"""Checks that turn a silent failure into a message: what is wrong, with its numbers, and which option to change.

Each check is a small function of the quantities where they exist (the data moments, the estimated generators,
the returned law) and returns a :class:`Diagnostic` or None. :func:`report` warns with a
:class:`DiagnosticWarning` (which carries the record) and returns the JSON-able record
``{"code": ..., "message": ..., "values": {...}}`` that the pipelines put in ``metrics.json`` under
``"diagnostics"``. A check never changes a computed matrix.

The options a message names are written as their ``train.py`` config keys (:func:`config_key`:
``method.init_args.design.n_states``, ``method.init_args.basis.init_args.num_per_dim``); from Python the part
after ``method.init_args.`` is the option's dotted name (``design.n_states``: the ``n_states`` field of the
:class:`~sdeoc_torch.options.DataDesign` passed as ``design``). :data:`CONFIG_KEYS` lists every key a message
can name.

The thresholds (:data:`COVERAGE_MIN`, :data:`COND_MAX`, :data:`MASS_DEFECT_MAX`) sit far from what a healthy
design gives, so that a message means a real defect, not a borderline one.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from .errors import SDEOCWarning, ValidationError
from .systems import discount_of

__all__ = [
    "Diagnostic",
    "DiagnosticWarning",
    "CONFIG_KEYS",
    "COVERAGE_MIN",
    "COND_MAX",
    "MASS_DEFECT_MAX",
    "config_key",
    "report",
    "check_sample_size",
    "check_coverage",
    "relative_coverage",
    "check_gram",
    "check_mass_defect",
    "data_diagnostics",
    "kpi_remedy",
    "closed_loop_jacobian",
    "check_closed_loop",
    "pipeline_diagnostics",
]

#: a centre counts as "without data" when its sampled mass (Gram diagonal over the basis' own ``int psi_k^2``)
#: is below this fraction of the best-covered centre's: a Gaussian whose centre lies 2 widths outside the
#: sampled box keeps about 2e-3 of its (squared) mass in it, an edge bump of a box without margin about half
COVERAGE_MIN = 1e-3
#: condition number of ``G + reg I`` above which the Gram matrix counts as numerically singular (the EDMD
#: solve adds a ridge from 1e14 on)
COND_MAX = 1e12
#: largest accepted mass defect of a P-F generator without mass correction: the share of a bump's outflow rate
#: ``|M0_jj|`` that vanishes instead of reaching another bump, ``max_j |s'M0 e_j| / (s_j |M0_jj|)``
MASS_DEFECT_MAX = 0.05

#: config keys (under ``method.init_args``) the messages name -> what they set
CONFIG_KEYS: dict[str, str] = {
    "design.n_states": "initial states N of the one-step data",
    "design.n_realizations": "successors R per state",
    "design.margin": "data box = basis box widened by this many basis widths",
    "basis.init_args.num_per_dim": "RBF centres per dimension (RBFGrid, LearnedRBF)",
    "basis.init_args.scale": "basis box = the system's box scaled by this factor",
    "basis.init_args.width_factor": "RBF width as a multiple of the grid spacing",
    "estimation.reg": "ridge added to the Gram matrix",
    "estimation.mass_correction": "make the P-F generators mass-conserving",
    "program.delta": "radius of the ball B_delta left to the local law",
    "program.constraint": "'equality' or 'inequality' generator constraint",
    "program.input_bound": "bound on |u_j|",
    "solver.name": "primary cvxpy solver",
    "solver.fallbacks": "solvers tried after it",
    "solver.options": "keyword arguments per solver, e.g. {SCS: {eps: 1.0e-6}}",
    "solver.residual_tol": "accepted relative constraint residual",
    "local.radius": "half-width of the local LQR's fit box",
    "local.n_states": "states of the local LQR's data",
    "local.method": "local Riccati: stochastic, continuous or discrete",
    "local.blend_radius": "level of the local law's blend region",
    "policy_iteration.q_tol": "accepted relative residual of q in the value basis",
    "policy_iteration.max_iter": "policy-iteration budget",
    "policy_iteration.reg": "ridge added to the Gram matrices of policy iteration",
    "basis.init_args.degree": "degrees of the monomial value basis (MonomialBasis)",
    "k0": "initial policy of policy iteration",
}


def config_key(key: str) -> str:
    """``"design.n_states"`` -> ``"method.init_args.design.n_states"`` (its place in a ``train.py`` config; the
    part after ``method.init_args.`` is the option's dotted name in Python, e.g. ``DataDesign.n_states`` of a
    pipeline's ``design``)."""
    if key not in CONFIG_KEYS:
        raise ValidationError(f"{key!r} is not one of the config keys a diagnostic names: {sorted(CONFIG_KEYS)}")
    return f"method.init_args.{key}"


class DiagnosticWarning(SDEOCWarning):
    """A diagnostic check fired; ``.record`` is its JSON-able record (code, message, values)."""

    def __init__(self, message: str, record: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.record = dict(record) if record is not None else {}


@dataclass(frozen=True)
class Diagnostic:
    """One finding: ``code`` (stable identifier), ``message`` (what is wrong and what to change), ``values``
    (the numbers behind it, JSON-able)."""

    code: str
    message: str
    values: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"code": self.code, "message": self.message, "values": dict(self.values)}


def report(found: Diagnostic | None, stacklevel: int = 2) -> dict[str, Any] | None:
    """Warn with ``found`` (a :class:`DiagnosticWarning`) and return its record; None for None."""
    if found is None:
        return None
    rec = found.to_dict()
    warnings.warn(DiagnosticWarning(f"[{found.code}] {found.message}", rec), stacklevel=stacklevel + 1)
    return rec


def check_sample_size(n_states: int, n_pairs: int, K: int, remedy: str | None = None) -> Diagnostic | None:
    """Fewer data states than basis functions (``N < K``): the Gram matrix ``(1/N) sum Psi Psi'`` and the moment
    ``A`` have rank at most N, so at least ``K - N`` directions are not identified by the data (a ridge only hides
    them; more realisations per state do not help). ``n_pairs`` (the transitions ``N R``) goes in the record.
    ``remedy``: the "Change: ..." text (default: the P-F pipeline's options; :func:`kpi_remedy` for KPI)."""
    if n_states >= K:
        return None
    if remedy is None:
        remedy = (f"raise {config_key('design.n_states')} to well above K (e.g. {4 * K}), or use fewer basis "
                  f"functions ({config_key('basis.init_args.num_per_dim')}); {config_key('estimation.reg')} > 0 "
                  "only regularises")
    return Diagnostic(
        "too_few_states",
        f"{n_states} data states for K = {K} basis functions: the Gram matrix has rank <= {n_states}, so "
        f"{K - n_states} directions are not identified by the data. Change: {remedy}",
        {"n_states": int(n_states), "n_pairs": int(n_pairs), "K": int(K)})


def relative_coverage(G_diag: Tensor, norm: Tensor | None = None) -> Tensor:
    """``(K,)`` the data mass each basis function sees, ``G_kk / norm_k``, over the best-covered function's (all
    zeros when no function sees data); :func:`check_coverage` calls a function "without data" below
    :data:`COVERAGE_MIN`. G_diag, norm: as :func:`check_coverage` (any positive multiple of ``G_kk`` gives the same)."""
    d = G_diag.detach().to(torch.float64).cpu()
    if norm is not None:
        d = d / norm.detach().to(torch.float64).cpu().clamp_min(1e-300)
    top = float(d.max())
    return d / top if top > 0 else torch.zeros_like(d)


def check_coverage(G_diag: Tensor, centers: Tensor, norm: Tensor | None = None,
                   threshold: float = COVERAGE_MIN) -> Diagnostic | None:
    """Basis functions with (almost) no data: ``G_kk / norm_k`` below ``threshold`` times its largest value.

    G_diag: ``(K,)`` diagonal of the data Gram matrix ``(1/N) sum_i psi_k(x_i)^2``; centers: ``(K, n)``;
    norm: ``(K,)`` the basis' own ``int psi_k^2`` (the diagonal of :meth:`GaussianRBF.gram`), so that the ratio is
    the data density seen by each function whatever its width (default: 1). Compared with the best-covered
    function, so that a basis mostly outside the data is caught too. The message gives the count, the bounding box
    of the empty centres and the emptiest ones."""
    rel = relative_coverage(G_diag, norm)
    if not float(rel.max()) > 0:
        return Diagnostic("no_data", "the data Gram matrix is zero: no data state reaches any basis function. "
                          f"Change: the basis box ({config_key('basis.init_args.scale')}) or the data box "
                          f"({config_key('design.margin')}) so that they overlap", {"K": int(rel.numel())})
    empty = rel < threshold
    count = int(empty.sum())
    if count == 0:
        return None
    c = centers.detach().to(torch.float64).cpu()
    box = [[float(lo), float(hi)] for lo, hi in zip(c[empty].amin(dim=0), c[empty].amax(dim=0), strict=True)]
    box_txt = " x ".join(f"[{lo:.3g}, {hi:.3g}]" for lo, hi in box)
    worst = torch.argsort(rel)[: min(3, count)]
    examples = ", ".join("(" + ", ".join(f"{v:.3g}" for v in c[k].tolist()) + ")" for k in worst.tolist())
    return Diagnostic(
        "empty_basis_functions",
        f"{count} of {rel.numel()} basis functions have almost no data (sampled mass < {threshold:g} of the best "
        f"covered one; least {float(rel.min()):.2e}, e.g. centres {examples}), centres within {box_txt}: their "
        f"generator columns are guessed, not estimated. Change: widen the data box ({config_key('design.margin')}), "
        f"shrink the basis box ({config_key('basis.init_args.scale')}) or widen the functions "
        f"({config_key('basis.init_args.width_factor')})",
        {"count": count, "K": int(rel.numel()), "threshold": threshold, "min_relative_mass": float(rel.min()),
         "centre_box": box, "empty_index": empty.nonzero().reshape(-1).tolist()})


def check_gram(G: Tensor, reg: float = 0.0, n_states: int | None = None, cond_max: float = COND_MAX,
               remedy: str | None = None) -> Diagnostic | None:
    """A numerically singular data Gram matrix: ``cond(G + reg I) > cond_max``. The message gives the numerical
    rank (eigenvalues above ``K eps`` times the largest), the condition number and a ridge that repairs it;
    ``remedy``: the "Change: ..." text after that ridge (default: the P-F pipeline's options)."""
    Gs = 0.5 * (G + G.transpose(-1, -2)).detach().to(torch.float64)
    K = Gs.shape[-1]
    ev = torch.linalg.eigvalsh(Gs + reg * torch.eye(K, dtype=torch.float64, device=Gs.device))
    hi, lo = float(ev[-1]), float(ev[0])
    if hi <= 0:
        cond = math.inf
    else:
        cond = hi / lo if lo > 0 else math.inf
    if cond <= cond_max:
        return None
    rank = int((ev > hi * K * torch.finfo(torch.float64).eps).sum()) if hi > 0 else 0
    data = "" if n_states is None else f" from N = {n_states} states"
    suggest = max(1e-8 * hi, 1e-300)  # cond about 1e8: far from singular, a small bias
    if remedy is None:
        remedy = (f"{config_key('estimation.reg')} = {suggest:.1g} (1e-8 times the largest eigenvalue), fewer or "
                  f"wider basis functions ({config_key('basis.init_args.num_per_dim')}, "
                  f"{config_key('basis.init_args.width_factor')}), or more data ({config_key('design.n_states')})")
    return Diagnostic(
        "singular_gram",
        f"the data Gram matrix (K = {K}{data}) is numerically singular: rank {rank} of {K}, cond(G + reg I) = "
        f"{cond:.3g} > {cond_max:.1g} with reg = {reg:g}; a ridge of {suggest:.1g} repairs it. Change: {remedy}",
        {"K": K, "rank": rank, "cond": cond, "reg": float(reg), "eig_max": hi, "eig_min": lo,
         "n_states": n_states, "suggested_reg": suggest})


def check_mass_defect(M0: Tensor, mass: Tensor, threshold: float = MASS_DEFECT_MAX) -> Diagnostic | None:
    """A P-F generator that does not conserve mass (checked when the mass correction is off).

    ``defect_j = (s'M0)_j / s_j`` is the rate at which mass at ``psi_j`` vanishes (``s = int Psi``); relative to
    the bump's outflow rate ``|M0_jj|`` it is the share of its outflow that leaves the model (through the edge of
    the sampled box, where no data say where it goes) -- a free exit the density program exploits."""
    M = M0.detach().to(torch.float64)
    s = mass.detach().to(M)
    defect = (s @ M) / s
    scale = M.diagonal().abs().clamp_min(1e-300)
    rel = (defect.abs() / scale)
    worst = float(rel.max())
    if not worst > threshold:
        return None
    j = int(rel.argmax())
    leaking = int((rel > threshold).sum())
    return Diagnostic(
        "mass_defect",
        f"the P-F generator is not mass-conserving: in {leaking} of {M.shape[0]} columns more than "
        f"{threshold:g} of the outflow vanishes (worst column {j}: {worst:.3g}; max |s'M0| = "
        f"{float((s @ M).abs().max()):.3g}), a free exit the density program exploits. Change: "
        f"{config_key('estimation.mass_correction')}: true, or widen the data box ({config_key('design.margin')})",
        {"leaking_columns": leaking, "worst_column": j, "worst_relative_defect": worst, "threshold": threshold,
         "mass_defect_max": float((s @ M).abs().max())})


def data_diagnostics(G: Tensor, basis: Any, *, n_states: int, n_pairs: int, reg: float = 0.0,
                     Lam: Tensor | None = None) -> list[Diagnostic]:
    """The checks of the data moments: :func:`check_sample_size`, :func:`check_coverage` (bases with
    ``centers``), :func:`check_gram`. ``G`` ``(K, K)``: the data Gram matrix; ``Lam``: the basis Gram matrix."""
    K = int(G.shape[-1])
    out = [check_sample_size(n_states, n_pairs, K)]
    centers = getattr(basis, "centers", None)
    if isinstance(centers, Tensor) and centers.dim() == 2 and centers.shape[0] == K:
        out.append(check_coverage(G.diagonal(), centers, None if Lam is None else Lam.diagonal()))
    out.append(check_gram(G, reg, n_states))
    return [d for d in out if d is not None]


def kpi_remedy(K: int) -> str:
    """The "Change: ..." text of :func:`check_sample_size` and :func:`check_gram` for Koopman policy iteration
    (``K`` value functions): its ridge, its design and its (monomial) value basis."""
    return (f"{config_key('policy_iteration.reg')} > 0, more states ({config_key('design.n_states')}, e.g. "
            f"{4 * K}), or a smaller value basis ({config_key('basis.init_args.degree')})")


def _closed_loop(system: Any, controller: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    def drift(x: Tensor) -> Tensor:
        u = controller(x)
        return system.f(x) + (system.g(x) @ u.to(x).unsqueeze(-1)).squeeze(-1)

    return drift


def closed_loop_jacobian(system: Any, controller: Callable[[Tensor], Tensor]) -> tuple[Tensor, str]:
    """``(J (n, n), how)``: the Jacobian of the closed-loop drift ``f(x) + g(x) u(x)`` at ``x = 0``.

    By autograd where the law is differentiable at 0 with a finite result ("autograd"); else (a law that is not
    differentiable there, e.g. a blended law whose local density is infinite at 0) by central differences with
    step ``1e-6`` times the box's half-width ("central differences")."""
    n = int(system.n)
    drift = _closed_loop(system, controller)
    x0 = torch.zeros(1, n, dtype=torch.float64, requires_grad=True)
    try:
        with torch.enable_grad():
            y = drift(x0)
            if y.requires_grad:
                rows = [torch.autograd.grad(y[0, i], x0, retain_graph=True, allow_unused=True)[0] for i in range(n)]
                if all(r is not None for r in rows):
                    J = torch.cat([r for r in rows if r is not None]).detach()
                    if bool(torch.isfinite(J).all()):
                        return J, "autograd"
    except RuntimeError:  # a law that autograd cannot differentiate (an in-place op, integer steps, ...)
        pass
    box = torch.as_tensor(system.box, dtype=torch.float64)
    h = 1e-6 * float((0.5 * (box[:, 1] - box[:, 0])).max())
    E = h * torch.eye(n, dtype=torch.float64)
    with torch.no_grad():
        J = ((drift(E) - drift(-E)) / (2 * h)).T  # column j: d drift / d x_j
    return J.detach(), "central differences"


def check_closed_loop(system: Any, controller: Callable[[Tensor], Tensor],
                      remedies: str | None = None) -> Diagnostic | None:
    """A law that does not stabilise the origin: the spectral abscissa ``a`` (largest real part of the
    eigenvalues) of the closed loop's linearisation at 0 (:func:`closed_loop_jacobian`) is ``>= gamma / 2``.

    Threshold: with discount ``gamma`` (``system.discount``, default 0) the cost is ``E int e^{-gamma t} (q +
    r |u|^2) dt``; near 0 the linearised state grows like ``e^{a t}`` and a quadratic ``q`` like ``e^{2 a t}``,
    so the integrand behaves like ``e^{(2 a - gamma) t}``: the cost is finite iff ``a < gamma / 2`` (for
    ``gamma = 0``: iff the linearisation is asymptotically stable). The optimal law passes: near 0 it is the LQR
    of the linearisation for ``A - (gamma / 2) I``, whose closed loop ``A - B K - (gamma / 2) I`` is Hurwitz, i.e.
    ``a < gamma / 2``. ``remedies``: the options to name (default:
    the P-F pipeline's local LQR and ``program.delta``). A law that is not finite at 0 fires as well."""
    gamma = discount_of(system)
    J, how = closed_loop_jacobian(system, controller)
    limit = 0.5 * gamma
    if remedies is None:
        remedies = (f"the local LQR near 0 ({config_key('local.radius')}, {config_key('local.n_states')}, "
                    f"{config_key('local.method')}, {config_key('local.blend_radius')}) or the region left to it "
                    f"({config_key('program.delta')})")
    values: dict[str, Any] = {"discount": gamma, "threshold": limit, "jacobian": J.tolist(), "how": how}
    if not bool(torch.isfinite(J).all()):
        return Diagnostic("law_not_finite_at_origin", f"the returned law is not finite near x = 0 (its closed-loop "
                          f"Jacobian by {how} has NaN or inf). Change: {remedies}", values)
    eig = torch.linalg.eigvals(J)
    a = float(eig.real.max())
    values.update(spectral_abscissa=a, eigenvalues_real=eig.real.tolist(), eigenvalues_imag=eig.imag.tolist())
    if a < limit:
        return None
    cond = ("a >= 0: not asymptotically stable" if gamma == 0 else
            f"a >= gamma / 2 = {limit:g}: the state leaves the origin faster than the discount forgives")
    return Diagnostic(
        "not_stabilising_at_origin",
        f"the returned law does not stabilise the origin: the closed-loop linearisation at 0 ({how}) has spectral "
        f"abscissa a = {a:.4g} ({cond}; the linearised cost is infinite). Change: {remedies}", values)


def _kpi_remedies() -> str:
    return (f"the policy-iteration budget ({config_key('policy_iteration.max_iter')}), the initial policy "
            f"({config_key('k0')}: lqr), or a value basis with the linearisation's quadratic terms")


def _take_records(node: Any, out: list[dict[str, Any]]) -> None:
    """Move the records that stages left under a nested ``"diagnostics"`` list into ``out``."""
    if not isinstance(node, dict):
        return
    for key, value in list(node.items()):
        if key == "diagnostics" and isinstance(value, list):
            out.extend(dict(r) for r in value if isinstance(r, Mapping) and "code" in r)
            del node[key]
        else:
            _take_records(value, out)


def pipeline_diagnostics(pipeline: Any, system: Any) -> list[dict[str, Any]]:
    """Every diagnostic record of a finished method run, for ``metrics["diagnostics"]``: the records its stages
    left in ``pipeline.metrics`` (moved from their section), then :func:`check_closed_loop` of
    ``pipeline.controller`` (warned here)."""
    records: list[dict[str, Any]] = []
    _take_records(pipeline.metrics, records)
    if getattr(pipeline, "controller", None) is None:
        return records
    remedies = _kpi_remedies() if getattr(pipeline, "name", "") == "kpi" else None
    try:
        found = check_closed_loop(system, pipeline.controller, remedies)
    except (RuntimeError, ValueError, TypeError, NotImplementedError) as e:  # a user's system or law: note, go on
        records.append({"code": "closed_loop_unchecked", "message": f"the closed loop at 0 was not checked: "
                        f"{type(e).__name__}: {e}", "values": {}})
        return records
    rec = report(found, stacklevel=2)
    if rec is not None:
        records.append(rec)
    return records
