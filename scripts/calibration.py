"""Hand calibration on synthetic sequences of a differently shaped hand (a script, not a test; minutes).

    python scripts/calibration.py                  # seeds 0 1 2, 4 cameras 320x240, 10 frames
    python scripts/calibration.py --seeds 5 --frames 10 --out /tmp/cal
    python scripts/calibration.py --seed-list 3,4       # other seeds (not tuned to)
    python scripts/calibration.py --seeds 1 --overlays docs   # also docs/calibration_{before,after}.png

Per seed: the *data hand* is the default hand 6% larger overall, each finger's three phalanges
(thumb: proximal, intermediate, distal) longer or shorter by a factor uniform in [-7%, +7%] and
their ellipsoids thicker or thinner by one uniform in [-12%, +12%] (per finger, seeded), made by
editing the default hand file (a shaft ellipsoid, ``r_y > max(r_x, r_z)``, keeps spanning its
bone; ellipsoid translations follow the bone length). Its *moderate motion*: the gestures fist,
spread, pinch and point, each out and back (``--steps`` frames each way), the whole sequence
moved and turned a little (as ``torchconic synth`` does), rendered as binary masks from 4 cameras
(:func:`~torchconic.cameras.demo_cameras`) into a data folder, with the first frame's true state
as ``init.json`` (so that every run starts right and the numbers measure the hand's shape, not
the first-frame search).

Then, in the same run: ``calibrate_folder`` (what ``torchconic calibrate DATA --out HAND.json``
runs: tracks the folder with the default hand, chooses ``--frames`` frames, calibrates); the
calibrated hand's bone lengths and ellipsoid radii against the data hand's (errors in %); and
the whole sequence tracked (``track_folder``, as ``torchconic fit``) with the default hand, with
the calibrated hand and with the data hand itself (the floor: what a perfect calibration gives),
scored against the data hand's true joints (mean joint error, mm).
Prints one line per seed and a Markdown summary.

``--overlays DIR`` (first seed only) writes ``DIR/calibration_before.png`` and
``DIR/calibration_after.png``: the frame (of the whole sequence) where the calibrated hand's fit
gains the most IoU over the default hand's, its silhouettes from every camera (a 2x2 grid for
4 cameras) with the default hand's fit and the calibrated hand's fit drawn over them by
:mod:`torchconic.app.overlay`'s drawing (each ellipsoid's contour thin, the model's outline thick).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import cv2
import numpy as np
import torch

import torchconic as tc
from torchconic.app.calibrate import calibrate_folder
from torchconic.app.dataset import Dataset, write_image
from torchconic.app.overlay import as_bgr, draw_label, draw_model
from torchconic.app.evaluation import joint_errors
from torchconic.app.gestures import gesture_states
from torchconic.app.poses import POSE_KEYS, append_record, read_records
from torchconic.app.tracking import TrackOptions, track_folder, use_fit_threads
from torchconic.calibration import CalibrationOptions
from torchconic.cameras import demo_cameras

FINGERS = ("thumb", "index", "middle", "ring", "little")
PHALANGES = ("proximal", "intermediate", "distal")
GESTURES = ("fist", "spread", "pinch", "point")


def data_hand(seed: int, scale: float = 1.06, length: float = 0.07, thickness: float = 0.12):
    """The default hand file edited: overall ``scale``, per-finger length and thickness factors (seeded)."""
    rng = np.random.default_rng(seed)
    spec = tc.HandModel.default().to_dict()
    factors = {f: (1 + rng.uniform(-length, length), 1 + rng.uniform(-thickness, thickness)) for f in FINGERS}
    length_of = {b["name"]: scale for b in spec["bones"]}
    thick_of = dict(length_of)
    for f, (lf, tf) in factors.items():
        for p in PHALANGES:
            length_of[f"{p}_{f}"] *= lf
            thick_of[f"{p}_{f}"] *= tf
    for bone in spec["bones"]:
        bone["length"] *= length_of[bone["name"]]
    for ell in spec["ellipsoids"]:
        lf, tf = length_of[ell["bone"]], thick_of[ell["bone"]]
        rx, ry, rz = ell["radii"]
        ell["radii"] = [rx * tf, ry * (lf if ry > max(rx, rz) else tf), rz * tf]
        tx, ty, tz = ell["translation"]
        ell["translation"] = [tx * tf, ty * lf, tz * tf]
    spec["description"] = f"calibration test hand, seed {seed}"
    return tc.HandModel(spec, source="data hand"), factors


def motion(hand, steps: int, seed: int) -> torch.Tensor:
    """(F, D) the gestures out and back, moved by up to 15 mm and turned by up to 0.04 per axis (seeded)."""
    parts = []
    for name in GESTURES:
        out = gesture_states(hand, name, steps + 1)
        parts += [out[1:], out.flip(0)[1:]]
    states = torch.cat([hand.rest_state(1, dtype=torch.float64)] + parts)
    rng = np.random.default_rng(1000 + seed)
    states[:, :3] += torch.as_tensor(rng.uniform(-15, 15, 3))
    states[:, 3:6] += torch.as_tensor(rng.uniform(-0.04, 0.04, 3))
    return states


def write_folder(folder: str, hand, states: torch.Tensor, cameras) -> None:
    """Binary masks of ``hand`` in ``states`` as a data folder, with ground_truth.jsonl."""
    os.makedirs(folder, exist_ok=True)
    cameras.save(os.path.join(folder, "cameras.json"))
    renderer = tc.SilhouetteRenderer(hand, cameras)
    with torch.no_grad():
        masks = torch.cat([renderer(states[k:k + 8]) for k in range(0, len(states), 8)]) > 0
    joints = hand.joints(states)
    with open(os.path.join(folder, "ground_truth.jsonl"), "w") as truth:
        for f in range(len(states)):
            frame = f"{f:06d}"
            for c, name in enumerate(cameras.names):
                os.makedirs(os.path.join(folder, name), exist_ok=True)
                write_image(os.path.join(folder, name, f"{frame}.png"), masks[f, c].numpy().astype(np.uint8) * 255)
            append_record(truth, {"frame": frame, "state": states[f].tolist(), "joints": joints[f].tolist()})
    with open(os.path.join(folder, "init.json"), "w") as f:
        json.dump({"state": states[0].tolist()}, f)


def tracking_error(data: str, out: str, hand, hand_file=None) -> float:
    track_folder(data, out, hand, TrackOptions(), hand_file=hand_file, overwrite=True)
    poses = read_records(os.path.join(out, "poses.jsonl"), POSE_KEYS)[0]
    truth = read_records(os.path.join(data, "ground_truth.jsonl"))[0]
    return joint_errors(poses, truth)["mean_mm"]


def overlay_panel(dataset: Dataset, frame: int, hand, state, label: str) -> np.ndarray:
    """One frame's silhouettes from every camera with ``hand`` at ``state`` drawn over them
    (:mod:`torchconic.app.overlay`'s drawing), as a BGR grid (two columns)."""
    cameras = dataset.cameras
    renderer = tc.SilhouetteRenderer(hand, cameras)
    x = torch.as_tensor(state, dtype=torch.float64).reshape(1, -1)
    with torch.no_grad():
        outline = (renderer(x)[0] > 0).numpy()
        conics = renderer.conics(x)
    tiles = []
    for c, name in enumerate(cameras.names):
        tile = as_bgr(dataset.image(c, frame))
        draw_model(tile, (conics.center[0, c].numpy(), conics.covariance[0, c].numpy(), conics.valid[0, c].numpy()),
                    outline[c], True)
        draw_label(tile, f"{label}, {name}")
        tiles.append(tile)
    if len(tiles) % 2:
        tiles.append(np.zeros_like(tiles[0]))
    return np.concatenate([np.concatenate(tiles[k:k + 2], axis=1) for k in range(0, len(tiles), 2)], axis=0)


def write_overlays(folder: str, data: str, out: str, seed: int, default, calibrated) -> list:
    """``folder/calibration_before.png`` and ``_after.png`` (see the module docstring); returns the paths."""
    dataset = Dataset.open(data)
    before = read_records(os.path.join(out, f"fit_default{seed}", "poses.jsonl"), POSE_KEYS)[0]
    after = read_records(os.path.join(out, f"fit_calibrated{seed}", "poses.jsonl"), POSE_KEYS)[0]
    gain = [np.mean(a["iou"]) - np.mean(b["iou"]) if "iou" in a and "iou" in b else 0.0
            for a, b in zip(after, before)]
    frame = int(np.argmax(gain))
    os.makedirs(folder, exist_ok=True)
    paths = []
    for name, hand, records, label in (("before", default, before, "default hand"),
                                       ("after", calibrated, after, "calibrated hand")):
        panel = overlay_panel(dataset, frame, hand, records[frame]["state"], label)
        path = os.path.join(folder, f"calibration_{name}.png")
        cv2.imwrite(path, panel, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        paths.append(path)
    print(f"overlays of frame {dataset.frames[frame]} (IoU gain {gain[frame]:.3f}): {', '.join(paths)}", flush=True)
    return paths


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1")
    parser.add_argument("--seed-list", help="comma-separated seeds instead (e.g. 3,4)")
    parser.add_argument("--overlays", metavar="DIR", help="write DIR/calibration_{before,after}.png (first seed)")
    parser.add_argument("--finger-prior", type=float, default=CalibrationOptions.finger_prior,
                        help="CalibrationOptions.finger_prior (1000: the earlier default)")
    parser.add_argument("--palm-prior", type=float, default=CalibrationOptions.palm_prior,
                        help="CalibrationOptions.palm_prior (0: the earlier default)")
    parser.add_argument("--frames", type=int, default=10, help="frames the calibration uses")
    parser.add_argument("--steps", type=int, default=5, help="frames per gesture, each way")
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1, as torchconic fit)")
    parser.add_argument("--out", help="work folder (default: a new temporary folder)")
    args = parser.parse_args()
    use_fit_threads(args.threads)  # as torchconic fit (the C kernel on the idle cores)
    W, H = (int(v) for v in args.size.split("x"))
    out = args.out or tempfile.mkdtemp(prefix="torchconic-calibration-")
    cameras = demo_cameras(args.cameras, (H, W))
    default = tc.HandModel.default()
    rows = []
    seeds = [int(v) for v in args.seed_list.split(",")] if args.seed_list else list(range(args.seeds))
    for seed in seeds:
        truth_hand, _ = data_hand(seed)
        states = motion(truth_hand, args.steps, seed)
        data = os.path.join(out, f"data{seed}")
        write_folder(data, truth_hand, states, cameras)
        hand_file = os.path.join(out, f"hand{seed}.json")
        t0 = time.perf_counter()
        summary = calibrate_folder(data, hand_file, frames=args.frames, options=CalibrationOptions(
            finger_prior=args.finger_prior, palm_prior=args.palm_prior))
        seconds = time.perf_counter() - t0
        calibrated = tc.HandModel.from_file(hand_file)
        length_err = ((calibrated.lengths / truth_hand.lengths - 1).abs() * 100).numpy()
        radius_err = ((calibrated.ellipsoid_radii / truth_hand.ellipsoid_radii - 1).abs() * 100).numpy()
        base_length_err = ((default.lengths / truth_hand.lengths - 1).abs() * 100).numpy()
        base_radius_err = ((default.ellipsoid_radii / truth_hand.ellipsoid_radii - 1).abs() * 100).numpy()
        before = tracking_error(data, os.path.join(out, f"fit_default{seed}"), default)
        after = tracking_error(data, os.path.join(out, f"fit_calibrated{seed}"), calibrated, hand_file)
        floor = tracking_error(data, os.path.join(out, f"fit_true{seed}"), truth_hand)
        row = dict(seed=seed, frames=len(states), length_mean=float(length_err.mean()),
                   length_max=float(length_err.max()), radius_mean=float(radius_err.mean()),
                   base_length_mean=float(base_length_err.mean()), base_radius_mean=float(base_radius_err.mean()),
                   scale=summary["scale"], seconds=seconds, tracking_seconds=summary["tracking_seconds"],
                   calibration_seconds=summary["calibration_seconds"], iterations=summary["iterations"],
                   iou_before=summary["iou_before"], iou_after=summary["iou_after"],
                   before_mm=before, after_mm=after, true_hand_mm=floor)
        rows.append(row)
        print(json.dumps(row), flush=True)
        if args.overlays and seed == seeds[0]:
            write_overlays(args.overlays, data, out, seed, default, calibrated)
    mean = lambda key: float(np.mean([r[key] for r in rows]))  # noqa: E731
    print(f"\nfinger_prior {args.finger_prior:g}, palm_prior {args.palm_prior:g}; "
          f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, "
          f"torch {torch.__version__}; {args.cameras} cameras {W}x{H}, {rows[0]['frames']} frames per sequence, "
          f"{args.frames} calibration frames\n")
    print("| seed | scale | length err mean / max % | radius err mean % | calibrate s (track + fit) | "
          "IoU before -> after | tracking mean mm default -> calibrated (true hand) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['seed']} | {r['scale']:.3f} | {r['length_mean']:.2f} / {r['length_max']:.2f} "
              f"(default {r['base_length_mean']:.1f}) | {r['radius_mean']:.2f} (default {r['base_radius_mean']:.1f}) | "
              f"{r['seconds']:.0f} ({r['tracking_seconds']:.0f} + {r['calibration_seconds']:.0f}) | "
              f"{r['iou_before']:.3f} -> {r['iou_after']:.3f} | {r['before_mm']:.2f} -> {r['after_mm']:.2f} "
              f"({r['true_hand_mm']:.2f}) |")
    print(f"| mean | {mean('scale'):.3f} | {mean('length_mean'):.2f} / {max(r['length_max'] for r in rows):.2f} | "
          f"{mean('radius_mean'):.2f} | {mean('seconds'):.0f} ({mean('tracking_seconds'):.0f} + "
          f"{mean('calibration_seconds'):.0f}) | {mean('iou_before'):.3f} -> {mean('iou_after'):.3f} | "
          f"{mean('before_mm'):.2f} -> {mean('after_mm'):.2f} ({mean('true_hand_mm'):.2f}) |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
