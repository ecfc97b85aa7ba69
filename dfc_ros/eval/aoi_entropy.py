"""The observer's choice versus the robot's action entropy, split by age of information (the
paper's Figs. "H_vs_dist": Level C at two betas, Level A at one).

Each observer runs greedy test episodes with the robot (``evaluate.py``'s loop). Every step
after an episode's first is counted in a cell (AoI, entropy bin, chosen level):

- AoI at the decision: 0 = a message was sent the step before, k = the last k steps sent nothing
  (the paper's definition; steps with AoI above ``max_aoi`` are not counted);
- the robot's action entropy H(a) = h(P(Right)) in bits, where P(Right) is what the robot would
  output if it got the 6-bit message of this step's observation. That is the difficulty of
  the state for this robot given its memory, whatever the observer then sends (a separate copy
  of the robot, fed what the real one received, computes it; the entropy after the chosen
  message would depend on the choice being explained). The policy maps use the same quantity;
- the level the observer chose (0 = nothing .. 6 bits).

Each column (AoI, entropy bin) is normalised to a conditional distribution over levels; empty
columns stay blank. The counts behind every cell are written next to the figure.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from dfc_ros import checkpoint, models_registry
from dfc_ros.agents.observer import RobotReplica
from dfc_ros.agents.robot import N_LEVELS
from dfc_ros.envs.system import RemoteSystem, StepResult
from dfc_ros.eval.evaluate import EvalConfig, evaluate
from dfc_ros.eval.policy_maps import binary_entropy, write_data


@dataclass
class AoiEntropyConfig:
    observers: dict[str, str] = field(default_factory=dict)  # label -> observer checkpoint
    robot: str = str(models_registry.robot_path("robust"))  # the robot the observers drive
    vqvae: str = str(models_registry.vqvae_path())
    episodes: int = 30  # test episodes per observer
    seed: int = 10_000  # episode seed (training uses seeds < 1000)
    max_aoi: int = 4  # AoI panels 0..max_aoi
    entropy_bins: int = 10  # equal-width bins of H(a) over [0, 1] bit
    threads: int = 2  # torch threads


class AoiEntropyProbe:
    """Counts (AoI, entropy bin, chosen level) per step; see the module docstring."""

    def __init__(self, max_aoi: int, entropy_bins: int):
        self.max_aoi, self.bins = max_aoi, entropy_bins
        self.counts = np.zeros((max_aoi + 1, entropy_bins, N_LEVELS), np.int64)
        self.replica: RobotReplica | None = None

    def attach(self, system: RemoteSystem) -> None:
        n = system.n
        self.replica = RobotReplica(system.robot.robot, system.link, n)
        self.aoi = np.zeros(n, np.int64)
        self.first = np.ones(n, bool)

    def step(self, z: torch.Tensor, res: StepResult, active: np.ndarray) -> None:
        assert self.replica is not None, "attach() first"
        p_full = self.replica.predict(z)[-1].numpy()  # P(Right) after a 6-bit message
        self.replica.commit(torch.as_tensor(res.delivered_bits, dtype=torch.long))
        h_bin = np.minimum((binary_entropy(p_full) * self.bins).astype(np.int64), self.bins - 1)
        use = active & ~self.first & (self.aoi <= self.max_aoi)
        np.add.at(self.counts, (self.aoi[use], h_bin[use], res.bits[use]), 1)
        self.aoi = np.where(res.bits > 0, 0, self.aoi + 1)
        self.first[:] = False

    def reset(self, done: np.ndarray) -> None:
        assert self.replica is not None, "attach() first"
        self.replica.reset(torch.as_tensor(done))
        self.aoi[done] = 0
        self.first[done] = True


def conditional(counts: np.ndarray) -> np.ndarray:
    """``(..., levels)`` counts -> P(level | column), NaN where a column is empty."""
    tot = counts.sum(-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(tot > 0, counts / np.maximum(tot, 1), np.nan)


def compute(cfg: AoiEntropyConfig) -> dict:
    if not cfg.observers:
        raise ValueError("no observers given")
    if cfg.max_aoi < 0 or cfg.entropy_bins < 1:
        raise ValueError("max_aoi must be >= 0 and entropy_bins >= 1")
    t0 = time.perf_counter()
    out: dict = {"config": asdict(cfg), "observers": {}}
    for label, path in cfg.observers.items():
        probe = AoiEntropyProbe(cfg.max_aoi, cfg.entropy_bins)
        ev = evaluate(EvalConfig(episodes=cfg.episodes, seed=cfg.seed, observer=path, robot=cfg.robot,
                                 vqvae=cfg.vqvae, estimator="", psnr=False, threads=cfg.threads), probe)
        meta = checkpoint.load_meta(Path(path)).get("config", {})
        out["observers"][label] = {
            "path": path, "level": meta.get("level"), "beta": meta.get("beta"), "replica": bool(meta.get("replica")),
            "mean_episode_length": ev["mean_episode_length"], "avg_bits_per_feature": ev["avg_bits_per_feature"],
            "counts": probe.counts.tolist()}  # [aoi][entropy bin][level]
    out["seconds"] = time.perf_counter() - t0
    return out


def plot(data: dict, path: Path, title: str) -> Path:
    """One row per observer, one column per AoI: P(level | entropy bin) as a heat map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = data["config"]
    obs = data["observers"]
    n_aoi, bins = cfg["max_aoi"] + 1, cfg["entropy_bins"]
    edges = np.linspace(0, 1, bins + 1)
    fig, axs = plt.subplots(len(obs), n_aoi, figsize=(2.9 * n_aoi + 1.5, 2.6 * len(obs) + 0.8), squeeze=False,
                            layout="constrained")
    mesh = None
    for r, (label, o) in enumerate(obs.items()):
        counts = np.asarray(o["counts"])
        for a in range(n_aoi):
            ax = axs[r, a]
            mesh = ax.pcolormesh(edges, np.arange(N_LEVELS + 1) - 0.5, conditional(counts[a]).T,
                                 cmap="viridis", vmin=0, vmax=1, shading="flat")
            ax.set_title(f"AoI={a} ({int(counts[a].sum())} steps)", fontsize=8)
            ax.set_yticks(range(N_LEVELS))
            if a == 0:
                ax.set_ylabel(f"{label}\nchosen bits per feature", fontsize=8)
            if r == len(obs) - 1:
                ax.set_xlabel("robot H(a) (bits)", fontsize=8)
    if mesh is not None:
        fig.colorbar(mesh, ax=axs, shrink=0.8, label="P(level | entropy, AoI)")
    fig.suptitle(title, fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write(data: dict, out_dir: Path, title: str, stem: str = "aoi_entropy") -> dict[str, str]:
    """``<stem>.png`` + the CSV (one row per observer x AoI x entropy bin x level) and JSON."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    png = plot(data, out_dir / f"{stem}.png", title)
    bins = data["config"]["entropy_bins"]
    rows = []
    for label, o in data["observers"].items():
        counts = np.asarray(o["counts"])
        cond = conditional(counts)
        for (a, b, lvl), c in np.ndenumerate(counts):
            p = cond[a, b, lvl]
            rows.append({"observer": label, "level": o["level"], "beta": o["beta"], "aoi": a,
                         "entropy_lo": b / bins, "entropy_hi": (b + 1) / bins, "bits": lvl, "count": int(c),
                         "probability": "" if np.isnan(p) else float(p)})
    return {"png": str(png), **write_data(out_dir, stem, rows, {"title": title, **data})}
