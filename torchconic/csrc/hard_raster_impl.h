/* The kernels of hard_raster.c for one real type: included once per type, with
 *   real         the element type of every real tensor (float or double),
 *   SUFFIX(name) the type's public or private name of each function (name_f32, name_f64),
 * and SUM_MAX_POWER, twist_work_layout() and the shared notes defined in hard_raster.c.
 * No include guard: the second inclusion is the double-precision copy.
 */

/* Ceil of the clipped lower end and floor of the clipped upper end of a span (raster.span). */
static void SUFFIX(span)(real lo, real hi, int64_t size, int64_t *first, int64_t *last) {
    lo = isnan(lo) ? (real)size : lo;
    hi = isnan(hi) ? (real)-1 : hi;
    lo = lo < (real)0 ? (real)0 : (lo > (real)size ? (real)size : lo);
    hi = hi < (real)-1 ? (real)-1 : (hi > (real)(size - 1) ? (real)(size - 1) : hi);
    *first = (int64_t)ceil(lo);
    *last = (int64_t)floor(hi);
}

/* Per-conic alpha and d alpha / d s (raster._profile). */
static real SUFFIX(profile)(real s, real w, real sat, real *slope) {
    real alpha;
    if (w == (real)0) {
        alpha = s > (real)0 ? s : (real)0;
        *slope = s > (real)0 ? (real)1 : (real)0;
    } else {
        real ramp = s + w;
        ramp = ramp > (real)0 ? ramp : (real)0;
        if (s >= w) {
            alpha = s;
            *slope = (real)1;
        } else {
            alpha = ramp * ramp / (real)(4 * (double)w);
            *slope = ramp / (real)(2 * (double)w);
        }
    }
    if (sat != (real)1) {
        if (alpha < sat) {
            alpha = alpha / sat;
            *slope = *slope / sat;
        } else {
            alpha = (real)1;
            *slope = (real)0;
        }
    }
    return alpha;
}

/* Visit every pixel of conic k's support: the body sees u, v, du, dv, s, pixel index p. */
typedef struct {
    real cu, cv, a, b, c, det, ra, inv_a, slope;
    int64_t v_lo, v_hi, base;
    int ok;
} SUFFIX(conic);

static SUFFIX(conic) SUFFIX(setup)(const real *center, const real *prec, const uint8_t *valid,
                                     int64_t k, int64_t E, int64_t H, int64_t W, real reach) {
    SUFFIX(conic) q;
    q.cu = center[2 * k];
    q.cv = center[2 * k + 1];
    q.a = prec[4 * k];
    q.b = prec[4 * k + 1];
    q.c = prec[4 * k + 3];
    q.det = q.a * q.c - q.b * q.b;
    q.ok = valid[k] && q.det > (real)0 && q.a > (real)0;
    if (!q.ok) {
        q.det = (real)1;
        q.a = (real)1;
    }
    real r = reach * q.a / q.det;
    real half_v = (real)sqrt(r > (real)0 ? r : (real)0);
    SUFFIX(span)(q.cv - half_v, q.cv + half_v, H, &q.v_lo, &q.v_hi);
    if (!q.ok) q.v_hi = q.v_lo - 1;
    q.slope = q.b / q.a;
    q.ra = reach * q.a;
    q.inv_a = (real)1 / q.a;
    q.base = (k / E) * H * W;
    return q;
}

static void SUFFIX(row_span)(const SUFFIX(conic) *q, int64_t v, int64_t W, int64_t *u_lo,
                              int64_t *u_hi, real *dv) {
    *dv = (real)v - q->cv;
    real rest = q->ra - q->det * *dv * *dv;
    real half_u = (real)sqrt(rest > (real)0 ? rest : (real)0) * q->inv_a;
    real mid = q->cu - q->slope * *dv;
    SUFFIX(span)(mid - half_u, mid + half_u, W, u_lo, u_hi);
}

/* s = 1 - d^T A d at pixel (u, v) of conic q (eq. 18; dv = v - q.cv from row_span), and du = u - q.cu:
 * every kernel evaluates a pixel with these same operations, so that a pixel's alpha recomputed
 * later (the hard VJP finding its winner again) is bitwise the one the render wrote. */
static real SUFFIX(pixel_s)(const SUFFIX(conic) *q, int64_t u, real dv, real *du) {
    *du = (real)u - q->cu;
    const real adu = q->a * *du + q->b * dv, adv = q->b * *du + q->c * dv;
    return (real)1 - (*du * adu + dv * adv);
}

/* One tile of hard_raster: rows [b * BAND_ROWS, (b + 1) * BAND_ROWS) of one image. */
typedef struct {
    int64_t E, H, W, bands, first_image, num_sums;
    const real *center, *prec;
    const uint8_t *valid;
    real reach, edge, sat;
    const real *target;
    real undecided;    /* target pixels of this value add nothing (NaN: none) */
    real *image;       /* (num_images, H, W), or 0: each tile renders into its own scratch rows */
    int32_t *winner;   /* as image */
    const int64_t *layout;
    double *partial;   /* (tiles of the group, E, num_sums): each tile's own moment sums */
    double *tile_cost; /* (tiles of the group) */
    int failed;        /* a tile's scratch could not be allocated (set once, read after the join) */
} SUFFIX(moment_job);

