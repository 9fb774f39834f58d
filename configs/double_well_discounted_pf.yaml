# double_well_discounted with the P-F method: x1' = 4 x1 - 4 x1^3 + u, x2' = -2 x2 + u, additive noise
# [[0.7, x1], [0, 0.5]] dW, q = |x|^2, r = 1, discount gamma = 1 on D = [-2, 2]^2 (docs/BENCHMARKS.md). The discount
# enters the density constraint (-(M0 v + Mg W) + gamma v = h) and the judge's cost. The diffusion's cross term is
# too strong for Kushner's grid scheme, so J* comes from the wide-stencil grid reference (benchmarks/DISCOUNT.md).
system:
  class_path: sdeoc_torch.systems.DoubleWellDiscounted
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.RBFGrid
      init_args: {num_per_dim: 17, scale: 1.5}
    design: {dt: 0.01, n_states: 10000, n_realizations: 300, margin: 3.0, common_noise: false, excitation: symmetric, amplitude: 10.0}
    estimation: {generators: data, estimator: gedmd}
    program: {delta: 0.3, collocation: 41}
    solver: {residual_tol: 0.001}
    local: {radius: 0.3, blend_radius: 1.0, blend_scale: 1.0e6}
evaluation: {n_paths: 500, T: 10.0, dt: 0.005, baselines: [lqr_linearization, lqr_stochastic], plot_paths: 10}
