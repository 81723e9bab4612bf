/*
 * Native CPU compositing for rosejax (forward and backward of rasterize.composite).
 *
 * Built as the CPython extension module rosejax.render._rasterc (see setup.py); the module
 * itself is empty, the plain C functions rj_* below are called through ctypes
 * (rosejax/render/native.py) from jax.pure_callback.
 *
 * Semantics (exactly those of rasterize.composite / render_reference, the 3DGS forward):
 * for every pixel centre (u, v) of a TILE x TILE tile, walk the tile's front-to-back list:
 *   dx = u - mx, dy = v - my, power = -0.5 (a dx^2 + c dy^2) - b dx dy, skip if power > 0,
 *   raw = o exp(power), skip if raw < ALPHA_MIN, alpha = min(raw, ALPHA_MAX),
 *   test_T = T (1 - alpha); test_T < T_MIN stops the pixel; else acc += alpha T v, T = test_T.
 *
 * Work layout: OpenMP over tiles (dynamic schedule). Inside a tile, one SIMD vector holds one
 * tile row of 8 pixels (8 lanes) or two rows (16 lanes, AVX-512). The tile list is walked in
 * batches:
 *  phase 1, Gaussian by Gaussian: the per-pixel step for every vector of rows the Gaussian
 *    can reach (a conservative row culling, see row_candidates), recording the (vector,
 *    Gaussian) pairs that contribute to at least one pixel;
 *  phase 2: the channel work of those pairs, with the accumulators in registers (blocks of up
 *    to 8 channels), in list order.
 * Vectors whose pixels have all stopped drop out; the tile stops when every one has.
 *
 * The backward re-walks the lists front to back (as rasterize._composite_bwd does) with the
 * same per-pixel step as the forward, so it reproduces the forward's transmittances and
 * stopping points bit for bit; the "colour behind Gaussian i" is g.C_final minus the running
 * prefix. The gradients of one (tile, Gaussian) pair are summed over the tile's pixels in a
 * fixed order into that pair's own slot; the slots are then added into the per-Gaussian
 * gradients in slot order (tile order, then list order), the Gaussians partitioned over the
 * threads. Results are deterministic and do not depend on the number of threads.
 *
 * ISA: the kernel section at the end of this file is compiled three times (the file includes
 * itself): for the build's baseline (x86-64-v2 on x86-64), for AVX2 + FMA, and for AVX-512
 * (F + DQ); the best one the CPU supports is picked at run time (__builtin_cpu_supports),
 * never -march=native. The versions may differ in the last bits (FMA contraction, the lane
 * order of the pixel sums); each one is deterministic. The exp is our own (Cephes expf,
 * about 1 ulp), not libm's.
 */

#ifndef RJ_KERNEL_PASS
/* ================================ shared part ================================ */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifdef _OPENMP
#include <omp.h>
#endif

#if defined(__SSE2__)
#include <immintrin.h>
#endif

#define RJ_ABI_VERSION 2
#define TILE 8
#define FWD_BATCH 32 /* Gaussians per phase-1 / phase-2 round of the forward */
#define BWD_BATCH 16 /* ... of the backward (its per-pair records are larger) */

#define EXPORT __attribute__((visibility("default")))
#define ALWAYS static inline __attribute__((always_inline))

/* the extra ISA passes need GCC's target pragmas and x86 intrinsics */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && !defined(RJ_NO_ISA_PASSES)
#define RJ_X86_PASSES 1
#else
#define RJ_X86_PASSES 0
#endif

typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));

ALWAYS int mask8_generic(v8i m) {
    int r = 0;
    for (int i = 0; i < 8; i++) r |= (m[i] != 0) << i;
    return r;
}

/* sums of 8 vectors of 8 lanes, each in the fixed order ((x0+x4)+(x1+x5)) + ((x2+x6)+(x3+x7)) */
#if defined(__SSE2__)
typedef union { v8f v; __m128 h[2]; } u8f;
ALWAYS void reduce8x8(const v8f *x, float out[8]) {
    __m128 s[8];
    for (int i = 0; i < 8; i++) {
        u8f u = {x[i]};
        s[i] = _mm_add_ps(u.h[0], u.h[1]);
    }
#if defined(__SSE3__)
    const __m128 a0 = _mm_hadd_ps(s[0], s[1]), a1 = _mm_hadd_ps(s[2], s[3]);
    const __m128 a2 = _mm_hadd_ps(s[4], s[5]), a3 = _mm_hadd_ps(s[6], s[7]);
    _mm_storeu_ps(out, _mm_hadd_ps(a0, a1));
    _mm_storeu_ps(out + 4, _mm_hadd_ps(a2, a3));
#else
    for (int i = 0; i < 8; i++) {
        float f[4];
        _mm_storeu_ps(f, s[i]);
        out[i] = (f[0] + f[1]) + (f[2] + f[3]);
    }
#endif
}
#else
ALWAYS void reduce8x8(const v8f *x, float out[8]) {
    for (int i = 0; i < 8; i++)
        out[i] = ((x[i][0] + x[i][4]) + (x[i][1] + x[i][5])) + ((x[i][2] + x[i][6]) + (x[i][3] + x[i][7]));
}
#endif

typedef struct {
    const float *means, *conics, *opac, *values;
    const int32_t *ids, *tstart, *tcount;
    const float *cull; /* per Gaussian: q = c - b^2/a (0: no row culling), L = ln(o / ALPHA_MIN) */
    int64_t n, cap;
    int32_t ch, width, height, ntx, nty;
    float amax, amin, tmin;
} Scene;

typedef struct { float mx, my, a, b, c, o; } GP;

typedef struct {
    const float *acc, *t_final, *g_acc, *g_t;
} Cotangents;

ALWAYS GP load_gp(const Scene *s, int64_t gid) {
    GP g;
    g.mx = s->means[2 * gid];
    g.my = s->means[2 * gid + 1];
    g.a = s->conics[3 * gid];
    g.b = s->conics[3 * gid + 1];
    g.c = s->conics[3 * gid + 2];
    g.o = s->opac[gid];
    return g;
}

/* the tile's list as [start, start + count), clipped to the id buffer */
ALWAYS void tile_list(const Scene *s, int64_t t, int64_t *start, int64_t *count) {
    int64_t st = s->tstart[t], ct = s->tcount[t];
    if (st < 0) st = 0;
    if (st > s->cap) st = s->cap;
    if (ct < 0) ct = 0;
    if (ct > s->cap - st) ct = s->cap - st;
    *start = st;
    *count = ct;
}

/*
 * Per-Gaussian data of the row culling. For a row at offset dy from the mean, the largest
 * power over all x is -q dy^2 / 2 with q = c - b^2 / a (a > 0, q > 0 for a positive definite
 * conic), and a pixel passes the alpha floor only if power >= -L, L = ln(o / ALPHA_MIN).
 */
static void cull_prepass(const float *conics, const float *opac, int64_t n, float amin, float *cull) {
#pragma omp parallel for schedule(static)
    for (int64_t i = 0; i < n; i++) {
        const double a = conics[3 * i], b = conics[3 * i + 1], c = conics[3 * i + 2], o = opac[i];
        double q = c - b * b / a;
        double l;
        if (o > 0.0 && o <= 3.0e38) {
            l = log(o / (double)amin);
        } else if (o > 0.0) {
            l = 1.0e30; /* +inf opacity: no culling */
            q = 0.0;
        } else {
            l = -1.0e30; /* o <= 0 or NaN: raw = o * gauss never reaches the floor */
        }
        if (!(a > 0.0) || !(q > 0.0) || !(q < 1.0e30)) q = 0.0;
        cull[2 * i] = (float)q;
        cull[2 * i + 1] = (float)l;
    }
}

