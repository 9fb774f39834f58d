# vdp3_pf, quick: data-driven P-F control from plant-like data (the library's "plant" recipe), reduced sizes.
# - basis: 7 x 7 x 13 = 637 RBF on [-1.5, 1.5]^2 x [-4, 2] (spacing 0.5, widths 0.75 x spacing, a centre at 0); x3
#   reaches far below D because x3' = x3 - x3^2 + 0.5 u escapes in finite time and the reflecting basis edge is a
#   free wall to the program: where the paths go is knowledge of this problem, so the box is named here.
# - data: the recipe's (gEDMD with mass correction, fresh noise, symmetric inputs whose amplitude follows the
#   library's rule, a margin of 3 widths), N = 4e4 grid states, R = 300.
# - program: the >= form on 8 x 8 x 14 collocation points (3-D); B_delta, the local LQR's fit and blend regions from
#   the library's rules (benchmarks/RECIPES.md).
# No grid reference in 3-D: judged against the LQR baselines. Results: benchmarks/PF_CONTROL.md (vdp3 section).
system:
  class_path: sdeoc_torch.systems.VanDerPol3PF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.RBFGrid
      init_args: {num_per_dim: [7, 7, 13], box: [[-1.5, 1.5], [-1.5, 1.5], [-4.0, 2.0]], scale: 1.0, width_factor: 0.75}
    design: {n_states: 40000, n_realizations: 300}
    program: {constraint: inequality, collocation: [8, 8, 14]}
    solver: {drop_tol: 1.0e-10, residual_tol: 0.001}
evaluation: {n_paths: 300, T: 20.0, dt: 0.005, reference: false, baselines: [lqr_linearization, lqr_stochastic], plot_paths: 10}
