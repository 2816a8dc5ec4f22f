/*
 * The planning kernels that need only AVX-512 (F, BW, VL, DQ): the fp32 forward of the ensemble,
 * fused, and the data passes of a model step around a native forward (the input, the sampling).
 * amx_bf16_layer.c holds the bf16 forward (AMX) and builds on this library's passes.
 *
 * Why a native fp32 forward: torch runs an fp32 hidden layer as three passes, a bmm (MKL), the
 * bias added in place, SiLU in place, each reading and writing the layer's whole output; at the
 * cart-pole planner's shape (5 members x 1,344 rows, 192 x 192) the bmm took 1.85 ms and the layer
 * 2.27 ms, where a first version of the kernel below took 1.59 ms for the matmul with the bias and
 * 2.0 ms with the SiLU (tests/test_native_fp32.py checks the values; benchmarks/ab_planning.py the
 * step). Here each 8 x 48 block of outputs is summed in 24 zmm registers, starting from the bias,
 * and SiLU is applied to the registers before the one store; each member's rows go through every
 * layer, 48 rows at a time, before the next rows (depth first, as the AMX forward), so no layer's
 * output leaves the core's L2.
 *
 * What it computes is torch's fp32 layer but for rounding: the sum of a row's products in k order
 * from the bias (torch: the products' sum in MKL's order, then the bias), and SiLU within 2 units
 * in the last place of the exact value (torch's: 1.2; see exp_in_range16 and silu32). Every output
 * is computed by one thread in a fixed order, so results do not depend on the thread count.
 */
#include <immintrin.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

enum { ACT_NONE = 0, ACT_SILU = 1, ACT_RELU = 2 }; /* as in amx_bf16_layer.c and kernels.ACTIVATION_CODES */

/* exp(y) = 2^n exp(r), n = round(y log2(e)), r = y - n ln(2) in [-ln(2)/2, ln(2)/2] (ln(2) in two
 * parts, so r keeps its bits: with 2^(y log2(e)) instead, the rounding of y log2(e) alone costs
 * ~|y| x 1e-7 relative, 30 units in the last place at y = -50), exp(r) by a degree-6 polynomial
 * fitted for relative error on that interval (< 2e-8 with these fp32 coefficients). For y in
 * [-150 ln 2, 128 ln 2], where 2^n goes from 0 to +inf in fp32 (results below 2^-126 are
 * subnormal, with fewer bits, as fp32 has); n by the 1.5 x 2^23 rounding trick. */
static inline __m512 exp_in_range16(__m512 y) {
    const __m512 round_magic = _mm512_set1_ps(12582912.0f);
    const __m512 n = _mm512_sub_ps(_mm512_fmadd_ps(y, _mm512_set1_ps(1.44269504088896341f), round_magic), round_magic);
    __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693145751953125f), y); /* ln 2's first 16 bits: n x it is exact */
    r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.428606765330187e-06f), r);    /* the rest of ln 2 */
    __m512 p = _mm512_set1_ps(0.0013843652559444308f);
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.00837415549904108f));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.04166800156235695f));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.16666431725025177f));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.4999999403953552f));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f));
    p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f));
    return _mm512_scalef_ps(p, n);
}

/* exp(y) for any y: clamped into exp_in_range16's range (max / min return their second operand when
 * either is NaN: y second keeps a NaN). */
static inline __m512 exp16(__m512 y) {
    return exp_in_range16(
        _mm512_min_ps(_mm512_set1_ps(88.72283935546875f), _mm512_max_ps(_mm512_set1_ps(-103.97208404541016f), y)));
}

/* atanh(t) / t = sum_k t^2k / (2k + 1) to t^10, given t2 = t^2 (softplus16 and log16 take 2 atanh of
 * small arguments: |t| <= 1/3, error < 1e-7 relative). */
static inline __m512 atanh_over_t16(__m512 t2) {
    __m512 q = _mm512_set1_ps(1.0f / 11.0f);
    q = _mm512_fmadd_ps(q, t2, _mm512_set1_ps(1.0f / 9.0f));
    q = _mm512_fmadd_ps(q, t2, _mm512_set1_ps(1.0f / 7.0f));
    q = _mm512_fmadd_ps(q, t2, _mm512_set1_ps(1.0f / 5.0f));
    q = _mm512_fmadd_ps(q, t2, _mm512_set1_ps(1.0f / 3.0f));
    return _mm512_fmadd_ps(q, t2, _mm512_set1_ps(1.0f));
}

/* softplus(y) = max(y, 0) + log1p(exp(-|y|)); log1p(e) = 2 atanh(s) with s = e / (2 + e) in
 * [0, 1/3], by its series to s^11 (error < 1e-7). */
static inline __m512 softplus16(__m512 y) {
    __m512 e = exp16(_mm512_sub_ps(_mm512_setzero_ps(), _mm512_abs_ps(y)));
    __m512 d = _mm512_add_ps(e, _mm512_set1_ps(2.0f));
    __m512 r = _mm512_rcp14_ps(d);
    r = _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0f)));
    __m512 s = _mm512_mul_ps(e, r), s2 = _mm512_mul_ps(s, s);
    return _mm512_fmadd_ps(_mm512_add_ps(s, s), atanh_over_t16(s2), _mm512_max_ps(y, _mm512_setzero_ps()));
}

