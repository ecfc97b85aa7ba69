"""Plot a VQ-VAE learning curve (``VQVAEConfig.eval_every``'s results JSON, or a checkpoint's
JSON, which holds the same ``curve``): held-out PSNR per codebook vs training steps and vs
training wall time."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from dfc_ros.codec.vqvae import LEVELS


def load_curve(path: str | Path) -> list[dict]:
    """The curve points of a learning-curve results JSON or of a checkpoint's JSON."""
    data = json.loads(Path(path).read_text())
    curve = data.get("curve") if isinstance(data, dict) else None
    if not isinstance(curve, list) or not curve:
        raise ValueError(f"{path}: no learning curve in it (train with --set eval_every=N)")
    return curve


def plot(curves: Mapping[str, Sequence[Mapping]], path: str | Path, title: str = "VQ-VAE learning curve") -> Path:
    """One figure, two panels (PSNR vs steps, vs wall time), a line per codebook and curve
    (solid for the first curve, dashed for the second, ...)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = ("-", "--", ":", "-.")
    colours = plt.get_cmap("viridis")
    for k, (name, curve) in enumerate(curves.items()):
        for b in LEVELS:
            pts = [p for p in curve if p.get(f"psnr_db_{b}bit") is not None]
            ys = [p[f"psnr_db_{b}bit"] for p in pts]
            label = f"{name}: {b} bit" if b in (1, LEVELS[-1]) or len(curves) == 1 else None
            kw = dict(ls=styles[k % len(styles)], color=colours((b - 1) / (len(LEVELS) - 1)), marker=".", label=label)
            axs[0].plot([p["step"] for p in pts], ys, **kw)
            axs[1].plot([p["train_seconds"] / 60 for p in pts], ys, **kw)
    for ax, xl in zip(axs, ("training steps", "training wall time (min, without the curve's evaluations)")):
        ax.set_xlabel(xl)
        ax.set_ylabel("held-out PSNR (dB)")
        ax.grid(alpha=0.3)
    axs[1].legend(fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m dfc_ros.eval.learning_curve NAME=JSON [NAME=JSON ...] --out PNG [--title T]``."""
    import argparse

    ap = argparse.ArgumentParser(description="Plot VQ-VAE learning curves (held-out PSNR per codebook).")
    ap.add_argument("curves", nargs="+", help="NAME=JSON: a learning-curve results JSON or a checkpoint's JSON")
    ap.add_argument("--out", required=True, help="figure (PNG)")
    ap.add_argument("--title", default="VQ-VAE learning curve")
    a = ap.parse_args(argv)
    curves = {}
    for item in a.curves:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            ap.error(f"expected NAME=JSON, got {item!r}")
        try:
            curves[name] = load_curve(path)
        except (OSError, ValueError) as e:
            ap.error(str(e))
    print(plot(curves, a.out, a.title))


if __name__ == "__main__":
    main()
