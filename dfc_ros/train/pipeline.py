"""The whole learning pipeline, one stage after another, with per-stage times:

collect (MCAP) -> VQ-VAE -> robots (paper, robust) -> Level B estimator -> observers (every
level x beta) -> evaluation (dynamic observers and static baselines; for Level B and the static
baselines also with the estimator adapted to each one's traffic) -> results JSON.

``full`` is what produced the shipped models; ``quick`` runs the same code path with tiny
sizes (the CI smoke test), writing to its own folder.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

from rich.console import Console

from dfc_ros import checkpoint, models_registry
from dfc_ros.codec import jpeg
from dfc_ros.codec.vqvae import MAX_BITS
from dfc_ros.eval.evaluate import ACTION_SCHEMES, EvalConfig, evaluate
from dfc_ros.eval.image_codecs import ImageEvalConfig, evaluate_image_codec
from dfc_ros.train import collect, estimator, neural_codec, observer, robot, vqvae
from dfc_ros.train.ppo import PPOConfig

REPO_ROOT = Path(__file__).resolve().parents[2]
RESULTS_FILE = REPO_ROOT / "results" / "eval.json"

# The observers' betas per level. Level B's reach down to 0.0001 because the estimator that knows
# the robot's actions (agents/estimator.py) errs ~7x less, so a bit buys less MSE (docs/pipeline.md).
BETAS = {"C": [0.15, 0.1, 0.05, 0.01], "A": [2.0, 1.0, 0.3], "B": [0.01, 0.003, 0.001, 0.0003, 0.0001]}
# Observers that also run a robot replica (agents/observer.py, ours): Level C only; 0.2 and 0.4 for
# the sparsest traffic (the Level C target at <= 0.25 bits/feature, docs/pipeline.md).
REPLICA_BETAS = {"C": [0.1, 0.2, 0.05, 0.4]}
# Observers with distortion inputs, warm-started on distortion_choice (agents/observer.py, ours),
# whose cost per bit in latent dB is beta x the level's scale: Level A's reward is in dB already;
# Level B's MSE differences between messages are ~1/600 of the latent dB ones. Level B's betas sit
# close together because lambda sets its rate steeply (docs/pipeline.md, "Observer with distortion
# inputs"). Like every Level B sender they are also evaluated with the estimator adapted to their traffic.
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
STAGE_GROUPS = ("C", "statics", "voi", "action", "B", "C-replica", "A-distortion", "B-distortion", "B-estimate",
                "jpeg", "A", "paper", "neural-codec", "jpeg-dynamic", "paper-retrained")
# What a plain `dfc pipeline` trains: the groups the targets and the report's claims against the
# paper need. The other baselines (the action, image-codec and paper-retrained ones) are behind
# `--baselines`: they cost about as much again and no target rests on them.
TARGET_GROUPS = ("C", "statics", "voi", "B", "C-replica", "A-distortion", "B-distortion", "B-estimate", "A", "paper")
BASELINE_GROUPS = tuple(g for g in STAGE_GROUPS if g not in TARGET_GROUPS)
# The value-of-information baseline's one knob (agents/observer.py: VoIObserver), largest first.
VOI_THRESHOLDS = [0.5, 0.3, 0.2, 0.1, 0.03]
# Dynamic JPEG (beyond the paper): robot_jpeg fine-tuned on per-step palette settings and skips,
# then one observer per cost per byte. A frame is ~400-900 bytes, so these betas charge a
# message ~0.4-2.8 reward, about what the VQ observers' betas charge a 1..6-byte message. Why
# 1M robot steps and the discount: docs/pipeline.md, "Dynamic JPEG".
JPEG_DYNAMIC_ROBOT_STEPS = 1_000_000
JPEG_DYNAMIC_BETAS = (0.003, 0.002, 0.001)
# The VQ observers' erasure range in training: a policy that has seen losses resends what was
# lost (docs/reliability.md); lossless evaluation stays the default.
OBSERVER_LOSS = (0.0, 0.2)
JPEG_DYNAMIC_GAMMA = 0.995  # as the replica observers: with 0.98 a fall 50+ steps ahead is barely seen


# The VQ-VAE recipe (VQVAEConfig overrides; docs/pipeline.md, "The scene recipe"): the scene
# decoder, the six codebooks trained jointly, the edge floor annealed, the state regressed from
# every codebook (without it the 1- and 2-bit words lose the velocities and a robot on them falls:
# results/vqvae_scene_decoded_level_state/statics.json), and the balancing PD law's push learnt
# from the 1- and 2-bit words (without it the 1-bit words lose the lean near upright: a robot on
# them alone lasts 200 steps instead of 500, results/robot_1bit_specialists.json). Trained standalone
# (results/vqvae_control_coarse, 20000 steps): 33.2 dB held out at 6 bits.
SCENE_RECIPE = {"decoder": "scene", "joint_levels": True, "top_level_share": 0.5, "scene_weight": 10.0,
                "edge_start": 4.0, "edge_end": 0.1, "warmup_steps": 300, "state_all_levels": True,
                "state_weight": 4.0, "control_weight": 1.0, "control_max_bits": 2}


# The robust robot's recipe (RobotConfig overrides; docs/pipeline.md, "A robot that knows what it
# did"): its own previous action as input, and checkpoints selected on 1-bit messages with 30 %
# erased, so it coasts through what an observer leaves out or the channel loses.
ROBUST_ROBOT_RECIPE = {"action_input": True, "select_loss": 0.3}


@dataclass
class Preset:
    vqvae_transitions: int = 50_000
    vqvae_steps: int = 20_000
    vqvae: dict = field(default_factory=lambda: dict(SCENE_RECIPE))  # VQVAEConfig overrides
    robot_steps: dict = field(default_factory=lambda: {"robust": 1_500_000, "paper": 1_000_000, "jpeg": 1_000_000,
                                                       "neural": NEURAL_ROBOT_STEPS,
                                                       "jpeg_dynamic": JPEG_DYNAMIC_ROBOT_STEPS})
    robust_robot: dict = field(default_factory=lambda: dict(ROBUST_ROBOT_RECIPE))  # its RobotConfig overrides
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
    # the VQ observers train with erasures: each episode's probability drawn in this range (train/observer.py)
    observer_loss: tuple = OBSERVER_LOSS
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
    ``needs``: the stages whose outputs it reads (all it reads: on Ray a stage runs in a folder of
    its own with only those). ``groups``: the ``--only`` groups that select it (none: every
    run's). ``shared``: what every group reads (the VQ-VAE, the robust robot, the estimator).
    ``scratch``: its outputs only feed the stages that need it, so it runs only when one of them
    trains. ``cpus``: the Ray CPUs of its task (its torch threads)."""

    name: str
    needs: tuple[str, ...] = ()
    outputs: tuple[Path, ...] = ()
    train: Callable[[], Any] | None = None
    evaluations: tuple[Evaluation, ...] = ()
    groups: tuple[str, ...] = ()
    shared: bool = False
    scratch: bool = False
    cpus: int = 1

    def made(self) -> bool:
        return all(p.is_file() for p in self.outputs)