/* Tile t of the job's group: image first_image + t / bands, band t % bands. The render (per-pixel
 * max and first winner, conics in order) and the winners' moments of the band's rows only: a
 * pixel's winner is decided by the conics covering it, all of which the tile visits, so tiles
 * share nothing. */
static void SUFFIX(moment_tile)(const void *arg, int64_t t) {
    SUFFIX(moment_job) *J = (SUFFIX(moment_job) *)arg;
    const int64_t E = J->E, H = J->H, W = J->W, num_sums = J->num_sums;
    const int64_t i = J->first_image + t / J->bands, band = t % J->bands;
    const int64_t r0 = band * BAND_ROWS, r1 = r0 + BAND_ROWS < H ? r0 + BAND_ROWS : H; /* rows [r0, r1) */
    const real reach = J->reach, w = J->edge, sat = J->sat, undecided = J->undecided;
    const real *center = J->center, *prec = J->prec, *target = J->target;
    const uint8_t *valid = J->valid;
    const int64_t *layout = J->layout;
    const int64_t first = i * H * W + r0 * W, count = (r1 - r0) * W;
    /* The tile's rows: of the caller's image and winners, or of scratch that stays in cache (the
     * same values either way; without an image wanted, a call touches no full-image buffer). */
    void *scratch = 0;
    if (J->image == 0) {
        scratch = malloc((sizeof(real) + sizeof(int32_t)) * (size_t)(count > 0 ? count : 1));
        if (scratch == 0) {
            __atomic_store_n(&J->failed, 1, __ATOMIC_RELAXED);
            return;
        }
    }
    real *restrict image = scratch ? (real *)scratch : J->image + first;
    int32_t *restrict winner = scratch ? (int32_t *)((real *)scratch + count) : J->winner + first;
    memset(image, 0, sizeof(real) * count);
    for (int64_t p = 0; p < count; ++p) winner[p] = -1;
    for (int64_t k = i * E; k < (i + 1) * E; ++k) {
        const SUFFIX(conic) q = SUFFIX(setup)(center, prec, valid, k, E, H, W, reach);
        const int64_t v_lo = q.v_lo > r0 ? q.v_lo : r0, v_hi = q.v_hi < r1 - 1 ? q.v_hi : r1 - 1;
        for (int64_t v = v_lo; v <= v_hi; ++v) {
            int64_t u_lo, u_hi;
            real dv;
            SUFFIX(row_span)(&q, v, W, &u_lo, &u_hi, &dv);
            const int64_t row = (v - r0) * W; /* in the tile */
            for (int64_t u = u_lo; u <= u_hi; ++u) {
                real du;
                const real s = SUFFIX(pixel_s)(&q, u, dv, &du);
                real slope;
                real alpha = SUFFIX(profile)(s, w, sat, &slope);
                if (alpha > image[row + u]) {
                    image[row + u] = alpha;
                    winner[row + u] = (int32_t)k;
                }
            }
        }
    }
    double *tile_sums = J->partial + t * E * num_sums;
    memset(tile_sums, 0, sizeof(double) * E * num_sums);
    for (int64_t k = i * E; k < (i + 1) * E; ++k) {
        const SUFFIX(conic) q = SUFFIX(setup)(center, prec, valid, k, E, H, W, reach);
        const int64_t v_lo = q.v_lo > r0 ? q.v_lo : r0, v_hi = q.v_hi < r1 - 1 ? q.v_hi : r1 - 1;
        double *out = tile_sums + (k - i * E) * num_sums;
        for (int64_t v = v_lo; v <= v_hi; ++v) {
            int64_t u_lo, u_hi;
            real dv;
            SUFFIX(row_span)(&q, v, W, &u_lo, &u_hi, &dv);
            const int64_t row = (v - r0) * W, pixel = q.base + v * W; /* in the tile, in the image */
            /* dv is constant along the row: accumulate the weighted powers of du only, then
             * combine them with the powers of dv. In scalars while the row runs (an array indexed
             * by the layout below would live in memory and serialise the adds), c^2 du^a in s_a
             * and c r du^a in r_a, a = 0..SUM_MAX_POWER. */
            double s0 = 0, s1 = 0, s2 = 0, s3 = 0, s4 = 0, r0_ = 0, r1_ = 0, r2 = 0, r3 = 0, r4 = 0;
            for (int64_t u = u_lo; u <= u_hi; ++u) {
                if (winner[row + u] != k || target[pixel + u] == undecided) continue;
                real du;
                const real s = SUFFIX(pixel_s)(&q, u, dv, &du);
                real slope;
                SUFFIX(profile)(s, w, sat, &slope);
                const double c = slope, c2 = c * c, cr = c * (double)(target[pixel + u] - image[row + u]);
                const double x = du, x2 = x * x, x3 = x2 * x, x4 = x2 * x2;
                s0 += c2; s1 += c2 * x; s2 += c2 * x2; s3 += c2 * x3; s4 += c2 * x4;
                r0_ += cr; r1_ += cr * x; r2 += cr * x2; r3 += cr * x3; r4 += cr * x4;
            }
            const double acc[2][SUM_MAX_POWER + 1] = {{s0, s1, s2, s3, s4}, {r0_, r1_, r2, r3, r4}};
            double yb[SUM_MAX_POWER + 1] = {1}; /* dv^b */
            for (int b = 1; b <= SUM_MAX_POWER; ++b) yb[b] = yb[b - 1] * (double)dv;
            for (int64_t j = 0; j < num_sums; ++j) {
                const int64_t *L = layout + 4 * j;
                out[j] += (double)L[3] * acc[L[0]][L[1]] * yb[L[2]];
            }
        }
    }
    /* Four partial sums: a single accumulator would serialise on the add latency. */
    double part[4] = {0, 0, 0, 0};
    const real *ti = target + first, *ai = image;
    int64_t p = 0;
    for (; p + 4 <= count; p += 4)
        for (int j = 0; j < 4; ++j) {
            double r = ti[p + j] == undecided ? 0.0 : (double)ti[p + j] - (double)ai[p + j];
            part[j] += r * r;
        }
    for (; p < count; ++p) {
        double r = ti[p] == undecided ? 0.0 : (double)ti[p] - (double)ai[p];
        part[0] += r * r;
    }
    J->tile_cost[t] = (part[0] + part[1]) + (part[2] + part[3]);
    free(scratch);
}

