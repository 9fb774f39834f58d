# vdp3_pf with the paper's data sizes (SPEC): 512 RBF (8^3, authors' sigma_bar 0.14 -> s ~ 0.1), N = 5e5, R = 1e3.
system:
  class_path: sdeoc_torch.systems.VanDerPol3PF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.RBFGrid
      init_args: {num_per_dim: 8, scale: 1.0, width: 0.099}
    generators: data
    dt: 0.01
    n_states: 500000
    n_realizations: 1000
    delta: 0.3
    residual_tol: 1.0e-3
evaluation: {n_paths: 2000, T: 20.0, dt: 0.005, reference: false, baselines: [lqr]}
# Scale-out (the Gram pass; later stages run replicated, rank 0 writes): one GPU --trainer.accelerator gpu;
# N processes --trainer.devices N (Lightning starts them; gloo on CPU, NCCL on GPUs), or torchrun / srun
# with --trainer.devices = processes per node and --trainer.num_nodes. See benchmarks/RESULTS.md.
trainer: {enable_progress_bar: true, accelerator: cpu, devices: 1, num_nodes: 1, strategy: auto}
