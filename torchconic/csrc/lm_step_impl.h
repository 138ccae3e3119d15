/* The Levenberg-Marquardt step of torchconic.solvers for one real type (the loop form of
 * _Method.step with _lm_shift): included by hard_raster.c once per type, with `real` and
 * SUFFIX(name) defined there. No include guard: the second inclusion is the double copy.
 *
 * Per problem b, with F the free parameters (all when free is NULL):
 *   A = JtJ with the rows and columns outside F zeroed, g = Jtr zeroed outside F,
 *   D_i = max(A_ii, diag_floor * max_j A_jj), shift_i = lam_b * (D_i > 0 ? D_i : 1),
 *   (A + diag(i in F ? shift_i : 1)) delta = g   by Cholesky,
 *   ok_b = the factorisation succeeded (every pivot > 0) and delta is finite; delta = 0 outside F
 *   and where not ok.
 * The torch code does the same in the tensors' dtype with LAPACK; this runs in double, so the
 * step agrees to the rounding of the tensors' dtype (tests/test_solvers.py). */
int SUFFIX(lm_step)(int64_t B, int64_t n, const real *JtJ, const real *Jtr, const uint8_t *free,
                    const real *lam, double diag_floor, real *delta, uint8_t *ok, double *work) {
    double *A = work, *y = work + n * n; /* (n, n) the factor in its lower triangle, (n) */
    for (int64_t b = 0; b < B; ++b) {
        const real *J = JtJ + b * n * n, *g = Jtr + b * n;
        const uint8_t *f = free != 0 ? free + b * n : 0;
        real *out = delta + b * n;
        double dmax = -INFINITY;
        int nan = 0;
        for (int64_t i = 0; i < n; ++i) {
            const double d = (f == 0 || f[i]) ? (double)J[i * n + i] : 0.0;
            if (isnan(d)) nan = 1;
            else if (d > dmax) dmax = d;
        }
        const double floor_d = nan ? NAN : diag_floor * dmax;
        for (int64_t i = 0; i < n; ++i) {
            const int fi = f == 0 || f[i];
            for (int64_t j = 0; j <= i; ++j)
                A[i * n + j] = (fi && (f == 0 || f[j])) ? (double)J[i * n + j] : 0.0;
            if (fi) {
                const double d = A[i * n + i], D = isnan(d) || isnan(floor_d) ? NAN : (d > floor_d ? d : floor_d);
                A[i * n + i] += (double)lam[b] * (D > 0 ? D : 1.0);
            } else {
                A[i * n + i] += 1.0;
            }
            y[i] = fi ? (double)g[i] : 0.0;
        }
        int good = 1;
        for (int64_t j = 0; j < n && good; ++j) { /* A = L L^T, L in place (row j, columns <= j) */
            double diag = A[j * n + j];
            for (int64_t k = 0; k < j; ++k) diag -= A[j * n + k] * A[j * n + k];
            if (!(diag > 0)) { /* not positive definite, or NaN: LAPACK's potrf fails here too */
                good = 0;
                break;
            }
            const double ljj = sqrt(diag);
            A[j * n + j] = ljj;
            for (int64_t i = j + 1; i < n; ++i) {
                double s = A[i * n + j];
                for (int64_t k = 0; k < j; ++k) s -= A[i * n + k] * A[j * n + k];
                A[i * n + j] = s / ljj;
            }
        }
        if (good) {
            for (int64_t i = 0; i < n; ++i) { /* L z = g */
                double s = y[i];
                for (int64_t k = 0; k < i; ++k) s -= A[i * n + k] * y[k];
                y[i] = s / A[i * n + i];
            }
            for (int64_t i = n - 1; i >= 0; --i) { /* L^T delta = z */
                double s = y[i];
                for (int64_t k = i + 1; k < n; ++k) s -= A[k * n + i] * y[k];
                y[i] = s / A[i * n + i];
            }
            for (int64_t i = 0; i < n && good; ++i) good = isfinite((real)y[i]);
        }
        ok[b] = (uint8_t)good;
        for (int64_t i = 0; i < n; ++i) out[i] = (good && (f == 0 || f[i])) ? (real)y[i] : (real)0;
    }
    return 0;
}


/* A parameter on a bound that `direction` would push out of the box (torchconic.solvers._outward). */
static int SUFFIX(outward)(real x, real direction, real lower, real upper) {
    return (x <= lower && direction < 0) || (x >= upper && direction > 0);
}

/* One trial state of torchconic.solvers.fit's LM loop (the loop form of its active set, step and
 * projection), per problem b, with F the parameters of mask_b (all when mask is NULL):
 *   if bounded and some parameter sits on a bound (x <= lower or x >= upper): F loses those that
 *     Jtr pushes outward, a first step is solved on F, and F loses those it pushes outward;
 *   delta, ok_b = lm_step on F; ok_b &= running_b; x_trial_b = ok_b ? clamp(x + delta, lower, upper) : x.
 * The torch loop asks "some parameter on a bound" of the whole batch; a problem with none gets the
 * same step either way (nothing is held), so asking per problem changes no value. x, lower,
 * upper, x_trial (B, n); mask (B, n) or NULL; running, ok (B); work: n * n + 3 n doubles (lm_step's
 * n * n + n, then the step's n reals and the free set's n bytes). Returns 0. */
int SUFFIX(lm_trial)(int64_t B, int64_t n, const real *JtJ, const real *Jtr, const real *x, const real *lower,
                     const real *upper, const uint8_t *mask, const uint8_t *running, const real *lam,
                     double diag_floor, int64_t bounded, real *x_trial, uint8_t *ok, double *work) {
    real *delta = (real *)(work + n * n + n);
    uint8_t *free = (uint8_t *)(delta + n);
    for (int64_t b = 0; b < B; ++b) {
        const real *J = JtJ + b * n * n, *g = Jtr + b * n, *xb = x + b * n, *lo = lower + b * n, *hi = upper + b * n;
        const uint8_t *m = mask != 0 ? mask + b * n : 0;
        int on_bound = 0;
        for (int64_t i = 0; i < n && bounded && !on_bound; ++i) on_bound = xb[i] <= lo[i] || xb[i] >= hi[i];
        const uint8_t *f = m;
        uint8_t good;
        if (on_bound) {
            for (int64_t i = 0; i < n; ++i) free[i] = (m == 0 || m[i]) && !SUFFIX(outward)(xb[i], g[i], lo[i], hi[i]);
            SUFFIX(lm_step)(1, n, J, g, free, lam + b, diag_floor, delta, &good, work);
            for (int64_t i = 0; i < n; ++i) free[i] = free[i] && !SUFFIX(outward)(xb[i], delta[i], lo[i], hi[i]);
            f = free;
        }
        SUFFIX(lm_step)(1, n, J, g, f, lam + b, diag_floor, delta, &good, work);
        ok[b] = (uint8_t)(good && running[b]);
        real *out = x_trial + b * n;
        for (int64_t i = 0; i < n; ++i) {
            if (!ok[b]) {
                out[i] = xb[i];
                continue;
            }
            /* torch.clamp: min(max(v, lo), hi), in std::max / std::min's form */
            const real v = xb[i] + delta[i], above = v < lo[i] ? lo[i] : v;
            out[i] = hi[i] < above ? hi[i] : above;
        }
    }
    return 0;
}
