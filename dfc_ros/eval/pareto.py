"""Pareto dominance, as the paper defines it (Sec. "Results").

Tuples: eta dominates eta' iff eta_i > eta'_i for some i and eta_j >= eta'_j for all j, where
">" means "better" (fewer bits, higher PSNR / episode length, lower state MSE).

Schemes with several configurations (one point per beta, or per codebook): x dominates y iff
for EVERY configuration of y there is a configuration of x that dominates it. We also report
how many of y's points are dominated ("N of M"), which says how close a "no" is.

Point estimates are compared as they are (no confidence margin): a "yes" on a few noisy
episodes is a statement about those numbers, not a significance test.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from itertools import permutations
from typing import Literal

Sense = Literal["min", "max"]
Point = Sequence[float]

# Per level: (results key, sense, name in statements, panel name).
LEVEL_OBJECTIVES: dict[str, tuple[str, Sense, str, str]] = {
    "A": ("psnr_db", "max", "PSNR", "technical"),
    "B": ("state_mse", "min", "state MSE", "semantic"),
    # The same with each sender's own estimator (train/estimator.py: adapt): dynamic-B and static only.
    "B-adapted": ("state_mse_adapted", "min", "state MSE, estimator adapted to the sender", "semantic"),
    "C": ("mean_episode_length", "max", "episode length", "effective"),
}
BITS_KEY = "avg_bits_per_feature"


def dominates(a: Point, b: Point, senses: Sequence[Sense]) -> bool:
    """True iff ``a`` Pareto-dominates ``b``: no worse in every objective, better in one."""
    if not (len(a) == len(b) == len(senses)):
        raise ValueError("points and senses must have the same length")
    strictly = False
    for ai, bi, s in zip(a, b, senses):
        better, worse = (ai < bi, ai > bi) if s == "min" else (ai > bi, ai < bi)
        if worse:
            return False
        strictly = strictly or better
    return strictly


def count_dominated(x: Sequence[Point], y: Sequence[Point], senses: Sequence[Sense]) -> int:
    """How many points of ``y`` are dominated by at least one point of ``x``."""
    return sum(any(dominates(a, b, senses) for a in x) for b in y)


def scheme_dominates(x: Sequence[Point], y: Sequence[Point], senses: Sequence[Sense]) -> bool:
    """The paper's scheme dominance: every configuration of ``y`` is dominated by one of ``x``."""
    return len(y) > 0 and len(x) > 0 and count_dominated(x, y, senses) == len(y)


@dataclass(frozen=True)
class Dominance:
    """Whether scheme ``x`` Pareto-dominates scheme ``y`` on ``objectives``."""

    level: str | None
    x: str
    y: str
    objectives: tuple[str, ...]
    dominated: int  # points of y dominated by some point of x
    total: int  # points of y

    @property
    def holds(self) -> bool:
        return self.total > 0 and self.dominated == self.total

    def statement(self) -> str:
        prefix = f"Level {self.level}: " if self.level else ""
        return (f"{prefix}{self.x} Pareto-dominates {self.y} on ({', '.join(self.objectives)}): "
                f"{'yes' if self.holds else 'no'}, {self.dominated} of {self.total} points dominated")

    def as_dict(self) -> dict:
        return {**asdict(self), "objectives": list(self.objectives), "holds": self.holds,
                "statement": self.statement()}


def compare(curves: Mapping[str, Sequence[Point]], senses: Sequence[Sense], objectives: Sequence[str],
            level: str | None = None) -> list[Dominance]:
    """Every ordered pair of schemes (curves with at least one point), in the curves' order."""
    names = [n for n, pts in curves.items() if len(pts)]
    return [Dominance(level, x, y, tuple(objectives), count_dominated(curves[x], curves[y], senses), len(curves[y]))
            for x, y in permutations(names, 2)]


