/* The learning path's kernels for one real type: the hard or soft field of normalised conics
 * (field_raster) and its vector-Jacobian product (field_vjp), threaded over the images.
 * Included by hard_raster.c after hard_raster_impl.h (whose setup, row_span and profile it
 * uses), once per type, with `real`, SUFFIX(name) and EXP (expf or exp) defined there.
 *
 * The same computation as torchconic.raster.rasterize_pairs over the pairs of
 * torchconic.raster.pixel_pairs (the same exact row spans), and the backward of its
 * _CulledRaster: per conic k the five sums
 *     out[k] = sum over k's pairs of g_p coeff_p psi(d),  psi = [du^2, 2 du dv, dv^2, du, dv],
 * with g the incoming gradient of the image and coeff = d image[p] / d s (eqs 22-23), from
 * which d loss / d m0 = 2 A (out_3, out_4) and d loss / d A = -[[out_0, out_1 / 2], [out_1 / 2,
 * out_2]], or any tangents W (ds/dx = psi . W[x]) give d loss / dx = W out.
 *
 * Soft mode (tau > 0) in one pass per pair: the pixel keeps its running max m, and the sums
 * num = sum a w and den = sum w of the weights w = a^2 exp((a - m) / tau) relative to it; a pair
 * above m rescales both by exp((m - a) / tau) and becomes the max. The weight of a pair below
 * the final max by more than `margin` is at most exp(-margin / tau) of the max's own; the
 * caller picks margin = tau ln(1 / u) (u the type's unit roundoff, cpu_kernel.soft_margin), so
 * such pairs change alpha and coeff by less than the rounding of the sums: they are left out
 * (no exp), in the forward below the running max and in the backward below the final one
 * (a subset of the forward's: the running max never exceeds the final one).
 */

typedef struct {
    int64_t E, H, W;
    const real *center, *prec;
    const uint8_t *valid;
    real reach, edge, sat, tau, margin;
    real *image;     /* (num_images, H, W) alpha */
    real *top, *den; /* soft: (num_images, H, W) the largest alpha and the sum of the weights */
} SUFFIX(field_job);

static void SUFFIX(field_image)(const void *arg, int64_t i) {
    const SUFFIX(field_job) *J = (const SUFFIX(field_job) *)arg;
    /* Locals, not J's fields: a store to a real array could alias a real field of J, and the
     * compiler would reload every field after every store. */
    const int64_t E = J->E, H = J->H, W = J->W, HW = H * W, first = i * HW;
    const real edge = J->edge, sat = J->sat, tau = J->tau, margin = J->margin, reach = J->reach;
    const real inv_tau = tau != (real)0 ? (real)(1.0 / (double)tau) : (real)0; /* a product, not a division, per pair */
    const real *center = J->center, *prec = J->prec;
    const uint8_t *valid = J->valid;
    real *restrict image = J->image, *restrict top = J->top, *restrict den = J->den;
    memset(image + first, 0, sizeof(real) * HW);
    if (tau != (real)0) {
        memset(top + first, 0, sizeof(real) * HW);
        memset(den + first, 0, sizeof(real) * HW);
    }
    for (int64_t k = i * E; k < (i + 1) * E; ++k) {
        const SUFFIX(conic) q = SUFFIX(setup)(center, prec, valid, k, E, H, W, reach);
        for (int64_t v = q.v_lo; v <= q.v_hi; ++v) {
            int64_t u_lo, u_hi;
            real dv;
            SUFFIX(row_span)(&q, v, W, &u_lo, &u_hi, &dv);
            real *restrict img = image + q.base + v * W;
            if (tau == (real)0) { /* the first conic reaching the max keeps it (strictly greater) */
                for (int64_t u = u_lo; u <= u_hi; ++u) {
                    real du;
                    const real s = SUFFIX(pixel_s)(&q, u, dv, &du);
                    real slope;
                    real alpha = SUFFIX(profile)(s, edge, sat, &slope);
                    if (alpha > img[u]) img[u] = alpha;
                }
                continue;
            }
            real *restrict tp = top + q.base + v * W, *restrict dn = den + q.base + v * W;
            for (int64_t u = u_lo; u <= u_hi; ++u) {
                real du;
                const real s = SUFFIX(pixel_s)(&q, u, dv, &du);
                real slope;
                real alpha = SUFFIX(profile)(s, edge, sat, &slope);
                if (!(alpha > (real)0)) continue; /* weight a^2 exp(..) = 0 */
                const real m = tp[u];
                if (alpha > m) { /* the new max: rescale the sums to it, its own exp is 1 */
                    if (m > (real)0) { /* else the sums are 0: no exp (most pairs, the first at their pixel) */
                        const real f = EXP((m - alpha) * inv_tau);
                        img[u] *= f;
                        dn[u] *= f;
                    }
                    img[u] += alpha * (alpha * alpha);
                    dn[u] += alpha * alpha;
                    tp[u] = alpha;
                } else if (alpha >= m - margin) {
                    const real w = alpha * alpha * EXP((alpha - m) * inv_tau);
                    img[u] += alpha * w; /* num, divided by den below */
                    dn[u] += w;
                }
            }
        }
    }
    if (tau != (real)0)
        for (int64_t p = first; p < first + HW; ++p) image[p] = den[p] > (real)0 ? image[p] / den[p] : (real)0;
}

