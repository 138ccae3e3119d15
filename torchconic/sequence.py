"""Whole-sequence refinement: the poses of consecutive frames fitted together under a smoothness prior.

A tracker fits each frame once, from the frames before it. Where the silhouettes leave an
entry open (a finger hidden in every view, or two fingers pressed together) every pose along a
valley of the data term explains the frame equally well, and the frame-by-frame fit keeps
whichever it reaches first; the frames after it, which show the finger again, cannot move it
back. Fitting a window of ``F`` frames at once lets the later frames pull on the earlier ones:

    E(X) = sum_t |target_t - render(x_t)|^2                                   (paper eq. 2, per frame)
         + s^2 sum_t |W (x_{t-1} - 2 x_t + x_{t+1})|^2                        (the smoothness prior)

``X`` is ``(F, D)``, ``W`` a per-entry weight (1 per half-angle radian of rotation and per radian of
joint angle, 1/50 per mm of root position: see :func:`default_weights`) and ``s`` the prior's
strength. The prior penalises acceleration, not motion: a pose that moves at a steady speed
costs nothing, and with no data an entry runs straight between the frames that pin it.

Gauss-Newton on ``E`` (paper eq. 3 for all frames at once) needs each frame's own normal
equations (``model.normal_equations``, one batched call for the window) plus the prior's, whose
``J^T J = s^2 (Dm^T Dm) kron W^2`` couples a frame with the two on either side (``Dm``, the
second-difference operator). The system is block-pentadiagonal, so a banded block Cholesky
solves it in ``O(F D^3)`` (:func:`solve_banded`); :func:`solve_dense` is the plain reference.
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Tuple

import torch
from torch import Tensor

from .errors import TorchconicError
from .solvers import FitOptions

__all__ = ["SequenceFit", "default_weights", "fit_sequence", "prior_cost", "second_difference_gram",
           "solve_banded", "solve_dense"]

# The root position's weight per mm: a turn of one radian moves a hand's fingertips about 50 mm.
POSITION_MM = 50.0
# LM's rejected trials in a row that end the fit (the damping has then grown 4^6 = 4096 times).
MAX_REJECTED = 6
# Marquardt's scaling is clamped below by this share of its largest entry: the solver's own floor.
DIAG_FLOOR = FitOptions.diag_floor
# fit_sequence's settled frames between two that moved, at most, rendered again with them in one call.
RUN_GAP = 2


@dataclasses.dataclass
class SequenceFit:
    """Outcome of :func:`fit_sequence` for one window of ``F`` frames.

    Attributes:
        state: (F, D) the refined poses.
        cost: (F,) each frame's data cost ``|target_t - render(x_t)|^2`` at ``state``.
        prior: the smoothness prior's cost at ``state`` (including its terms with ``fixed`` and ``after``).
        iterations: LM iterations run (accepted and rejected steps).
        converged: whether the relative decrease of ``E`` fell below ``ftol``.
    """

    state: Tensor
    cost: Tensor
    prior: float
    iterations: int
    converged: bool

    @property
    def energy(self) -> float:
        """``E`` at ``state``: the frames' data costs plus the prior's."""
        return float(self.cost.sum()) + self.prior


def default_weights(num_dof: int, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
    """(D,) the prior's per-entry weights: 1 per radian (rotations, joint angles), ``1/50`` per mm
    for the root position (the state's first three entries)."""
    w = torch.ones(num_dof, dtype=dtype, device=device)
    w[:3] /= POSITION_MM
    return w


def second_difference_gram(num_frames: int, fixed: int = 0, dtype: torch.dtype = torch.float64,
                           device=None) -> Tensor:
    """``Dm^T Dm`` over ``fixed + num_frames`` frames (the first ``fixed`` held): (N, N), N = fixed + F.

    ``Dm`` ((N - 2, N)) has rows ``[1, -2, 1]``; its Gram matrix is pentadiagonal (interior rows
    ``[1, -4, 6, -4, 1]``).
    """
    n = fixed + num_frames
    gram = torch.zeros(n, n, dtype=dtype, device=device)
    stencil = torch.tensor([1.0, -2.0, 1.0], dtype=dtype, device=device)
    for i in range(n - 2):
        gram[i:i + 3, i:i + 3] += stencil[:, None] * stencil[None, :]
    return gram


def prior_cost(states: Tensor, weights: Tensor, smoothness: float) -> Tensor:
    """``s^2 sum_t |W (x_{t-1} - 2 x_t + x_{t+1})|^2`` of ``states`` (N, D): a 0-dim tensor."""
    if states.shape[0] < 3:
        return states.new_zeros(())
    acc = states[:-2] - 2 * states[1:-1] + states[2:]
    return smoothness ** 2 * (weights * acc).square().sum()


def solve_dense(blocks: Tensor, gram: Tensor, weights: Tensor, smoothness: float, rhs: Tensor,
                damping: float) -> Optional[Tensor]:
    """Solve ``(A + damping * diag(A)) d = rhs``, ``A = blockdiag(blocks) + s^2 gram kron diag(W^2)``.

    The plain reference of :func:`solve_banded` (a dense ``(F D, F D)`` solve).

    Args:
        blocks: (F, D, D) each frame's data ``J^T J``.
        gram: (F, F) the prior's frame coupling (the free frames' block of
            :func:`second_difference_gram`).
        weights: (D,); smoothness: ``s``.
        rhs: (F, D).
        damping: LM's ``lambda`` (Marquardt's scaling by the diagonal).

    Returns:
        (F, D) the step; None where the damped system is not positive definite (its Cholesky
        factorisation fails: a frame's ``J^T J`` rounded in float32 can be slightly indefinite
        where neither its data nor the prior pins an entry, and a small damping leaves it so).
    """
    F, D = rhs.shape
    A = torch.block_diag(*blocks) + smoothness ** 2 * torch.kron(gram, torch.diag(weights * weights))
    A = A + damping * torch.diag(_scaling(torch.diagonal(A)))
    L, info = torch.linalg.cholesky_ex(A)
    if bool(info):
        return None
    return torch.cholesky_solve(rhs.reshape(F * D, 1), L).reshape(F, D)


def _scaling(diagonal: Tensor) -> Tensor:
    """Marquardt's scaling: the system's diagonal, clamped below by :data:`DIAG_FLOOR` times its
    largest entry, so that an entry no frame sees and no prior term reaches is still damped."""
    return torch.maximum(diagonal, DIAG_FLOOR * diagonal.amax())


def solve_banded(blocks: Tensor, gram: Tensor, weights: Tensor, smoothness: float, rhs: Tensor,
                 damping: float) -> Optional[Tensor]:
    """The system of :func:`solve_dense` by a block Cholesky of bandwidth two (``gram`` pentadiagonal).

    ``A``'s off-diagonal blocks are ``s^2 gram[t, u] W^2`` (diagonal), so each frame's factor
    needs the two before it: ``O(F D^3)`` instead of ``O(F^3 D^3)``. None where a block's
    factorisation fails, as :func:`solve_dense` (checked once, after the loop: one sync).
    """
    F, D = rhs.shape
    w2 = smoothness ** 2 * weights * weights
    diag = blocks + torch.diagonal(gram)[:, None, None] * torch.diag(w2)
    diag = diag + damping * torch.diag_embed(_scaling(torch.diagonal(diag, dim1=-2, dim2=-1)))
    eye = torch.eye(D, dtype=rhs.dtype, device=rhs.device)
    # Per frame t: G[t] = L_tt^{-1}, and the factor's blocks left of it, L_{t,t-1} and L_{t,t-2}.
    G: list = [None] * F
    L1: list = [None] * F
    L2: list = [None] * F
    failed = None
    for t in range(F):
        a = diag[t]
        if t >= 2:  # L_{t,t-2} = A_{t,t-2} L_{t-2,t-2}^{-T}, A_{t,t-2} = s^2 gram[t, t-2] W^2 (diagonal)
            L2[t] = (gram[t, t - 2] * w2)[:, None] * G[t - 2].T
            a = a - L2[t] @ L2[t].T
        if t >= 1:  # L_{t,t-1} = (A_{t,t-1} - L_{t,t-2} L_{t-1,t-2}^T) L_{t-1,t-1}^{-T}
            b = torch.diag(gram[t, t - 1] * w2)
            if t >= 2:
                b = b - L2[t] @ L1[t - 1].T
            L1[t] = b @ G[t - 1].T
            a = a - L1[t] @ L1[t].T
        L, info = torch.linalg.cholesky_ex(a)
        failed = info if failed is None else failed | info
        G[t] = torch.linalg.solve_triangular(L, eye, upper=False)
    if bool(failed):
        return None
    y: list = [None] * F
    for t in range(F):  # L y = rhs
        v = rhs[t]
        if t >= 1:
            v = v - L1[t] @ y[t - 1]
        if t >= 2:
            v = v - L2[t] @ y[t - 2]
        y[t] = G[t] @ v
    x: list = [None] * F
    for t in reversed(range(F)):  # L^T x = y
        v = y[t]
        if t + 1 < F:
            v = v - L1[t + 1].T @ x[t + 1]
        if t + 2 < F:
            v = v - L2[t + 2].T @ x[t + 2]
        x[t] = G[t].T @ v
    return torch.stack(x)


def _runs(mask: Tensor, gap: int = RUN_GAP) -> list:
    """``[(start, stop), ...]``: the runs of True in ``mask`` (F,), joined across gaps of at most
    ``gap`` False (a frame rendered again at its own pose costs less than another call)."""
    runs: list = []
    for t in torch.nonzero(mask).flatten().tolist():
        if runs and t - runs[-1][1] <= gap:
            runs[-1][1] = t + 1
        else:
            runs.append([t, t + 1])
    return [(a, b) for a, b in runs]


def fit_sequence(model, targets: Tensor, init: Tensor, smoothness: float, weights: Optional[Tensor] = None,
                 fixed: Optional[Tensor] = None, after: Optional[Tensor] = None, iterations: int = 10,
                 lower: Optional[Tensor] = None, upper: Optional[Tensor] = None, ftol: float = 1e-6,
                 settle: float = 0.0, solver: str = "banded") -> SequenceFit:
    """Levenberg-Marquardt on a window's poses at once, with the smoothness prior (module docstring).

    Args:
        model: anything with ``normal_equations(x, target) -> (J^T J, J^T r, cost)`` for a batch
            (a :class:`~torchconic.renderer.SilhouetteRenderer`, or one with priors added); the
            window's frames are its batch.
        targets: (F, C, H, W) each frame's silhouettes.
        init: (F, D) the starting poses (e.g. the tracker's).
        smoothness: ``s`` (> 0).
        weights: (D,) the prior's per-entry weights; None: :func:`default_weights`.
        fixed: (K, D), K <= 2, the poses just before the window, held: the prior's terms that
            reach them join the window smoothly to what came before. None: a free start.
        after: (K, D), K <= 2, the poses just after the window, held likewise. None: a free end.
        iterations: LM iterations at most (each one batched linearisation of the window).
        lower, upper: (D,) bounds (the joint limits); every trial is projected into them.
        ftol: stop when an accepted step lowers ``E`` by less than this share.
        settle: a frame whose step moves no entry by more than this (weighted, as the prior:
            radians, or 50 mm of root position per unit) keeps its pose in that iteration, and its
            normal equations are not computed again; 0: every frame moves (plain LM). The
            acceptance test stays exact; only rendering is saved where little moves. A step that
            moves no frame ends the fit, converged: LM would only reject it and damp the next
            step further, which then moves no frame either (measured: 4 of 12 brisk 3-camera
            windows ended on six such rejections).
        solver: ``"banded"`` (:func:`solve_banded`) or ``"dense"`` (:func:`solve_dense`, the reference).

    Returns:
        :class:`SequenceFit`.
    """
    if init.dim() != 2 or targets.shape[0] != init.shape[0]:
        raise TorchconicError(f"fit_sequence: expected init (F, D) and targets (F, C, H, W), got "
                              f"{tuple(init.shape)} and {tuple(targets.shape)}")
    if not smoothness > 0:
        raise TorchconicError(f"fit_sequence: smoothness must be > 0, got {smoothness!r}")
    if solver not in ("banded", "dense"):
        raise TorchconicError(f"fit_sequence: solver must be 'banded' or 'dense', got {solver!r}")
    F, D = init.shape
    solve = solve_banded if solver == "banded" else solve_dense
    fixed = init.new_zeros(0, D) if fixed is None else fixed.to(init)
    after = init.new_zeros(0, D) if after is None else after.to(init)
    for name, held in (("fixed", fixed), ("after", after)):
        if held.dim() != 2 or held.shape[0] > 2 or held.shape[-1] != D:
            raise TorchconicError(f"fit_sequence: {name} must be (K, {D}) with K <= 2, got {tuple(held.shape)}")
    K, free = fixed.shape[0], slice(fixed.shape[0], fixed.shape[0] + F)
    w = (default_weights(D) if weights is None else weights).double().to(init.device)
    gram = second_difference_gram(F + after.shape[0], K, device=init.device)
    free_gram = gram[free, free]
    bounds = [b.to(init) if b is not None else None for b in (lower, upper)]

    def data(x: Tensor, moved: Optional[Tensor] = None, last=None):
        """Each frame's normal equations at ``x``: rendered for the ``moved`` frames (None: all),
        the others' taken from ``last`` (their poses are the same)."""
        if moved is None:
            JtJ, Jtr, cost = model.normal_equations(x, targets)
            return JtJ.double(), Jtr.double(), cost.double()
        JtJ, Jtr, cost = (t.clone() for t in last)
        # Rendered in runs of consecutive frames: slices of the targets, where indexing them would
        # copy every moved frame's images (measured: a quarter of the refinement's time).
        for a, b in _runs(moved):
            parts = model.normal_equations(x[a:b], targets[a:b])
            for whole, part in zip((JtJ, Jtr, cost), parts):
                whole[a:b] = part.double()
        return JtJ, Jtr, cost

    def energy_of(x: Tensor, frames) -> Tuple[Tensor, float]:
        """The free frames' prior gradient ``s^2 (gram X)_t W^2`` (the held frames' terms included) and E."""
        whole = torch.cat([fixed, x, after]).double()
        grad = smoothness ** 2 * (gram @ whole)[free] * (w * w)
        return grad, float(frames[2].sum() + prior_cost(whole, w, smoothness))

    x = init.clone()
    if bounds[0] is not None or bounds[1] is not None:
        x = torch.clamp(x, *bounds)
    frames = data(x)
    prior_grad, energy = energy_of(x, frames)
    damping, steps, rejected, converged = 1e-3, 0, 0, False
    # Each trial is linearised at once (its normal equations carry its cost): an accepted step, the
    # usual case, then needs no second render. A minimum shows as MAX_REJECTED rejections in a row.
    while steps < iterations and not converged and rejected < MAX_REJECTED:
        steps += 1
        step = solve(frames[0], free_gram, w, smoothness, frames[1] - prior_grad, damping)
        if step is None:  # not positive definite at this damping: a rejected step, as the frames' LM
            damping, rejected = damping * 4, rejected + 1
            continue
        step = step.to(x)
        moved = None
        if settle > 0:  # frames the step barely moves stay, and are not rendered again
            moved = (step.abs() * w.to(step)).amax(-1) >= settle
            if not bool(moved.any()):
                converged = True
                break
            step = step * moved[:, None]
        trial = x + step
        if bounds[0] is not None or bounds[1] is not None:
            trial = torch.clamp(trial, *bounds)
        new = data(trial, moved, frames)
        new_grad, new_energy = energy_of(trial, new)
        if new_energy < energy:
            converged = energy - new_energy <= ftol * energy
            x, frames, prior_grad, energy = trial, new, new_grad, new_energy
            damping, rejected = max(damping / 3, 1e-7), 0
        else:
            damping, rejected = damping * 4, rejected + 1
    converged = converged or rejected >= MAX_REJECTED
    prior = float(prior_cost(torch.cat([fixed, x, after]).double(), w, smoothness))
    return SequenceFit(x, frames[2].to(init.dtype), prior, steps, converged)
