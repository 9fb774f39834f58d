# duffing_pf with the paper's data sizes (docs/BENCHMARKS.md): N = 2e5, R = 1e3, dt = 0.01, on the basis and data
# design of duffing_pf.yaml. Results: benchmarks/RESULTS.md, benchmarks/PF_CONTROL.md.
# Scale-out (the Gram pass; later stages run replicated, rank 0 writes): one GPU --trainer.accelerator gpu;
# N processes --trainer.devices N (Lightning starts them; gloo on CPU, NCCL on GPUs), or torchrun / srun
# with --trainer.devices = processes per node and --trainer.num_nodes.
system:
  class_path: sdeoc_torch.systems.DuffingPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.RBFGrid
      init_args: {num_per_dim: 17, scale: 1.5}
    design:
      dt: 0.01
      n_states: 200000
      n_realizations: 1000
      margin: 3.0
      common_noise: false
      excitation: symmetric
      amplitude: 10.0
    estimation: {generators: data, estimator: gedmd}
    program: {delta: 0.3, collocation: 41}
    solver: {residual_tol: 0.001}
    local: {radius: 0.3, blend_radius: 1.49, blend_scale: 1.0e6}
evaluation: {n_paths: 4000, T: 20.0, dt: 0.005, hjb_num: [121, 121]}
trainer: {enable_progress_bar: true, accelerator: cpu, devices: 1, num_nodes: 1, strategy: auto}