def _weights(path: Path) -> tuple[Path, ...]:
    return (checkpoint.weights_path(path),)


def _collect(n_transitions: int, test_transitions: int, data_seed: int, upright_share: float, train_bag: Path,
             test_bag: Path) -> None:
    collect.write_bag(collect.collect_training(n_transitions, data_seed, upright_share), train_bag)
    collect.write_bag(collect.collect_random(test_transitions, data_seed + 1000), test_bag)


def _train_vqvae(cfg: vqvae.VQVAEConfig, train_bag: Path, test_bag: Path) -> dict:
    return vqvae.train(cfg, collect.read_bag(train_bag), collect.read_bag(test_bag))


def stage_table(preset_name: str, out_dir: Path, seed: int = 0, threads: int = 2) -> list[Stage]:
    """Every stage of the pipeline in run order (each after the stages it needs; the groups in
    ``STAGE_GROUPS`` order, most important first, so an interrupted run has the headline
    models), with the configs of ``preset_name`` writing into ``out_dir``."""
    pre, quick = PRESETS[preset_name], preset_name == "quick"
    # The shared stages run one after another with ``threads`` torch threads (and Ray CPUs) each;
    # the groups' stages with 1 each, many at once: small-batch RL training gains much more from a
    # second process than from a second thread (bench/parallel_processes.py). These are the
    # thread counts the shipped set was made with (then by ``--workers 2``'s 1-thread lanes).
    t, g = _Table(pre, quick, out_dir, seed, threads), _Table(pre, quick, out_dir, seed, 1)
    stages = [
        *t.shared(),
        *g.observers("C", "C"),
        *g.statics("robust", "statics", adapt=True),
        *g.voi("voi"),
        *g.action("action"),
        *g.observers("B", "B"),
        *g.observers("C", "C-replica", replica=True),
        *g.observers("A", "A-distortion", distortion=True),  # a decode per message, as A
        *g.observers("B", "B-distortion", distortion=True),
        *g.observers("B", "B-estimate", estimate=True),
        *g.jpeg("jpeg"),  # the digital-compression baseline
        *g.observers("A", "A"),  # the slowest: a decode per message for the robot-side image
        g.robot("paper", ("paper",) + (("paper-retrained",) if MAX_BITS in pre.retrained_bits else ())),
        *g.statics("paper", "paper", adapt=False),  # only the static baselines use the paper robot
        *g.neural_codec("neural-codec"),
        *g.jpeg_dynamic("jpeg-dynamic"),
        *g.paper_retrained("paper-retrained"),  # five more robots: the last
    ]
    _check_table(stages)
    return stages


