import torch
import sdeoc_torch as sc
from sdeoc_torch.control import BlendedController, LocalDensity, design_local_lqr, fit_local_linear_model

system = sc.ScalarPF()                                      # dx = (0.01 x^3 + u) dt + 0.5 x dW, D = [-10, 10]
basis = sc.GaussianRBF.grid([[-14.0, 14.0]], 61)            # fixed centres/widths (buffers), s = spacing
x = torch.linspace(-10, 10, 5, dtype=torch.float64)[:, None]
print(basis(x).shape)                                       # (5, 61)

# Operators from one-step data (streamed in bounded chunks, float64, seeded)
gens = sc.estimate_generators(system, basis, dt=0.01, n_states=3000, n_realizations=200,
                              kind="pf", estimator="edmd", mass_correction=True, box=[[-14.0, 14.0]], seed=0)
print(gens.M0.shape, gens.Mg.shape)                         # (61, 61) (1, 61, 61)

# The P-F convex program (cvxpy), and the density-ratio law u = Psi'w / Psi'v
ocp = sc.DensityOCP(gens, basis, system, delta=0.5)
problem = ocp.to_cvxpy()                                    # a cvxpy.Problem you can extend and re-solve
sol = ocp.solve()
print(sol.status, sol.solver, round(sol.objective, 1))

# Local stochastic LQR from data near the origin, blended in (eq. Blendingctrl)
local = design_local_lqr(fit_local_linear_model(system, dt=0.01, radius=1.0, seed=1), Q=1.0, r=system.r)
u = BlendedController(sol.controller, local.controller, LocalDensity.from_radius(local.P, 1.0, scale=1e6))
print(u(x).squeeze(1))

# Judge it: Monte Carlo on the true SDE with common random numbers, J/J* against the grid HJB optimum
res = sc.evaluate_controllers(system, {"pf": u, "lqr": sc.lqr_of_linearization(system)},
                              n_paths=200, T=10.0, dt=0.01, seed=0)
print(res.table())
sc.save_controller(u, "u.pt")
print(sc.load_controller("u.pt")(x).squeeze(1))