/* Render num_images images of E conics each: image, and in soft mode (tau > 0) top and den.
 * center (K, 2), prec (K, 2, 2), valid (K) with K = num_images * E; image, top and den
 * (num_images, H, W) (top and den unused in hard mode). threads >= 1. Returns 0. */
int SUFFIX(field_raster)(int64_t num_images, int64_t E, int64_t H, int64_t W, const real *center,
                         const real *prec, const uint8_t *valid, double reach, double edge, double sat,
                         double tau, double margin, int64_t threads, real *image, real *top, real *den) {
    const SUFFIX(field_job) job = {E, H, W, center, prec, valid, (real)reach, (real)edge, (real)sat,
                                   (real)tau, (real)margin, image, top, den};
    for_each_image(num_images, threads, SUFFIX(field_image), &job);
    return 0;
}

typedef struct {
    SUFFIX(field_job) raster; /* the forward's arguments and results (read only here) */
    const real *grad;         /* (num_images, H, W) d loss / d image */
    real *out;                /* (K, 5) */
    int *failed;              /* set where a work buffer could not be allocated */
} SUFFIX(vjp_job);

static void SUFFIX(vjp_image)(const void *arg, int64_t i) {
    const SUFFIX(vjp_job) *V = (const SUFFIX(vjp_job) *)arg;
    const SUFFIX(field_job) *J = &V->raster;
    const int64_t E = J->E, H = J->H, W = J->W, first = i * H * W;
    const real edge = J->edge, sat = J->sat, tau = J->tau, margin = J->margin, reach = J->reach;
    const real inv_tau = tau != (real)0 ? (real)(1.0 / (double)tau) : (real)0;
    const real *center = J->center, *prec = J->prec, *image = J->image, *top = J->top, *den = J->den;
    const real *grad = V->grad;
    const uint8_t *valid = J->valid;
    real *out = V->out;
    /* Hard mode: a pixel's winner is the first conic (in order) whose alpha equals the pixel's
     * max, as in the forward (strictly greater replaces): the alpha is recomputed by the same
     * IEEE operations (no contractions), so bitwise equal; `claimed` marks the pixels already
     * given to a conic (exact ties: identical conics). One byte per pixel of this image. */
    uint8_t *restrict claimed = 0;
    if (tau == (real)0) {
        claimed = (uint8_t *)calloc((size_t)(H * W), 1);
        if (claimed == 0) {
            __atomic_store_n(V->failed, 1, __ATOMIC_RELAXED);
            return;
        }
    }
    for (int64_t k = i * E; k < (i + 1) * E; ++k) {
        const SUFFIX(conic) q = SUFFIX(setup)(center, prec, valid, k, E, H, W, reach);
        double v0 = 0, v1 = 0, v2 = 0, v3 = 0, v4 = 0;
        for (int64_t v = q.v_lo; v <= q.v_hi; ++v) {
            int64_t u_lo, u_hi;
            real dv;
            SUFFIX(row_span)(&q, v, W, &u_lo, &u_hi, &dv);
            const int64_t row = q.base + v * W;
            const real *img = image + row, *gr = grad + row;
            /* dv is constant along the row: sum g, g du, g du^2 there, combine with dv after. */
            double g0 = 0, g1 = 0, g2 = 0;
            if (tau == (real)0) {
                uint8_t *restrict own = claimed + (row - first);
                for (int64_t u = u_lo; u <= u_hi; ++u) {
                    if (own[u] || !(img[u] > (real)0)) continue;
                    real du;
                    const real s = SUFFIX(pixel_s)(&q, u, dv, &du);
                    real slope;
                    real alpha = SUFFIX(profile)(s, edge, sat, &slope);
                    if (alpha != img[u]) continue; /* not this pixel's max: the slope of another */
                    own[u] = 1;
                    const double g = (double)gr[u] * (double)slope, x = (double)du;
                    g0 += g;
                    g1 += g * x;
                    g2 += g * x * x;
                }
            } else {
                const real *tp = top + row, *dn = den + row;
                for (int64_t u = u_lo; u <= u_hi; ++u) {
                    real du;
                    const real s = SUFFIX(pixel_s)(&q, u, dv, &du);
                    real slope;
                    real alpha = SUFFIX(profile)(s, edge, sat, &slope);
                    const real m = tp[u];
                    if (!(alpha > (real)0) || alpha < m - margin) continue;
                    /* d image / d a = (w + (a - image) dw) / den, w = a^2 e, dw = (2 a + a^2 / tau) e */
                    const real e = alpha == m ? (real)1 : EXP((alpha - m) * inv_tau); /* the top pair: exp(0) */
                    const real w = alpha * alpha * e, dw = ((real)2 * alpha + alpha * alpha * inv_tau) * e;
                    const real coeff = (w + (alpha - img[u]) * dw) / dn[u] * slope;
                    const double g = (double)gr[u] * (double)coeff, x = (double)du;
                    g0 += g;
                    g1 += g * x;
                    g2 += g * x * x;
                }
            }
            const double y = (double)dv;
            v0 += g2;
            v1 += 2 * y * g1;
            v2 += y * y * g0;
            v3 += g1;
            v4 += y * g0;
        }
        real *o = out + 5 * k;
        o[0] = (real)v0;
        o[1] = (real)v1;
        o[2] = (real)v2;
        o[3] = (real)v3;
        o[4] = (real)v4;
    }
    free(claimed);
}

