"""Hypothesis search: the best of several starts per problem (the basin tool).

The paper's hard-edged field (eqs 18-19) gives a limb that misses its silhouette no
gradient, so a local solver (GN / LM, eq. 3) started far from the truth stops in a wrong
minimum. :func:`fit_multistart` widens the basin by brute force, kept cheap in two steps:

1. **Screen.** For every problem, ``hypotheses`` starts (the init itself plus seeded
   perturbations, see :class:`StartSpread`) are scored by the cost alone: one render each,
   no derivatives (``model.cost``; optionally on a coarser model, e.g. a pyramid level).
2. **Refine.** Only the ``keep`` best starts per problem (the init always among them) are
   refined by staged LM (:func:`~torchconic.solvers.fit_staged`: the root first, then
   everything), all problems and starts as one batch (split between ``workers`` threads);
   per problem the lowest final cost wins.

Because the init is always refined, the result is never worse than :func:`fit_staged`
from the init alone with the same stages (to rounding: the batch sizes differ).

Defaults (measured with ``scripts/basin.py``, 3 cameras 160x120, 10 deg / 10 mm start
errors; tuned on a separate trial set): 64 starts, the init and 63 root perturbations of
the size of the start error (+-10 degrees, +-10 mm), the best 4 refined. On the tuning set
(50 trials) 32 starts gave 92%, 64 gave 96%; root perturbations of +-6 or +-15 gave 84% and
88%, jittering the fingers too 88%, a quarter of finger re-seeds 90%: those trial poses are
uniform in +-0.3, not open or closed fists, so finger re-seeds are off by default and
meant for tracking. The screening is cheap (one render per start, about a millisecond
each here) but only a rough predictor of where LM ends, so refining 4 rather than 2
(82-86%) matters more than screening more starts; the LM runs dominate the time
(``finish=2``, only 2 of the 4 through the last stage: 90-98% instead of 96-100% at 60%
of the time). The batch is split between ``workers`` threads (the C kernel and torch
release the GIL): on 2 cores that cut the wall time by 1.4-2x where the second core was
free, and not at all where other processes held it; torch's own intra-op threads make
these small tensors slower, not faster.

Example:
    >>> result = fit_multistart(renderer, target, init, hypotheses=64, keep=4)
    >>> result.state, result.start_index   # (B, 26), (B,): 0 where the init itself won
"""
from __future__ import annotations

import dataclasses
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor

from .check import check_shape
from .errors import TorchconicError
from .solvers import FitResult, fit_staged

__all__ = ["MultistartResult", "SWEEP_LEVELS", "StartSpread", "finger_groups", "finger_levels", "fit_multistart",
           "make_starts", "sweep_fingers"]

# Screening renders at most this many pixels (all starts, cameras) per model call, so that
# expanding the target to (starts, C, H, W) stays within ~128 MB in float64.
_SCREEN_PIXELS = 1 << 24


