# scalar_pf, quick (same as default.yaml). P-F convex method with data-driven EDMD generators on
# 61 Gaussian RBFs over a basis box of +-14 around D = +-10 (SPEC recipe: mass-conserving generators,
# h0 = Psi'1 on the kept centres, delta = 0.5, local stochastic LQR blended near the origin).
# Measured (OMP_NUM_THREADS=1 train.py, 500 paths, T = 10): J/J* = 0.999 +- 0.002, 100% stabilised, 8 s. With fresh
# noise and 96 RBF on +-18 (N = 7000, R = 2000) it scored 1.148 +- 0.028 through the pipeline: not adopted.
system:
  class_path: sdeoc_torch.systems.ScalarPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.RBFGrid
      init_args: {num_per_dim: 61, scale: 1.4}
    generators: data
    estimator: edmd
    dt: 0.01
    n_states: 3000
    n_realizations: 200
    delta: 0.5
    lqr_radius: 0.5
    blend_radius: 1.0
evaluation: {n_paths: 500, T: 10.0, dt: 0.01, hjb_num: 201, plot_paths: 10}
trainer: {enable_progress_bar: false}
