"""``dfc run``, ``dfc replay``, ``dfc replay-robot``, ``dfc bag info``, ``dfc bag video``, ``dfc bag recover``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from dfc_ros.nodes.launch import DEFAULT_EXECUTOR, Level, Mode, RobotVariant

console = Console()
bag_app = typer.Typer(help="Inspect recorded MCAP bags.", no_args_is_help=True)


def _fail(message: str, code: int = 2) -> typer.Exit:
    """Print one line on stderr; the caller raises the returned Exit."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


# RunConfig field -> the `dfc run` option that sets it (its errors name the field).
RUN_FLAGS: dict[str, str] = {
    "episodes": "--episodes", "level": "--level", "beta": "--beta", "robot": "--robot", "mode": "--mode",
    "static_bits": "--static", "domain_id": "--domain-id", "parallel_episodes": "--parallel",
    "channel": "--channel-*", "executor": "--executor", "key_file": "--key-file",
    "live_host": "--live-host", "live_port": "--live-port", "live_wait_clients": "--live-wait",
}


def run_cmd(
    episodes: Annotated[int, typer.Option(help="episodes to run")] = 1,
    level: Annotated[Level, typer.Option(help="observer level")] = Level.C,
    beta: Annotated[float, typer.Option(help="observer cost per bit (picks the shipped observer)")] = 0.1,
    robot: Annotated[RobotVariant, typer.Option(help="robot variant")] = RobotVariant.robust,
    static: Annotated[int | None, typer.Option(
        help="static codebook 0..6 every step instead of the observer policy")] = None,
    mode: Annotated[Mode, typer.Option(help="lockstep, or realtime (50 Hz)")] = Mode.lockstep,
    bag: Annotated[Path | None, typer.Option(help="MCAP output (default bags/run-<timestamp>.mcap)")] = None,
    no_bag: Annotated[bool, typer.Option("--no-bag", help="do not record")] = False,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the summary as JSON here")] = None,
    seed: Annotated[int, typer.Option(help="episode e is reset with seed + e")] = 0,
    domain_id: Annotated[int | None, typer.Option(help="ROS_DOMAIN_ID 0..101 (default: environment, else 0)")] = None,
    vqvae_path: Annotated[Path | None, typer.Option(help="VQ-VAE checkpoint (default: shipped)")] = None,
    robot_path: Annotated[Path | None, typer.Option(help="robot checkpoint (default: shipped of --robot)")] = None,
    observer_path: Annotated[Path | None, typer.Option(
        help="observer checkpoint (default: shipped of level/beta/robot)")] = None,
    replica: Annotated[bool, typer.Option(
        help="the shipped observer of level/beta/robot trained with a robot replica (ours; Level C, beta 0.1 and "
             "0.05)")] = False,
    distortion: Annotated[bool, typer.Option(
        help="the observer of level/beta/robot trained with distortion inputs (ours; Level A)")] = False,
    timeout: Annotated[float | None, typer.Option(help="fail if the run takes longer (s)")] = None,
    channel_loss: Annotated[float, typer.Option(help="channel relay: erasure probability per message, 0..1")] = 0.0,
    channel_delay_ms: Annotated[float, typer.Option(help="channel relay: one-way delay (ms)")] = 0.0,
    channel_jitter_ms: Annotated[float, typer.Option(help="channel relay: extra uniform delay 0..J ms")] = 0.0,
    channel_seed: Annotated[int, typer.Option(
        help="channel relay: seed of its erasure pattern (one draw per episode and step, as dfc eval --loss's) "
             "and jitter")] = 0,
    parallel: Annotated[int | None, typer.Option(
        help="lockstep: episodes in flight at once (same episodes, higher throughput; default 3, at most "
             "--episodes)")] = None,
    executor: Annotated[str, typer.Option(
        help="rclpy executor of the node processes: events | single")] = DEFAULT_EXECUTOR,
    action_timeout: Annotated[float | None, typer.Option(
        help="lockstep: an unanswered step ends its episode as interrupted after this many s (0 = wait "
             "forever)")] = None,
    key_file: Annotated[Path | None, typer.Option(
        help="run key to share (e.g. across hosts; created, mode 0600, if missing); default: a fresh one per "
             "run")] = None,
    no_auth: Annotated[bool, typer.Option(
        "--no-auth", help="send messages without tags and accept any (comparison runs; docs/reliability.md)")] = False,
    images: Annotated[bool, typer.Option(
        "--images", help="a viewer node publishes (and the bag records) /dfc/camera and /dfc/reconstruction as "
                         "sensor_msgs/Image (docs/system.md#images)")] = False,
    live: Annotated[bool, typer.Option(
        "--live", help="serve the topics over the Foxglove WebSocket protocol while it runs (docs/system.md#live-view)"
    )] = False,
    live_host: Annotated[str, typer.Option(help="--live: address to bind (loopback only)")] = "127.0.0.1",
    live_port: Annotated[int, typer.Option(help="--live: TCP port")] = 8765,
    live_wait: Annotated[int, typer.Option(
        help="--live: start the run once this many WebSocket clients have subscribed")] = 0,
):
    """Start sim, observer, robot and recorder as separate processes, run N episodes, report.

    Any --channel-* option puts a channel relay process between observer and robot. Every
    message carries an HMAC tag of a per-run key; messages without it are rejected."""
    from dfc_ros.checkpoint import CheckpointError
    from dfc_ros.nodes.launch import RunConfig, RunError, run_system

    if replica or distortion:
        flag = "--replica" if replica else "--distortion"
        if observer_path is not None or static is not None:
            raise typer.BadParameter("picks the observer itself: not with --observer-path or --static", param_hint=flag)
        from dfc_ros import models_registry

        observer_path = models_registry.observer_path(level.value, beta, robot.value, replica=replica,
                                                      distortion=distortion)
    try:
        config = RunConfig(
            episodes=episodes, level=level, beta=beta, robot=robot, mode=mode, bag=bag, json_path=json_path,
            seed=seed, static_bits=-1 if static is None else static, domain_id=domain_id, vqvae_path=vqvae_path,
            robot_path=robot_path, observer_path=observer_path, record=not no_bag, timeout_s=timeout,
            channel_loss=channel_loss, channel_delay_ms=channel_delay_ms, channel_jitter_ms=channel_jitter_ms,
            channel_seed=channel_seed, parallel_episodes=parallel, executor=executor, action_timeout_s=action_timeout,
            auth=not no_auth, key_file=key_file, images=images, live=live, live_host=live_host, live_port=live_port,
            live_wait_clients=live_wait)
    except ValueError as e:
        field, _, reason = str(e).partition(": ")
        raise typer.BadParameter(reason or str(e), param_hint=RUN_FLAGS.get(field)) from None
    try:
        run_system(config)
    except (CheckpointError, ValueError) as e:
        raise _fail(str(e), 2) from None
    except RunError as e:
        raise _fail(str(e), e.exit_code) from None