@dataclass(frozen=True)
class StartSpread:
    """How :func:`fit_multistart` spreads its starts around each problem's init (seeded).

    Start 0 is always the init itself. The other ``hypotheses - 1`` starts are split into
    three kinds by ``finger_share`` and ``uniform_share`` (rounded; the rest are root starts):

    * **root** starts: the init with the root perturbed, uniformly within
      +-``root_rotation_deg`` degrees of rotation angle per root rotation entry (the state
      holds half-angle rotation vectors, eq. 5, so an entry moves by up to half that in
      radians) and +-``root_position_mm`` per position coordinate; every other rotation
      entry is jittered by up to ``joint_rotation_deg`` the same way. A misaligned palm is
      the commonest failure at large start errors (the fingers then lock onto wrong parts
      of the silhouettes), so by default every perturbed start is one.
    * **finger** re-seeds: the init with one finger's flexion entries set to a fraction
      ``level`` of their joint range (``lower + level * (upper - lower)``: 0 open,
      0.5 half, 1 closed) and everything else held; they cycle over fingers, then levels.
      A finger is a chain of mobile bones below the root (see :func:`finger_groups`); its
      flexion entries are those about the axis most of its bones rotate about.
    * **uniform** starts: every non-root entry with finite limits drawn uniformly within
      them, the root at the init (a global search, useful only when the init says little).

    For a model without a hand (no ``model.hand`` with ``root_mask``), every start is
    generic: each parameter perturbed uniformly within +-``generic_scale`` (its own units),
    or drawn within ``lower``/``upper`` for the uniform share.

    The perturbations are drawn once per call from the seed and shared by all problems
    (offsets from each problem's own init), so a batch gives the same result as solving its
    problems one by one.

    Attributes:
        root_rotation_deg: root rotation perturbation, degrees of angle per entry.
        root_position_mm: root position perturbation per coordinate, state units (mm).
        joint_rotation_deg: jitter of the non-root rotation entries on root starts, degrees.
        finger_share: fraction of the perturbed starts that re-seed one finger.
        finger_levels: the flexion levels of the re-seeds, fractions of the joint range.
        uniform_share: fraction of the perturbed starts drawn uniformly within the limits.
        generic_scale: perturbation of every parameter for a model without a hand.
    """

    root_rotation_deg: float = 10.0
    root_position_mm: float = 10.0
    joint_rotation_deg: float = 0.0
    finger_share: float = 0.0
    finger_levels: Tuple[float, ...] = (0.0, 0.5, 1.0)
    uniform_share: float = 0.0
    generic_scale: float = 0.1

    def __post_init__(self) -> None:
        sizes = (self.root_rotation_deg, self.root_position_mm, self.joint_rotation_deg, self.generic_scale)
        if not all(math.isfinite(v) and v >= 0 for v in sizes):
            raise TorchconicError("StartSpread: perturbation sizes must be finite and >= 0")
        shares = (self.finger_share, self.uniform_share)
        if not all(0 <= s <= 1 for s in shares) or sum(shares) > 1:
            raise TorchconicError("StartSpread: finger_share and uniform_share must be in [0, 1], summing to <= 1")
        if not self.finger_levels or not all(0 <= v <= 1 for v in self.finger_levels):
            raise TorchconicError("StartSpread: finger_levels must be a non-empty sequence of fractions in [0, 1]")


@dataclass
class MultistartResult(FitResult):
    """:class:`~torchconic.solvers.FitResult` of each problem's winning start, plus the search.

    Every :class:`FitResult` field (``state``, ``cost``, ``iterations``, ``converged``,
    ``status``, ``history``, ``lambda_``) is that of the winning start's staged LM run, for
    the B problems (``history`` (T+1, B) with T the longest run, a run that stopped earlier
    repeating its final cost), so the result is a drop-in :class:`FitResult`.

    Attributes:
        start_index: (B,) long, which start won (0: the init itself; index into ``starts``).
        starts: (S, B, n) every start of every problem (S = ``hypotheses``, plus any
            ``extra_starts`` after them), clamped into the bounds.
        start_cost: (S, B) the screening cost of every start.
        refined: (K, B) long, the start indices refined by LM (K = ``keep``; row 0 is the init;
            with ``finish`` < K, only ``finish`` of them ran the last stage).
    """

    start_index: Tensor
    starts: Tensor
    start_cost: Tensor
    refined: Tensor


def _hand_of(model: Any):
    """The model's hand if it has one with the needed interface (a SilhouetteRenderer's), else None."""
    hand = getattr(model, "hand", model)
    needed = ("root_mask", "parents", "mobility", "joint_limits", "num_dof")
    return hand if all(hasattr(hand, name) for name in needed) else None


def finger_groups(hand) -> Dict[str, Tensor]:
    """The state entries of each finger, derived from the bone tree (no names parsed).

    A finger is a maximal chain of mobile bones below the root: every mobile non-root bone
    belongs to the finger of its topmost mobile ancestor below an immobile bone or the root
    (for the default hand: ``proximal_thumb`` .. ``proximal_little``, each with its
    intermediate and distal bones, 4 entries apiece).

    Args:
        hand: a :class:`~torchconic.hand.HandModel` (``parents``, ``mobility``, ``bone_names``).

    Returns:
        ``{name of the finger's first bone: (num_dof,) bool mask}``, in state order.
    """
    parents = hand.parents.tolist()
    mobile_bone = hand.mobility.any(-1).tolist()
    entries = hand.mobility.reshape(-1).nonzero().flatten().tolist()  # flat (bone, axis) per rotation entry
    root_entries = hand.root_mask().tolist()
    groups: Dict[str, Tensor] = {}
    for s, flat in enumerate(entries, start=3):
        if root_entries[s]:
            continue
        base = flat // 3
        while parents[base] > 0 and mobile_bone[parents[base]]:
            base = parents[base]
        name = hand.bone_names[base] if hasattr(hand, "bone_names") else str(base)
        mask = groups.setdefault(name, torch.zeros(hand.num_dof, dtype=torch.bool))
        mask[s] = True
    return groups


