# vdp3_pf, quick: 6^3 RBF, reduced data (paper: 512 RBF, N = 5e5, R = 1e3). 3-D: no grid-HJB reference, J only.
system:
  class_path: sdeoc_torch.systems.VanDerPol3PF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.RBFGrid
      init_args: {num_per_dim: 6, scale: 1.4}
    generators: data
    dt: 0.01
    n_states: 4000
    n_realizations: 20
    delta: 0.3
    residual_tol: 1.0e-3
    collocation: 10
evaluation: {n_paths: 200, T: 10.0, dt: 0.01, reference: false, baselines: [lqr], plot_paths: 10}
trainer: {enable_progress_bar: false}
