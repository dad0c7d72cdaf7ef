/* Softmax attention for CPU inference, with reduced-precision dot products where the CPU has
   them: bf16 on CPUs with AVX-512-BF16, int8 on CPUs with AVX-512-VNNI but not BF16; fp32 (no
   rounding) on CPUs with AVX2 only.

   Why it exists: at 2,048 keypoints the fused fp32 attention kernel of PyTorch is most of a
   pair's time, and on these CPUs a bf16 dot product (vdpbf16ps: two products per fp32 lane)
   does twice the work of an fp32 FMA, an int8 one (vpdpbusd: four per int32 lane) two to four
   times, and PyTorch's fused kernel ran no faster in bf16 than in fp32 (docs/latency.md).
   bf16: q, k and v are rounded to bf16 (to nearest even), the scores and the softmax are fp32,
   and the probabilities are rounded to bf16 for the product with v, accumulated in fp32.
   int8: q and k are rounded to int8 with an fp32 scale per row (token), v with one per column
   (dimension), the scores are exact int32 sums scaled to fp32, the softmax is fp32, and its
   numerators (in [0, 1]) are rounded to multiples of 1/255 for the int32 product with v; the
   denominator is the sum of the rounded numerators, so the weights still sum to 1.
   fp32 (AVX2 + FMA, for CPUs without AVX-512): nothing rounded; at head size 32 PyTorch's fused
   kernel runs its products through MKL at about 60% of the FMA peak, and these blocks of 6
   queries x 16 keys in registers reach more. (int16 products, vpmaddwd, do no more products a
   cycle than fp32 FMAs on AMD Zen 3: measured, not kept.)
   native.py compiles this file with -O3 -ffast-math -march=native; a function whose
   instructions this CPU lacks returns -1 and the caller uses PyTorch's kernel.

   out[b, i] = sum_j softmax_j(scale q[b, i] . k[b, j]) v[b, j], one (batch x head) slice b at
   a time. Shapes, contiguous float32: q, out: (batch, M, dim); k, v: (batch, N, dim); dim 32
   or 64, N at most MAXKEYS. Returns 0, or -1 (not built for this CPU), -2 (out of memory), -3
   (no keys: the softmax is undefined) or -4 (another dim, or more keys). */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define MAXDIM 64   /* head dimensions: 32 or 64 */
#define CHUNK 32    /* dimensions per pass of the product with v: 2 vectors of 16 */
#define ROWS 8      /* queries per block: 8 x 2 accumulators */
#define KEYS 32     /* keys per block of the score product: 2 vectors of 16 */
#define MAXKEYS 65536 /* int8: sums of up to 255 x 127 per key stay within int32 */

#if defined(__AVX512F__) && defined(__AVX512BF16__)
#define BF16_KERNEL
#endif
#if defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VNNI__)
#define INT8_KERNEL
#endif

#if defined(__AVX2__) && defined(__FMA__) && !defined(__AVX512F__) /* AVX-512: PyTorch's */
#define FP32_KERNEL
#endif

#if defined(BF16_KERNEL) || defined(INT8_KERNEL) || defined(FP32_KERNEL)
#include <immintrin.h>

/* n keys padded to whole blocks of `block` keys. */
static long padded_keys(long n, long block)
{
    return (n + block - 1) / block * block;
}
#endif

#if defined(BF16_KERNEL) || defined(INT8_KERNEL)

/* The lanes of a vector of 16 keys that are among the n real ones, given n - first key. */
static inline __mmask16 keys_mask(long left)
{
    return left >= 16 ? (__mmask16)0xffff : left <= 0 ? (__mmask16)0 : (__mmask16)((1u << left) - 1);
}

/* 2^max(x, lowest): 2^round(x) times the polynomial c (of the degree) of the rest. */
static inline __m512 exp2_ps(__m512 x, float lowest, const float *c, int degree)
{
    x = _mm512_max_ps(x, _mm512_set1_ps(lowest));
    const __m512 whole = _mm512_roundscale_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    const __m512 f = _mm512_sub_ps(x, whole);
    __m512 y = _mm512_set1_ps(c[degree]);
    for (int i = degree - 1; i >= 0; i--)
        y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(c[i]));
    return _mm512_scalef_ps(y, whole);
}
#endif