def _flexion(hand, group: Tensor) -> Tensor:
    """(num_dof,) bool: the group's entries about the axis most of its bones rotate about."""
    entries = hand.mobility.reshape(-1).nonzero().flatten()
    axes = torch.full((hand.num_dof,), -1, dtype=torch.long)
    axes[3:] = entries % 3
    counts = torch.bincount(axes[group], minlength=3)
    return group & (axes == int(counts.argmax()))


def _uniform(lower: Tensor, upper: Tensor, u: Tensor, fallback: Tensor) -> Tensor:
    """``lower + u (upper - lower)`` where both bounds are finite, ``fallback`` elsewhere (shapes broadcast)."""
    finite = torch.isfinite(lower) & torch.isfinite(upper)
    value = torch.where(finite, lower, 0) + u * torch.where(finite, upper - lower, 0)
    return torch.where(finite, value, fallback)


def _limits(hand, lower: Optional[Tensor], upper: Optional[Tensor], n: int) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """(n,) float64 CPU ``lower``, ``upper`` (infinite where None) and the limits re-seeds use: those
    bounds where finite, else the hand's ``joint_limits()`` (no hand: the bounds)."""
    f64 = torch.float64
    lo = torch.full((n,), -math.inf, dtype=f64) if lower is None else torch.as_tensor(lower, dtype=f64).cpu()
    hi = torch.full((n,), math.inf, dtype=f64) if upper is None else torch.as_tensor(upper, dtype=f64).cpu()
    if hand is None:
        return lo, hi, lo, hi
    hand_lo, hand_hi = hand.joint_limits(dtype=f64, device="cpu")
    return lo, hi, torch.where(torch.isfinite(lo), lo, hand_lo), torch.where(torch.isfinite(hi), hi, hand_hi)


def make_starts(model: Any, init: Tensor, hypotheses: int, seed: int = 0, spread: Optional[StartSpread] = None,
                lower: Optional[Tensor] = None, upper: Optional[Tensor] = None) -> Tensor:
    """The starts :func:`fit_multistart` screens (see :class:`StartSpread` for the policy).

    Args:
        model: the model; its ``hand`` (or the model itself, if a hand) decides the policy.
        init: (B, n) the problems' initial states.
        hypotheses: S >= 1 starts per problem, start 0 being the init.
        seed: seeds the perturbations (a private generator; the global RNG is untouched).
        spread: a :class:`StartSpread` (None: the defaults).
        lower, upper: optional (n,) bounds; the starts are clamped into them. Finger and
            uniform starts use them where finite, else the hand's ``joint_limits()``.

    Returns:
        (S, B, n) starts in ``init``'s dtype and device.
    """
    _check_int(hypotheses, "hypotheses", 1)
    spread = spread or StartSpread()
    S, n = hypotheses, check_shape(init, ["B", "n"], "init")["n"]
    gen = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    hand = _hand_of(model)
    lo, hi, limit_lo, limit_hi = _limits(hand, lower, upper, n)

    num_finger = round(spread.finger_share * (S - 1))
    num_uniform = round(spread.uniform_share * (S - 1))
    num_root = S - 1 - num_finger - num_uniform
    base = init.detach().to(f64).cpu()
    # Offsets (root starts) and absolute values (finger, uniform starts) shared by all problems.
    offset = torch.zeros(S, n, dtype=f64)
    absolute = torch.full((S, n), math.nan, dtype=f64)  # NaN: keep the init's (offset) value
    if hand is None:
        offset[1:1 + num_root] = (torch.rand(num_root, n, generator=gen, dtype=f64) * 2 - 1) * spread.generic_scale
        fingers: List[Tensor] = []
    else:
        root = hand.root_mask().cpu()
        position = torch.zeros(n, dtype=torch.bool)
        position[:3] = True
        # Degrees of rotation angle -> half-angle rotation vector entries (eq. 5): dx = angle / 2.
        half_angle = math.radians(spread.root_rotation_deg) / 2, math.radians(spread.joint_rotation_deg) / 2
        scale = torch.where(root, *half_angle)
        scale = torch.where(position, spread.root_position_mm, scale).to(f64)
        offset[1:1 + num_root] = (torch.rand(num_root, n, generator=gen, dtype=f64) * 2 - 1) * scale
        flexions = [_flexion(hand, g) for g in finger_groups(hand).values()]
        fingers = [f & torch.isfinite(limit_lo) & torch.isfinite(limit_hi) for f in flexions]
        fingers = [f for f in fingers if f.any()]
    if fingers:
        combos = [(f, level) for level in spread.finger_levels for f in fingers]
        for j in range(num_finger):
            mask, level = combos[j % len(combos)]
            absolute[1 + num_root + j] = torch.where(mask, limit_lo + level * (limit_hi - limit_lo), math.nan)
    else:  # nothing to re-seed: those starts become perturbed ones
        extra = (torch.rand(num_finger, n, generator=gen, dtype=f64) * 2 - 1)
        offset[1 + num_root:1 + num_root + num_finger] = extra * (spread.generic_scale if hand is None else scale)
    if num_uniform:
        u = torch.rand(num_uniform, n, generator=gen, dtype=f64)
        held = torch.zeros(n, dtype=torch.bool) if hand is None else hand.root_mask().cpu()
        values = _uniform(limit_lo, limit_hi, u, torch.tensor(math.nan, dtype=f64))
        absolute[S - num_uniform:] = torch.where(held, math.nan, values)

    starts = base[None] + offset[:, None]  # (S, B, n)
    starts = torch.where(torch.isnan(absolute[:, None]), starts, absolute[:, None])
    starts = torch.clamp(starts, lo, hi)
    return starts.to(dtype=init.dtype, device=init.device)


