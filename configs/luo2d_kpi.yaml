# luo2d_kpi, quick: system, method and nothing else -- the library's defaults in 1-D and 2-D (as scalar_kpi.yaml:
# monomials of degree 0..2 and 9 x 9 Gaussian RBF on D, 87 functions; k0 = the local LQR fitted from data, close to
# u = 0 here because g(0) = 0, which does not stabilise the whole box, paper correction 9,
# docs/THEORY.md#correction-9: the discount schedule handles it; N = 5000 uniform states, R = 1000, fresh noise per
# input mode). The rules and their measurements: benchmarks/RECIPES.md; the method: benchmarks/KPI.md.
system:
  class_path: sdeoc_torch.systems.Luo2dKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
evaluation: {n_paths: 500, T: 10.0, dt: 0.01, hjb_num: [61, 61]}
