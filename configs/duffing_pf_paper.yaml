# duffing_pf with the paper's data sizes (SPEC): 225 RBF (15 x 15; the paper's sigma_bar 0.14 is the authors'
# exp(-d^2/sigma^2) convention, i.e. s = 0.14 / sqrt(2) ~ 0.1), N = 2e5, R = 1e3, dt = 0.01.
system:
  class_path: sdeoc_torch.systems.DuffingPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.RBFGrid
      init_args: {num_per_dim: 15, scale: 1.0, width: 0.099}
    generators: data
    dt: 0.01
    n_states: 200000
    n_realizations: 1000
    delta: 0.5
    residual_tol: 1.0e-3
evaluation: {n_paths: 4000, T: 20.0, dt: 0.005, hjb_num: [121, 121]}
# Scale-out (the Gram pass; later stages run replicated, rank 0 writes): one GPU --trainer.accelerator gpu;
# N processes --trainer.devices N (Lightning starts them; gloo on CPU, NCCL on GPUs), or torchrun / srun
# with --trainer.devices = processes per node and --trainer.num_nodes. See benchmarks/RESULTS.md.
trainer: {enable_progress_bar: true, accelerator: cpu, devices: 1, num_nodes: 1, strategy: auto}
