"""Controller synthesis: Koopman policy iteration, P-F convex programs, local LQR, blending.

Each submodule appends its own import line and ``__all__`` entries below.
"""

__all__: list[str] = []

from .kpi import KoopmanPolicyIteration, KPIResult, PolynomialPolicy, ValueFunction  # noqa: E402

__all__ += ["KoopmanPolicyIteration", "KPIResult", "PolynomialPolicy", "ValueFunction"]
