/* Mamba's selective scan (S6) as one fused loop, for CPU inference.

   Why it exists: scan.py's PyTorch inference path (`_chunked_scan`) is some 40 whole-tensor
   ops, each a pass over the (L, n, d) state in memory. Here the state h (n x d floats) stays in
   L1 and every input is read once. native.py compiles this file at run time with
   -O3 -ffast-math -march=native, so gcc vectorises the loops over the channels d, exp2f
   included (through glibc's libmvec). Plain C, no torch or Python headers: called via ctypes.

   For every batch element, sequentially over the tokens t (h_{-1} = 0):
       h_t[k, j] = 2^(delta_t[j] A2[k, j]) h_{t-1}[k, j] + delta_t[j] u_t[j] B_t[k]
       y_t[j]    = sum_k C_t[k] h_t[k, j] + D[j] u_t[j]
   where A2 = A^T log2(e), so that 2^(delta A2) = exp(delta A).
   Shapes, all contiguous float32: u, delta, y: (batch, L, d); B, C: (batch, L, n);
   A2: (n, d); D: (d); h: n * d floats of scratch. Any d and n. */
#include <math.h>
#include <string.h>

void mambaglue_selective_scan(const float *restrict u, const float *restrict delta,
                              const float *restrict A2, const float *restrict B,
                              const float *restrict C, const float *restrict D,
                              float *restrict y, float *restrict h, long batch, long length,
                              long d, long n)
{
    for (long b = 0; b < batch; b++) {
        memset(h, 0, sizeof(float) * n * d);
        for (long t = 0; t < length; t++) {
            const long row = b * length + t;
            const float *ut = u + row * d, *dt = delta + row * d;
            const float *Bt = B + row * n, *Ct = C + row * n;
            float *yt = y + row * d;
            for (long j = 0; j < d; j++)
                yt[j] = D[j] * ut[j];
            for (long k = 0; k < n; k++) {
                const float *ak = A2 + k * d;
                float *hk = h + k * d;
                for (long j = 0; j < d; j++) {
                    hk[j] = exp2f(dt[j] * ak[j]) * hk[j] + dt[j] * ut[j] * Bt[k];
                    yt[j] += Ct[k] * hk[j];
                }
            }
        }
    }
}