/* The per-conic sums out (K, 5) of the VJP of field_raster: the same arguments and results of
 * the forward (image; top and den in soft mode), grad (num_images, H, W). threads >= 1.
 * Returns 0, or 2 where a work buffer (H * W bytes per thread) could not be allocated. */
int SUFFIX(field_vjp)(int64_t num_images, int64_t E, int64_t H, int64_t W, const real *center,
                      const real *prec, const uint8_t *valid, double reach, double edge, double sat,
                      double tau, double margin, int64_t threads, const real *image, const real *top,
                      const real *den, const real *grad, real *out) {
    int failed = 0;
    const SUFFIX(vjp_job) job = {{E, H, W, center, prec, valid, (real)reach, (real)edge, (real)sat, (real)tau,
                                  (real)margin, (real *)image, (real *)top, (real *)den},
                                 grad, out, &failed};
    for_each_image(num_images, threads, SUFFIX(vjp_image), &job);
    return failed ? 2 : 0;
}

/* The VJP's per-conic sums v (B * C * E, 5) through field tangents W (B * C * E, T, 5)
 * (ds/dt = psi . W[t]): d loss / dt = W v per conic, summed over the C cameras, then, with
 * directions (B, E, T, D), mapped to D parameters shared by the batch item: out (B, D) =
 * sum_e directions[b, e]^T (sum_c W v); without (directions NULL) out (B, E, T). Summed in
 * double; a few hundred thousand products, single-threaded. Returns 0. */
int SUFFIX(tangent_vjp)(int64_t B, int64_t C, int64_t E, int64_t T, int64_t D, const real *v, const real *tangents,
                        const real *directions, real *out, double *work) {
    for (int64_t b = 0; b < B; ++b) {
        double *per = work; /* (E, T) */
        for (int64_t i = 0; i < E * T; ++i) per[i] = 0;
        for (int64_t c = 0; c < C; ++c)
            for (int64_t e = 0; e < E; ++e) {
                const int64_t k = (b * C + c) * E + e;
                const real *vk = v + 5 * k, *Wk = tangents + T * 5 * k;
                for (int64_t t = 0; t < T; ++t) {
                    const real *w = Wk + 5 * t;
                    per[e * T + t] += (double)w[0] * vk[0] + (double)w[1] * vk[1] + (double)w[2] * vk[2] +
                                      (double)w[3] * vk[3] + (double)w[4] * vk[4];
                }
            }
        if (directions == 0) {
            for (int64_t i = 0; i < E * T; ++i) out[b * E * T + i] = (real)per[i];
            continue;
        }
        double *acc = work + E * T; /* (D) */
        for (int64_t d = 0; d < D; ++d) acc[d] = 0;
        for (int64_t e = 0; e < E; ++e)
            for (int64_t t = 0; t < T; ++t) {
                const double p = per[e * T + t];
                if (p == 0) continue;
                const real *row = directions + ((b * E + e) * T + t) * D;
                for (int64_t d = 0; d < D; ++d) acc[d] += p * (double)row[d];
            }
        for (int64_t d = 0; d < D; ++d) out[b * D + d] = (real)acc[d];
    }
    return 0;
}

