import torch

import sdeoc_torch as sc
from sdeoc_torch.options import DataDesign, EstimationOptions, LocalLQROptions, ProgramOptions

system = sc.ScalarPF()                                      # dx = (0.01 x^3 + u) dt + 0.5 x dW, D = [-10, 10]
basis = sc.GaussianRBF.grid([[-18.0, 18.0]], 96, width=0.75 * 36 / 95)  # fixed centres/widths (buffers)
x = torch.linspace(-10, 10, 5, dtype=torch.float64)[:, None]
print(basis(x).shape)                                       # (5, 96)

# How the data are taken (the recipe of configs/default.yaml): as a plant gives them, fresh noise per input mode,
# inputs u = +-10, N x R = 3000 x 200 initial states on a grid over the basis box plus 3 widths, seeded
design = DataDesign(dt=0.01, n_states=3000, n_realizations=200, margin=3.0, common_noise=False,
                    excitation="symmetric", amplitude=10.0, seed=0)
estimation = EstimationOptions(estimator="gedmd", mass_correction=True)

# Operators from one-step data (streamed in bounded chunks, float64)
gens = sc.estimate_generators(system, basis, design, estimation, box=[[-18.0, 18.0]])
print(gens.M0.shape, gens.Mg.shape)                         # (96, 96) (1, 96, 96)

# The P-F convex program (cvxpy), and the density-ratio law u = Psi'w / Psi'v
program = ProgramOptions(delta=0.5)
ocp = sc.DensityOCP(gens, basis, system, program)
problem = ocp.to_cvxpy()                                    # a cvxpy.Problem you can extend and re-solve
sol = ocp.solve()
print(sol.status, sol.solver, round(sol.objective, 1))

# The same program blended near the origin with a local stochastic LQR fitted from data: the library's recipe
# (the one train.py runs), u = (rho_L u_L + rho u_pf) / (rho_L + rho)
local_options = LocalLQROptions(radius=0.5, blend_radius=1.0)
local = sc.local_lqr_from_data(system, design, local_options)
u = sc.pf_controller(gens, basis, system, local, program, blend=local_options).controller
print(u(x).squeeze(1))

# Judge it: Monte Carlo on the true SDE with common random numbers, J/J* against the grid HJB optimum
res = sc.evaluate_controllers(system, {"pf": u, "lqr": sc.lqr_of_linearization(system)},
                              n_paths=200, T=10.0, dt=0.01, seed=0)
print(res.table())
sc.save_controller(u, "u.safetensors")                     # tensors + a JSON spec: no pickle
print(sc.load_controller("u.safetensors")(x).squeeze(1))
sc.export_controller(u, "u.pt2")                            # a program torch alone runs (no sdeoc_torch needed)
print(torch.export.load("u.pt2").module()(x).squeeze(1))