/* Render: image = per-pixel max of the conics' alpha, winner = first conic reaching it;
 * sums (K, num_sums) of the winners' moments, sum j being layout[j] = {weight, a, b, factor}:
 * factor * sum over conic k's winning pixels of (c^2 if weight == 0 else c r) du^a dv^b (c the
 * profile slope, r = target - image), and cost (num_images) = sum (target - image)^2 per image;
 * pixels whose target equals `undecided` (NaN: none) are left out of both (r = 0, no moments).
 * center (K, 2), prec (K, 2, 2), valid (K), image and target (num_images, H, W),
 * winner (num_images * H * W) with K = num_images * E; image and winner may both be 0 (no image
 * wanted: the sums and costs alone, each tile on scratch rows). threads >= 1.
 *
 * Threaded over tiles of BAND_ROWS rows (a 3-camera frame is a few images, too few to split by
 * image): each tile sums its own rows, and a conic's sum (and an image's cost) is its tiles' sums
 * added in row order, so the result does not depend on the number of threads, nor on the images
 * around it in the batch. Tiles are done TILE_GROUP at a time (their sums' buffer stays small
 * for a batch of thousands of images). Returns 0; 1 for a layout that asks for a weight other
 * than 0 and 1 or a power above SUM_MAX_POWER, 2 where the work buffer or a tile's scratch could not
 * be allocated (nothing written for 1; for 2 the outputs are undefined). */
int SUFFIX(hard_raster)(int64_t num_images, int64_t E, int64_t H, int64_t W, const real *center,
                        const real *prec, const uint8_t *valid, double reach_d, double edge_d,
                        double sat_d, double undecided, const real *target, real *image, int32_t *winner,
                        int64_t num_sums, const int64_t *layout, double *sums, double *cost,
                        int64_t threads) {
    if (!sum_layout_ok(num_sums, layout)) return 1;
    const int64_t bands = H > 0 ? (H + BAND_ROWS - 1) / BAND_ROWS : 1;
    const int64_t group = TILE_GROUP / bands > 0 ? TILE_GROUP / bands : 1; /* images per group */
    const int64_t tiles = (group < num_images ? group : num_images) * bands;
    const int64_t partial_size = (tiles > 0 ? tiles : 1) * (E > 0 ? E : 1) * num_sums + 1;
    double *partial = (double *)malloc(sizeof(double) * (size_t)partial_size);
    double *tile_cost = (double *)malloc(sizeof(double) * (size_t)(tiles > 0 ? tiles : 1));
    if (partial == 0 || tile_cost == 0) {
        free(partial);
        free(tile_cost);
        return 2;
    }
    SUFFIX(moment_job) job = {E, H, W, bands, 0, num_sums, center, prec, valid, (real)reach_d, (real)edge_d,
                              (real)sat_d, target, (real)undecided, image, winner, layout, partial, tile_cost, 0};
    for (int64_t g = 0; g < num_images; g += group) {
        const int64_t n = group < num_images - g ? group : num_images - g;
        job.first_image = g;
        for_each_image(n * bands, threads, SUFFIX(moment_tile), &job);
        if (job.failed) break;
        for (int64_t i = 0; i < n; ++i) {
            double *out = sums + (g + i) * E * num_sums;
            memset(out, 0, sizeof(double) * E * num_sums);
            double total = 0;
            for (int64_t b = 0; b < bands; ++b) {
                const double *tile_sums = partial + (i * bands + b) * E * num_sums;
                for (int64_t j = 0; j < E * num_sums; ++j) out[j] += tile_sums[j];
                total += tile_cost[i * bands + b];
            }
            cost[g + i] = total;
        }
    }
    free(partial);
    free(tile_cost);
    return job.failed ? 2 : 0;
}