/* PETS A.1's soft clamp of a log-variance between lo and hi (soft_clamp_logvar in ensemble.py). */
static inline __m512 soft_clamp16(__m512 raw, __m512 lo, __m512 hi) {
    __m512 l = _mm512_sub_ps(hi, softplus16(_mm512_sub_ps(hi, raw)));
    __m512 y = _mm512_add_ps(lo, softplus16(_mm512_sub_ps(l, lo)));
    /* softplus16's max and min drop a NaN; torch's clamp keeps it, and so does this */
    return _mm512_mask_mov_ps(y, _mm512_cmp_ps_mask(raw, raw, _CMP_UNORD_Q), raw);
}

/* Values taken 16 at a time from rows of `cols` meet the same columns again every lcm(cols, 16)
 * values (a multiple of 16): per-column tables repeated over that period give each vector its
 * columns as one aligned slice. The period, or -1 when it exceeds the tables' MAX_PERIOD. */
enum { MAX_PERIOD = 4096 };
static int64_t column_period(int64_t cols) {
    int64_t period = 16;
    while (period % cols) period += 16;
    return period <= MAX_PERIOD ? period : -1;
}

/* The clamp's bounds repeated over `period` values. */
static void repeat_bounds(const float *lo, const float *hi, int64_t cols, int64_t period, float *lo_rep,
                          float *hi_rep) {
    for (int64_t i = 0; i < period; i++) lo_rep[i] = lo[i % cols], hi_rep[i] = hi[i % cols];
}

/*
 * out[r, c] = the soft clamp of raw[r * raw_stride + c] between lo[c] and hi[c], r < rows, c < cols;
 * out (rows, cols) contiguous fp32. Threads only for arrays big enough to pay for them.
 */
void mbx_soft_clamp(const float *raw, int64_t rows, int64_t raw_stride, int64_t cols, const float *lo,
                    const float *hi, float *out, int threads) {
    const int64_t total = rows * cols;
    if (total <= 0) return;
    /* Contiguous rows are one flat array: 16 values per vector whatever the row length (a row at a
     * time, the planner's 4-value rows filled a quarter of each vector). */
    const int64_t period = column_period(cols);
    if ((raw_stride == cols || rows == 1) && period > 0) {
        float lo_rep[MAX_PERIOD] __attribute__((aligned(64))), hi_rep[MAX_PERIOD] __attribute__((aligned(64)));
        repeat_bounds(lo, hi, cols, period, lo_rep, hi_rep);
        const int64_t vectors = (total + 15) / 16;
#pragma omp parallel for num_threads(total >= 65536 ? threads : 1) schedule(static)
        for (int64_t v = 0; v < vectors; v++) {
            const int64_t f = 16 * v, left = total - f;
            const __mmask16 m = left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1u);
            const int64_t phase = f % period;
            __m512 y = soft_clamp16(_mm512_maskz_loadu_ps(m, raw + f), _mm512_load_ps(lo_rep + phase),
                                    _mm512_load_ps(hi_rep + phase));
            _mm512_mask_storeu_ps(out + f, m, y);
        }
        return;
    }
    const int64_t blocks = (cols + 15) / 16;
#pragma omp parallel for num_threads(total >= 65536 ? threads : 1) schedule(static)
    for (int64_t r = 0; r < rows; r++) {
        for (int64_t b = 0; b < blocks; b++) {
            const int64_t c0 = 16 * b, left = cols - c0;
            const __mmask16 m = left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1u);
            __m512 v = _mm512_maskz_loadu_ps(m, raw + r * raw_stride + c0);
            __m512 y = soft_clamp16(v, _mm512_maskz_loadu_ps(m, lo + c0), _mm512_maskz_loadu_ps(m, hi + c0));
            _mm512_mask_storeu_ps(out + r * cols + c0, m, y);
        }
    }
}

/*
 * Standard normal draws from a counter: value i of key (a 64-bit word drawn from the run's torch
 * generator) is a function of (key, i) alone, so a pass makes the same draws whatever its thread
 * count and order. Each value takes two 24-bit uniforms, u = (h + 1/2) 2^-24 with h the top 24 bits
 * of a hash of the counter 2 i + s (s = 0, 1), and Box and Muller's z = sqrt(-2 ln u1) cos(2 pi u2)
 * (exact for exact uniforms; |z| < 5.9 here, as u1 >= 2^-25). The hash applies the 32-bit mixer
 * twice, around the key's low and high words (one round's streams for two keys would be the same
 * values shifted by an index offset). The mixer is the xor-shift-multiply "lowbias32" whose
 * constants C. Wellons found by search (hash-prospector, public domain): a bijection of 32-bit
 * words with low bias. torch.randn draws other values of the same distribution.
 */
static inline __m512i mix32(__m512i x) {
    x = _mm512_xor_si512(x, _mm512_srli_epi32(x, 16));
    x = _mm512_mullo_epi32(x, _mm512_set1_epi32(0x7feb352d));
    x = _mm512_xor_si512(x, _mm512_srli_epi32(x, 15));
    x = _mm512_mullo_epi32(x, _mm512_set1_epi32((int32_t)0x846ca68bu));
    return _mm512_xor_si512(x, _mm512_srli_epi32(x, 16));
}

