# vdp3_pf, quick: model-based generators (data sizes below unused; paper N = 5e5, R = 1e3) on the measured basis (the paper's 512
# RBF, 8^3 with sigma_bar 0.14 on D, have no centre at 0 and end where x3' = x3 - x3^2 + 0.5 u escapes in finite
# time): 7 x 7 x 13 = 637 RBF on [-1.5, 1.5]^2 x [-4, 2] (s = spacing = 0.5, a centre at the origin), x3 reaching
# far below D because the reflecting box edge is a free wall to the program (at -3 the model-based law still
# pushed paths there: 17 of 300 diverged). delta = 0.3 (the origin bump), the >= form of the constraint,
# mass correction, the stochastic LQR blended on {x'Px < 4.92^2} (contains |x| <= 2 delta; lambda_max(P) = 67.3).
# Generators: model (Galerkin) meets the target at T = 20 (99.67% stabilised, J = 72.1 vs >= 225.1 for the LQR of
# the linearisation, 300 paths); no data-driven variant did (EDMD fresh noise N = 4e4, R = 200: 141 of 300 diverged;
# gEDMD with common noise: program infeasible), see benchmarks/PF_CONTROL.md.
# collocation: 14 per dimension on the centres' hull + one width (PFControl takes one int; the benchmark used a
# 0.35-spaced grid, 3024 points). Program: 160-400 s with Clarabel on 2 shared cores,
# so this config does NOT run in 2 minutes (no 3-D recipe that small was feasible: 5 x 5 x 9 bumps were not).
# Measured (OMP_NUM_THREADS=1): 320 s, 1.8 GB; 99.33% stabilised, 1 of 300 diverged, J = 99 +- 30 (stochastic LQR 54).
system:
  class_path: sdeoc_torch.systems.VanDerPol3PF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.RBFGrid
      init_args: {num_per_dim: [7, 7, 13], box: [[-1.5, 1.5], [-1.5, 1.5], [-4.0, 2.0]], scale: 1.0}
    generators: model
    dt: 0.01
    n_states: 40000
    n_realizations: 100
    common_noise: true
    delta: 0.3
    constraint: inequality
    collocation: 14
    lqr_radius: 0.3
    blend_radius: 4.92
    blend_scale: 1.0e6
    residual_tol: 1.0e-3
evaluation: {n_paths: 300, T: 20.0, dt: 0.002, reference: false, baselines: [lqr], plot_paths: 10}
trainer: {enable_progress_bar: false}