/* The normal equations from hard_raster's moment sums, through the field tangents and the
 * directions (the torch reference: torchconic.jacobian.moments_from_sums followed by
 * reduced_normal_equations): per conic k the moments M_k (5 x 5) = sum_m sums[k, m] map[m] over
 * the first 12 sums and g_k = sums[k, 12:17]; per ellipsoid e of batch item b,
 *     m_e = sum_c W_ce M_ce W_ce^T (T x T),  gt_e = sum_c W_ce g_ce (T),
 * and JtJ_b = sum_e V_e^T m_e V_e, Jtr_b = sum_e V_e^T gt_e with V_e = directions[b, e] (T x D),
 * over the columns of V_e that are not all zero only (a finger's ellipsoid moves with the root
 * and its own joints: about 11 of 26). In double; JtJ's upper triangle is computed and
 * mirrored (exactly symmetric). sums (K, num_sums) with K = B * C * E, map (12, 25), tangents
 * (K, T, 5), directions (B, E, T, D); JtJ (B, D, D), Jtr (B, D); work: E * T * (T + 1) + T * D
 * doubles and D int64. Returns 0. */
int SUFFIX(moment_equations)(int64_t B, int64_t C, int64_t E, int64_t T, int64_t D, int64_t num_sums,
                             const double *sums, const double *map, const real *tangents,
                             const real *directions, double *JtJ, double *Jtr, double *work, int64_t *columns) {
    double *m = work, *gt = work + E * T * T, *mv = gt + E * T; /* (E, T, T), (E, T), (T, D) */
    for (int64_t b = 0; b < B; ++b) {
        memset(m, 0, sizeof(double) * E * T * (T + 1));
        for (int64_t c = 0; c < C; ++c)
            for (int64_t e = 0; e < E; ++e) {
                const int64_t k = (b * C + c) * E + e;
                const double *sk = sums + k * num_sums;
                double M[25], wm[5];
                for (int j = 0; j < 25; ++j) {
                    double acc = 0;
                    for (int q = 0; q < 12; ++q) acc += sk[q] * map[q * 25 + j];
                    M[j] = acc;
                }
                const real *Wk = tangents + k * T * 5;
                double *me = m + e * T * T, *ge = gt + e * T;
                for (int64_t t = 0; t < T; ++t) {
                    const real *w = Wk + 5 * t;
                    for (int j = 0; j < 5; ++j)
                        wm[j] = (double)w[0] * M[j] + (double)w[1] * M[5 + j] + (double)w[2] * M[10 + j] +
                                (double)w[3] * M[15 + j] + (double)w[4] * M[20 + j];
                    for (int64_t s = t; s < T; ++s) { /* upper triangle; m_e is symmetric */
                        const real *v = Wk + 5 * s;
                        me[t * T + s] += wm[0] * v[0] + wm[1] * v[1] + wm[2] * v[2] + wm[3] * v[3] + wm[4] * v[4];
                    }
                    ge[t] += (double)w[0] * sk[12] + (double)w[1] * sk[13] + (double)w[2] * sk[14] +
                             (double)w[3] * sk[15] + (double)w[4] * sk[16];
                }
            }
        double *A = JtJ + b * D * D, *r = Jtr + b * D;
        memset(A, 0, sizeof(double) * D * D);
        memset(r, 0, sizeof(double) * D);
        for (int64_t e = 0; e < E; ++e) {
            const real *V = directions + (b * E + e) * T * D;
            const double *me = m + e * T * T, *ge = gt + e * T;
            int64_t n = 0;
            for (int64_t d = 0; d < D; ++d) {
                int moving = 0;
                for (int64_t t = 0; t < T && !moving; ++t) moving = V[t * D + d] != (real)0;
                if (moving) columns[n++] = d;
            }
            /* mv = m_e V_e on the moving columns (m_e from its upper triangle) */
            for (int64_t t = 0; t < T; ++t)
                for (int64_t i = 0; i < n; ++i) {
                    const int64_t d = columns[i];
                    double acc = 0;
                    for (int64_t s = 0; s < T; ++s)
                        acc += (s >= t ? me[t * T + s] : me[s * T + t]) * (double)V[s * D + d];
                    mv[t * D + d] = acc;
                }
            for (int64_t i = 0; i < n; ++i) {
                const int64_t di = columns[i];
                double acc = 0;
                for (int64_t t = 0; t < T; ++t) acc += (double)V[t * D + di] * ge[t];
                r[di] += acc;
                for (int64_t j = i; j < n; ++j) {
                    const int64_t dj = columns[j];
                    double q = 0;
                    for (int64_t t = 0; t < T; ++t) q += (double)V[t * D + di] * mv[t * D + dj];
                    A[di * D + dj] += q;
                }
            }
        }
        for (int64_t i = 0; i < D; ++i) /* columns ascend: every sum is in the upper triangle */
            for (int64_t j = i + 1; j < D; ++j) A[j * D + i] = A[i * D + j];
    }
    return 0;
}


