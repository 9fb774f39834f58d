# duffing_pf with the paper's data sizes (SPEC): N = 2e5, R = 1e3, dt = 0.01, on the measured basis (17 x 17 = 289
# RBF on [-3, 3]^2, s = 0.375; the paper's 225 RBF with sigma_bar 0.14, i.e. s ~ 0.1 in exp(-d^2/(2 s^2)), are
# narrower than their spacing 0.29 and sit on D only). gEDMD on fresh noise per input mode with u = +-10, the states
# on the basis box plus 3 widths (as duffing_pf.yaml), mass correction, delta = 0.3,
# 41 x 41 collocation, stochastic LQR blended on {x'Px < 1.49^2} (contains |x| <= 2 delta). See
# benchmarks/PF_CONTROL.md.
system:
  class_path: sdeoc_torch.systems.DuffingPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.RBFGrid
      init_args: {num_per_dim: 17, scale: 1.5}
    generators: data
    estimator: gedmd
    dt: 0.01
    n_states: 200000
    n_realizations: 1000
    data_margin: 3.0
    common_noise: false
    excitation: symmetric
    step_amplitude: 10.0
    delta: 0.3
    collocation: 41
    lqr_radius: 0.3
    blend_radius: 1.49
    blend_scale: 1.0e6
    residual_tol: 1.0e-3
evaluation: {n_paths: 4000, T: 20.0, dt: 0.005, hjb_num: [121, 121]}
# Scale-out (the Gram pass; later stages run replicated, rank 0 writes): one GPU --trainer.accelerator gpu;
# N processes --trainer.devices N (Lightning starts them; gloo on CPU, NCCL on GPUs), or torchrun / srun
# with --trainer.devices = processes per node and --trainer.num_nodes. See benchmarks/RESULTS.md.
trainer: {enable_progress_bar: true, accelerator: cpu, devices: 1, num_nodes: 1, strategy: auto}
