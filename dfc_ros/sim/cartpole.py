"""Batched CartPole-v1 physics and the remote-POMDP control reward.

The equations, constants and termination limits are Gymnasium's ``CartPoleEnv``
(Euler integration, tau = 0.02 s); ``tests/test_sim.py`` checks this batched
port against Gymnasium step for step. The sim node steps Gymnasium's own env;
training and evaluation step many episodes at once through ``step_batch``.

State: ``(x, x_dot, theta, theta_dot)`` float64, shape ``(N, 4)``.
Action: 0 = push left, 1 = push right.
Episode end: ``|x| > 2.4`` or ``|theta| > 12 deg`` (terminated), or
``MAX_STEPS`` = 500 steps (truncated).
"""

from __future__ import annotations

import numpy as np

GRAVITY = 9.8
MASS_CART = 1.0
MASS_POLE = 0.1
TOTAL_MASS = MASS_CART + MASS_POLE
POLE_HALF_LENGTH = 0.5
POLE_MASS_LENGTH = MASS_POLE * POLE_HALF_LENGTH
FORCE_MAG = 10.0
TAU = 0.02
X_THRESHOLD = 2.4
THETA_THRESHOLD = 12 * 2 * np.pi / 360
MAX_STEPS = 500

# The paper's reward -|x|/x_max - |theta|/theta_max with x_max = 4.8 m, theta_max = 2pi/15.
X_MAX = 4.8
THETA_MAX = 2 * np.pi / 15
# Survival offset: without one the paper's reward is always <= 0, so ending the episode early
# would pay. With 1.0 every surviving step earns >= 0 (|x|/4.8 <= 0.5 and |theta|/(2pi/15)
# <= 0.5 inside the termination limits). The authors' code uses 0.7 with other scales.
SURVIVAL_OFFSET = 1.0


def step_batch(state: np.ndarray, action: np.ndarray) -> np.ndarray:
    """One Euler step of Gymnasium's CartPole for every row of ``state``; returns the new state."""
    x, x_dot, theta, theta_dot = state.T
    force = np.where(action == 1, FORCE_MAG, -FORCE_MAG)
    costheta = np.cos(theta)
    sintheta = np.sin(theta)
    temp = (force + POLE_MASS_LENGTH * theta_dot**2 * sintheta) / TOTAL_MASS
    thetaacc = (GRAVITY * sintheta - costheta * temp) / (
        POLE_HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * costheta**2 / TOTAL_MASS)
    )
    xacc = temp - POLE_MASS_LENGTH * thetaacc * costheta / TOTAL_MASS
    x = x + TAU * x_dot
    x_dot = x_dot + TAU * xacc
    theta = theta + TAU * theta_dot
    theta_dot = theta_dot + TAU * thetaacc
    return np.stack([x, x_dot, theta, theta_dot], axis=1)


def terminated(state: np.ndarray) -> np.ndarray:
    """True where the cart left the track or the pole fell past 12 degrees."""
    return (np.abs(state[:, 0]) > X_THRESHOLD) | (np.abs(state[:, 2]) > THETA_THRESHOLD)


def control_reward(state: np.ndarray) -> np.ndarray:
    """The paper's per-step control reward plus the survival offset (see ``SURVIVAL_OFFSET``)."""
    return SURVIVAL_OFFSET - np.abs(state[:, 0]) / X_MAX - np.abs(state[:, 2]) / THETA_MAX


def reset_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """Gymnasium's reset distribution: every component uniform in [-0.05, 0.05]."""
    return rng.uniform(-0.05, 0.05, size=(n, 4))


def random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """The paper's random-state distribution for VQ-VAE data (x, x_dot, theta, theta_dot)."""
    low = np.array([-1.2, -2.0, -0.2075, -3.0])
    return rng.uniform(low, -low, size=(n, 4))
