# duffing_pf, quick = the measured recipe (benchmarks/PF_CONTROL.md): 17 x 17 = 289 RBF on [-3, 3]^2 (scale 1.5,
# s = spacing = 0.375, a centre at the origin), data-driven gEDMD generators with the mass correction, fresh noise per
# input mode (what a plant gives), inputs u = +-10 (the control generator's noise falls like 1/amplitude), N = 2e4
# states on a grid over the basis box plus 3 widths, R = 1000, delta = 0.3, perspective cost on a 41 x 41
# collocation grid (SOC form). Measured: J/J* = 1.0154 +- 0.0021, 100% (500 paths); the earlier recipe (EDMD,
# u in {0, 1}, no margin, R = 200) scored 1.151 +- 0.012 on the same noise, in the same wall time (79 s each). The local stochastic LQR (fitted on |x| <= 0.3) is blended on {x'Px < 1.49^2},
# which contains the ball |x| <= 0.6 = 2 delta (lambda_max(P) = 6.14): with the region x'Px < 0.3^2 only, the paths
# stalled at |x| ~ 0.4 next to the removed bumps (33-36% stabilised).
system:
  class_path: sdeoc_torch.systems.DuffingPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.RBFGrid
      init_args: {num_per_dim: 17, scale: 1.5}
    generators: data
    estimator: gedmd
    dt: 0.01
    n_states: 20000
    n_realizations: 1000
    data_margin: 3.0
    common_noise: false
    excitation: symmetric
    step_amplitude: 10.0
    delta: 0.3
    collocation: 41
    lqr_radius: 0.3
    blend_radius: 1.49
    blend_scale: 1.0e6
    residual_tol: 1.0e-3
evaluation: {n_paths: 500, T: 15.0, dt: 0.005, hjb_num: [81, 81], plot_paths: 10}
trainer: {enable_progress_bar: false}
