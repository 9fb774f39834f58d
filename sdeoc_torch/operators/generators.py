"""Control generators ``M0``, ``Mg_j`` (P-F) or ``L0``, ``Lg_j`` (Koopman) estimated from one-step data.

Convention (the whole library): a density is ``rho = Psi'v``; under ``u = sum_j u_j e_j`` the
closed-loop P-F generator acts on coefficients as ``M0 v + sum_j Mg_j w_j`` with ``Psi'w_j = u_j rho``.
``M1_j = (P1_j - I)/dt`` is estimated from data with the unit step ``u = e_j`` and ``Mg_j = M1_j - M0``
(paper correction 4, docs/THEORY.md#correction-4: the program needs ``M1 - M0``).
Koopman: observables ``phi = Psi'c``, ``L0 = (K0 - I)/dt``,
``Lg_j = L1_j - L0``.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from .._validation import check_positive
from ..bases import basis_from_spec
from ..diagnostics import Diagnostic, check_mass_defect, data_diagnostics, report
from ..errors import ArtifactError, ValidationError
from ..options import EXCITATIONS, DataDesign, EstimationOptions, NSDMDOptions
from ..safetensors_io import read_safetensors, sniff_safetensors, write_safetensors
from ..sources import design_sampler, resolve_design
from .estimators import ESTIMATORS, Estimator, check_contract, get_estimator
from .gedmd import GeneratorAccumulator
from .gram import GramAccumulator

__all__ = [
    "ESTIMATORS",
    "TransferGenerators",
    "estimate_generators",
    "design_moments",
    "generators_from_accumulators",
    "generators_from_grams",
    "make_accumulators",
    "mass_correct",
    "unit_step_moments",
]

_FORMAT = "sdeoc_torch.TransferGenerators"
_VERSION = 2  # safetensors; 1 was 0.1's torch.save dict, still read with a DeprecationWarning
_LEGACY_VERSION = 1


def design_moments(accumulators: list[Any], excitation: str = "step",
                   amplitude: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``(G, A, diffusion_part)`` for :func:`generators_from_grams` from one accumulator per mode of
    :func:`excitation_modes` (in its order): :class:`GramAccumulator` s give ``A``, :class:`GeneratorAccumulator` s
    give ``E`` as ``A`` and ``E_diffusion`` as the diffusion part (None otherwise). Each is stacked
    ``(n_modes, K, K)`` and mapped by :func:`unit_step_moments` to ``(1 + m, K, K)``."""
    def design(X: torch.Tensor) -> torch.Tensor:
        return unit_step_moments(X, excitation, amplitude)

    G = design(torch.stack([acc.G for acc in accumulators]))
    if all(isinstance(acc, GeneratorAccumulator) for acc in accumulators):
        return (G, design(torch.stack([acc.E for acc in accumulators])),
                design(torch.stack([acc.E_diffusion for acc in accumulators])))
    return G, design(torch.stack([acc.A for acc in accumulators])), None


def unit_step_moments(X: torch.Tensor, excitation: str = "step", amplitude: float = 1.0) -> torch.Tensor:
    """Data moments of the :func:`excitation_modes` ``(n_modes, ...)`` -> those of u = 0 and the unit steps
    ``(1 + m, ...)``, by the linear combination that is exact for moments affine in u.

    "step": ``X0``, ``X0 + (Xa_j - X0) / a``. "symmetric": ``X0 = mean_j (X+_j + X-_j) / 2`` and
    ``X0 + (X+_j - X-_j) / (2 a)``. The EDMD and gEDMD estimates (and so ``M0``, ``Mg``) are linear in these
    moments (``A`` or ``E``), so passing the result to :func:`generators_from_grams` gives the generators of the
    design. Not for NSDMD (a constrained fit of each mode separately).
    """
    a = check_positive(amplitude, "amplitude")
    if not isinstance(X, torch.Tensor) or X.dim() < 1:
        raise ValidationError(f"X must be a (n_modes, ...) tensor, got {type(X).__name__}")
    if excitation == "step":
        X0 = X[0]
        return torch.cat([X0.unsqueeze(0), X0 + (X[1:] - X0) / a], dim=0)
    if excitation == "symmetric":
        if X.shape[0] % 2:
            raise ValidationError(f"the symmetric design has 2 m modes, got {X.shape[0]}")
        plus, minus = X[0::2], X[1::2]
        X0 = 0.5 * (plus + minus).mean(dim=0)
        return torch.cat([X0.unsqueeze(0), X0 + (plus - minus) / (2 * a)], dim=0)
    raise ValidationError(f"excitation must be one of {sorted(EXCITATIONS)}, got {excitation!r}")


