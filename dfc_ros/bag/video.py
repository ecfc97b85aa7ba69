"""``dfc bag video``: one episode of a bag as a video, camera | reconstruction side by side.

One frame per step of the episode (``every`` k: every k-th step), left the observer's camera
frame, right what the robot's features show (``codec.view.Reconstructor``: the VQ-VAE decode
of the codewords it received; a step without transmission shows the last picture received),
and under them the episode, step, the codebook bits chosen (and the payload bits they cost)
and the robot's action.

Where the pictures come from (``source``):

- ``images``: the bag's ``/dfc/camera`` and ``/dfc/reconstruction`` (``dfc run --images``),
  matched to the steps by their stamps (each carries its state's stamp);
- ``render``: drawn again from the recorded states (``sim.render.DEFAULT_CAMERA``, the same
  pixels) and the recorded features (the VQ-VAE given, default the shipped one); any bag with
  states and features;
- ``auto`` (default): ``images`` if the bag has them, else ``render``.

The features are those the robot received: ``/dfc/features_rx`` when the bag has a channel
relay's output, else ``/dfc/features``. ``.mp4`` is written with OpenCV (``mp4v``), ``.gif``
with Pillow (grayscale, looping).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dfc_ros.bag.reader import read_messages
from dfc_ros.bag.traffic import N_FEATURES
from dfc_ros.topics import (
    TOPIC_ACTION,
    TOPIC_CAMERA,
    TOPIC_FEATURES,
    TOPIC_FEATURES_RX,
    TOPIC_RECONSTRUCTION,
    TOPIC_SIM_STATE,
)

SOURCES: tuple[str, ...] = ("auto", "images", "render")
FORMATS: tuple[str, ...] = (".mp4", ".gif")
FOURCC: str = "mp4v"  # what opencv-python-headless's FFmpeg writes into .mp4 (avc1 / H264 are not built in)
_STRIP = 22  # pixels of the text strips above and below the pictures


@dataclass(frozen=True)
class VideoConfig:
    """What ``dfc bag video`` draws; every field reaches its --help."""

    episode: int | None = None  # episode to draw (default: the first in the bag)
    source: str = "auto"  # auto | images (the bag's image topics) | render (from the states and features)
    fps: float = 50.0  # frames per second of the video (the sim's 50 Hz: real time at every = 1)
    every: int = 1  # draw every k-th step (smaller GIFs)
    max_steps: int | None = None  # only the episode's first N steps
    scale: float = 1.0  # size factor of the frame (722 x 204 at 1)
    vqvae_path: str | None = None  # render: VQ-VAE whose decoder draws the reconstruction (default: the shipped one)

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source must be one of {', '.join(SOURCES)}, got {self.source!r}")
        if not self.fps > 0:
            raise ValueError(f"fps must be > 0, got {self.fps:g}")
        if self.every < 1:
            raise ValueError(f"every must be >= 1, got {self.every}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if not 0.1 <= self.scale <= 4:
            raise ValueError(f"scale must be in 0.1..4, got {self.scale:g}")


@dataclass
class Episode:
    """What the bag holds of one episode, by step."""

    episode: int
    states: dict[int, tuple[float, float, int]] = field(default_factory=dict)  # step -> (x, theta, stamp ns)
    features: dict[int, tuple[int, bytes]] = field(default_factory=dict)  # step -> (bits, payload)
    actions: dict[int, int] = field(default_factory=dict)  # step -> the last action recorded for it
    camera: dict[int, np.ndarray] = field(default_factory=dict)  # stamp ns -> frame (source images)
    reconstruction: dict[int, np.ndarray] = field(default_factory=dict)

    def steps(self) -> list[int]:
        """The steps the observer acted on: the non-final states (else the features' steps)."""
        return sorted(self.states) if self.states else sorted(self.features)


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _decoded(path: Path, topics: set[str]) -> Iterator[tuple[str, Any]]:
    for topic, _t, msg in read_messages(path, topics):
        yield topic, msg


def _topics(path: Path) -> set[str]:
    from dfc_ros.bag.reader import topic_stats

    return {t for t, s in topic_stats(path).items() if s["messages"]}


def load_episode(path: str | os.PathLike[str], episode: int | None = None, images: bool = True) -> Episode:
    """One episode's states, robot-side features, actions (and, with ``images``, the bag's
    pictures of its steps). ValueError if the bag does not have it."""
    p = Path(path)
    present = _topics(p)
    features_topic = TOPIC_FEATURES_RX if TOPIC_FEATURES_RX in present else TOPIC_FEATURES
    if TOPIC_SIM_STATE not in present and features_topic not in present:
        raise ValueError(f"{p}: no {TOPIC_SIM_STATE} or {features_topic} messages to draw")
    ep: Episode | None = None
    seen: list[int] = []
    for topic, m in _decoded(p, {TOPIC_SIM_STATE, features_topic, TOPIC_ACTION}):
        e = int(m.episode)
        if e not in seen:
            seen.append(e)
        if episode is None:
            episode = e
        if e != episode:
            continue
        if ep is None:
            ep = Episode(e)
        step = int(m.step)
        if topic == TOPIC_SIM_STATE:
            if not (m.terminated or m.truncated or getattr(m, "interrupted", False)):
                ep.states[step] = (float(m.x), float(m.theta), _stamp_ns(m.header))
        elif topic == TOPIC_ACTION:
            ep.actions[step] = int(m.action)
        else:
            ep.features[step] = (int(m.codebook_bits), bytes(m.payload))
    if ep is None:
        shown = ", ".join(map(str, sorted(seen)[:20])) + (" ..." if len(seen) > 20 else "")
        raise ValueError(f"{p}: no episode {episode} (it has {shown or 'none'})")
    if images and {TOPIC_CAMERA, TOPIC_RECONSTRUCTION} <= present:
        stamps = {s[2] for s in ep.states.values()}
        for topic, m in _decoded(p, {TOPIC_CAMERA, TOPIC_RECONSTRUCTION}):
            stamp = _stamp_ns(m.header)
            if stamp in stamps:
                frame = np.frombuffer(bytes(m.data), np.uint8).reshape(int(m.height), int(m.step))[:, : int(m.width)]
                (ep.camera if topic == TOPIC_CAMERA else ep.reconstruction)[stamp] = frame
    return ep


def has_images(path: str | os.PathLike[str]) -> bool:
    """Whether the bag holds ``/dfc/camera`` and ``/dfc/reconstruction`` messages."""
    return {TOPIC_CAMERA, TOPIC_RECONSTRUCTION} <= _topics(Path(path))


def _label(canvas: np.ndarray, text: str, x: int, y: int) -> None:
    cv2.putText(canvas, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.42, 255, 1, cv2.LINE_AA)


def compose(camera: np.ndarray, reconstruction: np.ndarray, caption: str, received: str) -> np.ndarray:
    """``uint8`` gray frame: titles, camera | reconstruction (a grey line between), caption."""
    h, w = camera.shape
    canvas = np.zeros((h + 2 * _STRIP, 2 * w + 2), np.uint8)
    canvas[_STRIP:_STRIP + h, :w] = camera
    canvas[_STRIP:_STRIP + h, w:w + 2] = 90
    canvas[_STRIP:_STRIP + h, w + 2:] = reconstruction
    _label(canvas, "observer's camera", 6, _STRIP - 7)
    _label(canvas, f"robot's reconstruction ({received})", w + 8, _STRIP - 7)
    _label(canvas, caption, 6, h + 2 * _STRIP - 7)
    return canvas


def frames(path: str | os.PathLike[str], config: VideoConfig = VideoConfig()) -> Iterator[np.ndarray]:
    """The video's frames (gray ``uint8``), one per drawn step (see the module doc)."""
    from dfc_ros.codec.view import Reconstructor
    from dfc_ros.sim.render import DEFAULT_CAMERA

    source = config.source
    if source == "auto":
        source = "images" if has_images(path) else "render"
    ep = load_episode(path, config.episode, images=source == "images")
    if source == "images" and not (ep.camera and ep.reconstruction):
        raise ValueError(f"{path}: no /dfc/camera and /dfc/reconstruction images of episode {ep.episode} "
                         "(record with dfc run --images, or use source render)")
    if source == "render" and not ep.states:
        raise ValueError(f"{path}: episode {ep.episode} has no states to render the camera from")
    recon: Reconstructor | None = None
    if source == "render":
        import torch

        from dfc_ros import models_registry
        from dfc_ros.codec.vqvae import load_vqvae

        torch.set_num_threads(1)  # batch-1 decodes: more threads only contend (the viewer node's setting)
        vq = load_vqvae(models_registry.require(config.vqvae_path or models_registry.vqvae_path(), "VQ-VAE"))
        recon = Reconstructor(vq, DEFAULT_CAMERA.height, DEFAULT_CAMERA.width)
    camera = DEFAULT_CAMERA
    state = np.zeros(4)
    frame = np.zeros((camera.height, camera.width), np.uint8)
    held = np.zeros_like(frame)
    held_step: int | None = None
    steps = ep.steps()
    if config.max_steps is not None:
        steps = steps[: config.max_steps]
    for i, t in enumerate(steps):
        bits, payload = ep.features.get(t, (0, b""))  # real time: a skipped step is silence
        if bits:
            held_step = t
        x, theta, stamp = ep.states.get(t, (0.0, 0.0, -1))
        # Every step, drawn or not: a step without transmission shows the last picture received.
        if recon is not None:
            held, _ = recon.frame(ep.episode, t, bits, payload)
        else:
            held = ep.reconstruction.get(stamp, held)
        if i % config.every:
            continue
        cam = ep.camera.get(stamp)
        if cam is None:
            state[0], state[2] = x, theta
            cam = camera.render(state, frame)
        action = ep.actions.get(t)
        act = "-" if action is None else ("right" if action else "left")
        sent = f"{bits} bit{'s' if bits > 1 else ''}/feature = {N_FEATURES * bits} bits" if bits else "nothing sent"
        received = "this step" if bits else ("nothing yet" if held_step is None else f"held from step {held_step}")
        img = compose(cam, held, f"episode {ep.episode}  step {t}  {sent}  action {act}", received)
        if config.scale != 1.0:
            img = cv2.resize(img, None, fx=config.scale, fy=config.scale, interpolation=cv2.INTER_AREA)
        yield img


def write_video(path: str | os.PathLike[str], out: str | os.PathLike[str],
                config: VideoConfig = VideoConfig()) -> dict[str, Any]:
    """Write the video to ``out`` (``.mp4`` or ``.gif``); returns ``{"frames", "out", "bytes", ...}``."""
    dst = Path(out)
    suffix = dst.suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(f"{dst}: the output must end in {' or '.join(FORMATS)}")
    dst.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    size: tuple[int, int] | None = None
    if suffix == ".mp4":
        writer: cv2.VideoWriter | None = None
        try:
            for img in frames(path, config):
                if writer is None:
                    size = (img.shape[1], img.shape[0])
                    writer = cv2.VideoWriter(str(dst), cv2.VideoWriter.fourcc(*FOURCC), config.fps, size)
                    if not writer.isOpened():
                        raise ValueError(f"{dst}: OpenCV cannot write {FOURCC} .mp4 here")
                writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
                n += 1
        finally:
            if writer is not None:
                writer.release()
    else:
        from PIL import Image

        pictures = [Image.fromarray(img, mode="L") for img in frames(path, config)]
        if pictures:
            size = pictures[0].size
            pictures[0].save(dst, save_all=True, append_images=pictures[1:], duration=round(1000 / config.fps),
                             loop=0, optimize=True)
        n = len(pictures)
    if n == 0:
        raise ValueError(f"{path}: the episode has no steps to draw")
    return {"out": str(dst), "frames": n, "bytes": dst.stat().st_size, "width": size[0] if size else 0,
            "height": size[1] if size else 0, "fps": config.fps}
