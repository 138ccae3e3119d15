/* Hard-min rasterisation of normalised conics and the per-conic pixel moments of the
 * normal equations, in one pass over each conic's exact row spans (the CPU fast path).
 *
 * The same computation as torchconic.raster.pixel_pairs + rasterize_pairs (tau = 0) and
 * torchconic.jacobian._winner_moments, written as plain loops so that a 3-camera
 * 320x240 frame costs one visit per (conic, pixel) pair instead of a few hundred
 * tensor ops. The arithmetic mirrors the torch path operation by operation, in the
 * tensors' own precision and without contractions (compiled with -ffp-contract=off),
 * so the pixel sets and winners are the same; only the moment sums are accumulated in
 * double. Tested against the torch path in tests/test_cpu_kernel.py.
 *
 * Layout: K = num_images * E conics, conic k belongs to image k / E; images are
 * H x W, row-major, consecutive. Pixel (u, v) of conic k is inside its support when
 * d^T A d <= reach (d = (u, v) - m0, reach = 1 + edge_width).
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define NUM_SUMS 17 /* 12 monomials of (du, dv) of degree 2-4 (times c^2), 5 features (times c r) */

#define DEFINE_KERNEL(T, SUFFIX)                                                                      \
                                                                                                      \
    /* Ceil of the clipped lower end and floor of the clipped upper end of a span (raster.span). */  \
    static void span_##SUFFIX(T lo, T hi, int64_t size, int64_t *first, int64_t *last) {            \
        lo = isnan(lo) ? (T)size : lo;                                                                \
        hi = isnan(hi) ? (T)-1 : hi;                                                                  \
        lo = lo < (T)0 ? (T)0 : (lo > (T)size ? (T)size : lo);                                       \
        hi = hi < (T)-1 ? (T)-1 : (hi > (T)(size - 1) ? (T)(size - 1) : hi);                         \
        *first = (int64_t)ceil(lo);                                                                   \
        *last = (int64_t)floor(hi);                                                                   \
    }                                                                                                 \
                                                                                                      \
    /* Per-conic alpha and d alpha / d s (raster._profile). */                                       \
    static T profile_##SUFFIX(T s, T w, T sat, T *slope) {                                            \
        T alpha;                                                                                      \
        if (w == (T)0) {                                                                              \
            alpha = s > (T)0 ? s : (T)0;                                                              \
            *slope = s > (T)0 ? (T)1 : (T)0;                                                          \
        } else {                                                                                      \
            T ramp = s + w;                                                                           \
            ramp = ramp > (T)0 ? ramp : (T)0;                                                         \
            if (s >= w) {                                                                             \
                alpha = s;                                                                            \
                *slope = (T)1;                                                                        \
            } else {                                                                                  \
                alpha = ramp * ramp / (T)(4 * (double)w);                                             \
                *slope = ramp / (T)(2 * (double)w);                                                   \
            }                                                                                         \
        }                                                                                             \
        if (sat != (T)1) {                                                                            \
            if (alpha < sat) {                                                                        \
                alpha = alpha / sat;                                                                  \
                *slope = *slope / sat;                                                                \
            } else {                                                                                  \
                alpha = (T)1;                                                                         \
                *slope = (T)0;                                                                        \
            }                                                                                         \
        }                                                                                             \
        return alpha;                                                                                 \
    }                                                                                                 \
                                                                                                      \
    /* Visit every pixel of conic k's support: the body sees u, v, du, dv, s, pixel index p. */       \
    typedef struct {                                                                                  \
        T cu, cv, a, b, c, det, ra, inv_a, slope;                                                     \
        int64_t v_lo, v_hi, base;                                                                     \
        int ok;                                                                                       \
    } conic_##SUFFIX;                                                                                 \
                                                                                                      \
    static conic_##SUFFIX setup_##SUFFIX(const T *center, const T *prec, const uint8_t *valid,        \
                                         int64_t k, int64_t E, int64_t H, int64_t W, T reach) {       \
        conic_##SUFFIX q;                                                                             \
        q.cu = center[2 * k];                                                                         \
        q.cv = center[2 * k + 1];                                                                     \
        q.a = prec[4 * k];                                                                            \
        q.b = prec[4 * k + 1];                                                                        \
        q.c = prec[4 * k + 3];                                                                        \
        q.det = q.a * q.c - q.b * q.b;                                                                \
        q.ok = valid[k] && q.det > (T)0 && q.a > (T)0;                                                \
        if (!q.ok) {                                                                                  \
            q.det = (T)1;                                                                             \
            q.a = (T)1;                                                                               \
        }                                                                                             \
        T r = reach * q.a / q.det;                                                                    \
        T half_v = (T)sqrt(r > (T)0 ? r : (T)0);                                                      \
        span_##SUFFIX(q.cv - half_v, q.cv + half_v, H, &q.v_lo, &q.v_hi);                            \
        if (!q.ok) q.v_hi = q.v_lo - 1;                                                               \
        q.slope = q.b / q.a;                                                                          \
        q.ra = reach * q.a;                                                                           \
        q.inv_a = (T)1 / q.a;                                                                         \
        q.base = (k / E) * H * W;                                                                     \
        return q;                                                                                     \
    }                                                                                                 \
                                                                                                      \
    static void row_span_##SUFFIX(const conic_##SUFFIX *q, int64_t v, int64_t W, int64_t *u_lo,        \
                                  int64_t *u_hi, T *dv) {                                             \
        *dv = (T)v - q->cv;                                                                           \
        T rest = q->ra - q->det * *dv * *dv;                                                          \
        T half_u = (T)sqrt(rest > (T)0 ? rest : (T)0) * q->inv_a;                                     \
        T mid = q->cu - q->slope * *dv;                                                               \
        span_##SUFFIX(mid - half_u, mid + half_u, W, u_lo, u_hi);                                    \
    }                                                                                                 \
                                                                                                      \
    /* Render: image = per-pixel max of the conics' alpha, winner = first conic reaching it.         \
     * With target != NULL also: sums (K, 17) of the winners' moments and cost (num_images)        \
     * = sum (target - image)^2 per image. */                                                      \
    void hard_raster_##SUFFIX(int64_t K, int64_t E, int64_t H, int64_t W, const T *center,           \
                              const T *prec, const uint8_t *valid, double reach_d, double edge_d,   \
                              double sat_d, const T *target, T *image, int32_t *winner,             \
                              double *sums, double *cost) {                                         \
        const T reach = (T)reach_d, w = (T)edge_d, sat = (T)sat_d;                                    \
        const int64_t num_images = K / E, P = num_images * H * W;                                    \
        memset(image, 0, sizeof(T) * P);                                                              \
        for (int64_t p = 0; p < P; ++p) winner[p] = -1;                                               \
        for (int64_t k = 0; k < K; ++k) {                                                             \
            conic_##SUFFIX q = setup_##SUFFIX(center, prec, valid, k, E, H, W, reach);                \
            for (int64_t v = q.v_lo; v <= q.v_hi; ++v) {                                              \
                int64_t u_lo, u_hi;                                                                   \
                T dv;                                                                                 \
                row_span_##SUFFIX(&q, v, W, &u_lo, &u_hi, &dv);                                       \
                const int64_t row = q.base + v * W;                                                   \
                for (int64_t u = u_lo; u <= u_hi; ++u) {                                              \
                    T du = (T)u - q.cu;                                                               \
                    T adu = q.a * du + q.b * dv, adv = q.b * du + q.c * dv;                           \
                    T s = (T)1 - (du * adu + dv * adv);                                               \
                    T slope;                                                                          \
                    T alpha = profile_##SUFFIX(s, w, sat, &slope);                                    \
                    if (alpha > image[row + u]) {                                                     \
                        image[row + u] = alpha;                                                       \
                        winner[row + u] = (int32_t)k;                                                 \
                    }                                                                                 \
                }                                                                                     \
            }                                                                                         \
        }                                                                                             \
        if (target == 0) return;                                                                      \
        memset(sums, 0, sizeof(double) * K * NUM_SUMS);                                               \
        for (int64_t k = 0; k < K; ++k) {                                                             \
            conic_##SUFFIX q = setup_##SUFFIX(center, prec, valid, k, E, H, W, reach);                \
            double *out = sums + k * NUM_SUMS;                                                        \
            for (int64_t v = q.v_lo; v <= q.v_hi; ++v) {                                              \
                int64_t u_lo, u_hi;                                                                   \
                T dv;                                                                                 \
                row_span_##SUFFIX(&q, v, W, &u_lo, &u_hi, &dv);                                       \
                const int64_t row = q.base + v * W;                                                   \
                /* dv is constant along the row: accumulate powers of du only, then combine. */       \
                double s0 = 0, s1 = 0, s2 = 0, s3 = 0, s4 = 0, r0 = 0, r1 = 0, r2 = 0;                \
                for (int64_t u = u_lo; u <= u_hi; ++u) {                                              \
                    if (winner[row + u] != k) continue;                                               \
                    T du = (T)u - q.cu;                                                               \
                    T adu = q.a * du + q.b * dv, adv = q.b * du + q.c * dv;                           \
                    T s = (T)1 - (du * adu + dv * adv);                                               \
                    T slope;                                                                          \
                    profile_##SUFFIX(s, w, sat, &slope);                                              \
                    const double c = slope, cr = c * (double)(target[row + u] - image[row + u]);      \
                    const double x = du, c2 = c * c, c2x = c2 * x, c2x2 = c2x * x, crx = cr * x;      \
                    s0 += c2; s1 += c2x; s2 += c2x2; s3 += c2x2 * x; s4 += c2x2 * x * x;              \
                    r0 += cr; r1 += crx; r2 += crx * x;                                               \
                }                                                                                     \
                const double y = dv, y2 = y * y, y3 = y2 * y;                                         \
                out[0] += s4; out[1] += s3 * y; out[2] += s2 * y2; out[3] += s1 * y3; out[4] += s0 * y2 * y2;\
                out[5] += s3; out[6] += s2 * y; out[7] += s1 * y2; out[8] += s0 * y3;                 \
                out[9] += s2; out[10] += s1 * y; out[11] += s0 * y2;                                  \
                out[12] += r2; out[13] += 2 * r1 * y; out[14] += r0 * y2; out[15] += r1; out[16] += r0 * y;\
            }                                                                                         \
        }                                                                                             \
        for (int64_t i = 0; i < num_images; ++i) {                                                    \
            /* Four partial sums: a single accumulator would serialise on the add latency. */         \
            double part[4] = {0, 0, 0, 0};                                                            \
            const T *ti = target + i * H * W, *ai = image + i * H * W;                                \
            int64_t p = 0;                                                                            \
            for (; p + 4 <= H * W; p += 4)                                                            \
                for (int j = 0; j < 4; ++j) {                                                         \
                    double r = (double)ti[p + j] - (double)ai[p + j];                                 \
                    part[j] += r * r;                                                                 \
                }                                                                                     \
            for (; p < H * W; ++p) {                                                                  \
                double r = (double)ti[p] - (double)ai[p];                                             \
                part[0] += r * r;                                                                     \
            }                                                                                         \
            cost[i] = (part[0] + part[1]) + (part[2] + part[3]);                                      \
        }                                                                                             \
    }

