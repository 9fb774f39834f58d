# scalar_kpi, quick: Koopman policy iteration, k0 = LQR(Q = 1, R = 0.1).
# Default basis and data (benchmarks/KPI.md): monomials x^0..x^4, N = 5000, R = 100, dt = 0.0025. The value is
# not a cubic (V ~ 0.3167 x^2 + 5e-4 x^4), and the one-step estimate (K - I)/dt overstates V by about
# a_c^2 dt / |2 a_c + s^2| = 1.6% at dt = 0.01 (0.4% here). The paper's x^0..x^3, N = 500, dt = 0.01 is 7.6% off
# the reference value on 0.5 <= |x| <= 5; this is about 1% (worst of 9 seeds 1.1%).
system:
  class_path: sdeoc_torch.systems.ScalarKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.MonomialBasis
      init_args: {degree: [0, 4], include_constant: true}
    k0: lqr
    dt: 0.0025
    n_states: 5000
    n_realizations: 100
evaluation:
  n_paths: 500
  T: 10.0
  dt: 0.01
  hjb_num: 4001  # h = 0.005 on [-10, 10]: grid V 1% high (201 nodes: 20% high; benchmarks/KPI.md)
trainer:
  enable_progress_bar: false
