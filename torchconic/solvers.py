"""Batched Gauss-Newton and Levenberg-Marquardt for small dense least squares.

The solver never sees images. It talks to a *model* (see
:class:`LeastSquaresModel`) that, for a batch of ``B`` states ``x`` of ``n``
parameters each, returns the normal equations of the residual
``r = target - f(x)``::

    JtJ, Jtr, cost = model.normal_equations(x, target)   # (B,n,n) (B,n) (B,)
    cost = model.cost(x, target)                         # (B,), cheaper

with ``J = df/dx`` and ``cost = sum r^2`` (no 1/2), so the Gauss-Newton step
of paper eq. (3) is ``x_new = x + solve(JtJ, Jtr)``. ``target`` is passed
through untouched.

All ``B`` problems are solved in one loop. Each has its own damping, its own
accept/reject decision and its own stopping test; a stopped problem's state is
frozen while the others go on. Per iteration there is one host sync (the
"anything still running / anything accepted" flags), one model call for GN
(``normal_equations`` at the new state) and, for LM, ``cost`` at the trial
state plus ``normal_equations`` only when some step was accepted.

On the CPU the LM step itself (damping, the masked system, Cholesky and the two solves) is the
C kernel's loop form (:func:`torchconic.cpu_kernel.lm_step`, in double; a few torch ops cost
more than it for these 26 x 26 systems); the torch ops below are its reference, tested against
it, and the path on CUDA and under autograd.

Example:
    >>> result = fit(model, target, init, method="lm", max_iters=30)
    >>> result.state, result.status
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Callable, Optional, Protocol, Sequence, Tuple

import torch
from torch import Tensor

from . import backend, cpu_kernel
from .check import check_shape
from .errors import TorchconicError

__all__ = ["FitOptions", "FitResult", "FitStatus", "LeastSquaresModel", "fit", "fit_staged"]


class LeastSquaresModel(Protocol):
    """What :func:`fit` needs from a model (duck typed)."""

    def normal_equations(self, x: Tensor, target) -> Tuple[Tensor, Tensor, Tensor]:
        """``x`` (B,n) -> ``JtJ`` (B,n,n), ``Jtr`` (B,n), ``cost`` (B,)."""

    def cost(self, x: Tensor, target) -> Tensor:
        """``x`` (B,n) -> ``cost`` (B,) = sum of squared residuals."""


class FitStatus(IntEnum):
    """Per-problem outcome codes stored in :attr:`FitResult.status`.

    RUNNING: only used inside the loop; never in a returned result.
    CONVERGED: ``ftol`` or ``xtol`` met, or (LM) a step at ``lambda_max`` was
        still rejected, i.e. no nearby improvement exists: a local minimum
        (possibly constrained by the mask or the bounds).
    MAX_ITERATIONS: still improving when ``max_iters`` ran out.
    FAILED: the model returned non-finite values that damping cannot fix
        (non-finite cost or normal equations at the current state, or, for GN,
        at the new state or a failed factorisation). The state is the last
        finite one.
    """

    RUNNING = 0
    CONVERGED = 1
    MAX_ITERATIONS = 2
    FAILED = 3


@dataclass(frozen=True)
class FitOptions:
    """Solver settings.

    Attributes:
        max_iters: loop iterations (accepted plus rejected steps) at most.
        ftol: stop when an accepted step changes the cost by at most
            ``ftol * cost`` (relative decrease; GN uses its absolute value).
        xtol: stop when a successfully computed step is shorter than
            ``xtol * (norm(x) + xtol)`` (LM: also for a rejected step, which
            then means no step of that size helps).
        lambda_init: initial LM damping.
        lambda_up: factor on lambda after a rejected LM step (> 1).
        lambda_down: factor on lambda after an accepted LM step (in (0, 1)).
            Plain multiplicative rule: good steps move toward Gauss-Newton,
            bad ones toward scaled gradient descent.
        lambda_min, lambda_max: lambda is clamped into this range. A step
            rejected at ``lambda_max`` stops the problem as CONVERGED.
        diag_floor: LM scaling ``D = diag(JtJ)`` is clamped below by
            ``diag_floor * max(diag(JtJ))`` so parameters the data cannot see
            are damped instead of making the system singular.
        linearize_trials: LM evaluates ``normal_equations`` (and its cost) at every trial
            state instead of ``cost`` first and ``normal_equations`` once a step is
            accepted: one model call per iteration instead of two when most steps are
            accepted, as in tracking; the iterates are the same.
        gn_ridge: GN Tikhonov term, ``gn_ridge * mean(diag(JtJ))`` added to
            the diagonal (at least ``100 * eps`` of the dtype, so float32
            rank-deficient systems still factorise).
        compact: once some problems have stopped (converged or failed), call the model
            on the rows of the running ones only (of ``x`` and of ``target``, which must
            then be a tensor with B rows); for a model whose rows are independent, as
            every renderer of this library is: the iterates are the same, for less work
            when the problems stop at different iterations (a batch of starts).
    """

    max_iters: int = 20
    ftol: float = 1e-6
    xtol: float = 1e-6
    lambda_init: float = 1e-3
    lambda_up: float = 10.0
    lambda_down: float = 0.1
    lambda_min: float = 1e-10
    lambda_max: float = 1e10
    diag_floor: float = 1e-6
    gn_ridge: float = 1e-9
    linearize_trials: bool = False
    compact: bool = False

    def __post_init__(self) -> None:
        rules = [
            (isinstance(self.max_iters, int) and self.max_iters >= 0, "max_iters must be an int >= 0"),
            (self.ftol >= 0 and self.xtol >= 0, "ftol and xtol must be >= 0"),
            (0 < self.lambda_min <= self.lambda_init <= self.lambda_max,
             "need 0 < lambda_min <= lambda_init <= lambda_max"),
            (self.lambda_up > 1, "lambda_up must be > 1"),
            (0 < self.lambda_down < 1, "lambda_down must be in (0, 1)"),
            (self.diag_floor > 0 and self.gn_ridge >= 0, "need diag_floor > 0 and gn_ridge >= 0"),
        ]
        for ok, message in rules:
            if not ok:
                raise TorchconicError(f"FitOptions: {message}")

    @classmethod
    def from_kwargs(cls, base: Optional["FitOptions"] = None, **kwargs) -> "FitOptions":
        """Build options from keyword arguments (on top of ``base`` if given).

        Raises:
            TypeError: for a key that is not an option, naming it and the known ones.
        """
        known = [f.name for f in dataclasses.fields(cls)]
        for key in kwargs:
            if key not in known:
                raise TypeError(f"unknown option {key!r}; known: {', '.join(known)}")
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)


@dataclass
class FitResult:
    """Outcome of :func:`fit` for ``B`` problems of ``n`` parameters.

    Attributes:
        state: (B, n) final parameters (the last accepted state).
        cost: (B,) sum of squared residuals at ``state``.
        iterations: (B,) long, loop iterations each problem ran (accepted
            plus rejected steps); 0 for a problem that failed at ``init``.
        converged: (B,) bool, ``status == FitStatus.CONVERGED``.
        status: (B,) long, :class:`FitStatus` codes.
        history: (T+1, B) cost after each of the T loop iterations run
            (``history[0]`` is the initial cost); a stopped problem repeats its
            final cost. Non-increasing for LM.
        lambda_: (B,) final LM damping (zeros for GN).
    """

    state: Tensor
    cost: Tensor
    iterations: Tensor
    converged: Tensor
    status: Tensor
    history: Tensor
    lambda_: Tensor


# --- linear algebra ----------------------------------------------------------

def _restrict(JtJ: Tensor, Jtr: Tensor, free: Tensor) -> Tuple[Tensor, Tensor]:
    """Decouple fixed parameters: zero their rows/columns of JtJ (B,n,n) and entries of Jtr (B,n)."""
    A = JtJ.masked_fill(~(free.unsqueeze(-1) & free.unsqueeze(-2)), 0)
    return A, Jtr.masked_fill(~free, 0)


def _lm_shift(A: Tensor, lam: Tensor, opts: FitOptions) -> Tensor:
    """LM diagonal term lambda * D (B,n), D = diag(A) floored relative to its max."""
    d = A.diagonal(dim1=-2, dim2=-1)
    D = torch.maximum(d, opts.diag_floor * d.amax(-1, keepdim=True))
    # An all-zero JtJ has no scale at all; any positive D gives the zero step.
    return lam.unsqueeze(-1) * torch.where(D > 0, D, torch.ones_like(D))


def _gn_shift(A: Tensor, lam: Tensor, opts: FitOptions) -> Tensor:
    """GN Tikhonov term (B,n): tiny ridge relative to the mean diagonal (lam unused)."""
    rel = max(opts.gn_ridge, 100 * torch.finfo(A.dtype).eps)
    ridge = rel * A.diagonal(dim1=-2, dim2=-1).mean(-1, keepdim=True)
    return torch.where(ridge > 0, ridge, torch.ones_like(ridge)).expand(A.shape[:-1])


def _cholesky_step(A: Tensor, g: Tensor, free: Optional[Tensor], shift: Tensor) -> Tuple[Tensor, Tensor]:
    """Solve (A + diag(shift)) delta = g for free entries; fixed entries get delta = 0 (``free`` None:
    all are free, the same result without the masking ops).

    Returns ``delta`` (B,n), zero where the factorisation failed, and ``ok`` (B,) bool.
    """
    # Fixed parameters get a unit diagonal: their decoupled equation is 1 * delta = 0.
    A = A + torch.diag_embed(shift if free is None else torch.where(free, shift, torch.ones_like(shift)))
    L, info = torch.linalg.cholesky_ex(A)
    delta = torch.cholesky_solve(g.unsqueeze(-1), L).squeeze(-1)
    ok = (info == 0) & torch.isfinite(delta).all(-1)
    keep = ok.unsqueeze(-1) if free is None else ok.unsqueeze(-1) & free
    return torch.where(keep, delta, torch.zeros_like(delta)), ok


def _outward(x: Tensor, direction: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """(B,n) bool: parameters sitting on a bound that ``direction`` would push out of the box."""
    return ((x <= lower) & (direction < 0)) | ((x >= upper) & (direction > 0))


def _trial(step_rule: "_Method", JtJ: Tensor, Jtr: Tensor, x: Tensor, lower: Tensor, upper: Tensor,
           free: Optional[Tensor], running: Tensor, lam: Tensor, opts: FitOptions, bounded: bool
           ) -> Tuple[Tensor, Tensor]:
    """One trial state of :func:`fit`'s loop: ``x_trial`` (B,n), the step from ``x`` projected into the
    bounds, and ``ok`` (B,) (a running problem's step succeeded; the others keep ``x``). ``free``: the
    parameters that may move (None: all). The reference of :func:`~torchconic.cpu_kernel.lm_trial`."""
    if bounded and bool(((x <= lower) | (x >= upper)).any()):
        # Active set: a parameter on a bound that the descent direction (Jtr) or, through
        # coupling, the step itself pushes outward is held, so the rest solve the reduced system.
        # (With no parameter on a bound nothing is held: the extra solve is skipped.)
        held = _outward(x, Jtr, lower, upper)
        free = ~held if free is None else free & ~held
        delta, _ = step_rule.step(JtJ, Jtr, free, lam, opts)
        free = free & ~_outward(x, delta, lower, upper)
    delta, ok = step_rule.step(JtJ, Jtr, free, lam, opts)
    ok = ok & running
    return torch.where(ok.unsqueeze(-1), torch.clamp(x + delta, lower, upper), x), ok


@dataclass(frozen=True)
class _Method:
    """What differs between GN and LM: the diagonal term, and whether a step may be rejected."""

    shift: Callable[[Tensor, Tensor, FitOptions], Tensor]
    damped: bool

    def step(self, JtJ: Tensor, Jtr: Tensor, free: Optional[Tensor], lam: Tensor,
             opts: FitOptions) -> Tuple[Tensor, Tensor]:
        """Step (B,n) moving only ``free`` parameters (None: all), and ``ok`` (B,) (factorisation succeeded).

        The LM step on the CPU is the C kernel's loop form of the same (:func:`~torchconic.cpu_kernel.lm_step`,
        in double) where :func:`~torchconic.backend.kernel_applies`; these ops are its reference.
        """
        if self.shift is _lm_shift and backend.kernel_applies(JtJ, Jtr, lam):
            return cpu_kernel.lm_step(JtJ, Jtr, free, lam, opts.diag_floor)
        return self.torch_step(JtJ, Jtr, free, lam, opts)

    def torch_step(self, JtJ: Tensor, Jtr: Tensor, free: Optional[Tensor], lam: Tensor,
                   opts: FitOptions) -> Tuple[Tensor, Tensor]:
        """:meth:`step` in torch ops: the reference of the kernel's step, and the path off the CPU."""
        A, g = (JtJ, Jtr) if free is None else _restrict(JtJ, Jtr, free)
        return _cholesky_step(A, g, free, self.shift(A, lam, opts))


