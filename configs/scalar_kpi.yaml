# scalar_kpi, quick: Koopman policy iteration on monomials x^0..x^3 (SPEC), k0 = LQR.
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
evaluation:
  n_paths: 500
  T: 10.0
  dt: 0.01
  hjb_num: 201
trainer:
  enable_progress_bar: false
