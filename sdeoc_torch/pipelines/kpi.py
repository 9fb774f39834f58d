"""Koopman policy iteration as a pipeline (:class:`KPIControl`)."""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from typing import Any, cast

import torch
from torch import nn

from ..bases import Basis
from ..basis_factories import BasisFactory, MonomialBasis, build_basis
from ..control.kpi import KoopmanPolicyIteration
from ..errors import ValidationError
from ..methods import INITIAL_POLICIES, initial_policy
from ..options import DataDesign, DiscountOptions, MonteCarloCheck, PolicyIterationOptions
from ..plotting import plot_history, plot_value_iterations
from .base import EvaluationConfig, Pipeline, flat_options, jsonable
from .stages import Reporter, Stage, StepStage

__all__ = ["KPIControl", "KPI_MOVED_KEYS"]

#: the flat keys of version 0.1 and where they live now
KPI_MOVED_KEYS = {
    "dt": "design.dt", "n_states": "design.n_states", "n_realizations": "design.n_realizations",
    "common_noise": "design.common_noise", "seed": "design.seed", "closed_loop": "policy_iteration.closed_loop",
    "evaluation": "policy_iteration.evaluation", "series_terms": "policy_iteration.series_terms",
    "max_iter": "policy_iteration.max_iter", "tol": "policy_iteration.tol", "reg": "policy_iteration.reg",
    "zero_gradient": "policy_iteration.zero_gradient", "discount": "discount.mode", "lambda0": "discount.lambda0",
    "discount_decay": "discount.decay", "mc_paths": "check.paths",
}


def _default_basis(n: int) -> MonomialBasis:
    return MonomialBasis(degree=(0, 3), include_constant=True) if n == 1 else MonomialBasis((1, 4))


class KPIControl(Pipeline):
    """Koopman policy iteration (:class:`sdeoc_torch.control.KoopmanPolicyIteration`) as a pipeline.

    Stages: ``identify`` (generators from the design's data), ``policy_iteration``, then the common evaluation.

    Args:
        basis: value basis (default: monomials of degree 0..3 in 1-D, 1..4 otherwise).
        policy_basis: basis of the policy (default: the value basis).
        k0: initial policy: "zero", "lqr" (the stochastic LQR of the linearisation) or "analytic".
        design: the one-step data (default: uniform states, the size of
            :data:`~sdeoc_torch.control.kpi.KPI_DESIGN_SIZE`, the rest from the recipe).
        policy_iteration, discount, check: :class:`~sdeoc_torch.options.PolicyIterationOptions`,
            :class:`~sdeoc_torch.options.DiscountOptions`, :class:`~sdeoc_torch.options.MonteCarloCheck`.
        recipe: "plant" or "paper" (:data:`~sdeoc_torch.options.RECIPES`): fills every field of ``design`` the
            config leaves out (None: the design keeps its own ``recipe``, "plant" by default).
    """

    name = "kpi"

    def __init__(
        self,
        basis: BasisFactory | nn.Module | None = None,
        policy_basis: BasisFactory | nn.Module | None = None,
        k0: str = "zero",
        design: DataDesign = DataDesign(states="uniform"),
        policy_iteration: PolicyIterationOptions = PolicyIterationOptions(),
        discount: DiscountOptions = DiscountOptions(),
        check: MonteCarloCheck = MonteCarloCheck(),
        recipe: str | None = None,
    ) -> None:
        super().__init__()
        if k0 not in INITIAL_POLICIES:
            raise ValidationError(f"k0 must be one of {INITIAL_POLICIES}, got {k0!r}")
        self.basis_spec, self.policy_basis_spec, self.k0 = basis, policy_basis, k0
        design = design.with_recipe(recipe)
        self.design, self.options, self.discount, self.check = design, policy_iteration, discount, check
        self.result: Any = None

    def hparams(self) -> dict[str, Any]:
        return {"method": "kpi", "k0": self.k0, **flat_options(design=self.design, policy_iteration=self.options,
                                                               discount=self.discount, check=self.check)}

    def method_stages(self, system: Any, reporter: Reporter) -> Iterator[Stage]:
        # build_basis guarantees an nn.Module on R^n; KoopmanPolicyIteration refuses one that is not a Basis
        basis = cast(Basis, build_basis(self.basis_spec if self.basis_spec is not None else _default_basis(system.n),
                                        system, design=self.design))
        pbasis = None if self.policy_basis_spec is None else cast(Basis, build_basis(
            self.policy_basis_spec, system, "policy_basis", self.design))
        kpi = KoopmanPolicyIteration(system, basis, self.design, self.options, self.discount, self.check,
                                     policy_basis=pbasis)

        def log_iteration(info: Mapping[str, Any]) -> None:
            it = int(info["iteration"])
            for key in ("change", "spectral_abscissa", "lambda", "residual"):
                reporter.scalar(f"kpi/{key}", float(info[key]), it)
            reporter.scalar("kpi/stabilising", float(bool(info["stabilising"])), it)
            reporter.scalar("kpi/W_norm", float(torch.as_tensor(info["W"]).norm()), it)

        def identify(_: int) -> dict[str, float]:
            kpi.identify()
            return {"kpi/K": float(basis.K)}

        def iterate(_: int) -> dict[str, float]:
            self.result = kpi.fit(initial_policy(system, self.k0), callback=log_iteration)
            return {"kpi/iterations": float(self.result.iterations), "kpi/converged": float(self.result.converged)}

        yield StepStage("identify", 1, identify)
        yield StepStage("policy_iteration", 1, iterate, finish=lambda: self._finish(system, reporter))

    def _evaluation_figures(self, system: Any, reporter: Reporter, cfg: EvaluationConfig) -> dict[str, float]:
        out = super()._evaluation_figures(system, reporter, cfg)
        if self.reference is not None and self.result is not None:
            # redraw the iterates now that the grid reference exists (at sigma > 0 there is no analytic V*)
            iterates = [self.result.value_function(i) for i in range(self.result.iterations)]
            reporter.figure("figures/value_iterations", plot_value_iterations(
                iterates, system.box, reference=self.reference.value,
                title=f"{system.name}: KPI iterates W_i vs grid HJB"))
        return out

    def _finish(self, system: Any, reporter: Reporter) -> dict[str, float]:
        res = self.result
        self.controller = res.policy()
        self.value = res.value_function()
        s = res.summary()
        self.metrics["kpi"] = jsonable(s)
        ref = system.analytic_value if getattr(system, "analytic_exact", False) else None
        iterates = [res.value_function(i) for i in range(res.iterations)]
        title = f"{system.name}: KPI value W_i per iteration" + (" (red: analytic V*)" if ref is not None else "")
        reporter.figure("figures/value_iterations", plot_value_iterations(iterates, system.box, reference=ref,
                                                                          title=title))
        changes = [c for c in s["changes"] if math.isfinite(c)]
        if changes:
            reporter.figure("figures/kpi_change", plot_history({"|W_i - W_i-1| / |W_i|": changes},
                                                                 title="KPI: relative change of W"))
        return {"kpi/final_spectral_abscissa": float(res.final_spectral_abscissa)}