def _split(rows: int, workers: int) -> List[slice]:
    """Contiguous row ranges for the workers (none empty)."""
    workers = max(1, min(workers, rows))
    bounds = [round(i * rows / workers) for i in range(workers + 1)]
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]


def _parallel(work, pieces: Sequence[slice], workers: int) -> list:
    """``[work(piece) for piece in pieces]``, on ``workers`` threads (the C kernel and torch release the GIL)."""
    if workers <= 1 or len(pieces) <= 1:
        return [work(p) for p in pieces]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(work, pieces))


def _repeat(target: Tensor, times: int) -> Tensor:
    """(B, ...) -> (times * B, ...), start-major (row ``k * B + b`` is problem ``b``)."""
    return target.repeat(times, *([1] * (target.dim() - 1)))


def _screen(model, target: Tensor, starts: Tensor, workers: int) -> Tensor:
    """(S, B) cost of every start, rendering at most ``_SCREEN_PIXELS`` target values per call."""
    S, B, n = starts.shape
    per_start = max(1, target[0].numel())
    chunk = max(1, _SCREEN_PIXELS // (per_start * B))  # starts per call

    def cost(piece: slice) -> Tensor:
        k = piece.stop - piece.start
        with torch.no_grad():
            return model.cost(starts[piece].reshape(k * B, n), _repeat(target, k)).reshape(k, B)

    pieces = [slice(a, min(a + chunk, S)) for a in range(0, S, chunk)]
    if len(pieces) < workers:  # one call per worker at least
        pieces = _split(S, workers)
    return torch.cat(_parallel(cost, pieces, workers))


def _stack_results(results: List[FitResult]) -> FitResult:
    """Concatenate batch pieces; shorter histories repeat their final cost (as a stopped problem's does)."""
    T = max(r.history.shape[0] for r in results)
    histories = [torch.cat([r.history, r.history[-1:].expand(T - r.history.shape[0], -1)]) for r in results]
    fields = {name: torch.cat([getattr(r, name) for r in results])
              for name in ("state", "cost", "iterations", "converged", "status", "lambda_")}
    return FitResult(history=torch.cat(histories, 1), **fields)


def _pick(cost: Tensor, count: int) -> Tensor:
    """(count, B) long: per problem row 0 (the init's), then the ``count - 1`` other rows of lowest ``cost`` (K, B).

    Non-finite costs rank last. Keeping row 0 is what makes the search never worse than
    the init's own run.
    """
    others = torch.nan_to_num(cost[1:], nan=math.inf).topk(count - 1, dim=0, largest=False).indices + 1
    return torch.cat([torch.zeros_like(cost[:1], dtype=torch.long), others])


def _refine(model, target: Tensor, states: Tensor, stages, workers: int, lower, upper, fit_options) -> FitResult:
    """:func:`fit_staged` of the (K, B, n) ``states`` as K * B start-major rows, split between the workers."""
    K, B, n = states.shape
    rows = states.reshape(K * B, n)

    def run(piece: slice) -> FitResult:
        problem = torch.arange(piece.start, piece.stop, device=states.device) % B
        return fit_staged(model, target[problem], rows[piece], stages, lower=lower, upper=upper, **fit_options)

    return _stack_results(_parallel(run, _split(K * B, workers), workers))


def _check_int(value, name: str, low: int, high: Optional[int] = None) -> None:
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= low and (high is None or value <= high)
    if not ok:
        limit = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise TorchconicError(f"{name}: expected an int {limit}, got {value!r}")


def _bound(value, n: int, name: str, like: Tensor) -> Optional[Tensor]:
    """An optional (n,) bound on ``like``'s device (shared by all problems: starts are shared offsets)."""
    if value is None:
        return None
    value = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if tuple(value.shape) != (n,):
        raise TorchconicError(f"{name}: expected shape [{n}], got {list(value.shape)}")
    return value


def fit_multistart(
    model: Any,
    target: Tensor,
    init: Tensor,
    hypotheses: int = 64,
    seed: int = 0,
    spread: Optional[StartSpread] = None,
    keep: Optional[int] = None,
    finish: Optional[int] = None,
    stages: Optional[Sequence[Tuple[Optional[Tensor], int]]] = None,
    lower: Optional[Tensor] = None,
    upper: Optional[Tensor] = None,
    *,
    screen: Optional[Tuple[Any, Tensor]] = None,
    workers: Optional[int] = None,
    extra_starts: Optional[Tensor] = None,
    **fit_options,
) -> MultistartResult:
    """Fit B problems from several starts each; per problem, keep the lowest final cost.

    Args:
        model: a :class:`~torchconic.solvers.LeastSquaresModel` (e.g. a
            :class:`~torchconic.renderer.SilhouetteRenderer`); its ``hand``, if any, shapes
            the starts and the default stages.
        target: (B, C, H, W) the problems' targets (any (B, ...) tensor the model takes).
        init: (B, n) initial states; always start 0, and always refined.
        hypotheses: S >= 1 starts per problem (S = 1: :func:`fit_staged` from the init).
        seed: seeds the starts (:func:`make_starts`); the same seed gives the same result.
        spread: a :class:`StartSpread` (None: the defaults).
        keep: K in [1, S] starts per problem refined by LM: the init and the K - 1 other
            starts of lowest screening cost (None: ``min(4, S)``).
        finish: F in [1, K]: with F < K and several stages, all K run the early stages
            (the root) and only the init and the F - 1 others of lowest cost then run the
            last one: faster, slightly less robust (None: K, all run every stage).
        stages: ``(mask, max_iters)`` stages of :func:`fit_staged` (None: for a hand, its
            6 root parameters for 10 iterations, then all for 40; else all for 50).
        lower, upper: optional (n,) bounds shared by all problems (e.g. ``hand.joint_limits()``);
            the starts are clamped into them and the LM respects them.
        screen: optional ``(model, target)`` to screen with instead, e.g. a renderer on a
            half-resolution pyramid level and ``kornia.geometry.transform.pyrdown(target)``
            (same batch size B; cheaper, less selective).
        workers: threads that screen and refine slices of the batch in parallel (the C
            kernel and torch release the GIL; the problems are independent, so the result
            does not depend on it). None: ``torch.get_num_threads()`` on the CPU, else 1.
        extra_starts: optional (E, B, n) starts of the caller's own (a tracker's motion
            prediction, earlier poses), screened with the generated ones and placed after
            them: rows S .. S + E - 1 of ``starts`` (clamped into the bounds too).
        fit_options: passed to :func:`fit_staged` (``method``, :class:`~torchconic.solvers.FitOptions` fields).

    Returns:
        :class:`MultistartResult` (a :class:`~torchconic.solvers.FitResult` with B rows, plus
        ``start_index`` (B,), ``starts`` (S + E, B, n), ``start_cost`` (S + E, B), ``refined`` (K, B)).

    Raises:
        TorchconicError: bad ``hypotheses``, ``keep``, ``workers``, ``spread``, bounds, or a
            target whose batch size is not init's; and whatever :func:`fit_staged` raises.
    """
    _check_int(hypotheses, "hypotheses", 1)
    keep = min(4, hypotheses) if keep is None else keep
    _check_int(keep, "keep", 1, hypotheses)
    finish = keep if finish is None else finish
    _check_int(finish, "finish", 1, keep)
    if workers is None:
        workers = torch.get_num_threads() if isinstance(init, Tensor) and init.device.type == "cpu" else 1
    _check_int(workers, "workers", 1)
    if spread is not None and not isinstance(spread, StartSpread):
        raise TorchconicError(f"spread: expected a StartSpread, got {type(spread).__name__}")
    if not isinstance(init, Tensor) or init.dim() != 2 or not init.is_floating_point():
        raise TorchconicError(f"init: expected a floating point tensor of shape [B, n], got "
                              f"{list(init.shape) if isinstance(init, Tensor) else type(init).__name__}")
    B, n = init.shape
    for name, tensor in (("target", target), ("screen target", None if screen is None else screen[1])):
        if tensor is not None and (not isinstance(tensor, Tensor) or tensor.dim() < 1 or tensor.shape[0] != B):
            shape = list(tensor.shape) if isinstance(tensor, Tensor) else type(tensor).__name__
            raise TorchconicError(f"{name}: expected a tensor with batch size {B} (init's), got {shape}")
    lower, upper = _bound(lower, n, "lower", init), _bound(upper, n, "upper", init)
    hand = _hand_of(model)
    if stages is None:
        stages = [(None, 50)] if hand is None else [(hand.root_mask(), 10), (None, 40)]

    starts = make_starts(model, init, hypotheses, seed, spread, lower, upper)  # (S, B, n)
    if extra_starts is not None:
        if not isinstance(extra_starts, Tensor) or extra_starts.dim() != 3 or tuple(extra_starts.shape[1:]) != (B, n):
            shape = list(extra_starts.shape) if isinstance(extra_starts, Tensor) else type(extra_starts).__name__
            raise TorchconicError(f"extra_starts: expected a tensor of shape [E, {B}, {n}], got {shape}")
        extra = extra_starts.to(starts)
        if lower is not None or upper is not None:
            extra = torch.clamp(extra, lower, upper)
        starts = torch.cat([starts, extra])
    screen_model, screen_target = screen if screen is not None else (model, target)
    start_cost = _screen(screen_model, screen_target, starts, workers)
    columns = torch.arange(B, device=init.device)
    refined = _pick(start_cost, keep)  # (K, B) start indices, the init first
    refine = dict(model=model, target=target, workers=workers, lower=lower, upper=upper, fit_options=fit_options)
    if finish < keep and len(stages) > 1:
        # Every kept start through the early stages (the root), then only the best `finish`
        # by their cost there (the init always) through the last, the longest stage.
        first = _refine(states=starts[refined, columns], stages=stages[:-1], **refine)
        go_on = _pick(first.cost.view(keep, B), finish)  # (F, B) rows of `refined`
        second = _refine(states=first.state.view(keep, B, n)[go_on, columns], stages=stages[-1:], **refine)
        T = first.history.shape[0]
        early = first.history.view(T, keep, B)[:, go_on, columns].reshape(T, finish * B)
        result = dataclasses.replace(
            second, iterations=first.iterations.view(keep, B)[go_on, columns].flatten() + second.iterations,
            history=torch.cat([early, second.history[1:]]))
        final = refined[go_on, columns]  # (F, B) start indices
    else:
        result, final = _refine(states=starts[refined, columns], stages=stages, **refine), refined
    cost = torch.nan_to_num(result.cost.view(-1, B), nan=math.inf)
    # Ties go to the earlier row (the init first): argmin returns the first minimum.
    best = cost.argmin(0)
    row = best * B + columns
    return MultistartResult(
        state=result.state[row],
        cost=result.cost[row],
        iterations=result.iterations[row],
        converged=result.converged[row],
        status=result.status[row],
        history=result.history[:, row],
        lambda_=result.lambda_[row],
        start_index=final[best, columns],
        starts=starts,
        start_cost=start_cost,
        refined=refined,
    )


# Flexion levels the finger sweep tries besides its sources (fractions of the joint range,
# 0 open, 1 closed): quarter steps, so that a finger's start is within an eighth of its range
# (10-15 degrees per joint for the default hand) of any flexion.
SWEEP_LEVELS = (0.0, 0.25, 0.5, 0.75, 1.0)


def finger_levels(hand, x: Tensor, levels: Sequence[float] = SWEEP_LEVELS, lower: Optional[Tensor] = None,
                  upper: Optional[Tensor] = None, rest: bool = False) -> Tensor:
    """Every finger of ``x`` re-seeded at every flexion level, one finger at a time: the starts
    :func:`sweep_fingers` screens from one pose, without its greedy mixing.

    Args:
        hand: a :class:`~torchconic.hand.HandModel`.
        x: (1, n) the pose whose fingers are re-seeded; the other fingers and the root stay.
        levels: L flexion fractions in [0, 1] of each entry's range (``lower`` / ``upper`` where
            finite, else the hand's joint limits).
        lower, upper: optional (n,) bounds; the starts are clamped into them.
        rest: also each level with the finger's other entries (its spread) at the rest pose.

    Returns:
        (F * L * (1 + rest), n) starts in ``x``'s dtype and device, finger by finger (state order),
        per finger level by level, each level's with the spread at rest right after it.
    """
    levels = tuple(float(v) for v in levels)
    if not all(0 <= v <= 1 for v in levels):
        raise TorchconicError(f"levels: expected fractions in [0, 1], got {levels}")
    check_shape(x, ["1", str(hand.num_dof)], "x")
    n = hand.num_dof
    lower, upper = _bound(lower, n, "lower", x), _bound(upper, n, "upper", x)
    _, _, limit_lo, limit_hi = _limits(hand, lower, upper, n)
    bounded = torch.isfinite(limit_lo) & torch.isfinite(limit_hi)
    at_rest = hand.rest_state(1, dtype=x.dtype, device=x.device)[0]
    starts = []
    for group in finger_groups(hand).values():
        group = group.to(x.device)
        flexion = (_flexion(hand, group) & bounded).to(x.device)
        for level in levels:
            value = (limit_lo + level * (limit_hi - limit_lo)).to(x)
            start = x.clone()
            start[:, flexion] = value[flexion]
            starts.append(start)
            if rest:
                start = start.clone()
                start[:, group & ~flexion] = at_rest[group & ~flexion]
                starts.append(start)
    starts = torch.cat(starts) if starts else x[:0]
    return torch.clamp(starts, lower, upper) if lower is not None or upper is not None else starts


def sweep_fingers(model: Any, target: Tensor, sources: Tensor, levels: Sequence[float] = SWEEP_LEVELS,
                  lower: Optional[Tensor] = None, upper: Optional[Tensor] = None, passes: int = 1,
                  workers: int = 1, begin: Optional[int] = None, entries: bool = False,
                  rest: bool = False) -> Tuple[Tensor, Tensor]:
    """Per problem, the pose that mixes its sources finger by finger at the lowest cost (greedy, screened).

    A hand whose fingers all moved fast (a fist closing in a few frames) leaves every single
    start wrong somewhere: the previous pose in some fingers, the prediction or the fit in
    others. A finger's ellipsoids move with the root's and that finger's entries only
    (docs/model.md section 6) and fingers overlap little in the image, so with the root held
    the cost is close to a sum of per-finger terms, and a coordinate search over the fingers
    finds the best mix with a few renders per finger instead of one per combination:

    1. start from each problem's source of lowest cost (or the ``begin`` source);
    2. for each finger (:func:`finger_groups`, state order) in turn, screen the current pose
       with that finger's entries taken from every source, and with its flexion entries set to
       every ``level`` of their joint range (as :class:`StartSpread`'s re-seeds); with
       ``entries``, also with each of the finger's bounded entries alone set to every level (one
       wrong joint, or a wrong spread, in an otherwise right finger); with ``rest``, also with
       its flexion entries at every level and its other entries (the spread) at the rest pose's
       (a finger bent on a wrong branch turns sideways to cover its pixels, so the right flexion
       with that wrong spread still costs more); keep the lowest cost (ties: the current pose);
    3. repeat step 2 ``passes`` times.

    Only renders (``model.cost``), no derivatives: ``passes * fingers * (S + L)`` poses per
    problem, plus ``L`` per bounded entry of each finger with ``entries`` (4 for the default
    hand's fingers: ``S + 5 L``), plus ``L`` with ``rest``. The result is a start for LM (e.g. one of
    :func:`fit_multistart`'s ``extra_starts``), never costlier than the best source.

    Args:
        model: a model with ``cost(x, target)`` and a hand (``model.hand``, as a
            :class:`~torchconic.renderer.SilhouetteRenderer`'s).
        target: (B, C, H, W) the problems' targets.
        sources: (S, B, n) S >= 1 poses per problem (e.g. the fit, the prediction, earlier poses).
        levels: L flexion fractions in [0, 1] (may be empty: sources only).
        lower, upper: optional (n,) bounds; candidates are clamped into them, and the levels
            are fractions of them where finite (else of the hand's joint limits).
        passes: rounds over the fingers (>= 1).
        workers: threads the screening renders are split over (the result does not depend on it).
        begin: the source (row of ``sources``) every problem begins at (None: each problem's
            source of lowest cost).
        entries: also set each bounded entry of a finger alone to every level (see step 2).
        rest: also set a finger's flexion to every level with its other entries at the hand's
            rest pose (see step 2).

    Returns:
        ``(state, cost)``: (B, n) the mixed poses, in ``sources``' dtype and device, and (B,)
        their costs.

    Raises:
        TorchconicError: a model without a hand, bad shapes, levels or counts.
    """
    hand = _hand_of(model)
    if hand is None:
        raise TorchconicError("sweep_fingers: the model has no hand (model.hand) to take fingers from")
    if not isinstance(sources, Tensor) or sources.dim() != 3 or not sources.is_floating_point():
        raise TorchconicError(f"sources: expected a floating point tensor of shape [S, B, n], got "
                              f"{list(sources.shape) if isinstance(sources, Tensor) else type(sources).__name__}")
    S, B, n = sources.shape
    if S < 1 or n != hand.num_dof:
        raise TorchconicError(f"sources: expected shape [S >= 1, B, {hand.num_dof}], got {list(sources.shape)}")
    if not isinstance(target, Tensor) or target.dim() < 1 or target.shape[0] != B:
        shape = list(target.shape) if isinstance(target, Tensor) else type(target).__name__
        raise TorchconicError(f"target: expected a tensor with batch size {B} (the sources'), got {shape}")
    levels = tuple(float(v) for v in levels)
    if not all(0 <= v <= 1 for v in levels):
        raise TorchconicError(f"levels: expected fractions in [0, 1], got {levels}")
    _check_int(passes, "passes", 1)
    _check_int(workers, "workers", 1)
    if begin is not None:
        _check_int(begin, "begin", 0, S - 1)
    lower, upper = _bound(lower, n, "lower", sources), _bound(upper, n, "upper", sources)
    _, _, limit_lo, limit_hi = _limits(hand, lower, upper, n)
    if lower is not None or upper is not None:
        sources = torch.clamp(sources, lower, upper)
    columns = torch.arange(B, device=sources.device)
    cost = _screen(model, target, sources, workers)  # (S, B)
    pick = torch.nan_to_num(cost, nan=math.inf).argmin(0) if begin is None else torch.full_like(columns, begin)
    state, best = sources[pick, columns].clone(), cost[pick, columns]
    bounded = torch.isfinite(limit_lo) & torch.isfinite(limit_hi)
    # Per finger, once: its entries, its flexion entries, and its bounded entries (with ``entries``),
    # the masks on the sources' device.
    fingers = [(group.to(sources.device), (_flexion(hand, group) & bounded).to(sources.device),
                (group & bounded).nonzero().flatten().tolist() if entries else [])
               for group in finger_groups(hand).values()]
    L = len(levels)
    values = [(limit_lo + level * (limit_hi - limit_lo)).to(sources) for level in levels]
    at_rest = hand.rest_state(1, dtype=sources.dtype, device=sources.device)[0] if rest else None
    for _ in range(passes):
        for group, flexion, singles in fingers:
            R = L * rest  # rows S + L (1 + len(singles)) + k: the level with the rest of the finger at rest
            candidates = state.expand(S + L * (1 + len(singles)) + R, B, n).clone()
            candidates[:S, :, group] = sources[:, :, group]
            for k, value in enumerate(values):
                candidates[S + k, :, flexion] = value[flexion]
                for j, entry in enumerate(singles):  # rows S + L (1 + j) + k
                    candidates[S + L * (1 + j) + k, :, entry] = value[entry]
                if rest:
                    row = S + L * (1 + len(singles)) + k
                    candidates[row, :, group] = torch.where(flexion, value, at_rest)[group]
            if lower is not None or upper is not None:
                candidates = torch.clamp(candidates, lower, upper)
            c = torch.nan_to_num(_screen(model, target, candidates, workers), nan=math.inf)
            k = c.argmin(0)
            better = c[k, columns] < torch.nan_to_num(best, nan=math.inf)
            state = torch.where(better[:, None], candidates[k, columns], state)
            best = torch.where(better, c[k, columns], best)
    return state, best
