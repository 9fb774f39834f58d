import torch
import sdeoc_torch as sc
from sdeoc_torch.control import BlendedController, LocalDensity, design_local_lqr, fit_local_linear_model

system = sc.ScalarPF()                                      # dx = (0.01 x^3 + u) dt + 0.5 x dW, D = [-10, 10]
basis = sc.GaussianRBF.grid([[-18.0, 18.0]], 96, width=0.75 * 36 / 95)  # fixed centres/widths (buffers)
x = torch.linspace(-10, 10, 5, dtype=torch.float64)[:, None]
print(basis(x).shape)                                       # (5, 96)

# Operators from one-step data (streamed in bounded chunks, float64, seeded), as a plant gives them: fresh noise
# per input mode, inputs u = +-10, initial states on the basis box plus 3 widths
gens = sc.estimate_generators(system, basis, dt=0.01, n_states=3000, n_realizations=200, kind="pf",
                              estimator="gedmd", common_noise=False, excitation="symmetric", step_amplitude=10.0,
                              mass_correction=True, box=[[-18.9, 18.9]], seed=0)
print(gens.M0.shape, gens.Mg.shape)                         # (96, 96) (1, 96, 96)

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
