"""Control over a lossy channel: mean episode length and bits vs erasure probability.

Every scheme (static codebooks, the value-of-information baseline and the shipped dynamic
observers) is evaluated with the same robot, episodes and seeds at each loss probability
(``envs/system.py``: i.i.d. erasures the observer is not told about; the robot treats an
erasure as "no transmission"). Writes
``channel_sweep.json`` (with the eval config of every point) and ``channel_loss.png``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from dfc_ros import checkpoint, models_registry
from dfc_ros.eval.evaluate import EvalConfig, evaluate

LOSSES = (0.0, 0.05, 0.1, 0.3)
STATIC_BITS = (2, 4, 6)
VOI_THRESHOLD = 0.1


def schemes(models_dir: Path = checkpoint.MODELS_DIR, robot: str = "robust",
            static_bits: Sequence[int] = STATIC_BITS) -> list[dict[str, Any]]:
    """The static codebooks, the VoI baseline and every shipped Level C observer for ``robot``."""
    out: list[dict[str, Any]] = [{"scheme": f"static-{b}", "static_bits": b} for b in static_bits]
    out.append({"scheme": f"voi threshold={VOI_THRESHOLD:g}", "voi_threshold": VOI_THRESHOLD})
    for path in models_registry.plain_observers("C", robot, models_dir):
        beta = float(checkpoint.load_meta(path).get("config", {}).get("beta"))
        out.append({"scheme": f"dynamic-C beta={beta:g}", "observer": str(path), "beta": beta})
    return out


def sweep(losses: Sequence[float] = LOSSES, episodes: int = 50, seed: int = 20_000, robot: str = "robust",
          models_dir: Path = checkpoint.MODELS_DIR, echo: Callable[[str], None] = print) -> dict[str, Any]:
    robot_p = models_registry.require(models_registry.robot_path(robot, models_dir), f"robot ({robot})")
    vq_p = models_registry.require(models_registry.vqvae_path(models_dir), "VQ-VAE")
    rows = []
    t0 = time.perf_counter()
    for sch in schemes(models_dir, robot):
        for loss in losses:
            cfg = EvalConfig(episodes=episodes, seed=seed, robot=str(robot_p), vqvae=str(vq_p), estimator="",
                             psnr=False, loss=loss, observer=sch.get("observer", ""),
                             static_bits=sch.get("static_bits", -1), voi_threshold=sch.get("voi_threshold", -1.0))
            r = evaluate(cfg)
            rows.append({**sch, "loss": loss, **{k: r[k] for k in (
                "mean_episode_length", "sem_episode_length", "avg_bits_per_feature", "delivered_fraction",
                "rmsd_angle", "episodes", "seed")}, "config": r["config"]})
            echo(f"{sch['scheme']:>22s}  loss {loss:4.2f}: {r['mean_episode_length']:6.1f} steps, "
                 f"{r['avg_bits_per_feature']:.2f} bits/feature, delivered {r['delivered_fraction']:.3f}")
    return {"episodes": episodes, "seed": seed, "robot": robot, "losses": list(losses),
            "seconds": time.perf_counter() - t0, "rows": rows}


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_len, ax_bits) = plt.subplots(1, 2, figsize=(10, 4))
    names = list(dict.fromkeys(r["scheme"] for r in result["rows"]))
    for name in names:
        rows = [r for r in result["rows"] if r["scheme"] == name]
        loss = [100 * r["loss"] for r in rows]
        style = "--" if name.startswith("static") else "-"
        ax_len.errorbar(loss, [r["mean_episode_length"] for r in rows], [r["sem_episode_length"] for r in rows],
                        fmt=style + "o", capsize=3, label=name)
        ax_bits.plot(loss, [r["avg_bits_per_feature"] for r in rows], style + "o", label=name)
    ax_len.set(xlabel="erasure probability (%)", ylabel="mean episode length (steps)")
    ax_bits.set(xlabel="erasure probability (%)", ylabel="bits per feature sent")
    ax_len.legend(fontsize=7)
    fig.suptitle(f"Lossy channel, robot {result['robot']}: {result['episodes']} episodes per point, "
                 f"seed {result['seed']}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown_table(result: dict[str, Any]) -> str:
    losses = result["losses"]
    head = "| scheme | " + " | ".join(f"loss {100 * x:g} %" for x in losses) + " |"
    lines = [head, "|---|" + "---|" * len(losses)]
    for name in dict.fromkeys(r["scheme"] for r in result["rows"]):
        cells = {r["loss"]: r for r in result["rows"] if r["scheme"] == name}
        lines.append(f"| {name} | " + " | ".join(
            f"{cells[x]['mean_episode_length']:.1f} steps @ {cells[x]['avg_bits_per_feature']:.2f} b" for x in losses
        ) + " |")
    return "\n".join(lines)


def write(result: dict[str, Any], out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    js, png = out_dir / "channel_sweep.json", out_dir / "channel_loss.png"
    js.write_text(json.dumps(result, indent=2, default=float) + "\n")
    plot(result, png)
    (out_dir / "channel_sweep.md").write_text(markdown_table(result) + "\n")
    return js, png
