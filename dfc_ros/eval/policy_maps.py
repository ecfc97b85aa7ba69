"""Policy maps (the paper's Figs. "pos_vs_angle" / "omega_vs_angle"): over a grid of
(theta, x_dot) and of (theta, theta_dot), with the other state components 0,

- the robot's P(Right) and its action entropy H(a) (bits), fed 6-bit messages;
- the Level A and Level C observers' average bits per step (8 x bits per feature).

The paper bins states visited in 10^6 episode steps; we probe each cell directly instead,
which needs no episodes. Each cell gets a short constant-velocity warm-up trajectory ending at
its state: s_k = s + k tau (x_dot, 0, theta_dot, 0) for k = -W..0, observation k = frames of
(s_{k-1}, s_k) (so the last observation is the frame pair of (state stepped back one tau,
state)). Robot and observer start with a fresh memory at k = -W+1.

- Robot map: the robot receives the 6-bit message of every warm-up observation; P(Right) is
  its output at the last one.
- Observer maps: observer and robot in closed loop without physics (the observer picks the
  codebook, the robot receives that message and acts, the action is fed back to the
  observer); bits per step are averaged over the warm-up steps after the first (at the first
  step the robot knows nothing, which no in-episode state shares), or the single step if W = 1.

All cells of both projections go through the encoder as one batch (in memory-sized chunks)
and through the recurrent nets as one batch per step: seconds, not minutes.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from dfc_ros import checkpoint
from dfc_ros.agents.observer import Observer, ObserverRuntime
from dfc_ros.agents.robot import Robot, RobotRuntime
from dfc_ros.codec.vqvae import MAX_BITS, N_FEATURES, VQVAE, load_vqvae
from dfc_ros.envs.remote_pomdp import FeatureLink
from dfc_ros.sim.cartpole import TAU, THETA_THRESHOLD
from dfc_ros.sim.render import DEFAULT_CAMERA

# name -> (state index of the y axis, y name, y axis label)
PROJECTIONS: dict[str, tuple[int, str, str]] = {
    "theta_xdot": (1, "x_dot", "cart velocity x_dot (m/s)"),
    "theta_thetadot": (3, "theta_dot", "angular velocity theta_dot (rad/s)"),
}
OBSERVER_LEVELS = ("A", "C")


@dataclass
class PolicyMapConfig:
    vqvae: str  # VQ-VAE checkpoint
    robot: str  # robot checkpoint (the one the observers were trained with)
    observer_a: str = ""  # Level A observer checkpoint ("" = leave that map out)
    observer_c: str = ""  # Level C observer checkpoint
    grid: int = 15  # cells per axis
    warmup: int = 4  # W: observations per cell (>= 1)
    theta_max: float = THETA_THRESHOLD  # theta axis: [-theta_max, theta_max] rad
    x_dot_max: float = 2.0  # x_dot axis: [-x_dot_max, x_dot_max] m/s
    theta_dot_max: float = 3.0  # theta_dot axis: [-theta_dot_max, theta_dot_max] rad/s
    chunk: int = 128  # observations per encoder call (bounds memory)
    threads: int = 1  # torch threads


def binary_entropy(p: np.ndarray) -> np.ndarray:
    """H(a) in bits of a two-action policy with P(Right) = p."""
    p = np.clip(np.asarray(p, np.float64), 1e-12, 1 - 1e-12)
    return -(p * np.log2(p) + (1 - p) * np.log2(1 - p))


def grid_axes(cfg: PolicyMapConfig) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    theta = np.linspace(-cfg.theta_max, cfg.theta_max, cfg.grid)
    return {"theta_xdot": (theta, np.linspace(-cfg.x_dot_max, cfg.x_dot_max, cfg.grid)),
            "theta_thetadot": (theta, np.linspace(-cfg.theta_dot_max, cfg.theta_dot_max, cfg.grid))}


def cell_states(theta: np.ndarray, y: np.ndarray, y_index: int) -> np.ndarray:
    """``(len(y) * len(theta), 4)`` states, row-major in (y, theta); other components 0."""
    th, yy = np.meshgrid(theta, y)  # (len(y), len(theta))
    s = np.zeros((th.size, 4))
    s[:, 2] = th.ravel()
    s[:, y_index] = yy.ravel()
    return s


def warmup_trajectories(states: np.ndarray, warmup: int) -> np.ndarray:
    """``(W + 1, N, 4)``: constant-velocity states k tau back from each state, k = W..0."""
    k = np.arange(-warmup, 1, dtype=np.float64).reshape(-1, 1, 1)
    step = np.zeros_like(states)
    step[:, 0] = states[:, 1]
    step[:, 2] = states[:, 3]
    return states[None] + k * TAU * step[None]


@torch.no_grad()
def encode_trajectories(vq: VQVAE, traj: np.ndarray, chunk: int) -> torch.Tensor:
    """Render every state and encode the W observations of every cell: ``(W, N, F, D)``."""
    w1, n, _ = traj.shape
    frames = DEFAULT_CAMERA.render_batch(traj.reshape(-1, 4)).reshape(w1, n, DEFAULT_CAMERA.height,
                                                                       DEFAULT_CAMERA.width)
    pairs = [(k, i) for k in range(w1 - 1) for i in range(n)]
    z = torch.empty(w1 - 1, n, N_FEATURES, vq.levels[0].embedding.shape[1])
    for start in range(0, len(pairs), chunk):
        part = pairs[start:start + chunk]
        obs = np.stack([np.stack([frames[k, i], frames[k + 1, i]]) for k, i in part])
        zz = vq.encode(torch.from_numpy(obs).float().mul_(1.0 / 255.0))
        for j, (k, i) in enumerate(part):
            z[k, i] = zz[j]
    return z


@torch.no_grad()
def robot_map(robot: Robot, link: FeatureLink, z: torch.Tensor) -> np.ndarray:
    """P(Right) after W 6-bit messages, per cell."""
    n = z.shape[1]
    rt = RobotRuntime(robot, n, greedy=True)
    six = torch.full((n,), MAX_BITS, dtype=torch.long)
    p = np.zeros(n)
    for k in range(z.shape[0]):
        _, zq = link.quantize(z[k], six)
        _, p, _ = rt.act(zq, six)
    return np.asarray(p, np.float64)


@torch.no_grad()
def observer_map(observer: Observer, robot: Robot, link: FeatureLink, z: torch.Tensor) -> np.ndarray:
    """Average bits per step (8 x bits per feature) the observer sends, per cell."""
    w, n = z.shape[:2]
    ort = ObserverRuntime.greedy_with(observer, robot, link, n)
    rt = RobotRuntime(robot, n, greedy=True)
    sent = np.zeros((w, n))
    for k in range(w):
        bits = torch.as_tensor(ort.choose(z[k]), dtype=torch.long)
        _, zq = link.quantize(z[k], bits)
        action, _, _ = rt.act(zq, bits)
        ort.robot_acted(action)
        sent[k] = bits.numpy()
    kept = sent[1:] if w > 1 else sent
    return N_FEATURES * kept.mean(0)


def compute(cfg: PolicyMapConfig) -> dict:
    """Every map of both projections; arrays are ``(grid_y, grid_theta)`` nested lists."""
    if cfg.grid < 1 or cfg.warmup < 1:
        raise ValueError("grid and warmup must be >= 1")
    t0 = time.perf_counter()
    checkpoint.set_threads(cfg.threads)
    vq = load_vqvae(Path(cfg.vqvae))
    vq.eval()
    link = FeatureLink(vq)
    robot = Robot.load(Path(cfg.robot))
    observers = {lvl: Observer.load(Path(p)) for lvl, p in (("A", cfg.observer_a), ("C", cfg.observer_c)) if p}
    axes = grid_axes(cfg)
    states = np.concatenate([cell_states(th, y, PROJECTIONS[name][0]) for name, (th, y) in axes.items()])
    z = encode_trajectories(vq, warmup_trajectories(states, cfg.warmup), cfg.chunk)
    p_right = robot_map(robot, link, z)
    bits = {lvl: observer_map(obs, robot, link, z) for lvl, obs in observers.items()}
    g = cfg.grid
    out: dict = {"config": asdict(cfg), "projections": {},
                 # what was actually loaded (a checkpoint's own config, not the file name)
                 "observers": {lvl: {"level": o.spec.level, "beta": o.spec.beta, "robot": o.spec.robot}
                               for lvl, o in observers.items()}}
    for j, (name, (th, y)) in enumerate(axes.items()):
        sl = slice(j * g * g, (j + 1) * g * g)
        proj = {"x_name": "theta", "x_label": "pole angle theta (rad)", "y_name": PROJECTIONS[name][1],
                "y_label": PROJECTIONS[name][2], "theta": th.tolist(), "y": y.tolist(),
                "p_right": p_right[sl].reshape(g, g).tolist(),
                "entropy_bits": binary_entropy(p_right[sl]).reshape(g, g).tolist()}
        for lvl in OBSERVER_LEVELS:
            proj[f"bits_per_step_{lvl}"] = bits[lvl][sl].reshape(g, g).tolist() if lvl in bits else None
        out["projections"][name] = proj
    out["seconds"] = time.perf_counter() - t0
    return out


def plot(maps: dict, path: Path, title: str) -> Path:
    """2 x 4 grid of heat maps (projection x {P(Right), H(a), Level A bits, Level C bits})."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [("p_right", "robot P(Right)", "coolwarm", (0, 1)),
            ("entropy_bits", "robot action entropy H(a) (bits)", "viridis", (0, 1)),
            ("bits_per_step_A", "Level A observer: bits/step", "magma", (0, 8 * MAX_BITS)),
            ("bits_per_step_C", "Level C observer: bits/step", "magma", (0, 8 * MAX_BITS))]
    projs = maps["projections"]
    fig, axs = plt.subplots(len(projs), len(cols), figsize=(4.2 * len(cols), 3.6 * len(projs)), squeeze=False)
    for r, p in enumerate(projs.values()):
        th, y = np.asarray(p["theta"]), np.asarray(p["y"])
        for c, (key, label, cmap, (lo, hi)) in enumerate(cols):
            ax = axs[r, c]
            data = p.get(key)
            if data is None:
                ax.text(0.5, 0.5, "observer not available", ha="center", va="center", transform=ax.transAxes)
                ax.set_xticks([])
                ax.set_yticks([])
            else:
                m = ax.pcolormesh(_edges(th), _edges(y), np.asarray(data), cmap=cmap, vmin=lo, vmax=hi,
                                  shading="flat")
                fig.colorbar(m, ax=ax)
                ax.set_xlabel(p["x_label"])
            ax.set_ylabel(p["y_label"])
            ax.set_title(label, fontsize=10)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _edges(c: np.ndarray) -> np.ndarray:
    """Cell edges for cell centres ``c`` (a single cell gets width 1)."""
    if len(c) == 1:
        return np.array([c[0] - 0.5, c[0] + 0.5])
    mid = (c[1:] + c[:-1]) / 2
    return np.concatenate([[2 * c[0] - mid[0]], mid, [2 * c[-1] - mid[-1]]])


