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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Sequence

from rich.console import Console

from dfc_ros import checkpoint
from dfc_ros.codec import jpeg
from dfc_ros.codec.vqvae import MAX_BITS
from dfc_ros.eval.evaluate import EvalConfig, evaluate
from dfc_ros.eval.image_codecs import ImageEvalConfig, evaluate_image_codec
from dfc_ros.train import collect, estimator, neural_codec, observer, robot, vqvae
from dfc_ros.train.ppo import PPOConfig

REPO_ROOT = Path(__file__).resolve().parents[2]
RESULTS_FILE = REPO_ROOT / "results" / "eval.json"

# The paper's five betas per level where our reward scales match theirs; see README.
# B 0.0003 (session 6), 0.0006 (session 7): tries at the Level B target (MSE at <= 3 bits no
# worse than static 6-bit).
# Level B's with the estimator that knows the robot's actions (agents/estimator.py), whose
# errors are ~7x smaller: beta 0.001 and 0.0006 both sent 3 bits every step, 0.0003 4.3 bits,
# 0.0001 5.3 bits (session 12, shipped VQ-VAE and robot).
BETAS = {"C": [0.15, 0.1, 0.05, 0.01], "A": [2.0, 1.0, 0.3], "B": [0.01, 0.003, 0.001, 0.0003, 0.0001]}
# Observers that also run a robot replica (agents/observer.py, ours): Level C only.
REPLICA_BETAS = {"C": [0.1, 0.05]}
# Observers with distortion inputs, warm-started on distortion_choice (agents/observer.py, ours),
# whose cost per bit in latent dB is beta x the level's scale: Level A's reward is in dB already;
# Level B's MSE differences between messages are ~1/600 of the latent dB ones. With the shipped
# robot, Level B's PPO phase made its policy worse by its own objective in both tries, so
# checkpoint selection kept the warm start and lambda set the rate, steeply (lambda 0.6 -> 2.49
# bits, 0.5 -> 3.25): hence two betas near the 3-bit target. With another robot the same lambdas
# gave ~1.6 bits: the rule's own rate was the same (2.79 bits at lambda 0.6), that robot's PPO
# phase moved to fewer bits (results/distortion_and_actions.json). Their receiver is the
# general estimator only (no adapted one; adapting would lower its MSE too: with the second
# robot 0.00246 -> 0.00178, static 6-bit's 0.00163 -> 0.00060).
DISTORTION_BETAS = {"A": [2.0, 1.0, 0.3], "B": [0.003, 0.001, 0.0009]}
DISTORTION_LAMBDA_SCALE = {"A": 1.0, "B": 600.0}
# Level B observers with estimate inputs (agents/observer.py: EstimateCopy, ours), warm-started
# on estimate_choice with lambda = beta under the robot replica's VoI constraint (threshold
# below); their reference estimate is the general estimator adapted to 6-bit messages, made
# right after the estimator. The rule alone on a clean run's models (100 episodes, threshold
# 0.3; results/level_b_estimate.json): lambda 1e-3 -> 1.05 bits/feature, 3e-4 -> 1.49, 1e-4 ->
# 2.20 (state MSE 0.00075 against static 6-bit's 0.00161), 3e-5 -> 3.15, all 500 steps; with no
# constraint it let the pole fall (219 steps at 1e-4, 20 episodes).
ESTIMATE_BETAS = {"B": [0.001, 0.0003, 0.0001, 0.00003]}
ESTIMATE_THRESHOLD = 0.3
# Neural-codec baseline: rate-distortion weights of the codecs, and the fine-tuning steps of
# the robot on their reconstructions (from robot_jpeg; a neural decode is ~20 ms a frame here).
NEURAL_LAMBDAS = (0.00025, 0.001, 0.004)  # ascending: the last is the zero-shot check's
NEURAL_ROBOT_STEPS = 40_000
# What ``run(only=...)`` can select, in run order (the stages after the estimator).
STAGE_GROUPS = ("C", "statics", "voi", "B", "C-replica", "A-distortion", "B-distortion", "B-estimate", "jpeg", "A", "paper",
                "neural-codec", "jpeg-dynamic", "paper-retrained")
