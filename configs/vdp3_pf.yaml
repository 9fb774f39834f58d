# vdp3_pf, quick: data-driven P-F control from plant-like data (fresh noise per input mode), the recipe measured in
# benchmarks/PF_CONTROL.md (vdp3 section), at reduced sizes (R = 300, 8 x 8 x 14 collocation points, eval dt 5e-3):
# - basis: 7 x 7 x 13 = 637 RBF on [-1.5, 1.5]^2 x [-4, 2] (spacing 0.5, s = 0.75 x spacing, a centre at 0; with
#   s = spacing the same run scored J = 85.2 with 1 of 300 diverged, worse than the stochastic LQR); x3 reaches far below
#   D because x3' = x3 - x3^2 + 0.5 u escapes in finite time and the reflecting basis edge is a free wall to the
#   program (a wall at -3 let 17 of 300 model-based paths diverge).
# - data: gEDMD (drift/diffusion moments per state: no O(dt) bias), N = 4e4 states on a grid covering the basis box
#   plus 3 widths (data_margin: without it the outer bumps are half unsampled), R = 300 successors, inputs
#   u = +-10 (excitation symmetric, step_amplitude 10: the control generator's noise falls like 1/amplitude).
# - program: delta = 0.3 (the origin bump), the >= form, mass correction, perspective cost on 8 x 8 x 14
#   collocation points (spacing ~0.55); the stochastic LQR fitted from data blended on {x'Px < 4.92^2}.
# Measured (OMP_NUM_THREADS=1): 100% stabilised, J = 40.5 +- 2.4 vs >= 284.1 for the LQR of the linearisation (95%)
# and 55.5 for the stochastic LQR everywhere; stages 64 s (data 22 s, program 19 s, evaluation 22 s) on the quiet
# 2-core machine. With s = spacing: 99.67%, J = 85.2, 1 min 16 s wall, 1.1 GB; with s = spacing, R = 1000 and
# 12 x 12 x 21 points: 100%, J = 63.1 vs >= 200.9, 4 min 25 s (benchmarks/PF_CONTROL.md).
system:
  class_path: sdeoc_torch.systems.VanDerPol3PF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.RBFGrid
      init_args: {num_per_dim: [7, 7, 13], box: [[-1.5, 1.5], [-1.5, 1.5], [-4.0, 2.0]], scale: 1.0,
                 width_factor: 0.75}
    generators: data
    estimator: gedmd
    dt: 0.01
    n_states: 40000
    n_realizations: 300
    data_margin: 3.0
    common_noise: false
    excitation: symmetric
    step_amplitude: 10.0
    delta: 0.3
    constraint: inequality
    collocation: [8, 8, 14]
    drop_tol: 1.0e-10
    lqr_radius: 0.3
    blend_radius: 4.92
    blend_scale: 1.0e6
    residual_tol: 1.0e-3
evaluation: {n_paths: 300, T: 20.0, dt: 0.005, reference: false, baselines: [lqr_linearization, lqr_stochastic],
             plot_paths: 10}
trainer: {enable_progress_bar: false}
