# duffing_pf, quick: system, method and nothing else -- the library's defaults (the "plant" recipe: gEDMD with the
# mass correction from fresh noise per input mode, a symmetric input design whose amplitude follows the library's
# rule, a data margin of 3 widths; a 21 x 21 RBF grid on 1.8 x D, N = 2e4 grid states, R = 1000; B_delta, the local
# LQR's fit and blend regions and the collocation from their rules). The rules and their measurements:
# benchmarks/RECIPES.md.
system:
  class_path: sdeoc_torch.systems.DuffingPF
method:
  class_path: sdeoc_torch.pipelines.PFControl
evaluation: {n_paths: 500, T: 15.0, dt: 0.005, hjb_num: [81, 81], plot_paths: 10}
