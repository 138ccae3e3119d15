"""Tests for torchconic.solvers on small toy least-squares models."""
import pytest
import torch
from torch.func import jacrev, vmap

from torchconic.errors import TorchconicError
from torchconic.solvers import FitOptions, FitResult, FitStatus, fit


class ResidualModel:
    """Toy model built from a per-problem residual ``r(x_b, target_b) -> (P,)``.

    Implements the solver protocol: ``J = df/dx = -dr/dx``.
    """

    def __init__(self, residual):
        self.residual = residual
        self.calls = {"normal_equations": 0, "cost": 0}

    def normal_equations(self, x, target):
        self.calls["normal_equations"] += 1
        r = vmap(self.residual)(x, target)
        J = -vmap(jacrev(self.residual))(x, target)
        return J.mT @ J, (J.mT @ r.unsqueeze(-1)).squeeze(-1), (r * r).sum(-1)

    def cost(self, x, target):
        self.calls["cost"] += 1
        r = vmap(self.residual)(x, target)
        return (r * r).sum(-1)


def exp_curve(x, t):
    """y = a * exp(b t) + c for x = (a, b, c)."""
    return x[0] * torch.exp(x[1] * t) + x[2]


def curve_problem(dtype=torch.float64, B=8):
    """B exponential curve fits with different true parameters; returns model, target, truth, init."""
    t = torch.linspace(0, 2, 50, dtype=dtype)
    k = torch.arange(B, dtype=dtype)
    sign = 1 - 2 * (k % 2)  # keep b away from 0, where a and c become indistinguishable
    truth = torch.stack([0.5 + 0.2 * k, sign * (0.4 + 0.1 * k), 0.3 * torch.cos(k)], -1)
    target = vmap(lambda x: exp_curve(x, t))(truth)
    init = truth + torch.tensor([0.2, -0.15, 0.1], dtype=dtype)
    model = ResidualModel(lambda x, y: y - exp_curve(x, t))
    return model, target, truth, init


def rosenbrock(x, _):
    return torch.stack([10 * (x[1] - x[0] ** 2), 1 - x[0]])


def assert_finite(result: FitResult):
    assert torch.isfinite(result.state).all() and torch.isfinite(result.cost).all()
    assert torch.isfinite(result.history).all()


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_curve_fit_recovers_truth(method):
    model, target, truth, init = curve_problem()
    result = fit(model, target, init, method=method, max_iters=50)
    assert result.converged.all(), result.status
    torch.testing.assert_close(result.state, truth, atol=1e-8, rtol=0)
    assert result.iterations.dtype == torch.long and result.status.dtype == torch.long
    T = result.history.shape[0] - 1
    assert result.history.shape == (T + 1, 8) and T == int(result.iterations.max())
    torch.testing.assert_close(result.history[-1], result.cost)
    if method == "lm":
        assert (result.history[1:] <= result.history[:-1]).all()
        assert (result.lambda_ > 0).all()
    else:
        assert (result.lambda_ == 0).all()


def test_lm_evaluates_normal_equations_only_after_accepted_steps():
    model, target, _, init = curve_problem()
    result = fit(model, target, init, method="lm", max_iters=50)
    # One initial evaluation plus at most one per loop iteration.
    assert model.calls["normal_equations"] <= 1 + result.history.shape[0] - 1
    assert model.calls["cost"] == result.history.shape[0] - 1


def test_rosenbrock_lm_reaches_minimum():
    init = torch.tensor([[-1.2, 1.0]], dtype=torch.float64)
    target = torch.zeros(1, 1, dtype=torch.float64)
    result = fit(ResidualModel(rosenbrock), target, init, method="lm", max_iters=100)
    assert result.converged.all()
    torch.testing.assert_close(result.state, torch.ones(1, 2, dtype=torch.float64), atol=1e-8, rtol=0)
    assert (result.history[1:] <= result.history[:-1]).all()


def rank_deficient(x, y):
    """x0 and x1 enter only as a sum (duplicated columns); x3 does not enter at all."""
    t = torch.linspace(-1, 1, 20, dtype=x.dtype)
    return y - ((x[0] + x[1]) * t + x[2] * t**2 + 0 * x[3])


