# scalar_pf, quick: the P-F convex method from plant-like data (fresh noise per input mode). 96 Gaussian RBFs on
# a basis box of +-18 around D = +-10 (widths 0.75 x spacing), gEDMD generators with the mass correction, inputs
# u = +-10, N = 3000 states on a grid over the basis box plus 3 widths, R = 200; delta = 0.5, the local stochastic LQR
# blended near the origin. Results and the factor studies behind each choice: benchmarks/PF_CONTROL.md,
# benchmarks/PF_FACTORS.md.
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
      n_states: 3000
      n_realizations: 200
      margin: 3.0
      common_noise: false
      excitation: symmetric
      amplitude: 10.0
    estimation: {generators: data, estimator: gedmd}
    program: {delta: 0.5}
evaluation: {n_paths: 500, T: 10.0, dt: 0.01, hjb_num: 201, plot_paths: 10}
