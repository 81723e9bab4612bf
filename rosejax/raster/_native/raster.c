/*
 * Native CPU rendering for rosejax: the whole render (projection, footprint, binning,
 * compositing) and its backward, plus the compositing and the binning on their own (the
 * forward and backward of rasterize.composite, rasterize.bin_gaussians).
 *
 * Built as the CPython extension module rosejax.raster._rasterc (see setup.py); the module
 * itself is empty. The plain C functions rj_* below are called through ctypes
 * (rosejax/raster/native.py) from jax.pure_callback, and the rj_ffi_* handlers (the same
 * functions) are registered as XLA FFI custom calls, which hand XLA's buffers in and out
 * with no host callback at all.
 *
 * Semantics (exactly those of rasterize.composite / render_reference, the 3DGS forward):
 * for every pixel centre (u, v) of a TILE x TILE tile, walk the tile's front-to-back list:
 *   dx = u - mx, dy = v - my, power = -0.5 (a dx^2 + c dy^2) - b dx dy, skip if power > 0,
 *   raw = o exp(power), skip if raw < ALPHA_MIN, alpha = min(raw, ALPHA_MAX),
 *   test_T = T (1 - alpha); test_T < T_MIN stops the pixel; else acc += alpha T v, T = test_T.
 *
 * Work layout: OpenMP over tiles (dynamic schedule). Inside a tile, one SIMD vector holds one
 * tile row of 8 pixels (8 lanes) or two rows (16 lanes, AVX-512). Each Gaussian is one packed
 * 32-byte record (mean, conic, opacity, row-culling data), prefetched a few list places
 * ahead together with its values. The tile list is walked in batches:
 *  phase 1, Gaussian by Gaussian: the per-pixel step for all of the tile's vectors at once,
 *    the transmittances and live masks in registers (the vectors a conservative row culling
 *    rules out, see row_candidates, are masked), recording the (vector, Gaussian) pairs that
 *    contribute to at least one pixel;
 *  phase 2: the channel work of those pairs, with the accumulators in registers (blocks of up
 *    to 8 channels), in list order.
 * Vectors whose pixels have all stopped drop out; the tile stops when every one has.
 *
 * The backward re-walks the lists front to back (as rasterize._composite_bwd does) with the
 * same per-pixel step as the forward, so it reproduces the forward's transmittances and
 * stopping points bit for bit; the "colour behind Gaussian i" is g.C_final minus the running
 * prefix. The gradients of one (tile, Gaussian) pair are summed over the tile's pixels in a
 * fixed order (AVX-512: 16 sums at a time by a tree of in-register transposes) into that
 * pair's own slot; the slots are then added into the per-Gaussian gradients in slot order
 * (tile order, then list order), the Gaussians partitioned over the threads. Results are
 * deterministic and do not depend on the number of threads.
 *
 * The fused render (rj_render_fwd / rj_render_bwd) projects in double precision (the EWA
 * covariance, the opacity-aware footprint box, its tiles) and rounds to float32 where the JAX
 * path has float32 arrays; its backward is the chain rule of project.project by hand (see the
 * render section). Large per-call buffers come from a small cache (big_alloc), not fresh
 * mmaps.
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

/* -DRJ_TIMING: phase times (thread CPU ms) to stderr, for profiling builds only */
#ifdef RJ_TIMING
#include <stdio.h>
#include <time.h>
static double rj_now(void) {
    struct timespec t;
    clock_gettime(getenv("RJ_WALL") ? CLOCK_MONOTONIC : CLOCK_THREAD_CPUTIME_ID, &t);
    return t.tv_sec * 1e3 + t.tv_nsec * 1e-6;
}
#define TIC(name) double name = rj_now()
#define TOC(label, since) fprintf(stderr, "%s %.3f\n", label, rj_now() - (since))
#else
#define TIC(name) (void)0
#define TOC(label, since) (void)0
#endif

#define RJ_ABI_VERSION 3
#define TILE 8
#define FWD_BATCH 32 /* Gaussians per phase-1 / phase-2 round of the forward */
#define BWD_BATCH 16 /* ... of the backward (its per-pair records are larger) */
#define PREFETCH_AHEAD 6 /* list places between a Gaussian's prefetch and its use */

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

/*
 * One Gaussian's screen-space record, packed in 32 bytes so that the kernels touch one half
 * cache line per Gaussian: mean, conic, opacity, and the row-culling data q = c - b^2 / a
 * (0: no row culling) and L = ln(o / ALPHA_MIN) (see cull_record).
 */
typedef struct __attribute__((aligned(32))) { float mx, my, a, b, c, o, q, l; } GP;

/* channel planes of an (H, W, ch) image split into up to 4 arrays of (H, W, c[k]) */
typedef struct {
    int n;
    float *p[4];
    int c[4];
} Planes;

typedef struct {
    const GP *rec;
    const float *values;
    const int32_t *ids, *tstart, *tcount;
    int64_t n, cap;
    int32_t ch, width, height, ntx, nty;
    float amax, amin, tmin;
} Scene;

typedef struct {
    Planes acc, g_acc; /* (read only) */
    const float *t_final, *g_t;
} Cotangents;

ALWAYS GP load_gp(const Scene *s, int64_t gid) { return s->rec[gid]; }

