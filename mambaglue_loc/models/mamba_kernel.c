/* The Mamba branch after its input projection, as fused loops, for CPU inference.

   Why it exists: in PyTorch the branch is some thirty small ops (the depthwise convolution,
   SiLU, two small projections, softplus, the scan's own), each a pass over memory with its own
   dispatch; at 1,024 keypoints they cost more than the scan itself. Here every input is read
   once and the scan's state stays in L1. native.py compiles this file at run time with
   -O3 -ffast-math -march=native. The loops are written in GCC's vector extensions, one
   register of the target wide (16 floats with AVX-512, 8 with AVX2, 4 otherwise), so that they
   vectorise on any CPU: vectors wider than the registers made the compiler spill the scan's
   states, 8x the time on AVX2 (docs/latency.md). Plain C, no torch or Python headers: called
   via ctypes.

   Rows are tokens. The input u0 holds `segments` independent sequences: sequence s is rows
   [start[s], start[s] + length[s]); rows past a sequence's length up to the next start are
   padding, written as zeros. For every sequence, with t its local token index:
       u_t       = SiLU(conv_b + sum_i conv_w[i] * u0_{t + i - K/2})  (zero outside the sequence)
       [r|B|C]_t = x_w u_t                                            (r: R values, B, C: n)
       delta_t   = softplus(dt_b + dt_w r_t)
       h_t[k, j] = 2^(delta_t[j] A2[k, j]) h_{t-1}[k, j] + delta_t[j] u_t[j] B_t[k]  (h_{-1} = 0)
       y_t[j]    = sum_k C_t[k] h_t[k, j] + D[j] u_t[j]
   with A2 = A^T log2(e), so that 2^(delta A2) = exp(delta A). The output row is [y_t | u_t]
   (2d floats), the order the update MLP's folded first linear reads; rows `stride` floats
   apart, so that they can be the last columns of that linear's input, written in place.

   Shapes, all float32: u0 (rows, d); conv_w (K, d) (tap-major); conv_b, dt_b, D (d); x_w
   (d, R + 2n) and dt_w (R, d) (both transposed); A2 (n, d); out (rows, stride >= 2d); work
   (rows, d + 2n) of scratch. Returns 0, or -1 for sizes it does not take (d not a multiple of
   16, R + 2n > 32, n > 16): the caller then uses PyTorch. `mambaglue_mamba_lanes()` says how
   many floats a vector of this build holds. */
#include <math.h>
#include <string.h>

#if defined(__AVX512F__)
#define LANES 16 /* floats per vector: one register */
#elif defined(__AVX__)
#define LANES 8
#else
#define LANES 4
#endif
#define PROJ 32 /* the projections [r | B | C] of a row: R + 2n <= PROJ */
#define PROJ_VECTORS (PROJ / LANES)
#define STATES 16

typedef float vf __attribute__((vector_size(4 * LANES)));
typedef float vf_unaligned __attribute__((vector_size(4 * LANES), aligned(4)));
typedef int vi __attribute__((vector_size(4 * LANES)));

static inline vf load(const float *p) { return *(const vf_unaligned *)p; }
static inline void store(float *p, vf v) { *(vf_unaligned *)p = v; }
static inline vf splat(float x) { return (vf){0} + x; }
static inline vf select(vi mask, vf a, vf b) { return (vf)((mask & (vi)a) | (~mask & (vi)b)); }

/* 2^x for x <= 126, clamped below at -126: 2^floor(x) from the exponent bits times a degree-6
   polynomial of the fraction (a least-squares fit of 2^f on [0, 1), ~1e-7 relative in float).
   The scan's and softplus's arguments are never positive: they skip exp2v's upper clamp. */
static inline vf exp2_below(vf x)
{
    x = select(x < -126.0f, splat(-126.0f), x);
    const vf biased = x + 127.0f; /* in [1, 253]: truncation is floor */
    const vi whole = __builtin_convertvector(biased, vi);
    const vf f = biased - __builtin_convertvector(whole, vf);
    vf p = 2.161291459e-4f * f + 1.246784650e-3f;
    p = p * f + 9.675451570e-3f;
    p = p * f + 5.548528061e-2f;
    p = p * f + 2.402293056e-1f;
    p = p * f + 6.931470444e-1f;
    p = p * f + 1.0f;
    return p * (vf)(whole << 23);
}

/* 2^x, x clamped to [-126, 126]. */
static inline vf exp2v(vf x) { return exp2_below(select(x > 126.0f, splat(126.0f), x)); }

/* log(1 + e^x) = max(x, 0) + log1p(e^-|x|), log1p(z) = 2 atanh(z / (2 + z)) by its series to
   the 11th power (z in (0, 1]: absolute error < 2e-7). Above 20 it is x to float precision,
   as PyTorch's softplus makes it. */
static inline vf softplus(vf x)
{
    const vf magnitude = (vf)((vi)x & 0x7fffffff);
    const vf z = exp2_below(magnitude * (float)-M_LOG2E), s = z / (2.0f + z), s2 = s * s;
    vf series = s2 * (1.0f / 11.0f) + 1.0f / 9.0f;
    series = series * s2 + 1.0f / 7.0f;
    series = series * s2 + 1.0f / 5.0f;
    series = series * s2 + 1.0f / 3.0f;
    series = series * s2 + 1.0f;
    return select(x > 0.0f, x, splat(0.0f)) + 2.0f * s * series;
}