class _Table:
    """The stages of each group for one preset, output folder, seed and thread count."""

    def __init__(self, pre: Preset, quick: bool, out_dir: Path, seed: int, threads: int):
        self.pre, self.out_dir, self.seed, self.threads = pre, out_dir, seed, threads
        self.vq_cfg = vqvae.VQVAEConfig(**{**pre.vqvae, "seed": seed, "n_transitions": pre.vqvae_transitions,
                                           "steps": pre.vqvae_steps, "out": str(self.model(models_registry.VQVAE)),
                                           "threads": threads})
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
        recipe = self.pre.robust_robot if variant == "robust" else {}
        cfg = robot.RobotConfig(variant=variant, seed=self.seed, total_steps=self.pre.robot_steps[variant],
                                paper_bits=paper_bits, vqvae=self.vq, out=str(path),
                                select_episodes=self.pre.select_episodes, threads=self.threads, ppo=self.ppo(),
                                **recipe)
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
                                               vq_cfg.data_seed, vq_cfg.upright_share, *bags),
                  shared=True, scratch=True),
            Stage(models_registry.VQVAE, ("collect",), _weights(Path(self.vq)), partial(_train_vqvae, vq_cfg, *bags),
                  shared=True, cpus=self.threads),
            self.robot("robust", (), shared=True, cpus=self.threads),  # the estimator and every observer work with it
            Stage(models_registry.ESTIMATOR, (models_registry.VQVAE, self.rb_robust.name), _weights(Path(self.est)),
                  partial(estimator.train, self.est_cfg), shared=True, cpus=self.threads),
            Stage(self.reference.name, self.core, _weights(self.reference), partial(estimator.adapt, adapt),
                  groups=("statics", "B-estimate"), shared=True, cpus=self.threads),
        ]

    def adapted(self, sender: str, cfg: EvalConfig, groups: tuple[str, ...], train: bool = True) -> Stage:
        """Level B with the receiver adapted to the sender of ``cfg`` (an observer or a static
        codebook; train/estimator.py: ``adapt``), evaluated again as ``<sender>_adapted`` (no
        PSNR: it does not depend on the estimator). ``train=False``: the adapted estimator is
        another stage's (static 6-bit's is the estimate observers' reference)."""
        path = estimator.adapted_path(cfg.observer, cfg.static_bits, self.out_dir)
        ev = Evaluation(f"{sender}_adapted", replace(cfg, estimator=str(path), psnr=False), adapts=sender,
                        metrics_of=str(path), metrics_keys=ADAPTED_METRICS)
        sender_needs = (*self.core, *([Path(cfg.observer).name] if cfg.observer else []))
        if not train:
            return Stage(ev.name, (*sender_needs, path.name), evaluations=(ev,), groups=groups)
        acfg = estimator.AdaptConfig(observer=cfg.observer, static_bits=cfg.static_bits, init=self.est, vqvae=self.vq,
                                     robot_path=cfg.robot, seed=self.seed + 2000, out=str(path), threads=self.threads,
                                     **self.pre.adapt)
        return Stage(path.name, sender_needs, _weights(path), partial(estimator.adapt, acfg), (ev,), groups)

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
                loss_min=pre.observer_loss[0], loss_max=pre.observer_loss[1], threads=self.threads, ppo=self.ppo())
            eval_cfg = EvalConfig(observer=str(path), robot=str(self.rb_robust), **self.common)
            ev = Evaluation(path.name, eval_cfg, dict(scheme=scheme, level=level, beta=beta, robot="robust"),
                            metrics_of=str(path))
            stages.append(Stage(path.name, (*self.core, *([self.reference.name] if estimate else [])), _weights(path),
                                partial(observer.train, cfg), (ev,), (group,)))
            if level == "B":  # every Level B sender gets its own receiver too, as the static codebooks do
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

    def action(self, group: str) -> list[Stage]:
        """Level C's lower bound (agents/observer.py: ActionObserver): the robust robot's action on
        the 6-bit features sent every step, and only when it changes."""
        stages = []
        for mode, scheme in ACTION_SCHEMES.items():
            name = f"{scheme.replace('-', '_')}_robust"
            cfg = EvalConfig(send_action=mode, robot=str(self.rb_robust), **self.common)
            labels = dict(scheme=scheme, level=None, beta=None, robot="robust")
            stages.append(Stage(name, (models_registry.VQVAE, self.rb_robust.name),
                                evaluations=(Evaluation(name, cfg, labels),), groups=(group,)))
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
                stages.append(replace(self.robot("paper", (group,), bits), evaluations=(ev,),
                                      needs=(models_registry.VQVAE, models_registry.ESTIMATOR)))  # the evaluation's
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