_METHODS = {"lm": _Method(_lm_shift, damped=True), "gn": _Method(_gn_shift, damped=False)}


# --- model calls and inputs --------------------------------------------------

def _normal_equations(model, x: Tensor, target) -> Tuple[Tensor, Tensor, Tensor]:
    JtJ, Jtr, cost = model.normal_equations(x, target)
    B, n = (str(s) for s in x.shape)
    check_shape(JtJ, [B, n, n], "model.normal_equations JtJ")
    check_shape(Jtr, [B, n], "model.normal_equations Jtr")
    check_shape(cost, [B], "model.normal_equations cost")
    return JtJ, Jtr, cost


def _cost(model, x: Tensor, target) -> Tensor:
    cost = model.cost(x, target)
    check_shape(cost, [str(x.shape[0])], "model.cost")
    return cost


class _Rows:
    """The rows of a batch the model is called on: every row, or with :attr:`FitOptions.compact` (and
    B > 1) the running problems' rows of the states and of ``target`` (B, ...), the target's rows
    gathered once per set of rows."""

    def __init__(self, model, target, B: int, compact: bool):
        self.model, self.target, self.B, self.compact = model, target, B, compact and B > 1
        if self.compact and (not isinstance(target, Tensor) or target.dim() == 0 or target.shape[0] != B):
            raise TorchconicError(f"FitOptions.compact: target must be a tensor with the batch's {B} rows")
        self.index, self.rows, self.all = None, target, True

    def select(self, running: Tensor) -> None:
        """With ``compact``, take the rows where ``running`` (B,) bool is True (a host sync; the
        target's rows again only when the set changed); every row otherwise."""
        if not self.compact:
            return
        index = running.nonzero()[:, 0]
        if self.index is not None and torch.equal(index, self.index):
            return
        self.index, self.all = index, index.numel() == self.B
        self.rows = self.target if self.all else self.target.index_select(0, index)

    def equations(self, x: Tensor, current: Tuple[Tensor, Tensor, Tensor]) -> Tuple[Tensor, Tensor, Tensor]:
        """The normal equations at ``x`` (B, n) for the selected rows; the others keep ``current``'s
        and an infinite cost (a trial no problem can accept); no model call when none is selected
        (every problem failed at the iteration's start)."""
        if self.all:
            return _normal_equations(self.model, x, self.target)
        if self.index.numel() == 0:
            return current[0], current[1], self._spread(None, current[2])
        JtJ, Jtr, cost = _normal_equations(self.model, x.index_select(0, self.index), self.rows)
        return (current[0].index_copy(0, self.index, JtJ), current[1].index_copy(0, self.index, Jtr),
                self._spread(cost, current[2]))

    def cost(self, x: Tensor, current: Tensor) -> Tensor:
        """The cost at ``x`` (B, n) for the selected rows, infinite for the others (as :meth:`equations`)."""
        if self.all:
            return _cost(self.model, x, self.target)
        cost = _cost(self.model, x.index_select(0, self.index), self.rows) if self.index.numel() else None
        return self._spread(cost, current)

    def _spread(self, cost: Optional[Tensor], current: Tensor) -> Tensor:
        """(B,) like ``current``: the selected rows' ``cost`` (None: no row selected), infinite elsewhere."""
        full = torch.full_like(current, math.inf)
        return full if cost is None else full.index_copy(0, self.index, cost)