/* A uniform in (0, 1) for each 32-bit counter. */
static inline __m512 uniform16(__m512i counter, uint32_t key_lo, uint32_t key_hi) {
    const __m512i h = mix32(_mm512_xor_si512(mix32(_mm512_add_epi32(counter, _mm512_set1_epi32((int32_t)key_lo))),
                                             _mm512_set1_epi32((int32_t)key_hi)));
    const __m512 top = _mm512_cvtepi32_ps(_mm512_srli_epi32(h, 8)); /* 24 bits: exact in fp32 */
    return _mm512_fmadd_ps(top, _mm512_set1_ps(0x1p-24f), _mm512_set1_ps(0x1p-25f));
}

/* ln(u) for normal positive u: u = m 2^e with m in [3/4, 3/2), ln m = 2 atanh(t), t = (m - 1) / (m + 1)
 * in [-1/7, 1/5], by its series to t^11 (error < 1e-9). */
static inline __m512 log16(__m512 u) {
    const __m512 m = _mm512_getmant_ps(u, _MM_MANT_NORM_p75_1p5, _MM_MANT_SIGN_src);
    __m512 e = _mm512_getexp_ps(u); /* floor(log2 u): one less than m's exponent when m < 1 */
    e = _mm512_mask_add_ps(e, _mm512_cmp_ps_mask(m, _mm512_set1_ps(1.0f), _CMP_LT_OQ), e, _mm512_set1_ps(1.0f));
    const __m512 t = _mm512_div_ps(_mm512_sub_ps(m, _mm512_set1_ps(1.0f)), _mm512_add_ps(m, _mm512_set1_ps(1.0f)));
    const __m512 t2 = _mm512_mul_ps(t, t);
    return _mm512_fmadd_ps(e, _mm512_set1_ps(0.693147180559945309f), _mm512_mul_ps(_mm512_add_ps(t, t), atanh_over_t16(t2)));
}

/* cos(2 pi u) for u in [0, 1): with y = |u - 1/2| in [0, 1/2], cos(2 pi u) = -cos(2 pi y), and
 * cos(2 pi y) = +-cos(theta) with theta = 2 pi min(y, 1/2 - y) in [0, pi/2] (minus past y = 1/4), by
 * its Taylor series to theta^12 (error < 1e-8). */
static inline __m512 cos_turn16(__m512 u) {
    const __m512 y = _mm512_abs_ps(_mm512_sub_ps(u, _mm512_set1_ps(0.5f)));
    const __m512 w = _mm512_min_ps(y, _mm512_sub_ps(_mm512_set1_ps(0.5f), y));
    const __m512 theta = _mm512_mul_ps(w, _mm512_set1_ps(6.28318530717958648f));
    const __m512 t2 = _mm512_mul_ps(theta, theta);
    __m512 c = _mm512_set1_ps(1.0f / 479001600.0f);
    c = _mm512_fmadd_ps(c, t2, _mm512_set1_ps(-1.0f / 3628800.0f));
    c = _mm512_fmadd_ps(c, t2, _mm512_set1_ps(1.0f / 40320.0f));
    c = _mm512_fmadd_ps(c, t2, _mm512_set1_ps(-1.0f / 720.0f));
    c = _mm512_fmadd_ps(c, t2, _mm512_set1_ps(1.0f / 24.0f));
    c = _mm512_fmadd_ps(c, t2, _mm512_set1_ps(-0.5f));
    c = _mm512_fmadd_ps(c, t2, _mm512_set1_ps(1.0f));
    /* -cos(2 pi y): minus for y <= 1/4, plus past it */
    return _mm512_mask_mov_ps(_mm512_sub_ps(_mm512_setzero_ps(), c),
                              _mm512_cmp_ps_mask(y, _mm512_set1_ps(0.25f), _CMP_GT_OQ), c);
}

/* The standard normals of values first .. first + 15 of a key (first + 15 < 2^31). */
static inline __m512 normal16(int64_t first, uint32_t key_lo, uint32_t key_hi) {
    const __m512i index = _mm512_add_epi32(_mm512_set1_epi32((int32_t)first),
                                           _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0));
    const __m512i counter = _mm512_add_epi32(index, index); /* 2 i: below 2^32 */
    const __m512 u1 = uniform16(counter, key_lo, key_hi);
    const __m512 u2 = uniform16(_mm512_add_epi32(counter, _mm512_set1_epi32(1)), key_lo, key_hi);
    const __m512 radius = _mm512_sqrt_ps(_mm512_mul_ps(log16(u1), _mm512_set1_ps(-2.0f)));
    return _mm512_mul_ps(radius, cos_turn16(u2));
}

/* out[i] = the standard normal of value i of *key_at, i < n (< 2^31). The key is read here, from a
 * tensor drawn from the torch generator, so the caller never reads it back (on a GPU, a sync). */
void mbx_normal_fill(const uint64_t *key_at, float *out, int64_t n, int threads) {
    const uint64_t key = *key_at;
    const int64_t vectors = (n + 15) / 16;
    const uint32_t key_lo = (uint32_t)key, key_hi = (uint32_t)(key >> 32);
#pragma omp parallel for num_threads(n >= 65536 ? threads : 1) schedule(static)
    for (int64_t v = 0; v < vectors; v++) {
        const int64_t f = 16 * v, left = n - f;
        const __mmask16 m = left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1u);
        _mm512_mask_storeu_ps(out + f, m, normal16(f, key_lo, key_hi));
    }
}

