# Default run (make train): scalar_pf, quick. P-F convex method (data-driven) on
# 96 Gaussian RBFs over a basis box of +-18 around D = +-10 (s = 0.75 x spacing; +-14 let paths diverge at the edge),
# gEDMD generators from plant-like data: fresh noise per input mode, inputs u = +-10 (the control generator's noise
# falls like 1/amplitude), N = 3000 states on a grid over the basis box plus 3 widths, R = 200; SPEC recipe
# otherwise (mass-conserving generators, h0 = Psi'1 on the kept centres, delta = 0.5, local stochastic LQR blended
# near the origin).
# Measured (OMP_NUM_THREADS=1 train.py, 500 paths, T = 10): J/J* = 1.0008 +- 0.0006, 100% stabilised, 7 s
# (data seeds 1, 2 with other evaluation seeds: 1.0011, 1.0020; with s = spacing 1.009, 1.0087, 1.0072; with
# s = 1.25 x spacing 1.22 and 43% stabilised; the cause of that sensitivity is not isolated). The
# previous default (EDMD, 61 RBF on +-14, u in {0, 1}, common noise) scored 0.999 but needs replayable noise; with
# fresh noise EDMD scored 1.24 (3 seeds, benchmarks/PF_FACTORS.md) where this design scores 1.005.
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
    n_states: 3000
    n_realizations: 200
    data_margin: 3.0
    common_noise: false
    excitation: symmetric
    step_amplitude: 10.0
    delta: 0.5
    lqr_radius: 0.5
    blend_radius: 1.0
evaluation: {n_paths: 500, T: 10.0, dt: 0.01, hjb_num: 201, plot_paths: 10}
trainer: {enable_progress_bar: false}
