"""The whole learning pipeline, one stage after another, with per-stage times:

collect (MCAP) -> VQ-VAE -> robots (paper, robust) -> Level B estimator -> observers (every
level x beta) -> evaluation (dynamic observers and static baselines; for Level B and the static
baselines also with the estimator adapted to each one's traffic) -> results JSON.

``full`` is what produced the shipped models; ``quick`` runs the same code path with tiny
sizes (the CI smoke test), writing to its own folder.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import IO, Any

from rich.console import Console

from dfc_ros import checkpoint, models_registry
from dfc_ros.codec import jpeg
from dfc_ros.codec.vqvae import MAX_BITS
from dfc_ros.eval.evaluate import EvalConfig, evaluate
from dfc_ros.eval.image_codecs import ImageEvalConfig, evaluate_image_codec
from dfc_ros.train import collect, estimator, neural_codec, observer, robot, vqvae
from dfc_ros.train.ppo import PPOConfig

REPO_ROOT = Path(__file__).resolve().parents[2]
RESULTS_FILE = REPO_ROOT / "results" / "eval.json"

# The observers' betas per level. Level B's reach down to 0.0001 because the estimator that knows
# the robot's actions (agents/estimator.py) errs ~7x less, so a bit buys less MSE (docs/pipeline.md).
BETAS = {"C": [0.15, 0.1, 0.05, 0.01], "A": [2.0, 1.0, 0.3], "B": [0.01, 0.003, 0.001, 0.0003, 0.0001]}
# Observers that also run a robot replica (agents/observer.py, ours): Level C only.
REPLICA_BETAS = {"C": [0.1, 0.05]}
# Observers with distortion inputs, warm-started on distortion_choice (agents/observer.py, ours),
# whose cost per bit in latent dB is beta x the level's scale: Level A's reward is in dB already;
# Level B's MSE differences between messages are ~1/600 of the latent dB ones. Level B's betas sit
# close together because lambda sets its rate steeply (docs/pipeline.md, "Observer with distortion
# inputs"). Their receiver is the general estimator only (no adapted one).
DISTORTION_BETAS = {"A": [2.0, 1.0, 0.3], "B": [0.003, 0.001, 0.0009]}
DISTORTION_LAMBDA_SCALE = {"A": 1.0, "B": 600.0}
# Level B observers with estimate inputs (agents/observer.py: EstimateCopy, ours), warm-started
# on estimate_choice with lambda = beta under the robot replica's VoI constraint (threshold
# below; without it the rule lets the pole fall); their reference estimate is the general
# estimator adapted to 6-bit messages, made right after the estimator. The betas span the rule's
# rates from ~1 to ~3 bits/feature (docs/pipeline.md, "Observer with estimate inputs").
ESTIMATE_BETAS = {"B": [0.001, 0.0003, 0.0001, 0.00003]}
ESTIMATE_THRESHOLD = 0.3
# Neural-codec baseline: rate-distortion weights of the codecs, and the fine-tuning steps of
# the robot on their reconstructions (from robot_jpeg; a neural decode is ~20 ms a frame here).
NEURAL_LAMBDAS = (0.00025, 0.001, 0.004)  # ascending: the last is the zero-shot check's
NEURAL_ROBOT_STEPS = 40_000
# What ``run(only=...)`` can select, in run order (the stages after the estimator).
STAGE_GROUPS = ("C", "statics", "voi", "B", "C-replica", "A-distortion", "B-distortion", "B-estimate", "jpeg", "A",
                "paper", "neural-codec", "jpeg-dynamic", "paper-retrained")
# The value-of-information baseline's one knob (agents/observer.py: VoIObserver), largest first.
VOI_THRESHOLDS = [0.5, 0.3, 0.2, 0.1, 0.03]
# Dynamic JPEG (beyond the paper): robot_jpeg fine-tuned on per-step palette settings and skips,
# then one observer per cost per byte. A frame is ~400-900 bytes, so these betas charge a
# message ~0.4-2.8 reward, about what the VQ observers' betas charge a 1..6-byte message. Why
# 1M robot steps and the discount: docs/pipeline.md, "Dynamic JPEG".
JPEG_DYNAMIC_ROBOT_STEPS = 1_000_000
JPEG_DYNAMIC_BETAS = (0.003, 0.002, 0.001)
JPEG_DYNAMIC_GAMMA = 0.995  # as the replica observers: with 0.98 a fall 50+ steps ahead is barely seen


@dataclass
class Preset:
    vqvae_transitions: int = 50_000
    vqvae_steps: int = 2_000
    robot_steps: dict = field(default_factory=lambda: {"robust": 1_500_000, "paper": 1_000_000, "jpeg": 1_000_000,
                                                       "neural": NEURAL_ROBOT_STEPS,
                                                       "jpeg_dynamic": JPEG_DYNAMIC_ROBOT_STEPS})
    estimator_chunks: int = 40
    estimator_epochs: int = 30
    adapt: dict = field(default_factory=dict)  # AdaptConfig overrides (estimators adapted to each sender)
    observer_steps: int = 300_000
    eval_episodes: int = 100
    select_episodes: int = 32  # validation episodes of the robots' and observers' checkpoint selection
    betas: dict = field(default_factory=lambda: dict(BETAS))
    replica_betas: dict = field(default_factory=lambda: dict(REPLICA_BETAS))
    replica_imitate_steps: int = 100_000  # replica observers: VoI warm start (train/observer.py)
    replica_gamma: float = 0.995  # replica observers' discount: 0.98 traded episode length for bits
    distortion_betas: dict = field(default_factory=lambda: dict(DISTORTION_BETAS))
    distortion_imitate_steps: int = 100_000  # distortion observers: distortion_choice warm start
    estimate_betas: dict = field(default_factory=lambda: dict(ESTIMATE_BETAS))
    estimate_imitate_steps: int = 100_000  # estimate observers: estimate_choice warm start
    voi_thresholds: list = field(default_factory=lambda: list(VOI_THRESHOLDS))
    jpeg_grid: tuple = jpeg.GRID  # JPEG baseline settings (codec/jpeg.py)
    jpeg_episodes: int = 30  # per JPEG setting (18 settings: fewer episodes than the VQ schemes)
    neural_episodes: int = 20  # per neural codec and robot (a neural decode is ~20 ms a frame)
    neural_lambdas: tuple = NEURAL_LAMBDAS  # neural codecs (codec/neural.py), one per rate-distortion weight
    neural_codec: dict = field(default_factory=dict)  # NeuralCodecConfig overrides (the quick preset's sizes)
    retrained_bits: tuple = tuple(range(1, MAX_BITS + 1))  # static baseline with a paper robot per codebook
    jpeg_dynamic_betas: tuple = JPEG_DYNAMIC_BETAS  # dynamic-JPEG observers, cost per payload byte
    jpeg_dynamic_observer_steps: int = 300_000  # per dynamic-JPEG observer
    ppo: PPOConfig = field(default_factory=PPOConfig)


PRESETS = {
    "full": Preset(),
    "quick": Preset(
        vqvae_transitions=600, vqvae_steps=8,
        robot_steps={"robust": 2 * 8 * 32, "paper": 2 * 8 * 32, "jpeg": 8 * 32, "neural": 8 * 32,
                     "jpeg_dynamic": 8 * 32},
        estimator_chunks=2, estimator_epochs=2, observer_steps=2 * 8 * 32, eval_episodes=4, select_episodes=2,
        adapt={"num_envs": 4, "chunk_steps": 16, "chunks": 2, "test_chunks": 1, "epochs": 2},
        betas={"A": [1.0], "B": [0.005], "C": [0.05]}, replica_betas={"C": [0.05]}, replica_imitate_steps=8 * 32,
        distortion_betas={"A": [1.0], "B": [0.001]}, distortion_imitate_steps=8 * 32,
        estimate_betas={"B": [0.0001]}, estimate_imitate_steps=8 * 32,
        voi_thresholds=[0.1], ppo=PPOConfig(num_envs=8, num_steps=32),
        jpeg_grid=(jpeg.JpegSetting(0.25, 30, 256),), jpeg_episodes=4, neural_episodes=2,
        neural_lambdas=(0.004,), neural_codec={"steps": 3, "n_frames": 64, "test_frames": 4, "batch_size": 2,
                                               "channels": 8, "latent": 8},
        retrained_bits=(1,), jpeg_dynamic_betas=(0.001,), jpeg_dynamic_observer_steps=8 * 32,
    ),
}


# Rough minutes of each stage group in the full preset here, in a 1-thread process beside
# another (from the lanes of results/pipeline_core_shipped.json where that run made the group
# whole, else from results/pipeline_core.json; A-distortion estimated): only to order ``group_order``.
GROUP_MINUTES = {"C": 16.5, "statics": 18, "voi": 5, "B": 32, "C-replica": 10, "A-distortion": 40, "B-distortion": 15,
                 "B-estimate": 30, "jpeg": 73, "A": 38, "paper": 16.5,
                 "neural-codec": 103, "jpeg-dynamic": 61, "paper-retrained": 109}


# A group that fine-tunes another group's robot starts once that group is done (``_run_groups``).
GROUP_NEEDS = {"neural-codec": ("jpeg",), "jpeg-dynamic": ("jpeg",)}  # both start from robot_jpeg


def _path_minutes(group: str) -> float:
    """``GROUP_MINUTES`` of ``group`` and of the longest chain of groups that need it."""
    after = [g for g, needs in GROUP_NEEDS.items() if group in needs]
    return GROUP_MINUTES[group] + max(map(_path_minutes, after), default=0.0)


def group_order(groups: Sequence[str]) -> list[str]:
    """The order in which the workers take ``groups``: the longest first (``GROUP_MINUTES``,
    counting the groups that wait for a group as its own), so that the last to start are short
    and the workers finish close together; a group comes after the groups it needs."""
    return sorted(groups, key=lambda g: (-_path_minutes(g), -GROUP_MINUTES[g], STAGE_GROUPS.index(g)))


def next_group(queue: Sequence[str], running: Sequence[str]) -> str | None:
    """The first group of ``queue`` that needs no group still queued or running (None: all wait)."""
    unfinished = {*queue, *running}
    return next((g for g in queue if not unfinished & set(GROUP_NEEDS.get(g, ()))), None)


@dataclass
class _GroupProcess:
    group: str
    worker: int
    proc: subprocess.Popen
    log: IO[str]
    started: float


def _run_groups(preset_name: str, out_dir: Path, seed: int, groups: Sequence[str], workers: int, threads: int,
                no_train: bool, console: Console, resume: bool = False) -> tuple[dict[str, float], dict[str, float]]:
    """Run each group as its own ``dfc pipeline --lane --only GROUP`` process, ``workers`` at a
    time: a worker that finishes takes the next group of ``group_order`` whose ``GROUP_NEEDS``
    are done (``next_group``), so the split follows the groups' real durations, not estimates.
    Wall seconds per group and per worker (its groups back to back). A failed group fails the
    run once the running ones are done (its log says why); no new group starts after a failure.
    ``resume``: the groups skip what is made too."""
    log_dir = out_dir / "lanes"
    log_dir.mkdir(parents=True, exist_ok=True)
    queue = group_order(groups)
    running: list[_GroupProcess] = []
    seconds: dict[str, float] = {}
    busy = {f"worker{k}": 0.0 for k in range(min(workers, len(queue)))}
    failed: list[str] = []
    try:
        while queue or running:
            free = sorted(set(range(len(busy))) - {r.worker for r in running})
            while free and (group := next_group(queue, [r.group for r in running])):
                queue.remove(group)
                worker = free.pop(0)
                cmd = [sys.executable, "-m", "dfc_ros.cli", "pipeline", "--lane", "--out", str(out_dir),
                       "--results", str(log_dir / f"{group}.json"), "--seed", str(seed), "--threads", str(threads),
                       "--only", group]
                cmd += ["--quick"] * (preset_name == "quick") + ["--no-train"] * no_train + ["--resume"] * resume
                log = (log_dir / f"{group}.log").open("w")
                console.print(f"worker {worker}: {group} ({threads} thread(s); log lanes/{group}.log)")
                running.append(_GroupProcess(group, worker, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT),
                                             log, time.perf_counter()))
            time.sleep(0.5)
            for r in [r for r in running if r.proc.poll() is not None]:
                running.remove(r)
                r.log.close()
                seconds[r.group] = time.perf_counter() - r.started
                busy[f"worker{r.worker}"] += seconds[r.group]
                if r.proc.returncode:
                    failed.append(f"{r.group} (exit {r.proc.returncode}; lanes/{r.group}.log)")
                    queue.clear()  # start nothing more
                else:
                    console.print(f"worker {r.worker}: {r.group} done in {seconds[r.group] / 60:.1f} min")
    finally:
        for r in running:  # interrupted: take the groups' processes down with us
            if r.proc.poll() is None:
                r.proc.terminate()
                r.proc.wait()
    if failed:
        raise RuntimeError(f"pipeline stage group(s) failed: {'; '.join(failed)}")
    return seconds, busy


# --- The stage table ------------------------------------------------------------------------


@dataclass(frozen=True)
class Evaluation:
    """One greedy evaluation, cached in ``OUT/eval/NAME.json`` with its ``labels`` (the row's
    first columns): a results row, or, with ``adapts``, the Level B figures of the sender
    ``adapts`` names with the receiver adapted to it (``state_mse_adapted``). ``metrics_of``: the
    checkpoint whose metrics get the row (``metrics_keys`` of it; all but the config when empty)."""

    name: str
    cfg: EvalConfig | ImageEvalConfig
    labels: dict = field(default_factory=dict)
    adapts: str = ""
    metrics_of: str = ""
    metrics_keys: tuple[str, ...] = ()

    def run(self) -> dict:
        cfg = self.cfg
        return {**self.labels, **(evaluate_image_codec(cfg) if isinstance(cfg, ImageEvalConfig) else evaluate(cfg))}


# an adapted estimator's metrics, from its evaluation
ADAPTED_METRICS = ("state_mse", "avg_bits_per_feature", "episodes", "seed")


@dataclass(frozen=True)
class Stage:
    """One row of the stage table: ``train`` (a picklable call with no arguments: a trainer
    and its config) writes the files ``outputs``; ``evaluations`` are then run on what it made.
    ``needs``: the stages whose outputs it reads. ``groups``: the ``--only`` groups that select
    it (none: every run's). ``shared``: made before the groups (with ``--workers``: by the parent
    process, which the lanes rely on). ``scratch``: its outputs only feed the stages that need
    it, so it runs only when one of them trains."""

    name: str
    needs: tuple[str, ...] = ()
    outputs: tuple[Path, ...] = ()
    train: Callable[[], Any] | None = None
    evaluations: tuple[Evaluation, ...] = ()
    groups: tuple[str, ...] = ()
    shared: bool = False
    scratch: bool = False

    def made(self) -> bool:
        return all(p.is_file() for p in self.outputs)


def _weights(path: Path) -> tuple[Path, ...]:
    return (checkpoint.weights_path(path),)


def _collect(n_transitions: int, test_transitions: int, data_seed: int, train_bag: Path, test_bag: Path) -> None:
    collect.write_bag(collect.collect_random(n_transitions, data_seed), train_bag)
    collect.write_bag(collect.collect_random(test_transitions, data_seed + 1000), test_bag)


def _train_vqvae(cfg: vqvae.VQVAEConfig, train_bag: Path, test_bag: Path) -> dict:
    return vqvae.train(cfg, collect.read_bag(train_bag), collect.read_bag(test_bag))


def stage_table(preset_name: str, out_dir: Path, seed: int = 0, threads: int = 2) -> list[Stage]:
    """Every stage of the pipeline in run order (each after the stages it needs; the groups in
    ``STAGE_GROUPS`` order, most important first, so an interrupted run has the headline
    models), with the configs of ``preset_name`` writing into ``out_dir``."""
    t = _Table(PRESETS[preset_name], preset_name == "quick", out_dir, seed, threads)
    stages = [
        *t.shared(),
        *t.observers("C", "C"),
        *t.statics("robust", "statics", adapt=True),
        *t.voi("voi"),
        *t.observers("B", "B"),
        *t.observers("C", "C-replica", replica=True),
        *t.observers("A", "A-distortion", distortion=True),  # a decode per message, as A
        *t.observers("B", "B-distortion", distortion=True),
        *t.observers("B", "B-estimate", estimate=True),
        *t.jpeg("jpeg"),  # the digital-compression baseline
        *t.observers("A", "A"),  # the slowest: a decode per message for the robot-side image
        t.robot("paper", ("paper",) + (("paper-retrained",) if MAX_BITS in t.pre.retrained_bits else ())),
        *t.statics("paper", "paper", adapt=False),  # only the static baselines use the paper robot
        *t.neural_codec("neural-codec"),
        *t.jpeg_dynamic("jpeg-dynamic"),
        *t.paper_retrained("paper-retrained"),  # five more robots: the last
    ]
    _check_table(stages)
    return stages


class _Table:
    """The stages of each group for one preset, output folder, seed and thread count."""

    def __init__(self, pre: Preset, quick: bool, out_dir: Path, seed: int, threads: int):
        self.pre, self.out_dir, self.seed, self.threads = pre, out_dir, seed, threads
        self.vq_cfg = vqvae.VQVAEConfig(seed=seed, n_transitions=pre.vqvae_transitions, steps=pre.vqvae_steps,
                                        out=str(self.model(models_registry.VQVAE)), threads=threads)
        if quick:
            self.vq_cfg.warmup_steps, self.vq_cfg.batch_size, self.vq_cfg.kmeans_samples = 3, 8, 200
            self.vq_cfg.kmeans_iters, self.vq_cfg.test_transitions = 3, 100
        self.rb_robust = self.model(models_registry.robot_name("robust"))
        self.est_cfg = estimator.EstimatorConfig(seed=seed, chunks=pre.estimator_chunks, epochs=pre.estimator_epochs,
                                                 vqvae=self.vq_cfg.out, robot_path=str(self.rb_robust),
                                                 out=str(self.model(models_registry.ESTIMATOR)), threads=threads)
        if quick:
            self.est_cfg.num_envs, self.est_cfg.chunk_steps, self.est_cfg.test_chunks = 4, 16, 1
        self.vq, self.est = self.vq_cfg.out, self.est_cfg.out
        # The estimate observers' reference: the general estimator adapted to 6-bit messages,
        # which is also static 6-bit's adapted receiver.
        self.reference = estimator.adapted_path(static_bits=MAX_BITS, models_dir=out_dir)
        self.core = (models_registry.VQVAE, self.rb_robust.name, models_registry.ESTIMATOR)  # what VQ evaluations read
        self.common: dict[str, Any] = dict(episodes=pre.eval_episodes, vqvae=self.vq, estimator=self.est,
                                           threads=threads)

    def model(self, name: str) -> Path:
        return models_registry.model_path(name, self.out_dir)

    def ppo(self, **kw: Any) -> PPOConfig:
        return PPOConfig(**{**vars(self.pre.ppo), **kw})  # each trainer its own (it sets its gamma)

    def robot(self, variant: str, groups: tuple[str, ...], paper_bits: int = MAX_BITS, **kw: Any) -> Stage:
        path = self.model(models_registry.robot_name(variant, paper_bits))
        cfg = robot.RobotConfig(variant=variant, seed=self.seed, total_steps=self.pre.robot_steps[variant],
                                paper_bits=paper_bits, vqvae=self.vq, out=str(path),
                                select_episodes=self.pre.select_episodes, threads=self.threads, ppo=self.ppo())
        return Stage(path.name, (models_registry.VQVAE,), _weights(path), partial(robot.train, cfg), groups=groups,
                     **kw)

    def shared(self) -> list[Stage]:
        """The models every group reads."""
        bags = (self.out_dir / "bags" / "vqvae_train.mcap", self.out_dir / "bags" / "vqvae_test.mcap")
        vq_cfg, pre = self.vq_cfg, self.pre
        adapt = estimator.AdaptConfig(static_bits=MAX_BITS, init=self.est, vqvae=self.vq,
                                      robot_path=str(self.rb_robust), seed=self.seed + 2000, out=str(self.reference),
                                      threads=self.threads, **pre.adapt)
        return [
            Stage("collect", (), bags, partial(_collect, pre.vqvae_transitions, vq_cfg.test_transitions,
                                               vq_cfg.data_seed, *bags), shared=True, scratch=True),
            Stage(models_registry.VQVAE, ("collect",), _weights(Path(self.vq)), partial(_train_vqvae, vq_cfg, *bags),
                  shared=True),
            self.robot("robust", (), shared=True),  # the estimator and every observer work with it
            Stage(models_registry.ESTIMATOR, (models_registry.VQVAE, self.rb_robust.name), _weights(Path(self.est)),
                  partial(estimator.train, self.est_cfg), shared=True),
            Stage(self.reference.name, self.core, _weights(self.reference), partial(estimator.adapt, adapt),
                  groups=("statics", "B-estimate"), shared=True),
        ]

    def adapted(self, sender: str, cfg: EvalConfig, groups: tuple[str, ...], train: bool = True) -> Stage:
        """Level B with the receiver adapted to the sender of ``cfg`` (an observer or a static
        codebook; train/estimator.py: ``adapt``), evaluated again as ``<sender>_adapted`` (no
        PSNR: it does not depend on the estimator). ``train=False``: the adapted estimator is
        another stage's (static 6-bit's is the estimate observers' reference)."""
        path = estimator.adapted_path(cfg.observer, cfg.static_bits, self.out_dir)
        ev = Evaluation(f"{sender}_adapted", replace(cfg, estimator=str(path), psnr=False), adapts=sender,
                        metrics_of=str(path), metrics_keys=ADAPTED_METRICS)
        if not train:
            return Stage(ev.name, (path.name,), evaluations=(ev,), groups=groups)
        acfg = estimator.AdaptConfig(observer=cfg.observer, static_bits=cfg.static_bits, init=self.est, vqvae=self.vq,
                                     robot_path=cfg.robot, seed=self.seed + 2000, out=str(path), threads=self.threads,
                                     **self.pre.adapt)
        return Stage(path.name, (*self.core, *([Path(cfg.observer).name] if cfg.observer else [])), _weights(path),
                     partial(estimator.adapt, acfg), (ev,), groups)

    def observers(self, level: str, group: str, replica: bool = False, distortion: bool = False,
                  estimate: bool = False) -> list[Stage]:
        """``estimate``: the estimate observers (with a replica for the rule's VoI constraint)."""
        pre = self.pre
        betas = (pre.estimate_betas if estimate else pre.replica_betas if replica
                 else pre.distortion_betas if distortion else pre.betas)
        imitate_steps = (pre.estimate_imitate_steps if estimate else pre.replica_imitate_steps if replica
                         else pre.distortion_imitate_steps if distortion else 0)
        replica = replica or estimate
        scheme = ("dynamic-B-estimate" if estimate else
                  f"dynamic-{level}{'-replica' if replica else ''}{'-distortion' if distortion else ''}")
        stages = []
        for beta in betas.get(level, []):
            path = self.model(models_registry.observer_name(level, beta, "robust", replica, distortion, estimate))
            cfg = observer.ObserverConfig(
                level=level, beta=beta, replica=replica, distortion=distortion, estimate=estimate,
                imitate_steps=imitate_steps,
                imitate_lambda=beta * DISTORTION_LAMBDA_SCALE[level] if distortion else 0.0,
                imitate_threshold=ESTIMATE_THRESHOLD if estimate else observer.ObserverConfig.imitate_threshold,
                gamma=pre.replica_gamma if replica and not estimate else 0.0, seed=self.seed,
                total_steps=pre.observer_steps, vqvae=self.vq, robot_path=str(self.rb_robust), estimator=self.est,
                reference_estimator=str(self.reference), out=str(path), select_episodes=pre.select_episodes,
                threads=self.threads, ppo=self.ppo())
            eval_cfg = EvalConfig(observer=str(path), robot=str(self.rb_robust), **self.common)
            ev = Evaluation(path.name, eval_cfg, dict(scheme=scheme, level=level, beta=beta, robot="robust"),
                            metrics_of=str(path))
            stages.append(Stage(path.name, (*self.core, *([self.reference.name] if estimate else [])), _weights(path),
                                partial(observer.train, cfg), (ev,), (group,)))
            if level == "B" and not replica and not distortion:
                stages.append(self.adapted(path.name, eval_cfg, (group,)))
        return stages

    def statics(self, variant: str, group: str, adapt: bool) -> list[Stage]:
        """Each codebook every step with ``robot_<variant>``; with ``adapt``, also with the
        receiver adapted to it (the robust robot's: the one the estimator reads the messages of)."""
        rb = self.model(models_registry.robot_name(variant))
        stages = []
        for bits in range(MAX_BITS, 0, -1):  # the paper's 6-bit baseline first
            name = f"static{bits}_{variant}"
            cfg = EvalConfig(static_bits=bits, robot=str(rb), **self.common)
            labels = dict(scheme="static", level=None, beta=None, robot=variant, bits=bits)
            stages.append(Stage(name, (models_registry.VQVAE, rb.name, models_registry.ESTIMATOR),
                                evaluations=(Evaluation(name, cfg, labels),), groups=(group,)))
            if adapt:
                stages.append(self.adapted(name, cfg, (group,), train=bits != MAX_BITS))
        return stages

    def voi(self, group: str) -> list[Stage]:
        """The value-of-information baseline at each threshold."""
        stages = []
        for th in self.pre.voi_thresholds:
            name = f"voi{th:g}_robust"
            cfg = EvalConfig(voi_threshold=th, robot=str(self.rb_robust), **self.common)
            labels = dict(scheme="voi", level=None, beta=None, robot="robust", threshold=th)
            stages.append(Stage(name, self.core, evaluations=(Evaluation(name, cfg, labels),), groups=(group,)))
        return stages

    def jpeg(self, group: str) -> list[Stage]:
        """A robot on decoded JPEG frames, evaluated at each setting of the grid."""
        pre, rb = self.pre, self.model(models_registry.robot_name("jpeg"))
        evals = tuple(Evaluation(st.name, ImageEvalConfig(st.scale, st.quality, st.gray_levels,
                                                          episodes=pre.jpeg_episodes, robot=str(rb), vqvae=self.vq,
                                                          threads=self.threads),
                                 dict(scheme="jpeg", level=None, beta=None, robot="jpeg")) for st in pre.jpeg_grid)
        return [replace(self.robot("jpeg", (group,)), evaluations=evals)]

    def neural_codec(self, group: str) -> list[Stage]:
        """The neural codecs; robot_jpeg fine-tuned on their reconstructions, evaluated at every
        lambda; robot_jpeg as it is (what the fine-tuning buys) at the largest lambda only: a
        neural decode is ~20 ms a frame."""
        pre, vq = self.pre, self.vq
        rb_jpeg = self.model(models_registry.robot_name("jpeg"))
        rb_neural = self.model(models_registry.robot_name("neural"))
        codecs = [(lm, self.model(models_registry.neural_codec_name(lm))) for lm in pre.neural_lambdas]
        stages = [Stage(path.name, (), _weights(path), partial(neural_codec.train, neural_codec.NeuralCodecConfig(
            **{"lmbda": lm, "seed": self.seed, "out": str(path), "threads": self.threads, **pre.neural_codec})),
                        groups=(group,)) for lm, path in codecs]

        def evaluation(rb: Path, variant: str, lm: float, path: Path) -> Evaluation:
            return Evaluation(f"neural_{path.name}_robot_{variant}",
                              ImageEvalConfig(neural_codec=str(path), episodes=pre.neural_episodes, robot=str(rb),
                                              vqvae=vq, threads=self.threads),
                              dict(scheme="neural-codec", level=None, beta=None, robot=variant, lmbda=lm))

        cfg = robot.RobotConfig(variant="jpeg", seed=self.seed, total_steps=pre.robot_steps["neural"], vqvae=vq,
                                init=str(rb_jpeg), neural_codecs=",".join(str(p) for _, p in codecs),
                                out=str(rb_neural), threads=self.threads, ppo=self.ppo(lr=0.3 * pre.ppo.lr))
        stages.append(Stage(rb_neural.name, (models_registry.VQVAE, rb_jpeg.name, *(p.name for _, p in codecs)),
                            _weights(rb_neural), partial(robot.train, cfg),
                            tuple(evaluation(rb_neural, "neural", lm, p) for lm, p in codecs), (group,)))
        for lm, path in codecs[-1:]:
            ev = evaluation(rb_jpeg, "jpeg", lm, path)
            stages.append(Stage(ev.name, (models_registry.VQVAE, rb_jpeg.name, path.name), evaluations=(ev,),
                                groups=(group,)))
        return stages

    def jpeg_dynamic(self, group: str) -> list[Stage]:
        """The observer RL over JPEG settings and silence (the paper's "any codec with a quality
        knob" claim): robot_jpeg fine-tuned on per-step settings and skips, the palette's static
        points with it, the observers over it."""
        pre, vq = self.pre, self.vq
        rb_jpeg, rb = self.model(models_registry.robot_name("jpeg")), self.model(
            models_registry.robot_name("jpeg", image_schedule="step"))
        image: dict[str, Any] = dict(episodes=pre.jpeg_episodes, robot=str(rb), vqvae=vq, estimator="",
                                     threads=self.threads)
        cfg = robot.RobotConfig(variant="jpeg", image_schedule="step", seed=self.seed, init=str(rb_jpeg),
                                total_steps=pre.robot_steps["jpeg_dynamic"], vqvae=vq, out=str(rb),
                                threads=self.threads, ppo=self.ppo(lr=0.3 * pre.ppo.lr))
        palette = tuple(Evaluation(f"{st.name}_{rb.name}", EvalConfig(static_bits=level, **image),
                                   dict(scheme="jpeg", level=None, beta=None, robot="jpeg_dynamic", setting=st.name))
                        for level, st in enumerate(jpeg.DYNAMIC_PALETTE, start=1))
        stages = [Stage(rb.name, (models_registry.VQVAE, rb_jpeg.name), _weights(rb), partial(robot.train, cfg),
                        palette, (group,))]
        for beta in pre.jpeg_dynamic_betas:
            path = self.model(models_registry.observer_name("C", beta, "jpeg_dynamic"))
            ocfg = observer.ObserverConfig(level="C", beta=beta, robot="jpeg_dynamic", seed=self.seed,
                                           total_steps=pre.jpeg_dynamic_observer_steps, gamma=JPEG_DYNAMIC_GAMMA,
                                           vqvae=vq, robot_path=str(rb), out=str(path),
                                           select_episodes=pre.select_episodes,
                                           threads=self.threads, ppo=self.ppo())
            ev = Evaluation(path.name, EvalConfig(observer=str(path), **image),
                            dict(scheme="dynamic-jpeg", level="C", beta=beta, robot="jpeg_dynamic"),
                            metrics_of=str(path))
            stages.append(Stage(path.name, (models_registry.VQVAE, rb.name), _weights(path),
                                partial(observer.train, ocfg), (ev,), (group,)))
        return stages

    def paper_retrained(self, group: str) -> list[Stage]:
        """The paper's other static baseline: each codebook with a paper robot trained on it."""
        stages = []
        for bits in self.pre.retrained_bits:
            path = self.model(models_registry.robot_name("paper", bits))
            name = f"static{bits}_{path.name.removeprefix('robot_')}_retrained"
            ev = Evaluation(name, EvalConfig(static_bits=bits, robot=str(path), **self.common),
                            dict(scheme="static", level=None, beta=None, robot="paper-retrained", bits=bits))
            if bits == MAX_BITS:  # robot_paper, the paper group's
                stages.append(Stage(name, (models_registry.VQVAE, path.name, models_registry.ESTIMATOR),
                                    evaluations=(ev,), groups=(group,)))
            else:
                stages.append(replace(self.robot("paper", (group,), bits), evaluations=(ev,)))
        return stages