/* exp(0.5 soft_clamp(raw)), the standard deviation a model step samples with, in closed form: with
 * l = hi - softplus(hi - raw) and logvar = lo + softplus(l - lo) (soft_clamp16),
 *     exp(logvar / 2) = exp(lo / 2) sqrt(1 + exp(l - lo)) = exp(lo / 2) sqrt(1 + exp(hi - lo) / (1 + exp(hi - raw))),
 * one exp, a reciprocal and a square root instead of three exps and two logarithms' series (the
 * sampling pass's costliest part). half_lo_exp = exp(lo / 2) and span_exp = exp(hi - lo) per lane
 * (the caller takes soft_clamp16 unless hi - lo <= 40 and lo >= -160, where neither overflows or
 * underflows). raw = +-inf gives the clamp's limits, NaN stays
 * NaN. Within a few units in the last place of exp16(0.5 soft_clamp16(raw)). */
static inline __m512 clamped_std16(__m512 raw, __m512 hi, __m512 half_lo_exp, __m512 span_exp) {
    const __m512 one = _mm512_set1_ps(1.0f);
    /* exp(hi - raw) at most e^80, so d and 1 / d stay normal (an infinite d made the Newton step
     * inf * 0); past it span_exp / d < e^(40 - 80) is lost against 1 in any case */
    const __m512 d = _mm512_add_ps(one, exp16(_mm512_min_ps(_mm512_set1_ps(80.0f), _mm512_sub_ps(hi, raw))));
    __m512 r = _mm512_rcp14_ps(d);
    r = _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0f))); /* one Newton step: ~1 ulp */
    return _mm512_mul_ps(half_lo_exp, _mm512_sqrt_ps(_mm512_fmadd_ps(span_exp, r, one)));
}

/*
 * The sampling half of a model step (DynamicsModel.step, random or fixed dealing), in one pass:
 * for particle p, dealt to grouped row j (assignment[j] = p),
 *     prediction = mean[j] + exp(0.5 soft_clamp(raw[j])) * noise[p],
 *     next[p] = obs[p] + prediction where delta_mask, else prediction,
 * the torch path's operations but for the standard deviation's rounding (clamped_std16, within a
 * few units in the last place; soft_clamp16 and exp16 where exp(hi - lo) overflows fp32). mean, raw:
 * (padded, out_size) grouped rows; noise, obs, next: (n, out_size) particles, contiguous; noise
 * NULL: value i of the particles' flat order draws normal i of *noise_key (mbx_normal_fill).
 * Each thread takes 16 particles at a time: it copies their grouped rows into two buffers (and
 * prefetches the next 16's, which the dealing scatters over the outputs), then works through their
 * 16 x out_size values 16 at a time. Needs lcm(out_size, 16) <= 4096, padded < 2^31 (the int32 row
 * table) and n * out_size < 2^31 (the noise counter).
 * Returns -1 when out of memory, -3 when the assignment is not a dealing (a value outside
 * [0, padded), or a particle given no row or two).
 */