# --- The runner -----------------------------------------------------------------------------


class Runner:
    """The rules of a run over a stage table; ``ray_engine.execute`` runs the stages as Ray
    tasks by them, ``run`` runs them in this process, one at a time in the table's order.

    A stage trains when it is selected (``only``: one of its groups; shared and group-less stages
    always), it has not been made yet or the run is not a ``resume``, the run trains
    (``no_train`` and ``assemble_only`` train nothing), and the outputs of the stages it needs
    exist (else it is skipped). Its evaluations run once its inputs and outputs exist, or come
    from the cache with ``resume``; ``assemble_only`` runs none and only collects the cached ones."""

    def __init__(self, stages: Sequence[Stage], out_dir: Path, results_file: Path, preset_name: str, seed: int,
                 console: Console, only: Sequence[str] | None = None, resume: bool = False, no_train: bool = False,
                 assemble_only: bool = False):
        self.stages = list(stages)
        self.by_name = {s.name: s for s in self.stages}
        self.selected = [s for s in self.stages if not only or not s.groups or set(s.groups) & set(only)]
        self.out_dir, self.results_file, self.preset_name, self.seed = out_dir, results_file, preset_name, seed
        self.console = console
        self.assemble_only = assemble_only
        self.no_train = no_train or assemble_only
        self.resume = resume or self.no_train
        self.eval_dir = out_dir / "eval"
        self.times: dict[str, float] = {}
        self.extra: dict[str, Any] = {}  # more keys of the results file (the Ray run's record)
        self.skipped: dict[str, str] = {}  # stages not trained for want of inputs: what they need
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
        if self.resume and stage.made():
            return False
        if stage.scratch:
            return any(self._trains(s) for s in self.selected if stage.name in s.needs)
        return True

    def _inputs_made(self, stage: Stage) -> bool:
        return all(self.by_name[n].made() for n in stage.needs)

    def plan(self, stage: Stage) -> tuple[bool, list[Evaluation]]:
        """What ``stage`` does now that the stages it needs are done: whether it trains, and the
        evaluations to run (the cached ones it re-uses are recorded here)."""
        trains = self._trains(stage)
        if trains and not self._inputs_made(stage):
            missing = [n for n in stage.needs if not self.by_name[n].made()]
            self.skipped[stage.name] = f"needs {', '.join(missing)}"
            self.console.print(f"{stage.name}: not trained, it needs {', '.join(missing)}")
            return False, []
        if not stage.evaluations or not (trains or stage.made()) or not self._inputs_made(stage):
            return trains, []
        evaluations = []
        for ev in stage.evaluations:
            cache = self.eval_dir / f"{ev.name}.json"
            if self.resume and cache.is_file():
                self.record(ev, json.loads(cache.read_text()))
            elif not self.assemble_only:
                evaluations.append(ev)
        return trains, evaluations

    # -- running in this process

    def run(self, stages: Sequence[Stage]) -> None:
        finished: set[str] = set()
        while ready := self.ready(stages, finished):
            stage = ready[0]
            self.run_stage(stage)
            finished.add(stage.name)

    def run_stage(self, stage: Stage) -> None:
        trains, evaluations = self.plan(stage)
        if trains:
            t = self._rule(stage.name)
            assert stage.train is not None
            stage.train()
            self.times[stage.name] = time.perf_counter() - t
        for ev in evaluations:
            t = self._rule(f"eval {ev.name}")
            r = ev.run()
            self.times[f"eval_{ev.name}"] = time.perf_counter() - t
            self.record(ev, r, new=True)
        if stage.evaluations and (trains or evaluations or stage.made()):
            self.write_results()

    def _rule(self, title: str) -> float:
        self.console.rule(f"[bold]{title}")
        return time.perf_counter()

    def record(self, ev: Evaluation, r: dict, new: bool = False) -> None:
        """An evaluation's row: kept for the results file, cached in eval/NAME.json when ``new``
        (a resumed run re-uses it), and its figures in the checkpoints that keep them."""
        if new:
            self.eval_dir.mkdir(parents=True, exist_ok=True)
            (self.eval_dir / f"{ev.name}.json").write_text(json.dumps(r, indent=2, default=float) + "\n")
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
                   **self.extra,
                   "train_seconds_by_model": trained, "eval_seconds_by_name": evals,
                   # every stage's own time, whichever run made it (a resumed run's stage_seconds has only its own)
                   "trained_and_evaluated_seconds": sum(done),
                   "vqvae": checkpoint.load_meta(vq).get("metrics", {}) if checkpoint.exists(vq) else {},
                   "results": [self._row(ev) for ev in self.evaluations.values()
                               if ev.name in self.got and not ev.adapts]}
        self.results_file.parent.mkdir(parents=True, exist_ok=True)
        self.results_file.write_text(json.dumps(summary, indent=2, default=float) + "\n")
        return summary


