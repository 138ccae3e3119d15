"""Basin of convergence of the pose fit, measured (a script, not a test).

    python scripts/basin.py              # 50 trials per setting, 3 cameras 160x120
    python scripts/basin.py --trials 20  # quicker
    python scripts/basin.py --seed 1     # a second, independent set of trials
    python scripts/basin.py --cameras 2  # the earlier 2-camera setting

Trials are drawn as in tests/test_recovery.py: true poses with every rotation
parameter uniform in [-0.3, 0.3], the root within +-10 mm of rest; starts
perturbed by up to N degrees of rotation angle per rotation parameter and N mm
per position coordinate. A trial succeeds when every 3D joint is within 0.5 mm
of the truth. All methods are measured in the same run on the same trials:

* plain:       LM on all 26 parameters from the start (the paper's method, damped);
* staged:      LM on the 6 root parameters first, then all 26 (the library default);
* +edge:       staged, with a soft-edged field (edge_width 0.5) for the first
               stages, then the exact field (so the optimum stays exact);
* +pyramid:    staged, first on a half-resolution image pyramid level
               (kornia.geometry.transform.pyrdown of the target), then full resolution;
* +4 hyps:     staged, solving 4 hypotheses per trial as one batch (the start and 3
               starts with the root rotation perturbed by +-3 degrees), keeping the
               lowest final cost;
* multistart:  tc.fit_multistart with its defaults (64 starts screened by cost alone,
               the best 4 refined by staged LM, 2 worker threads; see torchconic/multistart.py;
               --hypotheses/--keep/--finish/--workers override them).

The 3-camera rig is the tracking target's (issue 10); ``--cameras 2`` gives the earlier
2-camera table. Times are wall and CPU per problem; on a shared 2-core machine they vary
several-fold from run to run (``--threads 1`` makes the single-start methods faster: torch's
intra-op threads do not pay on these small tensors).

Binary targets (thresholded renders, 6 cameras) compare the paper's parabolic
profile with the flat-top profile (saturation 0.5): mean and max joint error.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import torch
from kornia.geometry.transform import pyrdown

import torchconic as tc
from torchconic.app.synth import demo_cameras, recovery_trials
from torchconic.multistart import fit_multistart  # exported as tc.fit_multistart

DTYPE = torch.float64


def staged(hand, renderer, target, init, coarse=None, first_iters=10, iters=40):
    root = hand.root_mask()
    if coarse is not None:  # (renderer, target) for the first stages
        init = tc.fit_staged(coarse[0], coarse[1], init, [(root, first_iters), (None, 15)]).state
        return tc.fit(renderer, target, init, max_iters=iters).state
    return tc.fit_staged(renderer, target, init, [(root, first_iters), (None, iters)]).state


def hypotheses(hand, renderer, target, init, k=4, deg=3.0):
    B = init.shape[0]
    starts = init.repeat(k, 1)
    gen = torch.Generator().manual_seed(7)
    starts[B:, 3:6] += (torch.rand((k - 1) * B, 3, generator=gen, dtype=DTYPE) * 2 - 1) * math.radians(deg) / 2
    result = tc.fit_staged(renderer, target.repeat(k, 1, 1, 1), starts, [(hand.root_mask(), 10), (None, 40)])
    best = result.cost.view(k, B).argmin(0)
    return result.state.view(k, B, -1)[best, torch.arange(B)]


def success(hand, state, truth):
    worst = (hand.joints(state) - hand.joints(truth)).norm(dim=-1).amax(-1)
    return (worst < 0.5).double().mean().item()


def basin(hand, num, rot, pos, num_cameras=3, seed=0, multistart=None):
    cams = demo_cameras(num_cameras, (120, 160)).to(dtype=DTYPE)
    truth, init = recovery_trials(hand, num, seed, rot, pos)
    exact = tc.SilhouetteRenderer(hand, cams)
    with torch.no_grad():
        target = exact(truth)
    coarse_cams = cams.downsampled(2)
    methods = {
        "plain": lambda: tc.fit(exact, target, init, max_iters=50).state,
        "staged": lambda: staged(hand, exact, target, init),
        "staged +edge": lambda: staged(hand, exact, target, init,
                                       coarse=(tc.SilhouetteRenderer(hand, cams, edge_width=0.5), target)),
        "staged +pyramid": lambda: staged(hand, exact, target, init,
                                          coarse=(tc.SilhouetteRenderer(hand, coarse_cams), pyrdown(target))),
        "staged +4 hyps": lambda: hypotheses(hand, exact, target, init),
        "multistart": lambda: fit_multistart(exact, target, init, **(multistart or {})).state,
    }
    rows = []
    for name, run in methods.items():
        t0, c0 = time.perf_counter(), time.process_time()
        rate = success(hand, run(), truth)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        rows.append((name, rate, seconds))
        # Wall time and CPU time (all threads together) per problem.
        print(f"  {rot:4.0f} deg / {pos:3.0f} mm  {name:18s} success {rate:5.0%}   ({seconds:.1f} s; per problem "
              f"{1000 * seconds / num:.0f} ms wall, {1000 * cpu / num:.0f} ms CPU)", flush=True)
    return rows


def binary(hand, num):
    cams = demo_cameras(6, (120, 160)).to(dtype=DTYPE)
    truth, init = recovery_trials(hand, num, 1, 4.0, 4.0)
    with torch.no_grad():
        target = (tc.SilhouetteRenderer(hand, cams)(truth) > 0).to(DTYPE)
    for name, sat in (("paper profile", 1.0), ("saturation 0.5", 0.5)):
        renderer = tc.SilhouetteRenderer(hand, cams, saturation=sat)
        err = (hand.joints(staged(hand, renderer, target, init)) - hand.joints(truth)).norm(dim=-1)
        print(f"  binary, 6 cameras, {name:15s} mean {err.mean():.2f} mm  max {err.max():.2f} mm", flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=50)
    parser.add_argument("--cameras", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0, help="seed of the trials (0: the reported set)")
    parser.add_argument("--hypotheses", type=int, default=None, help="fit_multistart's (default: its own)")
    parser.add_argument("--keep", type=int, default=None, help="fit_multistart's (default: its own)")
    parser.add_argument("--finish", type=int, default=None, help="fit_multistart's (default: its own)")
    parser.add_argument("--workers", type=int, default=None, help="fit_multistart's (default: its own)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--skip-binary", action="store_true", help="only the basin table")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    options = {k: v for k, v in (("hypotheses", args.hypotheses), ("keep", args.keep), ("finish", args.finish),
                                             ("workers", args.workers))
               if v is not None}
    hand = tc.HandModel.default()
    print(f"Basin of convergence: {args.trials} trials (seed {args.seed}), {args.cameras} cameras 160x120, float64, "
          f"{torch.get_num_threads()} threads, success = all joints < 0.5 mm; multistart {options or 'defaults'}")
    for rot, pos in ((4.0, 4.0), (10.0, 10.0)):
        basin(hand, args.trials, rot, pos, args.cameras, args.seed, options)
    if args.skip_binary:
        return 0
    print(f"Binary silhouettes ({min(args.trials, 20)} trials, 4 deg / 4 mm starts):")
    binary(hand, min(args.trials, 20))
    return 0


if __name__ == "__main__":
    sys.exit(main())
