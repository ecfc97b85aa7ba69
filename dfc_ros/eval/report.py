"""``dfc report``: the paper's figures, a results table and Pareto statements, all computed from
a results file (``dfc_ros/train/pipeline.py`` writes ``results/eval.json``), never typed in.

Writes into ``out_dir`` (default ``results/``), each figure with the CSV and JSON behind it:

- ``performance.png``: PSNR (technical), state MSE (semantic, log y) and mean episode length
  (effective) vs average bits per feature, one series per (scheme, robot), the authors' points
  (``eval/reference.py``) overlaid dashed with hollow markers as a separate series;
- ``rmsd.png``: true RMS deviation of the pole angle and cart position from the centre;
- ``levels.png``: distribution of the chosen codebook level for every dynamic (level, beta);
- ``policy_maps.png`` (``eval/policy_maps.py``), when the models it needs exist;
- ``aoi_entropy.png`` (``eval/aoi_entropy.py``): the observers' choice vs the robot's action
  entropy by age of information, for Level C at the paper's two betas (and our replica
  observer) and Level A at beta 1, from fresh episodes;
- ``codecs.png``: mean episode length and PSNR vs bytes per step (log x) for every scheme, the
  image codecs (JPEG, ``eval/image_codecs.py``) beside the VQ schemes' payload bytes;
- ``table.md``/``table.csv`` (with the CDR bytes per step of each VQ scheme's Features messages,
  ``eval/message_bytes.py``), ``pareto.txt``/``pareto.json``, ``report.json``;
- in ``REPORT.md``, Level C's lower bound (``action_bound``): the action baselines ("action",
  "action-on-change": ``agents/observer.py: ActionObserver``) against the learnt Level C
  observers, in episode length and bits per feature;
- ``REPORT.md``: the full generated report (every figure, the full table, the Pareto statements);
- ``README-section.md``: its headline part (the performance figure, one row per level against the
  paper and the static baseline, a link to ``REPORT.md``), which also replaces the README section
  between ``MARK_START`` and ``MARK_END``.

Results format: the file's ``results`` is a list of rows, one per evaluated configuration, each
with a ``scheme`` ("dynamic-A/B/C", "static"; the codec baselines will add their own names,
e.g. "jpeg", "neural-codec", "voi", "dynamic-jpeg"), the ``robot`` variant it drove, the
configuration knobs (``level``/``beta`` or ``bits``, or a future scheme's own), and the metrics
of ``eval/evaluate.py``. Any scheme name works: it becomes one series per robot variant.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dfc_ros.eval import message_bytes, pareto, reference

REPO_ROOT = Path(__file__).resolve().parents[2]
RESULTS_FILE = REPO_ROOT / "results" / "eval.json"
LIMIT_FILE = REPO_ROOT / "results" / "level_a_limit.json"  # bench/level_a_limit.py: the Level A panel's "limit"
MARK_START = "<!-- results:start -->"
MARK_END = "<!-- results:end -->"
REPORT_NAME = "REPORT.md"
# The headline table's bit budget per level (bits/feature), where the authors' dynamic points sit
# (Level A and B at <= 3 bits, Level C at <= 1.5 bits).
HEADLINE_BUDGET = {"A": 3.0, "B": 3.0, "C": 1.5}


@dataclass(frozen=True)
class Target:
    """A model set's bar at one level: the best dynamic observer (``dynamic-<level>*``, robust
    robot) at or under ``budget`` bits/feature, by ``objective`` (``pareto.LEVEL_OBJECTIVES``),
    against ``bar`` or, without one, the robust robot's static 6-bit value plus ``offset``."""

    level: str
    objective: str
    budget: float
    text: str
    bar: float | None = None
    offset: float = 0.0


# The set's targets (docs/pipeline.md, "Targets"), harder than the headline's budgets.
TARGETS = (
    Target("C", "C", 0.25, ">= 495 steps at <= 0.25 bits/feature", bar=495.0),
    Target("A", "A", 2.0, "PSNR within 0.5 dB of static 6-bit's at <= 2 bits/feature", offset=-0.5),
    Target("B", "B-adapted", 2.0, "state MSE no worse than static 6-bit's at <= 2 bits/feature, each "
           "with the estimator adapted to its own traffic"),
)

SCHEME_ORDER = ("dynamic-A", "dynamic-A-distortion", "dynamic-B", "dynamic-B-distortion", "dynamic-B-estimate",
                "dynamic-C", "dynamic-C-replica", "static", "jpeg", "neural-codec", "voi", "action",
                "action-on-change", "dynamic-jpeg")