def replay_cmd(
    bag: Annotated[Path, typer.Argument(help="MCAP bag to republish")],
    rate: Annotated[float, typer.Option(help="playback speed factor (2 = twice as fast)")] = 1.0,
    domain_id: Annotated[int | None, typer.Option(help="ROS_DOMAIN_ID (default: environment, else 0)")] = None,
    topic: Annotated[list[str] | None, typer.Option(help="only this topic (repeatable)")] = None,
    wait_subscribers: Annotated[int, typer.Option(help="wait for this many subscribers per topic first")] = 1,
    match_timeout: Annotated[float, typer.Option(help="stop waiting for subscribers after this (s)")] = 5.0,
):
    """Republish a bag's topics on DDS with its timing."""
    from dfc_ros.nodes.replay import replay_bag

    if not rate > 0:
        raise typer.BadParameter("must be > 0", param_hint="--rate")
    if not bag.is_file():
        raise typer.BadParameter(f"no such file: {bag}", param_hint="BAG")
    if domain_id is not None and not 0 <= domain_id <= 101:
        raise typer.BadParameter("must be in 0..101", param_hint="--domain-id")
    try:
        out = replay_bag(bag, rate, domain_id, topic, wait_subscribers, match_timeout, log=console.print)
    except (ValueError, OSError) as e:
        raise _fail(str(e), 1) from None
    for t, n in out["topics"].items():
        console.print(f"{t}: {n} messages")
    console.print(f"replayed in {out['duration_s']:.2f} s at rate {rate:g}")


