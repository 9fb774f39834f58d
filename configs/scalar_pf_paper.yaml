# scalar_pf with the paper's data sizes (docs/BENCHMARKS.md): N = 5e3, R = 2e3, dt = 0.01; basis and data design as
# scalar_pf.yaml (the paper's 75 RBF on D lose paths at the box edge). Results: benchmarks/RESULTS.md,
# benchmarks/PF_CONTROL.md.
system:
  class_path: sdeoc_torch.systems.ScalarPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.RBFGrid
      init_args: {num_per_dim: 96, scale: 1.8, width_factor: 0.75}
    design:
      dt: 0.01
      n_states: 5000
      n_realizations: 2000
      margin: 3.0
      common_noise: false
      excitation: symmetric
      amplitude: 10.0
    estimation: {generators: data, estimator: gedmd}
    program: {delta: 0.5}
    local: {radius: 1.0, blend_radius: 1.0, blend_scale: 1.0e6}
evaluation: {n_paths: 4000, T: 20.0, dt: 0.005, hjb_num: 4001}
trainer: {enable_progress_bar: true}