#if defined(BF16_KERNEL) || defined(FP32_KERNEL)
/* 2^f on [-1/2, 1/2], ascending: Cephes' exp2f coefficients, relative error about 2e-7. */
static const float exp2_sextic[] = {1.0f,
                                    6.931472028550421e-1f,
                                    2.402264791363012e-1f,
                                    5.550332471162809e-2f,
                                    9.618437357674640e-3f,
                                    1.339887440266574e-3f,
                                    1.535336188319500e-4f};
#endif

#ifdef BF16_KERNEL
static inline uint16_t to_bf16(float x)
{
    uint32_t bits;
    memcpy(&bits, &x, 4);
    bits += 0x7fff + ((bits >> 16) & 1); /* round to nearest even; inputs are finite */
    return (uint16_t)(bits >> 16);
}

static inline uint32_t pair(float lo, float hi)
{
    return (uint32_t)to_bf16(lo) | ((uint32_t)to_bf16(hi) << 16);
}

static size_t bf16_work(long n, long dim)
{
    const long padded = padded_keys(n, KEYS);
    return sizeof(uint32_t) * (dim / 2 * padded + padded / 2 * dim) +
           (sizeof(float) + sizeof(uint16_t)) * ROWS * padded;
}

/* One slice. kp: dim/2 x padded keys, the pairs of dimensions (2p, 2p + 1) of each key;
   vp: padded/2 x dim, the pairs of keys (2j, 2j + 1) of each dimension; s, p: the scores and
   the numerators of a block of rows. */
