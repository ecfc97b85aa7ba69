"""What a sparser checkpoint selection would have kept, read from trained observers' logs.

Every observer checkpoint's JSON keeps its training log, with a validation score at every
``select_every``-th update (and at the warm start's end and the last update). Keeping only the
validations a larger ``select_every`` makes (the same rule as ``train/observer.py``) gives the
checkpoint that setting would have selected: its score against the recorded one, per model. A
sparser validation changes nothing else within a training (validation has its own environments and
seeds and draws no training randomness), so this is what that training would have given.

    .venv/bin/python bench/selection_every.py --every 16,24 --json results/observer_selection_every.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dfc_ros import models_registry


def kept(log: list[dict], every: int) -> tuple[int, float, int]:
    """(update, score, validations) that ``select_every = every`` would have kept: the best of its
    validations, the earliest on ties (``ppo.BestCheckpoint``)."""
    last = len(log) - 1
    seen = [(e["update"], e["validation"]["score"]) for e in log if "validation" in e
            and (e.get("imitate") or (e["update"] + 1) % every == 0 or e["update"] == last)]
    best = max(seen, key=lambda v: (v[1], -v[0]))
    return best[0], best[1], len(seen)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=Path, default=models_registry.MODELS_DIR, help="folder of observer checkpoints")
    ap.add_argument("--every", default="16", help="comma-separated select_every values to compare")
    ap.add_argument("--json", type=Path, default=None, help="write the comparison here")
    a = ap.parse_args(argv)
    try:
        everies = [int(v) for v in a.every.split(",")]
    except ValueError:
        ap.error(f"--every: comma-separated integers, got {a.every!r}")
    rows = []
    for meta in sorted(a.models.glob("observer_*.json")):
        m = json.loads(meta.read_text())
        log, every = m.get("log") or [], int(m["config"].get("select_every", 0))
        if not every or not any("validation" in e for e in log) or any(e % every for e in everies):
            continue  # no selection, or a setting that is not a multiple of the recorded one
        upd, score, n = kept(log, every)
        row = {"model": meta.stem, "recorded": {"select_every": every, "update": upd, "score": score, "validations": n}}
        for e in everies:
            u, s, k = kept(log, e)
            row[str(e)] = {"update": u, "score": s, "validations": k, "score_ratio": s / score if score else 1.0}
        rows.append(row)
    if not rows:
        print(f"selection_every: no observer checkpoints with selection logs in {a.models}", file=sys.stderr)
        return 2
    summary = {}
    for e in everies:
        ratios = [r[str(e)]["score_ratio"] for r in rows]
        summary[str(e)] = {"same_checkpoint_score": sum(1 for r in ratios if r == 1.0), "models": len(rows),
                           "worst_score_ratio": min(ratios),
                           "validations": sum(r[str(e)]["validations"] for r in rows),
                           "recorded_validations": sum(r["recorded"]["validations"] for r in rows)}
        print(f"select_every {e}: the same score in {summary[str(e)]['same_checkpoint_score']} of {len(rows)} "
              f"observers, worst {min(ratios):.4f} of the recorded selection's; "
              f"{summary[str(e)]['validations']} validations instead of {summary[str(e)]['recorded_validations']}")
    for r in rows:
        cells = "  ".join(f"every {e}: u{r[str(e)]['update']} {r[str(e)]['score_ratio']:.4f}" for e in everies)
        print(f"  {r['model']:50s} recorded u{r['recorded']['update']} {r['recorded']['score']:.3f}  {cells}")
    if a.json:
        a.json.write_text(json.dumps({"models": str(a.models), "summary": summary, "rows": rows,
                                      "command": "python bench/selection_every.py " + " ".join(argv or sys.argv[1:])},
                                     indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
