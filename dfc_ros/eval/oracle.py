"""The renderer-aware limit of Level A: what a codec that knows the camera can reach with the bits
of a VQ message.

At ``v`` bits per feature a message has ``8 v`` bits. The oracle spends them on the current
frame's state: cart position ``x`` and pole angle ``theta``, ``4 v`` bits each, uniformly
quantized over the track (|x| <= 2.4 m) and the pole's range (|theta| <= 12 degrees, the
episode limits; cell midpoints). The receiver re-renders the observation with the camera
(``sim/render.py``): the current frame from this step's quantized state, the previous frame from
the previous step's (which it received then; at a reset both frames are the first state's, as
the camera duplicates the first frame). PSNR is that of the received observation against the
true one, per step, averaged over every step of upright-controller episodes (:func:`upright_action`,
a bang-bang PD law on the true state that keeps the pole up for 500 steps from Gymnasium's resets).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from dfc_ros.codec.vqvae import LEVELS, N_FEATURES
from dfc_ros.sim import cartpole
from dfc_ros.sim.episodes import upright_action
from dfc_ros.sim.render import DEFAULT_CAMERA, Camera

X_RANGE = cartpole.X_THRESHOLD  # |x| quantized over [-X_RANGE, X_RANGE]
THETA_RANGE = cartpole.THETA_THRESHOLD  # |theta| over [-THETA_RANGE, THETA_RANGE]


@dataclass
class OracleConfig:
    episodes: int = 20  # upright-controller episodes (500 steps each unless one fails)
    seed: int = 0  # seed of their resets
    max_steps: int = cartpole.MAX_STEPS  # steps per episode
    out: str = "results/level_a_limit.json"  # results JSON


def quantize_state(state: np.ndarray, bits_per_feature: int) -> np.ndarray:
    """States ``(N, 4)`` with x and theta replaced by the midpoints of their ``4 v``-bit cells
    (velocities zero: the camera does not draw them)."""
    bits = N_FEATURES * bits_per_feature // 2
    levels = 2**bits
    out = np.zeros_like(state)
    for col, rng in ((0, X_RANGE), (2, THETA_RANGE)):
        cell = np.floor((np.clip(state[:, col], -rng, rng) + rng) / (2 * rng) * levels).clip(0, levels - 1)
        out[:, col] = (cell + 0.5) / levels * 2 * rng - rng
    return out


def _psnr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-row PSNR (dB) of uint8 observations ``(N, 2, H, W)``."""
    d = (a.astype(np.float32) - b.astype(np.float32)) * (1.0 / 255.0)
    mse = np.square(d).reshape(len(a), -1).mean(1)
    return -10.0 * np.log10(np.maximum(mse, 1e-10))


def step_psnr(prev: np.ndarray, cur: np.ndarray, bits_per_feature: int, cam: Camera = DEFAULT_CAMERA) -> np.ndarray:
    """The oracle's PSNR for observations of true states ``prev``, ``cur`` ``(N, 4)`` (the receiver
    draws both frames from the quantized states)."""
    true = np.stack([cam.render_batch(prev), cam.render_batch(cur)], 1)
    qp, qc = quantize_state(prev, bits_per_feature), quantize_state(cur, bits_per_feature)
    recv = np.stack([cam.render_batch(qp), cam.render_batch(qc)], 1)
    return _psnr(recv, true)


def upright_episodes(episodes: int, seed: int, max_steps: int = cartpole.MAX_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """(previous, current) true states ``(M, 4)`` of every step of upright-controller episodes."""
    rng = np.random.default_rng(seed)
    prevs, curs = [], []
    for s in cartpole.reset_states(rng, episodes):
        state = s[None]
        prev = state
        for _ in range(max_steps):
            prevs.append(prev[0])
            curs.append(state[0])
            if cartpole.terminated(state)[0]:
                break
            prev, state = state, cartpole.step_batch(state, upright_action(state))
    return np.array(prevs), np.array(curs)


def compute(cfg: OracleConfig) -> dict:
    """Per-level mean (and spread) of the oracle's per-step PSNR; writes ``cfg.out`` when set."""
    t0 = time.perf_counter()
    prev, cur = upright_episodes(cfg.episodes, cfg.seed, cfg.max_steps)
    rows = []
    for v in LEVELS:
        p = np.concatenate([step_psnr(prev[i:i + 500], cur[i:i + 500], v) for i in range(0, len(cur), 500)])
        rows.append({"bits_per_feature": v, "bits_per_value": N_FEATURES * v // 2, "psnr_db": float(p.mean()),
                     "psnr_db_p10": float(np.percentile(p, 10)), "psnr_db_min": float(p.min())})
    out = {"description": __doc__.strip().splitlines()[0], "method": " ".join(__doc__.split()), "config": asdict(cfg),
           "steps": len(cur), "seconds": time.perf_counter() - t0, "limit": rows}
    if cfg.out:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.out).write_text(json.dumps(out, indent=1) + "\n")
    return out
