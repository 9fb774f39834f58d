# duffing_pf from a log of transitions (train.py --config configs/duffing_pf_logged.yaml --data FILE --out DIR): a
# control-affine SDE fitted to the log's training episodes (drift, input field and diffusion regressed on monomials
# of degree 3 over the transitions in the task's box), then the P-F designed-data recipe on that model with its
# Galerkin generators (the basis selection, the local LQR and the program's rules of designed data). data.model: auto
# (the default) regresses the P-F generators on the log itself instead where the fit's held-out lack of fit says the
# fields miss the log; `data: {model: sde}` / `{model: generators}` force one route. Nothing here
# depends on how the log was taken. The system is named for its cost and for judging only: estimation never calls
# it. The reference grid is given per dimension (81 nodes each), so the config runs for a system of any n.
# Results against the number of transitions: benchmarks/LOGGED.md.
system:
  class_path: sdeoc_torch.systems.DuffingPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
data: {held_out: 0.2, split_seed: 0, nonfinite: drop}
evaluation: {n_paths: 500, T: 15.0, dt: 0.005, hjb_num: 81, plot_paths: 10}
