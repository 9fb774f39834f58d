# luo2d_kpi, quick: monomials of degree 1..4 (14 terms, SPEC error 3), k0 = 0 (not stabilising on the whole
# box, SPEC error 9: the discount continuation of KoopmanPolicyIteration handles it). Smaller N than the paper.
system:
  class_path: sdeoc_torch.systems.Luo2dKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
  init_args:
    basis:
      class_path: sdeoc_torch.pipelines.MonomialBasis
      init_args: {degree: [1, 4], include_constant: false}
    k0: zero
    dt: 0.01
    n_states: 3000
    n_realizations: 50
    max_iter: 30
evaluation: {n_paths: 500, T: 10.0, dt: 0.01, hjb_num: [61, 61]}
trainer: {enable_progress_bar: false}
