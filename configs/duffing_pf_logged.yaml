# duffing_pf from a log of transitions (train.py --config configs/duffing_pf_logged.yaml --data FILE --out DIR): the
# P-F program on generators regressed on the log's training episodes (gEDMD with control, mass correction), the local
# LQR fitted on the logged transitions near the origin. Nothing here depends on how the log was taken: the dynamics,
# the input range and the state range are the log's; the basis, B_delta and the local regions follow the library's
# rules for the task's box. The system is named for its cost and for judging only: estimation never calls it.
# Results against the number of transitions: benchmarks/LOGGED.md.
system:
  class_path: sdeoc_torch.systems.DuffingPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
data: {held_out: 0.2, split_seed: 0, nonfinite: drop}
evaluation: {n_paths: 500, T: 15.0, dt: 0.005, hjb_num: [81, 81], plot_paths: 10}