int mbx_sample_step(const float *mean, const float *raw, int64_t out_size, const int64_t *assignment,
                    int64_t padded, int64_t n, const float *noise, const uint64_t *noise_key, const float *obs,
                    const uint8_t *delta_mask, const float *lo, const float *hi, float *next, int threads) {
    const int64_t total = n * out_size;
    if (total <= 0) return 0;
    const int64_t period = column_period(out_size);
    if (period < 0) return -2;
    int32_t *slot = (int32_t *)malloc((size_t)n * sizeof(int32_t));
    if (!slot) return -1;
    /* The dealing must give every particle exactly one row: values in [0, padded), each particle's once. */
    int64_t dealt = 0;
    for (int64_t p = 0; p < n; p++) slot[p] = -1;
    for (int64_t j = 0; j < padded; j++) {
        const int64_t p = assignment[j];
        if (p < 0 || p >= padded || (p < n && slot[p] >= 0)) {
            free(slot);
            return -3;
        }
        if (p < n) slot[p] = (int32_t)j, dealt++;
    }
    if (dealt != n) {
        free(slot);
        return -3;
    }
    float lo_rep[MAX_PERIOD] __attribute__((aligned(64))), hi_rep[MAX_PERIOD] __attribute__((aligned(64)));
    float half_lo_exp[MAX_PERIOD] __attribute__((aligned(64))), span_exp[MAX_PERIOD] __attribute__((aligned(64)));
    uint16_t delta_of[MAX_PERIOD / 16]; /* one mask per 16-value phase */
    repeat_bounds(lo, hi, out_size, period, lo_rep, hi_rep);
    int closed_form = 1;
    for (int64_t i = 0; i < period; i += 16) {
        const __m512 l = _mm512_load_ps(lo_rep + i), h = _mm512_load_ps(hi_rep + i);
        _mm512_store_ps(half_lo_exp + i, exp16(_mm512_mul_ps(l, _mm512_set1_ps(0.5f))));
        _mm512_store_ps(span_exp + i, exp16(_mm512_sub_ps(h, l)));
    }
    for (int64_t i = 0; i < period; i++) /* (exp16 saturates: check the arguments) */
        if (!(hi_rep[i] - lo_rep[i] <= 40.0f && lo_rep[i] >= -160.0f)) closed_form = 0;
    for (int64_t ph = 0; ph < period / 16; ph++) {
        uint16_t m = 0;
        for (int i = 0; i < 16; i++) m |= (uint16_t)((delta_mask[(16 * ph + i) % out_size] ? 1u : 0u) << i);
        delta_of[ph] = m;
    }
    const int64_t blocks = (n + 15) / 16, chunks = (out_size + 15) / 16;
    const uint64_t key = noise ? 0 : *noise_key;
    const uint32_t key_lo = (uint32_t)key, key_hi = (uint32_t)(key >> 32);
    int failed = 0;
#pragma omp parallel num_threads(total >= 8192 ? threads : 1)
    {
        /* 16 particles' grouped rows, side by side in particle order (16 x out_size values: whole vectors) */
        float *mu_rows = (float *)aligned_alloc(64, (size_t)(16 * out_size * 2 * sizeof(float) + 63) / 64 * 64);
        float *raw_rows = NULL;
        if (mu_rows)
            raw_rows = mu_rows + 16 * out_size;
        else {
#pragma omp atomic write
            failed = 1;
        }
#pragma omp for schedule(static)
        for (int64_t b = 0; b < blocks; b++) {
            if (!mu_rows) continue;
            const int64_t p0 = 16 * b, count = n - p0 < 16 ? n - p0 : 16;
            for (int64_t i = 0; i < 16 && p0 + 16 + i < n; i++) { /* the next block's rows */
                const float *m_row = mean + (int64_t)slot[p0 + 16 + i] * out_size, *r_row = raw + (m_row - mean);
                _mm_prefetch((const char *)m_row, _MM_HINT_T0), _mm_prefetch((const char *)r_row, _MM_HINT_T0);
                _mm_prefetch((const char *)(m_row + out_size - 1), _MM_HINT_T0);
                _mm_prefetch((const char *)(r_row + out_size - 1), _MM_HINT_T0);
            }
            for (int64_t i = 0; i < count; i++) {
                const int64_t row = (int64_t)slot[p0 + i] * out_size;
                for (int64_t c = 0; c < chunks; c++) {
                    const int64_t left = out_size - 16 * c;
                    const __mmask16 m = left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1u);
                    _mm512_mask_storeu_ps(mu_rows + i * out_size + 16 * c, m, _mm512_maskz_loadu_ps(m, mean + row + 16 * c));
                    _mm512_mask_storeu_ps(raw_rows + i * out_size + 16 * c, m, _mm512_maskz_loadu_ps(m, raw + row + 16 * c));
                }
            }
            const int64_t values = count * out_size, f0 = p0 * out_size; /* f0: a multiple of the period */
            for (int64_t v = 0; 16 * v < values; v++) {
                const int64_t f = f0 + 16 * v, left = values - 16 * v, phase = (16 * v) % period;
                const __mmask16 m = left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1u);
                const __m512 mu = _mm512_maskz_load_ps(m, mu_rows + 16 * v);
                const __m512 r = _mm512_maskz_load_ps(m, raw_rows + 16 * v);
                const __m512 sd = closed_form
                    ? clamped_std16(r, _mm512_load_ps(hi_rep + phase), _mm512_load_ps(half_lo_exp + phase),
                                    _mm512_load_ps(span_exp + phase))
                    : exp16(_mm512_mul_ps(soft_clamp16(r, _mm512_load_ps(lo_rep + phase), _mm512_load_ps(hi_rep + phase)),
                                          _mm512_set1_ps(0.5f)));
                const __m512 z = noise ? _mm512_maskz_loadu_ps(m, noise + f) : normal16(f, key_lo, key_hi);
                const __m512 prediction = _mm512_add_ps(mu, _mm512_mul_ps(sd, z));
                const __m512 with_obs = _mm512_add_ps(_mm512_maskz_loadu_ps(m, obs + f), prediction);
                _mm512_mask_storeu_ps(next + f, m, _mm512_mask_mov_ps(prediction, (__mmask16)delta_of[phase / 16], with_obs));
            }
        }
        free(mu_rows);
    }
    free(slot);
    return failed ? -1 : 0;
}

/* fp32 to bf16, rounded to nearest even as torch rounds (ties, infinities, overflow, subnormals alike), in
 * integer operations (this library is built without AVX512-BF16); NaN to 0x7FC0 as c10::BFloat16's
 * scalar conversion (torch's vectorized one writes 0xFFFF: another NaN). */
static inline __m256i round_to_bf16(__m512 v) {
    const __m512i bits = _mm512_castps_si512(v);
    const __m512i odd = _mm512_and_si512(_mm512_srli_epi32(bits, 16), _mm512_set1_epi32(1));
    __m512i rounded = _mm512_srli_epi32(_mm512_add_epi32(bits, _mm512_add_epi32(odd, _mm512_set1_epi32(0x7FFF))), 16);
    rounded = _mm512_mask_mov_epi32(rounded, _mm512_cmp_ps_mask(v, v, _CMP_UNORD_Q), _mm512_set1_epi32(0x7FC0));
    return _mm512_cvtepi32_epi16(rounded);
}

enum { MAX_GATHER_WIDTH = 1024 };
/* How many rows ahead the gathers prefetch the particles' rows. In a planning step they come from L3 or
 * memory (the forward between two steps evicts them) in the dealing's random order: without the
 * prefetch, 4,000 rows took 120 us after a forward, against 54 us with the rows in cache. */
enum { GATHER_AHEAD = 16 };

/* Where a 16-column chunk of the model input takes some of its lanes from one column block: lane l in
 * `mask` reads row p's value at base + p * stride + l - offset (offset: the block's first column less the
 * chunk's). The lanes are loaded straight into the chunk's register: assembling a row in a buffer
 * instead made each row wait on masked stores that cannot forward to the next load (3x slower). */