static void bf16_slice(const float *restrict q, const float *restrict k, const float *restrict v,
                       float *restrict out, long m, long n, long dim, float scale, void *work)
{
    const long padded = padded_keys(n, KEYS), pairs = dim / 2;
    uint32_t *restrict kp = work;
    uint32_t *restrict vp = kp + pairs * padded;
    float *restrict s = (float *)(vp + padded / 2 * dim);
    uint16_t *restrict p = (uint16_t *)(s + ROWS * padded);
    for (long j = 0; j < padded; j++)
        for (long d = 0; d < pairs; d++)
            kp[d * padded + j] = j < n ? pair(k[j * dim + 2 * d], k[j * dim + 2 * d + 1]) : 0;
    for (long j = 0; j < padded / 2; j++)
        for (long d = 0; d < dim; d++) {
            const float lo = 2 * j < n ? v[2 * j * dim + d] : 0.0f;
            const float hi = 2 * j + 1 < n ? v[(2 * j + 1) * dim + d] : 0.0f;
            vp[j * dim + d] = pair(lo, hi);
        }
    const float log2e = 1.4426950408889634f;
    for (long i0 = 0; i0 < m; i0 += ROWS) {
        const long rows = m - i0 < ROWS ? m - i0 : ROWS;
        uint32_t qp[ROWS][MAXDIM / 2];
        for (long r = 0; r < ROWS; r++)
            for (long d = 0; d < pairs; d++)
                qp[r][d] = r < rows ? pair(q[(i0 + r) * dim + 2 * d], q[(i0 + r) * dim + 2 * d + 1])
                                    : 0;
        /* scores s = q k^T, ROWS x padded, and each row's maximum over the n keys */
        __m512 top[ROWS];
        for (long r = 0; r < ROWS; r++)
            top[r] = _mm512_set1_ps(-INFINITY);
        for (long j0 = 0; j0 < padded; j0 += KEYS) {
            __m512 acc[ROWS][2];
            for (long r = 0; r < ROWS; r++)
                acc[r][0] = acc[r][1] = _mm512_setzero_ps();
            for (long d = 0; d < pairs; d++) {
                const __m512bh k0 = (__m512bh)_mm512_loadu_si512(kp + d * padded + j0);
                const __m512bh k1 = (__m512bh)_mm512_loadu_si512(kp + d * padded + j0 + 16);
                for (long r = 0; r < ROWS; r++) {
                    const __m512bh qd = (__m512bh)_mm512_set1_epi32((int)qp[r][d]);
                    acc[r][0] = _mm512_dpbf16_ps(acc[r][0], qd, k0);
                    acc[r][1] = _mm512_dpbf16_ps(acc[r][1], qd, k1);
                }
            }
            const __mmask16 valid0 = keys_mask(n - j0), valid1 = keys_mask(n - j0 - 16);
            for (long r = 0; r < ROWS; r++) {
                _mm512_storeu_ps(s + r * padded + j0, acc[r][0]);
                _mm512_storeu_ps(s + r * padded + j0 + 16, acc[r][1]);
                top[r] = _mm512_mask_max_ps(top[r], valid0, top[r], acc[r][0]);
                top[r] = _mm512_mask_max_ps(top[r], valid1, top[r], acc[r][1]);
            }
        }
        /* softmax numerators 2^((s - top) scale log2 e), summed in fp32, stored as bf16;
           the padding keys get 0 */
        float total[ROWS];
        for (long r = 0; r < ROWS; r++) {
            const float *sr = s + r * padded;
            const __m512 a = _mm512_set1_ps(scale * log2e);
            const __m512 b = _mm512_set1_ps(-_mm512_reduce_max_ps(top[r]) * scale * log2e);
            __m512 sum = _mm512_setzero_ps();
            for (long j = 0; j < padded; j += 16) {
                const __m512 x = _mm512_fmadd_ps(_mm512_loadu_ps(sr + j), a, b);
                const __m512 e =
                    _mm512_maskz_mov_ps(keys_mask(n - j), exp2_ps(x, -127.0f, exp2_sextic, 6));
                sum = _mm512_add_ps(sum, e);
                _mm256_storeu_si256((__m256i *)(p + r * padded + j), (__m256i)_mm512_cvtneps_pbh(e));
            }
            total[r] = _mm512_reduce_add_ps(sum);
        }
        /* out = p v / total, CHUNK dimensions at a time */
        for (long c = 0; c < dim; c += CHUNK) {
            __m512 acc[ROWS][2];
            for (long r = 0; r < ROWS; r++)
                acc[r][0] = acc[r][1] = _mm512_setzero_ps();
            for (long j = 0; j < padded / 2; j++) {
                const __m512bh v0 = (__m512bh)_mm512_loadu_si512(vp + j * dim + c);
                const __m512bh v1 = (__m512bh)_mm512_loadu_si512(vp + j * dim + c + 16);
                for (long r = 0; r < ROWS; r++) {
                    uint32_t pj;
                    memcpy(&pj, p + r * padded + 2 * j, 4);
                    const __m512bh pr = (__m512bh)_mm512_set1_epi32((int)pj);
                    acc[r][0] = _mm512_dpbf16_ps(acc[r][0], pr, v0);
                    acc[r][1] = _mm512_dpbf16_ps(acc[r][1], pr, v1);
                }
            }
            for (long r = 0; r < rows; r++) {
                const __m512 inverse = _mm512_set1_ps(1.0f / total[r]);
                _mm512_storeu_ps(out + (i0 + r) * dim + c, _mm512_mul_ps(acc[r][0], inverse));
                _mm512_storeu_ps(out + (i0 + r) * dim + c + 16, _mm512_mul_ps(acc[r][1], inverse));
            }
        }
    }
}

#endif

#ifdef INT8_KERNEL
/* acc + the sums of 4 products u8 a x s8 b per int32 lane. Not _mm512_dpbusd_epi32: gcc 12
   copies its accumulators around every call and spills two of 16 to the stack, which made
   the kernel 1.4x slower (4 x 2,048 x 64: 36 against 27 ms a call). */
static inline __m512i dpbusd(__m512i acc, __m512i a, __m512i b)
{
    __asm__("vpdpbusd %2, %1, %0" : "+v"(acc) : "v"(a), "v"(b));
    return acc;
}

/* 2^f on [-1/2, 1/2], ascending: a cubic fitted for the least relative error (8e-5), enough
   for numerators rounded to steps of 1/255. */
static const float exp2_cubic[] = {0.9999283f, 0.6932609f, 0.2426079f, 0.05517025f};

/* The int8 step of values of largest magnitude top: top / 127, or 1 where they are all 0. */
static inline float int8_step(float top)
{
    return top > 0.0f ? top / 127.0f : 1.0f;
}