def write(maps: dict, out_dir: Path, title: str, stem: str = "policy_maps") -> dict[str, str]:
    """``<stem>.png`` + the CSV (one row per cell) and JSON behind it."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    png = plot(maps, out_dir / f"{stem}.png", title)
    rows = []
    for name, p in maps["projections"].items():
        for i, yv in enumerate(p["y"]):
            for j, tv in enumerate(p["theta"]):
                row = {"projection": name, "theta": tv, "y_name": p["y_name"], "y": yv,
                       "p_right": p["p_right"][i][j], "entropy_bits": p["entropy_bits"][i][j]}
                for lvl in OBSERVER_LEVELS:
                    v = p[f"bits_per_step_{lvl}"]
                    row[f"bits_per_step_{lvl}"] = "" if v is None else v[i][j]
                rows.append(row)
    return {"png": str(png), **write_data(out_dir, stem, rows, {"title": title, **maps})}


def write_data(out_dir: Path, stem: str, rows: list[dict], payload: dict) -> dict[str, str]:
    """A figure's data: ``<stem>.csv`` (``rows``) and ``<stem>.json`` (``payload``)."""
    csv_path = out_dir / f"{stem}.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    json_path = out_dir / f"{stem}.json"
    json_path.write_text(json.dumps(payload, indent=1, default=_json_default) + "\n")
    return {"csv": str(csv_path), "json": str(json_path)}


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, float) and math.isnan(o):
        return None
    raise TypeError(type(o).__name__)