typedef struct {
    const float *base;
    int64_t stride, offset;
    __mmask16 mask;
} chunk_lanes;

/*
 * The first layer's input for a dealt model step (DynamicsModel.step) in one pass: row j of out is
 * (x[p] - mean) / std for particle p = assignment[j], zeros for a padding slot (p >= n), as the torch
 * path's normalize, zero padding and index_select give it. x[p] is row p of the column `blocks` laid
 * side by side (the task's observation features, then the action: DynamicsModel.raw_input without
 * its torch.cat), read where they are. blocks: n_blocks triples (address, row stride in floats,
 * width) of fp32 (n, width) arrays with contiguous rows, widths summing to in_size (<= MAX_GATHER_WIDTH).
 * bf16 = 0: out is (padded, in_size) fp32, fp32_forward's input. bf16 = 1: out is (padded, k) bf16
 * (rounded as torch rounds), 1.0 in the columns [in_size, k) (the folded bias's ones column; the
 * columns after it meet zero weights), the AMX forward's input.
 * Returns -3 if an assignment value is outside [0, padded) (that row written as padding), -4 if
 * in_size is 0, above MAX_GATHER_WIDTH or above k, or the widths do not sum to it; -1 when out of memory.
 */
int mbx_gather_input(const int64_t *blocks, int64_t n_blocks, int64_t n, int64_t in_size, const int64_t *assignment,
                     int64_t padded, const float *mean, const float *std, void *out, int bf16, int64_t k, int threads) {
    const int64_t width = bf16 ? k : in_size;
    if (in_size <= 0 || in_size > MAX_GATHER_WIDTH || in_size > width || n_blocks <= 0) return -4;
    int64_t column = 0;
    for (int64_t i = 0; i < n_blocks; i++) {
        if (blocks[3 * i + 2] < 0) return -4;
        column += blocks[3 * i + 2];
    }
    if (column != in_size) return -4; /* (before the table is sized by these widths) */
    const int64_t chunks = (in_size + 15) / 16;
    /* each chunk's sources, chunk c's at lanes[first[c] .. first[c + 1]); at most chunks + n_blocks - 1 */
    chunk_lanes *lanes = (chunk_lanes *)malloc((size_t)(chunks + n_blocks) * sizeof(chunk_lanes));
    int64_t *first = (int64_t *)malloc((size_t)(chunks + 1) * sizeof(int64_t));
    if (!lanes || !first) {
        free(lanes), free(first);
        return -1;
    }
    int64_t used = 0;
    for (int64_t c = 0; c < chunks; c++) {
        first[c] = used;
        for (int64_t i = 0, at = 0; i < n_blocks; at += blocks[3 * i + 2], i++) {
            const int64_t lo = at > 16 * c ? at : 16 * c, end = at + blocks[3 * i + 2];
            const int64_t hi = end < 16 * c + 16 ? end : 16 * c + 16;
            if (lo >= hi) continue;
            const uint32_t span = ((1u << (hi - lo)) - 1u) << (lo - 16 * c);
            lanes[used++] = (chunk_lanes){(const float *)(intptr_t)blocks[3 * i], blocks[3 * i + 1], at - 16 * c,
                                          (__mmask16)span};
        }
    }
    first[chunks] = used;
    int bad = 0;
#pragma omp parallel for num_threads(padded * width >= 16384 ? threads : 1) schedule(static)
    for (int64_t j = 0; j < padded; j++) {
        int64_t p = assignment[j];
        if (p < 0 || p >= padded) {
#pragma omp atomic write
            bad = 1;
            p = n;
        }
        if (j + GATHER_AHEAD < padded) { /* the rows read GATHER_AHEAD rows from now: the dealing's order is random */
            const int64_t q = assignment[j + GATHER_AHEAD];
            if (q >= 0 && q < n)
                for (int64_t i = 0; i < n_blocks; i++) {
                    const char *row = (const char *)((const float *)(intptr_t)blocks[3 * i] + q * blocks[3 * i + 1]);
                    _mm_prefetch(row, _MM_HINT_T0);
                    if (blocks[3 * i + 2] > 1) _mm_prefetch(row + 4 * blocks[3 * i + 2] - 4, _MM_HINT_T0);
                }
        }
        for (int64_t c = 0; c < chunks; c++) {
            const int64_t c0 = 16 * c, inside = in_size - c0 < 16 ? in_size - c0 : 16;
            const __mmask16 in_mask = (__mmask16)((1u << inside) - 1u);
            __m512 v = _mm512_setzero_ps();
            if (p < n) {
                __m512 x = _mm512_setzero_ps();
                for (int64_t s = first[c]; s < first[c + 1]; s++) /* lanes masked off are never read */
                    x = _mm512_mask_loadu_ps(x, lanes[s].mask,
                                             (const char *)(lanes[s].base + p * lanes[s].stride) - 4 * lanes[s].offset);
                /* the same fp32 subtraction and division as Normalizer.normalize */
                v = _mm512_div_ps(_mm512_sub_ps(x, _mm512_maskz_loadu_ps(in_mask, mean + c0)),
                                  _mm512_mask_loadu_ps(_mm512_set1_ps(1.0f), in_mask, std + c0));
            }
            const int64_t left = width - c0 < 16 ? width - c0 : 16;
            const __mmask16 store = (__mmask16)((1u << left) - 1u);
            if (bf16)
                _mm256_mask_storeu_epi16((uint16_t *)out + j * k + c0, store,
                                         round_to_bf16(_mm512_mask_mov_ps(_mm512_set1_ps(1.0f), in_mask, v)));
            else
                _mm512_mask_storeu_ps((float *)out + j * in_size + c0, store, v);
        }
        for (int64_t c0 = 16 * chunks; c0 < width; c0 += 16) { /* past the input: bf16 ones */
            const int64_t left = width - c0 < 16 ? width - c0 : 16;
            _mm256_mask_storeu_epi16((uint16_t *)out + j * k + c0, (__mmask16)((1u << left) - 1u),
                                     _mm256_set1_epi16(0x3F80));
        }
    }
    free(lanes), free(first);
    return bad ? -3 : 0;
}

