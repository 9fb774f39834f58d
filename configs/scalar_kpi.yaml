# scalar_kpi, quick: system, method and nothing else -- the library's defaults (monomials of degree 0..4, k0 = 0 with
# the discount continuation, N = 5000 uniform states, R = 100, fresh noise per input mode, u = 0 and the unit step).
# The rules and their measurements: benchmarks/RECIPES.md; the method: benchmarks/KPI.md.
system:
  class_path: sdeoc_torch.systems.ScalarKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
evaluation: {n_paths: 500, T: 10.0, dt: 0.01, hjb_num: 4001}