# Level C's lower bound: the observer sends the robot's action, not features (agents/observer.py: ActionObserver).
ACTION_SCHEMES = ("action", "action-on-change")
ROBOT_ORDER = ("robust", "paper")
# (colour, marker) per series label; unknown labels take the next free colour.
STYLE = {
    "dynamic-A": ("tab:blue", "o"), "dynamic-B": ("tab:green", "s"), "dynamic-C": ("tab:red", "^"),
    "dynamic-C-replica": ("darkred", "*"), "dynamic-A-distortion": ("navy", "p"),
    "dynamic-B-distortion": ("darkgreen", "H"), "dynamic-B-estimate": ("limegreen", "d"),
    "static (robot_paper)": ("0.35", "D"), "static (robot_robust)": ("tab:purple", "v"),
    "action": ("black", "X"), "action-on-change": ("0.45", "P"),
}
_EXTRA_COLOURS = ("tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "0.6")
_EXTRA_MARKERS = ("P", "X", "*", "h", "<", ">")

PERFORMANCE_PANELS = (  # (metric key, y label, panel title, log y)
    ("psnr_db", "PSNR (dB)", "Technical (Level A): PSNR", False),
    ("state_mse", "state MSE", "Semantic (Level B): state MSE", True),
    ("state_mse_adapted", "state MSE", "Level B, estimator adapted to each sender", True),
    ("mean_episode_length", "mean episode length (steps, max 500)", "Effective (Level C): episode length", False),
)
RMSD_PANELS = (
    ("rmsd_angle", "RMSD of pole angle theta (rad)", "Angular RMSD from the centre", False),
    ("rmsd_position", "RMSD of cart position x (m)", "Position RMSD from the centre", False),
)
SEM_KEYS = {"mean_episode_length": "sem_episode_length"}
# Schemes that send images rather than codewords: hundreds of bytes a step, so they are shown
# against bytes per step (codecs.png), not in the bits-per-feature panels. Their rows carry
# avg_bits_per_feature = bits per step / 8 (the VQ schemes' scale) for the Pareto statements.
IMAGE_CODECS = ("jpeg", "neural-codec", "dynamic-jpeg")
CODEC_PANELS = (
    ("mean_episode_length", "mean episode length (steps, max 500)", "Control vs bytes"),
    ("psnr_db", "PSNR of the robot-side image (dB)", "Image quality vs bytes"),
)
NUMERIC = ("avg_bits_per_feature", "avg_bits_per_step", "mean_episode_length", "episodes")


class ResultsError(ValueError):
    """A results file that is missing or not in the format ``pipeline.py`` writes."""


# ----------------------------------------------------------------------------- results


def load_results(path: str | Path) -> dict:
    """Read and check a results file; raises ``ResultsError`` with a one-line reason."""
    path = Path(path)
    if not path.is_file():
        raise ResultsError(f"results file not found: {path} (run `dfc pipeline` or pass --results)")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ResultsError(f"results file {path} is not valid JSON: {str(e).splitlines()[0]}") from None
    if not isinstance(data, dict) or not isinstance(data.get("results"), list):
        raise ResultsError(f"results file {path} has no 'results' list")
    if not data["results"]:
        raise ResultsError(f"results file {path} has an empty 'results' list")
    for i, row in enumerate(data["results"]):
        if not isinstance(row, dict) or not isinstance(row.get("scheme"), str):
            raise ResultsError(f"results file {path}: row {i} has no 'scheme'")
        for key in NUMERIC:
            v = row.get(key)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ResultsError(f"results file {path}: row {i} ({row['scheme']}) has no numeric '{key}'")
    return data


def series_label(row: Mapping) -> str:
    """One series per (scheme, robot): static always names its robot, others only when it is
    not the robust robot every observer is trained with."""
    scheme, robot = row["scheme"], row.get("robot")
    if scheme == "static" or robot not in (None, "robust"):
        return f"{scheme} (robot_{robot})"
    return scheme


def _order_key(label_scheme_robot: tuple[str, str, str | None]) -> tuple:
    label, scheme, robot = label_scheme_robot
    s = SCHEME_ORDER.index(scheme) if scheme in SCHEME_ORDER else len(SCHEME_ORDER)
    r = ROBOT_ORDER.index(robot) if robot in ROBOT_ORDER else len(ROBOT_ORDER)
    return (s, scheme, r, str(robot), label)


def group_series(rows: Sequence[Mapping]) -> dict[str, list[Mapping]]:
    """label -> rows sorted by bits, labels in a fixed order (schemes, then robots)."""
    groups: dict[str, list[Mapping]] = defaultdict(list)
    keys = {}
    for r in rows:
        lbl = series_label(r)
        groups[lbl].append(r)
        keys[lbl] = (lbl, r["scheme"], r.get("robot"))
    ordered = sorted(keys.values(), key=_order_key)
    return {lbl: sorted(groups[lbl], key=lambda r: (r["avg_bits_per_feature"], _num(r.get("beta"))))
            for lbl, _, _ in ordered}


def _num(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else 0.0


def styles(labels: Sequence[str]) -> dict[str, tuple[str, str]]:
    out, extra = {}, 0
    for lbl in labels:
        if lbl in STYLE:
            out[lbl] = STYLE[lbl]
        else:
            out[lbl] = (_EXTRA_COLOURS[extra % len(_EXTRA_COLOURS)], _EXTRA_MARKERS[extra % len(_EXTRA_MARKERS)])
            extra += 1
    return out


def provenance(data: Mapping) -> dict:
    """Episodes and seeds behind the numbers, for every caption."""
    rows = data["results"]
    eps = sorted({int(r["episodes"]) for r in rows})
    eval_seeds = sorted({int(r["seed"]) for r in rows if isinstance(r.get("seed"), (int, float))})
    episodes = str(eps[0]) if len(eps) == 1 else f"{eps[0]}-{eps[-1]}"
    seeds = ", ".join(str(s) for s in eval_seeds) or "?"
    train_seed = data.get("seed", "?")
    preset = data.get("preset", "?")
    caption = (f"{episodes} episodes per point (episode seed {seeds}); models trained with seed {train_seed}, "
               f"preset '{preset}'")
    return {"episodes": eps, "eval_seeds": eval_seeds, "train_seed": train_seed, "preset": preset,
            "caption": caption}


# ----------------------------------------------------------------------------- figures


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _suptitle(fig, title: str, size: float) -> None:
    """A figure title wrapped to the figure's width (captions carry episodes and seeds)."""
    import textwrap

    width = max(30, int(fig.get_figwidth() * 72 / (0.6 * size)))
    fig.suptitle(textwrap.fill(title, width), fontsize=size)


def _reference_style(ref: reference.ReferenceSeries, sty: Mapping[str, tuple[str, str]]) -> tuple[str, str]:
    label = f"{ref.scheme} (robot_{ref.robot})" if ref.scheme == "static" else ref.scheme
    for cand in (label, ref.scheme):
        if cand in sty:
            return sty[cand]
    return STYLE.get(label, ("0.5", "o"))


def _long_rows(series: Mapping[str, Sequence[Mapping]], metrics: Sequence[str], with_reference: bool) -> list[dict]:
    """One CSV row per (point, metric): ours, then the authors'."""
    out = []
    for lbl, rows in series.items():
        for r in rows:
            for m in metrics:
                if r.get(m) is None:
                    continue
                out.append({"source": "ours", "series": lbl, "scheme": r["scheme"], "level": r.get("level"),
                            "beta": r.get("beta"), "robot": r.get("robot"), "bits": r.get("bits"),
                            "episodes": r["episodes"], "seed": r.get("seed"), "metric": m,
                            "x_bits_per_feature": r["avg_bits_per_feature"],
                            "x_bytes_per_step": r["avg_bits_per_step"] / 8.0,
                            "y": r[m], "y_sem": r.get(SEM_KEYS.get(m, ""), None)})
    if with_reference:
        for m in metrics:
            for ref in reference.series_for(m):
                for x, y in ref.points:
                    out.append({"source": ref.source, "series": ref.name, "scheme": ref.scheme, "level": None,
                                "beta": None, "robot": ref.robot, "bits": None, "episodes": None, "seed": None,
                                "metric": m, "x_bits_per_feature": x, "x_bytes_per_step": x,  # 8 features x bits / 8
                                "y": y, "y_sem": None})
    return out


def _write_csv(path: Path, rows: Sequence[Mapping]) -> Path:
    fields: list[str] = []
    for r in rows:
        fields += [k for k in r if k not in fields]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields or ["empty"])
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    return path


def _write_json(path: Path, obj: Any) -> Path:
    path.write_text(json.dumps(obj, indent=1, default=float) + "\n")
    return path


def load_limit(path: str | Path | None) -> list[tuple[float, float]] | None:
    """The renderer-aware Level A limit (bits per feature, PSNR dB) from ``bench/level_a_limit.py``'s
    results file, or None when there is none."""
    if path is None or not Path(path).is_file():
        return None
    try:
        rows = json.loads(Path(path).read_text())["limit"]
        return [(float(r["bits_per_feature"]), float(r["psnr_db"])) for r in rows]
    except (ValueError, KeyError, TypeError) as e:
        raise ResultsError(f"{path} is not a Level A limit file from bench/level_a_limit.py ({e})") from None


def _draw_limit(ax, points: Sequence[tuple[float, float]]) -> Any:
    """The limit as a dotted black line, clipped at the top of the panel's data (its values at
    the clipped points written beside them)."""
    top = max(ax.get_ylim()[1], 36.0)
    xs, ys = zip(*points)
    (h,) = ax.plot(xs, [min(y, top) for y in ys], ls=":", lw=1.6, color="black", marker="x", ms=6,
                   label="limit (renderer-aware oracle)")
    for x, y in points:
        if y > top:
            ax.annotate(f"{y:.0f}", (x, top), textcoords="offset points", xytext=(0, -11), ha="center", fontsize=7)
    ax.set_ylim(top=top + 1.0)
    return h


def metric_figure(series: Mapping[str, Sequence[Mapping]], panels: Sequence[tuple], path: Path, title: str,
                  with_reference: bool, limits: Mapping[str, Sequence[tuple[float, float]]] | None = None) -> Path:
    """One panel per metric, y vs bits per feature, ours solid, theirs dashed and hollow;
    ``limits``: per metric, a bound drawn as a dotted line (the Level A panel's "limit")."""
    plt = _plt()
    sty = styles(list(series))
    fig, axs = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.4), squeeze=False)
    handles: dict[str, Any] = {}
    for ax, (key, ylabel, ptitle, logy) in zip(axs[0], panels):
        for lbl, rows in series.items():
            pts = [r for r in rows if r.get(key) is not None]
            if not pts:
                continue
            colour, marker = sty[lbl]
            x = [r["avg_bits_per_feature"] for r in pts]
            y = [r[key] for r in pts]
            sem_key = SEM_KEYS.get(key)
            yerr = [r.get(sem_key) or 0.0 for r in pts] if sem_key else None
            h = ax.errorbar(x, y, yerr=yerr, color=colour, marker=marker, ms=6, lw=1.6, capsize=3, label=lbl)
            handles.setdefault(lbl, h)
        if with_reference:
            for ref in reference.series_for(key):
                colour, marker = _reference_style(ref, sty)
                xs, ys = zip(*ref.points)
                lbl = f"{reference.SOURCE}: {ref.scheme}" + (f" (robot {ref.robot})" if ref.robot else "")
                (h,) = ax.plot(xs, ys, ls="--", lw=1.1, color=colour, marker=marker, ms=6, mfc="none", alpha=0.8,
                               label=lbl)
                handles.setdefault(lbl, h)
        if limits and limits.get(key):
            handles.setdefault("limit (renderer-aware oracle)", _draw_limit(ax, limits[key]))
        if logy:
            ax.set_yscale("log")
        if key == "mean_episode_length":
            ax.set_ylim(0, 515)
        ax.set_xlim(-0.15, 6.3)
        ax.set_xlabel("average bits per feature per step (message = 8 x bits)")
        ax.set_ylabel(ylabel)
        ax.set_title(ptitle, fontsize=10)
        ax.grid(alpha=0.3)
    ncol = min(4, max(1, len(handles)))
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=ncol, fontsize=8, frameon=False)
    _suptitle(fig, title, 11)
    rows_of_legend = math.ceil(len(handles) / ncol)
    fig.tight_layout(rect=(0, 0.045 * rows_of_legend + 0.02, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def bytes_per_step(row: Mapping) -> float:
    """Payload bytes per step: the JPEG size for the image codecs, bits / 8 for the VQ schemes."""
    return float(row["bytes_per_step"]) if row.get("bytes_per_step") is not None else row["avg_bits_per_step"] / 8.0


def codecs_figure(series: Mapping[str, Sequence[Mapping]], path: Path, title: str) -> tuple[Path, list[dict]]:
    """Control and image quality vs bytes per step (log x), every scheme; image codecs as
    scatter (a grid, not a curve), the others as curves."""
    plt = _plt()
    sty = styles(list(series))
    fig, axs = plt.subplots(1, len(CODEC_PANELS), figsize=(5.6 * len(CODEC_PANELS), 4.4), squeeze=False)
    points: list[dict] = []
    handles: dict[str, Any] = {}
    for ax, (key, ylabel, ptitle) in zip(axs[0], CODEC_PANELS):
        for lbl, rows in series.items():
            pts = sorted((r for r in rows if r.get(key) is not None and bytes_per_step(r) > 0), key=bytes_per_step)
            if not pts:
                continue
            colour, marker = sty[lbl]
            x = [bytes_per_step(r) for r in pts]
            y = [r[key] for r in pts]
            image = pts[0]["scheme"] in IMAGE_CODECS
            h = ax.plot(x, y, ls="none" if image else "-", color=colour, marker=marker, ms=6, lw=1.4, label=lbl)[0]
            handles.setdefault(lbl, h)
            if key == CODEC_PANELS[0][0]:
                points += [{"series": lbl, "scheme": r["scheme"], "setting": r.get("setting"), "beta": r.get("beta"),
                            "bits": r.get("bits"), "episodes": r["episodes"], "seed": r.get("seed"),
                            "bytes_per_step": bytes_per_step(r), "mean_episode_length": r["mean_episode_length"],
                            "psnr_db": r.get("psnr_db")} for r in pts]
        ax.set_xscale("log")
        if key == "mean_episode_length":
            ax.set_ylim(0, 515)
        ax.set_xlabel("payload bytes per step (log scale)")
        ax.set_ylabel(ylabel)
        ax.set_title(ptitle, fontsize=10)
        ax.grid(alpha=0.3, which="both")
    ncol = min(4, max(1, len(handles)))
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=ncol, fontsize=8, frameon=False)
    _suptitle(fig, title, 11)
    fig.tight_layout(rect=(0, 0.045 * math.ceil(len(handles) / ncol) + 0.02, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path, points


def levels_figure(rows: Sequence[Mapping], path: Path, title: str) -> Path | None:
    """Grid of bar charts: one row per dynamic scheme, one column per beta (largest first)."""
    # (an image-codec point with a fixed ``setting`` is a static one, like "static")
    dyn = [r for r in rows if r["scheme"] != "static" and not r.get("setting")
           and isinstance(r.get("level_histogram"), list)]
    plt = _plt()
    by_scheme: dict[str, list[Mapping]] = defaultdict(list)
    for r in dyn:
        by_scheme[series_label(r)].append(r)
    labels = [lbl for lbl in group_series(dyn)] if dyn else []
    ncols = max((len(by_scheme[lbl]) for lbl in labels), default=1)
    nrows = max(1, len(labels))
    fig, axs = plt.subplots(nrows, ncols, figsize=(max(6.0, 2.9 * ncols + 0.6), 2.4 * nrows + 1.1), squeeze=False,
                            sharey=True)
    sty = styles(labels)
    for i, lbl in enumerate(labels):
        cells = sorted(by_scheme[lbl], key=lambda r: -_num(r.get("beta")))
        for j in range(ncols):
            ax = axs[i, j]
            if j >= len(cells):
                ax.axis("off")
                continue
            r = cells[j]
            hist = r["level_histogram"]
            ax.bar(range(len(hist)), hist, color=sty[lbl][0], alpha=0.85)
            ax.set_xticks(range(len(hist)))
            ax.set_xticklabels(["skip"] + [str(b) for b in range(1, len(hist))], fontsize=8)
            ax.set_ylim(0, 1.05)
            rate = (f"{bytes_per_step(r):.0f} bytes/step" if r["scheme"] in IMAGE_CODECS
                    else f"{r['avg_bits_per_feature']:.2f} bits/feature")
            knob = (f"beta={_fmt(r.get('beta'), 'g')}" if r.get("threshold") is None
                    else f"threshold={_fmt(r.get('threshold'), 'g')}")
            ax.set_title(f"{lbl}\n{knob}, {rate}", fontsize=9)
            if j == 0:
                ax.set_ylabel("fraction of steps")
            if i == nrows - 1:
                ax.set_xlabel("JPEG palette setting" if r["scheme"] in IMAGE_CODECS
                              else "codebook bits per feature")
    if not labels:
        axs[0, 0].text(0.5, 0.5, "no dynamic schemes in the results", ha="center", va="center")
        axs[0, 0].axis("off")
    _suptitle(fig, title, 10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- tables, text


def _fmt(v: Any, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def cdr_bytes_per_step(row: Mapping) -> float | None:
    """A row's Features-message bytes on DDS per step, silence sending nothing (real-time mode):
    its own figure, or, for a VQ scheme's row from before evaluations recorded it, the same from
    its level histogram (a message's size depends on its level only: ``eval/message_bytes.py``).
    None for the image codecs (no ROS message)."""
    if row.get("cdr_bytes_per_step") is not None:
        return float(row["cdr_bytes_per_step"])
    hist = row.get("level_histogram")
    if row["scheme"] in IMAGE_CODECS or row.get("setting") or not isinstance(hist, list) or len(hist) != 7:
        return None
    return message_bytes.cdr_bytes_per_step(hist)["realtime"]


def table_rows(series: Mapping[str, Sequence[Mapping]]) -> list[dict]:
    out = []
    for lbl, rows in series.items():
        for r in rows:
            out.append({"series": lbl, "scheme": r["scheme"], "level": r.get("level"), "beta": r.get("beta"),
                        "bits": r.get("bits"), "threshold": r.get("threshold"), "setting": r.get("setting"),
                        "robot": r.get("robot"),
                        "episodes": r["episodes"],
                        "bits_per_feature": r["avg_bits_per_feature"], "bits_per_step": r["avg_bits_per_step"],
                        "cdr_bytes_per_step": cdr_bytes_per_step(r),
                        "mean_episode_length": r["mean_episode_length"],
                        "sem_episode_length": r.get("sem_episode_length"), "psnr_db": r.get("psnr_db"),
                        "state_mse": r.get("state_mse"), "state_mse_adapted": r.get("state_mse_adapted"),
                        "rmsd_angle": r.get("rmsd_angle"),
                        "rmsd_position": r.get("rmsd_position")})
    return out


def markdown_table(rows: Sequence[Mapping]) -> str:
    head = ("| scheme | level | beta / codebook | robot | bits/feature | bits/step | CDR B/step | episode length ± sem "
            "| PSNR (dB) | state MSE | state MSE, adapted estimator | RMSD angle (rad) | RMSD position (m) |")
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        if r["beta"] is not None:
            knob = _fmt(r["beta"], "g")
        elif r.get("threshold") is not None:
            knob = f"threshold {r['threshold']:g}"
        elif r.get("setting"):
            knob = r["setting"]
        else:
            knob = f"{r['bits']}-bit" if r["bits"] else "–"
        lines.append(
            f"| {r['scheme']} | {r['level'] or '–'} | {knob} | {r['robot'] or '–'} | {r['bits_per_feature']:.3f} "
            f"| {r['bits_per_step']:.2f} | {_fmt(r.get('cdr_bytes_per_step'), '.1f')} "
            f"| {r['mean_episode_length']:.1f} ± {_fmt(r['sem_episode_length'], '.1f')} "
            f"| {_fmt(r['psnr_db'], '.2f')} | {_fmt(r['state_mse'], '.4f')} | {_fmt(r['state_mse_adapted'], '.4f')} "
            f"| {_fmt(r['rmsd_angle'], '.4f')} "
            f"| {_fmt(r['rmsd_position'], '.3f')} |")
    return "\n".join(lines)


def action_bound(rows: Sequence[Mapping], budget: float = HEADLINE_BUDGET["C"]) -> dict | None:
    """Level C's lower bound against the learnt feature observers, from the results rows (robust
    robot): the action baselines' points, and of the learnt Level C observers (``dynamic-C``,
    ``dynamic-C-*``) the one with the longest episodes at or under ``budget`` bits/feature (ties:
    fewer bits) and the one with the fewest bits, each with its gap to "action-on-change" (or
    "action" where that is missing): episode length difference and bits ratio. None without an
    action row."""
    def point(r: Mapping) -> dict:
        return {"scheme": r["scheme"], "beta": r.get("beta"), "bits_per_feature": float(r["avg_bits_per_feature"]),
                "bits_per_step": float(r["avg_bits_per_step"]), "episode_length": float(r["mean_episode_length"]),
                "sem_episode_length": r.get("sem_episode_length"), "cdr_bytes_per_step": cdr_bytes_per_step(r),
                "sent_fraction": r.get("sent_fraction"), "episodes": r["episodes"], "seed": r.get("seed")}

    robust = [r for r in rows if r.get("robot") in (None, "robust")]
    bounds = {r["scheme"]: point(r) for r in robust if r["scheme"] in ACTION_SCHEMES}
    if not bounds:
        return None
    ref = bounds.get("action-on-change") or bounds["action"]
    learnt = [point(r) for r in robust if r["scheme"] == "dynamic-C" or r["scheme"].startswith("dynamic-C-")]

    def gap(p: dict | None) -> dict | None:
        if p is None:
            return None
        return {**p, "steps_shorter": ref["episode_length"] - p["episode_length"],
                "bits_ratio": p["bits_per_feature"] / ref["bits_per_feature"] if ref["bits_per_feature"] else None}

    inside = [p for p in learnt if p["bits_per_feature"] <= budget + 1e-9]
    best = max(inside, key=lambda p: (p["episode_length"], -p["bits_per_feature"]), default=None)
    cheapest = min(learnt, key=lambda p: (p["bits_per_feature"], -p["episode_length"]), default=None)
    return {"budget": budget, "bounds": bounds, "reference": ref["scheme"], "best_within_budget": gap(best),
            "cheapest": gap(cheapest)}


def action_bound_text(bound: Mapping) -> list[str]:
    """The REPORT.md paragraphs of ``action_bound``'s figures."""
    def name(p: Mapping) -> str:
        return p["scheme"] + (f" beta {p['beta']:g}" if p.get("beta") is not None else "")

    def at(p: Mapping) -> str:
        sem = f" ± {p['sem_episode_length']:.1f}" if p.get("sem_episode_length") is not None else ""
        cdr = f", {p['cdr_bytes_per_step']:.1f} CDR B/step" if p.get("cdr_bytes_per_step") is not None else ""
        return f"{p['episode_length']:.1f}{sem} steps at {p['bits_per_feature']:.3f} bits/feature{cdr}"

    b = bound["bounds"]
    out = ["An observer that knows the robot's policy can send the action itself: the robust robot's greedy "
           "action on this step's 6-bit features, 1 bit (0.125 bits/feature); the robot side applies it, and on "
           "silence or a lost message repeats the last one it received (`agents/observer.py: ActionObserver`). "
           "The cheapest message that keeps control, the reference the Level C observers are measured against."]
    parts = []
    if "action" in b:
        parts.append(f"every step: {at(b['action'])}")
    if "action-on-change" in b:
        p = b["action-on-change"]
        sent = f", a message on {100 * p['sent_fraction']:.1f} % of steps" if p.get("sent_fraction") is not None else ""
        parts.append(f"only when the action changes: {at(p)}{sent}")
    out.append("Measured: " + "; ".join(parts) + ".")
    ref = bound["reference"]
    gaps = []
    for key, what in (("best_within_budget", f"the longest-balancing one at <= {bound['budget']:g} bits/feature"),
                      ("cheapest", "the cheapest one")):
        p = bound.get(key)
        if p is None:
            continue
        if key == "cheapest" and bound.get("best_within_budget") and \
                name(bound["best_within_budget"]) == name(p):
            continue
        ratio = f"{p['bits_ratio']:.1f}x the bits per feature of {ref}" if p.get("bits_ratio") else ""
        steps = (f"{p['steps_shorter']:.1f} steps shorter" if p["steps_shorter"] > 0 else
                 f"{-p['steps_shorter']:.1f} steps longer" if p["steps_shorter"] < 0 else "as long")
        gaps.append(f"{what}, {name(p)}, {at(p)}: {ratio}, episodes {steps}")
    if gaps:
        out.append("The gap of the learnt feature observers (Level C, robust robot) to this bound: "
                   + "; ".join(gaps) + ".")
    else:
        out.append("No learnt Level C observer with the robust robot in the results to compare.")
    return out


def _rel(path: str | Path, readme: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), Path(readme).resolve().parent)).as_posix()


def report_markdown(data: Mapping, prov: Mapping, table: str, dominance: Mapping[str, Sequence[pareto.Dominance]],
                    claims: Sequence[Mapping], files: Mapping[str, Mapping[str, str] | None], report: Path,
                    results_path: str, notes: Sequence[str], bound: Mapping | None = None,
                    channel: str | None = None, targets: Sequence[Mapping] = ()) -> str:
    """The full report (``REPORT.md``), links relative to ``report``; ``channel``: the lossy-channel
    tables (``eval/channel_sweep.py``). A pure function of its inputs."""
    link = {k: {kind: _rel(p, report) for kind, p in v.items()} for k, v in files.items() if v}
    out = ["# Results", "",
           f"Generated by `dfc report` from `{results_path}` — do not edit by hand. {prov['caption']}.", ""]
    # Training time per model comes from the checkpoints (complete across resumed runs); the
    # stage times only cover what the last pipeline invocation itself ran.
    trained = {k: v for k, v in (data.get("train_seconds_by_model") or {}).items() if v}
    stages = {k: v for k, v in (data.get("stage_seconds") or {}).items() if k != "total" and v}
    if trained:
        out += [f"Training time of the shipped models (from their checkpoints): {sum(trained.values()) / 60:.0f} min "
                f"({', '.join(f'{k} {v / 60:.1f} min' for k, v in trained.items())}).", ""]
    elif stages:
        out += [f"Pipeline runtime (from the results file): {sum(stages.values()):.0f} s in total "
                f"({', '.join(f'{k} {v:.0f} s' for k, v in stages.items())}).", ""]

    def fig(key: str, alt: str, caption: str) -> None:
        if key not in link:
            return
        f = link[key]
        data_links = " · ".join(f"[{kind.upper()}]({p})" for kind, p in f.items() if kind != "png")
        out.extend([f"![{alt}]({f['png']})", "", f"*{caption}* Data: {data_links}", ""])

    out += ["## Performance vs bits", ""]
    fig("performance", "PSNR, state MSE and episode length vs bits per feature",
        "Technical, semantic and effective performance vs average bits per feature; the second state-MSE "
        "panel gives each Level B observer and static codebook the estimator adapted to its own traffic. "
        "Dashed, hollow: "
        f"{reference.SOURCE}, from their plot scripts (their system, not ours).")
    out += ["## VQ-VAE reconstructions", ""]
    fig("reconstructions", "frames and their reconstructions at 1..6 bits per feature",
        "A few current frames (upright, tilted, at both track ends; `dfc_ros/eval/reconstructions.py`) and the "
        "VQ-VAE's reconstruction of each at every codebook, with the observation's PSNR. The Level A panel above "
        "also draws the renderer-aware limit (`bench/level_a_limit.py`: x and theta of the current frame sent "
        "with 4 v bits each, both frames re-rendered by the receiver).")
    out += ["## All evaluated configurations", "", table, "",
            "Static rows: `robot_paper` is trained with 6-bit messages only (the paper's static baseline); "
            "`robot_robust` is the robot every observer drives. Bits per step = 8 features x bits per feature. "
            "State MSE: the general Level B estimator (the one the observers are trained against); adapted "
            "estimator: the general one fine-tuned on that row's own traffic (`dfc train estimator --adapt-to`, "
            "Level B observers and the robust robot's static rows). CDR B/step: the bytes on DDS per step of the "
            "Features messages the observer node sends (serialized CDR with its encapsulation header and "
            "authentication tag, padded to 4; `eval/message_bytes.py`), silence sending nothing as in real-time "
            f"mode (lockstep adds an empty {message_bytes.features_bytes(0)}-byte message on every silent step); "
            "for rows evaluated before "
            "evaluations recorded it, computed from their level histogram.", ""]
    if targets:
        out += ["## Targets (computed)", "",
                "Each level's bar for this model set against the best dynamic observer (robust robot) within "
                "its bit budget; static 6-bit: the robust robot's (Level B: with its own adapted estimator).", "",
                targets_markdown(targets), ""]
    if bound is not None:
        out += ["## Level C's lower bound: sending the action (computed)", "", *(
            line for para in action_bound_text(bound) for line in (para, ""))]
    out += ["## Pareto dominance (computed)", "",
            "Scheme x Pareto-dominates scheme y when every configuration of y is dominated by some configuration "
            "of x (no worse in bits and metric, better in one) — the paper's definition; point estimates, "
            "no confidence margin.", ""]
    for level, doms in dominance.items():
        name = pareto.LEVEL_OBJECTIVES[level][3]
        out += [f"**Level {level} ({name}: bits/feature vs {pareto.LEVEL_OBJECTIVES[level][2]})**", ""]
        if not doms:
            out += ["(fewer than two schemes with this metric)", ""]
            continue
        out += [pareto.matrix_markdown(doms), "", "<details><summary>statements</summary>", ""]
        out += [f"- {d.statement().removeprefix(f'Level {level}: ')}" for d in doms]
        out += ["", "</details>", ""]
    if claims:
        out += ["## The paper's Pareto claims vs our numbers", "",
                "| level | claim | paper | ours | |", "|---|---|---|---|---|"]
        for c in claims:
            out.append(f"| {c['level']} | {c['x']} ≻ {c['y']} | {'yes' if c['paper'] else 'no'} "
                       f"| {'yes' if c['ours'] else 'no'} | {'agrees' if c['agrees'] else '**disagrees**'} |")
        out.append("")
    out += ["## Angular and position RMSD", ""]
    fig("rmsd", "RMSD of angle and position vs bits",
        "True RMS deviation from the centre over all steps (sqrt(mean x^2), sqrt(mean theta^2)); the authors' "
        "\"RMS position\" was (sum x)^2, so no reference points are shown.")
    out += ["## Chosen codebook levels", ""]
    fig("levels", "distribution of codebook levels", "Fraction of steps at each codebook (skip = no transmission) "
        "for every dynamic (level, beta); for dynamic JPEG, at each palette setting.")
    out += ["## Comparison with image codecs", ""]
    fig("codecs", "episode length and PSNR vs bytes per step", "Every scheme against the payload bytes it sends "
        "per step: the VQ schemes' bit-packed codewords (bits / 8), the real encoded JPEG sizes (OpenCV, "
        "headers included) over a grid of resize factor x quality x gray levels, driven by a robot trained on "
        "the decoded frames (`robot_jpeg`), and the neural codec's range-coded bitstreams (one point per "
        "rate-distortion weight) with `robot_jpeg` fine-tuned on its reconstructions (`robot_neural`) and, "
        "as a check, `robot_jpeg` as it is; and dynamic JPEG (beyond the paper, testing its claim that the "
        "policy applies to any codec with a quality knob): a Level C observer choosing per step one of six JPEG "
        "settings (`codec/jpeg.py: DYNAMIC_PALETTE`) or silence, one point per beta (cost per byte), with "
        "`robot_jpeg_dynamic` (`robot_jpeg` fine-tuned on per-step settings and skips), beside the palette's "
        "six static points with that robot. Every scheme's ROS message adds the same fixed header on top. "
        "Image-codec rows carry bits/feature = bits per step / 8 in the table.")
    if channel:
        out += ["## Lossy channel", ""]
        fig("channel", "each level's figure and bits vs erasure probability",
            "Every scheme over the erasure channel (`dfc channel-sweep`): each message lost with the given "
            "probability, the robot acting as on silence and reporting what it received; the observers' copies of "
            "the robot side follow that report.")
        out += [channel, ""]
    out += ["## Policy maps", ""]
    fig("policy_maps", "policy maps", "Robot P(Right), its action entropy, and the Level A / Level C observers' "
        "bits per step over (theta, x_dot) and (theta, theta_dot), other state components 0 "
        "(see `dfc_ros/eval/policy_maps.py` for how each cell is probed).")
    out += ["## Observer choice vs robot action entropy, by age of information", ""]
    fig("aoi_entropy", "observer choice vs robot action entropy by AoI",
        "Each column: the distribution of the chosen level given the robot's action entropy (with a 6-bit "
        "message of the current observation) and the age of information at the decision (AoI 0 = sent the "
        "step before); see `dfc_ros/eval/aoi_entropy.py`.")
    if notes:
        out += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    return "\n".join(out).rstrip() + "\n"


def _best(points: Sequence[tuple[float, float]], budget: float, sense: str) -> tuple[float, float] | None:
    """The point with the best metric among those at <= ``budget`` bits/feature (ties: fewer bits)."""
    inside = [p for p in points if p[0] <= budget + 1e-9]
    if not inside:
        return None
    sign = -1.0 if sense == "max" else 1.0
    return min(inside, key=lambda p: (sign * p[1], p[0]))


def _point_row(r: Mapping, key: str) -> dict:
    return {"bits": float(r["avg_bits_per_feature"]), "value": float(r[key]), "scheme": r["scheme"],
            "beta": r.get("beta"), "episode_length": float(r["mean_episode_length"])}


def _ours(rows: Sequence[Mapping], key: str, pred: Callable[[Mapping], bool]) -> list[Mapping]:
    """Our robust-robot rows that satisfy ``pred`` and have ``key``."""
    return [r for r in rows if pred(r) and r.get(key) is not None and r.get("robot") in (None, "robust")]


def _best_ours(rows: Sequence[Mapping], key: str, sense: str, pred: Callable[[Mapping], bool],
               budget: float) -> dict | None:
    """The best of our robust-robot rows that satisfy ``pred`` at or under ``budget`` bits/feature
    (``_best``), as a point (``_point_row``), or None."""
    cands = _ours(rows, key, pred)
    best = _best([(float(r["avg_bits_per_feature"]), float(r[key])) for r in cands], budget, sense)
    if best is None:
        return None
    return _point_row(next(r for r in cands if (float(r["avg_bits_per_feature"]), float(r[key])) == best), key)


def _is_static6(r: Mapping) -> bool:
    return r["scheme"] == "static" and r.get("bits") == 6


def target_rows(rows: Sequence[Mapping], targets: Sequence[Target] = TARGETS) -> list[dict]:
    """Each target against the results rows: its bar, the best dynamic observer at or under its
    budget (``best``), whether that meets the bar (``met``: False with no observer within the
    budget, None without a bar or any dynamic observer), and
    the dynamic observer with the fewest bits that meets the bar at any rate (``cheapest``)."""
    return [_target_row(rows, t) for t in targets]


def _target_row(rows: Sequence[Mapping], t: Target) -> dict:
    key, sense, name, _ = pareto.LEVEL_OBJECTIVES[t.objective]
    static6 = _best_ours(rows, key, sense, _is_static6, math.inf)
    bar = t.bar if t.bar is not None else None if static6 is None else static6["value"] + t.offset
    scheme = f"dynamic-{t.level}"

    def dynamic(r: Mapping) -> bool:
        return r["scheme"] == scheme or r["scheme"].startswith(scheme + "-")

    def meets(v: float) -> bool:
        return bar is not None and (v >= bar if sense == "max" else v <= bar)

    dyn = _ours(rows, key, dynamic)
    best = _best_ours(rows, key, sense, dynamic, t.budget)
    meeting = sorted((_point_row(r, key) for r in dyn if meets(float(r[key]))), key=lambda p: p["bits"])
    return {"level": t.level, "metric": key, "metric_name": name, "sense": sense, "budget": t.budget,
            "target": t.text, "static6": None if static6 is None else static6["value"], "bar": bar, "best": best,
            "met": None if bar is None or not dyn else best is not None and meets(best["value"]),
            "cheapest": meeting[0] if meeting else None}


def targets_markdown(targets: Sequence[Mapping]) -> str:
    """The REPORT.md table of ``target_rows``."""
    lines = ["| level | target | bar | best dynamic observer within the budget | met | fewest bits meeting the bar |",
             "|---|---|---|---|---|---|"]
    for t in targets:
        m = t["metric"].removesuffix("_adapted")
        bar = "–" if t["bar"] is None else _value_text(t["bar"], m)
        met = {None: "–", True: "yes", False: "**no**"}[t["met"]]
        lines.append(f"| {t['level']} | {t['target']} | {bar} | {_point(t['best'], m, True)} | {met} "
                     f"| {_point(t['cheapest'], m, True)} |")
    return "\n".join(lines)


def headline_rows(rows: Sequence[Mapping], budgets: Mapping[str, float] = HEADLINE_BUDGET) -> list[dict]:
    """One entry per level: at that level's bit budget, the best point of the paper's observer
    (``dynamic-<L>``), of our observer recipes (``dynamic-<L>-*``), our static 6-bit codebook
    (the robust robot every observer drives), and the authors' dynamic and static 6-bit points
    (``eval/reference.py``). Each point is a dict (bits, value, and for ours the row's scheme,
    beta and episode length), or None where there is none."""
    return [_headline_row(rows, level, budget) for level, budget in budgets.items()]


def _headline_row(rows: Sequence[Mapping], level: str, budget: float) -> dict:
    key, sense, name, _ = pareto.LEVEL_OBJECTIVES[level]

    def ours(pred: Callable[[Mapping], bool], limit: float = budget) -> dict | None:
        return _best_ours(rows, key, sense, pred, limit)

    def theirs(scheme: str, at_bits: float | None) -> dict | None:
        pts = [p for s in reference.series_for(key) if s.scheme == scheme for p in s.points]
        if at_bits is not None:
            pts = [p for p in pts if p[0] == at_bits]
            best = pts[0] if pts else None
        else:
            best = _best(pts, budget, sense)
        return None if best is None else {"bits": float(best[0]), "value": float(best[1])}

    scheme = f"dynamic-{level}"
    return {
        "level": level, "metric": key, "metric_name": name, "sense": sense, "budget": budget,
        "paper_observer": ours(lambda r: r["scheme"] == scheme),
        "our_observer": ours(lambda r: r["scheme"].startswith(scheme + "-")),
        "static6": ours(_is_static6, math.inf),
        "their_dynamic": theirs(scheme, None),
        "their_static6": theirs("static", 6.0),
    }


def _value_text(v: float, metric: str) -> str:
    return {"psnr_db": f"{v:.2f} dB", "state_mse": f"{v:.3g}", "mean_episode_length": f"{v:.1f} steps"}.get(
        metric, f"{v:.4g}")


def _point(p: Mapping | None, metric: str, named: bool) -> str:
    if p is None:
        return "–"
    text = f"{_value_text(p['value'], metric)} at {p['bits']:.2f} b"
    extra = []
    if metric != "mean_episode_length" and p.get("episode_length") is not None and p["episode_length"] < 500:
        extra.append(f"{p['episode_length']:.1f} steps")
    if named and p.get("scheme"):
        extra.append(f"{p['scheme']}" + (f" beta {p['beta']:g}" if p.get("beta") is not None else ""))
    return text + (f" ({', '.join(extra)})" if extra else "")


def headline_table(levels: Sequence[Mapping]) -> str:
    """The short levels table: ours against the paper and the static baseline."""
    lines = ["| level: metric | budget | the paper's observer, ours | our best observer | static 6-bit, ours "
             f"| {reference.SOURCE}: dynamic | {reference.SOURCE}: static 6-bit |", "|" + "---|" * 7]
    for h in levels:
        better = "higher" if h["sense"] == "max" else "lower"
        m = h["metric"]
        lines.append(f"| {h['level']}: {h['metric_name']} ({better} is better) | <= {h['budget']:g} b "
                     f"| {_point(h['paper_observer'], m, True)} | {_point(h['our_observer'], m, True)} "
                     f"| {_point(h['static6'], m, False)} | {_point(h['their_dynamic'], m, False)} "
                     f"| {_point(h['their_static6'], m, False)} |")
    return "\n".join(lines)


def headline_markdown(prov: Mapping, levels: Sequence[Mapping], files: Mapping[str, Mapping[str, str] | None],
                      readme: Path, report: Path, results_path: str) -> str:
    """The README's results section (without the markers): the headline figure, the short
    levels table and a link to the full report. A pure function of its inputs."""
    out = ["## Results", "",
           f"Generated by `dfc report` from `{results_path}` — do not edit by hand. {prov['caption']}. "
           f"The full report (every configuration, the Pareto statements, every figure): "
           f"[{_rel(report, readme)}]({_rel(report, readme)}).", ""]
    perf = files.get("performance")
    if perf:
        out += [f"![PSNR, state MSE and episode length vs bits per feature]({_rel(Path(perf['png']), readme)})", "",
                "*Technical (PSNR), semantic (state MSE) and effective (episode length) performance vs average "
                f"bits per feature; dashed, hollow: {reference.SOURCE}, their system, not ours.*", ""]
    out += [headline_table(levels), "",
            "Each cell: the best point at or under the level's bit budget (b = bits per feature; the episode "
            "length where it is under 500). The paper's observer: `dynamic-<level>`, the paper's recipe; our "
            "best observer: our recipes for that level (`dynamic-<level>-*`); all with the robust robot and "
            "the general Level B estimator. The authors' points come from their own system (their plot "
            "scripts): compare how each side's dynamic point stands to its static one, not our values with theirs."]
    return "\n".join(out).rstrip() + "\n"


def replace_section(readme: str | Path, content: str, start: str = MARK_START, end: str = MARK_END) -> bool:
    """Put ``content`` between the markers of ``readme`` (created if missing; markers appended at
    the end if absent). Returns whether the file changed. Idempotent."""
    readme = Path(readme)
    old = readme.read_text() if readme.is_file() else ""
    block = f"{start}\n{content.rstrip()}\n{end}"
    i, j = old.find(start), old.find(end)
    if (i < 0) != (j < 0) or (i >= 0 and j < i):
        raise ResultsError(f"{readme}: the results markers are unbalanced ({start} ... {end})")
    if i >= 0:
        new = old[:i] + block + old[j + len(end):]
    else:
        sep = "" if not old else ("\n" if old.endswith("\n") else "\n\n")
        new = old + sep + block + "\n"
    if new != old:
        readme.parent.mkdir(parents=True, exist_ok=True)
        readme.write_text(new)
    return new != old


# ----------------------------------------------------------------------------- policy maps


def _closest(rows: Sequence[Mapping], level: str, beta: float, scheme: str = "") -> Mapping | None:
    scheme = scheme or f"dynamic-{level}"
    cands = [r for r in rows if r["scheme"] == scheme and r.get("robot") in (None, "robust")
             and isinstance((r.get("config") or {}).get("observer"), str)]
    return min(cands, key=lambda r: abs(math.log(max(_num(r.get("beta")), 1e-9) / beta)), default=None)


def _resolve(p: str | None) -> str | None:
    """A checkpoint path from a results file; where it is gone (another checkout), the shipped
    checkpoint of the same name."""
    from dfc_ros import models_registry
    from dfc_ros.checkpoint import MODELS_DIR

    if not p or models_registry.exists(p):
        return p
    shipped = MODELS_DIR / Path(p).name
    return str(shipped) if models_registry.exists(shipped) else p


def _vqvae_and_robot(cfg: Mapping) -> tuple[str, str, str]:
    """The VQ-VAE and robot checkpoints of an evaluation's config: (vqvae, robot, "") or, where
    one is missing, (.., .., the reason)."""
    from dfc_ros import models_registry

    vq, robot = _resolve(cfg.get("vqvae")), _resolve(cfg.get("robot"))
    for what, p in (("VQ-VAE", vq), ("robot", robot)):
        if not p or not models_registry.exists(p):
            return vq or "", robot or "", f"{what} checkpoint not found: {p}"
    return vq or "", robot or "", ""


def policy_map_config(data: Mapping, quick: bool, beta_a: float = 1.0, beta_c: float = 0.1):
    """The models the maps need, from the results' own configs (the robust robot, the VQ-VAE,
    the Level A observer with beta closest to ``beta_a``, Level C closest to ``beta_c``).
    Returns (config, "") or (None, the reason)."""
    from dfc_ros import models_registry
    from dfc_ros.eval.policy_maps import PolicyMapConfig

    rows = data["results"]
    a, c = _closest(rows, "A", beta_a), _closest(rows, "C", beta_c)
    base = next((r for r in (c, a) if r), None) or next(
        (r for r in rows if r.get("robot") == "robust" and r.get("config")), None)
    if base is None:
        return None, "no result with the robust robot's config"
    vq, robot, why = _vqvae_and_robot(base["config"])
    if why:
        return None, why
    obs = {}
    for lvl, r in (("A", a), ("C", c)):
        p = _resolve((r or {}).get("config", {}).get("observer", ""))
        obs[lvl] = p if p and models_registry.exists(p) else ""
    grid, warmup = (7, 3) if quick else (15, 4)
    mc = PolicyMapConfig(vqvae=vq, robot=robot, observer_a=obs["A"], observer_c=obs["C"], grid=grid, warmup=warmup)
    return mc, ""


# The paper's Figs. "H_vs_dist": Level C at beta 0.15 and 0.1, Level A at beta 1 (similar bit
# rate to C at 0.15); plus our replica observer. (scheme, level, beta)
AOI_OBSERVERS = (("dynamic-C", "C", 0.15), ("dynamic-C", "C", 0.1), ("dynamic-C-replica", "C", 0.1),
                 ("dynamic-A", "A", 1.0))


def aoi_entropy_config(data: Mapping, quick: bool):
    """The observers of ``AOI_OBSERVERS`` found in the results (closest beta, checkpoint present)
    and their robot; (config, "") or (None, the reason)."""
    from dfc_ros import models_registry
    from dfc_ros.eval.aoi_entropy import AoiEntropyConfig

    rows = data["results"]
    found: dict[str, Mapping] = {}
    for scheme, level, beta in AOI_OBSERVERS:
        r = _closest(rows, level, beta, scheme)
        p = _resolve((r or {}).get("config", {}).get("observer", ""))
        if r is not None and p and models_registry.exists(p) and p not in {v["path"] for v in found.values()}:
            found[f"{scheme.removeprefix('dynamic-')} beta={_num(r.get('beta')):g}"] = {"path": p, "row": r}
    if not found:
        return None, "no dynamic observer checkpoint in the results"
    vq, robot, why = _vqvae_and_robot(next(iter(found.values()))["row"]["config"])
    if why:
        return None, why
    return AoiEntropyConfig(observers={k: v["path"] for k, v in found.items()}, robot=robot, vqvae=vq,
                            episodes=3 if quick else 30), ""


# ----------------------------------------------------------------------------- entry point


def make_report(results_json: str | Path = RESULTS_FILE, out_dir: str | Path = "results",
                readme: str | Path = "README.md", quick: bool = False, maps: bool = True,
                map_config: Any = None, echo: Callable[[str], None] | None = print,
                limit_json: str | Path | None = LIMIT_FILE, vqvae_checkpoints: Mapping[str, str | Path] | None = None
                ) -> dict:
    """Write every figure (+ CSV/JSON), the table, the Pareto statements, the full report
    (``REPORT.md``) and the README's headline section.

    ``quick``: CI-sized policy maps (7 x 7 cells, 3 warm-up steps instead of 15 x 15, 4);
    ``maps=False`` skips them; ``map_config`` (a ``PolicyMapConfig``) overrides the models and
    grid they use. ``limit_json``: the Level A limit (``bench/level_a_limit.py``; none drawn when
    the file is absent). ``vqvae_checkpoints``: name -> VQ-VAE checkpoint for the reconstructions
    figure (default: the shipped one). Returns a summary: paths of everything written, the Pareto
    results, seconds.
    """
    t0 = time.perf_counter()
    echo = echo or (lambda s: None)
    results_json, out_dir, readme = Path(results_json), Path(out_dir), Path(readme)
    data = load_results(results_json)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = data["results"]
    series = group_series(rows)
    prov = provenance(data)
    cap = prov["caption"]
    files: dict[str, dict[str, str] | None] = {}
    notes: list[str] = []

    vq_series = {lbl: rs for lbl, rs in series.items() if rs[0]["scheme"] not in IMAGE_CODECS}
    # 1. performance panels
    limit = load_limit(limit_json)
    if limit is None:
        notes.append("No Level A limit drawn: run `python bench/level_a_limit.py` to make results/level_a_limit.json.")
    png = metric_figure(vq_series, PERFORMANCE_PANELS, out_dir / "performance.png",
                        f"Performance vs bits — {cap}", with_reference=True, limits={"psnr_db": limit or []})
    perf_rows = _long_rows(vq_series, [p[0] for p in PERFORMANCE_PANELS], with_reference=True)
    files["performance"] = {
        "png": str(png), "csv": str(_write_csv(out_dir / "performance.csv", perf_rows)),
        "json": str(_write_json(out_dir / "performance.json", {
            "title": "Performance vs bits", **prov,
            "reference": [s.as_dict() for m, *_ in PERFORMANCE_PANELS for s in reference.series_for(m)],
            "points": [r for r in perf_rows if r["source"] == "ours"],
            "level_a_limit": {"file": str(limit_json), "points": limit} if limit else None}))}
    # 2. RMSD
    png = metric_figure(vq_series, RMSD_PANELS, out_dir / "rmsd.png", f"RMSD from the centre vs bits — {cap}",
                        with_reference=False)
    rmsd_rows = _long_rows(vq_series, [p[0] for p in RMSD_PANELS], with_reference=False)
    files["rmsd"] = {"png": str(png), "csv": str(_write_csv(out_dir / "rmsd.csv", rmsd_rows)),
                     "json": str(_write_json(out_dir / "rmsd.json", {"title": "RMSD vs bits", **prov,
                                                                     "points": rmsd_rows}))}
    # 3. codebook levels
    levels_png = levels_figure(rows, out_dir / "levels.png", f"Chosen codebook levels — {cap}")
    lvl_rows = [{"series": series_label(r), "scheme": r["scheme"], "level": r.get("level"), "beta": r.get("beta"),
                 "robot": r.get("robot"), "episodes": r["episodes"], "seed": r.get("seed"),
                 "bits_per_feature": r["avg_bits_per_feature"],
                 **{f"frac_level_{k}": v for k, v in enumerate(r["level_histogram"])}}
                for lbl, rs in group_series([r for r in rows if r["scheme"] != "static"
                                             and isinstance(r.get("level_histogram"), list)]).items() for r in rs]
    files["levels"] = {"png": str(levels_png), "csv": str(_write_csv(out_dir / "levels.csv", lvl_rows)),
                       "json": str(_write_json(out_dir / "levels.json", {"title": "Chosen codebook levels", **prov,
                                                                         "cells": lvl_rows}))}
    # 4. policy maps
    files["policy_maps"] = None
    map_summary: dict | None = None
    if maps:
        from dfc_ros.eval import policy_maps

        mc, why = (map_config, None) if map_config is not None else policy_map_config(data, quick)
        if mc is None:
            notes.append(f"Policy maps skipped: {why}.")
            echo(f"policy maps skipped: {why}")
        else:
            try:
                maps_data = policy_maps.compute(mc)
            except Exception as e:  # a checkpoint that does not fit must not lose the rest of the report
                notes.append(f"Policy maps failed: {str(e).splitlines()[0]}.")
                echo(f"policy maps failed: {e}")
            else:
                betas = ", ".join(f"Level {lvl} beta={o['beta']:g}" for lvl, o in maps_data["observers"].items())
                title = (f"Policy maps ({mc.grid}x{mc.grid} cells, {mc.warmup}-step warm-up per cell"
                         f"{'; ' + betas if betas else ''}) — models trained with seed {prov['train_seed']}, "
                         f"preset '{prov['preset']}'")
                files["policy_maps"] = policy_maps.write(maps_data, out_dir, title)
                map_summary = {"seconds": maps_data["seconds"], "grid": mc.grid, "warmup": mc.warmup,
                               "observers": {"A": mc.observer_a, "C": mc.observer_c},
                               "loaded": maps_data["observers"]}
                for lvl, p in (("A", mc.observer_a), ("C", mc.observer_c)):
                    if not p:
                        notes.append(f"Policy maps: no Level {lvl} observer checkpoint found; its map is empty.")
    else:
        notes.append("Policy maps not regenerated in this run (`--no-maps`).")

    # 5. observer choice vs robot entropy by AoI
    files["aoi_entropy"] = None
    if maps:
        from dfc_ros.eval import aoi_entropy

        ac, why = aoi_entropy_config(data, quick)
        if ac is None:
            notes.append(f"AoI / entropy figure skipped: {why}.")
        else:
            try:
                ae = aoi_entropy.compute(ac)
            except Exception as e:  # as for the maps: keep the rest of the report
                notes.append(f"AoI / entropy figure failed: {str(e).splitlines()[0]}.")
                echo(f"AoI / entropy figure failed: {e}")
            else:
                title = (f"Observer choice vs robot action entropy by AoI — {ac.episodes} episodes per observer, "
                         f"seed {ac.seed}")
                files["aoi_entropy"] = aoi_entropy.write(ae, out_dir, title)

    # 6. codec comparison (bytes per step)
    png, codec_points = codecs_figure(series, out_dir / "codecs.png", f"Control and image quality vs bytes — {cap}")
    files["codecs"] = {"png": str(png), "csv": str(_write_csv(out_dir / "codecs.csv", codec_points)),
                       "json": str(_write_json(out_dir / "codecs.json", {"title": "Codec comparison", **prov,
                                                                         "points": codec_points}))}

    # 7. VQ-VAE reconstructions
    files["reconstructions"] = None
    from dfc_ros import models_registry
    from dfc_ros.eval import reconstructions

    ckpts = dict(vqvae_checkpoints) if vqvae_checkpoints else {"shipped VQ-VAE": models_registry.vqvae_path()}
    try:
        files["reconstructions"] = reconstructions.figure(ckpts, out_dir)
    except Exception as e:  # a checkpoint that does not load must not lose the rest of the report
        notes.append(f"Reconstructions figure failed: {str(e).splitlines()[0]}.")
        echo(f"reconstructions figure failed: {e}")

    # lossy channel: the sweep's own results file, when there is one beside the report
    channel = None
    sweep_json = out_dir / "channel_sweep.json"
    if sweep_json.exists():
        from dfc_ros.eval import channel_sweep

        sweep = json.loads(sweep_json.read_text())
        channel_sweep.plot(sweep, out_dir / "channel_loss.png")
        channel = channel_sweep.markdown_table(sweep) + f"\nRegenerate: `{channel_sweep.command(sweep)}`\n"
        files["channel"] = {"png": str(out_dir / "channel_loss.png"), "json": str(sweep_json)}

    # table, Pareto
    trows = table_rows(series)
    table = markdown_table(trows)
    (out_dir / "table.md").write_text(table + "\n")
    _write_csv(out_dir / "table.csv", trows)
    dominance = pareto.by_level(series)
    schemes = {lbl: rs[0]["scheme"] for lbl, rs in series.items()}
    claims = pareto.check_claims(dominance, schemes)
    statements = [d.statement() for doms in dominance.values() for d in doms]
    (out_dir / "pareto.txt").write_text("\n".join(statements) + "\n")
    _write_json(out_dir / "pareto.json", {"definition": pareto.__doc__.strip(), **prov,
                                          "statements": [d.as_dict() for ds in dominance.values() for d in ds],
                                          "paper_claims": claims})
    for s in statements:
        echo(s)
    for c in claims:
        if not c["agrees"]:
            echo(f"disagrees with the paper: {c['statement']} (paper: {'yes' if c['paper'] else 'no'})")

    try:
        results_name = _rel(results_json, readme)
    except ValueError:  # another drive (Windows)
        results_name = str(results_json)
    report_path = out_dir / REPORT_NAME  # names the results file as the README does (from the checkout)
    bound = action_bound(rows)
    targets = target_rows(rows)
    report_path.write_text(report_markdown(data, prov, table, dominance, claims, files, report_path,
                                           results_name, notes, bound, channel, targets))
    levels = headline_rows(rows)
    section = headline_markdown(prov, levels, files, readme, report_path, results_name)
    (out_dir / "README-section.md").write_text(section)
    changed = replace_section(readme, section)
    summary = {"results": str(results_json), "out_dir": str(out_dir), "readme": str(readme),
               "readme_changed": changed, "report": str(report_path), "section": str(out_dir / "README-section.md"),
               "headline": levels,
               "figures": files, "table": str(out_dir / "table.md"), "pareto": statements,
               "paper_claims": claims, "policy_maps": map_summary, "notes": notes, "action_bound": bound,
               "targets": targets,
               "seconds": time.perf_counter() - t0}
    _write_json(out_dir / "report.json", summary)
    echo(f"report written to {report_path} in {summary['seconds']:.1f} s; README section "
         f"{'updated' if changed else 'unchanged'}: {readme}")
    return summary
