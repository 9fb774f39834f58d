# scalar_pf with the paper's data sizes (SPEC): N = 5e3, R = 2e3, dt = 0.01. Basis: the measured 96 RBF on +-18
# (the paper's 75 RBF on D lose paths at the box edge; +-14 still let 2 of 1000 diverge, benchmarks/PF_CONTROL.md);
# gEDMD on fresh noise per input mode with u = +-10 and the states on the basis box plus 3 widths (as default.yaml;
# EDMD with fresh noise scored 1.24 at N = 7000, R = 2000, benchmarks/PF_FACTORS.md), mass correction,
# delta = 0.5, stochastic LQR blended on |x| < 1. Widths 0.75 x the spacing (J/J* 1.00001 +- 0.00006 vs 1.0051 with
# s = spacing, 4000 paths; see default.yaml).
system:
  class_path: sdeoc_torch.systems.ScalarPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.RBFGrid
      init_args: {num_per_dim: 96, scale: 1.8, width_factor: 0.75}
    generators: data
    estimator: gedmd
    dt: 0.01
    n_states: 5000
    n_realizations: 2000
    data_margin: 3.0
    common_noise: false
    excitation: symmetric
    step_amplitude: 10.0
    delta: 0.5
    lqr_radius: 1.0
    blend_radius: 1.0
    blend_scale: 1.0e6
evaluation: {n_paths: 4000, T: 20.0, dt: 0.005, hjb_num: 4001}
trainer: {enable_progress_bar: true}
