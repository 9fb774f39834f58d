# duffing_pf, quick: 15 x 15 RBF on a basis box 1.4 x D, reduced data (paper: 225 RBF, N = 2e5, R = 1e3).
system:
  class_path: sdeoc_torch.systems.DuffingPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.RBFGrid
      init_args: {num_per_dim: 15, scale: 1.4}
    generators: data
    dt: 0.01
    n_states: 6000
    n_realizations: 50
    delta: 0.5
    residual_tol: 1.0e-3
evaluation: {n_paths: 300, T: 10.0, dt: 0.01, hjb_num: [61, 61], plot_paths: 10}
trainer: {enable_progress_bar: false}