static inline __m512 abs_max(__m512 top, const float *x)
{
    return _mm512_max_ps(top, _mm512_abs_ps(_mm512_loadu_ps(x)));
}

/* 16 floats / step, rounded to the nearest integer (within +-127), as int32 and as int8. */
static inline __m512i rounded(const float *x, __m512 inverse_step)
{
    return _mm512_cvtps_epi32(_mm512_mul_ps(_mm512_loadu_ps(x), inverse_step));
}

static inline __m128i narrow(__m512i x)
{
    return _mm512_cvtepi32_epi8(x);
}

static size_t int8_work(long n, long dim)
{
    const long padded = padded_keys(n, KEYS);
    return (size_t)2 * padded * dim + sizeof(float) * (padded + dim) +
           (sizeof(float) + sizeof(uint8_t)) * ROWS * padded;
}

/* One slice. kq: dim/4 x padded keys x 4, the groups of dimensions 4g..4g+3 of each key in
   int8 + 128 (vpdpbusd's unsigned operand; q's row sum times 128 is taken off the score);
   ks: each key's step; vq: padded/4 x dim x 4, the groups of keys 4j..4j+3 of each dimension
   in int8; vs: each dimension's step; s, p: the scores and the numerators (in 1/255, uint8)
   of a block of rows. */
