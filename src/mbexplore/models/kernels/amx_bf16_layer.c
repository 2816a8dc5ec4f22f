/*
 * One hidden layer of the bf16 planning ensemble, fused: out[b] = act(x[b] @ w[b]).
 *
 * Why: in bf16 planning on a CPU with AMX, torch runs a layer as oneDNN's AMX bmm,
 * which writes the bf16 pre-activations to memory, then a SiLU pass that reads
 * them back, converts each to fp32, and spends ~20 cycles per 16 values on an
 * exact exp and a division. That pass took more time than the matmul (46% of an
 * exploration planning step against 34%). Here the activation is applied to each
 * 32 x 32 block of fp32 accumulators while it is in L1, before the one rounding to
 * bf16, with a short exp and a 14-bit reciprocal (relative error < 6e-5, far below
 * bf16's 2^-9), so the pre-activations never reach memory. Each block's epilogue runs
 * between the next block's tile products.
 *
 * What it computes differs from torch's bf16 layer only in rounding: torch rounds
 * the matmul's fp32 sum to bf16 and then rounds SiLU of that; this rounds SiLU of
 * the fp32 sum once, to within one unit in the last place of the correctly rounded
 * value (closer to an fp32 forward; see tests/test_amx_kernel.py).
 * Every output is computed by one thread in a fixed order, so results do not
 * depend on the thread count.
 *
 * Layouts (all contiguous, bf16 as uint16):
 *   x:      (batch, rows, k), member b at x + b * x_batch_stride (0: one input for all)
 *   packed: (batch, ceil(k / 32), n / 16, 16, 16, 2): each member's (k, n) weight cut into
 *           32 x 16 tiles, each stored as AMX wants B: 16 rows of k-pairs, 2 values per column
 *   out:    (batch, rows, n) bf16; or, for the output head (no activation), its first 2 * out_size
 *           columns in fp32: columns [0, out_size) to mean (the predicted mean), the next out_size to
 *           logvar (the raw log-variance), each (batch, rows, out_size) with member b at
 *           b * out_member_stride (so row chunks can write into one array for all rows)
 * Requirements (checked by the Python caller): k even and k < 32 or k % 32 == 0; n % 16 == 0.
 */
#include <immintrin.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <unistd.h>

#define ARCH_REQ_XCOMP_PERM 0x1023
#define XFEATURE_XTILEDATA 18

enum { ACT_NONE = 0, ACT_SILU = 1, ACT_RELU = 2 };

/* Linux grants the AMX tile state per process on request; 0 on success. */
int mbx_request_amx(void) { return (int)syscall(SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA); }

typedef struct {
    uint8_t palette_id, start_row, reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
} tile_config;

/* x * sigmoid(x) = x / (1 + 2^t), t = -x log2(e) = n + f with n integer, |f| <= 1/2.
 *
 * Short on purpose: the result is rounded to bf16 (relative half-ulp 2^-9), and this is the cost
 * of a hidden layer that AMX does not share (9 cycles per 16 values here against 12 with a degree-5
 * 2^f, a clamp on both sides and a Newton step). Relative error < 6e-5 (the 14-bit reciprocal's);
 * rounded to bf16 it differs from the correctly rounded SiLU in ~0.3% of values, by one unit in the
 * last place. n by the 1.5 * 2^23 rounding trick (add, subtract), not a rounding instruction. Only
 * t >= -126 is clamped (x large and positive: 2^t would be subnormal; sigmoid is 1 there); for
 * x large and negative, 2^t overflows to +inf in the scalef and x / inf = -0, as it should (below
 * -2.4e38, where t itself is +inf, the result is NaN; torch's is -0: no planner value comes near). */
