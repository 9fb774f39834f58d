# luo2d_kpi from a log of transitions (train.py --config configs/luo2d_kpi_logged.yaml --data FILE --out DIR): the
# Koopman generators L0, Lg regressed once on the log's training episodes (EDMD with control on monomials of degree
# 1..4), then policy iteration from k0 = 0 on their projected closed loop with the discount continuation, the sample
# states being the logged ones. Nothing here depends on how the log was taken. The system is named for its cost and
# for judging only: estimation never calls it. Results against the number of transitions: benchmarks/LOGGED.md.
system:
  class_path: sdeoc_torch.systems.Luo2dKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.MonomialBasis
      init_args: {degree: [1, 4], include_constant: false}
    k0: zero
    policy_iteration: {closed_loop: projected}
data: {held_out: 0.2, split_seed: 0, nonfinite: drop}
evaluation: {n_paths: 500, T: 10.0, dt: 0.01, hjb_num: [61, 61]}
