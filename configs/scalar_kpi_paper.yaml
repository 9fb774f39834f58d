# scalar_kpi judged with more paths. The paper (docs/BENCHMARKS.md) uses monomials x^0..x^3, N = 5e2, R = 1e2,
# dt = 0.01, k0 = LQR; that basis cannot hold the x^4 part of V (benchmarks/KPI.md, paper-basis row). The default here
# is x^0..x^4, N = 5000, R = 100, dt = 0.0025 (scalar_kpi.yaml now names only system and method). For the paper's run set basis degree [0, 3],
# design.n_states 500, design.dt 0.01.
system:
  class_path: sdeoc_torch.systems.ScalarKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.MonomialBasis
      init_args: {degree: [0, 4], include_constant: true}
    k0: lqr
    design: {dt: 0.0025, n_states: 5000, n_realizations: 100, states: uniform}
evaluation: {n_paths: 4000, T: 20.0, dt: 0.005, hjb_num: 4001}
trainer: {enable_progress_bar: true}