/* 3x3 products, row-major, summed left to right (the order the torch path's matmuls use). */
static void SUFFIX(mm)(const real *a, const real *b, real *out) { /* a b */
    for (int r = 0; r < 3; ++r)
        for (int q = 0; q < 3; ++q)
            out[3 * r + q] = a[3 * r] * b[q] + a[3 * r + 1] * b[3 + q] + a[3 * r + 2] * b[6 + q];
}
static void SUFFIX(mmt)(const real *a, const real *b, real *out) { /* a b^T */
    for (int r = 0; r < 3; ++r)
        for (int q = 0; q < 3; ++q)
            out[3 * r + q] = a[3 * r] * b[3 * q] + a[3 * r + 1] * b[3 * q + 1] + a[3 * r + 2] * b[3 * q + 2];
}
static void SUFFIX(mv)(const real *a, const real *x, real *out) { /* a x */
    for (int r = 0; r < 3; ++r) out[r] = a[3 * r] * x[0] + a[3 * r + 1] * x[1] + a[3 * r + 2] * x[2];
}


/* Normalised conics of ellipsoids and their field tangents under the 6 world twists: the
 * loop form of torchconic.projection.project_ellipsoid_twists followed by
 * torchconic.jacobian.field_tangents (same formulas, same order of operations; see the
 * docstring there for the derivation). centers (B, E, 3), shapes (B, E, 3, 3), Kc and Rc
 * (C, 3, 3), tc (C, 3); per (b, c, e): centre (2), precision (a, b, b, c), valid, and
 * W (6, 5); W_out may be 0 (the conics alone, for a render: the same conics, without the
 * tangents' four fifths of the work). A conic is valid when in front and kappa > min_kappa z^2.
 * Returns 0. */
int SUFFIX(project_twists)(int64_t B, int64_t C, int64_t E, const real *centers, const real *shapes,
                             const real *Kc, const real *Rc, const real *tc, double min_kappa,
                             real *center_out, real *prec_out, uint8_t *valid_out, real *W_out) {
    for (int64_t b = 0; b < B; ++b)
        for (int64_t c = 0; c < C; ++c) {
            const real *K = Kc + 9 * c, *R = Rc + 9 * c, *t = tc + 3 * c;
            for (int64_t e = 0; e < E; ++e) {
                const int64_t i = (b * C + c) * E + e;
                const real *ce = centers + 3 * (b * E + e), *Se = shapes + 9 * (b * E + e);
                real x[3], RS[9], S[9];
                SUFFIX(mv)(R, ce, x); /* camera frame: x = R c + t, S = R S_e R^T */
                for (int r = 0; r < 3; ++r) x[r] += t[r];
                SUFFIX(mm)(R, Se, RS);
                SUFFIX(mmt)(RS, R, S);
                const real z = x[2];
                const int in_front = z > (real)0;
                const real zs = in_front ? z : (real)1;
                real mu[2], Kp[9], SKt[9], G[9];
                for (int r = 0; r < 2; ++r)
                    mu[r] = (x[0] * K[3 * r] + x[1] * K[3 * r + 1] + x[2] * K[3 * r + 2]) / zs;
                for (int r = 0; r < 9; ++r) Kp[r] = K[r];
                Kp[2] -= mu[0];
                Kp[5] -= mu[1];
                SUFFIX(mmt)(S, Kp, SKt); /* S K'^T */
                SUFFIX(mm)(Kp, SKt, G); /* G = K' S K'^T */
                real kappa = zs * zs - G[8];
                int valid = in_front && kappa > (real)min_kappa * zs * zs;
                if (!valid) kappa = zs * zs;
                const real delta[2] = {-G[2] / kappa, -G[5] / kappa};
                const real spread[4] = {G[0] / kappa, G[1] / kappa, G[3] / kappa, G[4] / kappa};
                const real cov[4] = {spread[0] + delta[0] * delta[0], spread[1] + delta[0] * delta[1],
                                  spread[2] + delta[1] * delta[0], spread[3] + delta[1] * delta[1]};
                real det = cov[0] * cov[3] - cov[1] * cov[1];
                valid = valid && det > (real)0 && cov[0] > (real)0;
                if (!valid) det = (real)1;
                real A[4] = {cov[3] / det, -cov[1] / det, -cov[1] / det, cov[0] / det};
                if (!valid) { A[0] = (real)1; A[1] = A[2] = (real)0; A[3] = (real)1; }
                center_out[2 * i] = mu[0] + delta[0];
                center_out[2 * i + 1] = mu[1] + delta[1];
                for (int r = 0; r < 4; ++r) prec_out[4 * i + r] = A[r];
                valid_out[i] = (uint8_t)valid;
                if (W_out == 0) continue;
                real *Wi = W_out + 30 * i;
                for (int j = 0; j < 6; ++j) {
                    real Wg[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0}, u[3];
                    if (j < 3) { /* rotation about world axis j: W = [R e_j]_x, u = -W t */
                        const real w0 = R[j], w1 = R[3 + j], w2 = R[6 + j];
                        Wg[1] = -w2; Wg[2] = w1; Wg[3] = w2; Wg[5] = -w0; Wg[6] = -w1; Wg[7] = w0;
                        SUFFIX(mv)(Wg, t, u);
                        for (int r = 0; r < 3; ++r) u[r] = -u[r];
                    } else { /* translation along world axis j - 3: u = R e_(j-3) */
                        for (int r = 0; r < 3; ++r) u[r] = R[3 * r + j - 3];
                    }
                    real dx[3], KW[9], N[9], Kdx[3];
                    SUFFIX(mv)(Wg, x, dx); /* dx = W x + u */
                    for (int r = 0; r < 3; ++r) dx[r] += u[r];
                    SUFFIX(mm)(Kp, Wg, KW);
                    SUFFIX(mm)(KW, SKt, N); /* N = -K' W S K'^T + z (K' dx) e3^T */
                    for (int r = 0; r < 9; ++r) N[r] = -N[r];
                    SUFFIX(mv)(Kp, dx, Kdx);
                    for (int r = 0; r < 3; ++r) N[3 * r + 2] += z * Kdx[r]; /* z (K' dx) e3^T */
                    const real d_kappa = 2 * N[8];
                    const real rel = d_kappa / kappa;
                    real dd[2] = {(N[2] + N[6] - delta[0] * d_kappa) / kappa,
                               (N[5] + N[7] - delta[1] * d_kappa) / kappa};
                    real dcov[4];
                    dcov[0] = -(N[0] + N[0]) / kappa - spread[0] * rel + dd[0] * delta[0] + dd[0] * delta[0];
                    dcov[1] = -(N[1] + N[3]) / kappa - spread[1] * rel + dd[0] * delta[1] + dd[1] * delta[0];
                    dcov[2] = -(N[3] + N[1]) / kappa - spread[2] * rel + dd[1] * delta[0] + dd[0] * delta[1];
                    dcov[3] = -(N[4] + N[4]) / kappa - spread[3] * rel + dd[1] * delta[1] + dd[1] * delta[1];
                    /* dA = -A dcov A */
                    real AD[4] = {A[0] * dcov[0] + A[1] * dcov[2], A[0] * dcov[1] + A[1] * dcov[3],
                               A[2] * dcov[0] + A[3] * dcov[2], A[2] * dcov[1] + A[3] * dcov[3]};
                    real dA[4] = {-(AD[0] * A[0] + AD[1] * A[2]), -(AD[0] * A[1] + AD[1] * A[3]),
                               -(AD[2] * A[0] + AD[3] * A[2]), -(AD[2] * A[1] + AD[3] * A[3])};
                    if (!valid) { dd[0] = dd[1] = (real)0; dA[0] = dA[1] = dA[2] = dA[3] = (real)0; }
                    real *Wj = Wi + 5 * j; /* field tangents: [-dA_uu, -dA_uv, -dA_vv, 2 (A dm0)] */
                    Wj[0] = -dA[0];
                    Wj[1] = -dA[1];
                    Wj[2] = -dA[3];
                    Wj[3] = 2 * (A[0] * dd[0] + A[1] * dd[1]);
                    Wj[4] = 2 * (A[2] * dd[0] + A[3] * dd[1]);
                }
            }
        }
    return 0;
}


