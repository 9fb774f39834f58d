# rotor6d (n = 6, three inputs, exact optimum V* = 0.5 |x|^2 and u*), KPI from k0 = 0; judged against the exact
# optimum (docs/JUDGING.md). Results: benchmarks/DIMENSION.md. Nothing here is tuned to the rotor:
# * monomials of degree 1..6: KPI needs q in its value basis (q here is of degree 6; any polynomial cost of degree
#   <= 6 fits; a cost they do not hold joins the value basis as one more function, the law staying in the
#   monomials), and the improved law is fitted in the same basis;
# * N = 30000 states (about 30 per basis function, K = 923), R = 20: the generators of K functions need N >> K, and
#   the data pass, whose cost grows like N R K, must fit the time budget;
# * closed_loop: projected: no fresh data per iteration, so the iteration is deterministic and converges; with
#   fresh data per iteration the noise of K = 923 coefficients keeps the iterates moving and tol is never met;
# * common_noise: true (any simulator can; a plant cannot): the control generators are differences of the estimates
#   of two input modes, and with fresh noise per mode their noise at K = 923 makes even the projected closed loop of
#   the exact law u* look unstable (spectral abscissa > 0), so that the discount continuation never ends.
system:
  class_path: sdeoc_torch.systems.Rotor6D
method:
  class_path: sdeoc_torch.pipelines.KPIControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.MonomialBasis
      init_args: {degree: [1, 6], include_constant: false}
    k0: zero
    policy_iteration: {closed_loop: projected}
    design: {dt: 0.01, n_states: 30000, n_realizations: 20, states: uniform, common_noise: true}
evaluation: {n_paths: 1000, T: 20.0, dt: 0.01}
