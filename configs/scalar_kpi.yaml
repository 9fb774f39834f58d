# scalar_kpi, quick: Koopman policy iteration from k0 = the stochastic LQR of the linearisation. Monomials x^0..x^4
# (V has an x^4 part: the paper's cubic basis cannot hold it), N = 5000 uniform states, R = 100, dt = 0.0025 (the
# one-step estimate (K - I)/dt biases V by O(dt)). Why, and the results: benchmarks/KPI.md. The grid reference uses
# 4001 nodes on [-10, 10] (a coarser grid overstates V; benchmarks/KPI.md).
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
evaluation: {n_paths: 500, T: 10.0, dt: 0.01, hjb_num: 4001}
