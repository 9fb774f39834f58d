# scalar_kpi, quick: system, method and nothing else -- the library's defaults in 1-D and 2-D (the value dictionary
# of monomials of degree 0..2 and 9 Gaussian RBF per dimension on D, k0 = the local LQR fitted from data, the
# pointwise closed loop on u = +-a data, the fixed discount schedule, a Monte Carlo check of the returned law;
# N = 5000 uniform states, R = 1000, fresh noise per input mode).
# The rules and their measurements: benchmarks/RECIPES.md; the method: benchmarks/KPI.md.
system:
  class_path: sdeoc_torch.systems.ScalarKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
evaluation: {n_paths: 500, T: 10.0, dt: 0.01, hjb_num: 4001}