/*
 * Channel blocks with the accumulators in registers: NB (1..8) is a constant after inlining,
 * so every loop over k unrolls. RJ_BLOCKS(F, ch, ...) runs F over the blocks of ch channels.
 */
#define RJ_BLOCKS(F, ch, ...)                                  \
    for (int c0_ = 0; c0_ < (ch); c0_ += 8) {                  \
        switch ((ch) - c0_ < 8 ? (ch) - c0_ : 8) {             \
        case 1: F(c0_, 1, __VA_ARGS__); break;                 \
        case 2: F(c0_, 2, __VA_ARGS__); break;                 \
        case 3: F(c0_, 3, __VA_ARGS__); break;                 \
        case 4: F(c0_, 4, __VA_ARGS__); break;                 \
        case 5: F(c0_, 5, __VA_ARGS__); break;                 \
        case 6: F(c0_, 6, __VA_ARGS__); break;                 \
        case 7: F(c0_, 7, __VA_ARGS__); break;                 \
        default: F(c0_, 8, __VA_ARGS__); break;                \
        }                                                      \
    }

/* one ISA pass: its tile kernels and the scratch bytes they need per thread */
typedef struct {
    void (*fwd_tile)(const Scene *, int64_t, void *, float *, float *);
    void (*bwd_tile)(const Scene *, const Cotangents *, int64_t, void *, float *, uint8_t *);
    size_t (*fwd_scratch)(int ch);
    size_t (*bwd_scratch)(int ch);
    const char *name;
} Kernels;

/* ------------------------------------------------------------------------------------------ */
/* the kernel section below, compiled once per ISA */

#define RJ_CAT2(a, b) a##_##b
#define RJ_CAT(a, b) RJ_CAT2(a, b)
#define RJ_NAME(x) RJ_CAT(x, RJ_ISA)
#define RJ_KERNEL_PASS 1

#define RJ_ISA base
#define RJ_PASS 0
#include "raster.c"
#undef RJ_PASS
#undef RJ_ISA

#if RJ_X86_PASSES
#pragma GCC push_options
#pragma GCC target("avx2,fma")
#define RJ_ISA avx2
#define RJ_PASS 1
#include "raster.c"
#undef RJ_PASS
#undef RJ_ISA
#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx512f,avx512dq,avx2,fma")
#define RJ_ISA avx512
#define RJ_PASS 2
#include "raster.c"
#undef RJ_PASS
#undef RJ_ISA
#pragma GCC pop_options
#endif

static const Kernels kernels_base = {fwd_tile_base, bwd_tile_base, fwd_scratch_base, bwd_scratch_base, "base"};
#if RJ_X86_PASSES
static const Kernels kernels_avx2 = {fwd_tile_avx2, bwd_tile_avx2, fwd_scratch_avx2, bwd_scratch_avx2, "avx2"};
static const Kernels kernels_avx512 = {fwd_tile_avx512, bwd_tile_avx512, fwd_scratch_avx512, bwd_scratch_avx512,
                                       "avx512"};
#endif

/* 0 base, 1 AVX2 + FMA, 2 AVX-512: what this CPU runs */
static int isa_supported(void) {
#if RJ_X86_PASSES
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512dq")) return 2;
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return 1;
#endif
    return 0;
}

static int isa_chosen = -1; /* set once: the best supported, or ROSEJAX_NATIVE_ISA, or rj_set_isa */

static int isa_current(void) {
    int isa = __atomic_load_n(&isa_chosen, __ATOMIC_RELAXED);
    if (isa < 0) {
        isa = isa_supported();
        const char *env = getenv("ROSEJAX_NATIVE_ISA"); /* base / avx2 / avx512: at most the supported */
        if (env && !strcmp(env, "base")) isa = 0;
        if (env && !strcmp(env, "avx2") && isa > 1) isa = 1;
        __atomic_store_n(&isa_chosen, isa, __ATOMIC_RELAXED);
    }
    return isa;
}

static const Kernels *kernels(void) {
#if RJ_X86_PASSES
    switch (isa_current()) {
    case 2: return &kernels_avx512;
    case 1: return &kernels_avx2;
    default: break;
    }
#else
    (void)isa_current();
#endif
    return &kernels_base;
}

static int scene_init(Scene *s, const float *means, const float *conics, const float *opac,
                      const float *values, const int32_t *ids, int64_t cap, const int32_t *tstart,
                      const int32_t *tcount, int64_t n_tiles, int64_t n, int32_t ch, int32_t width,
                      int32_t height, float amax, float amin, float tmin) {
    if (width < 1 || height < 1 || ch < 1 || n < 0 || cap < 0) return 1;
    s->means = means;
    s->conics = conics;
    s->opac = opac;
    s->values = values;
    s->ids = ids;
    s->tstart = tstart;
    s->tcount = tcount;
    s->cull = NULL;
    s->n = n;
    s->cap = cap;
    s->ch = ch;
    s->width = width;
    s->height = height;
    s->ntx = (width + TILE - 1) / TILE;
    s->nty = (height + TILE - 1) / TILE;
    s->amax = amax;
    s->amin = amin;
    s->tmin = tmin;
    if ((int64_t)s->ntx * s->nty != n_tiles) return 2;
    return 0;
}

static void *aligned(size_t bytes) {
    void *p = NULL;
    if (posix_memalign(&p, 64, bytes ? bytes : 64)) return NULL;
    return p;
}

/* ------------------------------------------------------------------------------------------ */
/* exported API */

EXPORT int rj_abi_version(void) { return RJ_ABI_VERSION; }

EXPORT int rj_tile_size(void) { return TILE; }

/* OpenMP threads a parallel region would use (0: built without OpenMP) */
EXPORT int rj_max_threads(void) {
#ifdef _OPENMP
    return omp_get_max_threads();
#else
    return 0;
#endif
}

/* OpenMP threads of the following calls from this thread (tests); no-op without OpenMP */
EXPORT void rj_set_num_threads(int n) {
#ifdef _OPENMP
    if (n > 0) omp_set_num_threads(n);
#else
    (void)n;
#endif
}

/* the kernels in use: "base", "avx2" or "avx512" */
EXPORT const char *rj_isa(void) { return kernels()->name; }

/* the best ISA this CPU supports: 0 base, 1 AVX2 + FMA, 2 AVX-512 */
EXPORT int rj_isa_supported(void) { return isa_supported(); }

/* use these kernels from now on (clamped to what the CPU supports); returns the ISA set */
EXPORT int rj_set_isa(int isa) {
    const int best = isa_supported();
    if (isa < 0 || isa > best) isa = best;
    __atomic_store_n(&isa_chosen, isa, __ATOMIC_RELAXED);
    return isa;
}

