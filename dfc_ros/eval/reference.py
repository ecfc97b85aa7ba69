"""The authors' headline numbers, as data: Talli et al., read from their public plot scripts
(pietro-talli/tmlcn_code, see ``shared/REFERENCE.md``). These are THEIR numbers, never ours:
the report overlays them as a separate series labelled ``SOURCE`` and keeps them out of the
Pareto statements about our schemes.

x is always the average bits per feature per step (0..6; message bits = 8 x), except in
``COMPARISON`` (their "comparison" figure), where x is bytes per step.

``metric`` names the y quantity with the same keys as our results file:
``mean_episode_length`` (steps, max 500), ``psnr_db`` (dB), ``state_mse``.
"""

from __future__ import annotations

from dataclasses import dataclass

SOURCE = "Talli et al. (their code)"


@dataclass(frozen=True)
class ReferenceSeries:
    name: str  # what the authors call it
    scheme: str  # the scheme it corresponds to in our results ("static", "dynamic-C", "jpeg", ...)
    metric: str  # y: a results-file metric key
    x_unit: str  # "bits_per_feature" or "bytes_per_step"
    points: tuple[tuple[float, float], ...]  # (x, y)
    robot: str | None = None  # our closest robot variant, where it matters ("paper" = 6-bit trained)
    source: str = SOURCE

    @property
    def label(self) -> str:
        return f"{self.source}: {self.name}"

    def as_dict(self) -> dict:
        return {"name": self.name, "scheme": self.scheme, "metric": self.metric, "x_unit": self.x_unit,
                "robot": self.robot, "source": self.source, "points": [list(p) for p in self.points]}


REFERENCE: tuple[ReferenceSeries, ...] = (
    ReferenceSeries("Level C, static codebook, robot trained at 6 bits", "static", "mean_episode_length",
                    "bits_per_feature",
                    ((1, 31.1), (2, 106.9), (3, 325.4), (4, 427.1), (5, 465.7), (6, 492.2)), robot="paper"),
    ReferenceSeries("Level C, dynamic (Level C observer)", "dynamic-C", "mean_episode_length", "bits_per_feature",
                    ((0.045, 22.1), (1.18, 303.0), (1.51, 328.0), (2.45, 399.4), (3.28, 435.9), (4.90, 469.9),
                     (5.86, 481.0))),
    ReferenceSeries("Level C, dynamic (Level A observer)", "dynamic-A", "mean_episode_length", "bits_per_feature",
                    ((1.23, 58.9), (1.91, 88.6), (3.43, 312.3), (5.20, 361.6))),
    ReferenceSeries("Level C, dynamic (Level B observer)", "dynamic-B", "mean_episode_length", "bits_per_feature",
                    ((1.48, 87.2), (2.70, 316.0), (3.95, 419.7), (4.95, 466.0))),
    ReferenceSeries("PSNR, static", "static", "psnr_db", "bits_per_feature",
                    ((1, 20.19), (2, 24.99), (3, 27.61), (4, 28.96), (5, 29.82), (6, 32.65))),
    ReferenceSeries("PSNR, dynamic Level A", "dynamic-A", "psnr_db", "bits_per_feature",
                    ((1.23, 28.01), (1.56, 29.02), (1.91, 29.67), (2.53, 30.76), (3.43, 31.88), (5.20, 32.14))),
    ReferenceSeries("state MSE, static", "static", "state_mse", "bits_per_feature",
                    ((1, 0.1838), (2, 0.0562), (3, 0.0408), (4, 0.0358), (5, 0.0236), (6, 0.0121))),
    ReferenceSeries("state MSE, dynamic Level B", "dynamic-B", "state_mse", "bits_per_feature",
                    ((1.03, 0.1403), (1.48, 0.0514), (2.70, 0.0410), (3.95, 0.0341), (4.95, 0.0221))),
)

# Their "comparison" figure: mean episode length vs bytes per step (for the codec baselines).
COMPARISON: tuple[ReferenceSeries, ...] = (
    ReferenceSeries("digital image compression", "jpeg", "mean_episode_length", "bytes_per_step",
                    ((61, 32.7), (128, 142.9), (182, 201.5))),
    ReferenceSeries("neural codec (CompressAI cheng2020, retrained)", "neural-codec", "mean_episode_length",
                    "bytes_per_step", ((20, 35.7), (45, 160.3), (136, 463.5))),
)


def series_for(metric: str, x_unit: str = "bits_per_feature") -> list[ReferenceSeries]:
    """Every reference series of one metric (and x unit)."""
    return [s for s in REFERENCE + COMPARISON if s.metric == metric and s.x_unit == x_unit]