/* u (into out's right half), B, C and delta (into work) of one sequence's rows. */
static void project(const float *u0, const float *conv_w, const float *conv_b, const float *x_w,
                    const float *dt_w, const float *dt_b, float *out, long stride, float *work,
                    long length, long d, long n, long R, long K)
{
    const long nproj = R + 2 * n;
    float padded_x_w[d][PROJ]; /* x_w^T with zero columns up to PROJ: two vectors a row */
    for (long j = 0; j < d; j++)
        for (long q = 0; q < PROJ; q++)
            padded_x_w[j][q] = q < nproj ? x_w[j * nproj + q] : 0.0f;
    for (long t = 0; t < length; t++) {
        float *u = out + t * stride + d, *delta = work + t * (d + 2 * n);
        vf acc[PROJ_VECTORS] = {0};
        for (long j0 = 0; j0 < d; j0 += LANES) {
            vf a = load(conv_b + j0);
            for (long i = 0; i < K; i++) {
                const long tt = t + i - K / 2;
                if (tt >= 0 && tt < length)
                    a += load(conv_w + i * d + j0) * load(u0 + tt * d + j0);
            }
            store(u + j0, a / (1.0f + exp2v(a * (float)-M_LOG2E))); /* SiLU */
        }
        /* u's values read back from memory: a broadcast load each, not a lane shuffle */
        for (long j = 0; j < d; j++)
            for (long q = 0; q < PROJ_VECTORS; q++)
                acc[q] += load(padded_x_w[j] + q * LANES) * u[j];
        float proj[PROJ];
        for (long q = 0; q < PROJ_VECTORS; q++)
            store(proj + q * LANES, acc[q]);
        memcpy(delta + d, proj + R, sizeof(float) * 2 * n); /* B, C */
        for (long j0 = 0; j0 < d; j0 += LANES) {
            vf a = load(dt_b + j0);
            for (long q = 0; q < R; q++)
                a += load(dt_w + q * d + j0) * proj[q];
            store(delta + j0, softplus(a));
        }
    }
}

/* y (into out's left half) of channels [j0, j0 + LANES) of one sequence. */
static void scan(const float *A2, const float *D, float *out, long stride, const float *work,
                 long length, long d, long n, long j0)
{
    vf h[STATES] = {0}; /* in registers; A2 is read from L1 each step, which leaves room */
    const vf Dj = load(D + j0);
    for (long t = 0; t < length; t++) {
        const float *delta_t = work + t * (d + 2 * n), *B = delta_t + d, *C = B + n;
        float *y = out + t * stride + j0;
        const vf delta = load(delta_t + j0), u = load(y + d), du = delta * u;
        vf acc = Dj * u;
        for (long k = 0; k < n; k++) {
            h[k] = exp2_below(delta * load(A2 + k * d + j0)) * h[k] + du * B[k];
            acc += C[k] * h[k];
        }
        store(y, acc);
    }
}

/* The arguments of one call, shared by the threads that split its sequences. */
struct branch {
    const float *u0, *conv_w, *conv_b, *x_w, *dt_w, *dt_b, *A2, *D;
    const long *start, *length;
    float *out, *work;
    long stride, rows, segments, d, n, R, K, threads;
    int (*thread_num)(void);
};

static void run_segment(const struct branch *b, long s)
{
    const long d = b->d, n = b->n, start = b->start[s], length = b->length[s];
    const long end = s + 1 < b->segments ? b->start[s + 1] : b->rows, used = start + length;
    float *out = b->out + start * b->stride, *work = b->work + start * (d + 2 * n);
    for (long row = used; row < end; row++) /* padding */
        memset(b->out + row * b->stride, 0, sizeof(float) * 2 * d);
    project(b->u0 + start * d, b->conv_w, b->conv_b, b->x_w, b->dt_w, b->dt_b, out, b->stride,
            work, length, d, n, b->R, b->K);
    for (long j0 = 0; j0 < d; j0 += LANES)
        scan(b->A2, b->D, out, b->stride, work, length, d, n, j0);
}

/* One OpenMP thread's share: every threads-th sequence. */
static void run_share(void *data)
{
    const struct branch *b = data;
    for (long s = b->thread_num(); s < b->segments; s += b->threads)
        run_segment(b, s);
}

/* `parallel` and `thread_num`: GOMP_parallel and omp_get_thread_num of the OpenMP runtime
   PyTorch runs on (native.py finds them), so that the sequences are split over PyTorch's own
   threads, which are spinning, waiting for work, right after the input projection; a thread of
   our own would compete with them for the cores. NULL, or threads < 2: one thread. */
int mambaglue_mamba_branch(const float *u0, const float *conv_w, const float *conv_b,
                           const float *x_w, const float *dt_w, const float *dt_b,
                           const float *A2, const float *D, const long *start,
                           const long *length, float *out, long stride, float *work,
                           long rows, long segments, long d, long n, long R, long K,
                           void (*parallel)(void (*)(void *), void *, unsigned, unsigned),
                           int (*thread_num)(void), long threads)
{
    if (d % LANES || R + 2 * n > PROJ || n > STATES || stride < 2 * d)
        return -1;
    threads = threads < segments ? threads : segments;
    struct branch b = {u0,   conv_w, conv_b, x_w,      dt_w, dt_b, A2, D,       start,
                       length, out,  work,   stride, rows, segments, d, n, R, K, threads,
                       thread_num};
    if (parallel == NULL || thread_num == NULL || threads < 2) {
        for (long s = 0; s < segments; s++)
            run_segment(&b, s);
    } else {
        parallel(run_share, &b, (unsigned)threads, 0);
    }
    return 0;
}

long mambaglue_mamba_lanes(void) { return LANES; }