def _check_table(stages: Sequence[Stage]) -> None:
    """Names unique, each stage after the stages it needs, the groups known and in run order."""
    seen: set[str] = set()
    for s in stages:
        assert s.name not in seen, f"two stages named {s.name}"
        assert set(s.needs) <= seen, f"{s.name} comes before {sorted(set(s.needs) - seen)}"
        assert set(s.groups) <= set(STAGE_GROUPS), s.groups
        seen.add(s.name)
    first = list(dict.fromkeys(s.groups[0] for s in stages if s.groups and not s.shared))
    assert first == [g for g in STAGE_GROUPS if g in first], first


def group_needs(stages: Sequence[Stage]) -> dict[str, set[str]]:
    """The groups each group's stages need a stage of (besides the shared ones and their own):
    what ``GROUP_NEEDS`` states for the ``--workers`` lanes."""
    by_name = {s.name: s for s in stages}
    out: dict[str, set[str]] = {}
    for s in stages:
        for group in s.groups:
            for need in s.needs:
                other = by_name[need]
                if not other.shared and group not in other.groups:
                    out.setdefault(group, set()).update(other.groups)
    return out


# --- The runner -----------------------------------------------------------------------------


class Runner:
    """Runs stages of a table in this process, one at a time, in the table's order (the first
    of ``ready``), with per-stage times and the results file written after each.

    A stage trains when it is selected (``only``: one of its groups; shared and group-less stages
    always), it has not been made yet or the run is not a ``resume``, the run trains
    (``no_train`` and ``assemble_only`` train nothing), and the outputs of the stages it needs
    exist (else it is skipped). A ``lane`` (a ``--workers`` process) takes the shared stages as
    made. Its evaluations run once its inputs and outputs exist, or come from the cache with
    ``resume``; ``assemble_only`` runs none and only collects the cached ones."""

    def __init__(self, stages: Sequence[Stage], out_dir: Path, results_file: Path, preset_name: str, seed: int,
                 console: Console, only: Sequence[str] | None = None, resume: bool = False, no_train: bool = False,
                 assemble_only: bool = False, lane: bool = False):
        self.stages = list(stages)
        self.by_name = {s.name: s for s in self.stages}
        self.selected = [s for s in self.stages if not only or not s.groups or set(s.groups) & set(only)]
        self.out_dir, self.results_file, self.preset_name, self.seed = out_dir, results_file, preset_name, seed
        self.console = console
        self.assemble_only = assemble_only
        self.no_train = no_train or assemble_only
        self.resume = resume or self.no_train
        self.lane = lane
        self.eval_dir = out_dir / "eval"
        self.times: dict[str, float] = {}
        self.lane_seconds: dict[str, float] = {}  # wall seconds of each stage group's process (``--workers``)
        self.worker_seconds: dict[str, float] = {}  # and of each worker, its groups back to back
        self.evaluations = {ev.name: ev for s in self.selected for ev in s.evaluations}  # in table order
        self.adapted = {ev.adapts: ev for ev in self.evaluations.values() if ev.adapts}  # by the sender's row
        self.got: dict[str, dict] = {}  # the evaluations made or re-used in this run, by name

    # -- which stages can run

    def ready(self, pending: Sequence[Stage], finished: set[str]) -> list[Stage]:
        """The stages of ``pending`` whose needs among ``pending`` are all ``finished`` (a need
        outside ``pending`` is taken as it is on disk), in table order."""
        waiting = {s.name for s in pending} - finished
        return [s for s in pending if s.name not in finished and not (set(s.needs) & waiting)]

    def _trains(self, stage: Stage) -> bool:
        """Whether ``stage`` is to train (before its inputs are checked)."""
        if stage.train is None or self.no_train:
            return False
        made_before = self.resume or (self.lane and stage.shared)
        if made_before and stage.made():
            return False
        if stage.scratch:
            return any(self._trains(s) for s in self.selected if stage.name in s.needs)
        return True

    def _inputs_made(self, stage: Stage) -> bool:
        return all(self.by_name[n].made() for n in stage.needs)

    # -- running

    def run(self, stages: Sequence[Stage]) -> None:
        finished: set[str] = set()
        while ready := self.ready(stages, finished):
            stage = ready[0]
            self.run_stage(stage)
            finished.add(stage.name)

    def run_stage(self, stage: Stage) -> None:
        if self._trains(stage):
            if not self._inputs_made(stage):
                missing = [n for n in stage.needs if not self.by_name[n].made()]
                self.console.print(f"{stage.name}: not trained, it needs {', '.join(missing)}")
                return
            t = self._rule(stage.name)
            assert stage.train is not None
            stage.train()
            self.times[stage.name] = time.perf_counter() - t
        if stage.evaluations and stage.made() and self._inputs_made(stage):
            for ev in stage.evaluations:
                self._evaluate(ev)
            self.write_results()

    def _rule(self, title: str) -> float:
        self.console.rule(f"[bold]{title}")
        return time.perf_counter()

    def _evaluate(self, ev: Evaluation) -> None:
        """Evaluate once (cached in eval/NAME.json, so a resumed run re-uses it)."""
        cache = self.eval_dir / f"{ev.name}.json"
        if self.resume and cache.is_file():
            r = json.loads(cache.read_text())
        elif self.assemble_only:
            return
        else:
            t = self._rule(f"eval {ev.name}")
            r = ev.run()
            self.eval_dir.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps(r, indent=2, default=float) + "\n")
            self.times[f"eval_{ev.name}"] = time.perf_counter() - t
        self.got[ev.name] = r
        # The checkpoints that keep their evaluation: this one's, and the sender's whose row it joins.
        for e in (ev, self.evaluations.get(ev.adapts)):
            if e is not None and e.metrics_of and e.name in self.got:
                row = self._row(e)
                keys = e.metrics_keys or [k for k in row if k != "config"]
                checkpoint.update_metrics(Path(e.metrics_of), {k: row[k] for k in keys})

    # -- results

    def _row(self, ev: Evaluation) -> dict:
        """A results row: the evaluation, with the Level B figures of its adapted receiver."""
        row = dict(self.got[ev.name])
        adapted = self.adapted.get(ev.name)
        if adapted is not None and adapted.name in self.got:
            row.update(state_mse_adapted=self.got[adapted.name]["state_mse"],
                       estimator_adapted=str(adapted.cfg.estimator))  # type: ignore[union-attr]
        return row

    def write_results(self) -> dict:
        out_dir = self.out_dir
        # Per-model training time from the checkpoints, so a resumed run still reports every stage.
        trained = {str(p.name).removesuffix(".safetensors"):
                   checkpoint.load_meta(p).get("metrics", {}).get("train_seconds")
                   for p in sorted(out_dir.glob("*.safetensors"))}
        evals = {p.stem: json.loads(p.read_text()).get("eval_seconds") for p in sorted(self.eval_dir.glob("*.json"))}
        done = [v for v in (*trained.values(), *evals.values()) if v is not None]
        vq = models_registry.vqvae_path(out_dir)
        summary = {"preset": self.preset_name, "seed": self.seed,
                   "stage_seconds": {**self.times, "total": sum(self.times.values())},
                   "lane_seconds": self.lane_seconds, "worker_seconds": self.worker_seconds,
                   "train_seconds_by_model": trained, "eval_seconds_by_name": evals,
                   # every stage's own time, whichever run made it (a resumed run's stage_seconds has only its own)
                   "trained_and_evaluated_seconds": sum(done),
                   "vqvae": checkpoint.load_meta(vq).get("metrics", {}) if checkpoint.exists(vq) else {},
                   "results": [self._row(ev) for ev in self.evaluations.values()
                               if ev.name in self.got and not ev.adapts]}
        self.results_file.parent.mkdir(parents=True, exist_ok=True)
        self.results_file.write_text(json.dumps(summary, indent=2, default=float) + "\n")
        return summary