# The value-of-information baseline's one knob (agents/observer.py: VoIObserver), largest first.
VOI_THRESHOLDS = [0.5, 0.3, 0.2, 0.1, 0.03]
# Dynamic JPEG (beyond the paper): robot_jpeg fine-tuned on per-step palette settings and skips,
# then one observer per cost per byte. A frame is ~400-900 bytes, so these betas charge a
# message ~0.4-2.8 reward, about what the VQ observers' betas charge a 1..6-byte message.
# A first run (200k robot steps, observers with discount 0.98, betas 0.003 / 0.001 / 0.0003)
# gave a robot that lasted 278 steps under heavy skipping, and observers that either sent the
# 418-byte setting every step or skipped 84 % and fell (121 steps): see README.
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
        vqvae_transitions=600, vqvae_steps=8, robot_steps={"robust": 2 * 8 * 32, "paper": 2 * 8 * 32, "jpeg": 8 * 32, "neural": 8 * 32,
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
# another (the groups made whole in the shipped set's run, results/pipeline_core_shipped.json,
# from its lanes, the others from the 3abf350 run's, results/pipeline_core.json; A-distortion
# estimated): only to order ``group_order``.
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
    run once the running ones are done (its log says why); no new group starts after a failure. ``resume``: the groups skip what is made too."""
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


def _done(path: Path, resume: bool) -> bool:
    return resume and checkpoint.exists(path)


def run(preset_name: str, out_dir: Path, results_file: Path, seed: int = 0, console: Console | None = None,
        resume: bool = False, assemble_only: bool = False, no_train: bool = False,
        only: Sequence[str] | None = None, threads: int = 2, workers: int = 1, lane: bool = False) -> dict:
    """Run every stage; with ``resume`` a stage whose checkpoint already exists is skipped
    (long runs survive an interrupted session). ``no_train`` trains nothing and evaluates
    what is trained and not yet evaluated (the baselines included). ``assemble_only`` trains
    and evaluates nothing: it writes the results file from the evaluations already made.
    ``only``: just these of ``STAGE_GROUPS`` (the stages after the estimator); runs on disjoint
    groups can be separate processes, and ``assemble_only`` then writes the results of all.
    ``threads``: torch threads of every stage. ``workers`` > 1: after the estimator, the stage
    groups run in that many processes at once (``_run_groups``: one process per group, the
    longest first; ``threads // workers`` threads each, logs in ``OUT/lanes/``), then their
    results are assembled: small-batch RL training gains
    much more from a second process than from a second thread (``bench/parallel_processes.py``).
    ``lane``: this process is such a lane (the stages before the groups are done)."""
    unknown = set(only or ()) - set(STAGE_GROUPS)
    if unknown:
        raise ValueError(f"unknown pipeline stage group(s) {sorted(unknown)}; known: {', '.join(STAGE_GROUPS)}")
    resume = resume or assemble_only or no_train
    console = console or Console()
    pre = PRESETS[preset_name]
    quick = preset_name == "quick"
    out_dir.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    lane_times: dict[str, float] = {}  # wall seconds of each stage group's process (``workers`` > 1)
    worker_times: dict[str, float] = {}  # and of each worker, its groups back to back

    def stage(name: str):
        console.rule(f"[bold]{name}")
        return time.perf_counter()

    vq_cfg = vqvae.VQVAEConfig(seed=seed, n_transitions=pre.vqvae_transitions, steps=pre.vqvae_steps,
                               out=str(out_dir / "vqvae"), threads=threads)
    if quick:
        vq_cfg.warmup_steps, vq_cfg.batch_size, vq_cfg.kmeans_samples, vq_cfg.kmeans_iters = 3, 8, 200, 3
        vq_cfg.test_transitions = 100
    shared_done = resume or lane  # a lane's parent made the stages up to the estimator
    if _done(Path(vq_cfg.out), shared_done):
        vq_metrics = checkpoint.load_meta(Path(vq_cfg.out)).get("metrics", {})
    else:
        t = stage("collect")
        bag_dir = out_dir / "bags"
        train_bag, test_bag = bag_dir / "vqvae_train.mcap", bag_dir / "vqvae_test.mcap"
        collect.write_bag(collect.collect_random(pre.vqvae_transitions, vq_cfg.data_seed), train_bag)
        collect.write_bag(collect.collect_random(vq_cfg.test_transitions, vq_cfg.data_seed + 1000), test_bag)
        times["collect"] = time.perf_counter() - t
        t = stage("vqvae")
        vq_metrics = vqvae.train(vq_cfg, collect.read_bag(train_bag), collect.read_bag(test_bag))
        times["vqvae"] = time.perf_counter() - t

    def train_robot(variant: str, paper_bits: int = MAX_BITS, shared: bool = False) -> Path:
        path = out_dir / robot.default_path(variant, paper_bits).name
        if _done(path, shared_done if shared else resume) or assemble_only or no_train:
            return path
        t = stage(path.name)
        robot.train(robot.RobotConfig(variant=variant, seed=seed, total_steps=pre.robot_steps[variant],
                                      paper_bits=paper_bits, vqvae=vq_cfg.out, out=str(path),
                                      select_episodes=pre.select_episodes, threads=threads,
                                      ppo=PPOConfig(**vars(pre.ppo))))
        times[path.name] = time.perf_counter() - t
        return path

    train_robot("robust", shared=True)  # the estimator and every observer work with it

    est_cfg = estimator.EstimatorConfig(seed=seed, chunks=pre.estimator_chunks, epochs=pre.estimator_epochs,
                                        vqvae=vq_cfg.out, robot_path=str(out_dir / "robot_robust"),
                                        out=str(out_dir / "estimator"), threads=threads)
    if quick:
        est_cfg.num_envs, est_cfg.chunk_steps, est_cfg.test_chunks = 4, 16, 1
    if not _done(Path(est_cfg.out), shared_done) and not assemble_only and not no_train:
        t = stage("estimator")
        estimator.train(est_cfg)
        times["estimator"] = time.perf_counter() - t

    # The estimate observers' reference: the general estimator adapted to 6-bit messages, which
    # is also static 6-bit's adapted receiver (the statics group re-uses it).
    reference = estimator.adapted_path(static_bits=MAX_BITS, models_dir=out_dir)
    reference_made = False
    if (not only or "B-estimate" in only) and not _done(reference, shared_done) and not assemble_only and not no_train:
        t = stage(reference.name)
        estimator.adapt(estimator.AdaptConfig(static_bits=MAX_BITS, init=est_cfg.out, vqvae=vq_cfg.out,
                                              robot_path=str(out_dir / "robot_robust"), seed=seed + 2000,
                                              out=str(reference), threads=threads, **pre.adapt))
        times[reference.name] = time.perf_counter() - t
        reference_made = True

    common = dict(episodes=pre.eval_episodes, vqvae=vq_cfg.out, estimator=est_cfg.out, threads=threads)
    eval_dir = out_dir / "eval"
    results: list[dict] = []

    def cached_eval(name: str, cfg: EvalConfig | ImageEvalConfig, **labels) -> dict | None:
        """Evaluate once (cached in eval/NAME.json, so a resumed run re-uses it); None when
        assembling and it was never made."""
        cache = eval_dir / f"{name}.json"
        if resume and cache.is_file():
            return json.loads(cache.read_text())
        if assemble_only:
            return None
        t = stage(f"eval {name}")
        r = {**labels, **(evaluate_image_codec(cfg) if isinstance(cfg, ImageEvalConfig) else evaluate(cfg))}
        eval_dir.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(r, indent=2, default=float) + "\n")
        times[f"eval_{name}"] = time.perf_counter() - t
        return r

    def evaluated(name: str, cfg: EvalConfig | ImageEvalConfig, **labels) -> dict:
        """A results row: the model's evaluation (``cached_eval``) with its labels."""
        r = cached_eval(name, cfg, **labels)
        if r is None:
            return {}
        results.append(r)
        write_results()
        return r

    def write_results() -> dict:
        # Per-model training time from the checkpoints, so a resumed run still reports every stage.
        trained = {str(p.name).removesuffix(".safetensors"): checkpoint.load_meta(p).get("metrics", {}).get("train_seconds")
                   for p in sorted(out_dir.glob("*.safetensors"))}
        evals = {p.stem: json.loads(p.read_text()).get("eval_seconds") for p in sorted(eval_dir.glob("*.json"))}
        done = [v for v in (*trained.values(), *evals.values()) if v is not None]
        summary = {"preset": preset_name, "seed": seed, "stage_seconds": {**times, "total": sum(times.values())},
                   "lane_seconds": lane_times, "worker_seconds": worker_times,
                   "train_seconds_by_model": trained, "eval_seconds_by_name": evals,
                   # every stage's own time, whichever run made it (a resumed run's stage_seconds has only its own)
                   "trained_and_evaluated_seconds": sum(done), "vqvae": vq_metrics, "results": results}
        results_file.parent.mkdir(parents=True, exist_ok=True)
        results_file.write_text(json.dumps(summary, indent=2, default=float) + "\n")
        return summary

    def with_adapted_estimator(name: str, row: dict, cfg: EvalConfig) -> None:
        """Level B with the receiver adapted to this sender (train/estimator.py: ``adapt``): the
        general estimator fine-tuned on the traffic of ``cfg``'s observer or static codebook, then
        the evaluation ``name`` again as ``<name>_adapted`` (no PSNR: it does not depend on the
        estimator); its MSE joins ``row`` as ``state_mse_adapted``."""
        if not row:
            return
        path = estimator.adapted_path(cfg.observer, cfg.static_bits, out_dir)
        made_before = path == reference and (reference_made or (lane and checkpoint.exists(path)))
        if not (made_before or _done(path, resume)):
            if assemble_only or no_train:
                return
            t = stage(path.name)
            estimator.adapt(estimator.AdaptConfig(observer=cfg.observer, static_bits=cfg.static_bits,
                                                  init=est_cfg.out, vqvae=vq_cfg.out, robot_path=cfg.robot,
                                                  seed=seed + 2000, out=str(path), threads=threads, **pre.adapt))
            times[path.name] = time.perf_counter() - t
        r = cached_eval(f"{name}_adapted", replace(cfg, estimator=str(path), psnr=False))
        if r is None:
            return
        row.update(state_mse_adapted=r["state_mse"], estimator_adapted=str(path))
        checkpoint.update_metrics(path, {"state_mse": r["state_mse"], "avg_bits_per_feature": r["avg_bits_per_feature"],
                                         "episodes": r["episodes"], "seed": r["seed"]})
        write_results()

    def observers_of(level: str, replica: bool = False, distortion: bool = False, estimate: bool = False) -> None:
        """``estimate``: the estimate observers (with a replica for the rule's VoI constraint)."""
        betas = (pre.estimate_betas if estimate else pre.replica_betas if replica else pre.distortion_betas if distortion
                 else pre.betas)
        imitate_steps = (pre.estimate_imitate_steps if estimate else pre.replica_imitate_steps if replica
                         else pre.distortion_imitate_steps if distortion else 0)
        replica = replica or estimate
        for beta in betas.get(level, []):
            path = out_dir / observer.default_path(level, beta, "robust", replica, distortion, estimate).name
            if (assemble_only or no_train) and not _done(path, resume):
                continue
            if not _done(path, resume):
                t = stage(f"observer {path.name}")
                observer.train(observer.ObserverConfig(
                    level=level, beta=beta, replica=replica, distortion=distortion, estimate=estimate,
                    imitate_steps=imitate_steps,
                    imitate_lambda=beta * DISTORTION_LAMBDA_SCALE[level] if distortion else 0.0,
                    **({"imitate_threshold": ESTIMATE_THRESHOLD} if estimate else {}),
                    gamma=pre.replica_gamma if replica and not estimate else 0.0, seed=seed,
                    total_steps=pre.observer_steps, vqvae=vq_cfg.out, robot_path=str(out_dir / "robot_robust"),
                    estimator=est_cfg.out, reference_estimator=str(reference), out=str(path),
                    select_episodes=pre.select_episodes, threads=threads, ppo=PPOConfig(**vars(pre.ppo))))
                times[path.name] = time.perf_counter() - t
            cfg = EvalConfig(observer=str(path), robot=str(out_dir / "robot_robust"), **common)
            scheme = ("dynamic-B-estimate" if estimate else
                      f"dynamic-{level}{'-replica' if replica else ''}{'-distortion' if distortion else ''}")
            r = evaluated(path.name, cfg, scheme=scheme, level=level, beta=beta, robot="robust")
            if level == "B" and not replica and not distortion:
                with_adapted_estimator(path.name, r, cfg)
            if r:
                checkpoint.update_metrics(path, {k: r[k] for k in r if k != "config"})

    def statics(variant: str) -> None:
        if not checkpoint.exists(out_dir / f"robot_{variant}"):  # assemble-only before it was trained
            return
        for bits in range(6, 0, -1):  # the paper's 6-bit baseline first
            cfg = EvalConfig(static_bits=bits, robot=str(out_dir / f"robot_{variant}"), **common)
            name = f"static{bits}_{variant}"
            r = evaluated(name, cfg, scheme="static", level=None, beta=None, robot=variant, bits=bits)
            if variant == "robust":  # the robot the estimator reads the messages of
                with_adapted_estimator(name, r, cfg)

    def voi(variant: str) -> None:
        for th in pre.voi_thresholds:
            evaluated(f"voi{th:g}_{variant}",
                      EvalConfig(voi_threshold=th, robot=str(out_dir / f"robot_{variant}"), **common),
                      scheme="voi", level=None, beta=None, robot=variant, threshold=th)

    def jpeg_baseline() -> None:
        if not checkpoint.exists(out_dir / "robot_jpeg"):
            return
        for st in pre.jpeg_grid:
            evaluated(st.name, ImageEvalConfig(st.scale, st.quality, st.gray_levels, episodes=pre.jpeg_episodes,
                                              robot=str(out_dir / "robot_jpeg"), vqvae=vq_cfg.out, threads=threads),
                      scheme="jpeg", level=None, beta=None, robot="jpeg")

    def neural_codec_baseline() -> None:
        codecs = [(lm, out_dir / neural_codec.default_path(lm).name) for lm in pre.neural_lambdas]
        for lm, path in codecs:
            if _done(path, resume) or assemble_only or no_train:
                continue
            t = stage(f"neural codec lambda={lm:g}")
            neural_codec.train(neural_codec.NeuralCodecConfig(**{"lmbda": lm, "seed": seed, "out": str(path),
                                                                 "threads": threads, **pre.neural_codec}))
            times[path.name] = time.perf_counter() - t
        rb_jpeg, rb_neural = out_dir / "robot_jpeg", out_dir / "robot_neural"
        trained = [str(p) for _, p in codecs if checkpoint.exists(p)]
        if trained and checkpoint.exists(rb_jpeg) and not (_done(rb_neural, resume) or assemble_only or no_train):
            t = stage("robot neural (robot_jpeg fine-tuned on the neural codecs)")
            robot.train(robot.RobotConfig(variant="jpeg", seed=seed, total_steps=pre.robot_steps["neural"],
                                          vqvae=vq_cfg.out, init=str(rb_jpeg), neural_codecs=",".join(trained),
                                          out=str(rb_neural), threads=threads,
                                          ppo=PPOConfig(**{**vars(pre.ppo), "lr": 0.3 * pre.ppo.lr})))
            times["robot_neural"] = time.perf_counter() - t
        # The robot trained on its reconstructions at every lambda; the JPEG one as it is (what
        # the fine-tuning buys) at the largest lambda only: a neural decode is ~20 ms a frame.
        for rb, variant, which in ((rb_neural, "neural", codecs), (rb_jpeg, "jpeg", codecs[-1:])):
            for lm, path in which:
                if checkpoint.exists(rb) and checkpoint.exists(path):
                    evaluated(f"neural_{path.name}_robot_{variant}",
                              ImageEvalConfig(neural_codec=str(path), episodes=pre.neural_episodes, robot=str(rb),
                                              vqvae=vq_cfg.out, threads=threads),
                              scheme="neural-codec", level=None, beta=None, robot=variant, lmbda=lm)

    def jpeg_dynamic() -> None:
        """The observer RL over JPEG settings and silence (the paper's "any codec with a quality
        knob" claim): its robot, the palette's static points with that robot, the observers."""
        rb_jpeg, rb = out_dir / "robot_jpeg", out_dir / "robot_jpeg_dynamic"
        if checkpoint.exists(rb_jpeg) and not (_done(rb, resume) or assemble_only or no_train):
            t = stage("robot jpeg_dynamic (robot_jpeg fine-tuned on per-step settings and skips)")
            robot.train(robot.RobotConfig(variant="jpeg", image_schedule="step", seed=seed, init=str(rb_jpeg),
                                          total_steps=pre.robot_steps["jpeg_dynamic"], vqvae=vq_cfg.out, out=str(rb),
                                          threads=threads,
                                          ppo=PPOConfig(**{**vars(pre.ppo), "lr": 0.3 * pre.ppo.lr})))
            times[rb.name] = time.perf_counter() - t
        if not checkpoint.exists(rb):
            return
        image = dict(episodes=pre.jpeg_episodes, robot=str(rb), vqvae=vq_cfg.out, estimator="", threads=threads)
        for level, st in enumerate(jpeg.DYNAMIC_PALETTE, start=1):
            evaluated(f"{st.name}_robot_jpeg_dynamic", EvalConfig(static_bits=level, **image),
                      scheme="jpeg", level=None, beta=None, robot="jpeg_dynamic", setting=st.name)
        for beta in pre.jpeg_dynamic_betas:
            path = out_dir / observer.default_path("C", beta, "jpeg_dynamic").name
            if (assemble_only or no_train) and not _done(path, resume):
                continue
            if not _done(path, resume):
                t = stage(f"observer {path.name}")
                observer.train(observer.ObserverConfig(
                    level="C", beta=beta, robot="jpeg_dynamic", seed=seed, total_steps=pre.jpeg_dynamic_observer_steps,
                    gamma=JPEG_DYNAMIC_GAMMA, vqvae=vq_cfg.out, robot_path=str(rb), out=str(path),
                    select_episodes=pre.select_episodes, threads=threads, ppo=PPOConfig(**vars(pre.ppo))))
                times[path.name] = time.perf_counter() - t
            r = evaluated(path.name, EvalConfig(observer=str(path), **image),
                          scheme="dynamic-jpeg", level="C", beta=beta, robot="jpeg_dynamic")
            if r:
                checkpoint.update_metrics(path, {k: r[k] for k in r if k != "config"})

    def statics_retrained() -> None:
        """The paper's other static baseline: each codebook with a paper robot trained on it."""
        for bits in pre.retrained_bits:
            path = train_robot("paper", bits)
            if checkpoint.exists(path):
                evaluated(f"static{bits}_{path.name.removeprefix('robot_')}_retrained",
                          EvalConfig(static_bits=bits, robot=str(path), **common),
                          scheme="static", level=None, beta=None, robot="paper-retrained", bits=bits)

    # Most important first, so an interrupted run has shipped the headline models.
    groups = {
        "C": lambda: observers_of("C"),
        "statics": lambda: statics("robust"),
        "voi": lambda: voi("robust"),
        "B": lambda: observers_of("B"),
        "C-replica": lambda: observers_of("C", replica=True),
        "A-distortion": lambda: observers_of("A", distortion=True),  # a decode per message, as A
        "B-distortion": lambda: observers_of("B", distortion=True),
        "B-estimate": lambda: observers_of("B", estimate=True),
        "jpeg": lambda: (train_robot("jpeg"), jpeg_baseline()),  # the digital-compression baseline
        "A": lambda: observers_of("A"),  # the slowest: a decode per message for the robot-side image
        "paper": lambda: (train_robot("paper"), statics("paper")),  # only the static baselines use it
        "neural-codec": neural_codec_baseline,
        "jpeg-dynamic": jpeg_dynamic,
        "paper-retrained": statics_retrained,  # five more robots: the last
    }
    assert tuple(groups) == STAGE_GROUPS
    selected = [name for name in groups if not only or name in only]
    if workers > 1 and not assemble_only:
        t = stage(f"stage groups in {workers} processes")
        lane_times, worker_times = _run_groups(preset_name, out_dir, seed, selected, workers,
                                               max(1, threads // workers), no_train, console, resume)
        times["lanes"] = time.perf_counter() - t
        resume = assemble_only = True  # the lanes trained and evaluated them: now collect their evaluations
    for name in selected:
        groups[name]()
    summary = write_results()
    for name, secs in times.items():
        console.print(f"{name:>24s}  {secs:8.1f} s")
    return summary
