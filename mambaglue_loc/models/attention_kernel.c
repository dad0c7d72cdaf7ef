/* Softmax attention with bf16 dot products, for CPU inference on CPUs with AVX-512-BF16.

   Why it exists: at 2,048 keypoints the fused fp32 attention kernel of PyTorch is most of a
   pair's time, and on these CPUs a bf16 dot product (vdpbf16ps: two products per fp32 lane)
   does twice the work of an fp32 FMA, and PyTorch's fused kernel ran no faster in bf16 than in
   fp32 here (docs/latency.md). Here q, k and v are rounded to bf16 (to nearest even), the
   scores and the softmax are fp32, and the probabilities are rounded to bf16 for the product
   with v, accumulated in fp32.
   native.py compiles this file with -O3 -ffast-math -march=native; without AVX-512-BF16 the
   function returns -1 and the caller uses PyTorch's kernel.

   out[b, i] = sum_j softmax_j(scale q[b, i] . k[b, j]) v[b, j], one (batch x head) slice b at
   a time. Shapes, contiguous float32: q, out: (batch, M, 32); k, v: (batch, N, 32); head
   dimension 32 only. Returns 0, or -1 (not built for this CPU), -2 (out of memory) or -3 (no
   keys: the softmax is undefined). */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define DIM 32      /* head dimension */
#define PAIRS 16    /* bf16 pairs in a row of DIM */
#define ROWS 8      /* queries per block: 8 x 2 accumulators */
#define KEYS 32     /* keys per block of the score product: 2 vectors of 16 */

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

#if defined(__AVX512BF16__) && defined(__AVX512F__)
#include <immintrin.h>

static void *aligned(size_t bytes)
{
    return aligned_alloc(64, (bytes + 63) / 64 * 64);
}

/* The lanes of a vector of 16 keys that are among the n real ones, given n - first key. */
static inline __mmask16 keys_mask(long left)
{
    return left >= 16 ? (__mmask16)0xffff : left <= 0 ? (__mmask16)0 : (__mmask16)((1u << left) - 1);
}

/* 2^x for x <= 0: 2^round(x) times a degree-6 polynomial of the rest (Cephes' exp2f
   coefficients, relative error about 2e-7), 0 below 2^-127. */
static inline __m512 exp2_ps(__m512 x)
{
    x = _mm512_max_ps(x, _mm512_set1_ps(-127.0f));
    const __m512 whole = _mm512_roundscale_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    const __m512 f = _mm512_sub_ps(x, whole);
    __m512 y = _mm512_set1_ps(1.535336188319500e-4f);
    y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(1.339887440266574e-3f));
    y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(9.618437357674640e-3f));
    y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(5.550332471162809e-2f));
    y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(2.402264791363012e-1f));
    y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(6.931472028550421e-1f));
    y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(1.0f));
    return _mm512_scalef_ps(y, whole);
}

/* One slice. kp: PAIRS x padded keys, the pairs of dimensions (2p, 2p + 1) of each key;
   vp: padded/2 x DIM, the pairs of keys (2j, 2j + 1) of each dimension. */
static void slice(const float *restrict q, const float *restrict k, const float *restrict v,
                  float *restrict out, long m, long n, float scale, uint32_t *restrict kp,
                  uint32_t *restrict vp, float *restrict s, uint16_t *restrict p)
{
    const long padded = (n + KEYS - 1) / KEYS * KEYS;
    for (long j = 0; j < padded; j++)
        for (long d = 0; d < PAIRS; d++)
            kp[d * padded + j] = j < n ? pair(k[j * DIM + 2 * d], k[j * DIM + 2 * d + 1]) : 0;
    for (long j = 0; j < padded / 2; j++)
        for (long d = 0; d < DIM; d++) {
            const float lo = 2 * j < n ? v[2 * j * DIM + d] : 0.0f;
            const float hi = 2 * j + 1 < n ? v[(2 * j + 1) * DIM + d] : 0.0f;
            vp[j * DIM + d] = pair(lo, hi);
        }
    const float log2e = 1.4426950408889634f;
    for (long i0 = 0; i0 < m; i0 += ROWS) {
        const long rows = m - i0 < ROWS ? m - i0 : ROWS;
        uint32_t qp[ROWS][PAIRS];
        for (long r = 0; r < ROWS; r++)
            for (long d = 0; d < PAIRS; d++)
                qp[r][d] = r < rows ? pair(q[(i0 + r) * DIM + 2 * d], q[(i0 + r) * DIM + 2 * d + 1])
                                    : 0;
        /* scores s = q k^T, ROWS x padded, and each row's maximum over the n keys */
        __m512 top[ROWS];
        for (long r = 0; r < ROWS; r++)
            top[r] = _mm512_set1_ps(-INFINITY);
        for (long j0 = 0; j0 < padded; j0 += KEYS) {
            __m512 acc[ROWS][2];
            for (long r = 0; r < ROWS; r++)
                acc[r][0] = acc[r][1] = _mm512_setzero_ps();
            for (long d = 0; d < PAIRS; d++) {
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
                const __m512 e = _mm512_maskz_mov_ps(keys_mask(n - j), exp2_ps(x));
                sum = _mm512_add_ps(sum, e);
                _mm256_storeu_si256((__m256i *)(p + r * padded + j), (__m256i)_mm512_cvtneps_pbh(e));
            }
            total[r] = _mm512_reduce_add_ps(sum);
        }
        /* out = p v / total */
        __m512 acc[ROWS][2];
        for (long r = 0; r < ROWS; r++)
            acc[r][0] = acc[r][1] = _mm512_setzero_ps();
        for (long j = 0; j < padded / 2; j++) {
            const __m512bh v0 = (__m512bh)_mm512_loadu_si512(vp + j * DIM);
            const __m512bh v1 = (__m512bh)_mm512_loadu_si512(vp + j * DIM + 16);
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
            _mm512_storeu_ps(out + (i0 + r) * DIM, _mm512_mul_ps(acc[r][0], inverse));
            _mm512_storeu_ps(out + (i0 + r) * DIM + 16, _mm512_mul_ps(acc[r][1], inverse));
        }
    }
}

int mambaglue_attention_bf16(const float *q, const float *k, const float *v, float *out,
                             long batch, long m, long n, float scale)
{
    if (batch <= 0 || m <= 0)
        return 0;
    if (n <= 0)
        return -3;
    const long padded = (n + KEYS - 1) / KEYS * KEYS;
    uint32_t *kp = aligned(sizeof(uint32_t) * PAIRS * padded);
    uint32_t *vp = aligned(sizeof(uint32_t) * padded / 2 * DIM);
    float *s = aligned(sizeof(float) * ROWS * padded);
    uint16_t *p = aligned(sizeof(uint16_t) * ROWS * padded);
    int status = 0;
    if (!kp || !vp || !s || !p)
        status = -2;
    for (long b = 0; b < batch && status == 0; b++)
        slice(q + b * m * DIM, k + b * n * DIM, v + b * n * DIM, out + b * m * DIM, m, n, scale,
              kp, vp, s, p);
    free(kp);
    free(vp);
    free(s);
    free(p);
    return status;
}

#else
int mambaglue_attention_bf16(const float *q, const float *k, const float *v, float *out,
                             long batch, long m, long n, float scale)
{
    (void)q, (void)k, (void)v, (void)out, (void)batch, (void)m, (void)n, (void)scale;
    return -1;
}
#endif
