/* Hard-min rasterisation of normalised conics and the per-conic pixel moments of the
 * normal equations, in one pass over each conic's exact row spans (the CPU fast path),
 * and the geometry feeding it (the hand's ellipsoids and twists, their projected conics).
 *
 * The same computation as torchconic.raster.pixel_pairs + rasterize_pairs (tau = 0),
 * torchconic.jacobian._winner_moments, torchconic.projection.project_ellipsoid_twists and
 * torchconic.hand.HandModel.ellipsoid_twists, written as plain loops so that a 3-camera
 * 320x240 frame costs one visit per (conic, pixel) pair instead of a few hundred tensor
 * ops. The arithmetic follows the torch path operation by operation, in the tensors' own
 * precision and without contractions (compiled with -ffp-contract=off), so the pixel sets
 * and winners are the same up to rounding; the moment sums are accumulated in double.
 * Tested against the torch path in tests/test_cpu_kernel.py.
 *
 * Every constant shared with the torch code (thresholds, series, the layout of the moment
 * sums) is an argument; the caller (torchconic/cpu_kernel.py) checks every array's shape,
 * type and device before calling, so the kernels trust their sizes. No torch or Python
 * headers: any C99 compiler builds this file.
 *
 * Layout: K = num_images * E conics, conic k belongs to image k / E; images are
 * H x W, row-major, consecutive. Pixel (u, v) of conic k is inside its support when
 * d^T A d <= reach (d = (u, v) - m0, reach = 1 + edge_width).
 *
 * The kernels are written once, in hard_raster_impl.h (tracking: render, moments, geometry),
 * field_raster_impl.h (learning: the hard or soft field and its VJP, threaded over images) and
 * lm_step_impl.h (the solver's damped step), and
 * included below once per real type: `real` is the element type, EXP its exp, SUFFIX(name)
 * pastes the type's suffix onto a name.
 */
#define _POSIX_C_SOURCE 200809L /* pthreads under -std=c99 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifndef _WIN32
#include <pthread.h>
#define TORCHCONIC_THREADS 1
#endif

/* The highest power of du or dv a moment sum may ask for (the accumulators' size). */
#define SUM_MAX_POWER 4
/* hard_raster's tiles: rows per tile (the unit its threads share out), and tiles per round (the
 * size of the buffer of their sums: TILE_GROUP * E * num_sums doubles, about 1.6 MB for a hand). */
#define BAND_ROWS 32
#define TILE_GROUP 256

int64_t sum_layout_max_power(void) { return SUM_MAX_POWER; }

/* Whether every row {weight, a, b, factor} of a moment layout is one the kernel can sum. */
static int sum_layout_ok(int64_t num_sums, const int64_t *layout) {
    for (int64_t j = 0; j < num_sums; ++j) {
        const int64_t *L = layout + 4 * j;
        if (L[0] < 0 || L[0] > 1 || L[1] < 0 || L[1] > SUM_MAX_POWER || L[2] < 0 || L[2] > SUM_MAX_POWER)
            return 0;
    }
    return 1;
}

/* Offsets into hand_twists' work buffer (in reals) and its size: per bone the world
 * rotation (9), the rotation rates (9), the tip (3) and the rotation vector (3), then
 * the (6, D) twists of the current state. */
typedef struct {
    int64_t rot, rates, tips, rv, tw, size;
} twist_work;

static twist_work twist_work_layout(int64_t NB, int64_t D) {
    twist_work at;
    at.rot = 0;
    at.rates = at.rot + 9 * NB;
    at.tips = at.rates + 9 * NB;
    at.rv = at.tips + 3 * NB;
    at.tw = at.rv + 3 * NB;
    at.size = at.tw + 6 * D;
    return at;
}

/* The size (in reals) of the work buffer hand_twists_f32/_f64 need. */
int64_t hand_twists_work_size(int64_t NB, int64_t D) { return twist_work_layout(NB, D).size; }

/* ------------------------------------------------------------------------- threads
 * The field kernels (field_raster, field_vjp) split their work by image: image i of the
 * num_images = B * C reads only its own E conics and writes only its own pixels and its
 * conics' sums, so threads share nothing but a counter and the result does not depend on
 * the number of threads (each image is computed by one thread, in the same order);
 * hard_raster splits it by tiles of rows the same way (see there). The
 * caller picks the count (torch.get_num_threads(), see cpu_kernel.py); threads are started
 * per call and joined before it returns (nothing spins between calls, where torch's own
 * pool runs), and a thread that cannot be started leaves its share to the others. */
#define MAX_THREADS 256

typedef void (*image_fn)(const void *job, int64_t image);

typedef struct {
    image_fn fn;
    const void *job;
    int64_t count;
    int64_t *next; /* the next image to take */
} image_queue;

static void *image_worker(void *arg) {
    const image_queue *queue = (const image_queue *)arg;
    for (;;) {
        const int64_t i = __atomic_fetch_add(queue->next, 1, __ATOMIC_RELAXED);
        if (i >= queue->count) return 0;
        queue->fn(queue->job, i);
    }
}

/* fn(job, i) for every item i in [0, count) (an image, or one of hard_raster's tiles), on up to
 * `threads` threads (the caller's included). */
static void for_each_image(int64_t count, int64_t threads, image_fn fn, const void *job) {
    int64_t next = 0;
    image_queue queue = {fn, job, count, &next};
#ifdef TORCHCONIC_THREADS
    pthread_t extra[MAX_THREADS];
    int64_t started = 0;
    if (threads > count) threads = count;
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    for (int64_t t = 1; t < threads; ++t)
        if (pthread_create(&extra[started], 0, image_worker, &queue) == 0) ++started;
    image_worker(&queue);
    for (int64_t t = 0; t < started; ++t) pthread_join(extra[t], 0);
#else
    (void)threads;
    image_worker(&queue);
#endif
}

int64_t threads_supported(void) {
#ifdef TORCHCONIC_THREADS
    return MAX_THREADS;
#else
    return 1;
#endif
}

#define real float
#define EXP expf
#define SUFFIX(name) name##_f32
#include "hard_raster_impl.h"
#include "field_raster_impl.h"
#include "lm_step_impl.h"
#undef real
#undef EXP
#undef SUFFIX

#define real double
#define EXP exp
#define SUFFIX(name) name##_f64
#include "hard_raster_impl.h"
#include "field_raster_impl.h"
#include "lm_step_impl.h"
#undef real
#undef EXP
#undef SUFFIX
