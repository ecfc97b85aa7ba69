"""Every scheme over a lossy channel: each level's quality and the bits vs erasure probability.

Per level, the static codebooks and every shipped observer (plain, replica, distortion,
estimate; and Level C's value-of-information baseline) are evaluated with the same robot,
episodes and seeds at each erasure probability (``envs/system.py``: one draw per message,
``envs/erasure.py``; the robot treats an erasure as "no transmission" and reports what it
received, which the observers' copies of the robot side follow). Each level is judged by its
own figure: Level C by the mean episode length, Level B by the state MSE of the general
estimator, Level A by the robot-side PSNR. Writes ``channel_sweep.json`` (with the eval config
of every point), ``channel_sweep.md`` and ``channel_loss.png``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from dfc_ros import checkpoint, models_registry
from dfc_ros.eval.evaluate import EvalConfig, evaluate

LOSSES = (0.0, 0.05, 0.1, 0.3)
LEVELS = ("C", "B", "A")
STATIC_BITS = {"C": (1, 2, 6), "B": (1, 2, 6), "A": (1, 2, 6)}
VOI_THRESHOLD = 0.1
# Each level's figure in evaluate()'s result and its axis label.
METRIC = {"C": ("mean_episode_length", "mean episode length (steps)"), "B": ("state_mse", "state MSE"),
          "A": ("psnr_db", "robot-side PSNR (dB)")}


def schemes(level: str, models_dir: Path = checkpoint.MODELS_DIR, robot: str = "robust",
            static_bits: Sequence[int] | None = None) -> list[dict[str, Any]]:
    """The static codebooks, (Level C) the VoI baseline and every shipped observer of ``level``
    for ``robot``."""
    bits = STATIC_BITS[level] if static_bits is None else static_bits
    out: list[dict[str, Any]] = [{"scheme": f"static-{b}", "static_bits": b} for b in bits]
    if level == "C":
        out.append({"scheme": f"voi threshold={VOI_THRESHOLD:g}", "voi_threshold": VOI_THRESHOLD})
    for path in models_registry.observers(level, robot, models_dir):
        beta = float(checkpoint.load_meta(path).get("config", {}).get("beta"))
        kind = path.name.split(f"_{robot}", 1)[1].replace("_", " ").strip()
        out.append({"scheme": f"dynamic-{level} beta={beta:g}{' ' + kind if kind else ''}", "observer": str(path),
                    "beta": beta})
    return out


def sweep(losses: Sequence[float] = LOSSES, episodes: int | Mapping[str, int] = 50, seed: int = 20_000,
          robot: str = "robust", models_dir: Path = checkpoint.MODELS_DIR, levels: Sequence[str] = LEVELS,
          echo: Callable[[str], None] = print) -> dict[str, Any]:
    """``episodes``: per point, or per level (``{"C": 100, "B": 20, ...}``)."""
    per_level = {lv: episodes if isinstance(episodes, int) else episodes[lv] for lv in levels}
    robot_p = models_registry.require(models_registry.robot_path(robot, models_dir), f"robot ({robot})")
    vq_p = models_registry.require(models_registry.vqvae_path(models_dir), "VQ-VAE")
    est_p = models_registry.require(models_registry.estimator_path(models_dir), "Level B estimator")
    rows = []
    t0 = time.perf_counter()
    for level in levels:
        key = METRIC[level][0]
        for sch in schemes(level, models_dir, robot):
            for loss in losses:
                cfg = EvalConfig(episodes=per_level[level], seed=seed, robot=str(robot_p), vqvae=str(vq_p),
                                 estimator=str(est_p) if level == "B" else "", psnr=level == "A", loss=loss,
                                 observer=sch.get("observer", ""), static_bits=sch.get("static_bits", -1),
                                 voi_threshold=sch.get("voi_threshold", -1.0))
                r = evaluate(cfg)
                rows.append({**sch, "level": level, "loss": loss, **{k: r[k] for k in (
                    "mean_episode_length", "sem_episode_length", "avg_bits_per_feature", "delivered_fraction",
                    "state_mse", "psnr_db", "rmsd_angle", "episodes", "seed")}, "config": r["config"]})
                echo(f"{level} {sch['scheme']:>40s}  loss {loss:4.2f}: {key} {r[key]:.4g}, "
                     f"{r['mean_episode_length']:6.1f} steps, {r['avg_bits_per_feature']:.2f} bits/feature")
    where = {} if Path(models_dir).resolve() == checkpoint.MODELS_DIR.resolve() else {"models": str(models_dir)}
    return {"episodes": per_level, "seed": seed, "robot": robot, "losses": list(losses), "levels": list(levels),
            **where, "seconds": time.perf_counter() - t0, "rows": rows}


def episodes_by_level(result: dict[str, Any]) -> dict[str, int]:
    """A sweep's episodes per point of each level (older files hold one number for all)."""
    episodes = result["episodes"]
    return dict(episodes) if isinstance(episodes, dict) else dict.fromkeys(result.get("levels", ["C"]), episodes)


