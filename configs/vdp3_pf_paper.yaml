# vdp3_pf with the paper's data sizes (docs/BENCHMARKS.md): N = 5e5, R = 1e3, dt = 0.01; otherwise the recipe of
# vdp3_pf.yaml, with 12 x 12 x 21 collocation points. Wall time and memory: benchmarks/RESULTS.md.
# Scale-out (the Gram pass; later stages run replicated, rank 0 writes): one GPU --trainer.accelerator gpu;
# N processes --trainer.devices N (Lightning starts them; gloo on CPU, NCCL on GPUs), or torchrun / srun
# with --trainer.devices = processes per node and --trainer.num_nodes.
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
      n_states: 500000
      n_realizations: 1000
      margin: 3.0
      common_noise: false
      excitation: symmetric
      amplitude: 10.0
    estimation: {generators: data, estimator: gedmd}
    program: {delta: 0.3, constraint: inequality, collocation: [12, 12, 21]}
    solver: {drop_tol: 1.0e-10, residual_tol: 0.001}
    local: {radius: 0.3, blend_radius: 4.92, blend_scale: 1.0e6}
evaluation: {n_paths: 2000, T: 20.0, dt: 0.002, reference: false, baselines: [lqr_linearization, lqr_stochastic]}
trainer: {enable_progress_bar: true, accelerator: cpu, devices: 1, num_nodes: 1, strategy: auto}