DEFINE_KERNEL(float, f32)
DEFINE_KERNEL(double, f64)

/* 3x3 products, row-major, summed left to right (the order the torch path's matmuls use). */
#define DEFINE_LINALG(T, SUFFIX)                                                                      \
    static void mm_##SUFFIX(const T *a, const T *b, T *out) { /* a b */                               \
        for (int r = 0; r < 3; ++r)                                                                   \
            for (int q = 0; q < 3; ++q)                                                               \
                out[3 * r + q] = a[3 * r] * b[q] + a[3 * r + 1] * b[3 + q] + a[3 * r + 2] * b[6 + q]; \
    }                                                                                                 \
    static void mmt_##SUFFIX(const T *a, const T *b, T *out) { /* a b^T */                            \
        for (int r = 0; r < 3; ++r)                                                                   \
            for (int q = 0; q < 3; ++q)                                                               \
                out[3 * r + q] = a[3 * r] * b[3 * q] + a[3 * r + 1] * b[3 * q + 1] + a[3 * r + 2] * b[3 * q + 2]; \
    }                                                                                                 \
    static void mv_##SUFFIX(const T *a, const T *x, T *out) { /* a x */                               \
        for (int r = 0; r < 3; ++r) out[r] = a[3 * r] * x[0] + a[3 * r + 1] * x[1] + a[3 * r + 2] * x[2]; \
    }

