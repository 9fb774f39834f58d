# scalar_kpi with the paper's data sizes (SPEC): monomials x^0..x^3, N = 5e2, R = 1e2, dt = 0.01,
# k0 = LQR(Q = 1, R = 0.1). (The quick config already uses these sizes; this one judges with more paths.)
system:
  class_path: sdeoc_torch.systems.ScalarKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.MonomialBasis
      init_args: {degree: [0, 3], include_constant: true}
    k0: lqr
    dt: 0.01
    n_states: 500
    n_realizations: 100
evaluation: {n_paths: 4000, T: 20.0, dt: 0.005, hjb_num: 401}
trainer: {enable_progress_bar: true}