/* The hand's ellipsoids and the world twist of every state parameter acting on each: the loop
 * form of torchconic.hand.HandModel.ellipsoid_twists (eqs 5-9, 11, 34; same formulas). Bones
 * are listed parents first (the hand file's rule), so one pass in order builds the chain.
 * x (B, D) states (3 position entries, then D - 3 rotation entries), rest (NB, 3), mobile (D - 3)
 * flat (bone, axis) index of each rotation entry, parents (NB) (-1: the root), lengths (NB),
 * ebone (E), etrans (E, 3), eshape (E, 3, 3), moves (E, D) bool; below |v|^2 < series_below
 * the half-angle terms [cos t, sin t / t, (cos t - sin t / t) / t^2] come from the Taylor
 * series (series_terms, 3) in powers of t^2 (rotations._SERIES). Out: centers (B, E, 3),
 * shapes (B, E, 3, 3), directions (B, E, 6, D) or 0 (the ellipsoids alone, for a render: the
 * same ellipsoids, without the twists); work has work_size reals, at least
 * hand_twists_work_size(NB, D). Returns 0, or 1 for a work buffer too small (nothing written). */
int SUFFIX(hand_twists)(int64_t B, int64_t NB, int64_t D, int64_t E, const real *x, const real *rest,
                        const int64_t *mobile, const int64_t *parents, const real *lengths,
                        const int64_t *ebone, const real *etrans, const real *eshape,
                        const uint8_t *moves, double series_below, const double *series,
                        int64_t series_terms, real *centers, real *shapes, real *directions,
                        real *work, int64_t work_size) {
    const twist_work at = twist_work_layout(NB, D);
    if (work_size < at.size) return 1;
    const int64_t Dr = D - 3;
    real *rot = work + at.rot, *rates = work + at.rates, *tips = work + at.tips, *rv = work + at.rv;
    real *tw = work + at.tw; /* (6, D) */
    for (int64_t b = 0; b < B; ++b) {
        const real *xb = x + b * D;
        for (int64_t i = 0; i < 3 * NB; ++i) rv[i] = rest[i]; /* rest, mobile entries from x */
        for (int64_t s = 0; s < Dr; ++s) rv[mobile[s]] = xb[3 + s];
        for (int64_t n = 0; n < NB; ++n) {
            const real *v0 = rv + 3 * n;
            const real t2 = v0[0] * v0[0] + v0[1] * v0[1] + v0[2] * v0[2];
            real cs, sn, ds;
            if (t2 < (real)series_below) { /* Taylor series in t^2 (rotations._half_angle_terms) */
                real pw = (real)1, acc[3] = {0, 0, 0}; /* pw = t^(2k) */
                for (int64_t k = 0; k < series_terms; ++k, pw *= t2)
                    for (int m = 0; m < 3; ++m) acc[m] += pw * (real)series[3 * k + m];
                cs = acc[0]; sn = acc[1]; ds = acc[2];
            } else {
                const real th = (real)sqrt(t2);
                cs = (real)cos(th);
                sn = (real)sin(th) / th;
                ds = (cs - sn) / t2;
            }
            const real v[3] = {sn * v0[0], sn * v0[1], sn * v0[2]};
            const real vx[9] = {0, -v[2], v[1], v[2], 0, -v[0], -v[1], v[0], 0};
            real Rl[9], vv[9];
            SUFFIX(mm)(vx, vx, vv);
            for (int r = 0; r < 9; ++r) /* R = I + 2 (c [v]x + [v]x^2) (eq. 6, Rodrigues) */
                Rl[r] = (r % 4 == 0 ? (real)1 : (real)0) + 2 * (cs * vx[r] + vv[r]);
            real *W = rates + 9 * n; /* 2 ((c ds + s^2) x x^T + c s I + s [v]x), eqs 37-39 */
            const real k1 = cs * ds + sn * sn, k2 = cs * sn;
            for (int r = 0; r < 3; ++r)
                for (int q = 0; q < 3; ++q)
                    W[3 * r + q] = 2 * (k1 * v0[r] * v0[q] + (r == q ? k2 : (real)0) + sn * vx[3 * r + q]);
            const int64_t p = parents[n];
            real *G = rot + 9 * n;
            const real *base = p < 0 ? xb : tips + 3 * p;
            if (p < 0) {
                for (int r = 0; r < 9; ++r) G[r] = Rl[r];
            } else {
                SUFFIX(mm)(rot + 9 * p, Rl, G); /* eq. (8): R^S_b = R^S_parent R^B_b */
            }
            for (int r = 0; r < 3; ++r) tips[3 * n + r] = base[r] + lengths[n] * G[3 * r + 1]; /* eq. (9) */
        }
        if (directions != 0) { /* the (6, D) twists of this state: not wanted for a render */
            for (int64_t i = 0; i < 6 * D; ++i) tw[i] = (real)0;
            for (int r = 0; r < 3; ++r) tw[(3 + r) * D + r] = (real)1; /* position: pure translation */
            for (int64_t s = 0; s < Dr; ++s) {
                const int64_t j = mobile[s] / 3, a = mobile[s] % 3, p = parents[j];
                const real *W = rates + 9 * j, *base = p < 0 ? xb : tips + 3 * p;
                const real w[3] = {W[a], W[3 + a], W[6 + a]};
                real om[3];
                for (int r = 0; r < 3; ++r) /* omega = R^S_parent w (eq. 34) */
                    om[r] = p < 0 ? w[r]
                                  : rot[9 * p + 3 * r] * w[0] + rot[9 * p + 3 * r + 1] * w[1]
                                        + rot[9 * p + 3 * r + 2] * w[2];
                const real vel[3] = {base[1] * om[2] - base[2] * om[1], base[2] * om[0] - base[0] * om[2],
                                  base[0] * om[1] - base[1] * om[0]};
                for (int r = 0; r < 3; ++r) {
                    tw[r * D + 3 + s] = om[r];
                    tw[(3 + r) * D + 3 + s] = vel[r];
                }
            }
        }
        for (int64_t e = 0; e < E; ++e) {
            const int64_t n = ebone[e];
            const real *G = rot + 9 * n, *te = etrans + 3 * e, *Se = eshape + 9 * e;
            real *ce = centers + 3 * (b * E + e), *S = shapes + 9 * (b * E + e), GS[9];
            for (int r = 0; r < 3; ++r) /* bone centre = tip - s/2 R e2, plus R t^E */
                ce[r] = tips[3 * n + r] - (real)0.5 * (lengths[n] * G[3 * r + 1])
                        + (G[3 * r] * te[0] + G[3 * r + 1] * te[1] + G[3 * r + 2] * te[2]);
            SUFFIX(mm)(G, Se, GS);
            SUFFIX(mmt)(GS, G, S);
            if (directions == 0) continue;
            real *out = directions + (b * E + e) * 6 * D;
            for (int r = 0; r < 6; ++r)
                for (int64_t s = 0; s < D; ++s) out[r * D + s] = moves[e * D + s] ? tw[r * D + s] : (real)0;
        }
    }
    return 0;
}