def _all_finite(JtJ: Tensor, Jtr: Tensor, cost: Tensor) -> bool:
    """Whether every entry is known finite without the per-entry test: True only on the CPU.

    One sum of everything, in double: a non-finite entry makes it non-finite, and a finite sum
    proves every entry finite (a float32 sum cannot overflow in double), so the per-entry test
    (a few times dearer, every iteration) runs only when the sum is not finite. Off the CPU the
    answer is False (the per-entry test needs no host sync).
    """
    if JtJ.device.type != "cpu":
        return False
    total = JtJ.sum(dtype=torch.float64) + Jtr.sum(dtype=torch.float64) + cost.sum(dtype=torch.float64)
    return math.isfinite(total.item())


def _finite(JtJ: Tensor, Jtr: Tensor, cost: Tensor) -> Tensor:
    """(B,) bool: the normal equations and cost of each problem are finite."""
    if _all_finite(JtJ, Jtr, cost):
        return torch.ones(cost.shape, dtype=torch.bool)
    return _finite_entries(JtJ, Jtr, cost)


def _finite_entries(JtJ: Tensor, Jtr: Tensor, cost: Tensor) -> Tensor:
    """:func:`_finite`'s per-entry test (B,) bool, for where :func:`_all_finite` already said no."""
    return torch.isfinite(JtJ).all(-1).all(-1) & torch.isfinite(Jtr).all(-1) & torch.isfinite(cost)