def null_direction_drift(result, init, method, opts=FitOptions()):
    """How far rounding may move the state along a direction ``JtJ`` cannot see, (B,).

    Nothing restrains a step along a null direction but the regularising shift, so the
    rounding of the solve is all that moves the state there: a backward-stable Cholesky solve
    of ``(A + shift) delta = g`` errs by up to about ``n eps |A| |delta| / shift``, and the LAPACK
    kernel a CPU dispatches to decides where in that range it lands. With ``|A| <= n max diag``:
    GN's ridge is ``rel * mean(diag A)`` with ``rel = max(gn_ridge, 100 eps)`` (``|A| / shift <=
    n / rel``); LM's shift is ``lambda * diag A`` with ``lambda >= lambda_init * lambda_down^k``
    after k iterations. Summed over the iterations, each step at most ``|x - x0|`` long here
    (the problem is linear: the first step lands).
    """
    n, eps = init.shape[-1], torch.finfo(init.dtype).eps
    k = result.iterations.to(init.dtype)
    if method == "gn":
        rel = torch.full_like(k, max(opts.gn_ridge, 100 * eps))
    else:
        rel = opts.lambda_init * opts.lambda_down ** k
    return k * n * n * eps / rel * (result.state - init).norm(dim=-1)


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_rank_deficient_model_stays_finite(method):
    t = torch.linspace(-1, 1, 20, dtype=torch.float64)
    target = torch.stack([1.0 * t + 0.5 * t**2, -2.0 * t + 3.0 * t**2])
    init = torch.tensor([[0.0, 0.0, 0.0, 5.0], [1.0, -1.0, 0.0, -3.0]], dtype=torch.float64)
    result = fit(ResidualModel(rank_deficient), target, init, method=method, max_iters=50)
    assert_finite(result)
    assert result.converged.all(), result.status
    torch.testing.assert_close(result.state[:, 0] + result.state[:, 1], torch.tensor([1.0, -2.0], dtype=torch.float64))
    torch.testing.assert_close(result.state[:, 2], torch.tensor([0.5, 3.0], dtype=torch.float64))
    # The invisible parameter has zero rows/columns in JtJ, so it is decoupled and never moves.
    torch.testing.assert_close(result.state[:, 3], init[:, 3], atol=1e-12, rtol=0)
    # Regularised steps split a duplicated direction evenly (minimum-norm-like): x0 - x1 is kept,
    # up to the rounding the regularisation lets through (the bound follows from the shift, not a machine).
    drift = (result.state[:, 0] - result.state[:, 1]) - (init[:, 0] - init[:, 1])
    assert (drift.abs() <= null_direction_drift(result, init, method)).all(), drift

    masked = fit(ResidualModel(rank_deficient), target, init, method=method, mask=torch.tensor([True, True, True, False]))
    assert torch.equal(masked.state[:, 3], init[:, 3])


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_all_zero_jacobian(method):
    target = torch.tensor([[1.0, 2.0], [0.0, 0.0]], dtype=torch.float64)
    model = ResidualModel(lambda x, y: y - 0 * x.sum())
    init = torch.tensor([[0.5, -1.0, 2.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    result = fit(model, target, init, method=method)
    assert_finite(result)
    assert torch.equal(result.state, init)
    assert result.converged.all() and (result.iterations == 1).all()
    torch.testing.assert_close(result.cost, torch.tensor([5.0, 0.0], dtype=torch.float64))


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_problems_are_independent(method):
    model, target, truth, init = curve_problem(B=4)
    init = init.clone()
    init[0] = truth[0]  # already at its optimum
    batched = fit(model, target, init, method=method, max_iters=50)
    assert batched.iterations[0] <= 1 and batched.converged[0]
    assert (batched.iterations[1:] > 1).all()
    assert (batched.history[1:, 0] == batched.history[0, 0]).all()
    for b in range(4):
        alone = fit(model, target[b : b + 1], init[b : b + 1], method=method, max_iters=50)
        torch.testing.assert_close(batched.state[b : b + 1], alone.state, atol=1e-12, rtol=0)
        torch.testing.assert_close(batched.cost[b : b + 1], alone.cost, atol=1e-20, rtol=1e-9)
        assert torch.equal(batched.iterations[b : b + 1], alone.iterations)
        assert torch.equal(batched.status[b : b + 1], alone.status)
        torch.testing.assert_close(batched.lambda_[b : b + 1], alone.lambda_)


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_mask_holds_parameters_exactly(method):
    model, target, truth, init = curve_problem()
    mask = torch.zeros(8, 3, dtype=torch.bool)
    mask[:, 0] = mask[:, 2] = True
    mask[0, 1] = True  # (B, n) masks are per problem
    result = fit(model, target, init, method=method, mask=mask, max_iters=50)
    assert_finite(result)
    assert torch.equal(result.state[~mask], init[~mask])
    assert result.cost[0] < 1e-16  # problem 0 was free to reach the truth
    shared = fit(model, target, init, method=method, mask=torch.tensor([False, True, True]))
    assert torch.equal(shared.state[:, 0], init[:, 0])


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_bounds_are_respected(method):
    model, target, truth, init = curve_problem()
    upper = torch.full((8, 3), float("inf"), dtype=torch.float64)
    upper[:4, 2] = truth[:4, 2] - 0.2  # optimum outside the box for problems 0..3
    lower = torch.tensor([0.0, -2.0, -1.0], dtype=torch.float64)
    start = init.clone()
    start[0, 2] = 10.0  # outside: clamped into the box first
    result = fit(model, target, start, method=method, lower=lower, upper=upper, max_iters=50)
    assert_finite(result)
    assert ((result.state >= lower) & (result.state <= upper)).all()
    assert torch.equal(result.state[:4, 2], upper[:4, 2])
    torch.testing.assert_close(result.state[4:], truth[4:], atol=1e-8, rtol=0)
    # Constrained optimum: same as holding c fixed on its bound and fitting the rest.
    held = start.clone()
    held[:4, 2] = upper[:4, 2]
    ref = fit(model, target[:4], held[:4], method=method, mask=torch.tensor([True, True, False]), max_iters=50)
    torch.testing.assert_close(result.state[:4], ref.state, atol=1e-6, rtol=0)


def test_non_finite_trial_costs_are_rejected():
    """Residual is NaN beyond a > 1.1: LM must back off, GN must stop FAILED at a finite state."""

    def residual(x, y):
        r = y - x[0] * torch.ones_like(y)
        return torch.where(x[0] > 1.1, torch.full_like(r, float("nan")), r)

    target = torch.full((2, 5), 1.0, dtype=torch.float64)
    init = torch.tensor([[-5.0], [0.5]], dtype=torch.float64)
    lm = fit(ResidualModel(residual), target * torch.tensor([[1.0], [1.05]], dtype=torch.float64), init)
    assert_finite(lm)
    torch.testing.assert_close(lm.state[:, 0], torch.tensor([1.0, 1.05], dtype=torch.float64))
    gn = fit(ResidualModel(residual), target * 2, init, method="gn")
    assert_finite(gn)
    assert (gn.status == FitStatus.FAILED).all() and torch.equal(gn.state, init)


def test_non_finite_initial_cost_fails_without_iterating():
    model = ResidualModel(lambda x, y: y - x[0] * torch.log(x[1]) * torch.ones_like(y))
    init = torch.tensor([[1.0, -1.0], [1.0, 1.0]], dtype=torch.float64)
    result = fit(model, torch.zeros(2, 3, dtype=torch.float64), init)
    assert result.status[0] == FitStatus.FAILED and result.iterations[0] == 0
    assert result.status[1] == FitStatus.CONVERGED


def test_max_iterations_status():
    model, target, _, init = curve_problem()
    result = fit(model, target, init, method="gn", max_iters=1)
    assert (result.status == FitStatus.MAX_ITERATIONS).all() and not result.converged.any()
    none = fit(model, target, init, max_iters=0)
    assert torch.equal(none.state, init) and none.history.shape == (1, 8)
    assert (none.iterations == 0).all()


def test_float32():
    model, target, truth, init = curve_problem(dtype=torch.float32)
    for method in ("lm", "gn"):
        result = fit(model, target, init, method=method, max_iters=50)
        assert result.state.dtype == torch.float32 and result.lambda_.dtype == torch.float32
        assert result.converged.all(), (method, result.status)
        torch.testing.assert_close(result.state, truth, atol=1e-3, rtol=0)


def test_options_and_validation():
    model, target, _, init = curve_problem()
    with pytest.raises(TypeError, match="unknown option 'max_iter'; known: max_iters"):
        fit(model, target, init, max_iter=5)
    with pytest.raises(TypeError, match="'lambda_inti'"):
        FitOptions.from_kwargs(lambda_inti=1.0)
    assert FitOptions.from_kwargs(FitOptions(max_iters=3), ftol=0.5) == FitOptions(max_iters=3, ftol=0.5)
    with pytest.raises(ValueError, match="lambda_up"):
        FitOptions(lambda_up=0.5)
    with pytest.raises(ValueError, match="method"):
        fit(model, target, init, method="newton")
    with pytest.raises(ValueError, match="init"):
        fit(model, target, init[0])
    with pytest.raises(ValueError, match="finite"):
        fit(model, target, init.index_fill(1, torch.tensor([0]), float("nan")))
    with pytest.raises(ValueError, match="mask"):
        fit(model, target, init, mask=torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask"):
        fit(model, target, init, mask=torch.ones(3))
    with pytest.raises(ValueError, match="lower"):
        fit(model, target, init, lower=torch.zeros(2, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="lower <= upper"):
        fit(model, target, init, lower=torch.ones(3, dtype=torch.float64), upper=torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="JtJ"):
        bad = ResidualModel(model.residual)
        bad.normal_equations = lambda x, y: (torch.zeros(8, 3), torch.zeros(8, 3), torch.zeros(8))
        fit(bad, target, init)


def test_linearize_trials_gives_the_same_iterates():
    model, target, _, init = curve_problem()
    plain = fit(model, target, init, method="lm", max_iters=15)
    calls_before = dict(model.calls)
    fused = fit(model, target, init, method="lm", max_iters=15, linearize_trials=True)
    assert torch.allclose(plain.state, fused.state, atol=1e-12)
    assert torch.allclose(plain.history, fused.history, atol=1e-12)
    assert model.calls["cost"] == calls_before["cost"]  # one normal_equations call per iteration, no cost


def test_fit_staged_reuses_the_equations_where_the_last_stage_stopped():
    from torchconic.solvers import fit_staged

    model, target, _, init = curve_problem()
    mask = torch.tensor([True, True, False])
    staged = fit_staged(model, target, init, [(mask, 4), (None, 6)], linearize_trials=True)
    staged_calls = model.calls["normal_equations"]
    first = fit(model, target, init, mask=mask, max_iters=4, linearize_trials=True)
    second = fit(model, target, first.state, max_iters=6, linearize_trials=True)
    separate_calls = model.calls["normal_equations"] - staged_calls
    assert torch.equal(staged.state, second.state) and torch.equal(staged.cost, second.cost)
    assert staged_calls == separate_calls - 1  # the second stage's first evaluation is the last one of the first


def _step_cases(dtype, B=6, n=9):
    """Normal equations of B problems (SPD, one singular, one not finite), free masks, dampings."""
    gen = torch.Generator().manual_seed(11)
    J = torch.randn(B, 3 * n, n, generator=gen, dtype=torch.float64)
    JtJ = J.transpose(1, 2) @ J
    JtJ[1, :, 4] = JtJ[1, 4, :] = 0.0  # a parameter the data cannot see: only the damping holds it
    JtJ[2, 0, 0] = float("nan")
    Jtr = torch.randn(B, n, generator=gen, dtype=torch.float64)
    free = torch.rand(B, n, generator=gen) > 0.3
    lam = torch.tensor([1e-3, 1e-2, 1.0, 1e-6, 10.0, 1e-3], dtype=torch.float64)[:B]
    return JtJ.to(dtype), Jtr.to(dtype), free, lam.to(dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("masked", [False, True])
def test_the_kernel_lm_step_is_the_torch_step(dtype, masked):
    """The C kernel's LM step (in double) against the solver's torch ops (its reference), free
    masks, an unseen parameter and a non-finite system included: the same ok flags, zeros where
    fixed, and steps equal to the rounding of the dtype times the systems' conditioning."""
    from torchconic import backend, cpu_kernel
    from torchconic.solvers import _METHODS

    if not cpu_kernel.available():
        pytest.skip("no C kernel")
    JtJ, Jtr, free, lam = _step_cases(dtype)
    free = free if masked else None
    opts = FitOptions()
    got, ok = cpu_kernel.lm_step(JtJ, Jtr, free, lam, opts.diag_floor)
    with backend.torch_only():
        want, want_ok = _METHODS["lm"].step(JtJ, Jtr, free, lam, opts)
    assert torch.equal(ok, want_ok) and not bool(ok[2]) and bool(ok[[0, 1, 3, 4, 5]].all())
    if free is not None:
        assert bool((got[~free] == 0).all())
    assert bool((got[2] == 0).all())
    # The damped systems' condition numbers, times the dtype's rounding: the bound on either solve's error.
    A = JtJ.double() + torch.diag_embed(lam.double()[:, None] * JtJ.double().diagonal(dim1=-2, dim2=-1).clamp_min(1e-6))
    rows = [0, 1, 3, 4, 5]
    cond = torch.linalg.cond(A[rows])
    scale = want[rows].double().abs().amax(-1)
    bound = 50 * torch.finfo(dtype).eps * cond * scale
    assert bool(((got[rows].double() - want[rows].double()).abs().amax(-1) <= bound).all())


def test_the_kernel_step_leaves_fits_where_the_torch_step_takes_them():
    """A whole LM fit with the kernel's step and with the torch step: the same solution to rounding."""
    from torchconic import backend

    model, target, _, init = curve_problem()
    lower = torch.full((init.shape[1],), -5.0, dtype=init.dtype)
    a = fit(model, target, init, method="lm", lower=lower, max_iters=60)
    with backend.torch_only():
        b = fit(model, target, init, method="lm", lower=lower, max_iters=60)
    assert torch.equal(a.status, b.status)
    torch.testing.assert_close(a.state, b.state, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_kernel_trial_is_the_loops_torch_trial_to_the_bit(dtype):
    """cpu_kernel.lm_trial (the active set, the step and the projection as one loop) against the
    loop's own ops around the same step (solvers._trial): parameters on either bound, masks or none,
    stopped problems, a singular and an all-zero system, bounded or not. The same C step and the
    same elementwise float ops, so the same bits, not a tolerance."""
    from torchconic import cpu_kernel
    from torchconic.solvers import _METHODS, _trial

    if not cpu_kernel.available():
        pytest.skip("no C kernel")
    gen = torch.Generator().manual_seed(3)
    opts = FitOptions()
    JtJ, Jtr, free, lam = _step_cases(dtype)
    JtJ[2] = torch.nan_to_num(JtJ[2])  # finite, so its step runs
    JtJ[3] = 0.0  # no scale at all
    B, n = Jtr.shape
    held = 0
    for case in range(24):
        lower = -torch.rand(B, n, generator=gen, dtype=dtype)
        upper = torch.rand(B, n, generator=gen, dtype=dtype)
        x = lower + torch.rand(B, n, generator=gen, dtype=dtype) * (upper - lower)
        on = torch.rand(B, n, generator=gen) < 0.25
        x = torch.where(on & (torch.rand(B, n, generator=gen) < 0.5), lower, torch.where(on, upper, x))
        mask = None if case % 3 == 0 else free
        running = torch.rand(B, generator=gen) < 0.8
        bounded = case % 4 != 0
        want = _trial(_METHODS["lm"], JtJ, Jtr, x, lower, upper, mask, running, lam, opts, bounded)
        got = cpu_kernel.lm_trial(JtJ, Jtr, x, lower, upper, mask, running, lam, opts.diag_floor, bounded)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
        assert torch.equal(got[0][~got[1]], x[~got[1]]) and bool(((got[0] >= lower) & (got[0] <= upper)).all())
        held += int(bounded and bool(got[1].any()) and bool((got[0] == x)[on].any()))
    assert held > 0  # some parameter on a bound was held there


def test_finite_is_per_problem_and_exact():
    """_finite's quick sum gives the per-entry answer: a NaN or inf marks only its problem, and finite
    entries whose sum overflows (float64 near its max) are still finite."""
    from torchconic.solvers import _finite

    JtJ, Jtr, cost = torch.zeros(3, 4, 4, dtype=torch.float64), torch.zeros(3, 4, dtype=torch.float64), \
        torch.ones(3, dtype=torch.float64)
    assert _finite(JtJ, Jtr, cost).tolist() == [True, True, True]
    JtJ[1, 2, 3], Jtr[2, 0] = float("nan"), float("-inf")
    assert _finite(JtJ, Jtr, cost).tolist() == [True, False, False]
    big = torch.full((2, 4, 4), 1.5e308, dtype=torch.float64)
    assert _finite(big, torch.zeros(2, 4, dtype=torch.float64), torch.ones(2, dtype=torch.float64)).all()
    assert _finite(JtJ.float(), Jtr.float(), cost.float()).tolist() == [True, False, False]


@pytest.mark.parametrize("method,linearize", [("lm", True), ("lm", False), ("gn", False)])
def test_compact_gives_the_same_iterates_on_the_running_rows(method, linearize):
    """compact: once problems stop, the model sees only the running rows (of the states and of the
    target), and each problem takes the same steps: the same results up to the rounding of the toy
    model's batched products (a float64 matmul of another batch size), as each problem alone
    (test_problems_are_independent)."""
    model, target, truth, init = curve_problem(B=6)
    init = init.clone()
    init[0], init[3] = truth[0], truth[3]  # at their optimum: they stop at once
    init[4] = truth[4] + torch.tensor([2.0, -1.0, 3.0], dtype=torch.float64)  # a longer way
    plain = fit(model, target, init, method=method, max_iters=40, linearize_trials=linearize)
    rows = []
    counting = ResidualModel(model.residual)
    for name in ("normal_equations", "cost"):
        call = getattr(counting, name)
        setattr(counting, name, lambda x, y, call=call: (rows.append(x.shape[0]), call(x, y))[1])
    compact = fit(counting, target, init, method=method, max_iters=40, linearize_trials=linearize, compact=True)
    for key in ("iterations", "status", "lambda_"):
        assert torch.equal(getattr(plain, key), getattr(compact, key)), key
    torch.testing.assert_close(plain.state, compact.state, atol=1e-12, rtol=0)
    torch.testing.assert_close(plain.history, compact.history, atol=1e-20, rtol=1e-9)
    assert len(set(plain.iterations.tolist())) > 1  # the problems stop at different iterations
    assert rows[0] == 6 and min(rows) < 6 and sorted(rows, reverse=True) == rows  # fewer rows as they stop


def test_compact_needs_the_targets_rows():
    model, target, _, init = curve_problem(B=3)
    with pytest.raises(TorchconicError, match="compact: target must be a tensor with the batch's 3 rows"):
        fit(model, target[:1], init, compact=True)
    with pytest.raises(TorchconicError, match="compact"):
        fit(model, (target,), init, compact=True)


def test_compact_calls_the_model_on_no_rows_when_none_runs():
    """Every problem failed at an iteration's start: the compact rows call nothing and offer no trial."""
    from torchconic.solvers import _Rows

    model, target, _, init = curve_problem(B=3)
    rows = _Rows(model, target, 3, compact=True)
    rows.select(torch.zeros(3, dtype=torch.bool))
    current = model.normal_equations(init, target)
    calls = dict(model.calls)
    JtJ, Jtr, cost = rows.equations(init, current)
    assert torch.equal(JtJ, current[0]) and torch.equal(Jtr, current[1]) and torch.isinf(cost).all()
    assert torch.isinf(rows.cost(init, current[2])).all() and model.calls == calls
    rows.select(torch.tensor([False, True, False]))
    JtJ, _, cost = rows.equations(init + 0.1, current)
    assert torch.isinf(cost[[0, 2]]).all() and torch.isfinite(cost[1]) and torch.equal(JtJ[0], current[0][0])
