/* The row and column maxima of the match assignment, for CPU inference (MatchAssignment.match).

   Why it exists: the matches need only, for each row i and each column j of the similarity s
   (M x N), the maximum and its index of
       w[i, j] = log_softmax_j(s)[i, j] + log_softmax_i(s)[i, j] + c1[j]   (rows), and
       w[i, j] + c0[i]                                                   (columns),
   c0, c1 the log-sigmoid matchabilities. PyTorch builds both log-softmaxes as M x N matrices,
   one of them along the strided axis, then sweeps w twice more: 54 ms at 2,048 x 2,048 on one
   thread of an AMD EPYC, about a tenth of a pair's time as match_features runs it. Since
       w[i, j] = (s[i, j] - lse_r[i]) + (s[i, j] - lse_c[j]) + c1[j]  (lse: log-sum-exp),
   three sweeps of s suffice: the maxima of each row and column, the sums of exp(s - max) of
   each (two exps an element), then w and its maxima along rows, and of w + c0 along columns.
   The same values as PyTorch's up to float rounding; ties keep the first index, as torch.max
   does. native.py compiles this file with -O3 -ffast-math
   -march=native (gcc vectorises expf through glibc's libmvec).

   s: (batch, M, N) contiguous float32; c0: (batch, M); c1: (batch, N); out: values0, indices0
   (batch, M), values1, indices1 (batch, N); work: 2 M + 4 N floats. Returns 0. */
#include <math.h>

static void slice(const float *restrict s, const float *restrict c0, const float *restrict c1,
                  float *restrict values0, long *restrict indices0, float *restrict values1,
                  long *restrict indices1, long m, long n, float *restrict work)
{
    float *restrict row_max = work, *restrict row_sum = work + m;
    float *restrict col_max = work + 2 * m, *restrict col_sum = col_max + n;
    float *restrict own_row = col_sum + n, *restrict own_col = own_row + n;
    for (long j = 0; j < n; j++) {
        col_max[j] = -INFINITY;
        col_sum[j] = 0.0f;
    }
    for (long i = 0; i < m; i++) {
        const float *restrict si = s + i * n;
        float top = -INFINITY;
        for (long j = 0; j < n; j++) {
            top = fmaxf(top, si[j]);
            col_max[j] = fmaxf(col_max[j], si[j]);
        }
        row_max[i] = top;
    }
    for (long i = 0; i < m; i++) {
        const float *restrict si = s + i * n;
        const float top = row_max[i];
        float sum = 0.0f;
        for (long j = 0; j < n; j++) {
            sum += expf(si[j] - top);
            col_sum[j] += expf(si[j] - col_max[j]);
        }
        row_sum[i] = sum;
    }
    /* the sums' logs: lse = max + log(sum), kept apart */
    for (long i = 0; i < m; i++)
        row_sum[i] = logf(row_sum[i]);
    for (long j = 0; j < n; j++) {
        col_sum[j] = logf(col_sum[j]);
        values1[j] = -INFINITY;
        indices1[j] = 0;
    }
    /* w = ((s - max_r) - log sum_r) + ((s - max_c) - log sum_c) + c1. s can be 1e6 in a sharp
       model, where one float step is 0.06: the differences s - max (exact) go through memory
       first, so that -ffast-math cannot reassociate w into 2 s - lse_r - lse_c (5% off). */
    for (long i = 0; i < m; i++) {
        const float *restrict si = s + i * n;
        const float top = row_max[i], log_sum = row_sum[i], own = c0[i];
        for (long j = 0; j < n; j++) {
            own_row[j] = si[j] - top;
            own_col[j] = si[j] - col_max[j];
        }
        float best = -INFINITY;
        long at = 0;
        for (long j = 0; j < n; j++) {
            const float w = (own_row[j] - log_sum) + (own_col[j] - col_sum[j]) + c1[j];
            if (w > best) {
                best = w;
                at = j;
            }
            if (w + own > values1[j]) {
                values1[j] = w + own;
                indices1[j] = i;
            }
        }
        values0[i] = best;
        indices0[i] = at;
    }
}

int mambaglue_assignment_maxima(const float *s, const float *c0, const float *c1, float *values0,
                                long *indices0, float *values1, long *indices1, long batch, long m,
                                long n, float *work)
{
    for (long b = 0; b < batch; b++)
        slice(s + b * m * n, c0 + b * m, c1 + b * n, values0 + b * m, indices0 + b * m,
              values1 + b * n, indices1 + b * n, m, n, work);
    return 0;
}
