# luo2d_kpi from a log of transitions (train.py --config configs/luo2d_kpi_logged.yaml --data FILE --out DIR): a
# control-affine SDE fitted to the log's training episodes (drift, input field and diffusion regressed on monomials
# of degree 3 over the transitions in the task's box; data.model: auto, the default), then KPI's designed-data recipe
# on that model with its own fields (the default dictionary, the first policy checked on the model, the pointwise
# closed loop). Nothing here depends on how the log was taken. The system is named for its cost and for judging
# only: estimation never calls it. Results against the number of transitions: benchmarks/LOGGED.md.
system:
  class_path: sdeoc_torch.systems.Luo2dKPI
method:
  class_path: sdeoc_torch.pipelines.KPIControl
data: {held_out: 0.2, split_seed: 0, nonfinite: drop}
evaluation: {n_paths: 500, T: 10.0, dt: 0.01, hjb_num: 61}
