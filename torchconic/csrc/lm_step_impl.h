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
