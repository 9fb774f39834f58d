# luo2d_kpi, quick: monomials of degree 1..4 (14 terms: paper correction 3, docs/THEORY.md#correction-3), k0 = 0
# (not stabilising on the whole box, paper correction 9, docs/THEORY.md#correction-9: the discount continuation of
# KoopmanPolicyIteration handles it). Smaller N than the paper. Results: benchmarks/KPI.md.
system:
  class_path: sdeoc_torch.systems.Luo2dKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.MonomialBasis
      init_args: {degree: [1, 4], include_constant: false}
    k0: zero
    design: {dt: 0.01, n_states: 3000, n_realizations: 50, states: uniform}
evaluation: {n_paths: 500, T: 10.0, dt: 0.01, hjb_num: [61, 61]}
