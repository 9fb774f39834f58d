# luo2d_kpi with the paper's data sizes (docs/BENCHMARKS.md): 14 monomials of degree 1..4, N = 3e4, R = 1e2,
# dt = 0.01, k0 = 0.
system:
  class_path: sdeoc_torch.systems.Luo2dKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.MonomialBasis
      init_args: {degree: [1, 4], include_constant: false}
    k0: zero
    design: {dt: 0.01, n_states: 30000, n_realizations: 100, states: uniform}
evaluation: {n_paths: 4000, T: 20.0, dt: 0.005, hjb_num: [121, 121]}
trainer: {enable_progress_bar: true}