typedef struct {
    SUFFIX(field_job) raster; /* the render's arguments (image, top and den unused) */
    const real *target;       /* (num_images, H, W) */
    real above, band;         /* data: target > above; decided: band < 0, or |target - 1/2| > band */
    int64_t *counts;          /* (num_images, 2) */
    int *failed;              /* set where a work buffer could not be allocated */
} SUFFIX(overlap_job);

static void SUFFIX(overlap_image)(const void *arg, int64_t i) {
    const SUFFIX(overlap_job) *O = (const SUFFIX(overlap_job) *)arg;
    const SUFFIX(field_job) *J = &O->raster;
    const int64_t E = J->E, H = J->H, W = J->W, HW = H * W, first = i * HW;
    const real edge = J->edge, sat = J->sat, reach = J->reach, above = O->above, band = O->band;
    const real *target = O->target + first;
    /* The model's silhouette, alpha > 0: the pixels where some conic's profile is positive, each
     * evaluated by the render's own operations (field_image), so the same pixels to the bit. */
    uint8_t *restrict model = (uint8_t *)calloc((size_t)HW, 1);
    if (model == 0) {
        __atomic_store_n(O->failed, 1, __ATOMIC_RELAXED);
        return;
    }
    for (int64_t k = i * E; k < (i + 1) * E; ++k) {
        const SUFFIX(conic) q = SUFFIX(setup)(J->center, J->prec, J->valid, k, E, H, W, reach);
        for (int64_t v = q.v_lo; v <= q.v_hi; ++v) {
            int64_t u_lo, u_hi;
            real dv;
            SUFFIX(row_span)(&q, v, W, &u_lo, &u_hi, &dv);
            uint8_t *restrict row = model + v * W;
            for (int64_t u = u_lo; u <= u_hi; ++u) {
                if (row[u]) continue;
                real du, slope;
                const real s = SUFFIX(pixel_s)(&q, u, dv, &du);
                if (SUFFIX(profile)(s, edge, sat, &slope) > (real)0) row[u] = 1;
            }
        }
    }
    int64_t inter = 0, either = 0;
    for (int64_t p = 0; p < HW; ++p) {
        const real t = target[p], off = t - (real)0.5;
        const int data = t > above, decided = band < (real)0 || (off < (real)0 ? -off : off) > band;
        inter += model[p] & data;
        either += (model[p] | data) & decided;
    }
    O->counts[2 * i] = inter;
    O->counts[2 * i + 1] = either;
    free(model);
}

/* Per image, how the silhouette of num_images images of E conics (alpha > 0, as field_raster
 * renders them) overlaps the data's: counts (num_images, 2) = the pixels in both, and the pixels
 * in either that are decided; the data are target > above, decided where band < 0 or
 * |target - 1/2| > band (target (num_images, H, W)). threads >= 1. Returns 0, or 2 where a work
 * buffer (H * W bytes per image) could not be allocated. */
int SUFFIX(silhouette_overlap)(int64_t num_images, int64_t E, int64_t H, int64_t W, const real *center,
                               const real *prec, const uint8_t *valid, double reach, double edge, double sat,
                               const real *target, double above, double band, int64_t threads, int64_t *counts) {
    int failed = 0;
    const SUFFIX(overlap_job) job = {{E, H, W, center, prec, valid, (real)reach, (real)edge, (real)sat, (real)0,
                                      (real)0, 0, 0, 0},
                                     target, (real)above, (real)band, counts, &failed};
    for_each_image(num_images, threads, SUFFIX(overlap_image), &job);
    return failed ? 2 : 0;
}