DEFINE_LINALG(float, f32)
DEFINE_LINALG(double, f64)

/* Normalised conics of ellipsoids and their field tangents under the 6 world twists: the
 * loop form of torchconic.projection.project_ellipsoid_twists followed by
 * torchconic.jacobian.field_tangents (same formulas, same order of operations; see the
 * docstring there for the derivation). Per (b, c, e): centre (2), precision (a, b, b, c),
 * valid, and W (6, 5). */
#define DEFINE_PROJECTION(T, SUFFIX)                                                                  \
    void project_twists_##SUFFIX(int64_t B, int64_t C, int64_t E, const T *centers, const T *shapes,  \
                                 const T *Kc, const T *Rc, const T *tc, double min_kappa,             \
                                 T *center_out, T *prec_out, uint8_t *valid_out, T *W_out) {          \
        for (int64_t b = 0; b < B; ++b)                                                               \
            for (int64_t c = 0; c < C; ++c) {                                                         \
                const T *K = Kc + 9 * c, *R = Rc + 9 * c, *t = tc + 3 * c;                            \
                for (int64_t e = 0; e < E; ++e) {                                                     \
                    const int64_t i = (b * C + c) * E + e;                                            \
                    const T *ce = centers + 3 * (b * E + e), *Se = shapes + 9 * (b * E + e);          \
                    T x[3], RS[9], S[9];                                                              \
                    mv_##SUFFIX(R, ce, x); /* camera frame: x = R c + t, S = R S_e R^T */             \
                    for (int r = 0; r < 3; ++r) x[r] += t[r];                                         \
                    mm_##SUFFIX(R, Se, RS);                                                           \
                    mmt_##SUFFIX(RS, R, S);                                                           \
                    const T z = x[2];                                                                 \
                    const int in_front = z > (T)0;                                                    \
                    const T zs = in_front ? z : (T)1;                                                 \
                    T mu[2], Kp[9], SKt[9], G[9];                                                     \
                    for (int r = 0; r < 2; ++r)                                                       \
                        mu[r] = (x[0] * K[3 * r] + x[1] * K[3 * r + 1] + x[2] * K[3 * r + 2]) / zs;   \
                    for (int r = 0; r < 9; ++r) Kp[r] = K[r];                                         \
                    Kp[2] -= mu[0];                                                                   \
                    Kp[5] -= mu[1];                                                                   \
                    mmt_##SUFFIX(S, Kp, SKt); /* S K'^T */                                            \
                    mm_##SUFFIX(Kp, SKt, G); /* G = K' S K'^T */                                      \
                    T kappa = zs * zs - G[8];                                                         \
                    int valid = in_front && kappa > (T)min_kappa * zs * zs;                           \
                    if (!valid) kappa = zs * zs;                                                      \
                    const T delta[2] = {-G[2] / kappa, -G[5] / kappa};                                \
                    const T spread[4] = {G[0] / kappa, G[1] / kappa, G[3] / kappa, G[4] / kappa};     \
                    const T cov[4] = {spread[0] + delta[0] * delta[0], spread[1] + delta[0] * delta[1], \
                                      spread[2] + delta[1] * delta[0], spread[3] + delta[1] * delta[1]}; \
                    T det = cov[0] * cov[3] - cov[1] * cov[1];                                        \
                    valid = valid && det > (T)0 && cov[0] > (T)0;                                     \
                    if (!valid) det = (T)1;                                                           \
                    T A[4] = {cov[3] / det, -cov[1] / det, -cov[1] / det, cov[0] / det};              \
                    if (!valid) { A[0] = (T)1; A[1] = A[2] = (T)0; A[3] = (T)1; }                     \
                    center_out[2 * i] = mu[0] + delta[0];                                             \
                    center_out[2 * i + 1] = mu[1] + delta[1];                                         \
                    for (int r = 0; r < 4; ++r) prec_out[4 * i + r] = A[r];                           \
                    valid_out[i] = (uint8_t)valid;                                                    \
                    T *Wi = W_out + 30 * i;                                                           \
                    for (int j = 0; j < 6; ++j) {                                                     \
                        T Wg[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0}, u[3];                                  \
                        if (j < 3) { /* rotation about world axis j: W = [R e_j]_x, u = -W t */       \
                            const T w0 = R[j], w1 = R[3 + j], w2 = R[6 + j];                          \
                            Wg[1] = -w2; Wg[2] = w1; Wg[3] = w2; Wg[5] = -w0; Wg[6] = -w1; Wg[7] = w0; \
                            mv_##SUFFIX(Wg, t, u);                                                    \
                            for (int r = 0; r < 3; ++r) u[r] = -u[r];                                 \
                        } else { /* translation along world axis j - 3: u = R e_(j-3) */               \
                            for (int r = 0; r < 3; ++r) u[r] = R[3 * r + j - 3];                      \
                        }                                                                             \
                        T dx[3], KW[9], N[9], Kdx[3];                                                 \
                        mv_##SUFFIX(Wg, x, dx); /* dx = W x + u */                                    \
                        for (int r = 0; r < 3; ++r) dx[r] += u[r];                                    \
                        mm_##SUFFIX(Kp, Wg, KW);                                                      \
                        mm_##SUFFIX(KW, SKt, N); /* N = -K' W S K'^T + z (K' dx) e3^T */              \
                        for (int r = 0; r < 9; ++r) N[r] = -N[r];                                     \
                        mv_##SUFFIX(Kp, dx, Kdx);                                                     \
                        for (int r = 0; r < 3; ++r) N[3 * r + 2] += z * Kdx[r]; /* z (K' dx) e3^T */  \
                        const T d_kappa = 2 * N[8];                                                   \
                        const T rel = d_kappa / kappa;                                                \
                        T dd[2] = {(N[2] + N[6] - delta[0] * d_kappa) / kappa,                         \
                                   (N[5] + N[7] - delta[1] * d_kappa) / kappa};                        \
                        T dcov[4];                                                                    \
                        dcov[0] = -(N[0] + N[0]) / kappa - spread[0] * rel + dd[0] * delta[0] + dd[0] * delta[0]; \
                        dcov[1] = -(N[1] + N[3]) / kappa - spread[1] * rel + dd[0] * delta[1] + dd[1] * delta[0]; \
                        dcov[2] = -(N[3] + N[1]) / kappa - spread[2] * rel + dd[1] * delta[0] + dd[0] * delta[1]; \
                        dcov[3] = -(N[4] + N[4]) / kappa - spread[3] * rel + dd[1] * delta[1] + dd[1] * delta[1]; \
                        /* dA = -A dcov A */                                                          \
                        T AD[4] = {A[0] * dcov[0] + A[1] * dcov[2], A[0] * dcov[1] + A[1] * dcov[3],   \
                                   A[2] * dcov[0] + A[3] * dcov[2], A[2] * dcov[1] + A[3] * dcov[3]};  \
                        T dA[4] = {-(AD[0] * A[0] + AD[1] * A[2]), -(AD[0] * A[1] + AD[1] * A[3]),     \
                                   -(AD[2] * A[0] + AD[3] * A[2]), -(AD[2] * A[1] + AD[3] * A[3])};    \
                        if (!valid) { dd[0] = dd[1] = (T)0; dA[0] = dA[1] = dA[2] = dA[3] = (T)0; }   \
                        T *Wj = Wi + 5 * j; /* field tangents: [-dA_uu, -dA_uv, -dA_vv, 2 (A dm0)] */ \
                        Wj[0] = -dA[0];                                                               \
                        Wj[1] = -dA[1];                                                               \
                        Wj[2] = -dA[3];                                                               \
                        Wj[3] = 2 * (A[0] * dd[0] + A[1] * dd[1]);                                    \
                        Wj[4] = 2 * (A[2] * dd[0] + A[3] * dd[1]);                                    \
                    }                                                                                 \
                }                                                                                     \
            }                                                                                         \
    }