def check_same_channel(old: dict[str, Any], losses: Sequence[float], seed: int, robot: str) -> None:
    """A sweep of ``losses``, ``seed`` and ``robot`` can be merged into ``old`` (else ValueError)."""
    for key, value in (("losses", list(losses)), ("seed", seed), ("robot", robot)):
        if old.get(key) != value:
            raise ValueError(f"the existing sweep's {key} {old.get(key)!r} differs from this one's {value!r}")


def command(result: dict[str, Any]) -> str:
    """The ``dfc channel-sweep`` command that makes ``result`` (one run of all its levels)."""
    levels = result.get("levels", ["C"])
    per_level = episodes_by_level(result)
    losses = ",".join(f"{x:g}" for x in result["losses"])
    cmd = f"dfc channel-sweep --levels {','.join(levels)} --losses {losses} --seed {result['seed']}"
    first = per_level[levels[0]]
    cmd += f" --episodes {per_level.get('C', first)}"
    for lv in ("B", "A"):
        if lv in per_level and per_level[lv] != per_level.get("C", first):
            cmd += f" --episodes-{lv.lower()} {per_level[lv]}"
    cmd += f" --robot {result['robot']}" if result.get("robot", "robust") != "robust" else ""
    return cmd + (f" --models {result['models']}" if "models" in result else "")


def merge(old: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """``new``'s levels with ``old``'s other levels (one level re-swept after its observers
    changed, or the levels swept by separate processes). Both must share losses, seed and robot."""
    check_same_channel(old, new["losses"], new["seed"], new["robot"])
    kept = [lv for lv in old.get("levels", []) if lv not in new["levels"]]
    levels = [lv for lv in LEVELS if lv in kept or lv in new["levels"]]
    episodes = {**episodes_by_level(old), **episodes_by_level(new)}
    return {**new, "levels": levels, "episodes": {lv: episodes[lv] for lv in levels},
            "seconds": old.get("seconds", 0.0) + new["seconds"],
            "rows": [r for r in old["rows"] if r.get("level", "C") in kept] + new["rows"]}


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = result.get("levels", ["C"])
    fig, axes = plt.subplots(2, len(levels), figsize=(5.5 * len(levels), 7.5), squeeze=False)
    for col, level in enumerate(levels):
        key, label = METRIC[level]
        ax_q, ax_bits = axes[0, col], axes[1, col]
        rows_l = [r for r in result["rows"] if r.get("level", "C") == level]
        for name in dict.fromkeys(r["scheme"] for r in rows_l):
            rows = [r for r in rows_l if r["scheme"] == name]
            loss = [100 * r["loss"] for r in rows]
            style = "--" if name.startswith("static") else "-"
            if key == "mean_episode_length":
                ax_q.errorbar(loss, [r[key] for r in rows], [r["sem_episode_length"] for r in rows],
                              fmt=style + "o", capsize=3, label=name)
            else:
                ax_q.plot(loss, [r[key] for r in rows], style + "o", label=name)
            ax_bits.plot(loss, [r["avg_bits_per_feature"] for r in rows], style + "o", label=name)
        if level == "B":
            ax_q.set_yscale("log")
        n = episodes_by_level(result)[level]
        ax_q.set(title=f"Level {level} ({n} episodes per point)", xlabel="erasure probability (%)", ylabel=label)
        ax_bits.set(xlabel="erasure probability (%)", ylabel="bits per feature sent")
        ax_q.legend(fontsize=6)
    fig.suptitle(f"Lossy channel, robot {result['robot']}, seed {result['seed']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown_table(result: dict[str, Any]) -> str:
    """One table per level: its figure and the bits per feature at each erasure probability."""
    losses = result["losses"]
    out = []
    for level in result.get("levels", ["C"]):
        key, label = METRIC[level]
        fmt = {"mean_episode_length": "{:.1f} steps", "state_mse": "{:.2e}", "psnr_db": "{:.2f} dB"}[key]
        rows_l = [r for r in result["rows"] if r.get("level", "C") == level]
        out += [f"Level {level} ({label} @ bits per feature sent)", "",
                "| scheme | " + " | ".join(f"loss {100 * x:g} %" for x in losses) + " |",
                "|---|" + "---|" * len(losses)]
        for name in dict.fromkeys(r["scheme"] for r in rows_l):
            cells = {r["loss"]: r for r in rows_l if r["scheme"] == name}
            out.append(f"| {name} | " + " | ".join(
                (fmt.format(cells[x][key]) + f" @ {cells[x]['avg_bits_per_feature']:.2f} b") if x in cells else "-"
                for x in losses) + " |")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def write(result: dict[str, Any], out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    js, png = out_dir / "channel_sweep.json", out_dir / "channel_loss.png"
    js.write_text(json.dumps(result, indent=2, default=float) + "\n")
    plot(result, png)
    (out_dir / "channel_sweep.md").write_text(markdown_table(result))
    return js, png
