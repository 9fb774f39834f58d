"""Control generators ``M0``, ``Mg_j`` (P-F) or ``L0``, ``Lg_j`` (Koopman) estimated from one-step data.

Convention (the whole library): a density is ``rho = Psi'v``; under ``u = sum_j u_j e_j`` the
closed-loop P-F generator acts on coefficients as ``M0 v + sum_j Mg_j w_j`` with ``Psi'w_j = u_j rho``.
``M1_j = (P1_j - I)/dt`` is estimated from data with the unit step ``u = e_j`` and ``Mg_j = M1_j - M0``
(SPEC error 4: the program needs ``M1 - M0``). Koopman: observables ``phi = Psi'c``, ``L0 = (K0 - I)/dt``,
``Lg_j = L1_j - L0``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any

import torch

from .._validation import check_int, check_positive
from ..errors import ArtifactError, ValidationError
from .edmd import edmd, pf_from_koopman
from .gedmd import GeneratorAccumulator, gedmd
from .gram import GramAccumulator
from .nsdmd import nsdmd

__all__ = [
    "ESTIMATORS",
    "EXCITATIONS",
    "TransferGenerators",
    "estimate_generators",
    "check_excitation",
    "design_moments",
    "excitation_modes",
    "generators_from_grams",
    "mass_correct",
    "unit_step_moments",
]

#: estimator name -> description
ESTIMATORS = {
    "gedmd": "gEDMD Koopman generator (G + reg I)^-1 E from drift/diffusion estimates; P-F by duality Lam^-1 L' Lam",
    "edmd": "EDMD Koopman matrix (G + reg I)^-1 A; P-F by duality Lam^-1 K' Lam",
    "nsdmd": "NSDMD, paper weighting ||G Lam^-1 P_hat - A Lam^-1||",
    "nsdmd_edmd": "NSDMD, EDMD weighting ||G Lam^-1 P_hat Lam - A||",
    "pinv": "row-normalised pinv(G) A projected onto the simplex (read as P')",
}
#: input designs of the one-step data: name -> description
EXCITATIONS = {
    "step": "u = 0 and u = a e_j per input (the paper: a = 1)",
    "symmetric": "u = +a e_j and u = -a e_j per input (no u = 0 mode)",
}
_FORMAT = "sdeoc_torch.TransferGenerators"
_VERSION = 1


def excitation_modes(m: int, excitation: str = "step", amplitude: float = 1.0) -> dict[str, Any]:
    """The input modes of the one-step data, ``key -> input spec`` for :meth:`OneStepSampler.chunk`, in the order
    :func:`unit_step_moments` expects.

    "step": ``{"zero": "zero", "step0": ("step", 0, a), ...}``; "symmetric": ``{"plus0": ("step", 0, a),
    "minus0": ("step", 0, -a), ...}``.

    Why an amplitude: with independent noise per input mode (a real plant) the control generator is a difference
    of two noisy estimates divided by ``a``; its noise falls like ``1/a``. For gEDMD on a control-affine system the
    drift moments are exactly linear in u, so any ``a`` is unbiased; for EDMD (one step of the flow) the one-sided
    difference has an ``O(a dt)`` bias and the symmetric one ``O((a dt)^2)``. The symmetric design uses all its
    data for both ``M0`` (the mean) and ``Mg`` (the difference): for the same number of pairs, half the noise
    variance of ``M0`` and a quarter of that of ``Mg`` compared with "step".
    """
    m = check_int(m, "m")
    a = check_positive(amplitude, "amplitude")
    if excitation == "step":
        return {"zero": "zero", **{f"step{j}": ("step", j, a) for j in range(m)}}
    if excitation == "symmetric":
        out: dict[str, Any] = {}
        for j in range(m):
            out[f"plus{j}"] = ("step", j, a)
            out[f"minus{j}"] = ("step", j, -a)
        return out
    raise ValidationError(f"excitation must be one of {sorted(EXCITATIONS)}, got {excitation!r}")


def check_excitation(estimator: str, excitation: str, step_amplitude: float) -> float:
    """Validate an input design for an estimator; returns the amplitude. NSDMD and pinv fit each input mode
    separately (a constrained fit, not linear in the moments), so they need the paper's design (step, a = 1)."""
    if excitation not in EXCITATIONS:
        raise ValidationError(f"excitation must be one of {sorted(EXCITATIONS)}, got {excitation!r}")
    a = check_positive(step_amplitude, "step_amplitude")
    if estimator in ("nsdmd", "nsdmd_edmd", "pinv") and (excitation != "step" or a != 1.0):
        raise ValidationError(f"estimator {estimator!r} fits each input mode separately: it needs "
                              "excitation='step' with step_amplitude=1")
    return a