def _per_problem(value, shape: Tuple[int, int], name: str, like: Tensor, fill, dtype) -> Tensor:
    """Broadcast an optional (n,) or (B,n) argument to (B,n) on ``like``'s device."""
    if value is None:
        return torch.full(shape, fill, dtype=dtype, device=like.device)
    value = torch.as_tensor(value, device=like.device)
    if (dtype == torch.bool) != (value.dtype == torch.bool):
        raise TorchconicError(f"{name}: expected a {'bool' if dtype == torch.bool else 'floating'} tensor, got {value.dtype}")
    if tuple(value.shape) not in (shape[1:], shape):
        raise TorchconicError(f"{name}: expected shape [{shape[1]}] or [{shape[0]}, {shape[1]}], got {list(value.shape)}")
    return value.to(dtype).expand(shape)


def _prepare(init: Tensor, mask, lower, upper) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Validate inputs; return init clamped into the bounds, mask, lower, upper, all (B,n)."""
    if not isinstance(init, Tensor) or not init.is_floating_point():
        raise TorchconicError(f"init: expected a floating point tensor of shape [B, n], got {getattr(init, 'dtype', type(init).__name__)}")
    check_shape(init, ["B", "n"], "init")
    if not bool(torch.isfinite(init).all()):
        raise TorchconicError("init: must be finite")
    shape = tuple(init.shape)
    mask = _per_problem(mask, shape, "mask", init, True, torch.bool)
    lower = _per_problem(lower, shape, "lower", init, float("-inf"), init.dtype)
    upper = _per_problem(upper, shape, "upper", init, float("inf"), init.dtype)
    if bool((torch.isnan(lower) | torch.isnan(upper) | (lower > upper)).any()):
        raise TorchconicError("lower/upper: need lower <= upper everywhere (no NaN; use -inf/inf for no bound)")
    return torch.clamp(init, lower, upper), mask, lower, upper


# --- the loop ----------------------------------------------------------------

def fit(
    model: LeastSquaresModel,
    target,
    init: Tensor,
    method: str = "lm",
    mask: Optional[Tensor] = None,
    lower: Optional[Tensor] = None,
    upper: Optional[Tensor] = None,
    *,
    options: Optional[FitOptions] = None,
    **kwargs,
) -> FitResult:
    """Minimise ``cost(x) = sum (target - f(x))^2`` for B problems at once.

    Args:
        model: provides ``normal_equations`` and ``cost`` (see :class:`LeastSquaresModel`).
        target: passed to the model untouched.
        init: (B, n) finite starting states (float32/float64, any device).
        method: ``"lm"`` (Levenberg-Marquardt, steps can be rejected) or
            ``"gn"`` (Gauss-Newton, paper eq. (3), every finite step taken).
        mask: optional (n,) or (B, n) bool; only True parameters move, the
            others stay exactly at ``init``.
        lower, upper: optional (n,) or (B, n) bounds (-inf/inf for none).
            ``init`` is clamped into them and every trial state is projected
            into them. A parameter on a bound that the descent direction or
            the step would push outward is held for that step (active set),
            so the remaining ones still reach the constrained optimum.
        options: a :class:`FitOptions`; ``kwargs`` override its fields
            (e.g. ``max_iters=50``).

    Returns:
        :class:`FitResult`.

    Raises:
        TypeError: unknown option name.
        ValueError: bad method, shapes, dtypes, non-finite init, lower > upper.
    """
    opts = FitOptions.from_kwargs(options, **kwargs)
    if method not in _METHODS:
        raise TorchconicError(f"method: expected one of {sorted(_METHODS)}, got {method!r}")
    step_rule = _METHODS[method]
    bounded = lower is not None or upper is not None
    x, mask, lower, upper = _prepare(init, mask, lower, upper)
    B = x.shape[0]
    idx = dict(dtype=torch.long, device=x.device)
    # Python-level knowledge that skips ops without changing a value: whether every parameter may move
    # (no masking of the equations), and below, whether every problem took its step.
    all_free = bool(mask.all())

    rows = _Rows(model, target, B, opts.compact)  # (compact with one problem: nothing to leave out)
    JtJ, Jtr, cost = _normal_equations(model, x, target)
    # Each problem is running, converged or failed (disjoint masks; the status codes at the end).
    running = _finite(JtJ, Jtr, cost)
    failed, converged = ~running, torch.zeros_like(running)
    lam = torch.full((B,), opts.lambda_init if step_rule.damped else 0.0, dtype=x.dtype, device=x.device)
    iterations = torch.zeros(B, **idx)
    history = [cost]

    # LM on the CPU: each trial state is one call into C (cpu_kernel.lm_trial), with dense bounds and mask.
    kernel_trial = step_rule.shift is _lm_shift and backend.kernel_applies(x, JtJ, Jtr, lam)
    if kernel_trial:
        dense_lower, dense_upper, dense_mask = lower.contiguous(), upper.contiguous(), mask.contiguous()
    n_loops = opts.max_iters if bool(running.any()) else 0
    for _ in range(n_loops):
        # LM can accept a state whose normal equations turn out non-finite; no damping fixes that.
        if not _all_finite(JtJ, Jtr, cost):
            bad = running & ~_finite_entries(JtJ, Jtr, cost)
            failed, running = failed | bad, running & ~bad
        iterations += running
        rows.select(running)

        if kernel_trial:  # the same trial as one loop in C (the ops below are its reference)
            x_trial, ok = cpu_kernel.lm_trial(JtJ, Jtr, x, dense_lower, dense_upper, None if all_free else dense_mask,
                                              running, lam, opts.diag_floor, bounded)
        else:
            x_trial, ok = _trial(step_rule, JtJ, Jtr, x, lower, upper, None if all_free else mask, running, lam,
                                 opts, bounded)

        if step_rule.damped and opts.linearize_trials:
            trial = rows.equations(x_trial, (JtJ, Jtr, cost))  # one model call per iteration
            cost_trial = trial[2]
            accepted = ok & (cost_trial < cost)
        elif step_rule.damped:
            trial = None  # normal equations are evaluated only once a step is accepted
            cost_trial = rows.cost(x_trial, cost)
            accepted = ok & (cost_trial < cost)  # NaN/inf trial costs compare False: rejected
        else:
            trial = rows.equations(x_trial, (JtJ, Jtr, cost))
            cost_trial = trial[2]
            accepted = ok & _finite(*trial)

        # (torch.linalg.vector_norm: Tensor.norm's own value, without its dispatch in Python)
        step_norm, x_norm = torch.linalg.vector_norm(x_trial - x, dim=-1), torch.linalg.vector_norm(x, dim=-1)
        small_step = ok & (step_norm <= opts.xtol * (x_norm + opts.xtol))
        small_change = accepted & ((cost - cost_trial).abs() <= opts.ftol * cost)
        done = small_step | small_change
        if step_rule.damped:
            done = done | (running & ~accepted & (lam >= opts.lambda_max))
            lam = torch.where(
                running,
                torch.where(accepted, lam * opts.lambda_down, lam * opts.lambda_up).clamp(opts.lambda_min, opts.lambda_max),
                lam,
            )
            stopped = running & done
            converged, running = converged | stopped, running & ~stopped
        else:
            rejected = running & ~accepted  # GN takes every finite step: one it cannot take fails
            converged = converged | (running & done & ~rejected)
            failed, running = failed | rejected, running & ~(done | rejected)

        # One host sync: whether to go on, and whether some / every problem took its step.
        any_running, any_accepted, all_accepted = torch.stack(
            [running.any(), accepted.any(), accepted.all()]).tolist()
        if all_accepted:
            x, cost = x_trial, cost_trial
        elif any_accepted:
            x = torch.where(accepted.unsqueeze(-1), x_trial, x)
            cost = torch.where(accepted, cost_trial, cost)
        history.append(cost)

        if not any_running:
            break
        if any_accepted:
            if trial is None:
                trial = rows.equations(x, (JtJ, Jtr, cost))
            if all_accepted:
                JtJ, Jtr = trial[0], trial[1]
            else:
                JtJ = torch.where(accepted[:, None, None], trial[0], JtJ)
                Jtr = torch.where(accepted.unsqueeze(-1), trial[1], Jtr)

    status = torch.where(failed, FitStatus.FAILED, torch.where(converged, FitStatus.CONVERGED,
                                                               FitStatus.MAX_ITERATIONS)).to(**idx)
    return FitResult(
        state=x,
        cost=cost,
        iterations=iterations,
        converged=converged,
        status=status,
        history=torch.stack(history),
        lambda_=lam,
    )


class _RememberLast:
    """A model that remembers its last two normal equations, returned again for the same state and target.

    The LM loop evaluates the equations at every trial; the state a stage ends on is usually
    one of the last two evaluated (the last trial, or the one before when that trial was
    rejected), so the next stage starts without a model call; otherwise it makes one.
    """

    def __init__(self, model: LeastSquaresModel):
        self.model = model
        self.last: list = []

    def normal_equations(self, x: Tensor, target):
        for state, seen, equations in self.last:
            if seen is target and state.shape == x.shape and torch.equal(state, x):
                return equations
        equations = self.model.normal_equations(x, target)
        self.last = [(x.clone(), target, equations)] + self.last[:1]
        return equations

    def cost(self, x: Tensor, target) -> Tensor:
        return self.model.cost(x, target)


def fit_staged(
    model: LeastSquaresModel,
    target,
    init: Tensor,
    stages: Sequence[Tuple[Optional[Tensor], int]],
    method: str = "lm",
    lower: Optional[Tensor] = None,
    upper: Optional[Tensor] = None,
    **options,
) -> FitResult:
    """Coarse-to-fine in the parameters: one :func:`fit` per stage, each from the last one's state.

    For an articulated body, first fitting the root (position and orientation)
    with the limbs held, then everything, keeps limbs that start slightly off
    their silhouettes from wandering into a wrong local minimum while the root
    is still misaligned (measured in the README's basin study).

    Args:
        stages: ``(mask, max_iters)`` pairs; ``mask`` as for :func:`fit` (None: all parameters).
        method, lower, upper, options: as for :func:`fit`, shared by all stages.

    Returns:
        :class:`FitResult` of the last stage, with ``iterations`` summed over the
        stages and ``history`` concatenated (T_total + 1, B).
    """
    if not stages:
        raise TorchconicError("fit_staged: need at least one (mask, max_iters) stage")
    model = _RememberLast(model)  # a stage starts where the last one stopped: same equations
    x, iterations, histories, result = init, None, [], None
    for mask, max_iters in stages:
        result = fit(model, target, x, method, mask, lower, upper, **{**options, "max_iters": max_iters})
        x = result.state
        iterations = result.iterations if iterations is None else iterations + result.iterations
        histories.append(result.history if not histories else result.history[1:])
    return dataclasses.replace(result, iterations=iterations, history=torch.cat(histories))
