"""The closed-loop score that KPI's check and the P-F box selection share, against the closed-form cost of a scalar
linear SDE with multiplicative noise under a linear law."""

from __future__ import annotations

import math

import pytest
import torch

from sdeoc_torch.control.closed_loop import best_closed_loop, closed_loop_score
from sdeoc_torch.control.lqr import LinearFeedback
from sdeoc_torch.systems import LinearSDE


def _system() -> LinearSDE:
    return LinearSDE(A=0.5, B=1.0, Q=1.0, r=1.0, sigma=0.4, box=[[-1.0, 1.0]])


def test_mean_cost_matches_the_closed_form():
    # dx = (0.5 - k) x dt + 0.4 x dW under u = -k x: E x_t^2 = x0^2 exp(-c t), c = 2 (k - 0.5) - 0.16, so
    # J(x0) = (1 + k^2) x0^2 (1 - e^{-c T}) / c, and E x0^2 = 1/3 for x0 ~ U(-1, 1)
    k, T = 2.0, 10.0
    c = 2.0 * (k - 0.5) - 0.16
    exact = (1.0 + k**2) / 3.0 * (1.0 - math.exp(-c * T)) / c
    score = closed_loop_score(_system(), LinearFeedback(torch.tensor([[k]], dtype=torch.float64)), 4000, T, 1e-3,
                              seed=3)
    assert score["diverged_share"] == 0.0 and score["near_origin_share"] == 1.0
    assert score["mean_cost"] == pytest.approx(exact, rel=0.04)


def test_same_draws_for_every_law_and_divergence_counted():
    system = _system()
    good = LinearFeedback(torch.tensor([[2.0]], dtype=torch.float64))
    a = closed_loop_score(system, good, 64, 5.0, 1e-2, seed=11)
    assert a == closed_loop_score(system, good, 64, 5.0, 1e-2, seed=11)
    assert a != closed_loop_score(system, good, 64, 5.0, 1e-2, seed=12)
    bad = closed_loop_score(system, LinearFeedback(torch.tensor([[-1.0]], dtype=torch.float64)), 64, 20.0, 1e-2,
                            seed=11)
    assert bad["diverged_share"] == 1.0 and bad["mean_cost"] == math.inf


def test_best_closed_loop_prefers_fewer_diverged_paths_then_lower_cost():
    scores = {1.8: {"diverged_share": 0.0, "mean_cost": 2.0}, 1.0: {"diverged_share": 0.004, "mean_cost": 1.0}}
    assert best_closed_loop(scores) == 1.8
    scores[1.0]["diverged_share"] = 0.0
    assert best_closed_loop(scores) == 1.0