def stage_groups(names: Sequence[str]) -> list[str]:
    """``names`` (empty ones dropped) if each is one of ``STAGE_GROUPS``, else a ValueError."""
    groups = [g for g in names if g]
    unknown = sorted(set(groups) - set(STAGE_GROUPS))
    if unknown:
        raise ValueError(f"unknown stage group(s) {unknown}; known: {', '.join(STAGE_GROUPS)}")
    return groups


def run(preset_name: str, out_dir: Path, results_file: Path, seed: int = 0, console: Console | None = None,
        resume: bool = False, assemble_only: bool = False, no_train: bool = False,
        only: Sequence[str] | None = None, threads: int = 2, workers: int = 1, lane: bool = False) -> dict:
    """Run the stage table (``stage_table``) with a ``Runner``: ``resume`` skips a stage whose
    checkpoint already exists and re-uses cached evaluations (a long run survives an
    interruption); ``no_train`` trains nothing and evaluates what is trained and not yet evaluated
    (the baselines included); ``assemble_only`` trains and evaluates nothing: it writes the
    results file from the evaluations already made. ``only``: just these of ``STAGE_GROUPS``
    (the stages after the estimator); runs on disjoint groups can be separate processes, and
    ``assemble_only`` then writes the results of all. ``threads``: torch threads of every stage.
    ``workers`` > 1: after the shared stages, the groups run in that many processes at once
    (``_run_groups``: one ``lane`` process per group, the longest first; ``threads // workers``
    threads each, logs in ``OUT/lanes/``), then their results are assembled: small-batch RL
    training gains much more from a second process than from a second thread
    (``bench/parallel_processes.py``). ``lane``: this process is such a lane."""
    only = stage_groups(only) if only else None
    console = console or Console()
    out_dir.mkdir(parents=True, exist_ok=True)
    runner = Runner(stage_table(preset_name, out_dir, seed, threads), out_dir, results_file, preset_name, seed, console,
                    only, resume, no_train, assemble_only, lane)
    if workers > 1 and not assemble_only:
        runner.run([s for s in runner.selected if s.shared])
        t = runner._rule(f"stage groups in {workers} processes")
        groups = [g for g in STAGE_GROUPS if not only or g in only]
        runner.lane_seconds, runner.worker_seconds = _run_groups(preset_name, out_dir, seed, groups, workers,
                                                                 max(1, threads // workers), no_train, console, resume)
        runner.times["lanes"] = time.perf_counter() - t
        # the lanes trained and evaluated them: now collect their evaluations
        runner.resume = runner.no_train = runner.assemble_only = True
        runner.run([s for s in runner.selected if not s.shared])
    else:
        runner.run(runner.selected)
    summary = runner.write_results()
    for name, secs in runner.times.items():
        console.print(f"{name:>24s}  {secs:8.1f} s")
    return summary