def replay_robot_cmd(
    bag: Annotated[Path, typer.Argument(help="MCAP bag recorded by `dfc run`")],
    robot_path: Annotated[Path | None, typer.Option(
        "--robot", help="robot checkpoint (default: shipped of --variant)")] = None,
    variant: Annotated[str, typer.Option(help="robot variant for the default model: paper | robust")] = "robust",
    vqvae_path: Annotated[Path | None, typer.Option("--vqvae", help="VQ-VAE checkpoint (default: shipped)")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
):
    """Feed a bag's feature messages to a robot offline; compare with the recorded actions."""
    from dfc_ros.checkpoint import CheckpointError
    from dfc_ros.nodes.replay import replay_robot

    if not bag.is_file():
        raise typer.BadParameter(f"no such file: {bag}", param_hint="BAG")
    if variant not in ("paper", "robust"):
        raise typer.BadParameter("must be paper or robust", param_hint="--variant")
    try:
        out = replay_robot(bag, robot_path, vqvae_path, variant)
    except (CheckpointError, ValueError, OSError) as e:
        raise _fail(str(e), 2) from None
    if out["features_messages"] == 0 and out["recorded_actions"] == 0:
        raise _fail(f"{bag}: no Features or Action messages to replay", 2)
    if json_out:
        print(json.dumps(out, indent=2, default=float))
    else:
        console.print(
            f"{out['replayed_actions']} actions replayed from {out['features_messages']} feature messages; "
            f"{out['matched']} match the {out['recorded_actions']} recorded, {out['mismatched']} differ, "
            f"{out['unreplayable']} unreplayable; max |dP(right)| {out['max_abs_prob_right_diff']:.2e}"
        )
        for m in out["mismatches"]:
            console.print(f"  episode {m['episode']} step {m['step']}: recorded {m['recorded']}, "
                          f"replayed {m['replayed']}")
        console.print("[green]exact reproduction[/green]" if out["exact"] else "[red]not reproduced exactly[/red]")
    if not out["exact"]:
        raise typer.Exit(1)


@bag_app.command("info")
def bag_info_cmd(
    bag: Annotated[Path, typer.Argument(help="MCAP bag")],
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
):
    """Per topic: messages, bytes, payload bits, rate; per episode: length and bits."""
    from dfc_ros.bag.info import bag_info, print_bag_info

    if not bag.is_file():
        raise _fail(f"no such file: {bag}", 2)
    try:
        info = bag_info(bag)
    except Exception as e:  # noqa: BLE001 - not an MCAP file / unreadable: one line, no traceback
        raise _fail(_one_line(e, f"cannot read {bag}") + " (`dfc bag recover` saves what is readable)",
                    2) from None
    if json_out:
        print(json.dumps(info, indent=2, default=float))
    else:
        print_bag_info(info, console)


@bag_app.command("video")
def bag_video_cmd(
    bag: Annotated[Path, typer.Argument(help="MCAP bag")],
    out: Annotated[Path, typer.Option("--out", "-o", help="FILE.mp4 (OpenCV) or FILE.gif (Pillow)")],
    episode: Annotated[int | None, typer.Option(help="episode to draw (default: the first in the bag)")] = None,
    source: Annotated[str, typer.Option(
        help="auto | images (the bag's /dfc/camera, /dfc/reconstruction) | render (from its states and "
             "features)")] = "auto",
    fps: Annotated[float, typer.Option(help="frames per second (50 = the sim's real time at --every 1)")] = 50.0,
    every: Annotated[int, typer.Option(help="draw every k-th step (smaller GIFs)")] = 1,
    max_steps: Annotated[int | None, typer.Option(help="only the episode's first N steps")] = None,
    scale: Annotated[float, typer.Option(help="size factor of the 722 x 204 frame")] = 1.0,
    vqvae: Annotated[Path | None, typer.Option(
        help="--source render: the VQ-VAE of the run (default: the shipped one)")] = None,
):
    """One episode as a video: camera | reconstruction side by side, with the step, the bits
    chosen and the action on each frame."""
    from dfc_ros.bag.video import VideoConfig, write_video
    from dfc_ros.checkpoint import CheckpointError

    if not bag.is_file():
        raise _fail(f"no such file: {bag}", 2)
    try:
        config = VideoConfig(episode=episode, source=source, fps=fps, every=every, max_steps=max_steps,
                             scale=scale, vqvae_path=str(vqvae) if vqvae is not None else None)
        result = write_video(bag, out, config)
    except (CheckpointError, ValueError) as e:
        raise _fail(str(e), 2) from None
    console.print(f"{result['out']}: {result['frames']} frames, {result['width']}x{result['height']}, "
                  f"{result['bytes']:,} bytes")


def _one_line(e: BaseException, context: str) -> str:
    """``context: reason`` on one line (the reason alone when it already names the file)."""
    text = " ".join(str(e).split()) or type(e).__name__
    path = context.rsplit(" ", 1)[-1]
    return text if path in text else f"{context}: {text}"


@bag_app.command("recover")
def bag_recover_cmd(
    bag: Annotated[Path, typer.Argument(help="MCAP bag, e.g. one left by a killed recorder")],
    out: Annotated[Path | None, typer.Option("-o", "--out", help="output (default BAG with .recovered.mcap)")] = None,
):
    """Write a clean copy of a crashed or truncated bag: every message of its complete
    chunks, with summary and index; prints what was saved per topic."""
    from dfc_ros.bag.reader import is_complete, recover, topic_stats

    if not bag.is_file():
        raise _fail(f"no such file: {bag}", 2)
    dst = out if out is not None else bag.with_name(bag.name.removesuffix(".mcap") + ".recovered.mcap")
    try:
        complete = is_complete(bag)
        n = recover(bag, dst)
        stats = topic_stats(dst, tolerant=False)
    except Exception as e:  # noqa: BLE001 - not an MCAP file / unreadable: one line, no traceback
        raise _fail(_one_line(e, f"cannot recover {bag}"), 2) from None
    state = "complete" if complete else "truncated (no summary)"
    console.print(f"{bag}: {state}; {n:,} messages recovered to [bold]{dst}[/bold]")
    for topic, t in stats.items():
        console.print(f"  {topic} ({t['type']}): {t['messages']:,} messages, {t['bytes']:,} bytes")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``dfc`` app."""
    app.command("run")(run_cmd)
    app.command("replay")(replay_cmd)
    app.command("replay-robot")(replay_robot_cmd)
    app.add_typer(bag_app, name="bag")
