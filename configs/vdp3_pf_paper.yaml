# vdp3_pf with the paper's data sizes (SPEC): N = 5e5, R = 1e3, dt = 0.01, on the measured basis (the paper's 512
# RBF, 8^3 with sigma_bar 0.14 on D, have no centre at 0 and end where x3' = x3 - x3^2 + 0.5 u escapes in finite
# time): 7 x 7 x 13 = 637 RBF on [-1.5, 1.5]^2 x [-4, 2] (s = spacing = 0.5, a centre at the origin), x3 reaching
# far below D because the reflecting box edge is a free wall to the program (at -3 the model-based law still
# pushed paths there: 17 of 300 diverged). delta = 0.3 (the origin bump), the >= form of the constraint,
# mass correction, the stochastic LQR blended on {x'Px < 4.92^2} (contains |x| <= 2 delta; lambda_max(P) = 67.3).
# Data-driven at paper size is NOT measured: at N = 4e4, R = 200 EDMD with fresh noise let 141 of 300 paths
# diverge and gEDMD with common noise made the program infeasible (benchmarks/PF_CONTROL.md); generators: model
# meets the target (99.67% at T = 20). Common noise (a simulator) here: the u = 1 minus u = 0 difference is less noisy.
# collocation: 14 per dimension on the centres' hull + one width (PFControl takes one int; the benchmark used a
# 0.35-spaced grid, 3024 points). Program: 160-400 s with Clarabel on 2 shared cores.
system:
  class_path: sdeoc_torch.systems.VanDerPol3PF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.RBFGrid
      init_args: {num_per_dim: [7, 7, 13], box: [[-1.5, 1.5], [-1.5, 1.5], [-4.0, 2.0]], scale: 1.0}
    generators: data
    estimator: edmd
    dt: 0.01
    n_states: 500000
    n_realizations: 1000
    common_noise: true
    delta: 0.3
    constraint: inequality
    collocation: 14
    lqr_radius: 0.3
    blend_radius: 4.92
    blend_scale: 1.0e6
    residual_tol: 1.0e-3
evaluation: {n_paths: 2000, T: 20.0, dt: 0.002, reference: false, baselines: [lqr]}
# Scale-out (the Gram pass; later stages run replicated, rank 0 writes): one GPU --trainer.accelerator gpu;
# N processes --trainer.devices N (Lightning starts them; gloo on CPU, NCCL on GPUs), or torchrun / srun
# with --trainer.devices = processes per node and --trainer.num_nodes. See benchmarks/RESULTS.md.
trainer: {enable_progress_bar: true, accelerator: cpu, devices: 1, num_nodes: 1, strategy: auto}