def mass_correct(M: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
    """Make P-F generator(s) mass-conserving: ``M - diag(s'M / s)``, so that ``s'M = 0`` exactly.

    M: ``(..., K, K)`` generators on density coefficients; mass: ``(K,)`` ``s_k = ∫ psi_k`` (> 0).

    Definition: the mass of ``rho = Psi'v`` is ``∫ rho = s'v``; the generator conserves it iff
    ``s'(M v) = 0`` for every ``v``, i.e. the ``s``-weighted column sums ``sum_i s_i M_ij`` vanish (for
    equal-width RBFs ``s`` is constant and this is ``1'M = 0``, the zero column sums of a Markov rate
    matrix). The correction moves each column's defect onto its own diagonal entry: mass that the
    estimate lets leave from ``psi_j`` (e.g. through the boundary of the sampled box, where no data
    says where it goes) stays at ``psi_j`` -- a reflecting boundary -- instead of vanishing (a free
    exit the control program would exploit; docs/THEORY.md, measured facts). Off-diagonal entries are untouched.
    With ``s = ∫_{R^n} Psi`` (:meth:`GaussianRBF.integral` with no box) it is the whole-space mass.
    """
    if not isinstance(M, torch.Tensor) or M.dim() < 2 or M.shape[-1] != M.shape[-2]:
        raise ValidationError(f"M must be a (..., K, K) tensor, got {getattr(M, 'shape', type(M))}")
    K = M.shape[-1]
    if not isinstance(mass, torch.Tensor) or mass.shape != (K,):
        raise ValidationError(f"mass must be a ({K},) tensor, got {getattr(mass, 'shape', type(mass))}")
    if not bool(torch.isfinite(mass).all()) or not bool((mass > 0).all()):
        raise ValidationError("mass must be finite and > 0 (s = ∫ Psi of a non-negative basis)")
    s = mass.to(dtype=M.dtype, device=M.device)
    defect = torch.einsum("i,...ij->...j", s, M) / s
    return M - torch.diag_embed(defect)


@dataclass
class TransferGenerators:
    """Estimated generators with everything needed to use and reproduce them.

    M0: ``(K, K)`` drift generator (P-F ``M0`` or Koopman ``L0``, by ``kind``);
    Mg: ``(m, K, K)`` control generators ``Mg_j = M1_j - M0`` (or ``Lg_j``);
    kind: "pf" | "koopman"; dt: sampling step; estimator: key of :data:`ESTIMATORS`;
    basis_spec: JSON-able :meth:`Basis.spec` (or None); metadata: JSON-able dict (sizes, seeds, diagnostics).
    """

    M0: torch.Tensor
    Mg: torch.Tensor
    kind: str
    dt: float
    estimator: str
    basis_spec: dict[str, Any] | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in ("pf", "koopman"):
            raise ValidationError(f"kind must be 'pf' or 'koopman', got {self.kind!r}")
        if not isinstance(self.M0, torch.Tensor) or self.M0.dim() != 2 or self.M0.shape[0] != self.M0.shape[1]:
            raise ValidationError(f"M0 must be a (K, K) tensor, got {getattr(self.M0, 'shape', type(self.M0))}")
        K = self.M0.shape[0]
        if not isinstance(self.Mg, torch.Tensor):
            raise ValidationError(f"Mg must be a (m, K, K) tensor, got {type(self.Mg).__name__}")
        if self.Mg.dim() == 2:
            self.Mg = self.Mg.unsqueeze(0)
        if self.Mg.dim() != 3 or self.Mg.shape[1:] != (K, K):
            raise ValidationError(f"Mg must have shape (m, {K}, {K}), got {tuple(self.Mg.shape)}")
        for t, nm in ((self.M0, "M0"), (self.Mg, "Mg")):
            if not bool(torch.isfinite(t).all()):
                raise ValidationError(f"{nm} contains NaN or inf")
        self.dt = check_positive(self.dt, "dt")
        try:
            json.dumps(self.metadata)
            json.dumps(self.basis_spec)
        except (TypeError, ValueError) as e:
            raise ValidationError(f"metadata and basis_spec must be JSON-able: {e}") from None

    @property
    def K(self) -> int:
        return int(self.M0.shape[0])

    @property
    def m(self) -> int:
        return int(self.Mg.shape[0])

    @property
    def M1(self) -> torch.Tensor:
        """``(m, K, K)`` ``M0 + Mg_j`` (generator under the unit step on input j)."""
        return self.M0.unsqueeze(0) + self.Mg

    @property
    def L0(self) -> torch.Tensor:
        """Koopman alias of ``M0`` (only for kind "koopman")."""
        if self.kind != "koopman":
            raise ValidationError("L0 is defined for kind 'koopman'; use M0 for P-F generators")
        return self.M0

    @property
    def Lg(self) -> torch.Tensor:
        """Koopman alias of ``Mg`` (only for kind "koopman")."""
        if self.kind != "koopman":
            raise ValidationError("Lg is defined for kind 'koopman'; use Mg for P-F generators")
        return self.Mg

    def basis(self) -> Any:
        """Rebuild the basis from ``basis_spec`` (no pickle)."""
        if self.basis_spec is None:
            raise ValidationError("these generators carry no basis_spec")
        return basis_from_spec(self.basis_spec)

    def save(self, path: str | os.PathLike) -> None:
        """Write a safetensors file: ``M0``, ``Mg`` and a JSON string (kind, dt, estimator, basis spec, metadata) in
        its metadata. Read back with :meth:`load`, or by any safetensors reader."""
        meta = {"kind": self.kind, "dt": self.dt, "estimator": self.estimator, "basis_spec": self.basis_spec,
                "metadata": self.metadata}
        try:
            text = json.dumps(meta)  # NaN diagnostics are allowed (JSON5-style NaN, read back by json.loads)
        except (TypeError, ValueError) as e:
            raise ArtifactError(f"TransferGenerators metadata is not JSON-serialisable: {e}") from None
        write_safetensors(path, {"M0": self.M0, "Mg": self.Mg},
                          {"format": _FORMAT, "version": str(_VERSION), "meta": text})

    @classmethod
    def load(cls, path: str | os.PathLike, map_location: str | torch.device | None = None) -> TransferGenerators:
        """Load what :meth:`save` wrote; 0.1 ``torch.save`` files (``weights_only=True``) with a DeprecationWarning.
        Nothing in a file can run code; a bad file raises :class:`ArtifactError` naming it."""
        where = os.fspath(path)
        if sniff_safetensors(path):
            tensors, head = read_safetensors(path)
            if head.get("format") != _FORMAT or head.get("version") != str(_VERSION):
                raise ArtifactError(f"{where!r}: format {head.get('format')!r} v{head.get('version')!r} is not "
                                    f"{_FORMAT} v{_VERSION}")
            d: Any = {**tensors, "meta": head.get("meta")}
        else:
            try:
                d = torch.load(path, map_location="cpu", weights_only=True)
            except Exception as e:  # noqa: BLE001 -- corrupt, truncated or foreign files raise many kinds (pickle, zip, torch)
                raise ArtifactError(f"cannot load TransferGenerators from {where!r}: {e}") from None
        if not isinstance(d, dict) or not {"M0", "Mg", "meta"} <= set(d):
            raise ArtifactError(f"{where!r} is not a TransferGenerators file (keys {sorted(d)})")
        try:
            meta = json.loads(d["meta"])
            if not isinstance(meta, dict):
                raise TypeError("not a JSON object")
        except (TypeError, ValueError) as e:
            raise ArtifactError(f"{where!r}: metadata is not valid JSON: {e}") from None
        if "format" in meta:  # a 0.1 file: format and version lived inside the JSON
            if meta.get("format") != _FORMAT or meta.get("version") != _LEGACY_VERSION:
                raise ArtifactError(f"{where!r}: format {meta.get('format')!r} v{meta.get('version')!r} is not "
                                    f"{_FORMAT} v{_LEGACY_VERSION}")
            warnings.warn(f"{where} is a version 0.1 (torch.save) TransferGenerators file; reading it is deprecated: "
                          f"save it again with TransferGenerators.save", DeprecationWarning, stacklevel=2)
        try:
            out = cls(M0=d["M0"], Mg=d["Mg"], kind=meta["kind"], dt=meta["dt"], estimator=meta["estimator"],
                      basis_spec=meta["basis_spec"], metadata=meta["metadata"])
        except (KeyError, TypeError, ValidationError) as e:
            raise ArtifactError(f"{where!r} does not describe valid TransferGenerators: {type(e).__name__}: {e}") from e
        if map_location is not None:
            out.M0, out.Mg = out.M0.to(map_location), out.Mg.to(map_location)
        return out


def _spec_of(basis: Any) -> dict[str, Any] | None:
    try:
        spec = basis.spec()
        json.dumps(spec)
        return spec
    except Exception:  # noqa: BLE001 -- a user basis's spec() may fail any way: the generators still work, unrebuildable
        return None


def generators_from_grams(G: torch.Tensor, A: torch.Tensor, Lam: torch.Tensor | None, dt: float, kind: str = "pf",
                          estimator: str = "edmd", reg: float = 0.0, mass: torch.Tensor | None = None,
                          diffusion_part: torch.Tensor | None = None, *, nsdmd: NSDMDOptions | None = None,
                          callback: Callable[[dict], None] | None = None
                          ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """``(M0, Mg, diagnostics)`` from ``G`` ``(K, K)`` or ``(1 + m, K, K)`` and ``A`` ``(1 + m, K, K)``.

    ``A[0]`` is the zero-input data, ``A[1 + j]`` the unit step on input ``j``. ``mass`` ``(K,)``: apply
    :func:`mass_correct` (kind "pf" only). ``nsdmd`` (default ``NSDMDOptions()``) and ``callback`` (its
    per-check callback) are passed to :func:`~sdeoc_torch.operators.nsdmd` by the NSDMD estimators and ignored by
    the others.

    estimator "gedmd": ``G`` and ``A`` are :class:`GeneratorAccumulator` sums (``A[i]`` = its ``E``, already a
    generator, so ``dt`` is not used). ``diffusion_part`` ``(1 + m, K, K)``: the accumulators' ``E_diffusion``;
    when given, the diffusion parts of the input modes are pooled (averaged) and the control generators use the
    drift parts only, ``Lg_j = G^-1 (E_drift[1 + j] - E_drift[0])`` -- right for control-affine systems, whose
    diffusion does not depend on u, and it removes the diffusion estimates' noise from ``Mg`` when the input modes
    had independent noise.
    """
    est = get_estimator(estimator)
    if kind not in ("pf", "koopman"):
        raise ValidationError(f"kind must be 'pf' or 'koopman', got {kind!r}")
    dt = check_positive(dt, "dt")
    diag: dict[str, Any] = {}
    if est.accumulator == "generator":
        A = A.to(torch.float64)
    if diffusion_part is not None:
        if est.accumulator != "generator":
            raise ValidationError("diffusion_part applies to the generator-moment estimators (gedmd) only")
        Ed = diffusion_part.to(A)
        if Ed.shape != A.shape:
            raise ValidationError(f"diffusion_part must have shape {tuple(A.shape)}, got {tuple(Ed.shape)}")
        A = A - Ed + Ed.mean(dim=0, keepdim=True)
        diag["pooled_diffusion"] = True
    solver = {"options": NSDMDOptions() if nsdmd is None else nsdmd, "callback": callback}
    gens, fit_diag = est.fit(G, A, Lam, dt, kind, reg, solver)
    diag.update(fit_diag)
    M0, Mg = gens[0], gens[1:] - gens[0]
    if mass is not None:
        if kind != "pf":
            raise ValidationError("mass correction applies to P-F generators (kind 'pf')")
        diag["mass_defect_before"] = float((mass.to(M0) @ M0).abs().max())
        M0, Mg = mass_correct(M0, mass), mass_correct(Mg, mass)
    return M0, Mg, diag


def make_accumulators(system: Any, basis: Any, design: DataDesign, estimator: Estimator) -> dict[str, Any]:
    """One empty accumulator per input mode of ``design`` (key -> accumulator), of the kind ``estimator`` reads."""
    design = resolve_design(design, system, basis)
    modes = design.modes(system.m)
    if estimator.accumulator == "generator":
        diffusion = "sample" if system.sigma > 0 and int(design.n_realizations or 1) > 1 else "none"
        return {k: GeneratorAccumulator(basis, design.dt, diffusion=diffusion) for k in modes}
    return {k: GramAccumulator(basis) for k in modes}


def generators_from_accumulators(accumulators: dict[str, Any], basis: Any, design: DataDesign,
                                 estimation: EstimationOptions, kind: str = "pf",
                                 callback: Any = None) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """``(M0, Mg, diagnostics)`` from the filled :func:`make_accumulators` of ``design`` (in its mode order).

    The modes are recombined to u = 0 and the unit steps (:func:`design_moments`); with common noise the states
    and so ``G`` are the same in every mode and the first mode's ``G`` is used. ``callback``: NSDMD's
    per-iteration callback. The data checks of :func:`~sdeoc_torch.diagnostics.data_diagnostics` (and, for P-F
    generators without the mass correction, :func:`~sdeoc_torch.diagnostics.check_mass_defect`) warn with a
    :class:`~sdeoc_torch.diagnostics.DiagnosticWarning`; their records are ``diagnostics["diagnostics"]``."""
    if not design.resolved():
        raise ValidationError("generators_from_accumulators needs the design its accumulators were filled with, "
                              "resolved: sdeoc_torch.sources.resolve_design(design, system, basis)")
    estimation = estimation.filled(kind)
    G, A, Ed = design_moments(list(accumulators.values()), str(design.excitation), float(design.amplitude or 1.0))
    first = next(iter(accumulators.values()))
    if design.common_noise:
        G = first.G
    Lam = basis.gram().detach().to(torch.float64) if hasattr(basis, "gram") else None
    mass = basis.integral().detach().to(torch.float64) if estimation.mass_correction else None
    # the checks read the moments and warn; they change no matrix (every mode samples the same state design)
    found: list[Diagnostic | None] = list(data_diagnostics(first.G, basis, n_states=first.n_states,
                                                           n_pairs=first.n_pairs, reg=estimation.reg, Lam=Lam))
    M0, Mg, diag = generators_from_grams(G, A, Lam, design.dt, kind, str(estimation.estimator), estimation.reg, mass,
                                         diffusion_part=Ed, nsdmd=estimation.nsdmd, callback=callback)
    if kind == "pf" and mass is None and hasattr(basis, "integral"):
        found.append(check_mass_defect(M0, basis.integral().detach().to(torch.float64)))
    records = []
    for d in found:
        rec = report(d)
        if rec is not None:
            records.append(rec)
    if records:
        diag["diagnostics"] = records
    return M0, Mg, diag


def estimate_generators(
    system: Any,
    basis: Any,
    design: DataDesign | None = None,
    estimation: EstimationOptions | None = None,
    *,
    kind: str = "pf",
    box: Any = None,
    states: torch.Tensor | None = None,
    device: torch.device | str | None = None,
    callback: Any = None,
) -> TransferGenerators:
    """Sample the one-step data of ``design`` from a simulator, reduce them to moments per input mode, estimate.

    system: a ControlAffineSDE; basis: ``(B, n) -> (B, K)`` module (``gram()`` needed for P-F and NSDMD,
    ``integral()`` for the mass correction, ``jacobian``/``hessian`` for "gedmd"). ``design``: the data
    (:class:`~sdeoc_torch.options.DataDesign`: step, N x R, initial-state design over ``box`` -- default the
    system's box, widened by ``design.margin`` basis widths --, noise mode, input design, seed). ``estimation``:
    estimator, ridge, mass correction (:class:`~sdeoc_torch.options.EstimationOptions`). ``states``: an explicit
    ``(N, n)`` tensor of initial states instead of the design's. ``callback``: NSDMD's per-iteration callback.
    Returns :class:`TransferGenerators` (M0 ``(K, K)``, Mg ``(m, K, K)``; ``metadata["n_states"]`` holds the N
    used, e.g. a grid rounded to ``q^n``).

    The defaults are the "plant" recipe (:data:`~sdeoc_torch.options.RECIPES`: fresh noise per input mode, a
    symmetric input design with the amplitude rule of :func:`~sdeoc_torch.sources.resolve_design`, a data margin,
    gEDMD, mass correction); ``DataDesign(recipe="paper")`` and ``EstimationOptions(recipe="paper")`` give the
    paper's design.
    """
    design = resolve_design(DataDesign() if design is None else design, system, basis)
    estimation = (EstimationOptions() if estimation is None else estimation).filled(kind)
    if estimation.generators != "data":
        raise ValidationError("estimate_generators estimates from data (estimation.generators = 'data'); "
                              "model generators come from sdeoc_torch.control.galerkin_generators")
    est = check_contract(str(estimation.estimator), design)
    sampler = design_sampler(system, design, basis, box, states=states, device=device)
    accs = make_accumulators(system, basis, design, est)
    for key, mode in design.modes(system.m).items():
        for chunk in sampler.chunks(inputs=mode, common_noise=bool(design.common_noise)):
            accs[key].update(chunk)
    M0, Mg, diag = generators_from_accumulators(accs, basis, design, estimation, kind, callback)
    meta = {"system": getattr(system, "name", type(system).__name__), "n_states": sampler.n_states,
            "n_realizations": design.n_realizations, "common_noise": design.common_noise, "seed": design.seed,
            "reg": estimation.reg, "states": sampler.state_design, "margin": design.margin,
            "mass_correction": estimation.mass_correction, "excitation": design.excitation,
            "step_amplitude": design.amplitude, "diagnostics": diag}
    return TransferGenerators(M0=M0, Mg=Mg, kind=kind, dt=design.dt,
                              estimator=f"{estimation.estimator}{'+mass' if estimation.mass_correction else ''}",
                              basis_spec=_spec_of(basis), metadata=meta)