static void int8_slice(const float *restrict q, const float *restrict k, const float *restrict v,
                       float *restrict out, long m, long n, long dim, float scale, void *work)
{
    const long padded = padded_keys(n, KEYS), groups = dim / 4;
    uint8_t *restrict kq = work;
    int8_t *restrict vq = (int8_t *)(kq + padded * dim);
    float *restrict ks = (float *)(vq + padded * dim);
    float *restrict vs = ks + padded;
    float *restrict s = vs + dim;
    uint8_t *restrict p = (uint8_t *)(s + ROWS * padded);
    for (long j = 0; j < padded; j++) {
        __m512 top = _mm512_setzero_ps();
        for (long d = 0; d < dim && j < n; d += 16)
            top = abs_max(top, k + j * dim + d);
        const float step = int8_step(_mm512_reduce_max_ps(top));
        ks[j] = j < n ? step : 0.0f;
        const __m512 inverse = _mm512_set1_ps(1.0f / step);
        for (long d = 0; d < dim; d += 16) {
            const __m128i bytes = _mm_xor_si128(
                j < n ? narrow(rounded(k + j * dim + d, inverse)) : _mm_setzero_si128(),
                _mm_set1_epi8((char)0x80)); /* + 128 */
            for (long t = 0; t < 4; t++)
                memcpy(kq + ((d / 4 + t) * padded + j) * 4, (const char *)&bytes + 4 * t, 4);
        }
    }
    for (long d = 0; d < dim; d += 16) {
        __m512 top = _mm512_setzero_ps();
        for (long j = 0; j < n; j++)
            top = abs_max(top, v + j * dim + d);
        for (long t = 0; t < 16; t++)
            vs[d + t] = int8_step(top[t]);
        const __m512 inverse = _mm512_div_ps(_mm512_set1_ps(1.0f), _mm512_loadu_ps(vs + d));
        /* 4 keys x 16 dimensions, transposed to 16 x 4 */
        for (long j = 0; j < padded; j += 4) {
            __m128i key[4];
            for (long t = 0; t < 4; t++)
                key[t] = j + t < n ? narrow(rounded(v + (j + t) * dim + d, inverse))
                                   : _mm_setzero_si128();
            const __m128i lo01 = _mm_unpacklo_epi8(key[0], key[1]);
            const __m128i lo23 = _mm_unpacklo_epi8(key[2], key[3]);
            const __m128i hi01 = _mm_unpackhi_epi8(key[0], key[1]);
            const __m128i hi23 = _mm_unpackhi_epi8(key[2], key[3]);
            __m128i *to = (__m128i *)(vq + (j / 4 * dim + d) * 4);
            _mm_storeu_si128(to, _mm_unpacklo_epi16(lo01, lo23));
            _mm_storeu_si128(to + 1, _mm_unpackhi_epi16(lo01, lo23));
            _mm_storeu_si128(to + 2, _mm_unpacklo_epi16(hi01, hi23));
            _mm_storeu_si128(to + 3, _mm_unpackhi_epi16(hi01, hi23));
        }
    }
    const float log2e = 1.4426950408889634f, log2_255 = 7.994353436858858f;
    for (long i0 = 0; i0 < m; i0 += ROWS) {
        const long rows = m - i0 < ROWS ? m - i0 : ROWS;
        int8_t qq[ROWS][MAXDIM];
        float qs[ROWS];
        __m512i correction[ROWS];
        for (long r = 0; r < ROWS; r++) {
            const float *qr = q + (i0 + r) * dim;
            __m512 top = _mm512_setzero_ps();
            for (long d = 0; d < dim && r < rows; d += 16)
                top = abs_max(top, qr + d);
            const float step = int8_step(_mm512_reduce_max_ps(top));
            qs[r] = r < rows ? step : 0.0f;
            const __m512 inverse = _mm512_set1_ps(1.0f / step);
            int sum = 0;
            for (long d = 0; d < dim; d += 16) {
                const __m512i x = r < rows ? rounded(qr + d, inverse) : _mm512_setzero_si512();
                sum += _mm512_reduce_add_epi32(x);
                _mm_storeu_si128((__m128i *)(qq[r] + d), narrow(x));
            }
            correction[r] = _mm512_set1_epi32(-128 * sum);
        }
        /* scores s = q k^T / q's step, ROWS x padded, and each row's maximum over the n keys */
        __m512 top[ROWS];
        for (long r = 0; r < ROWS; r++)
            top[r] = _mm512_set1_ps(-INFINITY);
        for (long j0 = 0; j0 < padded; j0 += KEYS) {
            __m512i acc[ROWS][2];
            for (long r = 0; r < ROWS; r++)
                acc[r][0] = acc[r][1] = correction[r];
            for (long g = 0; g < groups; g++) {
                const __m512i k0 = _mm512_loadu_si512(kq + (g * padded + j0) * 4);
                const __m512i k1 = _mm512_loadu_si512(kq + (g * padded + j0 + 16) * 4);
                for (long r = 0; r < ROWS; r++) {
                    int32_t qg;
                    memcpy(&qg, qq[r] + 4 * g, 4);
                    const __m512i qd = _mm512_set1_epi32(qg);
                    acc[r][0] = dpbusd(acc[r][0], k0, qd);
                    acc[r][1] = dpbusd(acc[r][1], k1, qd);
                }
            }
            const __mmask16 valid0 = keys_mask(n - j0), valid1 = keys_mask(n - j0 - 16);
            const __m512 step0 = _mm512_loadu_ps(ks + j0), step1 = _mm512_loadu_ps(ks + j0 + 16);
            for (long r = 0; r < ROWS; r++) {
                const __m512 s0 = _mm512_mul_ps(_mm512_cvtepi32_ps(acc[r][0]), step0);
                const __m512 s1 = _mm512_mul_ps(_mm512_cvtepi32_ps(acc[r][1]), step1);
                _mm512_storeu_ps(s + r * padded + j0, s0);
                _mm512_storeu_ps(s + r * padded + j0 + 16, s1);
                top[r] = _mm512_mask_max_ps(top[r], valid0, top[r], s0);
                top[r] = _mm512_mask_max_ps(top[r], valid1, top[r], s1);
            }
        }
        /* softmax numerators 2^((s - top) q's step scale log2 e) in 1/255, rounded (the
           padding keys get 0), and their sum; 2^x at least 2^-64, as a subnormal result
           costs a microcode assist each (7x the kernel's time in strong attention) */
        int total[ROWS];
        for (long r = 0; r < ROWS; r++) {
            const float *sr = s + r * padded;
            const float a = qs[r] * scale * log2e;
            const __m512 b = _mm512_set1_ps(log2_255 - _mm512_reduce_max_ps(top[r]) * a);
            __m512i sum = _mm512_setzero_si512();
            for (long j = 0; j < padded; j += 16) {
                const __m512 x = _mm512_fmadd_ps(_mm512_loadu_ps(sr + j), _mm512_set1_ps(a), b);
                const __m512i e =
                    _mm512_maskz_cvtps_epi32(keys_mask(n - j), exp2_ps(x, -64.0f, exp2_cubic, 3));
                sum = _mm512_add_epi32(sum, e);
                _mm_storeu_si128((__m128i *)(p + r * padded + j), narrow(e));
            }
            total[r] = _mm512_reduce_add_epi32(sum);
        }
        /* out = p v vs / total, CHUNK dimensions at a time */
        for (long c = 0; c < dim; c += CHUNK) {
            __m512i acc[ROWS][2];
            for (long r = 0; r < ROWS; r++)
                acc[r][0] = acc[r][1] = _mm512_setzero_si512();
            for (long j = 0; j < padded / 4; j++) {
                const __m512i v0 = _mm512_loadu_si512(vq + (j * dim + c) * 4);
                const __m512i v1 = _mm512_loadu_si512(vq + (j * dim + c + 16) * 4);
                for (long r = 0; r < ROWS; r++) {
                    int32_t pj;
                    memcpy(&pj, p + r * padded + 4 * j, 4);
                    const __m512i pr = _mm512_set1_epi32(pj);
                    acc[r][0] = dpbusd(acc[r][0], pr, v0);
                    acc[r][1] = dpbusd(acc[r][1], pr, v1);
                }
            }
            const __m512 step0 = _mm512_loadu_ps(vs + c), step1 = _mm512_loadu_ps(vs + c + 16);
            for (long r = 0; r < rows; r++) {
                const __m512 inverse = _mm512_set1_ps(1.0f / (float)total[r]);
                const __m512 o0 = _mm512_cvtepi32_ps(acc[r][0]), o1 = _mm512_cvtepi32_ps(acc[r][1]);
                _mm512_storeu_ps(out + (i0 + r) * dim + c,
                                 _mm512_mul_ps(o0, _mm512_mul_ps(step0, inverse)));
                _mm512_storeu_ps(out + (i0 + r) * dim + c + 16,
                                 _mm512_mul_ps(o1, _mm512_mul_ps(step1, inverse)));
            }
        }
    }
}