/* SiLU in fp32, x sigmoid(x) = x u' / (1 + u) with u = exp(-|x|) in (0, 1] and u' = 1 for x >= 0,
 * u for x < 0 (so 1 + u never overflows and the reciprocal's argument is in (1, 2]). The 14-bit
 * reciprocal with one Newton step is good to ~2^-23. x below about -104 gives u = 0 and -0, as
 * torch does there; NaN stays NaN. */
static inline __m512 silu32(__m512 x) {
    const __m512 one = _mm512_set1_ps(1.0f);
    const __m512 minus_abs = _mm512_or_ps(x, _mm512_set1_ps(-0.0f)); /* -|x|: the sign bit set */
    const __m512 u = exp_in_range16(_mm512_max_ps(_mm512_set1_ps(-103.97208404541016f), minus_abs)); /* NaN kept */
    const __m512 d = _mm512_add_ps(u, one);
    __m512 r = _mm512_rcp14_ps(d);
    r = _mm512_fmadd_ps(r, _mm512_fnmadd_ps(d, r, one), r); /* r + r (1 - d r) */
    const __mmask16 negative = _mm512_cmp_ps_mask(x, _mm512_setzero_ps(), _CMP_LT_OQ);
    return _mm512_mul_ps(_mm512_mask_mul_ps(x, negative, x, u), r);
}

static inline __m512 activate32(__m512 v, const int act) {
    if (act == ACT_SILU) return silu32(v);
    if (act == ACT_RELU) return _mm512_max_ps(_mm512_setzero_ps(), v); /* NaN (the second operand) stays NaN */
    return v;
}

/* The register block: TILE_ROWS rows x up to PANEL_VECTORS x 16 columns, 24 accumulators (of 32 zmm
 * registers; 3 more hold a k-row of weights, 1 the broadcast input). 8 x 48 rather than 6 x 64: a
 * panel of a 200-input layer, 38 KB, stays in the core's 48 KB L1 while the strip's tiles reuse it
 * (cart-pole forward 6.8 -> 6.4 ms; 12 x 32 and 14 x 32 were slower). */
enum { TILE_ROWS = 8, PANEL_VECTORS = 3, PANEL = 16 * PANEL_VECTORS, STRIP_ROWS = 48 };

/*
 * o[r, :16 nv] = act(bias + sum_k a[r, k] w[k, :16 nv]) for the first `valid` (<= TILE_ROWS) rows
 * of a (rows lda apart; missing rows read the last valid one and are not stored), w a panel of k
 * rows of 16 nv weights, o rows ldo apart. nv and act constant at each call site.
 */
static inline __attribute__((always_inline)) void tile32(const float *a, int64_t lda, int valid, const float *w,
                                                         int64_t k, const float *bias, float *o, int64_t ldo,
                                                         const int act, const int nv) {
    const float *row[TILE_ROWS];
#pragma GCC unroll 16
    for (int r = 0; r < TILE_ROWS; r++) row[r] = a + (r < valid ? r : valid - 1) * lda;
    __m512 acc[TILE_ROWS][PANEL_VECTORS];
#pragma GCC unroll 16
    for (int v = 0; v < nv; v++) {
        const __m512 b = _mm512_loadu_ps(bias + 16 * v);
#pragma GCC unroll 16
        for (int r = 0; r < TILE_ROWS; r++) acc[r][v] = b;
    }
    const int64_t pw = 16 * nv;
#pragma GCC unroll 2 /* 6.6 -> 6.2 ms per cart-pole forward */
    for (int64_t kk = 0; kk < k; kk++) {
        __m512 wk[PANEL_VECTORS];
#pragma GCC unroll 16
        for (int v = 0; v < nv; v++) wk[v] = _mm512_loadu_ps(w + kk * pw + 16 * v);
#pragma GCC unroll 16
        for (int r = 0; r < TILE_ROWS; r++) {
            const __m512 x = _mm512_set1_ps(row[r][kk]);
#pragma GCC unroll 16
            for (int v = 0; v < nv; v++) acc[r][v] = _mm512_fmadd_ps(x, wk[v], acc[r][v]);
        }
    }
#pragma GCC unroll 16
    for (int r = 0; r < TILE_ROWS; r++) {
        if (r >= valid) break;
#pragma GCC unroll 16
        for (int v = 0; v < nv; v++) _mm512_storeu_ps(o + r * ldo + 16 * v, activate32(acc[r][v], act));
    }
}

