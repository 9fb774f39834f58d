# double_well_discounted with Koopman policy iteration (see double_well_discounted_pf.yaml for the problem): the
# discount is the final evaluation's, (Lc - gamma I) W = -b; with additive noise V(0) > 0, so the basis holds the
# constant (monomials of degree 0..4). Judged against J* of the wide-stencil grid reference (the cross diffusion
# refuses Kushner's scheme; benchmarks/DISCOUNT.md).
system:
  class_path: sdeoc_torch.systems.DoubleWellDiscounted
method:
  class_path: sdeoc_torch.pipelines.KPIControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.MonomialBasis
      init_args: {degree: [0, 4], include_constant: true}
    k0: zero
    design: {dt: 0.005, n_states: 5000, n_realizations: 100, states: uniform}
    policy_iteration: {max_iter: 60}
evaluation: {n_paths: 500, T: 10.0, dt: 0.005, baselines: [lqr_linearization, lqr_stochastic], plot_paths: 10}