/* returns 0 on success, 1 bad sizes, 2 tile count mismatch, 3 out of memory */
EXPORT int rj_composite_fwd(const float *means, const float *conics, const float *opac,
                            const float *values, const int32_t *ids, int64_t cap,
                            const int32_t *tstart, const int32_t *tcount, int64_t n_tiles, int64_t n,
                            int32_t ch, int32_t width, int32_t height, float amax, float amin,
                            float tmin, float *out_acc, float *out_t) {
    Scene s;
    int err = scene_init(&s, means, conics, opac, values, ids, cap, tstart, tcount, n_tiles, n, ch,
                         width, height, amax, amin, tmin);
    if (err) return err;
    float *cull = (float *)malloc(sizeof(float) * 2 * (size_t)(n > 0 ? n : 1));
    if (!cull) return 3;
    cull_prepass(conics, opac, n, amin, cull);
    s.cull = cull;
    const Kernels *kern = kernels();
    const size_t scratch_bytes = kern->fwd_scratch(ch);
    int failed = 0;
#pragma omp parallel
    {
        void *scratch = aligned(scratch_bytes);
        if (!scratch) {
#pragma omp atomic write
            failed = 1;
        }
#pragma omp for schedule(dynamic, 1)
        for (int64_t t = 0; t < n_tiles; t++) {
            if (scratch) kern->fwd_tile(&s, t, scratch, out_acc, out_t);
        }
        free(scratch);
    }
    free(cull);
    return failed ? 3 : 0;
}

EXPORT int rj_composite_bwd(const float *means, const float *conics, const float *opac,
                            const float *values, const int32_t *ids, int64_t cap,
                            const int32_t *tstart, const int32_t *tcount, int64_t n_tiles, int64_t n,
                            int32_t ch, int32_t width, int32_t height, float amax, float amin,
                            float tmin, const float *acc, const float *t_final, const float *g_acc,
                            const float *g_t, float *g_means, float *g_conics, float *g_opac,
                            float *g_values) {
    Scene s;
    int err = scene_init(&s, means, conics, opac, values, ids, cap, tstart, tcount, n_tiles, n, ch,
                         width, height, amax, amin, tmin);
    if (err) return err;
    const Cotangents ct = {acc, t_final, g_acc, g_t};
    const int64_t stride = 6 + ch; /* a slot / gradient row: mx, my, a, b, c, o, values... */
    float *grads = (float *)calloc((size_t)(n > 0 ? n : 1) * (size_t)stride, sizeof(float));
    int64_t *offs = (int64_t *)malloc(sizeof(int64_t) * (size_t)(n_tiles + 1));
    float *cull = (float *)malloc(sizeof(float) * 2 * (size_t)(n > 0 ? n : 1));
    if (!grads || !offs || !cull) {
        free(grads);
        free(offs);
        free(cull);
        return 3;
    }
    /* waves of consecutive tiles, each with at most ~32 MiB of slots (or one tile) */
    int64_t max_count = 0;
    offs[0] = 0;
    for (int64_t t = 0; t < n_tiles; t++) {
        int64_t st, cnt;
        tile_list(&s, t, &st, &cnt);
        offs[t + 1] = offs[t] + cnt;
        if (cnt > max_count) max_count = cnt;
    }
    int64_t budget = ((int64_t)32 << 20) / (int64_t)(sizeof(float) * stride);
    if (budget < max_count) budget = max_count;
    if (budget > offs[n_tiles]) budget = offs[n_tiles];
    if (budget < 1) budget = 1;
    float *slots = (float *)malloc(sizeof(float) * (size_t)(budget * stride));
    uint8_t *flags = (uint8_t *)malloc((size_t)budget);
    if (!slots || !flags) {
        free(grads);
        free(offs);
        free(cull);
        free(slots);
        free(flags);
        return 3;
    }
    cull_prepass(conics, opac, n, amin, cull);
    s.cull = cull;
    const Kernels *kern = kernels();
    const size_t scratch_bytes = kern->bwd_scratch(ch);
    int failed = 0;
    int64_t t0 = 0;
    while (t0 < n_tiles && !failed) {
        int64_t t1 = t0 + 1;
        while (t1 < n_tiles && offs[t1 + 1] - offs[t0] <= budget) t1++;
        const int64_t base = offs[t0];
#pragma omp parallel
        {
            void *scratch = aligned(scratch_bytes);
            if (!scratch) {
#pragma omp atomic write
                failed = 1;
            }
#pragma omp for schedule(dynamic, 1)
            for (int64_t t = t0; t < t1; t++) {
                if (scratch)
                    kern->bwd_tile(&s, &ct, t, scratch, slots + (offs[t] - base) * stride, flags + (offs[t] - base));
            }
            free(scratch);
            /* (implicit barrier) every thread adds the slots of its own Gaussians, in slot order */
            int me = 0, nth = 1;
#ifdef _OPENMP
            me = omp_get_thread_num();
            nth = omp_get_num_threads();
#endif
            /* this thread's Gaussians: a contiguous range of ids */
            const int64_t g_lo = n * me / nth, g_hi = n * (me + 1) / nth;
            int bad;
#pragma omp atomic read
            bad = failed;
            if (!bad) {
                for (int64_t t = t0; t < t1; t++) {
                    int64_t st, cnt;
                    tile_list(&s, t, &st, &cnt);
                    const int64_t off = offs[t] - base;
                    for (int64_t j = 0; j < cnt; j++) {
                        if (!flags[off + j]) continue;
                        const int64_t gid = ids[st + j];
                        if (gid < g_lo || gid >= g_hi) continue;
                        const float *o = slots + (off + j) * stride;
                        float *d = grads + gid * stride;
                        for (int64_t c = 0; c < stride; c++) d[c] += o[c];
                    }
                }
            }
        }
        t0 = t1;
    }
    /* split the per-Gaussian rows into the four outputs */
#pragma omp parallel for schedule(static)
    for (int64_t i = 0; i < n; i++) {
        const float *d = grads + i * stride;
        g_means[2 * i] = d[0];
        g_means[2 * i + 1] = d[1];
        g_conics[3 * i] = d[2];
        g_conics[3 * i + 1] = d[3];
        g_conics[3 * i + 2] = d[4];
        g_opac[i] = d[5];
        memcpy(g_values + i * ch, d + 6, sizeof(float) * (size_t)ch);
    }
    free(grads);
    free(offs);
    free(slots);
    free(flags);
    free(cull);
    return failed ? 3 : 0;
}

/* ------------------------------------------------------------------------------------------ */
/*
 * Binning (rasterize.bin_gaussians): every Gaussian with a non-empty tile box [x0, x0 + w) x
 * [y0, y0 + h) is listed in each tile of its box; the lists are tile-major and, within a tile,
 * front to back by depth, ties by Gaussian index (numpy's stable argsort of the depths: -0.0
 * equals 0.0, NaNs last). Slots are assigned in (depth rank, row-major position in the box)
 * order and cut at the capacity, exactly as the numpy / XLA binning does, so an overflowing
 * buffer holds the same (front-most) intersections.
 *
 * Work: a stable LSD radix sort of the depth keys of the listed Gaussians (3 passes of 11
 * bits), the slot prefix sum, then a counting sort by tile over K chunks of consecutive ranks:
 * each chunk's tile counts (whole boxes through a 2D difference array), their prefix sums in
 * (tile, chunk) order, and each chunk's fill. The result does not depend on K or on the
 * number of threads.
 */