/* prefetch the record and the values of the Gaussian `ahead` places down a tile's list */
ALWAYS void prefetch_gaussian(const Scene *s, int64_t slot, int64_t end) {
    if (slot >= end) return;
    const int64_t gid = s->ids[slot];
    if (gid < 0 || gid >= s->n) return;
    __builtin_prefetch(s->rec + gid);
    const float *v = s->values + gid * s->ch;
    for (int c = 0; c < s->ch; c += 16) __builtin_prefetch(v + c);
    __builtin_prefetch(v + s->ch - 1);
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
static inline void cull_record(GP *g, float amin) {
    const double a = g->a, b = g->b, c = g->c, o = g->o;
    double q = c - b * b / a;
    double l;
    if (o > 0.0 && o <= 3.0e38) {
        l = logf((float)(o / (double)amin));
    } else if (o > 0.0) {
        l = 1.0e30; /* +inf opacity: no culling */
        q = 0.0;
    } else {
        l = -1.0e30; /* o <= 0 or NaN: raw = o * gauss never reaches the floor */
    }
    if (!(a > 0.0) || !(q > 0.0) || !(q < 1.0e30)) q = 0.0;
    g->q = (float)q;
    g->l = (float)l;
}

/* the packed records of separate means (n, 2), conics (n, 3) and opacities (n) */
static void pack_records(const float *means, const float *conics, const float *opac, int64_t n, float amin,
                         GP *rec) {
#pragma omp parallel for schedule(static)
    for (int64_t i = 0; i < n; i++) {
        GP g;
        g.mx = means[2 * i];
        g.my = means[2 * i + 1];
        g.a = conics[3 * i];
        g.b = conics[3 * i + 1];
        g.c = conics[3 * i + 2];
        g.o = opac[i];
        cull_record(&g, amin);
        rec[i] = g;
    }
}

/* prefetch the pixels of tile t (its TILE rows) in every plane of pl */
static inline void prefetch_tile(const Scene *s, const Planes *pl, const float *extra0, const float *extra1,
                                 int64_t t) {
    const int64_t n_tiles = (int64_t)s->ntx * s->nty;
    if (t < 0 || t >= n_tiles) return;
    const int tx = (int)(t % s->ntx), ty = (int)(t / s->ntx);
    const int x0 = tx * TILE, w = s->width - x0 < TILE ? s->width - x0 : TILE;
    for (int r = 0; r < TILE; r++) {
        const int y = ty * TILE + r;
        if (y >= s->height) break;
        const int64_t p0 = (int64_t)y * s->width + x0;
        for (int q = 0; q < pl->n; q++) {
            const int cq = pl->c[q];
            if (!cq) continue;
            const char *a = (const char *)(pl->p[q] + p0 * cq), *e = (const char *)(pl->p[q] + (p0 + w) * cq);
            for (; a < e; a += 64) __builtin_prefetch(a);
            __builtin_prefetch(e - 1);
        }
        if (extra0) __builtin_prefetch(extra0 + p0), __builtin_prefetch(extra0 + p0 + w - 1);
        if (extra1) __builtin_prefetch(extra1 + p0), __builtin_prefetch(extra1 + p0 + w - 1);
    }
}

/* one plane of ch channels */
static Planes one_plane(const float *p, int ch) {
    Planes pl;
    memset(&pl, 0, sizeof pl);
    pl.n = 1;
    pl.p[0] = (float *)p;
    pl.c[0] = ch;
    return pl;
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
    void (*fwd_tile)(const Scene *, int64_t, void *, const Planes *, float *);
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

static int scene_init(Scene *s, const GP *rec, const float *values, const int32_t *ids, int64_t cap,
                      const int32_t *tstart, const int32_t *tcount, int64_t n_tiles, int64_t n, int32_t ch,
                      int32_t width, int32_t height, float amax, float amin, float tmin) {
    if (width < 1 || height < 1 || ch < 1 || n < 0 || cap < 0) return 1;
    s->rec = rec;
    s->values = values;
    s->ids = ids;
    s->tstart = tstart;
    s->tcount = tcount;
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

/*
 * Large per-call buffers (records, gradient slots, binning scratch) come from a small cache of
 * freed blocks instead of fresh mmaps: the pages stay mapped, so a call does not pay some
 * thousands of page faults for buffers the last call already had. big_alloc: 64-byte aligned,
 * not zeroed; big_free returns the block to the cache (best fit on the next big_alloc), or to
 * the system when the cache is full. Thread-safe (a spin lock around the cache).
 */
#define POOL_SLOTS 32
#define POOL_MIN ((size_t)1 << 16)            /* smaller blocks are not cached */
#define POOL_MAX_BYTES ((size_t)1 << 30)      /* at most this much held in the cache */
#define BLOCK_HDR 64
static struct {
    char *p[POOL_SLOTS];
    size_t size[POOL_SLOTS];
    int n;
    size_t bytes;
} pool;
static unsigned char pool_lock; /* a spin lock (test-and-set byte) */

static void pool_acquire(void) {
    while (__atomic_test_and_set(&pool_lock, __ATOMIC_ACQUIRE)) {
    }
}

static void pool_release(void) { __atomic_clear(&pool_lock, __ATOMIC_RELEASE); }

static void *big_alloc(size_t bytes) {
    if (!bytes) bytes = 64;
    char *blk = NULL;
    if (bytes >= POOL_MIN) {
        pool_acquire();
        int best = -1;
        for (int i = 0; i < pool.n; i++)
            if (pool.size[i] >= bytes && (best < 0 || pool.size[i] < pool.size[best])) best = i;
        if (best >= 0) {
            blk = pool.p[best];
            pool.bytes -= pool.size[best];
            pool.p[best] = pool.p[pool.n - 1];
            pool.size[best] = pool.size[pool.n - 1];
            pool.n--;
        }
        pool_release();
    }
    if (!blk) {
        const size_t total = bytes + (bytes >= POOL_MIN ? bytes / 8 : 0) + BLOCK_HDR; /* room to grow */
        if (posix_memalign((void **)&blk, 64, total)) return NULL;
        *(size_t *)blk = total - BLOCK_HDR;
    }
    return blk + BLOCK_HDR;
}

static void big_free(void *ptr) {
    if (!ptr) return;
    char *blk = (char *)ptr - BLOCK_HDR;
    const size_t size = *(size_t *)blk;
    if (size >= POOL_MIN) {
        pool_acquire();
        if (pool.n < POOL_SLOTS && pool.bytes + size <= POOL_MAX_BYTES) {
            pool.p[pool.n] = blk;
            pool.size[pool.n] = size;
            pool.n++;
            pool.bytes += size;
            blk = NULL;
        }
        pool_release();
    }
    free(blk);
}

/* the planes' channel counts add up to ch */
static int planes_ok(const Planes *p, int ch) {
    int tot = 0;
    if (p->n < 1 || p->n > 4) return 0;
    for (int k = 0; k < p->n; k++) {
        if (p->c[k] < 0 || (p->c[k] > 0 && !p->p[k])) return 0;
        tot += p->c[k];
    }
    return tot == ch;
}

/* forward of every tile: the accumulated values into the planes of `out`, T_final into out_t */
static int composite_fwd_impl(const Scene *s, const Planes *out, float *out_t) {
    if (!planes_ok(out, s->ch)) return 1;
    const int64_t n_tiles = (int64_t)s->ntx * s->nty;
    const Kernels *kern = kernels();
    const size_t scratch_bytes = kern->fwd_scratch(s->ch);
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
            if (scratch) kern->fwd_tile(s, t, scratch, out, out_t);
        }
        free(scratch);
    }
    return failed ? 3 : 0;
}

/*
 * Backward of every tile: grads (n, 6 + ch), zeroed here, gets per Gaussian the gradients
 * (mx, my, a, b, c, o, values...).
 */
static int composite_bwd_impl(const Scene *s, const Cotangents *ct, float *grads) {
    if (!planes_ok(&ct->acc, s->ch) || !planes_ok(&ct->g_acc, s->ch)) return 1;
    const int64_t n = s->n, n_tiles = (int64_t)s->ntx * s->nty;
    const int64_t stride = 6 + s->ch; /* a slot / gradient row: mx, my, a, b, c, o, values... */
    memset(grads, 0, sizeof(float) * (size_t)(n * stride));
    int64_t *offs = (int64_t *)big_alloc(sizeof(int64_t) * (size_t)(n_tiles + 1));
    if (!offs) return 3;
    /* waves of consecutive tiles, each with at most ~32 MiB of slots (or one tile) */
    int64_t max_count = 0;
    offs[0] = 0;
    for (int64_t t = 0; t < n_tiles; t++) {
        int64_t st, cnt;
        tile_list(s, t, &st, &cnt);
        offs[t + 1] = offs[t] + cnt;
        if (cnt > max_count) max_count = cnt;
    }
    int64_t budget = ((int64_t)32 << 20) / (int64_t)(sizeof(float) * stride);
    if (budget < max_count) budget = max_count;
    if (budget > offs[n_tiles]) budget = offs[n_tiles];
    if (budget < 1) budget = 1;
    float *slots = (float *)big_alloc(sizeof(float) * (size_t)(budget * stride));
    uint8_t *flags = (uint8_t *)big_alloc((size_t)budget);
    if (!slots || !flags) {
        big_free(offs);
        big_free(slots);
        big_free(flags);
        return 3;
    }
    const Kernels *kern = kernels();
    const size_t scratch_bytes = kern->bwd_scratch(s->ch);
    const int32_t *ids = s->ids;
    int failed = 0;
    int64_t t0 = 0;
    while (t0 < n_tiles && !failed) {
        int64_t t1 = t0 + 1;
        while (t1 < n_tiles && offs[t1 + 1] - offs[t0] <= budget) t1++;
        const int64_t base = offs[t0];
        TIC(tw);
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
                    kern->bwd_tile(s, ct, t, scratch, slots + (offs[t] - base) * stride, flags + (offs[t] - base));
            }
            free(scratch);
#pragma omp barrier
#ifdef RJ_TIMING
#pragma omp master
            TOC("bwd.composite.tiles", tw);
#endif
            /* every thread adds the slots of its own Gaussians, in slot order */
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
                    tile_list(s, t, &st, &cnt);
                    const int64_t off = offs[t] - base;
                    for (int64_t j = 0; j < cnt; j++) {
                        if (j + 8 < cnt) { /* the gradient row 8 slots ahead (random rows: L2 misses) */
                            const int64_t ga = ids[st + j + 8];
                            if (ga >= g_lo && ga < g_hi) {
                                __builtin_prefetch(grads + ga * stride, 1);
                                __builtin_prefetch(grads + ga * stride + stride - 1, 1);
                            }
                        }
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
    big_free(offs);
    big_free(slots);
    big_free(flags);
    return failed ? 3 : 0;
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

/* TSDF fusion (rosejax.backend.mesh.tsdf_fusion, whose numpy loop is the reference): every
 * voxel of a d0 x d1 x d2 volume (C order) through the T depth maps in order, each voxel a
 * running average of min(1, sdf / trunc) over the frames whose pixel it projects to with depth
 * and sdf > -trunc. OpenMP over voxels: each voxel is independent, so the result does not
 * depend on the thread count. The arithmetic is the reference's, operation for operation
 * (float32 voxel centres and camera coordinates summed in the same order, the pixel in
 * double), so the volume is the same bit for bit. Compiled in the shared (baseline ISA) part,
 * and the sums through a volatile: no FMA contraction, no reassociation.
 * dep (T, H, W) float32 (0: none); rt (T, 12) float32 rows of w2c[:3, :3] then w2c[:3, 3];
 * K: fx, fy, cx, cy; colors (T, H, W, 3) float32 in [0, 1] or NULL; lo (3) double;
 * tsdf, weight (N) and rgb (N, 3) or NULL: updated in place. Returns 0. */
EXPORT int rj_tsdf_fuse(const float *dep, int64_t T, int64_t H, int64_t W, const float *rt,
                        const double *K, const float *colors, int64_t d0, int64_t d1, int64_t d2,
                        const double *lo, float voxel, float trunc, float *tsdf, float *weight,
                        float *rgb) {
    const int64_t n = d0 * d1 * d2;
#ifdef _OPENMP
#pragma omp parallel for schedule(static, 4096)
#endif
    for (int64_t i = 0; i < n; i++) {
        const int64_t ijk[3] = {i / (d1 * d2), (i / d2) % d1, i % d2};
        float c[3];
        for (int a = 0; a < 3; a++) c[a] = (float)((double)((float)ijk[a] * voxel) + lo[a]);
        float ts = tsdf[i], wt = weight[i];
        float col[3] = {0.0f, 0.0f, 0.0f};
        if (rgb) for (int a = 0; a < 3; a++) col[a] = rgb[3 * i + a];
        for (int64_t t = 0; t < T; t++) {
            const float *m = rt + 12 * t;
            float cam[3];
            for (int a = 0; a < 3; a++) {
                volatile float acc = c[0] * m[3 * a];
                acc = acc + c[1] * m[3 * a + 1];
                acc = acc + c[2] * m[3 * a + 2];
                cam[a] = acc + m[9 + a];
            }
            const float z = cam[2];
            if (!(z > 1e-6f)) continue;
            const double u = nearbyint(K[0] * (double)cam[0] / (double)z + K[2]);
            const double v = nearbyint(K[1] * (double)cam[1] / (double)z + K[3]);
            if (!(u >= 0 && u < (double)W && v >= 0 && v < (double)H)) continue;
            const int64_t px = (t * H + (int64_t)v) * W + (int64_t)u;
            const float d = dep[px];
            const float sdf = d - z;
            if (!(d > 0.0f && sdf > -trunc)) continue;
            const float val = fminf(1.0f, sdf / trunc);
            ts = (ts * wt + val) / (wt + 1.0f);
            if (rgb)
                for (int a = 0; a < 3; a++) col[a] = (col[a] * wt + colors[3 * px + a]) / (wt + 1.0f);
            wt = wt + 1.0f;
        }
        tsdf[i] = ts;
        weight[i] = wt;
        if (rgb) for (int a = 0; a < 3; a++) rgb[3 * i + a] = col[a];
    }
    return 0;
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
    GP *rec = (GP *)aligned(sizeof(GP) * (size_t)(n > 0 ? n : 1));
    if (!rec) return 3;
    Scene s;
    int err = scene_init(&s, rec, values, ids, cap, tstart, tcount, n_tiles, n, ch, width, height, amax, amin, tmin);
    if (!err) {
        pack_records(means, conics, opac, n, amin, rec);
        const Planes out = one_plane(out_acc, ch);
        err = composite_fwd_impl(&s, &out, out_t);
    }
    free(rec);
    return err;
}

EXPORT int rj_composite_bwd(const float *means, const float *conics, const float *opac,
                            const float *values, const int32_t *ids, int64_t cap,
                            const int32_t *tstart, const int32_t *tcount, int64_t n_tiles, int64_t n,
                            int32_t ch, int32_t width, int32_t height, float amax, float amin,
                            float tmin, const float *acc, const float *t_final, const float *g_acc,
                            const float *g_t, float *g_means, float *g_conics, float *g_opac,
                            float *g_values) {
    const int64_t stride = 6 + ch;
    GP *rec = (GP *)aligned(sizeof(GP) * (size_t)(n > 0 ? n : 1));
    float *grads = (float *)malloc(sizeof(float) * (size_t)(n > 0 ? n : 1) * (size_t)(stride > 0 ? stride : 1));
    Scene s;
    int err = (!rec || !grads) ? 3
                               : scene_init(&s, rec, values, ids, cap, tstart, tcount, n_tiles, n, ch, width,
                                            height, amax, amin, tmin);
    if (!err) {
        pack_records(means, conics, opac, n, amin, rec);
        const Cotangents ct = {one_plane(acc, ch), one_plane(g_acc, ch), t_final, g_t};
        err = composite_bwd_impl(&s, &ct, grads);
    }
    if (!err) {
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
    }
    free(rec);
    free(grads);
    return err;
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
static int bin_impl(const int32_t *x0, const int32_t *y0, const int32_t *w, const int32_t *h,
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
    uint32_t *key = (uint32_t *)big_alloc(sizeof(uint32_t) * 2 * (size_t)(m > 0 ? m : 1));
    int32_t *idx = (int32_t *)big_alloc(sizeof(int32_t) * 2 * (size_t)(m > 0 ? m : 1));
    int64_t *off = (int64_t *)big_alloc(sizeof(int64_t) * (size_t)(m + 1));
    int64_t *hist = (int64_t *)big_alloc(sizeof(int64_t) * 3 * SORT_BUCKETS);
    int64_t *cur = (int64_t *)big_alloc(sizeof(int64_t) * (size_t)nk * (size_t)(n_tiles > 0 ? n_tiles : 1));
    int32_t *diff = (int32_t *)big_alloc(sizeof(int32_t) * (size_t)nk * (size_t)dsize);
    int64_t *rank_lo = (int64_t *)big_alloc(sizeof(int64_t) * (size_t)(nk + 1));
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
    big_free(key);
    big_free(idx);
    big_free(off);
    big_free(hist);
    big_free(cur);
    big_free(diff);
    big_free(rank_lo);
    return err;
}
#undef RJ_BOX_TILES

EXPORT int rj_bin(const int32_t *x0, const int32_t *y0, const int32_t *w, const int32_t *h,
                  const float *depths, int64_t n, int32_t ntx, int64_t n_tiles, int64_t cap, int32_t threads,
                  int32_t *ids, int32_t *tstart, int32_t *tcount, int32_t *total_out) {
    return bin_impl(x0, y0, w, h, depths, n, ntx, n_tiles, cap, threads, ids, tstart, tcount, total_out);
}

/* ------------------------------------------------------------------------------------------ */
/*
 * The whole render on the CPU: projection (project.project / footprint_extent /
 * rasterize.tile_ranges), binning, compositing, and their backward, in two calls.
 *
 * The projection is computed in double precision per Gaussian and rounded to float32 where
 * the JAX path has a float32 array (means2d, conics, depths, opacities): the compositing then
 * sees the same kind of inputs as through rasterize.composite. The backward recomputes it
 * (bit for bit the same) and runs the chain rule of project.project by hand: EWA covariance,
 * quaternion normalisation, sigmoid, pose and intrinsics. The gradients of the pose and the
 * intrinsics are sums over the Gaussians in fixed blocks of PROJ_BLOCK, added in block order:
 * deterministic, whatever the number of threads.
 */

#define PROJ_BLOCK 256


typedef struct {
    double R[9], t[3], fx, fy, cx, cy, near, dil;
} Cam;

/* the intermediates of one Gaussian's projection (the backward needs them) */
typedef struct {
    double p[3], zs;
    int in_front;
    double J[6], T[6];      /* J (2x3), T = J W */
    double qn[4], qnorm;    /* normalised quaternion, |q| */
    double Rq[9], es[3], M[9], S[9]; /* R(q), exp(s), M = R S, Sigma = M M^T */
    double a, b, c, det;    /* dilated 2D covariance (a b; b c) and its determinant */
    double o;               /* sigmoid(logit) */
} ProjWork;

static void cam_init(Cam *cam, const float *w2c, const float *intr, float near, float dil) {
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) cam->R[3 * i + j] = w2c[4 * i + j];
        cam->t[i] = w2c[4 * i + 3];
    }
    cam->fx = intr[0];
    cam->fy = intr[1];
    cam->cx = intr[2];
    cam->cy = intr[3];
    cam->near = near;
    cam->dil = dil;
}

static inline double sigmoid(float x) {
    if (x >= 0.0f) return 1.0 / (1.0 + (double)expf(-x));
    const double e = expf(x);
    return e / (1.0 + e);
}

static inline void proj_compute(const Cam *restrict cam, const float *restrict mean, const float *restrict ls,
                                const float *restrict quat, float logit, ProjWork *restrict w) {
    /* every intermediate in a local (registers), the struct written once at the end: stores
       re-read as vectors within the function would stall the store forwarding */
    const double *Rc = cam->R;
    const double R0 = Rc[0], R1 = Rc[1], R2 = Rc[2], R3 = Rc[3], R4 = Rc[4], R5 = Rc[5], R6 = Rc[6], R7 = Rc[7],
                 R8 = Rc[8];
    const double m0 = mean[0], m1 = mean[1], m2 = mean[2];
    const double x = R0 * m0 + R1 * m1 + R2 * m2 + cam->t[0];
    const double y = R3 * m0 + R4 * m1 + R5 * m2 + cam->t[1];
    const double z = R6 * m0 + R7 * m1 + R8 * m2 + cam->t[2];
    const int in_front = z > cam->near;
    const double zs = in_front ? z : 1.0;
    const double fx = cam->fx, fy = cam->fy, iz = 1.0 / zs;
    const double J0 = fx * iz, J2 = -fx * x * (iz * iz), J4 = fy * iz, J5 = -fy * y * (iz * iz);
    /* T = J W (J[1] = J[3] = 0) */
    const double T0 = J0 * R0 + J2 * R6, T1 = J0 * R1 + J2 * R7, T2 = J0 * R2 + J2 * R8;
    const double T3 = J4 * R3 + J5 * R6, T4 = J4 * R4 + J5 * R7, T5 = J4 * R5 + J5 * R8;
    const double q0 = quat[0], q1 = quat[1], q2 = quat[2], q3 = quat[3];
    const double qnorm = sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3);
    const double iq = 1.0 / qnorm;
    const double qw = q0 * iq, qx = q1 * iq, qy = q2 * iq, qz = q3 * iq;
    const double Q0 = 1 - 2 * (qy * qy + qz * qz), Q1 = 2 * (qx * qy - qw * qz), Q2 = 2 * (qx * qz + qw * qy);
    const double Q3 = 2 * (qx * qy + qw * qz), Q4 = 1 - 2 * (qx * qx + qz * qz), Q5 = 2 * (qy * qz - qw * qx);
    const double Q6 = 2 * (qx * qz - qw * qy), Q7 = 2 * (qy * qz + qw * qx), Q8 = 1 - 2 * (qx * qx + qy * qy);
    const double e0 = expf(ls[0]), e1 = expf(ls[1]), e2 = expf(ls[2]);
    const double M0 = Q0 * e0, M1 = Q1 * e1, M2 = Q2 * e2, M3 = Q3 * e0, M4 = Q4 * e1, M5 = Q5 * e2, M6 = Q6 * e0,
                 M7 = Q7 * e1, M8 = Q8 * e2;
    /* S = M M^T (symmetric) */
    const double S0 = M0 * M0 + M1 * M1 + M2 * M2, S1 = M0 * M3 + M1 * M4 + M2 * M5, S2 = M0 * M6 + M1 * M7 + M2 * M8;
    const double S4 = M3 * M3 + M4 * M4 + M5 * M5, S5 = M3 * M6 + M4 * M7 + M5 * M8, S8 = M6 * M6 + M7 * M7 + M8 * M8;
    /* A = T S T^T */
    const double U0 = T0 * S0 + T1 * S1 + T2 * S2, U1 = T0 * S1 + T1 * S4 + T2 * S5, U2 = T0 * S2 + T1 * S5 + T2 * S8;
    const double U3 = T3 * S0 + T4 * S1 + T5 * S2, U4 = T3 * S1 + T4 * S4 + T5 * S5, U5 = T3 * S2 + T4 * S5 + T5 * S8;
    const double A00 = U0 * T0 + U1 * T1 + U2 * T2, A01 = U0 * T3 + U1 * T4 + U2 * T5;
    const double A11 = U3 * T3 + U4 * T4 + U5 * T5;
    const double a = A00 + cam->dil, b = A01, c = A11 + cam->dil;
    w->p[0] = x;
    w->p[1] = y;
    w->p[2] = z;
    w->zs = zs;
    w->in_front = in_front;
    w->J[0] = J0, w->J[1] = 0.0, w->J[2] = J2, w->J[3] = 0.0, w->J[4] = J4, w->J[5] = J5;
    w->T[0] = T0, w->T[1] = T1, w->T[2] = T2, w->T[3] = T3, w->T[4] = T4, w->T[5] = T5;
    w->qnorm = qnorm;
    w->qn[0] = qw, w->qn[1] = qx, w->qn[2] = qy, w->qn[3] = qz;
    w->Rq[0] = Q0, w->Rq[1] = Q1, w->Rq[2] = Q2, w->Rq[3] = Q3, w->Rq[4] = Q4, w->Rq[5] = Q5, w->Rq[6] = Q6,
    w->Rq[7] = Q7, w->Rq[8] = Q8;
    w->es[0] = e0, w->es[1] = e1, w->es[2] = e2;
    w->M[0] = M0, w->M[1] = M1, w->M[2] = M2, w->M[3] = M3, w->M[4] = M4, w->M[5] = M5, w->M[6] = M6, w->M[7] = M7,
    w->M[8] = M8;
    w->S[0] = S0, w->S[1] = S1, w->S[2] = S2, w->S[3] = S1, w->S[4] = S4, w->S[5] = S5, w->S[6] = S2, w->S[7] = S5,
    w->S[8] = S8;
    w->a = a;
    w->b = b;
    w->c = c;
    w->det = a * c - b * b;
    w->o = sigmoid(logit);
}

/* float32 rounding that keeps finite doubles beyond the float range at +-inf (as float32 math would) */
static inline float to_f32(double x) { return (float)x; }

/*
 * The screen-space record (means2d, conics, opacity, row culling) and depth of one Gaussian,
 * and its tile box [x0, x0 + bw) x [y0, y0 + bh) (bw = bh = 0: not listed).
 */
static inline void proj_outputs(const ProjWork *restrict w, const Cam *restrict cam, float amin, int ntx, int nty,
                                GP *restrict rec, float *restrict depth, int32_t *restrict x0, int32_t *restrict y0,
                                int32_t *restrict bw, int32_t *restrict bh) {
    GP g;
    const double iz = 1.0 / w->zs, idet = 1.0 / w->det;
    g.mx = to_f32(cam->fx * w->p[0] * iz + cam->cx);
    g.my = to_f32(cam->fy * w->p[1] * iz + cam->cy);
    g.a = to_f32(w->c * idet);
    g.b = to_f32(-w->b * idet);
    g.c = to_f32(w->a * idet);
    g.o = to_f32(w->o);
    cull_record(&g, amin);
    *rec = g;
    *depth = to_f32(w->p[2]);
    if (!x0) return;
    /* footprint_extent + tile_ranges: the box of every pixel where alpha >= ALPHA_MIN */
    const int visible = w->in_front && g.o >= amin && isfinite(g.mx) && isfinite(g.my);
    *x0 = *y0 = *bw = *bh = 0;
    if (!visible) return;
    const double thresh = 2.0 * fmax((double)g.l, 0.0); /* 2 ln(max(o / ALPHA_MIN, 1)) */
    const double ex = sqrt(thresh * w->a) * 1.0001 + 1e-3, ey = sqrt(thresh * w->c) * 1.0001 + 1e-3;
    double lo_x = floor(((double)g.mx - ex) / TILE), hi_x = floor(((double)g.mx + ex) / TILE) + 1.0;
    double lo_y = floor(((double)g.my - ey) / TILE), hi_y = floor(((double)g.my + ey) / TILE) + 1.0;
    if (lo_x != lo_x) lo_x = 0.0; /* NaN (a NaN extent): nan_to_num */
    if (hi_x != hi_x) hi_x = 0.0;
    if (lo_y != lo_y) lo_y = 0.0;
    if (hi_y != hi_y) hi_y = 0.0;
    const int32_t ix0 = (int32_t)fmin(fmax(lo_x, 0.0), (double)ntx), ix1 = (int32_t)fmin(fmax(hi_x, 0.0), (double)ntx);
    const int32_t iy0 = (int32_t)fmin(fmax(lo_y, 0.0), (double)nty), iy1 = (int32_t)fmin(fmax(hi_y, 0.0), (double)nty);
    *x0 = ix0;
    *y0 = iy0;
    *bw = ix1 > ix0 ? ix1 - ix0 : 0;
    *bh = iy1 > iy0 ? iy1 - iy0 : 0;
    if (!*bw || !*bh) *bw = *bh = 0;
}

/*
 * Chain rule of one Gaussian's projection. In: the gradients of its means2d (gu, gv), conics
 * (g0, g1, g2), opacity and depth. Out: the gradients of its mean, log-scales, quaternion and
 * opacity logit; adds those of the pose (R row-major 9, t 3) and intrinsics (fx fy cx cy) to gcam.
 */
static inline void proj_backward(const Cam *restrict cam, const float *restrict mean, const ProjWork *restrict w,
                                 double gu, double gv, double g0, double g1, double g2, double go, double gdepth,
                                 float *restrict gmean, float *restrict gls, float *restrict gq, float *restrict glogit,
                                 double *restrict gcam) {
    double R[9];
    memcpy(R, cam->R, sizeof R);
    const double a = w->a, b = w->b, c = w->c, idet2 = 1.0 / (w->det * w->det);
    /* conic = (c, -b, a) / det */
    const double ga = (-c * c * g0 + b * c * g1 - b * b * g2) * idet2;
    const double gb = (2 * b * c * g0 - (a * c + b * b) * g1 + 2 * a * b * g2) * idet2;
    const double gc = (-b * b * g0 + a * b * g1 - a * a * g2) * idet2;
    const double G00 = ga, G01 = 0.5 * gb, G11 = gc; /* dL/dA, A symmetric */
    const double *T = w->T, *S = w->S;
    double TS[6];
    for (int i = 0; i < 2; i++)
        for (int j = 0; j < 3; j++)
            TS[3 * i + j] = T[3 * i] * S[j] + T[3 * i + 1] * S[3 + j] + T[3 * i + 2] * S[6 + j];
    double dT[6], GT[6];
    for (int j = 0; j < 3; j++) {
        dT[j] = 2.0 * (G00 * TS[j] + G01 * TS[3 + j]);
        dT[3 + j] = 2.0 * (G01 * TS[j] + G11 * TS[3 + j]);
        GT[j] = G00 * T[j] + G01 * T[3 + j];
        GT[3 + j] = G01 * T[j] + G11 * T[3 + j];
    }
    double dS[9]; /* T^T G T */
    for (int k = 0; k < 3; k++)
        for (int l = 0; l < 3; l++) dS[3 * k + l] = T[k] * GT[l] + T[3 + k] * GT[3 + l];
    double dM[9]; /* 2 dS M */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            dM[3 * i + j] = 2.0 * (dS[3 * i] * w->M[j] + dS[3 * i + 1] * w->M[3 + j] + dS[3 * i + 2] * w->M[6 + j]);
    double dR[9];
    for (int j = 0; j < 3; j++) {
        double sj = 0.0;
        for (int i = 0; i < 3; i++) {
            sj += dM[3 * i + j] * w->M[3 * i + j];
            dR[3 * i + j] = dM[3 * i + j] * w->es[j];
        }
        gls[j] = (float)sj;
    }
    const double qw = w->qn[0], qx = w->qn[1], qy = w->qn[2], qz = w->qn[3];
    double dq[4];
    dq[0] = 2 * (-qz * dR[1] + qy * dR[2] + qz * dR[3] - qx * dR[5] - qy * dR[6] + qx * dR[7]);
    dq[1] = 2 * (qy * dR[1] + qz * dR[2] + qy * dR[3] - 2 * qx * dR[4] - qw * dR[5] + qz * dR[6] + qw * dR[7] -
                 2 * qx * dR[8]);
    dq[2] = 2 * (-2 * qy * dR[0] + qx * dR[1] + qw * dR[2] + qx * dR[3] + qz * dR[5] - qw * dR[6] + qz * dR[7] -
                 2 * qy * dR[8]);
    dq[3] = 2 * (-2 * qz * dR[0] - qw * dR[1] + qx * dR[2] + qw * dR[3] - 2 * qz * dR[4] + qy * dR[5] + qx * dR[6] +
                 qy * dR[7]);
    const double proj = qw * dq[0] + qx * dq[1] + qy * dq[2] + qz * dq[3];
    for (int i = 0; i < 4; i++) gq[i] = (float)((dq[i] - w->qn[i] * proj) / w->qnorm);
    *glogit = (float)(go * w->o * (1.0 - w->o));
    /* T = J W: dJ = dT W^T, dW += J^T dT */
    double dJ[6];
    for (int i = 0; i < 2; i++)
        for (int k = 0; k < 3; k++) dJ[3 * i + k] = dT[3 * i] * R[3 * k] + dT[3 * i + 1] * R[3 * k + 1] + dT[3 * i + 2] * R[3 * k + 2];
    for (int k = 0; k < 3; k++)
        for (int j = 0; j < 3; j++) gcam[3 * k + j] += w->J[k] * dT[j] + w->J[3 + k] * dT[3 + j];
    const double x = w->p[0], y = w->p[1], zs = w->zs, fx = cam->fx, fy = cam->fy;
    const double iz = 1.0 / zs, iz2 = iz * iz;
    double gx = gu * fx * iz + dJ[2] * (-fx * iz2);
    double gy = gv * fy * iz + dJ[5] * (-fy * iz2);
    double gz = gdepth;
    if (w->in_front)
        gz += -gu * fx * x * iz2 - gv * fy * y * iz2 - dJ[0] * fx * iz2 + dJ[2] * 2.0 * fx * x * iz2 * iz -
              dJ[4] * fy * iz2 + dJ[5] * 2.0 * fy * y * iz2 * iz;
    gcam[12] += gu * x * iz + dJ[0] * iz - dJ[2] * x * iz2; /* fx */
    gcam[13] += gv * y * iz + dJ[4] * iz - dJ[5] * y * iz2; /* fy */
    gcam[14] += gu;                                         /* cx */
    gcam[15] += gv;                                         /* cy */
    /* p = W m + t */
    const double gp[3] = {gx, gy, gz};
    for (int j = 0; j < 3; j++) gmean[j] = (float)(R[j] * gx + R[3 + j] * gy + R[6 + j] * gz);
    for (int k = 0; k < 3; k++) {
        for (int j = 0; j < 3; j++) gcam[3 * k + j] += gp[k] * (double)mean[j];
        gcam[9 + k] += gp[k];
    }
}

typedef struct {
    const float *means, *log_scales, *quats, *logits, *colors, *features;
    int64_t n;
    int32_t d, width, height;
    Cam cam;
    float amax, amin, tmin;
} RenderIn;

/* records, values (colors, depth, features) and, where x0 is given, tile boxes of every Gaussian */
static void project_all(const RenderIn *in, GP *rec, float *values, int32_t *x0, int32_t *y0, int32_t *bw,
                        int32_t *bh, float *depths) {
    const int ntx = (in->width + TILE - 1) / TILE, nty = (in->height + TILE - 1) / TILE;
    const int ch = 4 + in->d;
#pragma omp parallel for schedule(static)
    for (int64_t i = 0; i < in->n; i++) {
        ProjWork w;
        proj_compute(&in->cam, in->means + 3 * i, in->log_scales + 3 * i, in->quats + 4 * i, in->logits[i], &w);
        float depth;
        proj_outputs(&w, &in->cam, in->amin, ntx, nty, rec + i, &depth, x0 ? x0 + i : NULL, y0 ? y0 + i : NULL,
                     bw ? bw + i : NULL, bh ? bh + i : NULL);
        if (depths) depths[i] = depth;
        if (values) {
            float *v = values + i * ch;
            v[0] = in->colors[3 * i];
            v[1] = in->colors[3 * i + 1];
            v[2] = in->colors[3 * i + 2];
            v[3] = depth;
            if (in->d) memcpy(v + 4, in->features + i * in->d, sizeof(float) * (size_t)in->d);
        }
    }
}

static int render_in_init(RenderIn *in, const float *means, const float *log_scales, const float *quats,
                          const float *logits, const float *colors, const float *features, int64_t n, int32_t d,
                          const float *w2c, const float *intr, int32_t width, int32_t height, float near, float dil,
                          float amax, float amin, float tmin) {
    if (n < 1 || n > INT32_MAX || d < 0 || width < 1 || height < 1) return 1;
    in->means = means;
    in->log_scales = log_scales;
    in->quats = quats;
    in->logits = logits;
    in->colors = colors;
    in->features = features;
    in->n = n;
    in->d = d;
    in->width = width;
    in->height = height;
    in->amax = amax;
    in->amin = amin;
    in->tmin = tmin;
    cam_init(&in->cam, w2c, intr, near, dil);
    return 0;
}

static int bin_impl(const int32_t *x0, const int32_t *y0, const int32_t *w, const int32_t *h, const float *depths,
                    int64_t n, int32_t ntx, int64_t n_tiles, int64_t cap, int32_t threads, int32_t *ids,
                    int32_t *tstart, int32_t *tcount, int32_t *total_out);

/*
 * The number of (Gaussian, tile) pairs of the view (render.required_capacity), saturated at
 * 2^31 - 1. Returns 0, 1 bad sizes, 3 out of memory.
 */
EXPORT int rj_render_count(const float *means, const float *log_scales, const float *quats, const float *logits,
                           int64_t n, const float *w2c, const float *intr, int32_t width, int32_t height,
                           float near, float dil, float amin, int32_t *total_out) {
    RenderIn in;
    int err = render_in_init(&in, means, log_scales, quats, logits, NULL, NULL, n, 0, w2c, intr, width, height,
                             near, dil, 0.99f, amin, 1e-4f);
    if (err) return err;
    GP *rec = (GP *)big_alloc(sizeof(GP) * (size_t)n);
    int32_t *box = (int32_t *)big_alloc(sizeof(int32_t) * 4 * (size_t)n);
    if (!rec || !box) {
        big_free(rec);
        big_free(box);
        return 3;
    }
    project_all(&in, rec, NULL, box, box + n, box + 2 * n, box + 3 * n, NULL);
    int64_t total = 0;
    for (int64_t i = 0; i < n; i++) total += (int64_t)box[2 * n + i] * box[3 * n + i];
    *total_out = total > INT32_MAX ? INT32_MAX : (int32_t)total;
    big_free(rec);
    big_free(box);
    return 0;
}

/*
 * Forward of the whole render. Out: color (H, W, 3), depth (H, W), features (H, W, d),
 * t_final (H, W), and the bins (ids (cap), tstart / tcount (n_tiles), total) that the
 * backward takes back. Returns 0, 1 bad sizes, 3 out of memory, 4 (internal) bad box.
 */
EXPORT int rj_render_fwd(const float *means, const float *log_scales, const float *quats, const float *logits,
                         const float *colors, const float *features, int64_t n, int32_t d, const float *w2c,
                         const float *intr, int32_t width, int32_t height, int64_t cap, float near, float dil,
                         float amax, float amin, float tmin, float *out_color, float *out_depth, float *out_feat,
                         float *out_t, int32_t *ids, int32_t *tstart, int32_t *tcount, int32_t *total_out,
                         float *out_rec, float *out_depths) {
    RenderIn in;
    int err = render_in_init(&in, means, log_scales, quats, logits, colors, features, n, d, w2c, intr, width,
                             height, near, dil, amax, amin, tmin);
    if (err) return err;
    if (cap < 0 || cap > INT32_MAX) return 1;
    const int32_t ch = 4 + d;
    const int ntx = (width + TILE - 1) / TILE, nty = (height + TILE - 1) / TILE;
    GP *rec = (GP *)big_alloc(sizeof(GP) * (size_t)n);
    float *values = (float *)big_alloc(sizeof(float) * (size_t)n * (size_t)ch);
    int32_t *box = (int32_t *)big_alloc(sizeof(int32_t) * 4 * (size_t)n);
    float *depths = (float *)big_alloc(sizeof(float) * (size_t)n);
    if (!rec || !values || !box || !depths) {
        err = 3;
        goto done;
    }
    TIC(t0);
    project_all(&in, rec, values, box, box + n, box + 2 * n, box + 3 * n, depths);
    TOC("fwd.project", t0);
    TIC(t1);
    err = bin_impl(box, box + n, box + 2 * n, box + 3 * n, depths, n, ntx, (int64_t)ntx * nty, cap, 0, ids, tstart,
                   tcount, total_out);
    TOC("fwd.bin", t1);
    if (err) goto done;
    Scene s;
    err = scene_init(&s, rec, values, ids, cap, tstart, tcount, (int64_t)ntx * nty, n, ch, width, height, amax,
                     amin, tmin);
    if (err) goto done;
    Planes out;
    memset(&out, 0, sizeof out);
    out.n = 3;
    out.p[0] = out_color;
    out.c[0] = 3;
    out.p[1] = out_depth;
    out.c[1] = 1;
    out.p[2] = out_feat;
    out.c[2] = d;
    TIC(t2);
    err = composite_fwd_impl(&s, &out, out_t);
    TOC("fwd.composite", t2);
    /* the projection for the backward (optional) */
    if (!err && out_rec) memcpy(out_rec, rec, sizeof(GP) * (size_t)n);
    if (!err && out_depths) memcpy(out_depths, depths, sizeof(float) * (size_t)n);
done:
    big_free(rec);
    big_free(values);
    big_free(box);
    big_free(depths);
    return err;
}

/*
 * Backward of the whole render. In: the forward's inputs, its bins and outputs, and the
 * cotangents of color, depth, features and t_final. Out: the gradients of means (n, 3),
 * log_scales (n, 3), quats (n, 4), logits (n), colors (n, 3), features (n, d), the pose
 * (4 x 4, row-major; the last row zero) and the intrinsics (fx, fy, cx, cy).
 */
EXPORT int rj_render_bwd(const float *means, const float *log_scales, const float *quats, const float *logits,
                         const float *colors, const float *features, int64_t n, int32_t d, const float *w2c,
                         const float *intr, int32_t width, int32_t height, int64_t cap, float near, float dil,
                         float amax, float amin, float tmin, const int32_t *ids, const int32_t *tstart,
                         const int32_t *tcount, const float *color, const float *depth, const float *feat,
                         const float *t_final, const float *g_color, const float *g_depth, const float *g_feat,
                         const float *g_t, const float *in_rec, const float *in_depths, float *g_means,
                         float *g_log_scales, float *g_quats, float *g_logits, float *g_colors, float *g_features,
                         float *g_w2c, float *g_intr) {
    RenderIn in;
    int err = render_in_init(&in, means, log_scales, quats, logits, colors, features, n, d, w2c, intr, width,
                             height, near, dil, amax, amin, tmin);
    if (err) return err;
    if (cap < 0 || cap > INT32_MAX) return 1;
    const int32_t ch = 4 + d;
    const int64_t stride = 6 + ch;
    const int ntx = (width + TILE - 1) / TILE, nty = (height + TILE - 1) / TILE;
    const int64_t n_blocks = (n + PROJ_BLOCK - 1) / PROJ_BLOCK;
    GP *rec = (GP *)big_alloc(sizeof(GP) * (size_t)n);
    float *values = (float *)big_alloc(sizeof(float) * (size_t)n * (size_t)ch);
    float *grads = (float *)big_alloc(sizeof(float) * (size_t)n * (size_t)stride);
    double *gblk = (double *)big_alloc(sizeof(double) * (size_t)n_blocks * 16);
    if (!rec || !values || !grads || !gblk) {
        err = 3;
        goto done;
    }
    memset(gblk, 0, sizeof(double) * (size_t)n_blocks * 16);
    TIC(t0);
    if (in_rec && in_depths) { /* the forward's projection: only the values to gather */
        memcpy(rec, in_rec, sizeof(GP) * (size_t)n);
#pragma omp parallel for schedule(static)
        for (int64_t i = 0; i < n; i++) {
            float *v = values + i * ch;
            v[0] = colors[3 * i];
            v[1] = colors[3 * i + 1];
            v[2] = colors[3 * i + 2];
            v[3] = in_depths[i];
            if (d) memcpy(v + 4, features + i * d, sizeof(float) * (size_t)d);
        }
    } else {
        project_all(&in, rec, values, NULL, NULL, NULL, NULL, NULL);
    }
    TOC("bwd.project", t0);
    Scene s;
    err = scene_init(&s, rec, values, ids, cap, tstart, tcount, (int64_t)ntx * nty, n, ch, width, height, amax,
                     amin, tmin);
    if (err) goto done;
    Cotangents ct;
    memset(&ct, 0, sizeof ct);
    ct.acc.n = ct.g_acc.n = 3;
    ct.acc.p[0] = (float *)color;
    ct.acc.p[1] = (float *)depth;
    ct.acc.p[2] = (float *)feat;
    ct.g_acc.p[0] = (float *)g_color;
    ct.g_acc.p[1] = (float *)g_depth;
    ct.g_acc.p[2] = (float *)g_feat;
    ct.acc.c[0] = ct.g_acc.c[0] = 3;
    ct.acc.c[1] = ct.g_acc.c[1] = 1;
    ct.acc.c[2] = ct.g_acc.c[2] = d;
    ct.t_final = t_final;
    ct.g_t = g_t;
    TIC(t1);
    err = composite_bwd_impl(&s, &ct, grads);
    TOC("bwd.composite", t1);
    if (err) goto done;
    TIC(t2);
#pragma omp parallel for schedule(static)
    for (int64_t blk = 0; blk < n_blocks; blk++) {
        double *gcam = gblk + 16 * blk;
        const int64_t hi = (blk + 1) * PROJ_BLOCK < n ? (blk + 1) * PROJ_BLOCK : n;
        for (int64_t i = blk * PROJ_BLOCK; i < hi; i++) {
            const float *gr = grads + i * stride;
            float *gcol = g_colors + 3 * i;
            gcol[0] = gr[6];
            gcol[1] = gr[7];
            gcol[2] = gr[8];
            if (d) memcpy(g_features + i * d, gr + 10, sizeof(float) * (size_t)d);
            int any = 0;
            for (int k = 0; k < 6; k++) any |= gr[k] != 0.0f;
            any |= gr[9] != 0.0f;
            if (!any) { /* not listed anywhere (or no gradient reaches it): zero, as autodiff gives */
                memset(g_means + 3 * i, 0, sizeof(float) * 3);
                memset(g_log_scales + 3 * i, 0, sizeof(float) * 3);
                memset(g_quats + 4 * i, 0, sizeof(float) * 4);
                g_logits[i] = 0.0f;
                continue;
            }
            ProjWork w;
            proj_compute(&in.cam, means + 3 * i, log_scales + 3 * i, quats + 4 * i, logits[i], &w);
            proj_backward(&in.cam, means + 3 * i, &w, gr[0], gr[1], gr[2], gr[3], gr[4], gr[5], gr[9],
                          g_means + 3 * i, g_log_scales + 3 * i, g_quats + 4 * i, g_logits + i, gcam);
        }
    }
    {
        double tot[16] = {0};
        for (int64_t blk = 0; blk < n_blocks; blk++)
            for (int k = 0; k < 16; k++) tot[k] += gblk[16 * blk + k];
        for (int i = 0; i < 3; i++) {
            for (int j = 0; j < 3; j++) g_w2c[4 * i + j] = (float)tot[3 * i + j];
            g_w2c[4 * i + 3] = (float)tot[9 + i];
        }
        for (int j = 0; j < 4; j++) g_w2c[12 + j] = 0.0f;
        for (int k = 0; k < 4; k++) g_intr[k] = (float)tot[12 + k];
    }
    TOC("bwd.proj_backward", t2);
done:
    big_free(rec);
    big_free(values);
    big_free(grads);
    big_free(gblk);
    return err;
}


/* ------------------------------------------------------------------------------------------ */
/*
 * The render as XLA FFI custom calls (jax.ffi.ffi_call; registered by native.py): XLA hands
 * its own buffers in and out, so there is no host callback, no Python, no copy of the
 * outputs. Each handler checks the buffers' types and sizes and returns an XLA error (never
 * crashes) when they do not fit. Operands (all as XLA buffers):
 *   render_fwd: means, log_scales, quats, logits, colors, features, w2c, intr, consts, dims ->
 *               color, depth, features, t_final, ids, tile_start, tile_count, total[, rec, depths]
 *   render_bwd: means ... intr, consts, dims, ids, tile_start, tile_count, color, depth,
 *               features, t_final, g_color, g_depth, g_features, g_t, rec, depths ->
 *               the gradients of means ... intr
 *   render_count: means, log_scales, quats, logits, w2c, intr, consts, dims -> total
 * consts: float32 (near, dilation, alpha max, alpha min, T min); dims: int32 (width, height,
 * capacity).
 */
#ifndef RJ_NO_FFI
#include "xla_ffi_c_api.h"

static XLA_FFI_Error *ffi_error(const XLA_FFI_CallFrame *cf, XLA_FFI_Error_Code code, const char *msg) {
    XLA_FFI_Error_Create_Args a;
    memset(&a, 0, sizeof a);
    a.struct_size = XLA_FFI_Error_Create_Args_STRUCT_SIZE;
    a.message = msg;
    a.errc = code;
    return cf->api->XLA_FFI_Error_Create(&a);
}

/* the metadata query XLA makes when a handler is registered: 1 if this call was one */
static int ffi_metadata(XLA_FFI_CallFrame *cf) {
    if (!cf->extension_start || cf->extension_start->type != XLA_FFI_Extension_Metadata) return 0;
    XLA_FFI_Metadata *md = ((XLA_FFI_Metadata_Extension *)cf->extension_start)->metadata;
    md->api_version.struct_size = XLA_FFI_Api_Version_STRUCT_SIZE;
    md->api_version.extension_start = NULL;
    md->api_version.major_version = XLA_FFI_API_MAJOR;
    md->api_version.minor_version = XLA_FFI_API_MINOR;
    md->traits = 0;
    return 1;
}

static XLA_FFI_Buffer *ffi_arg(const XLA_FFI_CallFrame *cf, int i) {
    if (i >= cf->args.size || cf->args.types[i] != XLA_FFI_ArgType_BUFFER) return NULL;
    return (XLA_FFI_Buffer *)cf->args.args[i];
}

static XLA_FFI_Buffer *ffi_ret(const XLA_FFI_CallFrame *cf, int i) {
    if (i >= cf->rets.size || cf->rets.types[i] != XLA_FFI_RetType_BUFFER) return NULL;
    return (XLA_FFI_Buffer *)cf->rets.rets[i];
}

static int64_t ffi_numel(const XLA_FFI_Buffer *b) {
    int64_t k = 1;
    for (int64_t i = 0; i < b->rank; i++) k *= b->dims[i];
    return k;
}

/* buffer b has this dtype and exactly `numel` elements (and its leading dimension is n if n >= 0) */
static int ffi_fits(const XLA_FFI_Buffer *b, XLA_FFI_DataType dt, int64_t numel) {
    return b && b->dtype == dt && ffi_numel(b) == numel;
}

typedef struct {
    const float *g[6]; /* means, log_scales, quats, logits, colors, features */
    const float *w2c, *intr, *consts;
    int64_t n;
    int32_t d, width, height;
    int64_t cap;
} FfiScene;

/* the scene operands at args[0 .. 9]; 0 or an error message */
static const char *ffi_scene(const XLA_FFI_CallFrame *cf, int with_colors, FfiScene *sc) {
    const int nf = with_colors ? 6 : 4, base = nf;
    XLA_FFI_Buffer *m = ffi_arg(cf, 0);
    if (!m || m->dtype != XLA_FFI_DataType_F32 || m->rank != 2 || m->dims[1] != 3) return "means must be float32 (n, 3)";
    sc->n = m->dims[0];
    sc->d = 0;
    const int64_t per[6] = {3, 3, 4, 1, 3, -1};
    for (int i = 0; i < nf; i++) {
        XLA_FFI_Buffer *b = ffi_arg(cf, i);
        if (i == 5) {
            if (!b || b->dtype != XLA_FFI_DataType_F32 || b->rank != 2 || b->dims[0] != sc->n)
                return "features must be float32 (n, d)";
            sc->d = (int32_t)b->dims[1];
        } else if (!ffi_fits(b, XLA_FFI_DataType_F32, sc->n * per[i])) {
            return "a Gaussian field has the wrong dtype or size";
        }
        sc->g[i] = (const float *)b->data;
    }
    XLA_FFI_Buffer *w = ffi_arg(cf, base), *k = ffi_arg(cf, base + 1), *c = ffi_arg(cf, base + 2),
                   *dm = ffi_arg(cf, base + 3);
    if (!ffi_fits(w, XLA_FFI_DataType_F32, 16) || !ffi_fits(k, XLA_FFI_DataType_F32, 4) ||
        !ffi_fits(c, XLA_FFI_DataType_F32, 5) || !ffi_fits(dm, XLA_FFI_DataType_S32, 3))
        return "w2c (4, 4), intr (4), consts (5) float32 and dims (3) int32 expected";
    sc->w2c = (const float *)w->data;
    sc->intr = (const float *)k->data;
    sc->consts = (const float *)c->data;
    const int32_t *dims = (const int32_t *)dm->data;
    sc->width = dims[0];
    sc->height = dims[1];
    sc->cap = dims[2];
    if (sc->width < 1 || sc->height < 1 || sc->cap < 0) return "bad image size or capacity";
    return NULL;
}

static const char *rc_message(int rc) {
    switch (rc) {
    case 1: return "rosejax native render: bad sizes";
    case 2: return "rosejax native render: tile lists do not match the image";
    case 3: return "rosejax native render: out of memory";
    case 4: return "rosejax native render: a tile box lies outside the grid";
    default: return "rosejax native render: error";
    }
}

/* A kernel's return code as the handler's result: NULL on success, else an FFI error. */
static XLA_FFI_Error *ffi_status(const XLA_FFI_CallFrame *cf, int rc) {
    if (!rc) return NULL;
    return ffi_error(cf, rc == 3 ? XLA_FFI_Error_Code_RESOURCE_EXHAUSTED : XLA_FFI_Error_Code_INTERNAL, rc_message(rc));
}

EXPORT XLA_FFI_Error *rj_ffi_render_fwd(XLA_FFI_CallFrame *cf) {
    if (ffi_metadata(cf)) return NULL;
    FfiScene sc;
    const char *why = ffi_scene(cf, 1, &sc);
    if (why) return ffi_error(cf, XLA_FFI_Error_Code_INVALID_ARGUMENT, why);
    const int64_t px = (int64_t)sc.width * sc.height;
    const int64_t n_tiles = (int64_t)((sc.width + TILE - 1) / TILE) * ((sc.height + TILE - 1) / TILE);
    XLA_FFI_Buffer *r[10];
    const int nr = (int)cf->rets.size;
    if (nr != 8 && nr != 10) return ffi_error(cf, XLA_FFI_Error_Code_INVALID_ARGUMENT, "8 or 10 results expected");
    for (int i = 0; i < nr; i++) r[i] = ffi_ret(cf, i);
    if (!ffi_fits(r[0], XLA_FFI_DataType_F32, px * 3) || !ffi_fits(r[1], XLA_FFI_DataType_F32, px) ||
        !ffi_fits(r[2], XLA_FFI_DataType_F32, px * sc.d) || !ffi_fits(r[3], XLA_FFI_DataType_F32, px) ||
        !ffi_fits(r[4], XLA_FFI_DataType_S32, sc.cap) || !ffi_fits(r[5], XLA_FFI_DataType_S32, n_tiles) ||
        !ffi_fits(r[6], XLA_FFI_DataType_S32, n_tiles) || !ffi_fits(r[7], XLA_FFI_DataType_S32, 1) ||
        (nr == 10 && (!ffi_fits(r[8], XLA_FFI_DataType_F32, sc.n * 8) || !ffi_fits(r[9], XLA_FFI_DataType_F32, sc.n))))
        return ffi_error(cf, XLA_FFI_Error_Code_INVALID_ARGUMENT, "render forward: results of the wrong size");
    const float *k = sc.consts;
    const int rc = rj_render_fwd(sc.g[0], sc.g[1], sc.g[2], sc.g[3], sc.g[4], sc.g[5], sc.n, sc.d, sc.w2c, sc.intr,
                                 sc.width, sc.height, sc.cap, k[0], k[1], k[2], k[3], k[4], (float *)r[0]->data,
                                 (float *)r[1]->data, (float *)r[2]->data, (float *)r[3]->data, (int32_t *)r[4]->data,
                                 (int32_t *)r[5]->data, (int32_t *)r[6]->data, (int32_t *)r[7]->data,
                                 nr == 10 ? (float *)r[8]->data : NULL, nr == 10 ? (float *)r[9]->data : NULL);
    return ffi_status(cf, rc);
}

EXPORT XLA_FFI_Error *rj_ffi_render_bwd(XLA_FFI_CallFrame *cf) {
    if (ffi_metadata(cf)) return NULL;
    FfiScene sc;
    const char *why = ffi_scene(cf, 1, &sc);
    if (why) return ffi_error(cf, XLA_FFI_Error_Code_INVALID_ARGUMENT, why);
    const int64_t px = (int64_t)sc.width * sc.height;
    const int64_t n_tiles = (int64_t)((sc.width + TILE - 1) / TILE) * ((sc.height + TILE - 1) / TILE);
    XLA_FFI_Buffer *a[13]; /* ids, tile_start, tile_count, 4 outputs, 4 cotangents, rec, depths */
    for (int i = 0; i < 13; i++) a[i] = ffi_arg(cf, 10 + i);
    const int64_t img[8] = {px * 3, px, px * sc.d, px, px * 3, px, px * sc.d, px};
    int ok = cf->args.size == 23 && ffi_fits(a[0], XLA_FFI_DataType_S32, sc.cap) &&
             ffi_fits(a[1], XLA_FFI_DataType_S32, n_tiles) && ffi_fits(a[2], XLA_FFI_DataType_S32, n_tiles) &&
             ffi_fits(a[11], XLA_FFI_DataType_F32, sc.n * 8) && ffi_fits(a[12], XLA_FFI_DataType_F32, sc.n);
    for (int i = 0; i < 8 && ok; i++) ok = ffi_fits(a[3 + i], XLA_FFI_DataType_F32, img[i]);
    if (!ok) return ffi_error(cf, XLA_FFI_Error_Code_INVALID_ARGUMENT, "render backward: operands of the wrong size");
    const int64_t gsz[8] = {sc.n * 3, sc.n * 3, sc.n * 4, sc.n, sc.n * 3, sc.n * sc.d, 16, 4};
    XLA_FFI_Buffer *r[8];
    for (int i = 0; i < 8 && ok; i++) ok = ffi_fits(r[i] = ffi_ret(cf, i), XLA_FFI_DataType_F32, gsz[i]);
    if (!ok || cf->rets.size != 8)
        return ffi_error(cf, XLA_FFI_Error_Code_INVALID_ARGUMENT, "render backward: results of the wrong size");
    const float *k = sc.consts;
#define F(i) ((const float *)a[i]->data)
    const int rc = rj_render_bwd(sc.g[0], sc.g[1], sc.g[2], sc.g[3], sc.g[4], sc.g[5], sc.n, sc.d, sc.w2c, sc.intr,
                                 sc.width, sc.height, sc.cap, k[0], k[1], k[2], k[3], k[4], (const int32_t *)a[0]->data,
                                 (const int32_t *)a[1]->data, (const int32_t *)a[2]->data, F(3), F(4), F(5), F(6),
                                 F(7), F(8), F(9), F(10), F(11), F(12), (float *)r[0]->data, (float *)r[1]->data,
                                 (float *)r[2]->data, (float *)r[3]->data, (float *)r[4]->data, (float *)r[5]->data,
                                 (float *)r[6]->data, (float *)r[7]->data);
#undef F
    return ffi_status(cf, rc);
}

EXPORT XLA_FFI_Error *rj_ffi_render_count(XLA_FFI_CallFrame *cf) {
    if (ffi_metadata(cf)) return NULL;
    FfiScene sc;
    const char *why = ffi_scene(cf, 0, &sc);
    if (why) return ffi_error(cf, XLA_FFI_Error_Code_INVALID_ARGUMENT, why);
    XLA_FFI_Buffer *r = ffi_ret(cf, 0);
    if (cf->rets.size != 1 || !ffi_fits(r, XLA_FFI_DataType_S32, 1))
        return ffi_error(cf, XLA_FFI_Error_Code_INVALID_ARGUMENT, "render count: one int32 result expected");
    if (sc.n == 0) {
        *(int32_t *)r->data = 0;
        return NULL;
    }
    const float *k = sc.consts;
    const int rc = rj_render_count(sc.g[0], sc.g[1], sc.g[2], sc.g[3], sc.n, sc.w2c, sc.intr, sc.width, sc.height,
                                   k[0], k[1], k[3], (int32_t *)r->data);
    return rc ? ffi_error(cf, XLA_FFI_Error_Code_INTERNAL, rc_message(rc)) : NULL;
}

/* 1: the FFI handlers are built in */
EXPORT int rj_has_ffi(void) { return 1; }
#else
EXPORT int rj_has_ffi(void) { return 0; }
#endif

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
#define row_step_m RJ_NAME(row_step_m)
#define tile_init RJ_NAME(tile_init)
#define lane_pixel RJ_NAME(lane_pixel)
#define lane_offsets RJ_NAME(lane_offsets)
#define rj_gather RJ_NAME(rj_gather)
#define fwd_block RJ_NAME(fwd_block)
#define gdotv_block RJ_NAME(gdotv_block)
#define dv_block RJ_NAME(dv_block)
#define reduce16x16 RJ_NAME(reduce16x16)
#define sums_group RJ_NAME(sums_group)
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
#define GATHER(m, idx, base)                                                                         \
    ((vf)_mm512_mask_i32gather_ps(_mm512_setzero_ps(), _mm512_movepi32_mask((__m512i)(m)), (__m512i)(idx), \
                                  (base), 4))
#elif RJ_PASS == 1
#define SPLAT(x) ((vf)_mm256_set1_ps(x))
#define SEL(m, a, b) ((vf)_mm256_blendv_ps((__m256)(b), (__m256)(a), (__m256)(m)))
#define VMIN(a, b) ((vf)_mm256_min_ps((__m256)(a), (__m256)(b)))
#define VMAX(a, b) ((vf)_mm256_max_ps((__m256)(a), (__m256)(b)))
#define ANY(m) (!_mm256_testz_ps((__m256)(m), (__m256)(m)))
#define MASK8(m) _mm256_movemask_ps((__m256)(m))
#define GATHER(m, idx, base) \
    ((vf)_mm256_mask_i32gather_ps(_mm256_setzero_ps(), (base), (__m256i)(idx), (__m256)(m), 4))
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

#ifndef GATHER
/* lane l: base[idx[l]] where m[l] is set, else 0 */
ALWAYS vf rj_gather(vi m, vi idx, const float *base) {
    vf r;
    for (int l = 0; l < VL; l++) r[l] = m[l] ? base[idx[l]] : 0.0f;
    return r;
}
#define GATHER(m, idx, base) rj_gather(m, idx, base)
#define RJ_GENERIC_GATHER 1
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
ALWAYS int row_candidates(const GP *g, float x0, float y0) {
    const float q = g->q, l0 = g->l;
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
/* row_step restricted to the lanes of cm (a subset of *live) */
ALWAYS RowEval row_step_m(const Consts *k, const GP *g, vf xs, vf ys, vf *T, vi *live, vi cm) {
    RowEval e;
    const vf dx = xs - g->mx;
    const vf dy = ys - g->my;
    const vf power = -0.5f * (g->a * dx * dx + g->c * dy * dy) - g->b * dx * dy;
    const vf zero = SPLAT(0.0f);
    e.gauss = vexp_nonpos(VMIN(power, zero));
    e.raw = g->o * e.gauss;
    e.alpha = VMIN(e.raw, k->amax);
    const vi valid = (power <= zero) & (e.raw >= k->amin) & cm;
    const vf t_after = *T * (1.0f - e.alpha);
    const vi stop = valid & (t_after < k->tmin);
    e.use = valid & ~stop;
    e.t_before = *T;
    e.w = SEL(e.use, e.alpha * *T, zero);
    *T = SEL(e.use, t_after, *T);
    *live = *live & ~stop;
    return e;
}

ALWAYS RowEval row_step(const Consts *k, const GP *g, vf xs, vf ys, vf *T, vi *live) {
    return row_step_m(k, g, xs, ys, T, live, *live);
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

/* the pixel offsets of the lanes of a vector from its lane 0, in an image of the given width */
ALWAYS vi lane_offsets(int width) {
#if VL == 16
    const vi lx = {0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3, 4, 5, 6, 7};
    const vi ly = {0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1};
    return lx + ly * width;
#else
    (void)width;
    const vi lx = {0, 1, 2, 3, 4, 5, 6, 7};
    return lx;
#endif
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
    /* the batch, the accumulators, and the tile's pixels (TILE x TILE x ch) in image order */
    return sizeof(FwdBatch) + sizeof(vf) * (size_t)NV * (size_t)ch + 64 + sizeof(float) * TILE * TILE * (size_t)ch + 64;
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

ALWAYS void fwd_tile_body(const Scene *s, int64_t t, void *scratch, const Planes *out, float *out_t) {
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
    /* the tile's pixel state in locals (registers: every loop over v below is unrolled) */
    vf T[NV], ys[NV];
    vi live[NV];
    const vf xs = ts.xs;
#pragma GCC unroll 8
    for (int v = 0; v < NV; v++) {
        T[v] = ts.T[v];
        ys[v] = ts.ys[v];
        live[v] = ts.live[v];
    }
    int64_t j = 0;
    while (j < count && vecs) {
        const int64_t j_end = count - j < FWD_BATCH ? count : j + FWD_BATCH;
        int n[NV];
#pragma GCC unroll 8
        for (int v = 0; v < NV; v++) n[v] = 0;
        /* phase 1: the per-pixel steps, Gaussian by Gaussian, all of the tile's vectors at once
           (those the row culling rules out are masked: they change nothing) */
        for (; j < j_end && vecs; j++) {
            prefetch_gaussian(s, start + j + PREFETCH_AHEAD, start + count);
            const int64_t gid = s->ids[start + j];
            if (gid < 0 || gid >= s->n) continue;
            const GP g = load_gp(s, gid);
            const int cand = row_candidates(&g, ts.x0, ts.y0) & vecs;
            if (!cand) continue;
            const float *vals = s->values + gid * ch;
            int alive = 0;
#pragma GCC unroll 8
            for (int v = 0; v < NV; v++) {
                const vi cm = live[v] & (((vi){0}) - ((cand >> v) & 1));
                const RowEval e = row_step_m(&k, &g, xs, ys[v], &T[v], &live[v], cm);
                const int m = n[v];
                b->w[v][m] = e.w;
                b->v[v][m] = vals;
                n[v] = m + ANY(e.use);
                alive |= ANY(live[v]) << v;
            }
            vecs &= alive;
        }
#pragma GCC unroll 8
        for (int v = 0; v < NV; v++) b->n[v] = n[v];
        /* phase 2: acc += w v for the contributing pairs, vector by vector */
        for (int v = 0; v < NV; v++) {
            if (!b->n[v]) continue;
#define FWD_F(c0, NB, acc, w, vals, n) fwd_block(c0, NB, acc, w, vals, n)
            RJ_BLOCKS(FWD_F, ch, accv + (size_t)v * ch, b->w[v], b->v[v], b->n[v])
#undef FWD_F
        }
    }
    /* the tile into the planes of the (H, W, ch) image: transposed to pixel-major order in L1
       first (tbuf: plane by plane, TILE x TILE x c[q]), then copied row by row */
    float *tbuf = (float *)((char *)accv + ((sizeof(vf) * (size_t)NV * ch + 63) & ~(size_t)63));
    const int x0 = ts.tx * TILE, y0 = ts.ty * TILE;
    const int wpx = s->width - x0 < TILE ? s->width - x0 : TILE, hpx = s->height - y0 < TILE ? s->height - y0 : TILE;
    {
        float *bq = tbuf;
        int c0 = 0;
        for (int q = 0; q < out->n; q++) {
            const int cq = out->c[q];
            for (int v = 0; v < NV; v++) {
                const vf *a = accv + (size_t)v * ch + c0;
                for (int l = 0; l < VL; l++) {
                    float *o = bq + (size_t)(RPV * v * TILE + l) * cq; /* lane l: pixel RPV v TILE + l of the tile */
                    for (int c = 0; c < cq; c++) o[c] = a[c][l];
                }
            }
            for (int r = 0; r < hpx; r++)
                memcpy(out->p[q] + ((int64_t)(y0 + r) * s->width + x0) * cq, bq + (size_t)r * TILE * cq,
                       sizeof(float) * (size_t)wpx * cq);
            bq += (size_t)TILE * TILE * cq;
            c0 += cq;
        }
    }
    for (int v = 0; v < NV; v++) {
        for (int l = 0; l < VL; l++) {
            const int64_t p = lane_pixel(s, &ts, v, l);
            if (p >= 0) out_t[p] = T[v][l];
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

#if RJ_PASS == 2
/* the 16 lane sums of x[0..15], in order, by a tree of in-register transposes (46 instructions) */
ALWAYS __m512 reduce16x16(const vf *x) {
    __m512 y[8], z[4], u[2];
    for (int i = 0; i < 8; i++) {
        const __m512 a = (__m512)x[2 * i], b = (__m512)x[2 * i + 1];
        y[i] = _mm512_add_ps(_mm512_shuffle_f32x4(a, b, 0x44), _mm512_shuffle_f32x4(a, b, 0xEE));
    }
    for (int i = 0; i < 4; i++)
        z[i] = _mm512_add_ps(_mm512_shuffle_f32x4(y[2 * i], y[2 * i + 1], 0x88),
                             _mm512_shuffle_f32x4(y[2 * i], y[2 * i + 1], 0xDD));
    for (int i = 0; i < 2; i++)
        u[i] = _mm512_add_ps(_mm512_shuffle_ps(z[2 * i], z[2 * i + 1], 0x44), _mm512_shuffle_ps(z[2 * i], z[2 * i + 1], 0xEE));
    const __m512 r = _mm512_add_ps(_mm512_shuffle_ps(u[0], u[1], 0x88), _mm512_shuffle_ps(u[0], u[1], 0xDD));
    /* lane 4k + m holds the sum of x[4m + k] */
    return _mm512_permutexvar_ps(_mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15), r);
}

/*
 * Phase 3 of one Gaussian (16 lanes): the sums over its pixels of its 6 + ch gradients in
 * groups of 16 reduced together: mx, my, a, b, c, o and the first channels, then 16 channels
 * at a time. NB: channels in this group (GEO: with the 6 geometric sums first).
 */
ALWAYS void sums_group(const int GEO, const int NB, int c0, const GP *g, vf xs, const vf *ys, const vf *gv, int ch,
                       const BwdBatch *b, int q, float *slot) {
    vf a[16];
    for (int k = 0; k < 16; k++) a[k] = SPLAT(0.0f);
    const vf dx = xs - g->mx;
    for (int bits = b->vecs[q]; bits; bits &= bits - 1) {
        const int v = __builtin_ctz(bits);
        const int i = b->idx[q][v];
        if (GEO) {
            const vf dy = ys[v] - g->my;
            const vf d_pow = b->alpha[v][i];
            a[0] += d_pow * (g->a * dx + g->b * dy);
            a[1] += d_pow * (g->b * dx + g->c * dy);
            a[2] += d_pow * (-0.5f * dx * dx);
            a[3] += d_pow * (-dx * dy);
            a[4] += d_pow * (-0.5f * dy * dy);
            a[5] += b->gauss[v][i];
        }
        const vf w = b->w[v][i];
        const vf *G = gv + (size_t)v * ch + c0;
        for (int k = 0; k < NB; k++) a[6 * GEO + k] += w * G[k];
    }
    const __m512 r = reduce16x16(a);
    if (GEO) _mm512_mask_storeu_ps(slot, (__mmask16)((1u << (6 + NB)) - 1), r);
    else _mm512_mask_storeu_ps(slot + 6 + c0, (__mmask16)((1u << NB) - 1), r);
}
#define RJ_SUMS_CASE(G, N) case N: sums_group(G, N, c0, g, xs, ys, gv, ch, b, q, slot); break;
#endif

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
    int64_t start, count;
    tile_list(s, t, &start, &count);
    memset(flags, 0, (size_t)count);
    /* the next tile's pixels (this thread's next tile, most of the time) */
    prefetch_tile(s, &ct->g_acc, ct->g_t, ct->t_final, t + 1);
    prefetch_tile(s, &ct->acc, NULL, NULL, t + 1);
    if (!count || !ts.vecs) return;
    vf prefix[NV], gtot[NV], gtfin[NV];
    const vf zero = SPLAT(0.0f);
    /* upstream gradients of the tile, [vector][channel] (zero outside the image), and per pixel
       g . C_final (summed in channel order) and dL/dT_final * T_final */
    for (int v = 0; v < NV; v++) {
        prefix[v] = zero;
        const vi in = ts.live[v];
        const int64_t p0 = (int64_t)(ts.ty * TILE + RPV * v) * s->width + ts.tx * TILE; /* lane 0's pixel */
        const vi lane_off = lane_offsets(s->width);
        vf tot = zero;
        int c0 = 0;
        for (int q = 0; q < ct->g_acc.n; q++) {
            const int cq = ct->g_acc.c[q];
            if (!cq) continue;
            const vi idx = lane_off * cq;
            const float *g = ct->g_acc.p[q] + p0 * cq, *a = ct->acc.p[q] + p0 * cq;
            for (int c = 0; c < cq; c++) {
                const vf gc = GATHER(in, idx + c, g);
                gv[(size_t)v * ch + c0 + c] = gc;
                tot += gc * GATHER(in, idx + c, a);
            }
            c0 += cq;
        }
        gtot[v] = tot;
        gtfin[v] = GATHER(in, lane_off, ct->g_t + p0) * GATHER(in, lane_off, ct->t_final + p0);
    }
    int vecs = ts.vecs;
    /* the tile's pixel state in locals (registers: every loop over v below is unrolled) */
    vf T[NV];
    vi live[NV];
    const vf xs = ts.xs;
#pragma GCC unroll 8
    for (int v = 0; v < NV; v++) {
        T[v] = ts.T[v];
        live[v] = ts.live[v];
    }
    int64_t j = 0;
    while (j < count && vecs) {
        const int64_t j_end = count - j < BWD_BATCH ? count : j + BWD_BATCH;
        int nv[NV];
#pragma GCC unroll 8
        for (int v = 0; v < NV; v++) nv[v] = 0;
        b->ng = 0;
        /* phase 1: the per-pixel steps, Gaussian by Gaussian, all of the tile's vectors at once
           (those the row culling rules out are masked: they change nothing) */
        for (; j < j_end && vecs; j++) {
            prefetch_gaussian(s, start + j + PREFETCH_AHEAD, start + count);
            const int64_t gid = s->ids[start + j];
            if (gid < 0 || gid >= s->n) continue;
            const GP g = load_gp(s, gid);
            const int cand = row_candidates(&g, ts.x0, ts.y0) & vecs;
            if (!cand) continue;
            const int q = b->ng;
            int alive = 0, used = 0;
#pragma GCC unroll 8
            for (int v = 0; v < NV; v++) {
                const vi cm = live[v] & (((vi){0}) - ((cand >> v) & 1));
                const RowEval e = row_step_m(&k, &g, xs, ts.ys[v], &T[v], &live[v], cm);
                const int m = nv[v];
                b->w[v][m] = e.w;
                b->t_before[v][m] = e.t_before;
                b->alpha[v][m] = e.alpha;
                b->gauss[v][m] = e.gauss;
                b->dmask[v][m] = e.use & (e.raw <= k.amax);
                b->gi[v][m] = q;
                b->idx[q][v] = m;
                const int u = ANY(e.use);
                nv[v] = m + u;
                used |= u << v;
                alive |= ANY(live[v]) << v;
            }
            vecs &= alive;
            if (used) {
                b->g[q] = g;
                b->v[q] = s->values + gid * ch;
                b->j[q] = j;
                b->vecs[q] = used;
                b->ng = q + 1;
            }
        }
#pragma GCC unroll 8
        for (int v = 0; v < NV; v++) b->n[v] = nv[v];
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
#if RJ_PASS == 2
        for (int q = 0; q < b->ng; q++) {
            const GP *g = &b->g[q];
            float *slot = slots + b->j[q] * stride;
            const vf *ys = ts.ys;
            int c0 = 0;
            switch (ch < 10 ? ch : 10) {
                RJ_SUMS_CASE(1, 1) RJ_SUMS_CASE(1, 2) RJ_SUMS_CASE(1, 3) RJ_SUMS_CASE(1, 4) RJ_SUMS_CASE(1, 5)
                RJ_SUMS_CASE(1, 6) RJ_SUMS_CASE(1, 7) RJ_SUMS_CASE(1, 8) RJ_SUMS_CASE(1, 9)
                default: sums_group(1, 10, c0, g, xs, ys, gv, ch, b, q, slot); break;
            }
            for (c0 = 10; c0 < ch; c0 += 16) {
                switch (ch - c0 < 16 ? ch - c0 : 16) {
                    RJ_SUMS_CASE(0, 1) RJ_SUMS_CASE(0, 2) RJ_SUMS_CASE(0, 3) RJ_SUMS_CASE(0, 4) RJ_SUMS_CASE(0, 5)
                    RJ_SUMS_CASE(0, 6) RJ_SUMS_CASE(0, 7) RJ_SUMS_CASE(0, 8) RJ_SUMS_CASE(0, 9) RJ_SUMS_CASE(0, 10)
                    RJ_SUMS_CASE(0, 11) RJ_SUMS_CASE(0, 12) RJ_SUMS_CASE(0, 13) RJ_SUMS_CASE(0, 14)
                    RJ_SUMS_CASE(0, 15)
                    default: sums_group(0, 16, c0, g, xs, ys, gv, ch, b, q, slot); break;
                }
            }
            flags[b->j[q]] = 1;
        }
#else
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
#endif
    }
}

__attribute__((noinline)) static void RJ_NAME(fwd_tile)(const Scene *s, int64_t t, void *scratch,
                                                         const Planes *out, float *out_t) {
    fwd_tile_body(s, t, scratch, out, out_t);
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
#undef row_step_m
#undef tile_init
#undef lane_pixel
#undef fwd_block
#undef gdotv_block
#undef dv_block
#undef reduce16x16
#undef sums_group
#undef RJ_SUMS_CASE
#undef fwd_tile_body
#undef bwd_tile_body
#undef SPLAT
#undef SEL
#undef VMIN
#undef VMAX
#undef ANY
#undef MASK8
#undef GATHER
#ifdef RJ_GENERIC_GATHER
#undef RJ_GENERIC_GATHER
#endif
#undef rj_gather
#undef lane_offsets

#endif /* RJ_KERNEL_PASS */