#define TILE32_FOR(ACT)                                                                   \
    switch (nv) {                                                                         \
                     \
    case 3: tile32(a, lda, valid, w, k, bias, o, ldo, ACT, 3); break;                     \
    case 2: tile32(a, lda, valid, w, k, bias, o, ldo, ACT, 2); break;                     \
    default: tile32(a, lda, valid, w, k, bias, o, ldo, ACT, 1); break;                    \
    }

static void tile32_any(const float *a, int64_t lda, int valid, const float *w, int64_t k, const float *bias, float *o,
                       int64_t ldo, int act, int nv) {
    if (act == ACT_SILU) { TILE32_FOR(ACT_SILU) }
    else if (act == ACT_RELU) { TILE32_FOR(ACT_RELU) }
    else { TILE32_FOR(ACT_NONE) }
}

/* Member weights in panels: a (k, n) layer (n a multiple of 16) as column panels of PANEL columns
 * (the last one narrower), each k rows of its columns, one after another: the panel at column c0
 * starts at c0 * k (kernels.pack_fp32_weight; the loader checks that both sides agree on PANEL). */
int64_t mbx_fp32_panel_width(void) { return PANEL; }

/* `valid` rows of a (lda apart) through one member's layer (w: panels of a (k, n) weight; bias: n)
 * into o (rows ldo apart), all n (a multiple of 16) columns. */
static void strip_layer32(const float *a, int64_t lda, int valid, int64_t k, const float *w, int64_t n,
                          const float *bias, int act, float *o, int64_t ldo) {
    for (int64_t c0 = 0; c0 < n; c0 += PANEL) {
        const int nv = (int)((n - c0) / 16 < PANEL_VECTORS ? (n - c0) / 16 : PANEL_VECTORS);
        for (int r0 = 0; r0 < valid; r0 += TILE_ROWS) {
            const int rows = valid - r0 < TILE_ROWS ? valid - r0 : TILE_ROWS;
            tile32_any(a + r0 * lda, lda, rows, w + c0 * k, k, bias + c0, o + r0 * ldo + c0, ldo, act, nv);
        }
    }
}

/*
 * The ensemble's fp32 forward for all members (or a subset), depth first: each member's rows, 48 at a
 * time, through every hidden layer and the head before the next 48.
 *   x: (batch, rows, k[0]) fp32, rows k[0] apart; member b at x + b * x_batch_stride (0: one input for all)
 *   packed[l], bias[l]: layer l's weights (panels, see above; member b at packed[l] + b * k[l] * n[l]) and
 *     biases (member b at bias[l] + b * n[l]), n[l] a multiple of 16 (zero weights and biases past the real
 *     columns); layers hidden layers, then the head (packed[layers])
 *   k[l]: the real inputs of layer l (l > 0: the previous layer's real width; its padding columns are
 *     never read); n[l]: its padded width
 *   mean, logvar: the head's columns [0, out_size) and [out_size, 2 out_size), (batch, rows, out_size)
 *     each, rows out_size apart, member b at b * out_member_stride (row chunks of a bigger array)
 * Returns -1 when out of memory (nothing written), 0 otherwise.
 */
int mbx_fp32_forward(const float *x, int64_t x_batch_stride, int64_t batch, int64_t rows, int64_t layers,
                     const float *const *packed, const float *const *bias, const int64_t *k, const int64_t *n,
                     int act, int threads, float *mean, float *logvar, int64_t out_size, int64_t out_member_stride) {
    const int64_t strips = (rows + STRIP_ROWS - 1) / STRIP_ROWS, items = batch * strips;
    int64_t widest = 16;
    for (int64_t l = 0; l <= layers; l++) widest = n[l] > widest ? n[l] : widest;
    const size_t buffer_floats = (size_t)STRIP_ROWS * (size_t)widest;
    int failed = 0;
#pragma omp parallel num_threads(threads)
    {
        /* two strip buffers for the hidden layers (one read, one written), a third for the head */
        float *buffers = (float *)aligned_alloc(64, 3 * buffer_floats * sizeof(float));
        if (!buffers) {
#pragma omp atomic write
            failed = 1;
        }
#pragma omp barrier
        if (!failed) {
#pragma omp for schedule(static)
            for (int64_t item = 0; item < items; item++) {
                const int64_t b = item / strips, row0 = (item % strips) * STRIP_ROWS;
                const int valid = (int)(rows - row0 < STRIP_ROWS ? rows - row0 : STRIP_ROWS);
                const float *a = x + b * x_batch_stride + row0 * k[0];
                int64_t lda = k[0];
                for (int64_t l = 0; l <= layers; l++) {
                    float *o = buffers + (l < layers ? (size_t)(l % 2) : 2u) * buffer_floats;
                    strip_layer32(a, lda, valid, k[l], packed[l] + b * k[l] * n[l], n[l], bias[l] + b * n[l],
                                  l < layers ? act : ACT_NONE, o, n[l]);
                    a = o, lda = n[l];
                }
                float *m = mean + b * out_member_stride + row0 * out_size;
                float *lv = logvar + b * out_member_stride + row0 * out_size;
                for (int r = 0; r < valid; r++) {
                    memcpy(m + r * out_size, a + r * lda, (size_t)out_size * sizeof(float));
                    memcpy(lv + r * out_size, a + r * lda + out_size, (size_t)out_size * sizeof(float));
                }
            }
        }
        free(buffers);
    }
    return failed ? -1 : 0;
}
