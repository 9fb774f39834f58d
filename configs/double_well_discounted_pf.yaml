# double_well_discounted with the P-F method: x1' = 4 x1 - 4 x1^3 + u, x2' = -2 x2 + u, additive noise
# [[0.7, x1], [0, 0.5]] dW, q = |x|^2, r = 1, discount gamma = 1 on D = [-2, 2]^2 (docs/BENCHMARKS.md). The discount
# enters the density constraint (-(M0 v + Mg W) + gamma v = h) and the judge's cost. The diffusion's cross term is
# too strong for Kushner's grid scheme, so J* comes from the wide-stencil grid reference (benchmarks/DISCOUNT.md).
# System and method only: the library's defaults (RECIPES.md). With a discount and noise that does not vanish at
# the origin the recipe uses neither B_delta nor the local LQR (methods.origin_is_the_target: the optimum need not
# hold the state at 0); the grid's box is chosen by the closed loop (here D), then gEDMD's generators against those of
# an SDE fitted to the simulator's transitions (here the fitted SDE: under additive noise gEDMD's per-function drift
# estimates stay noisy). Results: benchmarks/DISCOUNT.md.
system:
  class_path: sdeoc_torch.systems.DoubleWellDiscounted
method:
  class_path: sdeoc_torch.pipelines.PFControl
evaluation: {n_paths: 500, T: 10.0, dt: 0.005, baselines: [lqr_linearization, lqr_stochastic], plot_paths: 10}