#endif


#ifdef FP32_KERNEL
#define ROWS8 6   /* queries per block: 6 x 2 accumulators of 8 lanes, 15 of 16 registers */
#define KEYS8 16  /* keys per block of the score product, dimensions per pass with v */

static inline float hmax8(__m256 x)
{
    __m128 m = _mm_max_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1));
    m = _mm_max_ps(m, _mm_movehl_ps(m, m));
    return _mm_cvtss_f32(_mm_max_ss(m, _mm_shuffle_ps(m, m, 1)));
}

static inline float hsum8(__m256 x)
{
    __m128 s = _mm_add_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1));
    s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    return _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps(s, s, 1)));
}

/* All-ones in the lanes of 8 keys that are among the n real ones, given n - first key. */
static inline __m256 keys_mask8(long left)
{
    const __m256i lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    const __m256i count = _mm256_set1_epi32((int)(left < 0 ? 0 : left < 8 ? left : 8));
    return _mm256_castsi256_ps(_mm256_cmpgt_epi32(count, lanes));
}

/* 2^max(x, -126): 2^round(x) (added to the exponent bits) times the polynomial of the rest. */
static inline __m256 exp2_ps8(__m256 x)
{
    x = _mm256_max_ps(x, _mm256_set1_ps(-126.0f));
    const __m256 whole = _mm256_round_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    const __m256 f = _mm256_sub_ps(x, whole);
    __m256 y = _mm256_set1_ps(exp2_sextic[6]);
    for (int i = 5; i >= 0; i--)
        y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(exp2_sextic[i]));
    const __m256i bits = _mm256_slli_epi32(_mm256_cvtps_epi32(whole), 23);
    return _mm256_castsi256_ps(_mm256_add_epi32(_mm256_castps_si256(y), bits));
}

/* Keeps two loaded vectors in registers: else gcc folds each load into every FMA that reads
   it, 12 loads for 8 FMAs where 2 loads/cycle are what the core takes (the kernel at 0.6x
   PyTorch's instead of 1.3x). */