def run_groups(only: Sequence[str] | None, baselines: bool, trains: bool) -> list[str] | None:
    """The stage groups a ``dfc pipeline`` run selects (None: every one): ``only`` if given, else
    ``TARGET_GROUPS``; with ``baselines`` also ``BASELINE_GROUPS``. A run that trains nothing
    (``--no-train``, ``--assemble-only``) takes every group unless ``only`` narrows it: it makes
    or collects the evaluations of whatever is already trained."""
    if only:
        groups = stage_groups(only)
        return [g for g in STAGE_GROUPS if g in groups or (baselines and g in BASELINE_GROUPS)]
    if baselines or not trains:
        return None
    return list(TARGET_GROUPS)


def stage_groups(names: Sequence[str]) -> list[str]:
    """``names`` (empty ones dropped) if each is one of ``STAGE_GROUPS``, else a ValueError."""
    groups = [g for g in names if g]
    unknown = sorted(set(groups) - set(STAGE_GROUPS))
    if unknown:
        raise ValueError(f"unknown stage group(s) {unknown}; known: {', '.join(STAGE_GROUPS)}")
    return groups


@dataclass(frozen=True)
class TableSpec:
    """``stage_table`` of a preset, seed and thread count, for any output folder: what a Ray
    task builds again in its scratch folder to find its stage."""

    preset_name: str
    seed: int = 0
    threads: int = 2

    def __call__(self, out_dir: Path) -> list[Stage]:
        return stage_table(self.preset_name, out_dir, self.seed, self.threads)


