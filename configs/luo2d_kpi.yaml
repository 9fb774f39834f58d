# luo2d_kpi, quick: system, method and nothing else -- the library's defaults (monomials of degree 1..4: 14 terms,
# paper correction 3, docs/THEORY.md#correction-3; k0 = 0, not stabilising on the whole box, paper correction 9,
# docs/THEORY.md#correction-9: the discount continuation handles it; N = 5000 uniform states, R = 100, fresh noise
# per input mode). The rules and their measurements: benchmarks/RECIPES.md; the method: benchmarks/KPI.md.
system:
  class_path: sdeoc_torch.systems.Luo2dKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
evaluation: {n_paths: 500, T: 10.0, dt: 0.01, hjb_num: [61, 61]}
