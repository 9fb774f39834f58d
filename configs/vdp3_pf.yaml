# vdp3_pf, quick: data-driven P-F control from plant-like data (fresh noise per input mode), reduced sizes.
# - basis: 7 x 7 x 13 = 637 RBF on [-1.5, 1.5]^2 x [-4, 2] (spacing 0.5, widths 0.75 x spacing, a centre at 0); x3
#   reaches far below D because x3' = x3 - x3^2 + 0.5 u escapes in finite time and the reflecting basis edge is a
#   free wall to the program.
# - data: gEDMD, N = 4e4 grid states covering the basis box plus 3 widths, R = 300, inputs u = +-10.
# - program: delta = 0.3, the >= form, mass correction, perspective cost on 8 x 8 x 14 collocation points; the
#   stochastic LQR fitted from data on |x| <= delta, blended on the smallest level set of its P that contains
#   |x| <= 2 delta (the library's rule, benchmarks/RECIPES.md).
# No grid reference in 3-D: judged against the LQR baselines. Results: benchmarks/PF_CONTROL.md (vdp3 section).
system:
  class_path: sdeoc_torch.systems.VanDerPol3PF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.RBFGrid
      init_args: {num_per_dim: [7, 7, 13], box: [[-1.5, 1.5], [-1.5, 1.5], [-4.0, 2.0]], scale: 1.0, width_factor: 0.75}
    design:
      dt: 0.01
      n_states: 40000
      n_realizations: 300
      margin: 3.0
      common_noise: false
      excitation: symmetric
      amplitude: 10.0
    estimation: {generators: data, estimator: gedmd}
    program: {delta: 0.3, constraint: inequality, collocation: [8, 8, 14]}
    solver: {drop_tol: 1.0e-10, residual_tol: 0.001}
    local: {blend_scale: 1.0e6}
evaluation: {n_paths: 300, T: 20.0, dt: 0.005, reference: false, baselines: [lqr_linearization, lqr_stochastic], plot_paths: 10}
