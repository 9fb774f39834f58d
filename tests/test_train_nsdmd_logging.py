"""A P-F run with an NSDMD estimator logs the solver's iterations (objective and certified gap) to TensorBoard."""

from __future__ import annotations

import textwrap

TINY_PF_NSDMD = """
system:
  class_path: sdeoc_torch.systems.ScalarPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    recipe: paper  # NSDMD fits each input mode separately: the paper's u = 0 / unit-step design
    basis:
      class_path: sdeoc_torch.basis_factories.RBFGrid
      init_args: {num_per_dim: 15, scale: 1.4}
    design: {n_states: 300, n_realizations: 20}
    estimation: {generators: data, estimator: nsdmd}
evaluate: false
trainer: {enable_progress_bar: false, checkpoint_every_n_steps: 0}
"""


def test_nsdmd_iterations_reach_the_event_file(tmp_path, train_module):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(textwrap.dedent(TINY_PF_NSDMD))
    out = tmp_path / "run"
    train_module.main(["--config", str(cfg), "--out", str(out)])
    ea = EventAccumulator(str(out / "tensorboard"), size_guidance={"scalars": 0})
    ea.Reload()
    tags = ea.Tags()["scalars"]
    for mode in ("zero", "step0"):
        for key in ("objective", "gap"):
            tag = f"nsdmd_iter/{mode}/{key}"
            assert tag in tags, (tag, tags)
    gaps = [e.value for e in ea.Scalars("nsdmd_iter/zero/gap")]
    objs = [e.value for e in ea.Scalars("nsdmd_iter/zero/objective")]
    steps = [e.step for e in ea.Scalars("nsdmd_iter/zero/gap")]
    assert len(gaps) >= 1 and len(objs) == len(gaps) and steps == sorted(steps)
    # the certificate is a duality gap: non-negative, and the last logged check certifies convergence
    assert min(gaps) >= -1e-12 and gaps[-1] <= 1e-6 * (1.0 + abs(objs[-1]))


def test_nsdmd_options_build_from_yaml(tmp_path, train_module):
    """``estimation.nsdmd`` is a nested mapping in YAML that becomes an NSDMDOptions (unset fields keep defaults)."""
    from sdeoc_torch.options import NSDMDOptions

    cfg = tmp_path / "cfg.yaml"
    yaml = textwrap.dedent(TINY_PF_NSDMD).replace("estimator: nsdmd}", "estimator: nsdmd, nsdmd: {max_iter: 2000}}")
    assert "max_iter: 2000" in yaml
    cfg.write_text(yaml)
    parser = train_module.build_parser()
    ns = parser.parse_args(["--config", str(cfg)])
    init = parser.instantiate(ns) if hasattr(parser, "instantiate") else parser.instantiate_classes(ns)
    assert init.method.estimation.nsdmd == NSDMDOptions(max_iter=2000)
