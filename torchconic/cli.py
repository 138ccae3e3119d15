"""The ``torchconic`` command line.

``torchconic render OUT``: render the default (or ``--hand FILE``) hand at rest
from N cameras placed around it and write ``OUT/<camera>.png`` plus
``OUT/cameras.json``. Bad input gives a one-line ``torchconic: error: ...``
message and exit status 2, never a traceback.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional, Tuple

import numpy as np
import torch

from .cameras import CameraFileError, Cameras
from .hand import HandFileError, HandModel
from .renderer import SilhouetteRenderer

__all__ = ["main", "demo_cameras", "parse_size"]


class CommandError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def parse_size(text: str) -> Tuple[int, int]:
    """``"320x240"`` -> ``(H, W) = (240, 320)``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 320x240, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"image size must be positive, got {text!r}")
    return h, w


def demo_cameras(num_cameras: int, image_size: Tuple[int, int], distance: float = 450.0,
                 target=(0.0, 0.0, 0.0)) -> Cameras:
    """Cameras evenly around the default hand's long axis (y), slightly raised, palm view first."""
    return Cameras.around(target=target, distance=distance, num_cameras=num_cameras, image_size=image_size,
                          up=(0.0, 1.0, 0.0), start_deg=90.0, elevation_deg=10.0)


def _load_hand(path: Optional[str]) -> HandModel:
    return HandModel.default() if path is None else HandModel.from_file(path)


def write_png(path: str, image: np.ndarray) -> None:
    """Write an image, raising CommandError (not a silent False) when OpenCV cannot."""
    import cv2

    if not cv2.imwrite(path, image):
        raise CommandError(f"{path}: cannot write image")


def cmd_render(args: argparse.Namespace) -> None:
    hand = _load_hand(args.hand)
    cameras = demo_cameras(args.cameras, args.size)
    renderer = SilhouetteRenderer(hand, cameras, tau=args.tau)
    with torch.no_grad():
        images = renderer(hand.rest_state(1, dtype=torch.float64))[0]
    os.makedirs(args.out, exist_ok=True)
    cameras.save(os.path.join(args.out, "cameras.json"))
    for name, image in zip(cameras.names, images):
        write_png(os.path.join(args.out, f"{name}.png"), (image.clamp(0, 1).numpy() * 255).round().astype(np.uint8))
    print(f"wrote {len(cameras)} images and cameras.json of the rest pose to {args.out}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchconic", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    render = sub.add_parser("render", help="render the hand at rest from N cameras")
    render.add_argument("out", help="output folder")
    render.add_argument("--hand", help="hand data file (default: the built-in hand)")
    render.add_argument("--cameras", type=int, default=3, help="number of cameras (default 3)")
    render.add_argument("--size", type=parse_size, default=(240, 320), help="image size WxH (default 320x240)")
    render.add_argument("--tau", type=float, default=0.0, help="soft-min temperature (default 0: hard)")
    render.set_defaults(run=cmd_render)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of the ``torchconic`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        args.run(args)
    except (CommandError, HandFileError, CameraFileError, ValueError, OSError) as err:
        message = " ".join(str(err).split())
        print(f"torchconic: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("torchconic: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