/* a float depth as a uint32 in the order of numpy's sort: -0.0 == 0.0, every NaN equal and last */
static inline uint32_t depth_key(float f) {
    if (f != f) return 0xFFFFFFFFu;
    if (f == 0.0f) f = 0.0f;
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

#define SORT_BITS 11
#define SORT_BUCKETS (1 << SORT_BITS)

/* stable sort of (key, idx) by key; tmp_* are scratch of the same sizes; the result in key / idx */
static void radix_sort_keys(uint32_t *key, int32_t *idx, uint32_t *tmp_key, int32_t *tmp_idx, int64_t m,
                            int64_t *hist /* 3 * SORT_BUCKETS */) {
    memset(hist, 0, sizeof(int64_t) * 3 * SORT_BUCKETS);
    for (int64_t i = 0; i < m; i++) {
        const uint32_t k = key[i];
        hist[k & (SORT_BUCKETS - 1)]++;
        hist[SORT_BUCKETS + ((k >> SORT_BITS) & (SORT_BUCKETS - 1))]++;
        hist[2 * SORT_BUCKETS + (k >> (2 * SORT_BITS))]++;
    }
    uint32_t *ka = key, *kb = tmp_key;
    int32_t *ia = idx, *ib = tmp_idx;
    for (int p = 0; p < 3; p++) {
        int64_t *hp = hist + (size_t)p * SORT_BUCKETS;
        const int shift = p * SORT_BITS;
        const uint32_t kmask = p == 2 ? 0xFFFFFFFFu : (uint32_t)(SORT_BUCKETS - 1);
        if (m == 0 || hp[(ka[0] >> shift) & kmask] == m) continue; /* one digit for all: nothing moves */
        int64_t run = 0;
        for (int b = 0; b < SORT_BUCKETS; b++) {
            const int64_t c = hp[b];
            hp[b] = run;
            run += c;
        }
        for (int64_t i = 0; i < m; i++) {
            const int64_t pos = hp[(ka[i] >> shift) & kmask]++;
            kb[pos] = ka[i];
            ib[pos] = ia[i];
        }
        uint32_t *kt = ka;
        ka = kb;
        kb = kt;
        int32_t *it = ia;
        ia = ib;
        ib = it;
    }
    if (ka != key) {
        memcpy(key, ka, sizeof(uint32_t) * (size_t)m);
        memcpy(idx, ia, sizeof(int32_t) * (size_t)m);
    }
}

/* the slots [0, lim) of one Gaussian's box, row-major: F(tile) for each */
#define RJ_BOX_TILES(x0_, y0_, w_, h_, lim_, ntx_, F)                                 \
    do {                                                                             \
        int64_t left_ = (lim_);                                                      \
        for (int64_t yy_ = 0; yy_ < (h_) && left_ > 0; yy_++) {                      \
            const int64_t base_ = ((y0_) + yy_) * (int64_t)(ntx_) + (x0_);           \
            const int64_t ww_ = (w_) < left_ ? (w_) : left_;                         \
            for (int64_t xx_ = 0; xx_ < ww_; xx_++) F(base_ + xx_);                  \
            left_ -= ww_;                                                            \
        }                                                                            \
    } while (0)

/* with threads = 0: below this many intersections the binning runs on one thread */
#define BIN_PARALLEL_MIN 262144

/* first r in [lo, hi) with off[r] >= target (hi if none) */
static int64_t first_at_least(const int64_t *off, int64_t lo, int64_t hi, int64_t target) {
    while (lo < hi) {
        const int64_t mid = lo + (hi - lo) / 2;
        if (off[mid] < target) lo = mid + 1;
        else hi = mid;
    }
    return lo;
}

/*
 * returns 0 on success, 1 bad sizes, 3 out of memory, 4 a tile box outside the grid.
 * Outputs: ids (cap; slots past the end 0), tstart / tcount (n_tiles), total (the required
 * capacity, saturated at 2^31 - 1). threads: 0 picks (one thread for small views), k > 0
 * splits the work in k chunks over up to k threads (tests: the result is the same for any k).
 */
EXPORT int rj_bin(const int32_t *x0, const int32_t *y0, const int32_t *w, const int32_t *h,
                  const float *depths, int64_t n, int32_t ntx, int64_t n_tiles, int64_t cap, int32_t threads,
                  int32_t *ids, int32_t *tstart, int32_t *tcount, int32_t *total_out) {
    if (n < 0 || n > INT32_MAX || ntx < 1 || n_tiles < 0 || n_tiles % ntx || cap < 0 || cap > INT32_MAX) return 1;
    const int64_t nty = n_tiles / ntx;
    /* the listed Gaussians and their intersections */
    int64_t m = 0, total = 0;
    for (int64_t i = 0; i < n; i++) {
        if (w[i] <= 0 || h[i] <= 0) continue;
        if (x0[i] < 0 || y0[i] < 0 || (int64_t)x0[i] + w[i] > ntx || (int64_t)y0[i] + h[i] > nty) return 4;
        m++;
        total += (int64_t)w[i] * h[i];
    }
    const int64_t used = total < cap ? total : cap; /* the slots in use */
    int nk = 1; /* chunks of ranks, one per thread */
    if (threads > 0) nk = threads;
#ifdef _OPENMP
    else if (used >= BIN_PARALLEL_MIN) nk = omp_get_max_threads();
#endif
    if (nk < 1) nk = 1;
    const int64_t dstride = (int64_t)ntx + 1, dsize = (nty + 1) * dstride;
    uint32_t *key = (uint32_t *)malloc(sizeof(uint32_t) * 2 * (size_t)(m > 0 ? m : 1));
    int32_t *idx = (int32_t *)malloc(sizeof(int32_t) * 2 * (size_t)(m > 0 ? m : 1));
    int64_t *off = (int64_t *)malloc(sizeof(int64_t) * (size_t)(m + 1));
    int64_t *hist = (int64_t *)malloc(sizeof(int64_t) * 3 * SORT_BUCKETS);
    int64_t *cur = (int64_t *)malloc(sizeof(int64_t) * (size_t)nk * (size_t)(n_tiles > 0 ? n_tiles : 1));
    int32_t *diff = (int32_t *)malloc(sizeof(int32_t) * (size_t)nk * (size_t)dsize);
    int64_t *rank_lo = (int64_t *)malloc(sizeof(int64_t) * (size_t)(nk + 1));
    int err = 0;
    if (!key || !idx || !off || !hist || !cur || !diff || !rank_lo) {
        err = 3;
        goto done;
    }
    for (int64_t i = 0, j = 0; i < n; i++) {
        if (w[i] <= 0 || h[i] <= 0) continue;
        key[j] = depth_key(depths[i]);
        idx[j++] = (int32_t)i;
    }
    radix_sort_keys(key, idx, key + m, idx + m, m, hist);
    /* first slot of each rank; the ranks with a slot below `used` */
    off[0] = 0;
    for (int64_t r = 0; r < m; r++) off[r + 1] = off[r] + (int64_t)w[idx[r]] * h[idx[r]];
    const int64_t m_used = first_at_least(off, 0, m, used);
    /* chunk k: the ranks whose first slot lies in [used k / nk, used (k + 1) / nk) */
    rank_lo[0] = 0;
    rank_lo[nk] = m_used;
    for (int k = 1; k < nk; k++) rank_lo[k] = first_at_least(off, rank_lo[k - 1], m_used, used * k / nk);
#pragma omp parallel num_threads(nk) if (nk > 1)
    {
#pragma omp for schedule(static)
        for (int k = 0; k < nk; k++) {
            /* whole boxes: +1 over a rectangle is four updates of a difference array */
            int32_t *df = diff + (size_t)k * (size_t)dsize;
            memset(df, 0, sizeof(int32_t) * (size_t)dsize);
            int64_t r = rank_lo[k];
            for (; r < rank_lo[k + 1] && off[r + 1] <= used; r++) {
                const int64_t g = idx[r];
                const int64_t a = (int64_t)y0[g] * dstride + x0[g], b = a + (int64_t)h[g] * dstride;
                df[a]++;
                df[a + w[g]]--;
                df[b]--;
                df[b + w[g]]++;
            }
            int64_t *cnt = cur + (size_t)k * (size_t)n_tiles;
            for (int64_t ty = 0; ty < nty; ty++) { /* 2D prefix sums, row by row */
                int32_t *row = df + ty * dstride;
                int32_t run = 0;
                for (int64_t tx = 0; tx < ntx; tx++) {
                    run += row[tx];
                    row[tx] = run + (ty ? row[tx - dstride] : 0);
                    cnt[ty * ntx + tx] = row[tx];
                }
            }
            for (; r < rank_lo[k + 1]; r++) { /* the box cut by the capacity, tile by tile */
                const int64_t g = idx[r];
#define RJ_COUNT(t) cnt[t]++
                RJ_BOX_TILES(x0[g], y0[g], w[g], h[g], used - off[r], ntx, RJ_COUNT);
#undef RJ_COUNT
            }
        }
        /* (implicit barrier) list starts; cur becomes each chunk's write position per tile */
#pragma omp single
        {
            int64_t run = 0;
            for (int64_t t = 0; t < n_tiles; t++) {
                tstart[t] = (int32_t)run;
                for (int k = 0; k < nk; k++) {
                    int64_t *c = cur + (size_t)k * (size_t)n_tiles + t;
                    const int64_t cnt = *c;
                    *c = run;
                    run += cnt;
                }
                tcount[t] = (int32_t)(run - tstart[t]);
            }
        }
#pragma omp for schedule(static)
        for (int k = 0; k < nk; k++) {
            int64_t *pos = cur + (size_t)k * (size_t)n_tiles;
            for (int64_t r = rank_lo[k]; r < rank_lo[k + 1]; r++) {
                const int32_t g = idx[r];
#define RJ_FILL(t) ids[pos[t]++] = g
                RJ_BOX_TILES(x0[g], y0[g], w[g], h[g], used - off[r], ntx, RJ_FILL);
#undef RJ_FILL
            }
        }
    }
    if (cap > used) memset(ids + used, 0, sizeof(int32_t) * (size_t)(cap - used));
    *total_out = total > INT32_MAX ? INT32_MAX : (int32_t)total;
done:
    free(key);
    free(idx);
    free(off);
    free(hist);
    free(cur);
    free(diff);
    free(rank_lo);
    return err;
}
#undef RJ_BOX_TILES

/* ------------------------------------------------------------------------------------------ */
/* the (empty) Python module: it only exists so that setuptools builds and installs the library */

static struct PyModuleDef rj_module = {
    PyModuleDef_HEAD_INIT, "_rasterc",
    "Native compositing kernels of rosejax; called through ctypes by rosejax.render.native.", -1,
    NULL, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__rasterc(void) { return PyModule_Create(&rj_module); }

#else /* RJ_KERNEL_PASS */
/* ====================== kernel section (once per ISA) ======================== */
/*
 * RJ_PASS 0: baseline (8 lanes, SSE halves), 1: AVX2 + FMA (8 lanes), 2: AVX-512 (16 lanes,
 * two tile rows per vector). VL lanes per vector, RPV tile rows per vector, NV vectors per tile.
 */

#if RJ_PASS == 2
#define VL 16
#else
#define VL 8
#endif
#define RPV (VL / 8)
#define NV (TILE / RPV)

/* every name of this pass gets the pass's suffix */
#define vf RJ_NAME(vf)
#define vi RJ_NAME(vi)
#define uvf RJ_NAME(uvf)
#define Consts RJ_NAME(Consts)
#define RowEval RJ_NAME(RowEval)
#define TileState RJ_NAME(TileState)
#define FwdBatch RJ_NAME(FwdBatch)
#define BwdBatch RJ_NAME(BwdBatch)
#define rj_splat RJ_NAME(rj_splat)
#define rj_sel RJ_NAME(rj_sel)
#define rj_min RJ_NAME(rj_min)
#define rj_max RJ_NAME(rj_max)
#define rj_any RJ_NAME(rj_any)
#define rj_mask8 RJ_NAME(rj_mask8)
#define lane_x RJ_NAME(lane_x)
#define lane_y RJ_NAME(lane_y)
#define fold8 RJ_NAME(fold8)
#define vexp_nonpos RJ_NAME(vexp_nonpos)
#define row_candidates RJ_NAME(row_candidates)
#define row_step RJ_NAME(row_step)
#define tile_init RJ_NAME(tile_init)
#define lane_pixel RJ_NAME(lane_pixel)
#define fwd_block RJ_NAME(fwd_block)
#define gdotv_block RJ_NAME(gdotv_block)
#define dv_block RJ_NAME(dv_block)
#define fwd_tile_body RJ_NAME(fwd_tile_body)
#define bwd_tile_body RJ_NAME(bwd_tile_body)

typedef float vf __attribute__((vector_size(4 * VL)));
typedef int32_t vi __attribute__((vector_size(4 * VL)));

/*
 * ISA primitives (the generic forms cost 2-3 instructions more each): SPLAT(x); SEL(m, a, b)
 * = m ? a : b per lane; VMIN / VMAX (the second operand where the first is NaN); ANY(m): some
 * lane of the mask set; MASK8(m): bit i for lane i of an 8-lane mask.
 */
#if RJ_PASS == 2
#define SPLAT(x) ((vf)_mm512_set1_ps(x))
#define SEL(m, a, b) \
    ((vf)_mm512_mask_blend_ps(_mm512_movepi32_mask((__m512i)(m)), (__m512)(b), (__m512)(a)))
#define VMIN(a, b) ((vf)_mm512_min_ps((__m512)(a), (__m512)(b)))
#define VMAX(a, b) ((vf)_mm512_max_ps((__m512)(a), (__m512)(b)))
#define ANY(m) (_mm512_movepi32_mask((__m512i)(m)) != 0)
#define MASK8(m) _mm256_movemask_ps((__m256)(m))
#elif RJ_PASS == 1
#define SPLAT(x) ((vf)_mm256_set1_ps(x))
#define SEL(m, a, b) ((vf)_mm256_blendv_ps((__m256)(b), (__m256)(a), (__m256)(m)))
#define VMIN(a, b) ((vf)_mm256_min_ps((__m256)(a), (__m256)(b)))
#define VMAX(a, b) ((vf)_mm256_max_ps((__m256)(a), (__m256)(b)))
#define ANY(m) (!_mm256_testz_ps((__m256)(m), (__m256)(m)))
#define MASK8(m) _mm256_movemask_ps((__m256)(m))
#elif defined(__SSE4_1__)
typedef union { vf v; vi m; __m128 h[2]; } uvf;
ALWAYS vf rj_splat(float x) {
    uvf r;
    r.h[0] = r.h[1] = _mm_set1_ps(x);
    return r.v;
}
ALWAYS vf rj_sel(vi m, vf a, vf b) {
    uvf ua = {.v = a}, ub = {.v = b}, um = {.m = m}, r;
    r.h[0] = _mm_blendv_ps(ub.h[0], ua.h[0], um.h[0]);
    r.h[1] = _mm_blendv_ps(ub.h[1], ua.h[1], um.h[1]);
    return r.v;
}
ALWAYS vf rj_min(vf a, vf b) {
    uvf ua = {.v = a}, ub = {.v = b}, r;
    r.h[0] = _mm_min_ps(ua.h[0], ub.h[0]);
    r.h[1] = _mm_min_ps(ua.h[1], ub.h[1]);
    return r.v;
}
ALWAYS vf rj_max(vf a, vf b) {
    uvf ua = {.v = a}, ub = {.v = b}, r;
    r.h[0] = _mm_max_ps(ua.h[0], ub.h[0]);
    r.h[1] = _mm_max_ps(ua.h[1], ub.h[1]);
    return r.v;
}
ALWAYS int rj_any(vi m) {
    uvf u = {.m = m};
    return _mm_movemask_ps(_mm_or_ps(u.h[0], u.h[1])) != 0;
}
ALWAYS int rj_mask8(vi m) {
    uvf u = {.m = m};
    return _mm_movemask_ps(u.h[0]) | (_mm_movemask_ps(u.h[1]) << 4);
}
#define SPLAT(x) rj_splat(x)
#define SEL(m, a, b) rj_sel(m, a, b)
#define VMIN(a, b) rj_min(a, b)
#define VMAX(a, b) rj_max(a, b)
#define ANY(m) rj_any(m)
#define MASK8(m) rj_mask8(m)
#else
ALWAYS vf rj_splat(float x) { return (vf){0.0f} + x; }
ALWAYS vf rj_sel(vi m, vf a, vf b) { return (vf)((m & (vi)a) | (~m & (vi)b)); }
#define SPLAT(x) rj_splat(x)
#define SEL(m, a, b) rj_sel(m, a, b)
#define VMIN(a, b) SEL((a) < (b), a, b)
#define VMAX(a, b) SEL((a) > (b), a, b)
#define ANY(m) (mask8_generic(m) != 0)
#define MASK8(m) mask8_generic(m)
#endif

/* pixel offsets of the lanes inside a vector: column, and row within the vector's rows */
#if VL == 16
static const vf lane_x = {0.f, 1.f, 2.f, 3.f, 4.f, 5.f, 6.f, 7.f, 0.f, 1.f, 2.f, 3.f, 4.f, 5.f, 6.f, 7.f};
static const vf lane_y = {0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 1.f, 1.f, 1.f, 1.f, 1.f, 1.f, 1.f, 1.f};
/* the two 8-lane halves added (lane l + lane l + 8) */
ALWAYS v8f fold8(vf x) {
    union { vf v; v8f h[2]; } u = {x};
    return u.h[0] + u.h[1];
}
#else
static const vf lane_x = {0.f, 1.f, 2.f, 3.f, 4.f, 5.f, 6.f, 7.f};
ALWAYS v8f fold8(vf x) { return x; }
#endif

/* the thresholds as vectors (locals: a store through a float* cannot force reloads) */
typedef struct { vf amax, amin, tmin; } Consts;

/* exp(x) for x <= 0 (Cephes expf: about 1 ulp), flushed to ~2^-126 below x = -87 */
ALWAYS vf vexp_nonpos(vf x) {
    x = VMAX(x, SPLAT(-87.0f));
    const vf magic = SPLAT(12582912.0f); /* 1.5 * 2^23: adding it rounds to an integer */
    const vf t = x * 1.44269504088896341f + magic;
    const vf kf = t - magic;
    const vi k = (vi)t - (vi)magic;
    vf r = x - kf * 0.693359375f;
    r = r - kf * -2.12194440e-4f;
    vf y = SPLAT(1.9875691500e-4f);
    y = y * r + 1.3981999507e-3f;
    y = y * r + 8.3334519073e-3f;
    y = y * r + 4.1665795894e-2f;
    y = y * r + 1.6666665459e-1f;
    y = y * r + 5.0000001201e-1f;
    y = y * (r * r) + r + 1.0f;
    const vi e = (k + 127) << 23;
    return y * (vf)e;
}

/*
 * Bitmask of the tile's vectors (bit v: rows RPV v ... RPV v + RPV - 1) in which this
 * Gaussian can pass the alpha floor: rows with q dy^2 / 2 <= L. Conservative: the slack (1e-5
 * of the size of the terms of the power over the tile, some 30 times the float32 rounding of
 * its evaluation, and 1e-5 relative for the rounding of this test) keeps every row in which
 * the per-pixel test of row_step could accept a pixel: culling never changes a result.
 */
ALWAYS int row_candidates(const Scene *s, const GP *g, int64_t gid, float x0, float y0) {
    const float q = s->cull[2 * gid], l0 = s->cull[2 * gid + 1];
    if (l0 < -1.0e29f) return 0;
    if (q == 0.0f) return (1 << NV) - 1;
    const float dxm = fabsf(x0 + 0.5f * (TILE - 1) - g->mx) + 0.5f * (TILE - 1);
    const float dym = fabsf(y0 + 0.5f * (TILE - 1) - g->my) + 0.5f * (TILE - 1);
    const float mag = fabsf(g->a) * dxm * dxm + fabsf(g->c) * dym * dym + 2.0f * fabsf(g->b) * dxm * dym;
    const float lim = (l0 + 1e-5f * mag + 1e-5f) * (1.0f + 1e-5f);
    if (!(lim >= 0.0f)) return lim < 0.0f ? 0 : (1 << NV) - 1; /* NaN: no culling */
    const v8f rows = {0.f, 1.f, 2.f, 3.f, 4.f, 5.f, 6.f, 7.f};
    const v8f dy = (rows + y0) - g->my;
    const v8f lhs = ((0.5f * q) * dy) * dy;
    const int m = MASK8(lhs <= ((v8f){0.0f} + lim));
#if RPV == 2
    const int p = m | (m >> 1); /* vector v holds rows 2v, 2v + 1 */
    return (p & 1) | ((p >> 1) & 2) | ((p >> 2) & 4) | ((p >> 3) & 8);
#else
    return m;
#endif
}

typedef struct {
    vf gauss, raw, alpha, w, t_before;
    vi use;
} RowEval;

/*
 * One Gaussian against one vector of pixels (ys: their rows): the 3DGS per-pixel step.
 * Updates the transmittance and the live mask in place (live: in the image, not stopped).
 */
ALWAYS RowEval row_step(const Consts *k, const GP *g, vf xs, vf ys, vf *T, vi *live) {
    RowEval e;
    const vf dx = xs - g->mx;
    const vf dy = ys - g->my;
    const vf power = -0.5f * (g->a * dx * dx + g->c * dy * dy) - g->b * dx * dy;
    const vf zero = SPLAT(0.0f);
    e.gauss = vexp_nonpos(VMIN(power, zero));
    e.raw = g->o * e.gauss;
    e.alpha = VMIN(e.raw, k->amax);
    const vi valid = (power <= zero) & (e.raw >= k->amin) & *live;
    const vf t_after = *T * (1.0f - e.alpha);
    const vi stop = valid & (t_after < k->tmin);
    e.use = valid & ~stop;
    e.t_before = *T;
    e.w = SEL(e.use, e.alpha * *T, zero);
    *T = SEL(e.use, t_after, *T);
    *live = *live & ~stop;
    return e;
}

typedef struct {
    vf xs, ys[NV], T[NV];
    vi live[NV];
    float x0, y0;
    int tx, ty, vecs; /* vecs: bitmask of the vectors with live pixels */
} TileState;

ALWAYS void tile_init(const Scene *s, int64_t t, TileState *ts, Consts *k) {
    ts->tx = (int)(t % s->ntx);
    ts->ty = (int)(t / s->ntx);
    ts->x0 = (float)(ts->tx * TILE);
    ts->y0 = (float)(ts->ty * TILE);
    ts->xs = lane_x + ts->x0;
    const vi in_x = ts->xs < SPLAT((float)s->width);
    ts->vecs = 0;
    for (int v = 0; v < NV; v++) {
#if VL == 16
        ts->ys[v] = lane_y + (ts->y0 + (float)(RPV * v));
#else
        ts->ys[v] = SPLAT(ts->y0 + (float)v);
#endif
        ts->T[v] = SPLAT(1.0f);
        ts->live[v] = in_x & (ts->ys[v] < SPLAT((float)s->height));
        if (ANY(ts->live[v])) ts->vecs |= 1 << v;
    }
    k->amax = SPLAT(s->amax);
    k->amin = SPLAT(s->amin);
    k->tmin = SPLAT(s->tmin);
}

/* pixel of lane l of vector v, or -1 outside the image */
ALWAYS int64_t lane_pixel(const Scene *s, const TileState *ts, int v, int l) {
    const int xx = ts->tx * TILE + (l & 7), yy = ts->ty * TILE + RPV * v + (l >> 3);
    if (xx >= s->width || yy >= s->height) return -1;
    return (int64_t)yy * s->width + xx;
}

/* ------------------------------------------------------------------------------------------ */
/* forward */

typedef struct {
    vf w[NV][FWD_BATCH];
    const float *v[NV][FWD_BATCH];
    int n[NV];
} FwdBatch;

static size_t RJ_NAME(fwd_scratch)(int ch) {
    return sizeof(FwdBatch) + sizeof(vf) * (size_t)NV * (size_t)ch + 64;
}

/* acc[c0 + k] += sum_i w[i] * v[i][c0 + k], in the order of i */
ALWAYS void fwd_block(int c0, const int NB, vf *acc, const vf *w, const float *const *v, int n) {
    vf a[8];
    for (int k = 0; k < NB; k++) a[k] = acc[c0 + k];
    for (int i = 0; i < n; i++) {
        const vf wi = w[i];
        const float *vi_ = v[i] + c0;
        for (int k = 0; k < NB; k++) a[k] += wi * vi_[k];
    }
    for (int k = 0; k < NB; k++) acc[c0 + k] = a[k];
}

ALWAYS void fwd_tile_body(const Scene *s, int64_t t, void *scratch, float *out_acc, float *out_t) {
    const int ch = s->ch;
    FwdBatch *b = (FwdBatch *)scratch;
    vf *accv = (vf *)((char *)scratch + ((sizeof(FwdBatch) + 63) & ~(size_t)63));
    TileState ts;
    Consts k;
    tile_init(s, t, &ts, &k);
    memset(accv, 0, sizeof(vf) * (size_t)NV * ch);
    int64_t start, count;
    tile_list(s, t, &start, &count);
    int vecs = ts.vecs;
    int64_t j = 0;
    while (j < count && vecs) {
        const int64_t j_end = count - j < FWD_BATCH ? count : j + FWD_BATCH;
        for (int v = 0; v < NV; v++) b->n[v] = 0;
        /* phase 1: the per-pixel steps, Gaussian by Gaussian */
        for (; j < j_end && vecs; j++) {
            const int64_t gid = s->ids[start + j];
            if (gid < 0 || gid >= s->n) continue;
            const GP g = load_gp(s, gid);
            const int cand = row_candidates(s, &g, gid, ts.x0, ts.y0) & vecs;
            if (!cand) continue;
            const float *vals = s->values + gid * ch;
            int dead = 0;
            for (int bits = cand; bits; bits &= bits - 1) {
                const int v = __builtin_ctz(bits);
                const RowEval e = row_step(&k, &g, ts.xs, ts.ys[v], &ts.T[v], &ts.live[v]);
                const int m = b->n[v];
                b->w[v][m] = e.w;
                b->v[v][m] = vals;
                b->n[v] = m + ANY(e.use);
                dead |= !ANY(ts.live[v]) << v;
            }
            vecs &= ~dead;
        }
        /* phase 2: acc += w v for the contributing pairs, vector by vector */
        for (int v = 0; v < NV; v++) {
            if (!b->n[v]) continue;
#define FWD_F(c0, NB, acc, w, vals, n) fwd_block(c0, NB, acc, w, vals, n)
            RJ_BLOCKS(FWD_F, ch, accv + (size_t)v * ch, b->w[v], b->v[v], b->n[v])
#undef FWD_F
        }
    }
    /* scatter the tile into the (H, W, ch) image */
    for (int v = 0; v < NV; v++) {
        const vf *a = accv + (size_t)v * ch;
        for (int l = 0; l < VL; l++) {
            const int64_t p = lane_pixel(s, &ts, v, l);
            if (p < 0) continue;
            float *o = out_acc + p * ch;
            for (int c = 0; c < ch; c++) o[c] = a[c][l];
            out_t[p] = ts.T[v][l];
        }
    }
}

/* ------------------------------------------------------------------------------------------ */
/* backward */

typedef struct {
    /* per contributing (vector, Gaussian) pair, by vector, in list order */
    vf w[NV][BWD_BATCH], t_before[NV][BWD_BATCH], alpha[NV][BWD_BATCH], gauss[NV][BWD_BATCH],
        gdotv[NV][BWD_BATCH];
    vi dmask[NV][BWD_BATCH]; /* used and unclamped: where dL/dalpha is not zero */
    int gi[NV][BWD_BATCH];   /* the pair's Gaussian in the batch */
    int n[NV];
    /* per Gaussian of the batch */
    GP g[BWD_BATCH];
    const float *v[BWD_BATCH];
    int64_t j[BWD_BATCH]; /* position in the tile list */
    int vecs[BWD_BATCH];  /* vectors where it contributes */
    int idx[BWD_BATCH][NV];
    int ng;
} BwdBatch;

static size_t RJ_NAME(bwd_scratch)(int ch) {
    return sizeof(BwdBatch) + sizeof(vf) * (size_t)NV * (size_t)ch + 64;
}

/* gdotv[i] (+)= sum_k G[c0 + k] * v_i[c0 + k] for the pairs of one vector */
ALWAYS void gdotv_block(int c0, const int NB, const vf *G, BwdBatch *b, int v) {
    vf gk[8];
    for (int k = 0; k < NB; k++) gk[k] = G[c0 + k];
    const int n = b->n[v];
    for (int i = 0; i < n; i++) {
        const float *vi_ = b->v[b->gi[v][i]] + c0;
        /* two partial sums (even and odd channels) halve the dependency chain */
        vf s0 = gk[0] * vi_[0], s1 = SPLAT(0.0f);
        for (int k = 1; k < NB; k++) {
            if (k & 1) s1 += gk[k] * vi_[k];
            else s0 += gk[k] * vi_[k];
        }
        b->gdotv[v][i] = c0 ? b->gdotv[v][i] + (s0 + s1) : s0 + s1;
    }
}

/* slot[6 + c0 + k] = sum over the Gaussian's pixels of w * G[c0 + k] */
ALWAYS void dv_block(int c0, const int NB, const vf *gv, int ch, const BwdBatch *b, int q, float *slot) {
    vf a[8];
    for (int k = 0; k < NB; k++) a[k] = SPLAT(0.0f);
    for (int bits = b->vecs[q]; bits; bits &= bits - 1) {
        const int v = __builtin_ctz(bits);
        const vf w = b->w[v][b->idx[q][v]];
        const vf *G = gv + (size_t)v * ch + c0;
        for (int k = 0; k < NB; k++) a[k] += w * G[k];
    }
    v8f a8[8];
    for (int k = 0; k < 8; k++) a8[k] = k < NB ? fold8(a[k]) : (v8f){0.0f};
    float tmp[8];
    reduce8x8(a8, tmp);
    for (int k = 0; k < NB; k++) slot[6 + c0 + k] = tmp[k];
}

/*
 * One tile: the gradients of each (tile, Gaussian) pair go to slot j of `slots` (stride
 * 6 + ch: mx, my, a, b, c, o, values...); flags[j] = 1 where the pair contributed.
 */
ALWAYS void bwd_tile_body(const Scene *s, const Cotangents *ct, int64_t t, void *scratch, float *slots,
                          uint8_t *flags) {
    const int ch = s->ch;
    const int64_t stride = 6 + ch;
    BwdBatch *b = (BwdBatch *)scratch;
    vf *gv = (vf *)((char *)scratch + ((sizeof(BwdBatch) + 63) & ~(size_t)63));
    TileState ts;
    Consts k;
    tile_init(s, t, &ts, &k);
    vf prefix[NV], gtot[NV], gtfin[NV];
    const vf zero = SPLAT(0.0f);
    /* upstream gradients of the tile, [vector][channel]; zero outside the image */
    memset(gv, 0, sizeof(vf) * (size_t)NV * ch);
    for (int v = 0; v < NV; v++) {
        prefix[v] = zero;
        gtot[v] = zero;
        gtfin[v] = zero;
        for (int l = 0; l < VL; l++) {
            const int64_t p = lane_pixel(s, &ts, v, l);
            if (p < 0) continue;
            const float *g = ct->g_acc + p * ch, *a = ct->acc + p * ch;
            float tot = 0.0f;
            for (int c = 0; c < ch; c++) {
                gv[(size_t)v * ch + c][l] = g[c];
                tot += g[c] * a[c]; /* g . C_final */
            }
            gtot[v][l] = tot;
            gtfin[v][l] = ct->g_t[p] * ct->t_final[p]; /* dL/dT_final * T_final */
        }
    }
    int64_t start, count;
    tile_list(s, t, &start, &count);
    memset(flags, 0, (size_t)count);
    int vecs = ts.vecs;
    int64_t j = 0;
    while (j < count && vecs) {
        const int64_t j_end = count - j < BWD_BATCH ? count : j + BWD_BATCH;
        for (int v = 0; v < NV; v++) b->n[v] = 0;
        b->ng = 0;
        /* phase 1: the per-pixel steps, Gaussian by Gaussian */
        for (; j < j_end && vecs; j++) {
            const int64_t gid = s->ids[start + j];
            if (gid < 0 || gid >= s->n) continue;
            const GP g = load_gp(s, gid);
            const int cand = row_candidates(s, &g, gid, ts.x0, ts.y0) & vecs;
            if (!cand) continue;
            const int q = b->ng;
            int dead = 0, used = 0;
            for (int bits = cand; bits; bits &= bits - 1) {
                const int v = __builtin_ctz(bits);
                const RowEval e = row_step(&k, &g, ts.xs, ts.ys[v], &ts.T[v], &ts.live[v]);
                const int m = b->n[v];
                b->w[v][m] = e.w;
                b->t_before[v][m] = e.t_before;
                b->alpha[v][m] = e.alpha;
                b->gauss[v][m] = e.gauss;
                b->dmask[v][m] = e.use & (e.raw <= k.amax);
                b->gi[v][m] = q;
                b->idx[q][v] = m;
                const int u = ANY(e.use);
                b->n[v] = m + u;
                used |= u << v;
                dead |= !ANY(ts.live[v]) << v;
            }
            vecs &= ~dead;
            if (used) {
                b->g[q] = g;
                b->v[q] = s->values + gid * ch;
                b->j[q] = j;
                b->vecs[q] = used;
                b->ng = q + 1;
            }
        }
        /* phase 2, vector by vector: g . v_i, then the sequential prefix and dL/dalpha */
        for (int v = 0; v < NV; v++) {
            const int n = b->n[v];
            if (!n) continue;
            const vf *G = gv + (size_t)v * ch;
#define GDV_F(c0, NB, G, b, v) gdotv_block(c0, NB, G, b, v)
            RJ_BLOCKS(GDV_F, ch, G, b, v)
#undef GDV_F
            vf pre = prefix[v];
            const vf tot = gtot[v], tf = gtfin[v];
            for (int i = 0; i < n; i++) {
                /* dL/dalpha_i = T_i g.v_i - (g.C_final - sum_{j<=i} w_j g.v_j + dL/dT_f T_f) / (1 - alpha_i) */
                const vf gd = b->gdotv[v][i], al = b->alpha[v][i];
                pre = pre + b->w[v][i] * gd;
                vf d_alpha = b->t_before[v][i] * gd - (tot - pre + tf) / (1.0f - al);
                d_alpha = SEL(b->dmask[v][i], d_alpha, zero);
                b->gauss[v][i] = d_alpha * b->gauss[v][i]; /* dL/do contributions */
                b->alpha[v][i] = d_alpha * al;             /* dL/dpower */
            }
            prefix[v] = pre;
        }
        /* phase 3, Gaussian by Gaussian: sums over its pixels */
        for (int q = 0; q < b->ng; q++) {
            const GP *g = &b->g[q];
            float *slot = slots + b->j[q] * stride;
            vf red[6] = {zero, zero, zero, zero, zero, zero}; /* mx, my, a, b, c, o */
            const vf dx = ts.xs - g->mx;
            for (int bits = b->vecs[q]; bits; bits &= bits - 1) {
                const int v = __builtin_ctz(bits);
                const int i = b->idx[q][v];
                const vf dy = ts.ys[v] - g->my;
                const vf d_pow = b->alpha[v][i];
                red[0] += d_pow * (g->a * dx + g->b * dy);
                red[1] += d_pow * (g->b * dx + g->c * dy);
                red[2] += d_pow * (-0.5f * dx * dx);
                red[3] += d_pow * (-dx * dy);
                red[4] += d_pow * (-0.5f * dy * dy);
                red[5] += b->gauss[v][i];
            }
            v8f r8[8];
            for (int i = 0; i < 6; i++) r8[i] = fold8(red[i]);
            r8[6] = r8[7] = (v8f){0.0f};
            float tmp[8];
            reduce8x8(r8, tmp);
            for (int i = 0; i < 6; i++) slot[i] = tmp[i];
#define DV_F(c0, NB, gv, ch, b, q, slot) dv_block(c0, NB, gv, ch, b, q, slot)
            RJ_BLOCKS(DV_F, ch, gv, ch, b, q, slot)
#undef DV_F
            flags[b->j[q]] = 1;
        }
    }
}

__attribute__((noinline)) static void RJ_NAME(fwd_tile)(const Scene *s, int64_t t, void *scratch,
                                                         float *out_acc, float *out_t) {
    fwd_tile_body(s, t, scratch, out_acc, out_t);
}

__attribute__((noinline)) static void RJ_NAME(bwd_tile)(const Scene *s, const Cotangents *ct, int64_t t,
                                                         void *scratch, float *slots, uint8_t *flags) {
    bwd_tile_body(s, ct, t, scratch, slots, flags);
}

#undef VL
#undef RPV
#undef NV
#undef vf
#undef vi
#undef uvf
#undef Consts
#undef RowEval
#undef TileState
#undef FwdBatch
#undef BwdBatch
#undef rj_splat
#undef rj_sel
#undef rj_min
#undef rj_max
#undef rj_any
#undef rj_mask8
#undef lane_x
#undef lane_y
#undef fold8
#undef vexp_nonpos
#undef row_candidates
#undef row_step
#undef tile_init
#undef lane_pixel
#undef fwd_block
#undef gdotv_block
#undef dv_block
#undef fwd_tile_body
#undef bwd_tile_body
#undef SPLAT
#undef SEL
#undef VMIN
#undef VMAX
#undef ANY
#undef MASK8

#endif /* RJ_KERNEL_PASS */
