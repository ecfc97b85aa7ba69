"""``dfc bag info``: what a recorded bag holds, per topic and per episode.

Per topic: message count, serialized bytes, payload bits (Features: 8 x codebook_bits each),
mean rate. Image topics (``dfc run --images``: sensor_msgs/Image) are listed apart, with their
bytes and size: they are pictures for people, not the link traffic the paper counts. Per
episode: length in steps (from SimState; from Features if the bag has no states), Features
messages, transmissions, payload bits, average bits per feature, and how it ended: terminated,
truncated, or interrupted (the sim's marker state: no action came in time).
The mean length is over the completed episodes, as in the run summary.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dfc_ros.bag.reader import Decoders, is_complete, iter_raw
from dfc_ros.bag.traffic import N_FEATURES
from dfc_ros.topics import TYPE_FEATURES, TYPE_IMAGE, TYPE_SIM_STATE


def _new_episode(episode: int) -> dict[str, Any]:
    return {
        "episode": episode,
        "states": 0,
        "max_state_step": -1,
        "max_feature_step": -1,
        "features_messages": 0,
        "transmissions": 0,
        "sum_codebook_bits": 0,
        "return": 0.0,
        "terminated": False,
        "truncated": False,
        "interrupted": False,
    }


def _new_topic(msgtype: str) -> dict[str, Any]:
    return {"type": msgtype, "messages": 0, "bytes": 0, "payload_bits": 0,
            "first_ns": None, "last_ns": None}


def _summary_channels(path: Path) -> dict[str, str]:
    """``{topic: msgtype}`` of every channel in a complete bag's summary."""
    if not is_complete(path):
        return {}
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None:
        return {}
    out = {}
    for channel in summary.channels.values():
        schema = summary.schemas.get(channel.schema_id)
        out[channel.topic] = schema.name if schema is not None else ""
    return out