def _earlier_record(preset_name: str, files: Sequence[Path]) -> dict:
    """The first of ``files`` that records a run of ``preset_name`` (this run's results file from
    an earlier try, else the shipped set's record), or {}: its stage times give the live table's
    ETA and the engine's submission order (none: no ETA, table order)."""
    for f in files:
        try:
            earlier = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(earlier, dict) and earlier.get("preset") == preset_name:
            return earlier
    return {}


def run(preset_name: str, out_dir: Path, results_file: Path, seed: int = 0, console: Console | None = None,
        resume: bool = False, assemble_only: bool = False, no_train: bool = False,
        only: Sequence[str] | None = None, threads: int = 2, cpus: int | None = None,
        address: str | None = None) -> dict:
    """Run the stage table (``stage_table``) on Ray (``ray_engine``): a local instance of
    ``cpus`` CPUs (default: all), or the cluster at ``address`` (or ``RAY_ADDRESS``). Every stage
    is a task that starts once the stages it needs are done; ``resume`` skips a stage whose
    checkpoint already exists and re-uses cached evaluations (a long run survives an
    interruption); ``no_train`` trains nothing and evaluates what is trained and not yet
    evaluated (the baselines included); ``assemble_only`` trains and evaluates nothing: it writes
    the results file from the evaluations already made (without starting Ray). ``only``: just
    these of ``STAGE_GROUPS`` (the stages after the estimator). ``threads``: torch threads (and
    Ray CPUs) of the shared stages (``stage_table``); the other stages take 1."""
    from dfc_ros.train import ray_engine

    only = stage_groups(only) if only else None
    console = console or Console()
    out_dir.mkdir(parents=True, exist_ok=True)
    spec = TableSpec(preset_name, seed, threads)
    runner = Runner(spec(out_dir), out_dir, results_file, preset_name, seed, console, only, resume, no_train,
                    assemble_only)
    t = time.perf_counter()
    if assemble_only:
        runner.run(runner.selected)
    else:
        expected = ray_engine.recorded_seconds(runner.selected,
                                               _earlier_record(preset_name, (results_file, RESULTS_FILE)))
        address = ray_engine.connect(address, cpus or os.cpu_count())
        try:
            nodes = ray_engine.execute(runner, spec, console, expected=expected)
        finally:
            ray_engine.shutdown()
        runner.extra = {"wall_seconds": time.perf_counter() - t, "ray": {"address": address, "stage_nodes": nodes}}
    summary = runner.write_results()
    for name, secs in runner.times.items():
        console.print(f"{name:>24s}  {secs:8.1f} s")
    return summary
