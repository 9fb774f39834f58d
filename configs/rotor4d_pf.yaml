# rotor4d_pf: the P-F method in 4-D with two inputs. A grid of bumps grows like q^n, so the centres are placed by
# the data: 400 Gaussian RBFs at seeded k-means centres of states uniform in 1.8 x D (the library's basis scale:
# room for the paths that leave D), one width per dimension equal to the centres' nearest-neighbour spacing, a
# centre on the equilibrium. The rest is the plant recipe (fresh noise per input mode, symmetric inputs whose
# amplitude follows the library's rule, gEDMD with the mass correction, B_delta from the centre spacing, the local
# stochastic LQR blended in) on N = 4e4 scrambled Sobol states, R = 100, and the
# default scattered collocation of 4-D (8 Sobol points per basis function). The data margin is 1 width, not the
# recipe's 3: with widths = spacing, 3 widths double the data box in every dimension, and in 4-D most states then
# fall where no bump is (measured: J/J* 1.103 with 3, 1.076 with 1). Nothing here is specific to the rotor:
# swap system.class_path for another 4-D system. Results: benchmarks/DIMENSION.md (P-F).
system:
  class_path: sdeoc_torch.systems.Rotor4D
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.RBFScattered
      init_args: {num_centers: 400, placement: kmeans, scale: 1.8, width_factor: 1.0}
    design: {n_states: 40000, n_realizations: 100, states: sobol, margin: 1.0}
    program: {constraint: inequality}
evaluation: {n_paths: 1000, T: 20.0, dt: 0.01, reference: false, baselines: [analytic, lqr_stochastic], plot_paths: 10}