static inline void in_registers(__m256 *a, __m256 *b)
{
    __asm__("" : "+x"(*a), "+x"(*b));
}

static size_t fp32_work(long n, long dim)
{
    const long padded = padded_keys(n, KEYS8);
    return sizeof(float) * (padded * dim + 2 * ROWS8 * padded);
}

/* One slice. kt: k in blocks of KEYS8 keys, each dim x KEYS8 (a dimension's keys side by side,
   0 past n), so that a block's loads are contiguous: with a dimension's keys all side by side
   (rows padded apart) they fell into one cache set and the kernel ran at half the speed.
   s, p: the scores and the softmax numerators of a block of rows. v is read as it is. */
static void fp32_slice(const float *restrict q, const float *restrict k, const float *restrict v,
                       float *restrict out, long m, long n, long dim, float scale, void *work)
{
    const long padded = padded_keys(n, KEYS8);
    float *restrict kt = work;
    float *restrict s = kt + padded * dim;
    float *restrict p = s + ROWS8 * padded;
    for (long j = 0; j < padded; j++)
        for (long d = 0; d < dim; d++)
            kt[(j / KEYS8 * dim + d) * KEYS8 + j % KEYS8] = j < n ? k[j * dim + d] : 0.0f;
    const float log2e = 1.4426950408889634f;
    const __m256 lowest = _mm256_set1_ps(-INFINITY);
    for (long i0 = 0; i0 < m; i0 += ROWS8) {
        const long rows = m - i0 < ROWS8 ? m - i0 : ROWS8;
        float qr[ROWS8][MAXDIM];
        for (long r = 0; r < ROWS8; r++)
            for (long d = 0; d < dim; d++)
                qr[r][d] = r < rows ? q[(i0 + r) * dim + d] : 0.0f;
        /* scores s = q k^T, ROWS8 x padded, and each row's maximum over the n keys */
        __m256 top[ROWS8];
        for (long r = 0; r < ROWS8; r++)
            top[r] = lowest;
        for (long j0 = 0; j0 < padded; j0 += KEYS8) {
            __m256 acc[ROWS8][2];
            for (long r = 0; r < ROWS8; r++)
                acc[r][0] = acc[r][1] = _mm256_setzero_ps();
            const float *block = kt + j0 * dim;
            for (long d = 0; d < dim; d++) {
                __m256 k0 = _mm256_loadu_ps(block + d * KEYS8);
                __m256 k1 = _mm256_loadu_ps(block + d * KEYS8 + 8);
                in_registers(&k0, &k1);
                for (long r = 0; r < ROWS8; r++) {
                    const __m256 qd = _mm256_broadcast_ss(&qr[r][d]);
                    acc[r][0] = _mm256_fmadd_ps(qd, k0, acc[r][0]);
                    acc[r][1] = _mm256_fmadd_ps(qd, k1, acc[r][1]);
                }
            }
            if (j0 + KEYS8 > n) { /* the padding keys do not count for the maximum */
                const __m256 valid0 = keys_mask8(n - j0), valid1 = keys_mask8(n - j0 - 8);
                for (long r = 0; r < ROWS8; r++) {
                    acc[r][0] = _mm256_blendv_ps(lowest, acc[r][0], valid0);
                    acc[r][1] = _mm256_blendv_ps(lowest, acc[r][1], valid1);
                }
            }
            for (long r = 0; r < ROWS8; r++) {
                _mm256_storeu_ps(s + r * padded + j0, acc[r][0]);
                _mm256_storeu_ps(s + r * padded + j0 + 8, acc[r][1]);
                top[r] = _mm256_max_ps(top[r], _mm256_max_ps(acc[r][0], acc[r][1]));
            }
        }
        /* softmax numerators 2^((s - top) scale log2 e), 0 for the padding keys, and sums */
        float total[ROWS8];
        for (long r = 0; r < ROWS8; r++) {
            const float *sr = s + r * padded;
            const __m256 a = _mm256_set1_ps(scale * log2e);
            const __m256 b = _mm256_set1_ps(-hmax8(top[r]) * scale * log2e);
            __m256 sum = _mm256_setzero_ps();
            for (long j = 0; j < padded; j += 8) {
                const __m256 x = _mm256_fmadd_ps(_mm256_loadu_ps(sr + j), a, b);
                __m256 e = exp2_ps8(x);
                if (j + 8 > n) /* the padding keys get 0 */
                    e = _mm256_and_ps(e, keys_mask8(n - j));
                sum = _mm256_add_ps(sum, e);
                _mm256_storeu_ps(p + r * padded + j, e);
            }
            total[r] = hsum8(sum);
        }
        /* out = p v / total, KEYS8 dimensions at a time */
        for (long c = 0; c < dim; c += KEYS8) {
            __m256 acc[ROWS8][2];
            for (long r = 0; r < ROWS8; r++)
                acc[r][0] = acc[r][1] = _mm256_setzero_ps();
            for (long j = 0; j < n; j++) {
                __m256 v0 = _mm256_loadu_ps(v + j * dim + c);
                __m256 v1 = _mm256_loadu_ps(v + j * dim + c + 8);
                in_registers(&v0, &v1);
                for (long r = 0; r < ROWS8; r++) {
                    const __m256 pr = _mm256_broadcast_ss(p + r * padded + j);
                    acc[r][0] = _mm256_fmadd_ps(pr, v0, acc[r][0]);
                    acc[r][1] = _mm256_fmadd_ps(pr, v1, acc[r][1]);
                }
            }
            float o[ROWS8][KEYS8]; /* all rows, so that acc stays in registers */
            for (long r = 0; r < ROWS8; r++) {
                const __m256 inverse = _mm256_set1_ps(1.0f / total[r]);
                _mm256_storeu_ps(o[r], _mm256_mul_ps(acc[r][0], inverse));
                _mm256_storeu_ps(o[r] + 8, _mm256_mul_ps(acc[r][1], inverse));
            }
            for (long r = 0; r < rows; r++)
                memcpy(out + (i0 + r) * dim + c, o[r], sizeof(o[r]));
        }
    }
}