/* Byte offsets into hand_equations' work buffer (each segment 64-byte aligned) and its size:
 * hand_twists' outputs and work, project_twists' outputs, hard_raster's moment sums, and
 * moment_equations' work (hard_raster renders on its tiles' scratch rows: no image is kept). */
typedef struct {
    int64_t centers, shapes, directions, twist, center, prec, valid, tangents, sums, moments, columns, size;
} SUFFIX(equations_work);

static int64_t SUFFIX(aligned)(int64_t *at, int64_t bytes) {
    const int64_t start = *at;
    *at = start + ((bytes + 63) / 64) * 64;
    return start;
}

static SUFFIX(equations_work) SUFFIX(equations_layout)(int64_t B, int64_t C, int64_t E, int64_t NB, int64_t D,
                                                       int64_t num_sums) {
    SUFFIX(equations_work) w;
    const int64_t r = (int64_t)sizeof(real), K = B * C * E, T = 6;
    int64_t at = 0;
    w.centers = SUFFIX(aligned)(&at, r * B * E * 3);
    w.shapes = SUFFIX(aligned)(&at, r * B * E * 9);
    w.directions = SUFFIX(aligned)(&at, r * B * E * T * D);
    w.twist = SUFFIX(aligned)(&at, r * twist_work_layout(NB, D).size);
    w.center = SUFFIX(aligned)(&at, r * K * 2);
    w.prec = SUFFIX(aligned)(&at, r * K * 4);
    w.valid = SUFFIX(aligned)(&at, K);
    w.tangents = SUFFIX(aligned)(&at, r * K * T * 5);
    w.sums = SUFFIX(aligned)(&at, (int64_t)sizeof(double) * K * num_sums);
    w.moments = SUFFIX(aligned)(&at, (int64_t)sizeof(double) * (E * T * (T + 1) + T * D));
    w.columns = SUFFIX(aligned)(&at, (int64_t)sizeof(int64_t) * (D > 0 ? D : 1));
    w.size = at;
    return w;
}

