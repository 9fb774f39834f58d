# duffing_pf, quick: 17 x 17 = 289 RBF on [-3, 3]^2 (scale 1.5, widths = spacing, a centre at the origin),
# gEDMD generators with the mass correction from fresh noise per input mode, inputs u = +-10, N = 2e4 grid states
# over the basis box plus 3 widths, R = 1000; delta = 0.3, perspective cost on a 41 x 41 collocation grid. The local
# stochastic LQR is fitted on |x| <= delta and blended on the smallest level set of its P that contains |x| <= 2 delta
# (the library's rule, benchmarks/RECIPES.md). Results and the blend-region study: benchmarks/PF_CONTROL.md.
system:
  class_path: sdeoc_torch.systems.DuffingPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.RBFGrid
      init_args: {num_per_dim: 17, scale: 1.5}
    design:
      dt: 0.01
      n_states: 20000
      n_realizations: 1000
      margin: 3.0
      common_noise: false
      excitation: symmetric
      amplitude: 10.0
    estimation: {generators: data, estimator: gedmd}
    program: {delta: 0.3, collocation: 41}
    solver: {residual_tol: 0.001}
    local: {blend_scale: 1.0e6}
evaluation: {n_paths: 500, T: 15.0, dt: 0.005, hjb_num: [81, 81], plot_paths: 10}
