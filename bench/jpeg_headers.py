"""How much of each JPEG baseline frame is fixed header (quantisation and Huffman tables,
frame and scan headers) and how much entropy-coded image data, over the grid
(``codec/jpeg.py``). The baseline counts whole JPEGs; a link that agreed on the tables once
(an abbreviated JPEG stream) would carry only the second part.

    .venv/bin/python bench/jpeg_headers.py [--frames 64]
"""

from __future__ import annotations

import argparse

import numpy as np

from dfc_ros.codec import jpeg
from dfc_ros.envs.remote_pomdp import CameraCartPole


def header_bytes(data: bytes) -> int:
    """Bytes up to the end of the start-of-scan header (marker 0xFFDA and its segment)."""
    i = data.find(b"\xff\xda")
    if i < 0:
        raise ValueError("no start-of-scan marker")
    return i + 2 + int.from_bytes(data[i + 2 : i + 4], "big")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=64, help="random-state frames per setting")
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    if args.frames <= 0:
        ap.error("--frames must be > 0")
    frames = CameraCartPole(args.frames, args.seed).frame
    print(f"{'setting':24s} {'bytes':>7s} {'headers':>8s} {'image data':>11s}")
    for s in jpeg.GRID:
        blobs = [jpeg.encode(f, s) for f in frames]
        total = np.mean([len(b) for b in blobs])
        head = np.mean([header_bytes(b) for b in blobs])
        print(f"{s.name:24s} {total:7.1f} {head:8.1f} {total - head:11.1f}")


if __name__ == "__main__":
    main()