/* The size in bytes of the work buffer hand_equations needs (64-byte aligned segments: the
 * buffer itself must be 64-byte aligned, as torch's CPU allocations are). */
int64_t SUFFIX(hand_equations_work_size)(int64_t B, int64_t C, int64_t E, int64_t NB, int64_t D, int64_t num_sums) {
    return SUFFIX(equations_layout)(B, C, E, NB, D, num_sums).size;
}

/* A hand's Gauss-Newton normal equations on hard-min silhouettes in one call: hand_twists,
 * project_twists, hard_raster and moment_equations in turn, each called with the arguments the
 * four separate calls from Python get (so the same values to the bit), except that hard_raster
 * keeps no image (its tiles render on scratch rows that stay in cache), the intermediates in one
 * work buffer of hand_equations_work_size bytes instead of a tensor each.
 * The hand's arguments are hand_twists', the cameras' project_twists', the raster's
 * hard_raster's (target (B * C, H, W)), map moment_equations'. Out: JtJ (B, D, D), Jtr (B, D)
 * and the per-image costs (B * C), in double. Returns 0, or the first nonzero status of a part
 * (3 for a work buffer too small or misaligned). */
int SUFFIX(hand_equations)(int64_t B, int64_t NB, int64_t D, int64_t E, const real *x, const real *rest,
                           const int64_t *mobile, const int64_t *parents, const real *lengths,
                           const int64_t *ebone, const real *etrans, const real *eshape, const uint8_t *moves,
                           double series_below, const double *series, int64_t series_terms,
                           int64_t C, const real *Kc, const real *Rc, const real *tc, double min_kappa,
                           int64_t H, int64_t W, double reach, double edge, double sat, double undecided,
                           const real *target,
                           int64_t num_sums, const int64_t *layout, const double *map, int64_t threads,
                           double *JtJ, double *Jtr, double *cost, void *work, int64_t work_bytes) {
    const SUFFIX(equations_work) at = SUFFIX(equations_layout)(B, C, E, NB, D, num_sums);
    if (work_bytes < at.size || ((uintptr_t)work & 63) != 0) return 3;
    char *base = (char *)work;
    real *centers = (real *)(base + at.centers), *shapes = (real *)(base + at.shapes);
    real *directions = (real *)(base + at.directions), *tangents = (real *)(base + at.tangents);
    real *center = (real *)(base + at.center), *prec = (real *)(base + at.prec);
    uint8_t *valid = (uint8_t *)(base + at.valid);
    int status = SUFFIX(hand_twists)(B, NB, D, E, x, rest, mobile, parents, lengths, ebone, etrans, eshape, moves,
                                     series_below, series, series_terms, centers, shapes, directions,
                                     (real *)(base + at.twist), twist_work_layout(NB, D).size);
    if (status == 0)
        status = SUFFIX(project_twists)(B, C, E, centers, shapes, Kc, Rc, tc, min_kappa, center, prec, valid,
                                        tangents);
    if (status == 0)
        status = SUFFIX(hard_raster)(B * C, E, H, W, center, prec, valid, reach, edge, sat, undecided, target,
                                     0, 0, num_sums, layout,
                                     (double *)(base + at.sums), cost, threads);
    if (status == 0)
        status = SUFFIX(moment_equations)(B, C, E, 6, D, num_sums, (const double *)(base + at.sums), map, tangents,
                                          directions, JtJ, Jtr, (double *)(base + at.moments),
                                          (int64_t *)(base + at.columns));
    return status;
}
