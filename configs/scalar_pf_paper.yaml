# scalar_pf with the paper's data sizes (SPEC): 75 RBF, N = 5e3, R = 2e3, dt = 0.01 (basis box +-14, SPEC recipe).
system:
  class_path: sdeoc_torch.systems.ScalarPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.RBFGrid
      init_args: {num_per_dim: 75, scale: 1.4}
    generators: data
    estimator: edmd
    dt: 0.01
    n_states: 5000
    n_realizations: 2000
    delta: 0.5
evaluation: {n_paths: 4000, T: 20.0, dt: 0.005, hjb_num: 401}
trainer: {enable_progress_bar: true}