def bag_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A JSON-ready summary of a bag (see module doc). Reads truncated bags too."""
    p = Path(path)
    decoders = Decoders()
    topics: dict[str, dict[str, Any]] = {}
    episodes: dict[int, dict[str, Any]] = {}
    first_ns: int | None = None
    last_ns: int | None = None

    # Topics that were recorded but got no message still belong in the table: take them from
    # the summary (complete bags only; a truncated bag lists what its chunks hold).
    for topic, msgtype in _summary_channels(p).items():
        topics[topic] = _new_topic(msgtype)

    for raw in iter_raw(p):
        t = topics.get(raw.topic)
        if t is None:
            t = topics[raw.topic] = _new_topic(raw.msgtype)
        t["messages"] += 1
        t["bytes"] += len(raw.data)
        ts = raw.log_time_ns
        t["first_ns"] = ts if t["first_ns"] is None else min(t["first_ns"], ts)
        t["last_ns"] = ts if t["last_ns"] is None else max(t["last_ns"], ts)
        first_ns = raw.log_time_ns if first_ns is None else min(first_ns, raw.log_time_ns)
        last_ns = raw.log_time_ns if last_ns is None else max(last_ns, raw.log_time_ns)

        wanted = raw.msgtype in (TYPE_FEATURES, TYPE_SIM_STATE) or (raw.msgtype == TYPE_IMAGE and "width" not in t)
        if not wanted or raw.schema is None:
            continue
        msg = decoders.decode(raw)
        if raw.msgtype == TYPE_IMAGE:  # its size, from the first one
            t.update(width=int(msg.width), height=int(msg.height), encoding=str(msg.encoding))
            continue
        ep = episodes.get(int(msg.episode))
        if ep is None:
            ep = episodes[int(msg.episode)] = _new_episode(int(msg.episode))
        if raw.msgtype == TYPE_FEATURES:
            bits = int(msg.codebook_bits)
            t["payload_bits"] += N_FEATURES * bits
            ep["features_messages"] += 1
            ep["transmissions"] += int(bits > 0)
            ep["sum_codebook_bits"] += bits
            ep["max_feature_step"] = max(ep["max_feature_step"], int(msg.step))
        else:
            if getattr(msg, "interrupted", False):  # the sim's marker (bags before it lack the field)
                ep["interrupted"] = True
                continue
            ep["states"] += 1
            ep["max_state_step"] = max(ep["max_state_step"], int(msg.step))
            ep["return"] += float(msg.reward)
            ep["terminated"] = ep["terminated"] or bool(msg.terminated)
            ep["truncated"] = ep["truncated"] or bool(msg.truncated)

    for t in topics.values():
        span = (t["last_ns"] - t["first_ns"]) / 1e9 if t["messages"] else 0.0
        t["rate_hz"] = (t["messages"] - 1) / span if t["messages"] > 1 and span > 0 else 0.0

    episode_rows = []
    for ep in (episodes[k] for k in sorted(episodes)):
        # SimState step k is the state after k actions, so the episode's length in steps is
        # its last state's step; without states, Features steps 0..T-1 give T.
        if ep["states"]:
            length = ep["max_state_step"]
        else:
            length = ep["max_feature_step"] + 1
        n_feat = ep["features_messages"]
        episode_rows.append(
            {
                "episode": ep["episode"],
                "length": length,
                "features_messages": n_feat,
                "transmissions": ep["transmissions"],
                "payload_bits": N_FEATURES * ep["sum_codebook_bits"],
                "avg_bits_per_feature": ep["sum_codebook_bits"] / n_feat if n_feat else 0.0,
                "return": ep["return"],
                "terminated": ep["terminated"],
                "truncated": ep["truncated"],
                "interrupted": ep["interrupted"],
            }
        )

    # Like the sim's own summary: interrupted episodes are listed but not averaged.
    lengths = [e["length"] for e in episode_rows if not e["interrupted"]]
    n_feat_total = sum(e["features_messages"] for e in episode_rows)
    return {
        "path": str(p),
        "file_bytes": p.stat().st_size,
        "complete": is_complete(p),
        "start_ns": first_ns,
        "end_ns": last_ns,
        "duration_s": (
            (last_ns - first_ns) / 1e9 if first_ns is not None and last_ns is not None else 0.0
        ),
        "messages": sum(t["messages"] for t in topics.values()),
        "topics": {k: v for k, v in sorted(topics.items()) if v["type"] != TYPE_IMAGE},
        "images": {k: v for k, v in sorted(topics.items()) if v["type"] == TYPE_IMAGE},
        "episodes": episode_rows,
        "interrupted_episodes": sum(e["interrupted"] for e in episode_rows),
        "mean_episode_length": sum(lengths) / len(lengths) if lengths else 0.0,
        "avg_bits_per_feature": (
            sum(e["avg_bits_per_feature"] * e["features_messages"] for e in episode_rows)
            / n_feat_total if n_feat_total else 0.0
        ),
    }


def print_bag_info(info: dict[str, Any], console: Any | None = None,
                   max_episodes: int = 50) -> None:
    """Render :func:`bag_info`'s dict as rich tables."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    state = "complete" if info["complete"] else "TRUNCATED (no summary; complete chunks read)"
    console.print(
        f"[bold]{info['path']}[/bold]  {info['file_bytes']:,} bytes, {state}, "
        f"{info['messages']:,} messages over {info['duration_s']:.2f} s"
    )
    topics = Table(title="Topics")
    for col in ("topic", "type", "messages", "bytes", "payload bits", "rate Hz"):
        topics.add_column(col, justify="left" if col in ("topic", "type") else "right")
    for name, t in info["topics"].items():
        topics.add_row(name, t["type"], f"{t['messages']:,}", f"{t['bytes']:,}",
                       f"{t['payload_bits']:,}" if t["type"] == TYPE_FEATURES else "-",
                       f"{t['rate_hz']:.1f}")
    console.print(topics)
    if info.get("images"):
        images = Table(title="Images (dfc run --images; not link traffic, not in the bits above)")
        for col in ("topic", "size", "images", "bytes", "rate Hz"):
            images.add_column(col, justify="left" if col in ("topic", "size") else "right")
        for name, t in info["images"].items():
            size = f"{t['width']}x{t['height']} {t['encoding']}" if "width" in t else "-"
            images.add_row(name, size, f"{t['messages']:,}", f"{t['bytes']:,}", f"{t['rate_hz']:.1f}")
        console.print(images)
    if not info["episodes"]:
        return
    cut = info.get("interrupted_episodes", 0)
    eps = Table(title=f"Episodes (mean length {info['mean_episode_length']:.1f}"
                      f"{f' over the completed, {cut} interrupted' if cut else ''}, "
                      f"{info['avg_bits_per_feature']:.3f} bits/feature)")
    for col in ("episode", "length", "features", "transmissions", "payload bits",
                "bits/feature", "return", "end"):
        eps.add_column(col, justify="right")
    for e in info["episodes"][:max_episodes]:
        end = ("terminated" if e["terminated"] else "truncated" if e["truncated"]
               else "interrupted" if e["interrupted"] else "-")
        eps.add_row(str(e["episode"]), str(e["length"]), str(e["features_messages"]),
                    str(e["transmissions"]), f"{e['payload_bits']:,}",
                    f"{e['avg_bits_per_feature']:.3f}", f"{e['return']:.2f}", end)
    if len(info["episodes"]) > max_episodes:
        eps.caption = f"... {len(info['episodes']) - max_episodes} more episodes (use --json)"
    console.print(eps)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m dfc_ros.bag.info BAG [--json]`` (the same as ``dfc bag info``)."""
    import argparse

    parser = argparse.ArgumentParser(prog="dfc bag info", description=__doc__)
    parser.add_argument("bag", type=Path)
    parser.add_argument("--json", action="store_true", help="print JSON instead of tables")
    args = parser.parse_args(argv)
    info = bag_info(args.bag)
    try:
        if args.json:
            json.dump(info, sys.stdout, indent=2)
            sys.stdout.write("\n")
        else:
            print_bag_info(info)
        sys.stdout.flush()
    except BrokenPipeError:  # `... | head`: the reader left, not an error of ours
        sys.stdout = None  # no second error at interpreter exit
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