def design_moments(accumulators: list[Any], excitation: str = "step",
                   amplitude: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``(G, A, diffusion_part)`` for :func:`generators_from_grams` from one accumulator per mode of
    :func:`excitation_modes` (in its order): :class:`GramAccumulator` s give ``A``, :class:`GeneratorAccumulator` s
    give ``E`` as ``A`` and ``E_diffusion`` as the diffusion part (None otherwise). Each is stacked
    ``(n_modes, K, K)`` and mapped by :func:`unit_step_moments` to ``(1 + m, K, K)``."""
    def design(X: torch.Tensor) -> torch.Tensor:  # noqa: N803
        return unit_step_moments(X, excitation, amplitude)

    G = design(torch.stack([acc.G for acc in accumulators]))  # noqa: N806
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
    exit the control program would exploit; SPEC measured facts). Off-diagonal entries are untouched.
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
    def K(self) -> int:  # noqa: N802
        return int(self.M0.shape[0])

    @property
    def m(self) -> int:
        return int(self.Mg.shape[0])

    @property
    def M1(self) -> torch.Tensor:  # noqa: N802
        """``(m, K, K)`` ``M0 + Mg_j`` (generator under the unit step on input j)."""
        return self.M0.unsqueeze(0) + self.Mg

    @property
    def L0(self) -> torch.Tensor:  # noqa: N802
        """Koopman alias of ``M0`` (only for kind "koopman")."""
        if self.kind != "koopman":
            raise ValidationError("L0 is defined for kind 'koopman'; use M0 for P-F generators")
        return self.M0

    @property
    def Lg(self) -> torch.Tensor:  # noqa: N802
        """Koopman alias of ``Mg`` (only for kind "koopman")."""
        if self.kind != "koopman":
            raise ValidationError("Lg is defined for kind 'koopman'; use Mg for P-F generators")
        return self.Mg

    def basis(self) -> Any:
        """Rebuild the basis from ``basis_spec`` (no pickle)."""
        if self.basis_spec is None:
            raise ValidationError("these generators carry no basis_spec")
        from ..bases import basis_from_spec

        return basis_from_spec(self.basis_spec)

    def save(self, path: str | os.PathLike) -> None:
        """Write a ``torch.save`` dict of tensors + a JSON string (loadable with ``weights_only=True``)."""
        meta = {"format": _FORMAT, "version": _VERSION, "kind": self.kind, "dt": self.dt, "estimator": self.estimator,
                "basis_spec": self.basis_spec, "metadata": self.metadata}
        torch.save({"M0": self.M0.detach().cpu(), "Mg": self.Mg.detach().cpu(), "meta": json.dumps(meta)}, path)

    @classmethod
    def load(cls, path: str | os.PathLike, map_location: str | torch.device | None = None) -> TransferGenerators:
        """Load what :meth:`save` wrote; never unpickles arbitrary objects (``weights_only=True``)."""
        try:
            d = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as e:  # corrupt, truncated or foreign (e.g. pickled code)
            raise ArtifactError(f"cannot load TransferGenerators from {os.fspath(path)!r}: {e}") from None
        if not isinstance(d, dict) or not {"M0", "Mg", "meta"} <= set(d):
            raise ArtifactError(f"{os.fspath(path)!r} is not a TransferGenerators file (keys {sorted(d)})")
        try:
            meta = json.loads(d["meta"])
        except (TypeError, ValueError) as e:
            raise ArtifactError(f"{os.fspath(path)!r}: metadata is not valid JSON: {e}") from None
        if meta.get("format") != _FORMAT or meta.get("version") != _VERSION:
            raise ArtifactError(f"{os.fspath(path)!r}: format {meta.get('format')!r} v{meta.get('version')!r} "
                                f"is not {_FORMAT} v{_VERSION}")
        return cls(M0=d["M0"], Mg=d["Mg"], kind=meta["kind"], dt=meta["dt"], estimator=meta["estimator"],
                   basis_spec=meta["basis_spec"], metadata=meta["metadata"])


def _spec_of(basis: Any) -> dict[str, Any] | None:
    try:
        spec = basis.spec()
        json.dumps(spec)
        return spec
    except Exception:  # a user basis without spec(): the generators still work, they just cannot rebuild it
        return None


def generators_from_grams(G: torch.Tensor, A: torch.Tensor, Lam: torch.Tensor | None, dt: float, kind: str = "pf",
                          estimator: str = "edmd", reg: float = 0.0, mass: torch.Tensor | None = None,
                          diffusion_part: torch.Tensor | None = None,
                          **nsdmd_kw: Any) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """``(M0, Mg, diagnostics)`` from ``G`` ``(K, K)`` or ``(1 + m, K, K)`` and ``A`` ``(1 + m, K, K)``.

    ``A[0]`` is the zero-input data, ``A[1 + j]`` the unit step on input ``j``. ``mass`` ``(K,)``: apply
    :func:`mass_correct` (kind "pf" only).

    estimator "gedmd": ``G`` and ``A`` are :class:`GeneratorAccumulator` sums (``A[i]`` = its ``E``, already a
    generator, so ``dt`` is not used). ``diffusion_part`` ``(1 + m, K, K)``: the accumulators' ``E_diffusion``;
    when given, the diffusion parts of the input modes are pooled (averaged) and the control generators use the
    drift parts only, ``Lg_j = G^-1 (E_drift[1 + j] - E_drift[0])`` -- right for control-affine systems, whose
    diffusion does not depend on u, and it removes the diffusion estimates' noise from ``Mg`` when the input modes
    had independent noise.
    """
    if estimator not in ESTIMATORS:
        raise ValidationError(f"estimator must be one of {sorted(ESTIMATORS)}, got {estimator!r}")
    if kind not in ("pf", "koopman"):
        raise ValidationError(f"kind must be 'pf' or 'koopman', got {kind!r}")
    dt = check_positive(dt, "dt")
    K = A.shape[-1]
    eye = torch.eye(K, dtype=torch.float64, device=A.device)
    diag: dict[str, Any] = {}
    if diffusion_part is not None and estimator != "gedmd":
        raise ValidationError("diffusion_part applies to estimator 'gedmd' only")
    if estimator == "gedmd":
        E = A.to(torch.float64)
        if diffusion_part is not None:
            Ed = diffusion_part.to(E)
            if Ed.shape != E.shape:
                raise ValidationError(f"diffusion_part must have shape {tuple(E.shape)}, got {tuple(Ed.shape)}")
            E = E - Ed + Ed.mean(dim=0, keepdim=True)
            diag["pooled_diffusion"] = True
        gens = gedmd(G, E, reg=reg)
        if kind == "pf":
            if Lam is None:
                raise ValidationError("Lam (the basis Gram matrix) is required for P-F generators")
            gens = pf_from_koopman(gens, Lam)
    elif estimator == "edmd":
        Kmat = edmd(G, A, reg=reg)
        if kind == "koopman":
            gens = (Kmat - eye) / dt
        else:
            if Lam is None:
                raise ValidationError("Lam (the basis Gram matrix) is required for P-F generators")
            gens = (pf_from_koopman(Kmat, Lam) - eye) / dt
    else:
        if Lam is None:
            raise ValidationError("Lam (the basis Gram matrix) is required for NSDMD")
        weighting = {"nsdmd": "paper", "nsdmd_edmd": "edmd", "pinv": "pinv"}[estimator]
        res = nsdmd(G, A, Lam, weighting=weighting, **nsdmd_kw)
        diag.update(objective=res.objective.tolist(), gap=res.residual.tolist(), iterations=res.iterations,
                    converged=res.converged.tolist())
        P = res.P
        if kind == "koopman":  # K = Lam^-1 P' Lam (duality, inverse of pf_from_koopman)
            P = torch.linalg.solve(Lam, P.transpose(-1, -2) @ Lam)
        gens = (P - eye) / dt
    M0, Mg = gens[0], gens[1:] - gens[0]
    if mass is not None:
        if kind != "pf":
            raise ValidationError("mass correction applies to P-F generators (kind 'pf')")
        diag["mass_defect_before"] = float((mass.to(M0) @ M0).abs().max())
        M0, Mg = mass_correct(M0, mass), mass_correct(Mg, mass)
    return M0, Mg, diag


def estimate_generators(
    system: Any,
    basis: Any,
    dt: float,
    n_states: int,
    n_realizations: int,
    kind: str = "pf",
    estimator: str = "edmd",
    common_noise: bool = True,
    seed: int = 0,
    reg: float = 0.0,
    mass_correction: bool = False,
    box: Any = None,
    max_chunk_elements: int = 2**22,
    device: torch.device | str | None = None,
    x0: Any = "grid",
    excitation: str = "step",
    step_amplitude: float = 1.0,
    **nsdmd_kw: Any,
) -> TransferGenerators:
    """Sample one-step data for ``u = 0`` and ``u = e_j`` (j < m), reduce to Gram matrices, estimate.

    system: a ControlAffineSDE; basis: ``(B, n) -> (B, K)`` module (``gram()`` needed for P-F and NSDMD,
    ``integral()`` for ``mass_correction``, ``jacobian``/``hessian`` for "gedmd"); ``x0``: the initial-state
    design of :class:`~sdeoc_torch.data.OneStepSampler` over ``box`` (default the system's box): "grid" (product
    midpoint grid; N is rounded to ``q^n``, ``metadata["n_states"]`` holds the value used), "sobol", "uniform"
    or an ``(N, n)`` tensor; the states are the same for every input mode. ``common_noise``: also the same
    noise (common random numbers) or fresh noise per mode (what a real plant gives). ``mass_correction``:
    :func:`mass_correct` with ``s = basis.integral()`` (``∫_{R^n} Psi``). estimator "gedmd": the generator from
    per-state drift/covariance estimates (:class:`GeneratorAccumulator`), diffusion parts pooled over the input
    modes. ``excitation``, ``step_amplitude``: the input design (:func:`excitation_modes`; default the paper's
    u = 0 and u = e_j). Returns :class:`TransferGenerators` (M0 ``(K, K)``, Mg ``(m, K, K)``).

    Defaults ``estimator="edmd"``, ``x0="grid"``, measured on scalar_pf at paper size (75 RBF, s = 0.34, N = 5e3,
    R = 2e3, dt = 0.01; benchmarks/ESTIMATORS.md; min correlation over three test densities against the exact
    generators): the error is dominated by the Monte Carlo error of uniform random initial states. With the grid,
    EDMD's Mg correlation is 0.999 with common noise / 0.873 without (uniform: 0.727 / 0.688) and M0's 0.953 /
    0.949 (uniform: 0.235 / 0.226). gEDMD on the grid makes Mg exact with common noise (1.0000, gain 1.000 vs
    EDMD's 0.992) but is worse elsewhere: Mg 0.664 without common noise (its linear drift estimate carries the
    full ``sigma x dW / dt`` noise, EDMD's bounded features damp it) and M0 0.872 / 0.906. On duffing_pf (reduced
    size) the two tie on Mg (0.959 CRN, at the basis's Galerkin limit) and M0 (0.71-0.73). NSDMD and pinv were
    worse than EDMD on every line (uniform states).

    For plant-like data (``common_noise=False``) the measured recipe of the P-F configs is ``estimator="gedmd"``,
    ``excitation="symmetric"``, ``step_amplitude=10`` and a ``box`` 3 widths wider than the centres' box: scalar_pf
    J/J* 1.24 -> 1.005 (3 data seeds), duffing_pf 1.151 -> 1.015, vdp3_pf 28-53% -> 100% stabilised
    (benchmarks/PF_CONTROL.md, session 2). The defaults stay the paper's design.
    """
    from ..data import OneStepSampler

    n_states = check_int(n_states, "n_states")
    n_realizations = check_int(n_realizations, "n_realizations")
    if estimator not in ESTIMATORS:
        raise ValidationError(f"estimator must be one of {sorted(ESTIMATORS)}, got {estimator!r}")
    sampler = OneStepSampler(system, dt, n_states, n_realizations, x0=x0, seed=seed,
                             max_chunk_elements=max_chunk_elements, device=device, box=box)
    step_amplitude = check_excitation(estimator, excitation, step_amplitude)
    accs: list[Any] = []
    for mode in excitation_modes(system.m, excitation, step_amplitude).values():
        acc: Any = (GeneratorAccumulator(basis, dt, diffusion="sample" if system.sigma > 0 and n_realizations > 1
                                         else "none") if estimator == "gedmd" else GramAccumulator(basis))
        for chunk in sampler.chunks(inputs=mode, common_noise=common_noise):
            acc.update(chunk)
        accs.append(acc)
    G, A, Ed = design_moments(accs, excitation, step_amplitude)  # noqa: N806
    if common_noise:
        G = accs[0].G  # noqa: N806  (the states are the same in every mode, so G is too)
    Lam = basis.gram().detach().to(torch.float64) if hasattr(basis, "gram") else None
    mass = basis.integral().detach().to(torch.float64) if mass_correction else None
    M0, Mg, diag = generators_from_grams(G, A, Lam, dt, kind, estimator, reg, mass,
                                         diffusion_part=Ed, **nsdmd_kw)
    meta = {"system": getattr(system, "name", type(system).__name__), "n_states": sampler.n_states,
            "n_realizations": n_realizations, "common_noise": bool(common_noise), "seed": int(seed), "reg": reg,
            "x0": x0 if isinstance(x0, str) else ("uniform" if x0 is None else "tensor"),
            "mass_correction": bool(mass_correction), "excitation": excitation,
            "step_amplitude": float(step_amplitude), "diagnostics": diag}
    return TransferGenerators(M0=M0, Mg=Mg, kind=kind, dt=dt,
                              estimator=estimator + ("+mass" if mass_correction else ""),
                              basis_spec=_spec_of(basis), metadata=meta)