DEFINE_PROJECTION(float, f32)
DEFINE_PROJECTION(double, f64)

/* The hand's ellipsoids and the world twist of every state parameter acting on each: the loop
 * form of torchconic.hand.HandModel.ellipsoid_twists (eqs 5-9, 11, 34; same formulas). Bones
 * are listed parents first (the hand file's rule), so one pass in order builds the chain. */
#define DEFINE_TWISTS(T, SUFFIX)                                                                      \
    static const double series_##SUFFIX[5][3] = {                                                     \
        {1.0, 1.0, -1.0 / 3}, {-1.0 / 2, -1.0 / 6, 1.0 / 30}, {1.0 / 24, 1.0 / 120, -1.0 / 840},      \
        {-1.0 / 720, -1.0 / 5040, 1.0 / 45360}, {1.0 / 40320, 1.0 / 362880, -1.0 / 3991680}};         \
                                                                                                      \
    void hand_twists_##SUFFIX(int64_t B, int64_t NB, int64_t D, int64_t E, const T *x, const T *rest, \
                              const int64_t *mobile, const int64_t *parents, const T *lengths,       \
                              const int64_t *ebone, const T *etrans, const T *eshape,                \
                              const uint8_t *moves, double series_below, T *centers, T *shapes,     \
                              T *directions, T *work) {                                               \
        const int64_t Dr = D - 3;                                                                     \
        T *rot = work, *rates = work + 9 * NB, *tips = work + 18 * NB, *rv = work + 21 * NB;          \
        T *tw = work + 24 * NB; /* (6, D) */                                                          \
        for (int64_t b = 0; b < B; ++b) {                                                             \
            const T *xb = x + b * D;                                                                  \
            for (int64_t i = 0; i < 3 * NB; ++i) rv[i] = rest[i]; /* rest, mobile entries from x */   \
            for (int64_t s = 0; s < Dr; ++s) rv[mobile[s]] = xb[3 + s];                               \
            for (int64_t n = 0; n < NB; ++n) {                                                        \
                const T *v0 = rv + 3 * n;                                                             \
                const T t2 = v0[0] * v0[0] + v0[1] * v0[1] + v0[2] * v0[2];                           \
                T cs, sn, ds;                                                                         \
                if (t2 < (T)series_below) { /* Taylor series in t^2 (rotations._half_angle_terms) */ \
                    T pw[5] = {(T)1, t2, t2 * t2, t2 * t2 * t2, t2 * t2 * t2 * t2};                   \
                    T acc[3] = {0, 0, 0};                                                             \
                    for (int k = 0; k < 5; ++k)                                                       \
                        for (int m = 0; m < 3; ++m) acc[m] += pw[k] * (T)series_##SUFFIX[k][m];       \
                    cs = acc[0]; sn = acc[1]; ds = acc[2];                                            \
                } else {                                                                              \
                    const T th = (T)sqrt(t2);                                                         \
                    cs = (T)cos(th);                                                                  \
                    sn = (T)sin(th) / th;                                                             \
                    ds = (cs - sn) / t2;                                                              \
                }                                                                                     \
                const T v[3] = {sn * v0[0], sn * v0[1], sn * v0[2]};                                  \
                const T vx[9] = {0, -v[2], v[1], v[2], 0, -v[0], -v[1], v[0], 0};                     \
                T Rl[9], vv[9];                                                                       \
                mm_##SUFFIX(vx, vx, vv);                                                              \
                for (int r = 0; r < 9; ++r) /* R = I + 2 (c [v]x + [v]x^2) (eq. 6, Rodrigues) */      \
                    Rl[r] = (r % 4 == 0 ? (T)1 : (T)0) + 2 * (cs * vx[r] + vv[r]);                    \
                T *W = rates + 9 * n; /* 2 ((c ds + s^2) x x^T + c s I + s [v]x), eqs 37-39 */       \
                const T k1 = cs * ds + sn * sn, k2 = cs * sn;                                         \
                for (int r = 0; r < 3; ++r)                                                           \
                    for (int q = 0; q < 3; ++q)                                                       \
                        W[3 * r + q] = 2 * (k1 * v0[r] * v0[q] + (r == q ? k2 : (T)0) + sn * vx[3 * r + q]); \
                const int64_t p = parents[n];                                                         \
                T *G = rot + 9 * n;                                                                   \
                const T *base = p < 0 ? xb : tips + 3 * p;                                            \
                if (p < 0) {                                                                          \
                    for (int r = 0; r < 9; ++r) G[r] = Rl[r];                                         \
                } else {                                                                              \
                    mm_##SUFFIX(rot + 9 * p, Rl, G); /* eq. (8): R^S_b = R^S_parent R^B_b */          \
                }                                                                                     \
                for (int r = 0; r < 3; ++r) tips[3 * n + r] = base[r] + lengths[n] * G[3 * r + 1]; /* eq. (9) */ \
            }                                                                                         \
            for (int64_t i = 0; i < 6 * D; ++i) tw[i] = (T)0;                                         \
            for (int r = 0; r < 3; ++r) tw[(3 + r) * D + r] = (T)1; /* position: pure translation */  \
            for (int64_t s = 0; s < Dr; ++s) {                                                        \
                const int64_t j = mobile[s] / 3, a = mobile[s] % 3, p = parents[j];                   \
                const T *W = rates + 9 * j, *base = p < 0 ? xb : tips + 3 * p;                        \
                const T w[3] = {W[a], W[3 + a], W[6 + a]};                                            \
                T om[3];                                                                              \
                for (int r = 0; r < 3; ++r) /* omega = R^S_parent w (eq. 34) */                      \
                    om[r] = p < 0 ? w[r] : rot[9 * p + 3 * r] * w[0] + rot[9 * p + 3 * r + 1] * w[1] + rot[9 * p + 3 * r + 2] * w[2]; \
                const T vel[3] = {base[1] * om[2] - base[2] * om[1], base[2] * om[0] - base[0] * om[2], \
                                  base[0] * om[1] - base[1] * om[0]};                                 \
                for (int r = 0; r < 3; ++r) {                                                         \
                    tw[r * D + 3 + s] = om[r];                                                        \
                    tw[(3 + r) * D + 3 + s] = vel[r];                                                 \
                }                                                                                     \
            }                                                                                         \
            for (int64_t e = 0; e < E; ++e) {                                                         \
                const int64_t n = ebone[e];                                                           \
                const T *G = rot + 9 * n, *te = etrans + 3 * e, *Se = eshape + 9 * e;                 \
                T *ce = centers + 3 * (b * E + e), *S = shapes + 9 * (b * E + e), GS[9];              \
                for (int r = 0; r < 3; ++r) /* bone centre = tip - s/2 R e2, plus R t^E */           \
                    ce[r] = tips[3 * n + r] - (T)0.5 * (lengths[n] * G[3 * r + 1])                    \
                            + (G[3 * r] * te[0] + G[3 * r + 1] * te[1] + G[3 * r + 2] * te[2]);       \
                mm_##SUFFIX(G, Se, GS);                                                               \
                mmt_##SUFFIX(GS, G, S);                                                               \
                T *out = directions + (b * E + e) * 6 * D;                                            \
                for (int r = 0; r < 6; ++r)                                                           \
                    for (int64_t s = 0; s < D; ++s) out[r * D + s] = moves[e * D + s] ? tw[r * D + s] : (T)0; \
            }                                                                                         \
        }                                                                                             \
    }

DEFINE_TWISTS(float, f32)
DEFINE_TWISTS(double, f64)
