"""PFControl's data stages against the core function: the excitation design and the data margin reach the
streamed accumulators exactly as :func:`estimate_generators` applies them to a widened box."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sdeoc_torch.basis_factories import RBFGrid
from sdeoc_torch.operators import estimate_generators
from sdeoc_torch.options import DataDesign, EstimationOptions
from sdeoc_torch.pipelines import PFControl, Reporter
from sdeoc_torch.pipelines.base import _run_stage
from sdeoc_torch.systems import ScalarPF


@pytest.mark.parametrize("estimator,common", [("gedmd", False), ("edmd", True)])
def test_pipeline_generators_equal_estimate_generators(estimator, common):
    system = ScalarPF()
    spec = RBFGrid(15, scale=1.4)
    design = DataDesign(n_states=200, n_realizations=20, common_noise=common, excitation="symmetric", amplitude=4.0,
                        margin=2.0, seed=7, max_chunk_elements=500)
    pipe = PFControl(basis=spec, design=design, estimation=EstimationOptions(estimator=estimator, mass_correction=True))
    reporter = Reporter()
    pipe.reporter = reporter
    for stage in pipe.method_stages(system, reporter):
        _run_stage(stage, reporter)
        if stage.name == "generators":
            break
    basis = spec.build(system)
    pad = 2.0 * float(basis.widths.max())
    box = spec.basis_box(system) + torch.tensor([-pad, pad], dtype=torch.float64)
    # the widened box given explicitly (no margin on top): the pipeline's margin must be exactly this box
    ref = estimate_generators(system, basis,
                              DataDesign(dt=0.01, n_states=200, n_realizations=20, common_noise=common, seed=7,
                                         excitation="symmetric", amplitude=4.0, margin=0.0),
                              EstimationOptions(estimator=estimator, mass_correction=True), box=box)
    M0, Mg = pipe.generators
    for got, want in ((M0, ref.M0), (Mg, ref.Mg)):
        np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=1e-8, atol=1e-8 * float(want.abs().max()))
    assert pipe.hparams()["design.excitation"] == "symmetric" and pipe.hparams()["design.margin"] == 2.0