#endif

typedef void slice_fn(const float *restrict q, const float *restrict k, const float *restrict v,
                      float *restrict out, long m, long n, long dim, float scale, void *work);

#ifndef BF16_KERNEL
#define bf16_slice NULL
#define bf16_work NULL
#endif
#ifndef INT8_KERNEL
#define int8_slice NULL
#define int8_work NULL
#endif
#ifndef FP32_KERNEL
#define fp32_slice NULL
#define fp32_work NULL
#endif

/* Each slice in turn, in one workspace of work(n, dim) bytes; -1 without the slice function:
   the kernel is not built for this CPU. */
static int run(slice_fn *slice, size_t (*work)(long, long), const float *q, const float *k,
               const float *v, float *out, long batch, long m, long n, long dim, float scale)
{
    if (!slice)
        return -1;
    if (batch <= 0 || m <= 0)
        return 0;
    if (n <= 0)
        return -3;
    if ((dim != 32 && dim != 64) || n > MAXKEYS)
        return -4;
    const size_t bytes = work(n, dim);
    void *buffer = aligned_alloc(64, (bytes + 63) / 64 * 64);
    if (!buffer)
        return -2;
    for (long b = 0; b < batch; b++)
        slice(q + b * m * dim, k + b * n * dim, v + b * n * dim, out + b * m * dim, m, n, dim,
              scale, buffer);
    free(buffer);
    return 0;
}

int mambaglue_attention_bf16(const float *q, const float *k, const float *v, float *out,
                             long batch, long m, long n, long dim, float scale)
{
    return run(bf16_slice, bf16_work, q, k, v, out, batch, m, n, dim, scale);
}

int mambaglue_attention_int8(const float *q, const float *k, const float *v, float *out,
                             long batch, long m, long n, long dim, float scale)
{
    return run(int8_slice, int8_work, q, k, v, out, batch, m, n, dim, scale);
}

int mambaglue_attention_fp32(const float *q, const float *k, const float *v, float *out,
                             long batch, long m, long n, long dim, float scale)
{
    return run(fp32_slice, fp32_work, q, k, v, out, batch, m, n, dim, scale);
}