static inline __m512 silu16(__m512 x) {
    const __m512 round_magic = _mm512_set1_ps(12582912.0f); /* 1.5 * 2^23 */
    __m512 t = _mm512_max_ps(_mm512_mul_ps(x, _mm512_set1_ps(-1.44269504088896341f)), _mm512_set1_ps(-126.0f));
    __m512 n = _mm512_sub_ps(_mm512_add_ps(t, round_magic), round_magic);
    __m512 f = _mm512_sub_ps(t, n);
    /* 2^f to degree 4, fitted for relative error on |f| <= 1/2 (< 3e-6) */
    __m512 p = _mm512_set1_ps(9.582840e-3f);
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(5.590643e-2f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(2.4024099e-1f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(6.9312419e-1f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0f));
    __m512 d = _mm512_add_ps(_mm512_scalef_ps(p, n), _mm512_set1_ps(1.0f));
    return _mm512_mul_ps(x, _mm512_rcp14_ps(d));
}

static inline __m512 activate(__m512 v, int act) {
    if (act == ACT_SILU) return silu16(v);
    if (act == ACT_RELU) return _mm512_max_ps(_mm512_setzero_ps(), v); /* NaN (the second operand) stays NaN */
    return v;
}

/* One row of a 16 x 32 block held as two 16 x 16 fp32 tiles (c0, c1: the row in each), activated and
 * rounded to bf16; ones_mask sets the folded bias's ones column. */
static inline void store_pair_row(const float *c0, const float *c1, uint16_t *out, int act, uint32_t ones_mask) {
    __m512 lo = activate(_mm512_load_ps(c0), act), hi = activate(_mm512_load_ps(c1), act);
    __m512i v = (__m512i)_mm512_cvtne2ps_pbh(hi, lo);
    if (ones_mask) v = _mm512_mask_mov_epi16(v, ones_mask, _mm512_set1_epi16(0x3F80)); /* bf16 1.0 */
    _mm512_storeu_si512((void *)out, v);
}

/* The same for a 16 x 16 block (the last one when n / 16 is odd). */
static inline void store_single_row(const float *c0, uint16_t *out, int act, uint16_t ones_mask) {
    __m256i v = (__m256i)_mm512_cvtneps_pbh(activate(_mm512_load_ps(c0), act));
    if (ones_mask) v = _mm256_mask_mov_epi16(v, ones_mask, _mm256_set1_epi16(0x3F80));
    _mm256_storeu_si256((__m256i *)out, v);
}

/* Where the output head's 16 x 16 fp32 tile of columns [col0, col0 + 16) goes: those below out_size
 * to mean, those in [out_size, 2 out_size) to logvar. The mean's columns sit in their own lanes; the
 * log-variance's are moved down by a lane permutation where the tile starts among the mean's
 * columns (a compressing store is several times slower). */
typedef struct {
    float *mean, *logvar; /* the strip's first row, at the tile's first mean / logvar column */
    __mmask16 to_mean, to_logvar;
    int shift;
    __m512i down;
} head_tile;

static inline head_tile head_tile_at(float *mean, float *logvar, int64_t out_size, int64_t col0) {
    head_tile h;
    const int64_t mean_lanes = out_size > col0 ? (out_size - col0 < 16 ? out_size - col0 : 16) : 0;
    const int64_t shift = out_size > col0 ? out_size - col0 : 0; /* lanes before the first logvar column */
    const int64_t first = col0 > out_size ? col0 - out_size : 0;  /* its logvar column */
    int64_t logvar_lanes = 16 - shift;
    if (logvar_lanes > out_size - first) logvar_lanes = out_size - first;
    if (logvar_lanes < 0) logvar_lanes = 0;
    h.to_mean = (__mmask16)((1u << mean_lanes) - 1u);
    h.to_logvar = (__mmask16)((1u << logvar_lanes) - 1u);
    h.shift = (int)(shift & 15);
    h.down = _mm512_add_epi32(_mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
                              _mm512_set1_epi32(h.shift));
    h.mean = mean + col0;
    h.logvar = logvar + first;
    return h;
}

/* Row r of a head tile (c0: its fp32 sums), rows out_size apart in mean and logvar. */
static inline void store_head_row(const float *c0, const head_tile *h, int64_t out_size, int r) {
    __m512 v = _mm512_load_ps(c0);
    if (h->to_mean) _mm512_mask_storeu_ps(h->mean + r * out_size, h->to_mean, v);
    if (h->to_logvar)
        _mm512_mask_storeu_ps(h->logvar + r * out_size, h->to_logvar, h->shift ? _mm512_permutexvar_ps(h->down, v) : v);
}

/* A computed 32 x 32 (or 32 x 16) block waiting for its epilogue: its fp32 sums, stored from tiles
 * 0-3 (256 floats each: rows 0-15 of columns 0-15 and 16-31, then rows 16-31 of the same), and where
 * they go. The epilogue runs while the next block's tile products do (see mbx_amx_layer). */
typedef struct {
    const float *acc;
    int top, bottom; /* valid rows among the first and the second 16 */
    int pair;        /* 32 columns (two tiles) or 16 */
    int act;
    uint16_t *out; /* a hidden layer's: the block's first output; NULL for the head */
    int64_t out_stride;
    uint32_t ones_mask;
    head_tile head[2]; /* the head's, one per column tile */
    int64_t out_size;
} pending_block;

/* Rows [r0, r1) of a hidden layer's block, with the activation and the width as constants so each
 * combination gets its own loop with the constants in registers. */
static inline __attribute__((always_inline)) void finish_hidden(const pending_block *p, int r0, int r1, const int act,
                                                                const int pair) {
    for (int half = 0; half < 2; half++) {
        const int lo = r0 > 16 * half ? r0 : 16 * half;
        const int valid_end = 16 * half + (half ? p->bottom : p->top);
        const int hi = r1 < valid_end ? r1 : valid_end;
        for (int r = lo; r < hi; r++) {
            const float *c0 = p->acc + 512 * half + 16 * (r - 16 * half);
            if (pair) store_pair_row(c0, c0 + 256, p->out + r * p->out_stride, act, p->ones_mask);
            else store_single_row(c0, p->out + r * p->out_stride, act, (uint16_t)p->ones_mask);
        }
    }
}

/* Rows [r0, r1) of the block's 32. */
static inline void finish_rows(const pending_block *p, int r0, int r1) {
    if (p->out) {
        if (p->act == ACT_SILU) {
            if (p->pair) finish_hidden(p, r0, r1, ACT_SILU, 1);
            else finish_hidden(p, r0, r1, ACT_SILU, 0);
        } else if (p->act == ACT_RELU) {
            if (p->pair) finish_hidden(p, r0, r1, ACT_RELU, 1);
            else finish_hidden(p, r0, r1, ACT_RELU, 0);
        } else {
            if (p->pair) finish_hidden(p, r0, r1, ACT_NONE, 1);
            else finish_hidden(p, r0, r1, ACT_NONE, 0);
        }
        return;
    }
    for (int r = r0; r < r1; r++) { /* the output head */
        const int lower = r >= 16, rr = r - 16 * lower;
        if (rr >= (lower ? p->bottom : p->top)) continue;
        const float *c0 = p->acc + (lower ? 512 : 0) + 16 * rr;
        store_head_row(c0, &p->head[0], p->out_size, r);
        if (p->pair) store_head_row(c0 + 256, &p->head[1], p->out_size, r);
    }
}

/* The tile configuration for a layer whose last k block has k_last values (k < 32: its only one).
 * Tiles 0-3: fp32 accumulators (2 row halves x 2 column tiles); 4-5: x; 6-7: w. Loading a
 * configuration zeroes every tile. */
static void configure_tiles(int k_last) {
    tile_config cfg;
    memset(&cfg, 0, sizeof cfg);
    cfg.palette_id = 1;
    for (int t = 0; t < 4; t++) { cfg.rows[t] = 16; cfg.colsb[t] = 64; }
    for (int t = 4; t < 6; t++) { cfg.rows[t] = 16; cfg.colsb[t] = (uint16_t)(2 * k_last); }
    for (int t = 6; t < 8; t++) { cfg.rows[t] = (uint8_t)(k_last / 2); cfg.colsb[t] = 64; }
    /* GCC 12 drops the stores above (it does not see ldtilecfg read all 64 bytes): the barrier
     * makes them happen first. Without it the tiles stay unconfigured (SIGILL, or a #GP). */
    __asm__ volatile("" : : "r"(&cfg) : "memory");
    _tile_loadconfig(&cfg);
}

/* A thread's state between blocks: two buffers of a block's sums (the epilogue of one block reads
 * one while the next block's sums are stored into the other) and the block whose epilogue is due. */
typedef struct {
    float acc[2][1024] __attribute__((aligned(64)));
    int cur, have_pending;
    pending_block pending;
} block_pipeline;

static void finish_pending(block_pipeline *pipe) {
    if (pipe->have_pending) finish_rows(&pipe->pending, 0, 32);
    pipe->have_pending = 0;
}

/*
 * One 32-row strip (its first `valid` rows real; a: 32 rows of k, k apart) through one member's
 * layer w (packed, k x n): a hidden layer into o (32 rows, o_stride apart), or with o NULL the
 * head into mean / logvar (the strip's first row; rows out_size apart). Only the first
 * n_computed columns (a multiple of 16) are computed and written. The tiles must be
 * configured for k. The epilogue of each 32-column block runs in slices between the next
 * block's tile products, so the AVX-512 units (activation, rounding, stores) can work while AMX
 * does; the last block's is left pending in `pipe`. The epilogue is about half of a hidden
 * layer's time: a first layer (k = 8, next to no matmul) takes half as long as a hidden one
 * (k = 224).
 */
static void strip_layer(const uint16_t *a, int64_t k, const uint16_t *w, int64_t n, int64_t n_computed, int valid,
                        int act, int64_t ones_col, uint16_t *o, int64_t o_stride, float *mean, float *logvar,
                        int64_t out_size, block_pipeline *pipe) {
    const int64_t k_blocks = (k + 31) / 32, n_tiles = n / 16, computed_tiles = n_computed / 16;
    const int slice = (int)((32 + k_blocks - 1) / k_blocks);
    for (int64_t nt = 0; nt < computed_tiles; nt += 2) {
        const int pair = nt + 1 < computed_tiles;
        int done = 0; /* rows of the pending block's epilogue run so far */
        _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
        for (int64_t kb = 0; kb < k_blocks; kb++) {
            _tile_loadd(4, a + kb * 32, k * 2);
            _tile_loadd(5, a + 16 * k + kb * 32, k * 2);
            _tile_loadd(6, w + (kb * n_tiles + nt) * 512, 64);
            _tile_dpbf16ps(0, 4, 6);
            _tile_dpbf16ps(2, 5, 6);
            if (pair) {
                _tile_loadd(7, w + (kb * n_tiles + nt + 1) * 512, 64);
                _tile_dpbf16ps(1, 4, 7);
                _tile_dpbf16ps(3, 5, 7);
            }
            if (pipe->have_pending && done < 32) {
                const int end = done + slice < 32 ? done + slice : 32;
                finish_rows(&pipe->pending, done, end);
                done = end;
            }
        }
        if (pipe->have_pending && done < 32) finish_rows(&pipe->pending, done, 32);
        float *c = pipe->acc[pipe->cur];
        _tile_stored(0, c, 64);
        _tile_stored(2, c + 512, 64);
        if (pair) {
            _tile_stored(1, c + 256, 64);
            _tile_stored(3, c + 768, 64);
        }
        const int64_t col0 = nt * 16;
        pending_block *p = &pipe->pending;
        p->acc = c;
        p->top = valid < 16 ? valid : 16;
        p->bottom = valid - p->top;
        p->pair = pair;
        p->act = act;
        if (!o) { /* the output head: plain fp32 sums, its real columns only */
            p->out = NULL;
            p->out_size = out_size;
            p->head[0] = head_tile_at(mean, logvar, out_size, col0);
            if (pair) p->head[1] = head_tile_at(mean, logvar, out_size, col0 + 16);
        } else {
            p->out = o + col0;
            p->out_stride = o_stride;
            const int64_t width = pair ? 32 : 16;
            p->ones_mask = ones_col >= col0 && ones_col < col0 + width ? 1u << (ones_col - col0) : 0u;
        }
        pipe->have_pending = 1;
        pipe->cur ^= 1;
    }
}

/* Member b's strip starting at row0 of x: the rows themselves, or (a last strip shorter than 32)
 * a zero-padded copy in *tail (allocated on first need; NULL when out of memory). */
static const uint16_t *strip_input(const uint16_t *x, int64_t x_batch_stride, int64_t k, int64_t b, int64_t row0,
                                   int valid, uint16_t **tail) {
    const uint16_t *a = x + b * x_batch_stride + row0 * k;
    if (valid == 32) return a;
    if (!*tail) *tail = (uint16_t *)malloc((size_t)32 * k * 2);
    if (!*tail) return NULL;
    memset(*tail, 0, (size_t)32 * k * 2);
    memcpy(*tail, a, (size_t)valid * k * 2);
    return *tail;
}

/*
 * One layer for all members. ones_col >= 0 sets that output column to 1 after the
 * activation (the folded bias's ones column of the next layer's input), -1 none.
 * Work items are (member, 32-row strip) pairs, shared statically among `threads`.
 */
int mbx_amx_layer(const uint16_t *x, int64_t x_batch_stride, int64_t batch, int64_t rows, int64_t k,
                   const uint16_t *packed, int64_t n, uint16_t *out, int act, int64_t ones_col, int threads,
                   float *mean, float *logvar, int64_t out_size, int64_t out_member_stride) {
    const int64_t k_blocks = (k + 31) / 32, n_tiles = n / 16;
    const int64_t strips = (rows + 31) / 32, items = batch * strips;
    int failed = 0;
#pragma omp parallel num_threads(threads)
    {
        configure_tiles((int)(k < 32 ? k : 32));
        block_pipeline pipe;
        memset(&pipe, 0, sizeof pipe);
        uint16_t *tail = NULL;
#pragma omp for schedule(static)
        for (int64_t item = 0; item < items; item++) {
            const int64_t b = item / strips, row0 = (item % strips) * 32;
            const int valid = (int)(rows - row0 < 32 ? rows - row0 : 32);
            const uint16_t *a = strip_input(x, x_batch_stride, k, b, row0, valid, &tail);
            if (!a) {
#pragma omp atomic write
                failed = 1;
                continue;
            }
            const uint16_t *w = packed + b * k_blocks * n_tiles * 512;
            const int64_t head_offset = b * out_member_stride + row0 * out_size;
            strip_layer(a, k, w, n, n, valid, act, ones_col, mean ? NULL : out + (b * rows + row0) * n, n,
                        mean ? mean + head_offset : NULL, mean ? logvar + head_offset : NULL, out_size, &pipe);
        }
        finish_pending(&pipe);
        _tile_release();
        free(tail);
    }
    return failed ? -1 : 0; /* -1: no memory for a short last strip (its rows were not written) */
}

/*
 * The whole forward, depth first: each (member, 32-row strip) goes through every hidden layer and
 * the head before the next, its activations in two strip buffers of the thread's (32 x the widest
 * layer, in L1), so no layer's output goes to memory and the forward is one parallel region.
 * layers: the hidden layers; packed, k, n: layers + 1 entries (the head last), member b's weights
 * at packed[l] + b * ceil(k[l] / 32) * n[l] / 16 * 512; computed, ones: the hidden layers' columns
 * to compute (a multiple of 16 up to n[l]: those past it have zero weights, so their outputs are
 * zeros, which the strip buffers hold from the start) and ones columns.
 * x and the head's outputs as for mbx_amx_layer. Returns -1 when out of memory.
 */
int mbx_amx_forward(const uint16_t *x, int64_t x_batch_stride, int64_t batch, int64_t rows, int64_t layers,
                    const uint16_t *const *packed, const int64_t *k, const int64_t *n, const int64_t *computed,
                    const int64_t *ones, int act, int threads, float *mean, float *logvar, int64_t out_size,
                    int64_t out_member_stride) {
    const int64_t strips = (rows + 31) / 32, items = batch * strips;
    int64_t widest = 16;
    for (int64_t l = 0; l < layers; l++) widest = n[l] > widest ? n[l] : widest;
    int failed = 0;
#pragma omp parallel num_threads(threads)
    {
        block_pipeline pipe;
        memset(&pipe, 0, sizeof pipe);
        uint16_t *tail = NULL;
        uint16_t *buffers = (uint16_t *)aligned_alloc(64, (size_t)2 * 32 * widest * 2);
        int configured = -1; /* the k_last the tiles are configured for */
        /* Each strip buffer's layout (row length, columns computed) since its columns past
         * `computed` were last zero; -1: the buffer is all zeros, as allocated. */
        int64_t layout_n[2] = {-1, -1}, layout_c[2] = {-1, -1};
        if (buffers) memset(buffers, 0, (size_t)2 * 32 * widest * 2); /* columns past `computed` stay 0 */
        if (!buffers) {
#pragma omp atomic write
            failed = 1;
        }
#pragma omp for schedule(static)
        for (int64_t item = 0; item < items; item++) {
            if (!buffers) continue;
            const int64_t b = item / strips, row0 = (item % strips) * 32;
            const int valid = (int)(rows - row0 < 32 ? rows - row0 : 32);
            const uint16_t *a = strip_input(x, x_batch_stride, k[0], b, row0, valid, &tail);
            if (!a) {
#pragma omp atomic write
                failed = 1;
                continue;
            }
            for (int64_t l = 0; l <= layers; l++) {
                const int k_last = (int)(k[l] < 32 ? k[l] : 32);
                if (k_last != configured) {
                    finish_pending(&pipe); /* its sums are in memory; the new configuration zeroes the tiles */
                    configure_tiles(k_last);
                    configured = k_last;
                }
                const uint16_t *w = packed[l] + b * ((k[l] + 31) / 32) * (n[l] / 16) * 512;
                if (l < layers) {
                    const int which = (int)(l % 2);
                    uint16_t *o = buffers + which * 32 * widest;
                    if (computed[l] < n[l] && (layout_n[which] != n[l] || layout_c[which] != computed[l])) {
                        /* another layer left its values where this one's uncomputed columns are read */
                        if (layout_n[which] >= 0)
                            for (int r = 0; r < 32; r++) memset(o + r * n[l] + computed[l], 0, (size_t)(n[l] - computed[l]) * 2);
                        layout_n[which] = n[l], layout_c[which] = computed[l];
                    } else if (computed[l] == n[l]) {
                        layout_n[which] = n[l], layout_c[which] = -1; /* every column written: none known zero */
                    }
                    strip_layer(a, k[l], w, n[l], computed[l], valid, act, ones[l], o, n[l], NULL, NULL, 0, &pipe);
                    finish_pending(&pipe); /* the next layer reads every row of this one */
                    a = o;
                } else {
                    const int64_t head_offset = b * out_member_stride + row0 * out_size;
                    strip_layer(a, k[l], w, n[l], n[l], valid, ACT_NONE, -1, NULL, 0, mean + head_offset,
                                logvar + head_offset, out_size, &pipe);
                }
            }
        }
        finish_pending(&pipe);
        _tile_release();
        free(tail);
        free(buffers);
    }
    return failed ? -1 : 0;
}