def by_level(series: Mapping[str, Sequence[Mapping]],
             levels: Sequence[str] = ("A", "B", "B-adapted", "C")) -> dict[str, list[Dominance]]:
    """Pareto statements per level from results rows grouped by series label.

    ``series``: label -> result dicts (the results file's rows). Level A compares (bits, PSNR),
    B (bits, state MSE), C (bits, mean episode length); rows without the metric are left out.
    """
    out: dict[str, list[Dominance]] = {}
    for level in levels:
        key, sense, name, _ = LEVEL_OBJECTIVES[level]
        curves = {label: [(float(r[BITS_KEY]), float(r[key])) for r in rows
                          if r.get(key) is not None and r.get(BITS_KEY) is not None]
                  for label, rows in series.items()}
        out[level] = compare(curves, ("min", sense), ("bits/feature", name), level)
    return out


def matrix_markdown(doms: Sequence[Dominance]) -> str:
    """A markdown table: row x, column y, cell "yes N/M" when x Pareto-dominates y."""
    names = list(dict.fromkeys([d.x for d in doms] + [d.y for d in doms]))
    cell = {(d.x, d.y): f"{'**yes**' if d.holds else 'no'} {d.dominated}/{d.total}" for d in doms}
    lines = ["| x ≻ y ? (y's points dominated by x) | " + " | ".join(names) + " |",
             "|---|" + "---|" * len(names)]
    for x in names:
        lines.append(f"| **{x}** | " + " | ".join("–" if x == y else cell.get((x, y), "") for y in names) + " |")
    return "\n".join(lines)


@dataclass(frozen=True)
class Claim:
    """A Pareto statement the paper makes (Sec. "Results"), to check against our numbers.

    ``x`` / ``y`` name a series label or a scheme (then every series of that scheme is
    checked, e.g. both static robots); ``expected`` is the paper's yes/no.
    """

    level: str
    x: str
    y: str
    expected: bool
    quote: str


PAPER_CLAIMS: tuple[Claim, ...] = (
    Claim("A", "dynamic-A", "static", True,
          "Level A dynamic compression ... is Pareto dominant with respect to static compression"),
    Claim("B", "dynamic-B", "static", True, "the Level B solution is Pareto dominant with respect to all others"),
    Claim("B", "dynamic-B", "dynamic-A", True, "the Level B solution is Pareto dominant with respect to all others"),
    Claim("B", "dynamic-B", "dynamic-C", True, "the Level B solution is Pareto dominant with respect to all others"),
    Claim("B-adapted", "dynamic-B", "static", True,
          "the Level B solution is Pareto dominant (here every scheme with its own adapted estimator)"),
    Claim("B", "dynamic-A", "static", True, "The Level A solution also Pareto dominates static compression"),
    Claim("B", "dynamic-C", "static", False, "the Level C solution only outperforms it for higher compression levels"),
    Claim("C", "dynamic-C", "static (robot_paper)", True,
          "The Level C solution significantly outperforms all others (static: robot trained at 6 bits)"),
    Claim("C", "dynamic-C", "dynamic-A", True, "The Level C solution significantly outperforms all others"),
    Claim("C", "dynamic-C", "dynamic-B", True, "The Level C solution significantly outperforms all others"),
)


def check_claims(results: Mapping[str, Sequence[Dominance]], schemes: Mapping[str, str],
                 claims: Sequence[Claim] = PAPER_CLAIMS) -> list[dict]:
    """Our answer to each of the paper's claims.

    ``results``: ``by_level``'s output; ``schemes``: series label -> scheme. Claims whose
    series we do not have are left out. Each entry: claim fields, ``ours`` (bool), ``agrees``,
    ``statement`` (our Dominance statement).
    """
    def labels(name: str) -> list[str]:
        return [lbl for lbl, sch in schemes.items() if lbl == name or sch == name]

    out = []
    for c in claims:
        doms = {(d.x, d.y): d for d in results.get(c.level, [])}
        for xl in labels(c.x):
            for yl in labels(c.y):
                d = doms.get((xl, yl))
                if d is None:
                    continue
                out.append({"level": c.level, "x": xl, "y": yl, "paper": c.expected, "quote": c.quote,
                            "ours": d.holds, "agrees": d.holds == c.expected, "statement": d.statement()})
    return out
