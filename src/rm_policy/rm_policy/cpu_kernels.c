/* CPU kernels of the agents' perception stack where PyTorch's general ones are slow at its small sizes:
 *
 * 1. Single-head softmax attention for small head dimensions: out_i = sum_j softmax_j(q_i . k_j) v_j.
 *    The relational blocks attend over N = H*W positions with d = C/2 channels (N = 441, d = 4 in the agent
 *    stacks). A general flash kernel tiles over d, which at d = 4 leaves its matrix units idle; here every inner
 *    loop runs over the N positions instead, with k and v stored transposed (d, N), so the loops are contiguous
 *    and vectorise. The (N, N) map is never stored: the forward keeps each row's log-sum-exp and the backward
 *    recomputes the probabilities from it (as flash attention does). float32; the logits are not scaled (the
 *    paper's block has no 1/sqrt(d)). For d = 4 on a CPU with AVX-512, or else AVX2 and FMA, the loops are
 *    written with its intrinsics (a base-2 exponential, rows padded to whole vectors): with AVX-512 1.7x faster
 *    forward and 2.1x backward than the compiler-vectorised loops, with AVX2 1.33x forward; the AVX2 backward,
 *    whose 16 registers cannot hold two rows' constants and sums, goes by blocks of rows through small matrix
 *    products instead (1.25x faster than the two-row form). Other CPUs run the loops.
 * 2. Max-pooling over the channels of a channels_last tensor (the channel half of the paper's MaxPool3D): every
 *    pixel's C channels are contiguous, and PyTorch's pooling spends its time on the many 16-wide rows. float32
 *    or bfloat16, the first maximum of a window wins (as in PyTorch's max-pooling), NaN propagates.
 * 3. The whole MaxPool3D (spatial window, then channel window) in one pass over a channels_last tensor, float32 or
 *    bfloat16, with max_pool3d's winners; 16 channels (the agents' first pool) in registers, in vectors of the
 *    CPU's width (one AVX-512 register or two AVX2 ones per position).
 * 4. The weight and bias gradients of a convolution of uint8 pixels followed by that pool (the agents' 7x7 stem),
 *    straight from the pool's output gradient and winners: the convolution's output gradient, zero but at one
 *    position in 8, is never formed.
 * 5. The pre-activation bottleneck residual block (1x1, 3x3, 1x1 convolutions, each after a ReLU, plus the skip),
 *    forward and backward, float32 channels_last: one sample at a time through all seven operators while it is in
 *    the cache, with the agents' channel counts (8 and 4) in vectors (with AVX2, two pixels per register where a
 *    pixel has 4 channels).
 * 6. The input gradient of the reward network's first convolution (4x4, stride 2, 4 input channels), which its
 *    gradient penalty needs: each output-gradient pixel's products added to the input patch it came from.
 *
 * The samples (rows) are split over `threads` OpenMP threads: the library is linked against the OpenMP runtime
 * PyTorch has loaded (libgomp.so.1), so both share one thread pool; one sample's gradient sums stay on one thread
 * (no atomics). Built by rm_policy.cpu_kernels (cc -O3 -march=native -fopenmp -shared -fPIC), called through
 * ctypes.
 */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* exp(x) for x <= 0 (every logit here has its row maximum or log-sum-exp subtracted), vectorisable:
 * x = n ln2 + r, |r| <= ln2 / 2, exp(r) by a degree-6 Taylor polynomial (relative error < 2e-7), 2^n from the
 * exponent bits. Below -87 it returns exp(-87) (1.6e-38), which is 0 beside the row's largest term (1). */
static inline float exp_nonpositive(float x) {
  x = x < -87.0f ? -87.0f : x;
  const float n = floorf(x * 1.44269504088896341f + 0.5f);
  const float r = (x - n * 0.693359375f) - n * -2.12194440e-4f;
  float p = 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  const int32_t bits = ((int32_t)n + 127) << 23;
  float scale;
  memcpy(&scale, &bits, sizeof(scale));
  return p * scale;
}

/* The rows of k^T, v^T and their gradients are NP >= N floats apart (the caller pads them to a multiple of 16,
 * with zeros, for the AVX-512 path below). */

/* q (B, N, D), kt = k^T (B, D, NP), vt = v^T (B, D, NP) -> out (B, N, D), lse (B, N) for sample b; s: N floats. */
static void forward_sample(const float *q, const float *kt, const float *vt, float *out, float *lse, float *s,
                           int64_t b, int64_t N, int64_t NP, int64_t D) {
  const float *kb = kt + b * D * NP, *vb = vt + b * D * NP;
  for (int64_t i = 0; i < N; ++i) {
    const float *qi = q + (b * N + i) * D;
    for (int64_t j = 0; j < N; ++j) s[j] = 0.0f;
    for (int64_t c = 0; c < D; ++c) {
      const float qc = qi[c], *kc = kb + c * NP;
      for (int64_t j = 0; j < N; ++j) s[j] += qc * kc[j];
    }
    float m = s[0];
#pragma omp simd reduction(max : m)
    for (int64_t j = 1; j < N; ++j) m = s[j] > m ? s[j] : m;
    for (int64_t j = 0; j < N; ++j) s[j] = exp_nonpositive(s[j] - m);
    float l = 0.0f;
#pragma omp simd reduction(+ : l)
    for (int64_t j = 0; j < N; ++j) l += s[j];
    const float inv = 1.0f / l;
    float *oi = out + (b * N + i) * D;
    for (int64_t c = 0; c < D; ++c) {
      const float *vc = vb + c * NP;
      float acc = 0.0f;
      for (int64_t j = 0; j < N; ++j) acc += s[j] * vc[j];
      oi[c] = acc * inv;
    }
    lse[b * N + i] = m + logf(l);
  }
}

/* The gradients of the forward for sample b: dq (B, N, D), dkt = dk^T (B, D, NP) and dvt = dv^T (B, D, NP), which
 * it overwrites, from dout (B, N, D) and the forward's out and lse; p and ds: N floats each. */
static void backward_sample(const float *dout, const float *q, const float *kt, const float *vt, const float *out,
                            const float *lse, float *dq, float *dkt, float *dvt, float *p, float *ds, int64_t b,
                            int64_t N, int64_t NP, int64_t D) {
  const float *kb = kt + b * D * NP, *vb = vt + b * D * NP;
  float *dkb = dkt + b * D * NP, *dvb = dvt + b * D * NP;
  memset(dkb, 0, sizeof(float) * D * NP);
  memset(dvb, 0, sizeof(float) * D * NP);
  for (int64_t i = 0; i < N; ++i) {
    const float *qi = q + (b * N + i) * D, *doi = dout + (b * N + i) * D, *oi = out + (b * N + i) * D;
    float delta = 0.0f; /* sum_c dout_ic out_ic = sum_j p_ij dP_ij */
    for (int64_t c = 0; c < D; ++c) delta += doi[c] * oi[c];
    const float li = lse[b * N + i];
    for (int64_t j = 0; j < N; ++j) p[j] = 0.0f, ds[j] = 0.0f;
    for (int64_t c = 0; c < D; ++c) {
      const float qc = qi[c], dc = doi[c], *kc = kb + c * NP, *vc = vb + c * NP;
      for (int64_t j = 0; j < N; ++j) {
        p[j] += qc * kc[j];  /* logits q_i . k_j */
        ds[j] += dc * vc[j]; /* dP_ij = dout_i . v_j */
      }
    }
    for (int64_t j = 0; j < N; ++j) {
      const float pj = exp_nonpositive(p[j] - li);
      p[j] = pj;
      ds[j] = pj * (ds[j] - delta); /* d logits_ij */
    }
    float *dqi = dq + (b * N + i) * D;
    for (int64_t c = 0; c < D; ++c) {
      const float qc = qi[c], dc = doi[c], *kc = kb + c * NP;
      float *dkc = dkb + c * NP, *dvc = dvb + c * NP;
      float acc = 0.0f;
      for (int64_t j = 0; j < N; ++j) {
        acc += ds[j] * kc[j];
        dkc[j] += ds[j] * qc;
        dvc[j] += p[j] * dc;
      }
      dqi[c] = acc;
    }
  }
}

/* forward_sample for D = 4, each pass over the positions fused across the 4 channels and shared by two query
 * rows: the logits and their maxima in one pass, the exponentials, their sums and the output sums in a second;
 * s: 2N floats. */
/* The D = 4 kernels' rows of sample b: k^T and v^T (k0..k3, v0..v3), and their gradients (dk0..dk3, dv0..dv3) */
#define KV_ROWS4                                                                                                \
  const float *k0 = kt + b * 4 * NP, *k1 = k0 + NP, *k2 = k1 + NP, *k3 = k2 + NP;                               \
  const float *v0 = vt + b * 4 * NP, *v1 = v0 + NP, *v2 = v1 + NP, *v3 = v2 + NP
#define DKV_ROWS4                                                                                               \
  float *dk0 = dkt + b * 4 * NP, *dk1 = dk0 + NP, *dk2 = dk1 + NP, *dk3 = dk2 + NP;                             \
  float *dv0 = dvt + b * 4 * NP, *dv1 = dv0 + NP, *dv2 = dv1 + NP, *dv3 = dv2 + NP;                             \
  memset(dk0, 0, sizeof(float) * 4 * NP);                                                                       \
  memset(dv0, 0, sizeof(float) * 4 * NP)

static void forward4_sample(const float *q, const float *kt, const float *vt, float *out, float *lse, float *s,
                            int64_t b, int64_t N, int64_t NP) {
  KV_ROWS4;
  float *sA = s, *sB = s + NP;
  for (int64_t i = 0; i < N; i += 2) {
    const int pair = i + 1 < N; /* the last row of an odd N goes alone (row B repeats it, unused) */
    const float *qA = q + (b * N + i) * 4, *qB = pair ? qA + 4 : qA;
    const float a0 = qA[0], a1 = qA[1], a2 = qA[2], a3 = qA[3];
    const float b0 = qB[0], b1 = qB[1], b2 = qB[2], b3 = qB[3];
    float mA = -INFINITY, mB = -INFINITY;
#pragma omp simd reduction(max : mA, mB)
    for (int64_t j = 0; j < N; ++j) {
      const float xA = a0 * k0[j] + a1 * k1[j] + a2 * k2[j] + a3 * k3[j];
      const float xB = b0 * k0[j] + b1 * k1[j] + b2 * k2[j] + b3 * k3[j];
      sA[j] = xA;
      sB[j] = xB;
      mA = xA > mA ? xA : mA;
      mB = xB > mB ? xB : mB;
    }
    float lA = 0.0f, oA0 = 0.0f, oA1 = 0.0f, oA2 = 0.0f, oA3 = 0.0f;
    float lB = 0.0f, oB0 = 0.0f, oB1 = 0.0f, oB2 = 0.0f, oB3 = 0.0f;
#pragma omp simd reduction(+ : lA, oA0, oA1, oA2, oA3, lB, oB0, oB1, oB2, oB3)
    for (int64_t j = 0; j < N; ++j) {
      const float eA = exp_nonpositive(sA[j] - mA), eB = exp_nonpositive(sB[j] - mB);
      lA += eA;
      lB += eB;
      oA0 += eA * v0[j];
      oA1 += eA * v1[j];
      oA2 += eA * v2[j];
      oA3 += eA * v3[j];
      oB0 += eB * v0[j];
      oB1 += eB * v1[j];
      oB2 += eB * v2[j];
      oB3 += eB * v3[j];
    }
    float *oi = out + (b * N + i) * 4;
    const float invA = 1.0f / lA;
    oi[0] = oA0 * invA, oi[1] = oA1 * invA, oi[2] = oA2 * invA, oi[3] = oA3 * invA;
    lse[b * N + i] = mA + logf(lA);
    if (pair) {
      const float invB = 1.0f / lB;
      oi[4] = oB0 * invB, oi[5] = oB1 * invB, oi[6] = oB2 * invB, oi[7] = oB3 * invB;
      lse[b * N + i + 1] = mB + logf(lB);
    }
  }
}

/* backward_sample for D = 4, one pass over the positions per pair of rows, fused across the 4 channels: each
 * load of k_j, v_j and each update of dk_j, dv_j serves two query rows. */
#define ROW4(r, i)                                                                                              \
  const float *q_##r = q + (b * N + (i)) * 4, *do_##r = dout + (b * N + (i)) * 4, *o_##r = out + (b * N + (i)) * 4; \
  const float q0##r = q_##r[0], q1##r = q_##r[1], q2##r = q_##r[2], q3##r = q_##r[3];                           \
  const float d0##r = do_##r[0], d1##r = do_##r[1], d2##r = do_##r[2], d3##r = do_##r[3];                       \
  const float delta##r = d0##r * o_##r[0] + d1##r * o_##r[1] + d2##r * o_##r[2] + d3##r * o_##r[3];            \
  const float l##r = lse[b * N + (i)];                                                                          \
  float a0##r = 0.0f, a1##r = 0.0f, a2##r = 0.0f, a3##r = 0.0f

/* p_ij and d logits_ij of row r at position j */
#define PDS4(r)                                                                                                 \
  const float p##r = exp_nonpositive(q0##r * k0[j] + q1##r * k1[j] + q2##r * k2[j] + q3##r * k3[j] - l##r);       \
  const float ds##r = p##r * (d0##r * v0[j] + d1##r * v1[j] + d2##r * v2[j] + d3##r * v3[j] - delta##r);        \
  a0##r += ds##r * k0[j];                                                                                       \
  a1##r += ds##r * k1[j];                                                                                       \
  a2##r += ds##r * k2[j];                                                                                       \
  a3##r += ds##r * k3[j]

#define STORE_DQ4(r, i)                                                                                         \
  do {                                                                                                          \
    float *dq_ = dq + (b * N + (i)) * 4;                                                                        \
    dq_[0] = a0##r, dq_[1] = a1##r, dq_[2] = a2##r, dq_[3] = a3##r;                                             \
  } while (0)

static void backward4_sample(const float *dout, const float *q, const float *kt, const float *vt, const float *out,
                             const float *lse, float *dq, float *dkt, float *dvt, int64_t b, int64_t N, int64_t NP) {
  KV_ROWS4;
  DKV_ROWS4;
  int64_t i = 0;
  for (; i + 1 < N; i += 2) {
    ROW4(A, i);
    ROW4(B, i + 1);
#pragma omp simd reduction(+ : a0A, a1A, a2A, a3A, a0B, a1B, a2B, a3B)
    for (int64_t j = 0; j < N; ++j) {
      PDS4(A);
      PDS4(B);
      dk0[j] += dsA * q0A + dsB * q0B;
      dk1[j] += dsA * q1A + dsB * q1B;
      dk2[j] += dsA * q2A + dsB * q2B;
      dk3[j] += dsA * q3A + dsB * q3B;
      dv0[j] += pA * d0A + pB * d0B;
      dv1[j] += pA * d1A + pB * d1B;
      dv2[j] += pA * d2A + pB * d2B;
      dv3[j] += pA * d3A + pB * d3B;
    }
    STORE_DQ4(A, i);
    STORE_DQ4(B, i + 1);
  }
  if (i < N) { /* the last row of an odd N */
    ROW4(A, i);
#pragma omp simd reduction(+ : a0A, a1A, a2A, a3A)
    for (int64_t j = 0; j < N; ++j) {
      PDS4(A);
      dk0[j] += dsA * q0A;
      dk1[j] += dsA * q1A;
      dk2[j] += dsA * q2A;
      dk3[j] += dsA * q3A;
      dv0[j] += pA * d0A;
      dv1[j] += pA * d1A;
      dv2[j] += pA * d2A;
      dv3[j] += pA * d3A;
    }
    STORE_DQ4(A, i);
  }
}

#define BWD_ROWS 8 /* query rows per block of the AVX2 backward */

/* Floats of scratch the backward of one sample needs (P and DS of a block of rows, or the portable loops' 2 N) */
static inline int64_t attention_backward_scratch(int64_t NP) { return 2 * BWD_ROWS * NP; }

#define LOG2E 1.44269504088896341f
#define LN2 0.693147180559945309f

/* The D = 4 vector kernels' common steps, for a vector type T and its intrinsics' prefix P (_mm512 or _mm256). The
 * loops around them name k0..k3, v0..v3, dk0..dk3, dv0..dv3 (the rows of k^T, v^T and their gradients), K0..K3
 * and V0..V3 (their vectors at j), `zero`, b, N and j. */

/* p = 2^f for |f| <= 1/2 in T vectors: a degree-5 near-minimax polynomial (relative error 2.3e-7 in float32) */
#define EXP2_POLY5_V(T, P, p, f)                                                                                \
  T p = P##_set1_ps(1.327647129e-03f);                                                                          \
  p = P##_fmadd_ps(p, f, P##_set1_ps(9.675541893e-03f));                                                        \
  p = P##_fmadd_ps(p, f, P##_set1_ps(5.550713092e-02f));                                                        \
  p = P##_fmadd_ps(p, f, P##_set1_ps(2.402212024e-01f));                                                        \
  p = P##_fmadd_ps(p, f, P##_set1_ps(6.931469440e-01f));                                                        \
  p = P##_fmadd_ps(p, f, P##_set1_ps(1.000000119e+00f))

/* a0 K0 + a1 K1 + a2 K2 + a3 K3 + c: a row's base-2 logits at the vector's positions (plus c), one FMA per channel */
#define DOT4_V(P, a, c) \
  P##_fmadd_ps(a##3, K3, P##_fmadd_ps(a##2, K2, P##_fmadd_ps(a##1, K1, P##_fmadd_ps(a##0, K0, c))))

/* a row's base-2 query a0..a3 broadcast from q_row */
#define QUERY4_V(T, P, a, q_row)                                                                                 \
  const T a##0 = P##_set1_ps((q_row)[0] * LOG2E), a##1 = P##_set1_ps((q_row)[1] * LOG2E),                      \
          a##2 = P##_set1_ps((q_row)[2] * LOG2E), a##3 = P##_set1_ps((q_row)[3] * LOG2E)

/* per row r of a backward pair: base-2 q, dout, -log2-sum-exp2, -delta, and the dq sums */
#define ROW4_V(T, P, r, i)                                                                                      \
  const float *q_##r = q + (b * N + (i)) * 4, *do_##r = dout + (b * N + (i)) * 4, *o_##r = out + (b * N + (i)) * 4; \
  QUERY4_V(T, P, r, q_##r);                                                                                     \
  const T g##r##0 = P##_set1_ps(do_##r[0]), g##r##1 = P##_set1_ps(do_##r[1]), g##r##2 = P##_set1_ps(do_##r[2]), \
          g##r##3 = P##_set1_ps(do_##r[3]);                                                                     \
  const T nl##r = P##_set1_ps(-lse[b * N + (i)] * LOG2E);                                                       \
  const T nd##r = P##_set1_ps(-(do_##r[0] * o_##r[0] + do_##r[1] * o_##r[1] + do_##r[2] * o_##r[2] +             \
                                do_##r[3] * o_##r[3]));                                                         \
  T s##r##0 = zero, s##r##1 = zero, s##r##2 = zero, s##r##3 = zero

/* the rows i (A) and i + 1 (B) of a backward pass; a lone last row (odd N): row B repeats it with a zero weight wB
 * on its dk, dv terms */
#define PAIR_ROWS4_V(T, P)                                                                                      \
  const int pair = i + 1 < N;                                                                                   \
  ROW4_V(T, P, A, i);                                                                                           \
  ROW4_V(T, P, B, pair ? i + 1 : i);                                                                            \
  const T wB = P##_set1_ps(pair ? 1.0f : 0.0f)

/* p_ij (KEEP zeroes the padding's lanes) and d logits_ij (natural units) of row r at the vector's positions, and its
 * dq sums */
#define PDS4_V(T, P, r, KEEP, EXP2)                                                                             \
  const T p##r = KEEP(EXP2(DOT4_V(P, r, nl##r)));                                                               \
  const T ds##r = P##_mul_ps(                                                                                   \
      p##r, P##_fmadd_ps(g##r##3, V3, P##_fmadd_ps(g##r##2, V2, P##_fmadd_ps(g##r##1, V1, P##_fmadd_ps(g##r##0, V0, nd##r))))); \
  s##r##0 = P##_fmadd_ps(ds##r, K0, s##r##0), s##r##1 = P##_fmadd_ps(ds##r, K1, s##r##1);                     \
  s##r##2 = P##_fmadd_ps(ds##r, K2, s##r##2), s##r##3 = P##_fmadd_ps(ds##r, K3, s##r##3)

#define STORE_DQ4_V(HSUM, r, i)                                                                                 \
  do {                                                                                                          \
    float *dq_ = dq + (b * N + (i)) * 4;                                                                        \
    dq_[0] = HSUM(s##r##0), dq_[1] = HSUM(s##r##1), dq_[2] = HSUM(s##r##2), dq_[3] = HSUM(s##r##3);             \
  } while (0)

/* dk_j += ds_Aj q_A + ds_Bj q_B, with the base-2 q (dk is scaled by ln 2 at the end); dv_j += p_Aj do_A + ... */
#define UPDATE_DKV4_V(P, c)                                                                                     \
  P##_storeu_ps(dk##c + j, P##_fmadd_ps(dsB, B##c, P##_fmadd_ps(dsA, A##c, P##_loadu_ps(dk##c + j))));         \
  P##_storeu_ps(dv##c + j, P##_fmadd_ps(pB, gB##c, P##_fmadd_ps(pA, gA##c, P##_loadu_ps(dv##c + j))))

#if defined(__AVX512F__)
#include <immintrin.h>
#define ATTENTION4_AVX512 1

/* D = 4 with AVX-512, two query rows per pass over the positions (each load of k_j, v_j and each update of dk_j,
 * dv_j serves both), 16 positions per vector; NP a multiple of 16, the padding of k^T and v^T zero. The logits
 * are computed in base 2 (q scaled by log2 e), so the exponential is 2^t = 2^n 2^f, n = round(t), |f| <= 1/2:
 * a degree-5 polynomial in f (near-minimax, relative error 2.3e-7 in float32) and one vscalefps, which also
 * underflows to 0 without a clamp. */

static inline __m512 exp2_avx512(__m512 t) {
  const __m512 n = _mm512_roundscale_ps(t, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  const __m512 f = _mm512_sub_ps(t, n);
  EXP2_POLY5_V(__m512, _mm512, p, f);
  return _mm512_scalef_ps(p, n);
}

/* The lanes of the 16 positions from j that are real positions (not padding). */
static inline __mmask16 lanes(int64_t j, int64_t N) {
  return j + 16 <= N ? (__mmask16)0xFFFF : (__mmask16)((1u << (N - j)) - 1u);
}


static void forward4_avx512(const float *q, const float *kt, const float *vt, float *out, float *lse, float *s,
                            int64_t b, int64_t N, int64_t NP) {
  KV_ROWS4;
  float *sA = s, *sB = s + NP;
  const __m512 zero = _mm512_setzero_ps();
  for (int64_t i = 0; i < N; i += 2) {
    const int pair = i + 1 < N; /* the last row of an odd N goes alone (row B repeats it, unused) */
    const float *qA = q + (b * N + i) * 4, *qB = pair ? qA + 4 : qA;
    QUERY4_V(__m512, _mm512, a, qA);
    QUERY4_V(__m512, _mm512, c, qB);
    __m512 mA = _mm512_set1_ps(-INFINITY), mB = mA;
    for (int64_t j = 0; j < NP; j += 16) {
      const __m512 K0 = _mm512_loadu_ps(k0 + j), K1 = _mm512_loadu_ps(k1 + j), K2 = _mm512_loadu_ps(k2 + j),
                   K3 = _mm512_loadu_ps(k3 + j);
      const __m512 xA = DOT4_V(_mm512, a, zero), xB = DOT4_V(_mm512, c, zero);
      _mm512_storeu_ps(sA + j, xA);
      _mm512_storeu_ps(sB + j, xB);
      const __mmask16 m = lanes(j, N);
      mA = _mm512_mask_max_ps(mA, m, mA, xA);
      mB = _mm512_mask_max_ps(mB, m, mB, xB);
    }
    const __m512 MA = _mm512_set1_ps(_mm512_reduce_max_ps(mA)), MB = _mm512_set1_ps(_mm512_reduce_max_ps(mB));
    __m512 lA = zero, oA0 = zero, oA1 = zero, oA2 = zero, oA3 = zero;
    __m512 lB = zero, oB0 = zero, oB1 = zero, oB2 = zero, oB3 = zero;
    for (int64_t j = 0; j < NP; j += 16) {
      const __mmask16 m = lanes(j, N);
      const __m512 eA = _mm512_maskz_mov_ps(m, exp2_avx512(_mm512_sub_ps(_mm512_loadu_ps(sA + j), MA)));
      const __m512 eB = _mm512_maskz_mov_ps(m, exp2_avx512(_mm512_sub_ps(_mm512_loadu_ps(sB + j), MB)));
      const __m512 V0 = _mm512_loadu_ps(v0 + j), V1 = _mm512_loadu_ps(v1 + j), V2 = _mm512_loadu_ps(v2 + j),
                   V3 = _mm512_loadu_ps(v3 + j);
      lA = _mm512_add_ps(lA, eA), lB = _mm512_add_ps(lB, eB);
      oA0 = _mm512_fmadd_ps(eA, V0, oA0), oA1 = _mm512_fmadd_ps(eA, V1, oA1);
      oA2 = _mm512_fmadd_ps(eA, V2, oA2), oA3 = _mm512_fmadd_ps(eA, V3, oA3);
      oB0 = _mm512_fmadd_ps(eB, V0, oB0), oB1 = _mm512_fmadd_ps(eB, V1, oB1);
      oB2 = _mm512_fmadd_ps(eB, V2, oB2), oB3 = _mm512_fmadd_ps(eB, V3, oB3);
    }
    float *oi = out + (b * N + i) * 4;
    const float LA = _mm512_reduce_add_ps(lA), invA = 1.0f / LA;
    oi[0] = _mm512_reduce_add_ps(oA0) * invA, oi[1] = _mm512_reduce_add_ps(oA1) * invA;
    oi[2] = _mm512_reduce_add_ps(oA2) * invA, oi[3] = _mm512_reduce_add_ps(oA3) * invA;
    lse[b * N + i] = (_mm512_reduce_max_ps(MA) + log2f(LA)) * LN2;
    if (pair) {
      const float LB = _mm512_reduce_add_ps(lB), invB = 1.0f / LB;
      oi[4] = _mm512_reduce_add_ps(oB0) * invB, oi[5] = _mm512_reduce_add_ps(oB1) * invB;
      oi[6] = _mm512_reduce_add_ps(oB2) * invB, oi[7] = _mm512_reduce_add_ps(oB3) * invB;
      lse[b * N + i + 1] = (_mm512_reduce_max_ps(MB) + log2f(LB)) * LN2;
    }
  }
}

/* the padding's lanes of p zeroed by the vector's mask m */
#define MASKED_AVX512(x) _mm512_maskz_mov_ps(m, (x))
static void backward4_avx512(const float *dout, const float *q, const float *kt, const float *vt, const float *out,
                             const float *lse, float *dq, float *dkt, float *dvt, int64_t b, int64_t N, int64_t NP) {
  KV_ROWS4;
  DKV_ROWS4;
  const __m512 zero = _mm512_setzero_ps();
  for (int64_t i = 0; i < N; i += 2) {
    PAIR_ROWS4_V(__m512, _mm512);
    for (int64_t j = 0; j < NP; j += 16) {
      const __mmask16 m = lanes(j, N);
      const __m512 K0 = _mm512_loadu_ps(k0 + j), K1 = _mm512_loadu_ps(k1 + j), K2 = _mm512_loadu_ps(k2 + j),
                   K3 = _mm512_loadu_ps(k3 + j);
      const __m512 V0 = _mm512_loadu_ps(v0 + j), V1 = _mm512_loadu_ps(v1 + j), V2 = _mm512_loadu_ps(v2 + j),
                   V3 = _mm512_loadu_ps(v3 + j);
      PDS4_V(__m512, _mm512, A, MASKED_AVX512, exp2_avx512);
      PDS4_V(__m512, _mm512, B, MASKED_AVX512, exp2_avx512);
      const __m512 dsB_ = _mm512_mul_ps(dsB, wB), pB_ = _mm512_mul_ps(pB, wB);
      {
        const __m512 dsB = dsB_, pB = pB_;
        UPDATE_DKV4_V(_mm512, 0);
        UPDATE_DKV4_V(_mm512, 1);
        UPDATE_DKV4_V(_mm512, 2);
        UPDATE_DKV4_V(_mm512, 3);
      }
    }
    STORE_DQ4_V(_mm512_reduce_add_ps, A, i);
    if (pair) STORE_DQ4_V(_mm512_reduce_add_ps, B, i + 1);
  }
  const __m512 ln2 = _mm512_set1_ps(LN2);
  for (int64_t j = 0; j < 4 * NP; j += 16) _mm512_storeu_ps(dk0 + j, _mm512_mul_ps(_mm512_loadu_ps(dk0 + j), ln2));
}
#endif

#if !defined(ATTENTION4_AVX512) && defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define ATTENTION4_AVX2 1

/* D = 4 with AVX2 and FMA, the AVX-512 kernels' scheme in 8-position vectors: two query rows per pass over the
 * positions, base-2 logits, the degree-5 polynomial of exp2_avx512; 2^n from the exponent bits, with t clamped to
 * -126 first (2^-126, 1e-38: 0 beside the row's largest term; a NaN passes the clamp). The last, partial vector of
 * a row is masked. */

static inline __m256 exp2_avx2(__m256 t) {
  t = _mm256_max_ps(_mm256_set1_ps(-126.0f), t); /* the second operand is returned for a NaN */
  const __m256 n = _mm256_round_ps(t, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  const __m256 f = _mm256_sub_ps(t, n);
  EXP2_POLY5_V(__m256, _mm256, p, f);
  const __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(p, _mm256_castsi256_ps(e));
}

static inline float hsum_avx2(__m256 v) {
  __m128 x = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  x = _mm_add_ps(x, _mm_movehl_ps(x, x));
  return _mm_cvtss_f32(_mm_add_ss(x, _mm_movehdup_ps(x)));
}

static inline float hmax_avx2(__m256 v) {
  __m128 x = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  x = _mm_max_ps(x, _mm_movehl_ps(x, x));
  return _mm_cvtss_f32(_mm_max_ss(x, _mm_movehdup_ps(x)));
}

/* all ones in the lanes below `count` (0 <= count <= 8) */
static inline __m256 lanes_below(int64_t count) {
  const __m256i iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  return _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32((int)count), iota));
}

#define LOAD_K_AVX2                                                                                             \
  const __m256 K0 = _mm256_loadu_ps(k0 + j), K1 = _mm256_loadu_ps(k1 + j), K2 = _mm256_loadu_ps(k2 + j),        \
               K3 = _mm256_loadu_ps(k3 + j)
#define LOAD_V_AVX2                                                                                             \
  const __m256 V0 = _mm256_loadu_ps(v0 + j), V1 = _mm256_loadu_ps(v1 + j), V2 = _mm256_loadu_ps(v2 + j),        \
               V3 = _mm256_loadu_ps(v3 + j)

/* the forward's passes over the positions of one vector at j: logits and maxima; exponentials and sums */
#define LOGITS_AVX2(KEEP)                                                                                       \
  do {                                                                                                          \
    LOAD_K_AVX2;                                                                                                \
    const __m256 xA = DOT4_V(_mm256, a, zero), xB = DOT4_V(_mm256, c, zero);                                    \
    _mm256_storeu_ps(sA + j, xA);                                                                               \
    _mm256_storeu_ps(sB + j, xB);                                                                               \
    mA = _mm256_max_ps(mA, KEEP(xA)), mB = _mm256_max_ps(mB, KEEP(xB));                                         \
  } while (0)
#define SUMS_AVX2(KEEP)                                                                                         \
  do {                                                                                                          \
    const __m256 eA = KEEP(exp2_avx2(_mm256_sub_ps(_mm256_loadu_ps(sA + j), MA)));                              \
    const __m256 eB = KEEP(exp2_avx2(_mm256_sub_ps(_mm256_loadu_ps(sB + j), MB)));                              \
    LOAD_V_AVX2;                                                                                                \
    lA = _mm256_add_ps(lA, eA), lB = _mm256_add_ps(lB, eB);                                                     \
    oA0 = _mm256_fmadd_ps(eA, V0, oA0), oA1 = _mm256_fmadd_ps(eA, V1, oA1);                                     \
    oA2 = _mm256_fmadd_ps(eA, V2, oA2), oA3 = _mm256_fmadd_ps(eA, V3, oA3);                                     \
    oB0 = _mm256_fmadd_ps(eB, V0, oB0), oB1 = _mm256_fmadd_ps(eB, V1, oB1);                                     \
    oB2 = _mm256_fmadd_ps(eB, V2, oB2), oB3 = _mm256_fmadd_ps(eB, V3, oB3);                                     \
  } while (0)
#define ALL_LANES(x) (x)
#define REAL_LANES_MAX(x) _mm256_blendv_ps(minus_inf, (x), tail)
#define REAL_LANES(x) _mm256_and_ps((x), tail)

static void forward4_avx2(const float *q, const float *kt, const float *vt, float *out, float *lse, float *s,
                          int64_t b, int64_t N, int64_t NP) {
  KV_ROWS4;
  float *sA = s, *sB = s + NP;
  const int64_t NF = N & ~(int64_t)7; /* positions in whole vectors */
  const __m256 zero = _mm256_setzero_ps(), minus_inf = _mm256_set1_ps(-INFINITY), tail = lanes_below(N - NF);
  for (int64_t i = 0; i < N; i += 2) {
    const int pair = i + 1 < N; /* the last row of an odd N goes alone (row B repeats it, unused) */
    const float *qA = q + (b * N + i) * 4, *qB = pair ? qA + 4 : qA;
    QUERY4_V(__m256, _mm256, a, qA);
    QUERY4_V(__m256, _mm256, c, qB);
    __m256 mA = minus_inf, mB = minus_inf;
    int64_t j = 0;
    for (; j < NF; j += 8) LOGITS_AVX2(ALL_LANES);
    if (j < N) LOGITS_AVX2(REAL_LANES_MAX);
    const float mAs = hmax_avx2(mA), mBs = hmax_avx2(mB);
    const __m256 MA = _mm256_set1_ps(mAs), MB = _mm256_set1_ps(mBs);
    __m256 lA = zero, oA0 = zero, oA1 = zero, oA2 = zero, oA3 = zero;
    __m256 lB = zero, oB0 = zero, oB1 = zero, oB2 = zero, oB3 = zero;
    for (j = 0; j < NF; j += 8) SUMS_AVX2(ALL_LANES);
    if (j < N) SUMS_AVX2(REAL_LANES);
    float *oi = out + (b * N + i) * 4;
    const float LA = hsum_avx2(lA), invA = 1.0f / LA;
    oi[0] = hsum_avx2(oA0) * invA, oi[1] = hsum_avx2(oA1) * invA;
    oi[2] = hsum_avx2(oA2) * invA, oi[3] = hsum_avx2(oA3) * invA;
    lse[b * N + i] = (mAs + log2f(LA)) * LN2;
    if (pair) {
      const float LB = hsum_avx2(lB), invB = 1.0f / LB;
      oi[4] = hsum_avx2(oB0) * invB, oi[5] = hsum_avx2(oB1) * invB;
      oi[6] = hsum_avx2(oB2) * invB, oi[7] = hsum_avx2(oB3) * invB;
      lse[b * N + i + 1] = (mBs + log2f(LB)) * LN2;
    }
  }
}

/* acc[c][j, j + 16) += sum_r X[r][j, j + 16) W[r][c] over a block's `rows` rows (X's rows NP floats apart, W's 4),
 * the 8 sums in registers: the backward's dk and dv */
#define OUTER16_AVX2(acc, W, X)                                                                                 \
  do {                                                                                                          \
    __m256 s[4][2];                                                                                             \
    for (int c = 0; c < 4; ++c)                                                                                 \
      for (int v = 0; v < 2; ++v) s[c][v] = _mm256_loadu_ps(acc + c * NP + j + 8 * v);                          \
    for (int64_t r = 0; r < rows; ++r) {                                                                        \
      __m256 x0 = _mm256_loadu_ps(X + r * NP + j), x1 = _mm256_loadu_ps(X + r * NP + j + 8);                    \
      __asm__("" : "+x"(x0), "+x"(x1)); /* in registers, not reloaded by each of their 4 products */           \
      for (int c = 0; c < 4; ++c) {                                                                             \
        const __m256 w = _mm256_broadcast_ss(W + r * 4 + c);                                                    \
        s[c][0] = _mm256_fmadd_ps(x0, w, s[c][0]), s[c][1] = _mm256_fmadd_ps(x1, w, s[c][1]);                   \
      }                                                                                                         \
    }                                                                                                           \
    for (int c = 0; c < 4; ++c)                                                                                 \
      for (int v = 0; v < 2; ++v) _mm256_storeu_ps(acc + c * NP + j + 8 * v, s[c][v]);                          \
  } while (0)

/* The backward of sample b by blocks of BWD_ROWS query rows. First, row by row, the probabilities p_ij and the
 * logits' gradients ds_ij = p_ij (dout_i . v_j - delta_i) over the positions into the block's rows P and DS
 * (NP floats each; the padding's lanes zero). Then the block's three gradients as small matrix products of P
 * and DS: dq_i = sum_j ds_ij k_j (two rows at a time, k read once for both), dk_j += sum_i ds_ij q_i and
 * dv_j += sum_i p_ij dout_i (16 positions at a time, their 8 sums in registers over the block's rows). Each
 * product keeps its operands in registers, where one pass computing all of them would reload them from memory.
 * scratch: 2 BWD_ROWS NP floats. */
static void backward4_avx2(const float *dout, const float *q, const float *kt, const float *vt, const float *out,
                           const float *lse, float *dq, float *dkt, float *dvt, float *scratch, int64_t b, int64_t N,
                           int64_t NP) {
  KV_ROWS4;
  float *dk0 = dkt + b * 4 * NP, *dv0 = dvt + b * 4 * NP;
  memset(dk0, 0, sizeof(float) * 4 * NP);
  memset(dv0, 0, sizeof(float) * 4 * NP);
  const int64_t NF = N & ~(int64_t)7;
  const __m256 zero = _mm256_setzero_ps(), tail = lanes_below(N - NF);
  float *P = scratch, *DS = scratch + BWD_ROWS * NP;
  for (int64_t i0 = 0; i0 < N; i0 += BWD_ROWS) {
    const int64_t rows = N - i0 < BWD_ROWS ? N - i0 : BWD_ROWS;
    for (int64_t r = 0; r < rows; ++r) {
      const int64_t i = i0 + r;
      float *Pr = P + r * NP, *DSr = DS + r * NP;
      const float *qi = q + (b * N + i) * 4, *gi = dout + (b * N + i) * 4, *oi = out + (b * N + i) * 4;
      QUERY4_V(__m256, _mm256, a, qi);
      const __m256 g0 = _mm256_set1_ps(gi[0]), g1 = _mm256_set1_ps(gi[1]), g2 = _mm256_set1_ps(gi[2]),
                   g3 = _mm256_set1_ps(gi[3]);
      const __m256 nl = _mm256_set1_ps(-lse[b * N + i] * LOG2E);
      const __m256 nd = _mm256_set1_ps(-(gi[0] * oi[0] + gi[1] * oi[1] + gi[2] * oi[2] + gi[3] * oi[3]));
      int64_t j = 0;
#define PROBS_AVX2(KEEP)                                                                                        \
  do {                                                                                                          \
    LOAD_K_AVX2;                                                                                                \
    LOAD_V_AVX2;                                                                                                \
    const __m256 p = KEEP(exp2_avx2(DOT4_V(_mm256, a, nl)));                                                    \
    const __m256 dp = /* dout_i . v_j - delta_i */                                                              \
        _mm256_fmadd_ps(g3, V3, _mm256_fmadd_ps(g2, V2, _mm256_fmadd_ps(g1, V1, _mm256_fmadd_ps(g0, V0, nd))));  \
    _mm256_storeu_ps(Pr + j, p);                                                                                \
    _mm256_storeu_ps(DSr + j, _mm256_mul_ps(p, dp));                                                            \
  } while (0)
      for (; j < NF; j += 8) PROBS_AVX2(ALL_LANES);
      if (j < N) {
        PROBS_AVX2(REAL_LANES);
        j += 8;
      }
      for (; j < NP; j += 8) _mm256_storeu_ps(Pr + j, zero), _mm256_storeu_ps(DSr + j, zero);
#undef PROBS_AVX2
    }
    /* dq of the block's rows, two at a time */
    for (int64_t r = 0; r < rows; r += 2) {
      const float *da = DS + r * NP, *db = r + 1 < rows ? da + NP : da;
      __m256 a0 = zero, a1 = zero, a2 = zero, a3 = zero, c0 = zero, c1 = zero, c2 = zero, c3 = zero;
      for (int64_t j = 0; j < NP; j += 8) {
        LOAD_K_AVX2;
        const __m256 x = _mm256_loadu_ps(da + j), y = _mm256_loadu_ps(db + j);
        a0 = _mm256_fmadd_ps(x, K0, a0), a1 = _mm256_fmadd_ps(x, K1, a1);
        a2 = _mm256_fmadd_ps(x, K2, a2), a3 = _mm256_fmadd_ps(x, K3, a3);
        c0 = _mm256_fmadd_ps(y, K0, c0), c1 = _mm256_fmadd_ps(y, K1, c1);
        c2 = _mm256_fmadd_ps(y, K2, c2), c3 = _mm256_fmadd_ps(y, K3, c3);
      }
      float *dqa = dq + (b * N + i0 + r) * 4;
      dqa[0] = hsum_avx2(a0), dqa[1] = hsum_avx2(a1), dqa[2] = hsum_avx2(a2), dqa[3] = hsum_avx2(a3);
      if (r + 1 < rows)
        dqa[4] = hsum_avx2(c0), dqa[5] = hsum_avx2(c1), dqa[6] = hsum_avx2(c2), dqa[7] = hsum_avx2(c3);
    }
    /* dk += Q^T DS and dv += G^T P over the block's rows, 16 positions at a time */
    const float *qb = q + (b * N + i0) * 4, *gb = dout + (b * N + i0) * 4;
    for (int64_t j = 0; j < NP; j += 16) {
      OUTER16_AVX2(dk0, qb, DS);
      OUTER16_AVX2(dv0, gb, P);
    }
  }
}
#endif

/* The attention's vector width in floats: 16 where the AVX-512 path was compiled in, 8 for the AVX2 one, 0 where
 * the compiler vectorises the portable loops. */
int rm_attention_lanes(void) {
#if defined(ATTENTION4_AVX512)
  return 16;
#elif defined(ATTENTION4_AVX2)
  return 8;
#else
  return 0;
#endif
}

/* The forward of sample b in the fastest form compiled in; s: 2 NP floats. */
static inline void attention_forward_at(const float *q, const float *kt, const float *vt, float *out, float *lse,
                                        float *s, int64_t b, int64_t N, int64_t NP, int64_t D) {
#if defined(ATTENTION4_AVX512)
  if (D == 4 && NP % 16 == 0) {
    forward4_avx512(q, kt, vt, out, lse, s, b, N, NP);
    return;
  }
#elif defined(ATTENTION4_AVX2)
  if (D == 4 && NP % 8 == 0) {
    forward4_avx2(q, kt, vt, out, lse, s, b, N, NP);
    return;
  }
#endif
  if (D == 4)
    forward4_sample(q, kt, vt, out, lse, s, b, N, NP);
  else
    forward_sample(q, kt, vt, out, lse, s, b, N, NP, D);
}

/* The backward of sample b in the fastest form compiled in; p: attention_backward_scratch(NP) floats, 32-byte
 * aligned. */
static inline void attention_backward_at(const float *dout, const float *q, const float *kt, const float *vt,
                                         const float *out, const float *lse, float *dq, float *dkt, float *dvt,
                                         float *p, int64_t b, int64_t N, int64_t NP, int64_t D) {
#if defined(ATTENTION4_AVX512)
  if (D == 4 && NP % 16 == 0) {
    backward4_avx512(dout, q, kt, vt, out, lse, dq, dkt, dvt, b, N, NP);
    return;
  }
#elif defined(ATTENTION4_AVX2)
  if (D == 4 && NP % 16 == 0) {
    backward4_avx2(dout, q, kt, vt, out, lse, dq, dkt, dvt, p, b, N, NP);
    return;
  }
#endif
  if (D == 4)
    backward4_sample(dout, q, kt, vt, out, lse, dq, dkt, dvt, b, N, NP);
  else
    backward_sample(dout, q, kt, vt, out, lse, dq, dkt, dvt, p, p + N, b, N, NP, D);
}

/* The forward of every sample of the batch on `threads` threads. Returns 0, or 1 when scratch memory could not be
 * allocated. */
int rm_attention_forward(const float *q, const float *kt, const float *vt, float *out, float *lse, int64_t B,
                         int64_t N, int64_t NP, int64_t D, int threads) {
  int failed = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
  {
    float *s = aligned_alloc(64, sizeof(float) * 2 * NP);
    failed = s == NULL;
#pragma omp for schedule(static)
    for (int64_t b = 0; b < B; ++b)
      if (s) attention_forward_at(q, kt, vt, out, lse, s, b, N, NP, D);
    free(s);
  }
  return failed;
}

/* The backward of every sample of the batch on `threads` threads. Returns 0, or 1 when scratch memory could not
 * be allocated. */
int rm_attention_backward(const float *dout, const float *q, const float *kt, const float *vt, const float *out,
                          const float *lse, float *dq, float *dkt, float *dvt, int64_t B, int64_t N, int64_t NP,
                          int64_t D, int threads) {
  int failed = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
  {
    float *p = aligned_alloc(64, sizeof(float) * (size_t)attention_backward_scratch(NP));
    failed = p == NULL;
#pragma omp for schedule(static)
    for (int64_t b = 0; b < B; ++b)
      if (p) attention_backward_at(dout, q, kt, vt, out, lse, dq, dkt, dvt, p, b, N, NP, D);
    free(p);
  }
  return failed;
}

/* ------------------------------------------------------------------------------------------ channel max-pool */

static inline float bf16_to_float(uint16_t h) {
  const uint32_t bits = (uint32_t)h << 16;
  float f;
  memcpy(&f, &bits, sizeof(f));
  return f;
}

static inline uint16_t float_to_bf16(float f) { /* round to nearest even (finite values) */
  uint32_t bits;
  memcpy(&bits, &f, sizeof(bits));
  if (f != f) return (uint16_t)((bits >> 16) | 0x40);
  return (uint16_t)((bits + 0x7FFF + ((bits >> 16) & 1)) >> 16);
}

/* y[r, o] = max over c in [o*stride - pad, o*stride - pad + kernel) of x[r, c], for rows r of C (input) and
 * Cout (output) channels; arg[r, o] = the winning c. bf16: x and y hold bfloat16 bits, else float32. The row is
 * widened into a float32 buffer first; with the agents' sizes known to the compiler the windows then compile to
 * selects (random data would mispredict branches): 8 -> 4 channels 5x faster than a loop over runtime sizes. */
static inline __attribute__((always_inline)) void channel_pool_row(const void *x, void *y, uint8_t *arg, int64_t r,
                                                                   int64_t C, int64_t Cout, int64_t kernel,
                                                                   int64_t stride, int64_t pad, const int bf16) {
  float v[256];
  if (bf16)
    for (int64_t c = 0; c < C; ++c) v[c] = bf16_to_float(((const uint16_t *)x)[r * C + c]);
  else
    for (int64_t c = 0; c < C; ++c) v[c] = ((const float *)x)[r * C + c];
  for (int64_t o = 0; o < Cout; ++o) {
    int64_t c0 = o * stride - pad, c1 = c0 + kernel;
    c0 = c0 < 0 ? 0 : c0;
    c1 = c1 > C ? C : c1;
    int64_t best = c0;
    float m = v[c0];
    for (int64_t c = c0 + 1; c < c1; ++c)
      if (v[c] > m || v[c] != v[c]) m = v[c], best = c;
    if (bf16)
      ((uint16_t *)y)[r * Cout + o] = ((const uint16_t *)x)[r * C + best];
    else
      ((float *)y)[r * Cout + o] = m;
    arg[r * Cout + o] = (uint8_t)best;
  }
}

void rm_channel_pool_forward(const void *x, void *y, uint8_t *arg, int64_t rows, int64_t C, int64_t Cout,
                             int64_t kernel, int64_t stride, int64_t pad, int bf16, int threads) {
  /* the agents' pools: kernel 3, stride 2, padding 1 over 16 or 8 channels */
  const int agents = kernel == 3 && stride == 2 && pad == 1 && (C == 16 || C == 8) && Cout == C / 2;
#pragma omp parallel for num_threads(threads) schedule(static)
  for (int64_t r = 0; r < rows; ++r) {
    if (agents && C == 16)
      bf16 ? channel_pool_row(x, y, arg, r, 16, 8, 3, 2, 1, 1) : channel_pool_row(x, y, arg, r, 16, 8, 3, 2, 1, 0);
    else if (agents)
      bf16 ? channel_pool_row(x, y, arg, r, 8, 4, 3, 2, 1, 1) : channel_pool_row(x, y, arg, r, 8, 4, 3, 2, 1, 0);
    else
      bf16 ? channel_pool_row(x, y, arg, r, C, Cout, kernel, stride, pad, 1)
           : channel_pool_row(x, y, arg, r, C, Cout, kernel, stride, pad, 0);
  }
}

/* dx[r, arg[r, o]] += dy[r, o] for every output channel o (dx is written whole, zeros elsewhere); a bf16 dx is
 * summed in float32 and rounded once. Returns 0, or 1 when C is larger than the kernel's row buffer (256). */
int rm_channel_pool_backward(const void *dy, void *dx, const uint8_t *arg, int64_t rows, int64_t C, int64_t Cout,
                             int bf16, int threads) {
  if (C > 256) return 1;
#pragma omp parallel for num_threads(threads) schedule(static)
  for (int64_t r = 0; r < rows; ++r) {
    float acc[256];
    for (int64_t c = 0; c < C; ++c) acc[c] = 0.0f;
    const uint8_t *ar = arg + r * Cout;
    if (bf16) {
      const uint16_t *dyr = (const uint16_t *)dy + r * Cout;
      for (int64_t o = 0; o < Cout; ++o) acc[ar[o]] += bf16_to_float(dyr[o]);
      uint16_t *dxr = (uint16_t *)dx + r * C;
      for (int64_t c = 0; c < C; ++c) dxr[c] = float_to_bf16(acc[c]);
    } else {
      const float *dyr = (const float *)dy + r * Cout;
      for (int64_t o = 0; o < Cout; ++o) acc[ar[o]] += dyr[o];
      float *dxr = (float *)dx + r * C;
      for (int64_t c = 0; c < C; ++c) dxr[c] = acc[c];
    }
  }
  return 0;
}

/* ------------------------------------------------------------------------------ (channel, space) max-pool */

#define POOL_MAX_C 256

/* The channel windows of output row r: from the C spatial maxima m[c] and their indices a[c] (arrays, or vectors
 * of the 16-channel form: the same subscripts) the Co outputs y and their winners arg; a bf16 winner is copied bit
 * for bit from xh, the sample's bfloat16 bits. A macro, not a function: the two row functions keep the code gcc
 * generates for them inline (a shared inline function made the bf16 form 1.5x slower). */
#define CHANNEL_WINDOWS(m, a, xh)                                                                              \
  for (int64_t o = 0; o < Co; ++o) {                                                                           \
    int64_t c0 = o * sc - pc, c1 = c0 + kc;                                                                    \
    c0 = c0 < 0 ? 0 : c0;                                                                                      \
    c1 = c1 > C ? C : c1;                                                                                      \
    int64_t best = c0;                                                                                         \
    for (int64_t c = c0 + 1; c < c1; ++c)                                                                      \
      if (m[c] > m[best] || m[c] != m[c]) best = c;                                                            \
    arg[r * Co + o] = a[best];                                                                                 \
    if (bf16)                                                                                                  \
      ((uint16_t *)y)[r * Co + o] = (xh)[a[best]];                                                             \
    else                                                                                                       \
      ((float *)y)[r * Co + o] = m[best];                                                                      \
  }

/* The whole MaxPool3D over (channels, height, width) of a channels_last x (B, H, W, C), in one pass: y (B, Ho, Wo,
 * Co) and arg, per output, the index (h * W + w) * C + c of its winner within the sample. Each window of kh x kw
 * positions (stride sh, sw; padding ph, pw: outside positions are skipped) gives every channel its spatial
 * maximum, then each window of kc channels (stride sc, padding pc) the maximum of those: the same winners as
 * max_pool3d (the first maximum in (c, h, w) order, a NaN over any number). bf16: x and y hold bfloat16 bits
 * (compared as the float32 values they are exactly), else float32. Returns 0, or 1 when C is larger than the
 * kernel's row buffer. */
static inline __attribute__((always_inline)) void space_channel_pool_row(
    const void *x, void *y, int32_t *arg, int64_t r, int64_t H, int64_t W, int64_t C, int64_t Ho, int64_t Wo,
    int64_t Co, int64_t kh, int64_t kw, int64_t sh, int64_t sw, int64_t ph, int64_t pw, int64_t kc, int64_t sc,
    int64_t pc, const int bf16) {
  const int64_t b = r / (Ho * Wo), oh = (r / Wo) % Ho, ow = r % Wo;
  int64_t h0 = oh * sh - ph, w0 = ow * sw - pw;
  const int64_t h1 = h0 + kh < H ? h0 + kh : H, w1 = w0 + kw < W ? w0 + kw : W;
  h0 = h0 < 0 ? 0 : h0;
  w0 = w0 < 0 ? 0 : w0;
  const float *xf = (const float *)x + b * H * W * C;
  const uint16_t *xh = (const uint16_t *)x + b * H * W * C;
  float m[POOL_MAX_C];
  int32_t a[POOL_MAX_C];
  { /* the window's first position (every window holds one: padding < kernel) */
    const int32_t at = (int32_t)((h0 * W + w0) * C);
#pragma omp simd
    for (int64_t c = 0; c < C; ++c) {
      m[c] = bf16 ? bf16_to_float(xh[at + c]) : xf[at + c];
      a[c] = at + (int32_t)c;
    }
  }
  for (int64_t ih = h0; ih < h1; ++ih) {
    for (int64_t iw = ih == h0 ? w0 + 1 : w0; iw < w1; ++iw) {
      const int32_t at = (int32_t)((ih * W + iw) * C);
#pragma omp simd
      for (int64_t c = 0; c < C; ++c) {
        const float v = bf16 ? bf16_to_float(xh[at + c]) : xf[at + c];
        const int take = v > m[c] || v != v;
        m[c] = take ? v : m[c];
        a[c] = take ? at + (int32_t)c : a[c];
      }
    }
  }
  CHANNEL_WINDOWS(m, a, xh)
}

typedef float f32x8 __attribute__((vector_size(32)));
typedef int32_t i32x8 __attribute__((vector_size(32)));

/* 16 channels as PARTS vectors of the CPU's width (one AVX-512 register, or two AVX2 ones): gcc lowers a
 * comparison of a vector wider than the CPU's registers to scalar code, so the 16-channel pool works in parts.
 * SHUFFLE16(v, ...) picks lanes 0..15 of the 16 channels held in v[0..PARTS). */
#if defined(__AVX512F__)
#define PARTS 1
typedef float f32xP __attribute__((vector_size(64)));
typedef int32_t i32xP __attribute__((vector_size(64)));
#define SHUFFLE16(v, ...) __builtin_shufflevector(v[0], v[0], __VA_ARGS__)
#else
#define PARTS 2
typedef float f32xP __attribute__((vector_size(32)));
typedef int32_t i32xP __attribute__((vector_size(32)));
#define SHUFFLE16(v, ...) __builtin_shufflevector(v[0], v[1], __VA_ARGS__)
#endif
#define LANES (16 / PARTS)

/* The 16 channels at x[at] (float32, or bfloat16 bits widened exactly) into v[0..PARTS). */
static inline __attribute__((always_inline)) void load16(f32xP *v, const void *x, int64_t at, const int bf16) {
  if (bf16) {
    const uint16_t *h = (const uint16_t *)x + at;
    for (int k = 0; k < PARTS; ++k) {
      i32xP bits;
      for (int c = 0; c < LANES; ++c) bits[c] = (int32_t)((uint32_t)h[k * LANES + c] << 16);
      v[k] = (f32xP)bits;
    }
  } else {
    memcpy(v, (const float *)x + at, sizeof(f32xP) * PARTS);
  }
}

/* space_channel_pool_row for C = 16 (the agents' first pool): the spatial maxima and their indices in registers,
 * the same winners. */
static inline __attribute__((always_inline)) void space_channel_pool_row16(
    const void *x, void *y, int32_t *arg, int64_t r, int64_t H, int64_t W, int64_t Ho, int64_t Wo, int64_t Co,
    int64_t kh, int64_t kw, int64_t sh, int64_t sw, int64_t ph, int64_t pw, int64_t kc, int64_t sc, int64_t pc,
    const int bf16) {
  const int64_t C = 16, b = r / (Ho * Wo), oh = (r / Wo) % Ho, ow = r % Wo;
  int64_t h0 = oh * sh - ph, w0 = ow * sw - pw;
  const int64_t h1 = h0 + kh < H ? h0 + kh : H, w1 = w0 + kw < W ? w0 + kw : W;
  h0 = h0 < 0 ? 0 : h0;
  w0 = w0 < 0 ? 0 : w0;
  const int64_t base = b * H * W * C;
  i32xP lane[PARTS];
  for (int k = 0; k < PARTS; ++k)
    for (int c = 0; c < LANES; ++c) lane[k][c] = k * LANES + c;
  int32_t at = (int32_t)((h0 * W + w0) * C);
  f32xP m[PARTS], v[PARTS];
  i32xP a[PARTS];
  load16(m, x, base + at, bf16);
  for (int k = 0; k < PARTS; ++k) a[k] = lane[k] + at;
  for (int64_t ih = h0; ih < h1; ++ih) {
    for (int64_t iw = ih == h0 ? w0 + 1 : w0; iw < w1; ++iw) {
      at = (int32_t)((ih * W + iw) * C);
      load16(v, x, base + at, bf16);
      for (int k = 0; k < PARTS; ++k) {
        const i32xP take = (v[k] > m[k]) | (v[k] != v[k]); /* -1 where v wins (the first maximum, or a NaN) */
        m[k] = (f32xP)(((i32xP)v[k] & take) | ((i32xP)m[k] & ~take));
        a[k] = ((lane[k] + at) & take) | (a[k] & ~take);
      }
    }
  }
  if (kc == 3 && sc == 2 && pc == 1 && Co == 8) {
    /* the agents' channel windows {2o - 1, 2o, 2o + 1} as three shuffles, in registers (window 0 starts at
     * channel 0, so its "left" lane repeats channel 0); the later channel wins if larger, or a NaN */
    f32x8 best = SHUFFLE16(m, 0, 1, 3, 5, 7, 9, 11, 13);
    i32x8 won = SHUFFLE16(a, 0, 1, 3, 5, 7, 9, 11, 13);
    const f32x8 mid = SHUFFLE16(m, 0, 2, 4, 6, 8, 10, 12, 14), right = SHUFFLE16(m, 1, 3, 5, 7, 9, 11, 13, 15);
    i32x8 take = (mid > best) | (mid != mid);
    best = (f32x8)(((i32x8)mid & take) | ((i32x8)best & ~take));
    won = (SHUFFLE16(a, 0, 2, 4, 6, 8, 10, 12, 14) & take) | (won & ~take);
    take = (right > best) | (right != right);
    best = (f32x8)(((i32x8)right & take) | ((i32x8)best & ~take));
    won = (SHUFFLE16(a, 1, 3, 5, 7, 9, 11, 13, 15) & take) | (won & ~take);
    memcpy(arg + r * 8, &won, sizeof(won));
    if (bf16) { /* a winner widened from bfloat16 bits narrows back exactly */
      const i32x8 bits = (i32x8)best >> 16;
      for (int o = 0; o < 8; ++o) ((uint16_t *)y)[r * 8 + o] = (uint16_t)bits[o];
    } else {
      memcpy((float *)y + r * 8, &best, sizeof(best));
    }
    return;
  }
  float mc[16];
  int32_t ac[16];
  memcpy(mc, m, sizeof(mc));
  memcpy(ac, a, sizeof(ac));
  CHANNEL_WINDOWS(mc, ac, (const uint16_t *)x + base)
}

int rm_space_channel_pool_forward(const void *x, void *y, int32_t *arg, int64_t B, int64_t H, int64_t W, int64_t C,
                                  int64_t Ho, int64_t Wo, int64_t Co, int64_t kh, int64_t kw, int64_t sh,
                                  int64_t sw, int64_t ph, int64_t pw, int64_t kc, int64_t sc, int64_t pc, int bf16,
                                  int threads) {
  if (C > POOL_MAX_C) return 1;
#pragma omp parallel for num_threads(threads) schedule(static)
  for (int64_t r = 0; r < B * Ho * Wo; ++r) {
    /* the agents' first pool (16 channels) with its channel count known to the compiler: one vector per pixel */
    if (bf16 && C == 16)
      space_channel_pool_row16(x, y, arg, r, H, W, Ho, Wo, Co, kh, kw, sh, sw, ph, pw, kc, sc, pc, 1);
    else if (C == 16)
      space_channel_pool_row16(x, y, arg, r, H, W, Ho, Wo, Co, kh, kw, sh, sw, ph, pw, kc, sc, pc, 0);
    else if (bf16)
      space_channel_pool_row(x, y, arg, r, H, W, C, Ho, Wo, Co, kh, kw, sh, sw, ph, pw, kc, sc, pc, 1);
    else
      space_channel_pool_row(x, y, arg, r, H, W, C, Ho, Wo, Co, kh, kw, sh, sw, ph, pw, kc, sc, pc, 0);
  }
  return 0;
}

/* dx (B, in_size) = the sum of dy (B, out_size) at each output's winner arg, zeros elsewhere (written whole), one
 * sample per thread at a time. bf16: dy and dx hold bfloat16 bits, each dx summed in float32 and rounded once.
 * Returns 0, or 1 when the float32 row of a bf16 sample could not be allocated. */
int rm_space_channel_pool_backward(const void *dy, void *dx, const int32_t *arg, int64_t B, int64_t in_size,
                                   int64_t out_size, int bf16, int threads) {
  int failed = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
  {
    float *row = bf16 ? malloc(sizeof(float) * (size_t)in_size) : NULL;
    failed = bf16 && row == NULL;
#pragma omp for schedule(static)
    for (int64_t b = 0; b < B; ++b) {
      if (failed) continue;
      float *acc = bf16 ? row : (float *)dx + b * in_size;
      memset(acc, 0, sizeof(float) * (size_t)in_size);
      const int32_t *ab = arg + b * out_size;
      if (bf16) {
        const uint16_t *dyb = (const uint16_t *)dy + b * out_size;
        for (int64_t j = 0; j < out_size; ++j) acc[ab[j]] += bf16_to_float(dyb[j]);
        uint16_t *dxb = (uint16_t *)dx + b * in_size;
        for (int64_t i = 0; i < in_size; ++i) dxb[i] = float_to_bf16(acc[i]);
      } else {
        const float *dyb = (const float *)dy + b * out_size;
        for (int64_t j = 0; j < out_size; ++j) acc[ab[j]] += dyb[j];
      }
    }
    free(row);
  }
  return failed;
}

/* ------------------------------------------------------------------------- convolution + pool weight gradient */

#define WGRAD_BLOCK 8   /* samples per partial sum: the result does not depend on the thread count */

/* The partial sums of `blocks` blocks of samples, `per` floats each, added into the first block in block order
 * (the same bits whatever the thread count that computed them). */
static void sum_blocks_in_order(float *part, int64_t blocks, int64_t per) {
  for (int64_t k = 1; k < blocks; ++k) {
    const float *src = part + k * per;
    for (int64_t i = 0; i < per; ++i) part[i] += src[i];
  }
}
#define WGRAD_ROW 32    /* floats per kernel row (KW * Ci of them used) in the partial sums: 2 AVX-512 vectors */
#define WGRAD_MAX_KH 16 /* kernel rows handled (with AVX-512 all held in registers in one pass) */

/* Kernel rows whose WGRAD_ROW floats of sums channel_patches keeps in registers in one pass over the winners: all
 * of them in AVX-512's 32 registers (2 each); 3 in 12 of the 16 AVX2 registers (4 each) otherwise. */
#if defined(__AVX512F__)
#define WGRAD_ROWS_PER_PASS WGRAD_MAX_KH
#else
#define WGRAD_ROWS_PER_PASS 3
#endif
#define ROW_VECTORS (WGRAD_ROW / LANES)

/* The patches of one output channel's winners (offsets into the bordered image xf, weights g), summed into that
 * channel's KH rows of partial sums ar: the sums of WGRAD_ROWS_PER_PASS rows stay in registers over the winners
 * (KH, a constant where inlined for the agents' 7, unrolls). */
static inline __attribute__((always_inline)) void channel_patches(f32xP *ar, const float *xf, const float *g,
                                                                  const int32_t *off, int64_t n, int64_t row_stride,
                                                                  const int64_t KH) {
  for (int64_t k0 = 0; k0 < KH; k0 += WGRAD_ROWS_PER_PASS) {
    const int64_t rows = KH - k0 < WGRAD_ROWS_PER_PASS ? KH - k0 : WGRAD_ROWS_PER_PASS;
    f32xP s[ROW_VECTORS * WGRAD_ROWS_PER_PASS];
    for (int64_t r = 0; r < ROW_VECTORS * rows; ++r) s[r] = ar[ROW_VECTORS * k0 + r];
    for (int64_t e = 0; e < n; ++e) {
      const float *xr = xf + off[e] + k0 * row_stride;
      const float ge = g[e];
      for (int64_t kh = 0; kh < rows; ++kh)
        for (int64_t u = 0; u < ROW_VECTORS; ++u) {
          f32xP xv;
          memcpy(&xv, xr + kh * row_stride + u * LANES, sizeof(xv));
          s[ROW_VECTORS * kh + u] += ge * xv;
        }
    }
    for (int64_t r = 0; r < ROW_VECTORS * rows; ++r) ar[ROW_VECTORS * k0 + r] = s[r];
  }
}

/* One sample's share: its winners sorted by channel (a counting sort into g, off), then each channel's patches
 * summed (channel_patches) into acc, and the gradients into bacc. Inline, so that the agents' sizes compile to
 * constants (Cz and Wz decode arg: no integer division at run time). */
static inline __attribute__((always_inline)) void wgrad_sample(float *acc, float *bacc, const float *xf, float *g,
                                                                int32_t *off, float *tg, int32_t *ta,
                                                                int64_t *count, const void *dy,
                                                                const int32_t *ab, int64_t at, int64_t n_out,
                                                                int64_t row_stride, int64_t Ci, const int64_t Wz,
                                                                const int64_t Cz, const int64_t KH, const int64_t s,
                                                                const int bf16) {
  /* the winners with a nonzero gradient (the ReLU after the pool zeroes about half), compacted without a branch
   * into (ta, tg), then sorted by channel into (off, g) */
  int64_t n = 0;
  for (int64_t j = 0; j < n_out; ++j) {
    const float gj = bf16 ? bf16_to_float(((const uint16_t *)dy)[at + j]) : ((const float *)dy)[at + j];
    ta[n] = ab[j];
    tg[n] = gj;
    n += gj != 0.0f;
  }
  for (int64_t c = 0; c <= Cz; ++c) count[c] = 0;
  for (int64_t i = 0; i < n; ++i) ++count[ta[i] % Cz + 1];
  for (int64_t c = 0; c < Cz; ++c) count[c + 1] += count[c];
  for (int64_t i = 0; i < n; ++i) {
    const int64_t a = ta[i], c = a % Cz, hw = a / Cz, h = hw / Wz, w = hw % Wz;
    const int64_t e = count[c]++;
    g[e] = tg[i];
    off[e] = (int32_t)(s * h * row_stride + s * w * Ci); /* the patch's top-left in the bordered image */
    bacc[c] += tg[i];
  }
  /* count[c] is now the end of channel c's winners */
  for (int64_t c = 0, e0 = 0; c < Cz; e0 = count[c], ++c)
    channel_patches((f32xP *)(acc + c * KH * WGRAD_ROW), xf, g + e0, off + e0, count[c] - e0, row_stride, KH);
}

/* One sample's uint8 pixels (H, W, Ci) as floats into the interior of a zero-bordered (H + 2p, W + 2p, Ci) image. */
static inline void pixels_as_floats(float *xf, const uint8_t *xb, int64_t H, int64_t W, int64_t Ci, int64_t p) {
  const int64_t Wp = W + 2 * p;
  for (int64_t h = 0; h < H; ++h) {
    float *row = xf + ((h + p) * Wp + p) * Ci;
#pragma omp simd
    for (int64_t t = 0; t < W * Ci; ++t) row[t] = (float)xb[h * W * Ci + t];
  }
}

/* The weight and bias gradients of z = conv(x, W) + b (kernel KH x KW, stride s, padding p on both axes)
 * followed by a max-pool whose winners are arg (per pool output, the position (h * Wz + w) * Cz + c in z), from
 * the pool's output gradient dy, without forming z's gradient (zero but at the winners): dw[c, kh, kw, ci] =
 * sum over the pool outputs z[h, w, c] won of dy * x[s h - p + kh, s w - p + kw, ci], db[c] = the sum of those dy.
 * Each sample's pixels are first widened to float32 with a zero border of p, so that every kernel row of a patch
 * is KW * Ci <= 32 contiguous floats (two vectors) wherever the patch is; its winners are then sorted by channel,
 * and each channel's patches summed with the partial sums in registers.
 * x: (B, H, W, Ci) uint8 pixels; dy, arg: (B, n_out), dy bfloat16 bits or float32; dw (Cz, KH, KW, Ci) and db (Cz)
 * float32, overwritten. Blocks of WGRAD_BLOCK samples are summed apart and then in order. Returns 0, 1 when
 * memory could not be allocated, 2 when KW * Ci > 32, KH > 16 or Cz > 256. */
int rm_conv_pool_weight_grad(const void *dy, const int32_t *arg, const uint8_t *x, float *dw, float *db, int64_t B,
                             int64_t n_out, int64_t H, int64_t W, int64_t Ci, int64_t Wz, int64_t Cz, int64_t KH,
                             int64_t KW, int64_t s, int64_t p, int bf16, int threads) {
  const int64_t L = KW * Ci;
  if (L > WGRAD_ROW || KH > WGRAD_MAX_KH || Cz > POOL_MAX_C) return 2;
  const int64_t Hp = H + 2 * p, Wp = W + 2 * p, img = Hp * Wp * Ci + WGRAD_ROW; /* + a vector read past the end */
  /* per block: the weight sums, then the bias sums padded to whole vectors (every block's sums stay 64-byte aligned) */
  const int64_t per = Cz * KH * WGRAD_ROW + (Cz + 15) / 16 * 16, blocks = (B + WGRAD_BLOCK - 1) / WGRAD_BLOCK;
  float *part = aligned_alloc(64, sizeof(float) * (size_t)((blocks * per + 15) / 16 * 16));
  if (part == NULL) return 1;
  memset(part, 0, sizeof(float) * (size_t)(blocks * per));
  int failed = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
  {
    float *xf = calloc((size_t)img, sizeof(float)); /* the border stays zero */
    float *g = malloc(sizeof(float) * (size_t)(2 * n_out)); /* the sorted gradients, then the compacted ones */
    int32_t *off = malloc(sizeof(int32_t) * (size_t)(2 * n_out)); /* the sorted offsets, then the winners */
    failed = xf == NULL || g == NULL || off == NULL;
    int64_t count[POOL_MAX_C + 1];
#pragma omp for schedule(static)
    for (int64_t k = 0; k < blocks; ++k) {
      if (failed) continue;
      float *acc = part + k * per, *bacc = acc + Cz * KH * WGRAD_ROW;
      const int64_t b1 = (k + 1) * WGRAD_BLOCK < B ? (k + 1) * WGRAD_BLOCK : B;
      for (int64_t b = k * WGRAD_BLOCK; b < b1; ++b) {
        pixels_as_floats(xf, x + b * H * W * Ci, H, W, Ci, p);
        const int64_t at = b * n_out;
        float *tg = g + n_out;
        int32_t *ta = off + n_out;
        if (Cz == 16 && Wz == 42 && KH == 7 && s == 2) /* the agents' stem: no integer division at run time */
          wgrad_sample(acc, bacc, xf, g, off, tg, ta, count, dy, arg + at, at, n_out, Wp * Ci, Ci, 42, 16, 7, 2, bf16);
        else
          wgrad_sample(acc, bacc, xf, g, off, tg, ta, count, dy, arg + at, at, n_out, Wp * Ci, Ci, Wz, Cz, KH, s, bf16);
      }
    }
    free(xf);
    free(g);
    free(off);
  }
  if (failed) {
    free(part);
    return 1;
  }
  sum_blocks_in_order(part, blocks, per);
  for (int64_t c = 0; c < Cz; ++c)
    for (int64_t kh = 0; kh < KH; ++kh)
      memcpy(dw + (c * KH + kh) * L, part + (c * KH + kh) * WGRAD_ROW, sizeof(float) * (size_t)L);
  memcpy(db, part + Cz * KH * WGRAD_ROW, sizeof(float) * (size_t)Cz);
  free(part);
  return 0;
}

/* ------------------------------------------------------------------- the stem's convolution and pool, forward */

#define STEM_BLOCK 6      /* output pixels of a row computed together (their 16 channels held in registers) */
#define STEM_MAX_TAPS 512 /* KH * KW * Ci handled */

/* z[n] (16 channels each) of n consecutive output pixels of one row: bias + the sum over the taps (ky, kx, ci),
 * in that order, of pixel x tap weight. row: the padded image at the first pixel's window, its top-left tap. */
static inline __attribute__((always_inline)) void stem_pixels(float *z, const float *row, const f32xP *wt,
                                                                const f32xP *bias, int64_t rowstride, int64_t KH,
                                                                int64_t L, int64_t step, const int n) {
  f32xP acc[STEM_BLOCK][PARTS];
  for (int q = 0; q < n; ++q)
    for (int k = 0; k < PARTS; ++k) acc[q][k] = bias[k];
  for (int64_t ky = 0; ky < KH; ++ky) {
    const float *x = row + ky * rowstride;
    const f32xP *w = wt + ky * L * PARTS;
    for (int64_t t = 0; t < L; ++t) { /* t = kx * Ci + ci: contiguous in the padded image */
      for (int q = 0; q < n; ++q) {
        const float v = x[q * step + t];
        for (int k = 0; k < PARTS; ++k) acc[q][k] += v * w[t * PARTS + k];
      }
    }
  }
  for (int q = 0; q < n; ++q) memcpy(z + q * 16, acc[q], sizeof(acc[q]));
}

/* y, arg = the (channel, space) pool of conv(x, w, bias) for 16 output channels, float32, one sample at a time:
 * its convolution (Hz, Wz, 16) is computed into a per-thread buffer that stays in the cache and pooled from there,
 * with space_channel_pool_row16's winners (arg: the index (h * Wz + w) * 16 + c within the sample, as
 * rm_space_channel_pool_forward gives). x: (B, H, W, Ci) uint8; w: (16, Ci, KH, KW) float32 (PyTorch's order);
 * stride s, padding p. Each output is a sum in a fixed order: the same bits on any number of threads. Returns 0,
 * 1 when memory could not be allocated, 2 when KH * KW * Ci > STEM_MAX_TAPS. */
int rm_conv_pool_forward(const uint8_t *x, const float *w, const float *bias, float *y, int32_t *arg, int64_t B,
                         int64_t H, int64_t W, int64_t Ci, int64_t KH, int64_t KW, int64_t s, int64_t p,
                         int64_t Hz, int64_t Wz, int64_t Ho, int64_t Wo, int64_t Co, int64_t kh, int64_t kw,
                         int64_t sh, int64_t sw, int64_t ph, int64_t pw, int64_t kc, int64_t sc, int64_t pc,
                         int threads) {
  const int64_t L = KW * Ci, taps = KH * L;
  if (taps > STEM_MAX_TAPS) return 2;
  f32xP wt[STEM_MAX_TAPS * PARTS], b16[PARTS]; /* the weights as (KH, KW, Ci) taps of 16 channels */
  for (int64_t ky = 0; ky < KH; ++ky)
    for (int64_t kx = 0; kx < KW; ++kx)
      for (int64_t ci = 0; ci < Ci; ++ci)
        for (int64_t co = 0; co < 16; ++co)
          wt[((ky * KW + kx) * Ci + ci) * PARTS + co / LANES][co % LANES] = w[((co * Ci + ci) * KH + ky) * KW + kx];
  for (int64_t co = 0; co < 16; ++co) b16[co / LANES][co % LANES] = bias[co];
  const int64_t Wp = W + 2 * p, img = (H + 2 * p) * Wp * Ci, per_out = Ho * Wo * Co;
  int failed = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
  {
    float *xf = calloc((size_t)img, sizeof(float)); /* the border stays zero */
    float *z = aligned_alloc(64, sizeof(float) * (size_t)((Hz * Wz * 16 + 15) / 16 * 16));
    failed = xf == NULL || z == NULL;
#pragma omp for schedule(static)
    for (int64_t b = 0; b < B; ++b) {
      if (failed) continue;
      pixels_as_floats(xf, x + b * H * W * Ci, H, W, Ci, p);
      for (int64_t oh = 0; oh < Hz; ++oh) {
        const float *row = xf + oh * s * Wp * Ci;
        float *zr = z + oh * Wz * 16;
        int64_t ow = 0;
        for (; ow + STEM_BLOCK <= Wz; ow += STEM_BLOCK)
          stem_pixels(zr + ow * 16, row + ow * s * Ci, wt, b16, Wp * Ci, KH, L, s * Ci, STEM_BLOCK);
        for (; ow < Wz; ++ow) stem_pixels(zr + ow * 16, row + ow * s * Ci, wt, b16, Wp * Ci, KH, L, s * Ci, 1);
      }
      for (int64_t r = 0; r < Ho * Wo; ++r)
        space_channel_pool_row16(z, y + b * per_out, arg + b * per_out, r, Hz, Wz, Ho, Wo, Co, kh, kw, sh, sw, ph,
                                 pw, kc, sc, pc, 0);
    }
    free(xf);
    free(z);
  }
  return failed ? 1 : 0;
}

/* ------------------------------------------------------------------------------ pre-activation residual block */

/* y = x + conv3(relu(conv2(relu(conv1(relu(x)))))) for a channels_last x (B, H, W, C): conv1 and conv3 1x1
 * (C -> I, I -> C), conv2 3x3 with padding 1 (I -> I), each with a bias. The agents' blocks have C, I of 4 and 8:
 * PyTorch runs their seven operators (three convolutions, three ReLUs, the sum) over the whole batch one after
 * the other, each a pass through memory at a few channels per pixel; here one sample at a time goes through all
 * of them while it sits in the L1/L2 cache. The forward keeps the pre-activations a1 = conv1(relu(x)) and
 * a2 = conv2(relu(a1)), (B, H, W, I) each, for the backward. */

#define RES_MAX_C 16 /* channels (C and I) handled */

/* The weight and bias gradients' partial sums of a block of samples, RES_SUMS floats at s, in the loops' orders:
 * gw1[i][c], gw2t[t][i][j], gw3[c][j], then gb1, gb2, gb3. */
#define RESIDUAL_SUM_POINTERS(s)                                                                                \
  float *gw1 = (s), *gw2t = gw1 + RES_MAX_C * RES_MAX_C, *gw3 = gw2t + 9 * RES_MAX_C * RES_MAX_C;               \
  float *gb1 = gw3 + RES_MAX_C * RES_MAX_C, *gb2 = gb1 + RES_MAX_C, *gb3 = gb2 + RES_MAX_C

/* The weights in the orders the loops read (every inner loop runs over output channels):
 * w1t[c][i] = w1[i][c], w2t[t][i][j] = w2[j][i][t] (t = 3 dh + dw), w3t[j][c] = w3[c][j]. */
typedef struct {
  float w1t[RES_MAX_C * RES_MAX_C], w2t[9 * RES_MAX_C * RES_MAX_C], w3t[RES_MAX_C * RES_MAX_C];
} residual_weights;

static void residual_transpose(residual_weights *t, const float *w1, const float *w2, const float *w3, int64_t C,
                               int64_t I) {
  for (int64_t i = 0; i < I; ++i)
    for (int64_t c = 0; c < C; ++c) t->w1t[c * I + i] = w1[i * C + c], t->w3t[i * C + c] = w3[c * I + i];
  for (int64_t j = 0; j < I; ++j)
    for (int64_t i = 0; i < I; ++i)
      for (int64_t k = 0; k < 9; ++k) t->w2t[(k * I + i) * I + j] = w2[(j * I + i) * 9 + k];
}

/* w2s[k][j][i] = w2[j][i][k] (the 3x3 weights by tap, then output channel) for the input gradient's gather */
static inline void residual_w2_by_output(float *w2s, const float *w2, int64_t I) {
  for (int64_t k = 0; k < 9; ++k)
    for (int64_t j = 0; j < I; ++j)
      for (int64_t i = 0; i < I; ++i) w2s[(k * I + j) * I + i] = w2[(j * I + i) * 9 + k];
}

/* relu(a) (a NaN kept, as PyTorch's ReLU does) of one sample (H, W, I) into the interior of rp ((H + 2), (W + 2), I), whose border is zero */
static inline __attribute__((always_inline)) void relu_bordered(float *rp, const float *a, int64_t H, int64_t W,
                                                                const int64_t I) {
  for (int64_t h = 0; h < H; ++h) {
    float *row = rp + ((h + 1) * (W + 2) + 1) * I;
    const float *ar = a + h * W * I;
    for (int64_t t = 0; t < W * I; ++t) row[t] = ar[t] < 0.0f ? 0.0f : ar[t];
  }
}

/* One sample's forward; rp: (H + 2) (W + 2) I floats with a zero border. C and I are constants where inlined. */
static inline __attribute__((always_inline)) void residual_forward_sample(
    const float *x, float *y, float *a1, float *a2, float *rp, const residual_weights *t, const float *b1,
    const float *b2, const float *b3, int64_t H, int64_t W, const int64_t C, const int64_t I) {
  const int64_t N = H * W;
  for (int64_t n = 0; n < N; ++n) { /* a1 = conv1(relu(x)) */
    float acc[RES_MAX_C];
    for (int64_t i = 0; i < I; ++i) acc[i] = b1[i];
    for (int64_t c = 0; c < C; ++c) {
      const float r = x[n * C + c] < 0.0f ? 0.0f : x[n * C + c];
      for (int64_t i = 0; i < I; ++i) acc[i] += r * t->w1t[c * I + i];
    }
    for (int64_t i = 0; i < I; ++i) a1[n * I + i] = acc[i];
  }
  relu_bordered(rp, a1, H, W, I);
  for (int64_t h = 0; h < H; ++h) /* a2 = conv2(relu(a1)) */
    for (int64_t w = 0; w < W; ++w) {
      float acc[RES_MAX_C];
      for (int64_t j = 0; j < I; ++j) acc[j] = b2[j];
      for (int64_t dh = 0; dh < 3; ++dh)
        for (int64_t dw = 0; dw < 3; ++dw) {
          const float *r = rp + ((h + dh) * (W + 2) + w + dw) * I, *wt = t->w2t + (dh * 3 + dw) * I * I;
          for (int64_t i = 0; i < I; ++i)
            for (int64_t j = 0; j < I; ++j) acc[j] += r[i] * wt[i * I + j];
        }
      for (int64_t j = 0; j < I; ++j) a2[(h * W + w) * I + j] = acc[j];
    }
  for (int64_t n = 0; n < N; ++n) { /* y = x + conv3(relu(a2)) */
    float acc[RES_MAX_C];
    for (int64_t c = 0; c < C; ++c) acc[c] = x[n * C + c] + b3[c];
    for (int64_t j = 0; j < I; ++j) {
      const float r = a2[n * I + j] < 0.0f ? 0.0f : a2[n * I + j];
      for (int64_t c = 0; c < C; ++c) acc[c] += r * t->w3t[j * C + c];
    }
    for (int64_t c = 0; c < C; ++c) y[n * C + c] = acc[c];
  }
}

/* The same two passes for the agents' sizes in GCC vectors of C and of I floats (VC, VI; 4 or 8 of them): the
 * sums stay in registers, the weight-gradient sums over all of a sample's positions too (the 3x3 one a kernel
 * tap at a time), and the 3x3 convolution's input gradient is gathered from a zero-bordered g2 instead of
 * scattered. relu(v) = v & ~(v < 0) keeps a NaN, and a derivative mask ~(a <= 0) passes its gradient, as
 * PyTorch's ReLU does. */
#define LOADV(T, p) ({ T v_; memcpy(&v_, (p), sizeof(v_)); v_; })
#define STOREV(p, v) do { __typeof__(v) v_ = (v); memcpy((p), &v_, sizeof(v_)); } while (0)
#define RELUV(T, IT, v) ((T)((IT)(v) & ~(IT)((v) < 0.0f)))
#define PASSV(T, IT, g, a) ((T)((IT)(g) & ~(IT)((a) <= 0.0f)))

#define RESIDUAL_VECTOR_KERNELS(NAME, C, I, VC, VIC, VI, VII)                                                    \
  static void NAME##_forward(const float *x, float *y, float *a1, float *a2, float *rp, const residual_weights *t, \
                             const float *b1, const float *b2, const float *b3, int64_t H, int64_t W) {          \
    const int64_t N = H * W, Wp = W + 2;                                                                          \
    VI w1t[C], w2t[9 * I];                                                                                        \
    VC w3t[I];                                                                                                    \
    for (int64_t c = 0; c < C; ++c) w1t[c] = LOADV(VI, t->w1t + c * I);                                          \
    for (int64_t k = 0; k < 9 * I; ++k) w2t[k] = LOADV(VI, t->w2t + k * I);                                      \
    for (int64_t j = 0; j < I; ++j) w3t[j] = LOADV(VC, t->w3t + j * C);                                          \
    const VI b1v = LOADV(VI, b1), b2v = LOADV(VI, b2);                                                           \
    const VC b3v = LOADV(VC, b3);                                                                                 \
    for (int64_t n = 0; n < N; ++n) { /* a1 = conv1(relu(x)), and relu(a1) into the bordered rp */              \
      VI acc = b1v;                                                                                               \
      for (int64_t c = 0; c < C; ++c) acc += (x[n * C + c] < 0.0f ? 0.0f : x[n * C + c]) * w1t[c];             \
      STOREV(a1 + n * I, acc);                                                                                    \
      STOREV(rp + ((n / W + 1) * Wp + n % W + 1) * I, RELUV(VI, VII, acc));                                     \
    }                                                                                                             \
    for (int64_t h = 0; h < H; ++h)                                                                               \
      for (int64_t w = 0; w < W; ++w) { /* a2 = conv2(relu(a1)); y = x + conv3(relu(a2)) */                     \
        VI acc = b2v;                                                                                             \
        for (int64_t dh = 0; dh < 3; ++dh)                                                                        \
          for (int64_t dw = 0; dw < 3; ++dw) {                                                                    \
            const float *r = rp + ((h + dh) * Wp + w + dw) * I;                                                   \
            for (int64_t i = 0; i < I; ++i) acc += r[i] * w2t[(dh * 3 + dw) * I + i];                           \
          }                                                                                                       \
        const int64_t n = h * W + w;                                                                              \
        STOREV(a2 + n * I, acc);                                                                                  \
        const VI r2 = RELUV(VI, VII, acc);                                                                        \
        VC out = LOADV(VC, x + n * C) + b3v;                                                                      \
        for (int64_t j = 0; j < I; ++j) out += r2[j] * w3t[j];                                                  \
        STOREV(y + n * C, out);                                                                                   \
      }                                                                                                           \
  }                                                                                                               \
  static void NAME##_backward(const float *gy, const float *x, const float *a1, const float *a2, float *gx,      \
                              float *s, float *rp, float *g2p, const float *w1, const float *w2, const float *w3,  \
                              int64_t H, int64_t W) {                                                             \
    const int64_t N = H * W, Wp = W + 2;                                                                          \
    RESIDUAL_SUM_POINTERS(s);                                                                                     \
    VI w3r[C], w2s[9 * I];                                                                                        \
    VC w1r[I];                                                                                                    \
    for (int64_t c = 0; c < C; ++c) w3r[c] = LOADV(VI, w3 + c * I);                                              \
    float by_output[9 * I * I];                                                                                   \
    residual_w2_by_output(by_output, w2, I);                                                                      \
    for (int64_t k = 0; k < 9 * I; ++k) w2s[k] = LOADV(VI, by_output + k * I);                                   \
    for (int64_t i = 0; i < I; ++i) w1r[i] = LOADV(VC, w1 + i * C);                                              \
    /* through conv3: g2 = relu'(a2) (w3^T gy), into the bordered g2p; gw3[c] += gy[c] relu(a2); gb3 += gy */    \
    {                                                                                                             \
      VI sw3[C];                                                                                                  \
      VC sb3 = LOADV(VC, gb3);                                                                                    \
      for (int64_t c = 0; c < C; ++c) sw3[c] = LOADV(VI, gw3 + c * I);                                           \
      for (int64_t n = 0; n < N; ++n) {                                                                           \
        const float *g = gy + n * C;                                                                              \
        const VI a = LOADV(VI, a2 + n * I), r = RELUV(VI, VII, a);                                               \
        VI acc = g[0] * w3r[0];                                                                                   \
        for (int64_t c = 1; c < C; ++c) acc += g[c] * w3r[c];                                                   \
        for (int64_t c = 0; c < C; ++c) sw3[c] += g[c] * r;                                                     \
        sb3 += LOADV(VC, g);                                                                                      \
        STOREV(g2p + ((n / W + 1) * Wp + n % W + 1) * I, PASSV(VI, VII, acc, a));                                 \
      }                                                                                                           \
      for (int64_t c = 0; c < C; ++c) STOREV(gw3 + c * I, sw3[c]);                                              \
      STOREV(gb3, sb3);                                                                                           \
    }                                                                                                             \
    /* through conv2, the weights: gw2t[k][i] += relu(a1)[n + k][i] g2[n], a tap at a time; gb2 += g2 */        \
    relu_bordered(rp, a1, H, W, I);                                                                               \
    for (int64_t dh = 0; dh < 3; ++dh)                                                                            \
      for (int64_t dw = 0; dw < 3; ++dw) {                                                                        \
        const int64_t k = dh * 3 + dw;                                                                            \
        VI acc[I];                                                                                                \
        for (int64_t i = 0; i < I; ++i) acc[i] = LOADV(VI, gw2t + (k * I + i) * I);                              \
        for (int64_t h = 0; h < H; ++h)                                                                           \
          for (int64_t w = 0; w < W; ++w) {                                                                       \
            const VI g = LOADV(VI, g2p + ((h + 1) * Wp + w + 1) * I);                                            \
            const float *r = rp + ((h + dh) * Wp + w + dw) * I;                                                   \
            for (int64_t i = 0; i < I; ++i) acc[i] += r[i] * g;                                                 \
          }                                                                                                       \
        for (int64_t i = 0; i < I; ++i) STOREV(gw2t + (k * I + i) * I, acc[i]);                                  \
      }                                                                                                           \
    /* through conv2 to its input, gathered: g1 = relu'(a1) sum_k w2s[k]^T g2p[n - k]; then through conv1:      \
     * gx = gy + relu'(x) (w1^T g1); gw1[i] += g1[i] relu(x); gb1 += g1 */                                      \
    VI sb1 = LOADV(VI, gb1), sb2 = LOADV(VI, gb2);                                                                \
    VC sw1[I];                                                                                                    \
    for (int64_t i = 0; i < I; ++i) sw1[i] = LOADV(VC, gw1 + i * C);                                             \
    for (int64_t h = 0; h < H; ++h)                                                                               \
      for (int64_t w = 0; w < W; ++w) {                                                                           \
        const int64_t n = h * W + w;                                                                              \
        VI acc = {0};                                                                                             \
        for (int64_t dh = 0; dh < 3; ++dh)                                                                        \
          for (int64_t dw = 0; dw < 3; ++dw) {                                                                    \
            const float *g = g2p + ((h + 2 - dh) * Wp + w + 2 - dw) * I;                                          \
            for (int64_t j = 0; j < I; ++j) acc += g[j] * w2s[(dh * 3 + dw) * I + j];                           \
          }                                                                                                       \
        sb2 += LOADV(VI, g2p + ((h + 1) * Wp + w + 1) * I);                                                      \
        const VI g1 = PASSV(VI, VII, acc, LOADV(VI, a1 + n * I));                                               \
        sb1 += g1;                                                                                                \
        const VC xn = LOADV(VC, x + n * C), r = RELUV(VC, VIC, xn);                                              \
        VC back = g1[0] * w1r[0];                                                                                 \
        for (int64_t i = 1; i < I; ++i) back += g1[i] * w1r[i];                                                 \
        for (int64_t i = 0; i < I; ++i) sw1[i] += g1[i] * r;                                                    \
        STOREV(gx + n * C, LOADV(VC, gy + n * C) + PASSV(VC, VIC, back, xn));                                   \
      }                                                                                                           \
    for (int64_t i = 0; i < I; ++i) STOREV(gw1 + i * C, sw1[i]);                                                 \
    STOREV(gb1, sb1);                                                                                             \
    STOREV(gb2, sb2);                                                                                             \
  }

#define RES_SLACK 16 /* floats after each bordered scratch image (read, not used, by the AVX2 kernels) */
#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define RESIDUAL_AVX2 1

/* The agents' two blocks with AVX2 and FMA intrinsics (the vector kernels above leave half of each 8-float
 * register empty where a pixel has 4 channels, and the compiler's reassociation splits their FMAs into
 * multiplications and additions). Where a pixel has I = 4 or C = 4 channels, two pixels share one register,
 * [pixel n | pixel n + 1], and a channel's value is spread over its pixel's half by an in-lane permute; where it
 * has 8, a channel's value is broadcast to the whole register. Sums run in several chains (the FMA's latency).
 * Two horizontally adjacent pixels are computed together; the odd last one of a row computes a second, unused
 * pixel from the zero border and the next row's first values, which the scratch rows are padded for
 * (RES_SLACK). */
#define SPLAT4(v, i) _mm256_permute_ps((v), (i) * 0x55) /* element i of each half in all 4 lanes of that half */
#define LOW2(v) _mm256_permute2f128_ps((v), (v), 0x00)    /* the low half in both halves */
#define HIGH2(v) _mm256_permute2f128_ps((v), (v), 0x11)   /* the high half in both halves */
#define LOWS(a, b) _mm256_permute2f128_ps((a), (b), 0x20)  /* [low half of a | low half of b] */
#define HIGHS(a, b) _mm256_permute2f128_ps((a), (b), 0x31) /* [high half of a | high half of b] */

static inline __m256 relu8(__m256 v) { return _mm256_max_ps(_mm256_setzero_ps(), v); } /* a NaN is kept */
static inline __m256 pass8(__m256 g, __m256 a) { /* g where a > 0 (or a NaN), else 0, as PyTorch's ReLU */
  return _mm256_andnot_ps(_mm256_cmp_ps(a, _mm256_setzero_ps(), _CMP_LE_OQ), g);
}
static inline __m256 twice4(const float *p) { return _mm256_broadcast_ps((const __m128 *)p); }
static inline __m256 low4(const float *p) { return _mm256_set_m128(_mm_setzero_ps(), _mm_loadu_ps(p)); }
static inline __m256 pair_or_low(const float *p, int pair) { return pair ? _mm256_loadu_ps(p) : low4(p); }
static inline void store_pair(float *p, __m256 v, int pair) {
  if (pair)
    _mm256_storeu_ps(p, v);
  else
    _mm_storeu_ps(p, _mm256_castps256_ps128(v));
}
static inline void store_halves(float *lo, float *hi, __m256 v) {
  _mm_storeu_ps(lo, _mm256_castps256_ps128(v));
  _mm_storeu_ps(hi, _mm256_extractf128_ps(v, 1));
}
static inline void add_halves(float *p, __m256 v) { /* p[0..3] += low half + high half */
  _mm_storeu_ps(p, _mm_add_ps(_mm_loadu_ps(p), _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1))));
}
static inline void add8(float *p, __m256 v) { _mm256_storeu_ps(p, _mm256_add_ps(_mm256_loadu_ps(p), v)); }
/* acc[i] += (element i of each half of v) * w[i], i < 4 */
#define FMA_SPLAT4(acc, v, w)                                                                                   \
  do {                                                                                                          \
    acc[0] = _mm256_fmadd_ps(SPLAT4(v, 0), (w)[0], acc[0]);                                                     \
    acc[1] = _mm256_fmadd_ps(SPLAT4(v, 1), (w)[1], acc[1]);                                                     \
    acc[2] = _mm256_fmadd_ps(SPLAT4(v, 2), (w)[2], acc[2]);                                                     \
    acc[3] = _mm256_fmadd_ps(SPLAT4(v, 3), (w)[3], acc[3]);                                                     \
  } while (0)
static inline __m256 sum4(const __m256 *s) {
  return _mm256_add_ps(_mm256_add_ps(s[0], s[1]), _mm256_add_ps(s[2], s[3]));
}
/* the position of pixel (h, w) in a bordered image of rows W + 2 wide, in floats of `ch` channels */
#define AT(h, w, ch) (((h) + 1) * (W + 2) + (w) + 1) * (ch)

/* C = 8, I = 4: [pixel w | pixel w + 1] of the inner 4 channels in one register. */
static void residual84_forward(const float *x, float *y, float *a1, float *a2, float *rp,
                               const residual_weights *t, const float *b1, const float *b2, const float *b3,
                               int64_t H, int64_t W) {
  enum { C = 8, I = 4 };
  const int64_t N = H * W;
  __m256 w1[C], w2[9 * I], w3[I];
  for (int c = 0; c < C; ++c) w1[c] = twice4(t->w1t + c * I);
  for (int k = 0; k < 9 * I; ++k) w2[k] = twice4(t->w2t + k * I);
  for (int j = 0; j < I; ++j) w3[j] = _mm256_loadu_ps(t->w3t + j * C);
  const __m256 bias1 = twice4(b1), bias2 = twice4(b2), bias3 = _mm256_loadu_ps(b3), zero = _mm256_setzero_ps();
  /* a1 = conv1(relu(x)), two pixels of the flat image at a time; relu(a1) into the bordered rp */
  for (int64_t n = 0, h = 0, w = 0; n < N; n += 2) {
    const int pair = n + 1 < N;
    const __m256 x0 = relu8(_mm256_loadu_ps(x + n * C)), x1 = pair ? relu8(_mm256_loadu_ps(x + n * C + C)) : zero;
    const __m256 lo = LOWS(x0, x1), hi = HIGHS(x0, x1); /* channels 0-3, 4-7 of [n | n + 1] */
    __m256 s[4] = {bias1, zero, zero, zero}, s2[4] = {zero, zero, zero, zero};
    FMA_SPLAT4(s, lo, w1);
    FMA_SPLAT4(s2, hi, w1 + 4);
    const __m256 acc = _mm256_add_ps(sum4(s), sum4(s2)), r = relu8(acc);
    store_pair(a1 + n * I, acc, pair);
    _mm_storeu_ps(rp + AT(h, w, I), _mm256_castps256_ps128(r));
    if (++w == W) w = 0, ++h;
    if (pair) {
      _mm_storeu_ps(rp + AT(h, w, I), _mm256_extractf128_ps(r, 1));
      if (++w == W) w = 0, ++h;
    }
  }
  /* a2 = conv2(relu(a1)); y = x + conv3(relu(a2)), pixels w and w + 1 of a row */
  for (int64_t h = 0; h < H; ++h)
    for (int64_t w = 0; w < W; w += 2) {
      const int pair = w + 1 < W;
      const int64_t n = h * W + w;
      __m256 s[4] = {bias2, zero, zero, zero};
      for (int dh = 0; dh < 3; ++dh)
        for (int dw = 0; dw < 3; ++dw) {
          const __m256 r = _mm256_loadu_ps(rp + AT(h + dh - 1, w + dw - 1, I)); /* pixels w + dw - 1, w + dw */
          FMA_SPLAT4(s, r, w2 + (dh * 3 + dw) * I);
        }
      const __m256 acc = sum4(s), r2 = relu8(acc);
      store_pair(a2 + n * I, acc, pair);
      for (int p = 0; p <= pair; ++p) {
        const __m256 r = p ? HIGH2(r2) : LOW2(r2);
        __m256 o[4] = {_mm256_add_ps(_mm256_loadu_ps(x + (n + p) * C), bias3), zero, zero, zero};
        o[0] = _mm256_fmadd_ps(SPLAT4(r, 0), w3[0], o[0]);
        o[1] = _mm256_fmadd_ps(SPLAT4(r, 1), w3[1], o[1]);
        o[2] = _mm256_fmadd_ps(SPLAT4(r, 2), w3[2], o[2]);
        o[3] = _mm256_fmadd_ps(SPLAT4(r, 3), w3[3], o[3]);
        _mm256_storeu_ps(y + (n + p) * C, sum4(o));
      }
    }
}

static void residual84_backward(const float *gy, const float *x, const float *a1, const float *a2, float *gx,
                                float *s, float *rp, float *g2p, const float *w1, const float *w2,
                                const float *w3, int64_t H, int64_t W) {
  enum { C = 8, I = 4 };
  const int64_t N = H * W;
  RESIDUAL_SUM_POINTERS(s);
  const __m256 zero = _mm256_setzero_ps();
  __m256 w3c[C], w2s[9 * I], w1r[I];
  float by_output[9 * I * I];
  residual_w2_by_output(by_output, w2, I);
  for (int c = 0; c < C; ++c) w3c[c] = twice4(w3 + c * I); /* w3[c][j] */
  for (int k = 0; k < 9 * I; ++k) w2s[k] = twice4(by_output + k * I);
  for (int i = 0; i < I; ++i) w1r[i] = _mm256_loadu_ps(w1 + i * C); /* w1[i][c] */
  /* through conv3: g2 = relu'(a2) (w3^T gy) into the bordered g2p; gw3[c] += gy[c] relu(a2); gb3 += gy */
  {
    __m256 sw3[C], sb3 = zero;
    for (int c = 0; c < C; ++c) sw3[c] = zero;
    for (int64_t n = 0, h = 0, w = 0; n < N; n += 2) {
      const int pair = n + 1 < N;
      const __m256 g0 = _mm256_loadu_ps(gy + n * C), g1 = pair ? _mm256_loadu_ps(gy + n * C + C) : zero;
      const __m256 a = pair_or_low(a2 + n * I, pair), r = relu8(a);
      const __m256 lo = LOWS(g0, g1), hi = HIGHS(g0, g1);
      __m256 acc[4] = {zero, zero, zero, zero}, acc2[4] = {zero, zero, zero, zero};
      FMA_SPLAT4(acc, lo, w3c);
      FMA_SPLAT4(acc2, hi, w3c + 4);
#define SW3(c)                                                                                                  \
  sw3[c] = _mm256_fmadd_ps(SPLAT4(lo, c), r, sw3[c]), sw3[c + 4] = _mm256_fmadd_ps(SPLAT4(hi, c), r, sw3[c + 4])
      SW3(0), SW3(1), SW3(2), SW3(3);
#undef SW3
      sb3 = _mm256_add_ps(sb3, _mm256_add_ps(g0, g1));
      const __m256 g2 = pass8(_mm256_add_ps(sum4(acc), sum4(acc2)), a);
      _mm_storeu_ps(g2p + AT(h, w, I), _mm256_castps256_ps128(g2));
      if (++w == W) w = 0, ++h;
      if (pair) {
        _mm_storeu_ps(g2p + AT(h, w, I), _mm256_extractf128_ps(g2, 1));
        if (++w == W) w = 0, ++h;
      }
    }
    for (int c = 0; c < C; ++c) add_halves(gw3 + c * I, sw3[c]);
    add8(gb3, sb3);
  }
  /* through conv2, the weights: gw2t[k][i] += relu(a1)[n + k][i] g2[n], a tap at a time. The odd last pixel's
   * partner has g2 = 0 (the border). */
  relu_bordered(rp, a1, H, W, I);
  for (int dh = 0; dh < 3; ++dh)
    for (int dw = 0; dw < 3; ++dw) {
      __m256 acc[4] = {zero, zero, zero, zero};
      for (int64_t h = 0; h < H; ++h)
        for (int64_t w = 0; w < W; w += 2) {
          const __m256 g = _mm256_loadu_ps(g2p + AT(h, w, I)), r = _mm256_loadu_ps(rp + AT(h + dh - 1, w + dw - 1, I));
          acc[0] = _mm256_fmadd_ps(SPLAT4(r, 0), g, acc[0]);
          acc[1] = _mm256_fmadd_ps(SPLAT4(r, 1), g, acc[1]);
          acc[2] = _mm256_fmadd_ps(SPLAT4(r, 2), g, acc[2]);
          acc[3] = _mm256_fmadd_ps(SPLAT4(r, 3), g, acc[3]);
        }
      for (int i = 0; i < I; ++i) add_halves(gw2t + ((dh * 3 + dw) * I + i) * I, acc[i]);
    }
  /* through conv2 to its input, gathered: g1 = relu'(a1) sum_k w2s[k]^T g2[n - k]; then through conv1:
   * gx = gy + relu'(x) (w1^T g1); gw1[i] += g1[i] relu(x); gb1 += g1; gb2 += g2 */
  __m256 sb1 = zero, sb2 = zero, sw1[I];
  for (int i = 0; i < I; ++i) sw1[i] = zero;
  for (int64_t h = 0; h < H; ++h)
    for (int64_t w = 0; w < W; w += 2) {
      const int pair = w + 1 < W;
      const int64_t n = h * W + w;
      __m256 acc[4] = {zero, zero, zero, zero};
      for (int dh = 0; dh < 3; ++dh)
        for (int dw = 0; dw < 3; ++dw) {
          const __m256 g = _mm256_loadu_ps(g2p + AT(h + 1 - dh, w + 1 - dw, I));
          FMA_SPLAT4(acc, g, w2s + (dh * 3 + dw) * I);
        }
      sb2 = _mm256_add_ps(sb2, _mm256_loadu_ps(g2p + AT(h, w, I))); /* the partner of an odd last pixel: 0 */
      const __m256 g1 = pass8(sum4(acc), pair_or_low(a1 + n * I, pair)); /* no partner: 0 */
      sb1 = _mm256_add_ps(sb1, g1);
      for (int p = 0; p <= pair; ++p) {
        const __m256 g = p ? HIGH2(g1) : LOW2(g1), xn = _mm256_loadu_ps(x + (n + p) * C), r = relu8(xn);
        __m256 back[4] = {zero, zero, zero, zero};
        FMA_SPLAT4(back, g, w1r);
        sw1[0] = _mm256_fmadd_ps(SPLAT4(g, 0), r, sw1[0]);
        sw1[1] = _mm256_fmadd_ps(SPLAT4(g, 1), r, sw1[1]);
        sw1[2] = _mm256_fmadd_ps(SPLAT4(g, 2), r, sw1[2]);
        sw1[3] = _mm256_fmadd_ps(SPLAT4(g, 3), r, sw1[3]);
        _mm256_storeu_ps(gx + (n + p) * C, _mm256_add_ps(_mm256_loadu_ps(gy + (n + p) * C), pass8(sum4(back), xn)));
      }
    }
  for (int i = 0; i < I; ++i) add8(gw1 + i * C, sw1[i]);
  add_halves(gb1, sb1);
  add_halves(gb2, sb2);
}

/* C = 4, I = 8: a pixel's inner channels fill a register; its 4 outer channels share one with its neighbour's. */
/* s0[i % 4] += p[i] w[i] (p[i] broadcast from memory) and s1[i % 4] += v[i] w[i] (v[i] spread by permutes),
 * i < 8: two pixels' sums, each weight loaded once for both (the empty asm keeps it in its register, where the
 * compiler would make it a memory operand of both FMAs); half the values from the load port, half from the
 * shuffle units. */
#define FMA_PAIR8_STEP(s0, s1, p, half, i, j, w)                                                                \
  do {                                                                                                          \
    __m256 w_ = (w)[i];                                                                                         \
    __asm__("" : "+x"(w_));                                                                                     \
    s0[j] = _mm256_fmadd_ps(_mm256_broadcast_ss((p) + (i)), w_, s0[j]);                                         \
    s1[j] = _mm256_fmadd_ps(SPLAT4(half, j), w_, s1[j]);                                                        \
  } while (0)
#define FMA_PAIR8(s0, s1, p, v, w)                                                                              \
  do {                                                                                                          \
    const __m256 lo_ = LOW2(v), hi_ = HIGH2(v);                                                                 \
    FMA_PAIR8_STEP(s0, s1, p, lo_, 0, 0, w);                                                                    \
    FMA_PAIR8_STEP(s0, s1, p, lo_, 1, 1, w);                                                                    \
    FMA_PAIR8_STEP(s0, s1, p, lo_, 2, 2, w);                                                                    \
    FMA_PAIR8_STEP(s0, s1, p, lo_, 3, 3, w);                                                                    \
    FMA_PAIR8_STEP(s0, s1, p, hi_, 4, 0, w);                                                                    \
    FMA_PAIR8_STEP(s0, s1, p, hi_, 5, 1, w);                                                                    \
    FMA_PAIR8_STEP(s0, s1, p, hi_, 6, 2, w);                                                                    \
    FMA_PAIR8_STEP(s0, s1, p, hi_, 7, 3, w);                                                                    \
  } while (0)

static void residual48_forward(const float *x, float *y, float *a1, float *a2, float *rp,
                               const residual_weights *t, const float *b1, const float *b2, const float *b3,
                               int64_t H, int64_t W) {
  enum { C = 4, I = 8 };
  const int64_t N = H * W;
  __m256 w1[C], w2[9 * I], w3[I];
  for (int c = 0; c < C; ++c) w1[c] = _mm256_loadu_ps(t->w1t + c * I);
  for (int k = 0; k < 9 * I; ++k) w2[k] = _mm256_loadu_ps(t->w2t + k * I);
  for (int j = 0; j < I; ++j) w3[j] = twice4(t->w3t + j * C);
  const __m256 bias1 = _mm256_loadu_ps(b1), bias2 = _mm256_loadu_ps(b2), bias3 = twice4(b3);
  const __m256 zero = _mm256_setzero_ps();
  /* a1 = conv1(relu(x)), two pixels of the flat image at a time; relu(a1) into the bordered rp */
  for (int64_t n = 0, h = 0, w = 0; n < N; n += 2) {
    const int pair = n + 1 < N;
    const __m256 r = relu8(pair_or_low(x + n * C, pair)); /* [x_n | x_n+1] */
    for (int p = 0; p <= pair; ++p) {
      const __m256 v = p ? HIGH2(r) : LOW2(r);
      __m256 s[4] = {bias1, zero, zero, zero};
      FMA_SPLAT4(s, v, w1);
      const __m256 acc = sum4(s);
      _mm256_storeu_ps(a1 + (n + p) * I, acc);
      _mm256_storeu_ps(rp + AT(h, w, I), relu8(acc));
      if (++w == W) w = 0, ++h;
    }
  }
  /* a2 = conv2(relu(a1)); y = x + conv3(relu(a2)), pixels w and w + 1 of a row */
  for (int64_t h = 0; h < H; ++h)
    for (int64_t w = 0; w < W; w += 2) {
      const int pair = w + 1 < W;
      const int64_t n = h * W + w;
      __m256 s0[4] = {bias2, zero, zero, zero}, s1[4] = {bias2, zero, zero, zero};
      for (int dh = 0; dh < 3; ++dh)
        for (int dw = 0; dw < 3; ++dw) {
          const float *r = rp + AT(h + dh - 1, w + dw - 1, I); /* pixel w + dw - 1, then its right neighbour */
          const __m256 *wk = w2 + (dh * 3 + dw) * I;
          FMA_PAIR8(s0, s1, r, _mm256_loadu_ps(r + I), wk);
        }
      const __m256 acc0 = sum4(s0), acc1 = sum4(s1);
      _mm256_storeu_ps(a2 + n * I, acc0);
      if (pair) _mm256_storeu_ps(a2 + n * I + I, acc1);
      const __m256 r0 = relu8(acc0), r1 = relu8(acc1), lo = LOWS(r0, r1), hi = HIGHS(r0, r1);
      __m256 o[4] = {_mm256_add_ps(pair_or_low(x + n * C, pair), bias3), zero, zero, zero};
      FMA_SPLAT4(o, lo, w3);
      FMA_SPLAT4(o, hi, w3 + 4);
      store_pair(y + n * C, sum4(o), pair);
    }
}

static void residual48_backward(const float *gy, const float *x, const float *a1, const float *a2, float *gx,
                                float *s, float *rp, float *g2p, const float *w1, const float *w2,
                                const float *w3, int64_t H, int64_t W) {
  enum { C = 4, I = 8 };
  const int64_t N = H * W;
  RESIDUAL_SUM_POINTERS(s);
  const __m256 zero = _mm256_setzero_ps();
  __m256 w3r[C], w2s[9 * I], w1c[I];
  float by_output[9 * I * I];
  residual_w2_by_output(by_output, w2, I);
  for (int c = 0; c < C; ++c) w3r[c] = _mm256_loadu_ps(w3 + c * I); /* w3[c][j] */
  for (int k = 0; k < 9 * I; ++k) w2s[k] = _mm256_loadu_ps(by_output + k * I);
  for (int i = 0; i < I; ++i) w1c[i] = twice4(w1 + i * C); /* w1[i][c] */
  /* through conv3: g2 = relu'(a2) (w3^T gy) into the bordered g2p; gw3[c] += gy[c] relu(a2); gb3 += gy */
  {
    __m256 sw3[C], sb3 = zero;
    for (int c = 0; c < C; ++c) sw3[c] = zero;
    for (int64_t n = 0, h = 0, w = 0; n < N; n += 2) {
      const int pair = n + 1 < N;
      const __m256 g = pair_or_low(gy + n * C, pair); /* [gy_n | gy_n+1] */
      sb3 = _mm256_add_ps(sb3, g);
      for (int p = 0; p <= pair; ++p) {
        const __m256 v = p ? HIGH2(g) : LOW2(g), a = _mm256_loadu_ps(a2 + (n + p) * I), r = relu8(a);
        __m256 acc[4] = {zero, zero, zero, zero};
        FMA_SPLAT4(acc, v, w3r);
        sw3[0] = _mm256_fmadd_ps(SPLAT4(v, 0), r, sw3[0]);
        sw3[1] = _mm256_fmadd_ps(SPLAT4(v, 1), r, sw3[1]);
        sw3[2] = _mm256_fmadd_ps(SPLAT4(v, 2), r, sw3[2]);
        sw3[3] = _mm256_fmadd_ps(SPLAT4(v, 3), r, sw3[3]);
        _mm256_storeu_ps(g2p + AT(h, w, I), pass8(sum4(acc), a));
        if (++w == W) w = 0, ++h;
      }
    }
    for (int c = 0; c < C; ++c) add8(gw3 + c * I, sw3[c]);
    add_halves(gb3, sb3);
  }
  /* through conv2, the weights: gw2t[k][i] += relu(a1)[n + k][i] g2[n], a tap at a time */
  relu_bordered(rp, a1, H, W, I);
  for (int dh = 0; dh < 3; ++dh)
    for (int dw = 0; dw < 3; ++dw) {
      __m256 acc[I];
      for (int i = 0; i < I; ++i) acc[i] = zero;
      for (int64_t h = 0; h < H; ++h)
        for (int64_t w = 0; w < W; ++w) {
          const __m256 g = _mm256_loadu_ps(g2p + AT(h, w, I));
          const __m256 r = _mm256_loadu_ps(rp + AT(h + dh - 1, w + dw - 1, I)), lo = LOW2(r);
          const float *rs = rp + AT(h + dh - 1, w + dw - 1, I);
          acc[0] = _mm256_fmadd_ps(SPLAT4(lo, 0), g, acc[0]);
          acc[1] = _mm256_fmadd_ps(SPLAT4(lo, 1), g, acc[1]);
          acc[2] = _mm256_fmadd_ps(SPLAT4(lo, 2), g, acc[2]);
          acc[3] = _mm256_fmadd_ps(SPLAT4(lo, 3), g, acc[3]);
          acc[4] = _mm256_fmadd_ps(_mm256_broadcast_ss(rs + 4), g, acc[4]);
          acc[5] = _mm256_fmadd_ps(_mm256_broadcast_ss(rs + 5), g, acc[5]);
          acc[6] = _mm256_fmadd_ps(_mm256_broadcast_ss(rs + 6), g, acc[6]);
          acc[7] = _mm256_fmadd_ps(_mm256_broadcast_ss(rs + 7), g, acc[7]);
        }
      for (int i = 0; i < I; ++i) add8(gw2t + ((dh * 3 + dw) * I + i) * I, acc[i]);
    }
  /* through conv2 to its input, gathered: g1 = relu'(a1) sum_k w2s[k]^T g2[n - k]; then through conv1:
   * gx = gy + relu'(x) (w1^T g1); gw1[i] += g1[i] relu(x); gb1 += g1; gb2 += g2 */
  __m256 sb1 = zero, sb2 = zero, sw1[I];
  for (int i = 0; i < I; ++i) sw1[i] = zero;
  for (int64_t h = 0; h < H; ++h)
    for (int64_t w = 0; w < W; w += 2) {
      const int pair = w + 1 < W;
      const int64_t n = h * W + w;
      __m256 s0[4] = {zero, zero, zero, zero}, s1[4] = {zero, zero, zero, zero};
      for (int dh = 0; dh < 3; ++dh)
        for (int dw = 0; dw < 3; ++dw) {
          const float *g = g2p + AT(h + 1 - dh, w + 1 - dw, I); /* pixel w + 1 - dw, then its right neighbour */
          const __m256 *wk = w2s + (dh * 3 + dw) * I;
          FMA_PAIR8(s0, s1, g, _mm256_loadu_ps(g + I), wk);
        }
      const __m256 g1a = pass8(sum4(s0), _mm256_loadu_ps(a1 + n * I));
      const __m256 g1b = pair ? pass8(sum4(s1), _mm256_loadu_ps(a1 + n * I + I)) : zero;
      sb1 = _mm256_add_ps(sb1, _mm256_add_ps(g1a, g1b));
      sb2 = _mm256_add_ps(sb2, _mm256_add_ps(_mm256_loadu_ps(g2p + AT(h, w, I)),
                                             _mm256_loadu_ps(g2p + AT(h, w, I) + I))); /* no partner: the border */
      const __m256 xn = pair_or_low(x + n * C, pair), r = relu8(xn), lo = LOWS(g1a, g1b), hi = HIGHS(g1a, g1b);
      __m256 back[4] = {zero, zero, zero, zero};
      FMA_SPLAT4(back, lo, w1c);
      FMA_SPLAT4(back, hi, w1c + 4);
#define SW1(i)                                                                                                  \
  sw1[i] = _mm256_fmadd_ps(SPLAT4(lo, i), r, sw1[i]), sw1[i + 4] = _mm256_fmadd_ps(SPLAT4(hi, i), r, sw1[i + 4])
      SW1(0), SW1(1), SW1(2), SW1(3);
#undef SW1
      store_pair(gx + n * C, _mm256_add_ps(pair_or_low(gy + n * C, pair), pass8(sum4(back), xn)), pair);
    }
  for (int i = 0; i < I; ++i) add_halves(gw1 + i * C, sw1[i]);
  add8(gb1, sb1);
  add8(gb2, sb2);
}
#endif

#ifndef RESIDUAL_AVX2
typedef float f32x4 __attribute__((vector_size(16)));
typedef int32_t i32x4 __attribute__((vector_size(16)));
RESIDUAL_VECTOR_KERNELS(residual84, 8, 4, f32x8, i32x8, f32x4, i32x4)
RESIDUAL_VECTOR_KERNELS(residual48, 4, 8, f32x4, i32x4, f32x8, i32x8)
#endif

/* x, y: (B, H, W, C); a1, a2: (B, H, W, I), written; w1 (I, C), w2 (I, I, 3, 3), w3 (C, I) as PyTorch stores the
 * convolutions' weights; b1 (I), b2 (I), b3 (C). Returns 0, 1 when scratch memory could not be allocated, 2 when
 * C or I is over 16. */
int rm_residual_forward(const float *x, float *y, float *a1, float *a2, const float *w1, const float *b1,
                        const float *w2, const float *b2, const float *w3, const float *b3, int64_t B, int64_t H,
                        int64_t W, int64_t C, int64_t I, int threads) {
  if (C > RES_MAX_C || I > RES_MAX_C) return 2;
  residual_weights t;
  residual_transpose(&t, w1, w2, w3, C, I);
  const int64_t N = H * W, padded = (H + 2) * (W + 2) * I;
  int failed = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
  {
    float *rp = calloc((size_t)(padded + RES_SLACK), sizeof(float));
    failed = rp == NULL;
#pragma omp for schedule(static)
    for (int64_t b = 0; b < B; ++b) {
      if (!rp) continue;
      const float *xb = x + b * N * C;
      float *yb = y + b * N * C, *a1b = a1 + b * N * I, *a2b = a2 + b * N * I;
      if (C == 8 && I == 4)
        residual84_forward(xb, yb, a1b, a2b, rp, &t, b1, b2, b3, H, W);
      else if (C == 4 && I == 8)
        residual48_forward(xb, yb, a1b, a2b, rp, &t, b1, b2, b3, H, W);
      else
        residual_forward_sample(xb, yb, a1b, a2b, rp, &t, b1, b2, b3, H, W, C, I);
    }
    free(rp);
  }
  return failed;
}

/* The weight and bias gradients' partial sums of one block of samples, in the loops' orders: gw1[i][c],
 * gw2t[t][i][j], gw3[c][j] (then the biases' sums). */
#define RES_SUMS (2 * RES_MAX_C * RES_MAX_C + 9 * RES_MAX_C * RES_MAX_C + 3 * RES_MAX_C)

/* One sample's backward: gx from gy, and its gradient sums added to s. Scratch: rp and gp ((H + 2) (W + 2) I
 * floats each, rp's border zero), g2 (H W I floats). */
static inline __attribute__((always_inline)) void residual_backward_sample(
    const float *gy, const float *x, const float *a1, const float *a2, float *gx, float *s, float *rp, float *gp,
    float *g2, const residual_weights *t, const float *w1, const float *w3, int64_t H, int64_t W, const int64_t C,
    const int64_t I) {
  const int64_t N = H * W, Wp = W + 2;
  RESIDUAL_SUM_POINTERS(s);
  /* through conv3: g2 = relu'(a2) * (w3^T gy); gw3[c][j] += gy[c] relu(a2)[j]; gb3 += gy */
  for (int64_t n = 0; n < N; ++n) {
    const float *gyn = gy + n * C, *a2n = a2 + n * I;
    float r[RES_MAX_C], acc[RES_MAX_C];
    for (int64_t j = 0; j < I; ++j) r[j] = a2n[j] < 0.0f ? 0.0f : a2n[j], acc[j] = 0.0f;
    for (int64_t c = 0; c < C; ++c) {
      gb3[c] += gyn[c];
      for (int64_t j = 0; j < I; ++j) {
        acc[j] += gyn[c] * w3[c * I + j];
        gw3[c * I + j] += gyn[c] * r[j];
      }
    }
    for (int64_t j = 0; j < I; ++j) g2[n * I + j] = a2n[j] <= 0.0f ? 0.0f : acc[j];
  }
  /* through conv2: gp (bordered) = conv2^T(g2); gw2t[t][i][j] += relu(a1)[n + t][i] g2[n][j]; gb2 += g2 */
  relu_bordered(rp, a1, H, W, I);
  memset(gp, 0, sizeof(float) * (size_t)((H + 2) * Wp * I));
  for (int64_t h = 0; h < H; ++h)
    for (int64_t w = 0; w < W; ++w) {
      const float *g = g2 + (h * W + w) * I;
      for (int64_t j = 0; j < I; ++j) gb2[j] += g[j];
      for (int64_t dh = 0; dh < 3; ++dh)
        for (int64_t dw = 0; dw < 3; ++dw) {
          const int64_t k = dh * 3 + dw, at = ((h + dh) * Wp + w + dw) * I;
          const float *r = rp + at, *wt = t->w2t + k * I * I;
          float *gpa = gp + at, *sw = gw2t + k * I * I;
          for (int64_t i = 0; i < I; ++i) {
            float acc = 0.0f;
            for (int64_t j = 0; j < I; ++j) {
              acc += wt[i * I + j] * g[j];
              sw[i * I + j] += r[i] * g[j];
            }
            gpa[i] += acc;
          }
        }
    }
  /* through conv1: g1 = relu'(a1) * gp; gx = gy + relu'(x) * (w1^T g1); gw1[i][c] += g1[i] relu(x)[c]; gb1 += g1 */
  for (int64_t h = 0; h < H; ++h)
    for (int64_t w = 0; w < W; ++w) {
      const int64_t n = h * W + w;
      const float *gpn = gp + ((h + 1) * Wp + w + 1) * I, *a1n = a1 + n * I, *xn = x + n * C;
      float g1[RES_MAX_C], r[RES_MAX_C], acc[RES_MAX_C];
      for (int64_t i = 0; i < I; ++i) g1[i] = a1n[i] <= 0.0f ? 0.0f : gpn[i], gb1[i] += g1[i];
      for (int64_t c = 0; c < C; ++c) r[c] = xn[c] < 0.0f ? 0.0f : xn[c], acc[c] = 0.0f;
      for (int64_t i = 0; i < I; ++i)
        for (int64_t c = 0; c < C; ++c) {
          acc[c] += g1[i] * w1[i * C + c];
          gw1[i * C + c] += g1[i] * r[c];
        }
      for (int64_t c = 0; c < C; ++c) gx[n * C + c] = gy[n * C + c] + (xn[c] <= 0.0f ? 0.0f : acc[c]);
    }
}

/* The backward of rm_residual_forward: gx (B, H, W, C) from gy (B, H, W, C) and the forward's x, a1, a2; the
 * weight and bias gradients gw1 (I, C), gw2 (I, I, 3, 3), gw3 (C, I), gb1 (I), gb2 (I), gb3 (C), overwritten.
 * Blocks of WGRAD_BLOCK samples are summed apart and then in order (the result does not depend on the thread
 * count). Returns 0, 1 when scratch memory could not be allocated, 2 when C or I is over 16. */
int rm_residual_backward(const float *gy, const float *x, const float *a1, const float *a2, float *gx,
                         const float *w1, const float *w2, const float *w3, float *gw1, float *gb1, float *gw2,
                         float *gb2, float *gw3, float *gb3, int64_t B, int64_t H, int64_t W, int64_t C, int64_t I,
                         int threads) {
  if (C > RES_MAX_C || I > RES_MAX_C) return 2;
  residual_weights t;
  residual_transpose(&t, w1, w2, w3, C, I);
  const int64_t N = H * W, padded = (H + 2) * (W + 2) * I, blocks = (B + WGRAD_BLOCK - 1) / WGRAD_BLOCK;
  float *part = calloc((size_t)(blocks * RES_SUMS), sizeof(float));
  if (part == NULL) return 1;
  int failed = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
  {
    float *rp = calloc((size_t)(2 * (padded + RES_SLACK) + N * I), sizeof(float)); /* rp, gp, g2 */
    failed = rp == NULL;
#pragma omp for schedule(static)
    for (int64_t k = 0; k < blocks; ++k) {
      if (!rp) continue;
      float *s = part + k * RES_SUMS, *gp = rp + padded + RES_SLACK, *g2 = gp + padded + RES_SLACK;
      const int64_t b1 = (k + 1) * WGRAD_BLOCK < B ? (k + 1) * WGRAD_BLOCK : B;
      for (int64_t b = k * WGRAD_BLOCK; b < b1; ++b) {
        const float *gyb = gy + b * N * C, *xb = x + b * N * C, *a1b = a1 + b * N * I, *a2b = a2 + b * N * I;
        float *gxb = gx + b * N * C;
        if (C == 8 && I == 4)
          residual84_backward(gyb, xb, a1b, a2b, gxb, s, rp, gp, w1, w2, w3, H, W);
        else if (C == 4 && I == 8)
          residual48_backward(gyb, xb, a1b, a2b, gxb, s, rp, gp, w1, w2, w3, H, W);
        else
          residual_backward_sample(gyb, xb, a1b, a2b, gxb, s, rp, gp, g2, &t, w1, w3, H, W, C, I);
      }
    }
    free(rp);
  }
  if (failed) {
    free(part);
    return 1;
  }
  sum_blocks_in_order(part, blocks, RES_SUMS);
  const float *gw2t = part + RES_MAX_C * RES_MAX_C, *sw3 = gw2t + 9 * RES_MAX_C * RES_MAX_C;
  const float *sb1 = sw3 + RES_MAX_C * RES_MAX_C, *sb2 = sb1 + RES_MAX_C, *sb3 = sb2 + RES_MAX_C;
  memcpy(gw1, part, sizeof(float) * (size_t)(I * C));
  memcpy(gw3, sw3, sizeof(float) * (size_t)(C * I));
  for (int64_t j = 0; j < I; ++j)
    for (int64_t i = 0; i < I; ++i)
      for (int64_t k = 0; k < 9; ++k) gw2[(j * I + i) * 9 + k] = gw2t[(k * I + i) * I + j];
  memcpy(gb1, sb1, sizeof(float) * (size_t)I);
  memcpy(gb2, sb2, sizeof(float) * (size_t)I);
  memcpy(gb3, sb3, sizeof(float) * (size_t)C);
  free(part);
  return 0;
}

/* ---------------------------------------------------------------------------------- the whole relational block */

/* y = u + e(attention(q(u), k(u), v(u))) for a channels_last u (B, N = H W, C), q, k, v 1x1 convolutions C -> D and
 * e one D -> C, each with a bias: the relational block with its four projections and its skip inside the
 * attention kernel's pass over each sample. q, k^T and v^T are computed into per-thread scratch (and again in the
 * backward: they cost a small fraction of the attention), so neither the projections' outputs nor their layout
 * copies go through memory for the batch. The forward keeps the attention's output att (B, N, D) and its
 * log-sum-exps lse (B, N) for the backward. */

#define REL_MAX_C 16 /* channels C handled (D <= C) */

typedef struct {
  float wqkv[REL_MAX_C * 3 * REL_MAX_C]; /* [c][o]: the 3 D outputs q, k, v per input channel */
  float bqkv[3 * REL_MAX_C];
  float wet[REL_MAX_C * REL_MAX_C]; /* [o][c] = we[c][o] */
  float wrows[3 * REL_MAX_C * REL_MAX_C]; /* [o][c]: wq's rows, then wk's, then wv's */
} relational_weights;

static void relational_layout(relational_weights *t, const float *wq, const float *bq, const float *wk,
                              const float *bk, const float *wv, const float *bv, const float *we, int64_t C,
                              int64_t D) {
  for (int64_t c = 0; c < C; ++c)
    for (int64_t o = 0; o < D; ++o) {
      t->wqkv[c * 3 * D + o] = wq[o * C + c];
      t->wqkv[c * 3 * D + D + o] = wk[o * C + c];
      t->wqkv[c * 3 * D + 2 * D + o] = wv[o * C + c];
      t->wet[o * C + c] = we[c * D + o];
      t->wrows[o * C + c] = wq[o * C + c];
      t->wrows[(D + o) * C + c] = wk[o * C + c];
      t->wrows[(2 * D + o) * C + c] = wv[o * C + c];
    }
  for (int64_t o = 0; o < D; ++o) t->bqkv[o] = bq[o], t->bqkv[D + o] = bk[o], t->bqkv[2 * D + o] = bv[o];
}

/* q (N, D), kt and vt (D, NP; the padding zero) of one sample ub (N, C). */
static inline __attribute__((always_inline)) void relational_project(const float *ub, float *q, float *kt,
                                                                     float *vt, const relational_weights *t,
                                                                     int64_t N, int64_t NP, const int64_t C,
                                                                     const int64_t D) {
  for (int64_t n = 0; n < N; ++n) {
    float acc[3 * REL_MAX_C];
    for (int64_t o = 0; o < 3 * D; ++o) acc[o] = t->bqkv[o];
    for (int64_t c = 0; c < C; ++c) {
      const float x = ub[n * C + c];
      for (int64_t o = 0; o < 3 * D; ++o) acc[o] += x * t->wqkv[c * 3 * D + o];
    }
    for (int64_t o = 0; o < D; ++o) q[n * D + o] = acc[o], kt[o * NP + n] = acc[D + o], vt[o * NP + n] = acc[2 * D + o];
  }
  for (int64_t o = 0; o < D; ++o)
    for (int64_t n = N; n < NP; ++n) kt[o * NP + n] = 0.0f, vt[o * NP + n] = 0.0f;
}

static inline __attribute__((always_inline)) void relational_forward_sample(
    const float *ub, float *yb, float *att, float *lse, float *scratch, const relational_weights *t,
    const float *be, int64_t N, int64_t NP, const int64_t C, const int64_t D) {
  /* rows of NP floats first: aligned */
  float *kt = scratch, *vt = kt + D * NP, *s = vt + D * NP, *q = s + 2 * NP;
  relational_project(ub, q, kt, vt, t, N, NP, C, D);
  attention_forward_at(q, kt, vt, att, lse, s, 0, N, NP, D);
  for (int64_t n = 0; n < N; ++n) { /* y = u + e(att) */
    float acc[REL_MAX_C];
    for (int64_t c = 0; c < C; ++c) acc[c] = ub[n * C + c] + be[c];
    for (int64_t o = 0; o < D; ++o) {
      const float a = att[n * D + o];
      for (int64_t c = 0; c < C; ++c) acc[c] += a * t->wet[o * C + c];
    }
    for (int64_t c = 0; c < C; ++c) yb[n * C + c] = acc[c];
  }
}

/* Scratch floats per thread, 64-byte aligned. The forward's: k^T and v^T (D NP each), the attention's rows (2 NP)
 * and q (N D). The backward's: k^T, v^T, dk^T and dv^T (D NP each), the attention's backward scratch, q, dout and
 * dq (N D each), and the three gradients of each position side by side (3 N D). */
static int64_t relational_forward_scratch(int64_t N, int64_t NP, int64_t D) { return 2 * D * NP + 2 * NP + N * D; }
static int64_t relational_backward_scratch(int64_t N, int64_t NP, int64_t D) {
  return 4 * D * NP + attention_backward_scratch(NP) + 6 * N * D;
}

/* u, y: (B, N, C); att (B, N, D) and lse (B, N), written; wq, wk, wv (D, C), we (C, D) as PyTorch stores 1x1
 * convolutions' weights; bq, bk, bv (D), be (C). NP >= N, a multiple of 16. Returns 0, 1 when scratch memory could
 * not be allocated, 2 when C is over 16 or D over C. */
int rm_relational_forward(const float *u, float *y, float *att, float *lse, const float *wq, const float *bq,
                          const float *wk, const float *bk, const float *wv, const float *bv, const float *we,
                          const float *be, int64_t B, int64_t N, int64_t NP, int64_t C, int64_t D, int threads) {
  if (C > REL_MAX_C || D > C) return 2;
  relational_weights t;
  relational_layout(&t, wq, bq, wk, bk, wv, bv, we, C, D);
  int failed = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
  {
    float *scratch = aligned_alloc(64, sizeof(float) * (size_t)((relational_forward_scratch(N, NP, D) + 15) / 16 * 16));
    failed = scratch == NULL;
#pragma omp for schedule(static)
    for (int64_t b = 0; b < B; ++b) {
      if (!scratch) continue;
      if (C == 8 && D == 4)
        relational_forward_sample(u + b * N * 8, y + b * N * 8, att + b * N * 4, lse + b * N, scratch, &t, be, N,
                                  NP, 8, 4);
      else
        relational_forward_sample(u + b * N * C, y + b * N * C, att + b * N * D, lse + b * N, scratch, &t, be, N,
                                  NP, C, D);
    }
    free(scratch);
  }
  return failed;
}

/* The gradient sums of one block of samples: wqkv's layout [c][o] (3 D outputs), bqkv, then we's [c][o], be. */
#define REL_SUMS (REL_MAX_C * 3 * REL_MAX_C + 3 * REL_MAX_C + REL_MAX_C * REL_MAX_C + REL_MAX_C)

static inline __attribute__((always_inline)) void relational_backward_sample(
    const float *dyb, const float *ub, const float *att, const float *lse, float *dub, float *sums, float *scratch,
    const relational_weights *t, const float *we, int64_t N, int64_t NP, const int64_t C, const int64_t D) {
  float *kt = scratch, *vt = kt + D * NP, *dkt = vt + D * NP, *dvt = dkt + D * NP, *p = dvt + D * NP;
  float *q = p + attention_backward_scratch(NP), *dout = q + N * D, *dq = dout + N * D, *dd = dq + N * D;
  float *swqkv = sums, *sbqkv = swqkv + REL_MAX_C * 3 * REL_MAX_C, *swe = sbqkv + 3 * REL_MAX_C;
  float *sbe = swe + REL_MAX_C * REL_MAX_C;
  relational_project(ub, q, kt, vt, t, N, NP, C, D);
  /* through e: dout = we^T dy; swe[c][o] += dy[c] att[o]; sbe += dy (the sums in locals: registers) */
  float lwe[REL_MAX_C * REL_MAX_C] = {0}, lbe[REL_MAX_C] = {0};
  for (int64_t n = 0; n < N; ++n) {
    float acc[REL_MAX_C] = {0};
    for (int64_t c = 0; c < C; ++c) {
      const float g = dyb[n * C + c];
      lbe[c] += g;
      for (int64_t o = 0; o < D; ++o) {
        acc[o] += g * we[c * D + o];
        lwe[c * D + o] += g * att[n * D + o];
      }
    }
    for (int64_t o = 0; o < D; ++o) dout[n * D + o] = acc[o];
  }
  for (int64_t i = 0; i < C * D; ++i) swe[i] += lwe[i];
  for (int64_t c = 0; c < C; ++c) sbe[c] += lbe[c];
  attention_backward_at(dout, q, kt, vt, att, lse, dq, dkt, dvt, p, 0, N, NP, D);
  /* through q, k, v: dd[n] = (dq, dk, dv)[n] (3 D floats); du = dy + sum_o dd[o] w[o]; sbqkv += dd */
  float lb[3 * REL_MAX_C] = {0};
  for (int64_t n = 0; n < N; ++n) {
    float *d = dd + n * 3 * D, acc[REL_MAX_C];
    for (int64_t o = 0; o < D; ++o) d[o] = dq[n * D + o], d[D + o] = dkt[o * NP + n], d[2 * D + o] = dvt[o * NP + n];
    for (int64_t o = 0; o < 3 * D; ++o) lb[o] += d[o];
    for (int64_t c = 0; c < C; ++c) acc[c] = dyb[n * C + c];
    for (int64_t o = 0; o < 3 * D; ++o)
      for (int64_t c = 0; c < C; ++c) acc[c] += d[o] * t->wrows[o * C + c];
    for (int64_t c = 0; c < C; ++c) dub[n * C + c] = acc[c];
  }
  for (int64_t o = 0; o < 3 * D; ++o) sbqkv[o] += lb[o];
  for (int64_t c = 0; c < C; ++c) { /* swqkv[c][o] += sum_n u[n][c] dd[n][o] */
    float acc[3 * REL_MAX_C] = {0};
    for (int64_t n = 0; n < N; ++n)
      for (int64_t o = 0; o < 3 * D; ++o) acc[o] += ub[n * C + c] * dd[n * 3 * D + o];
    for (int64_t o = 0; o < 3 * D; ++o) swqkv[c * 3 * D + o] += acc[o];
  }
}

/* The backward of rm_relational_forward: du (B, N, C) from dy (B, N, C), and the weight and bias gradients
 * (dwq, dwk, dwv (D, C), dwe (C, D), dbq, dbk, dbv (D), dbe (C)), overwritten. Blocks of WGRAD_BLOCK samples are
 * summed apart and then in order. Returns 0, 1 when scratch memory could not be allocated, 2 when C is over 16
 * or D over C. */
int rm_relational_backward(const float *dy, const float *u, const float *att, const float *lse, float *du,
                           const float *wq, const float *bq, const float *wk, const float *bk, const float *wv,
                           const float *bv, const float *we, float *dwq, float *dbq, float *dwk, float *dbk,
                           float *dwv, float *dbv, float *dwe, float *dbe, int64_t B, int64_t N, int64_t NP,
                           int64_t C, int64_t D, int threads) {
  if (C > REL_MAX_C || D > C) return 2;
  relational_weights t;
  relational_layout(&t, wq, bq, wk, bk, wv, bv, we, C, D);
  const int64_t blocks = (B + WGRAD_BLOCK - 1) / WGRAD_BLOCK;
  float *part = calloc((size_t)(blocks * REL_SUMS), sizeof(float));
  if (part == NULL) return 1;
  int failed = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
  {
    const int64_t floats = (relational_backward_scratch(N, NP, D) + 15) / 16 * 16;
    float *scratch = aligned_alloc(64, sizeof(float) * (size_t)floats);
    failed = scratch == NULL;
#pragma omp for schedule(static)
    for (int64_t k = 0; k < blocks; ++k) {
      if (!scratch) continue;
      const int64_t b1 = (k + 1) * WGRAD_BLOCK < B ? (k + 1) * WGRAD_BLOCK : B;
      for (int64_t b = k * WGRAD_BLOCK; b < b1; ++b) {
        if (C == 8 && D == 4)
          relational_backward_sample(dy + b * N * 8, u + b * N * 8, att + b * N * 4, lse + b * N, du + b * N * 8,
                                     part + k * REL_SUMS, scratch, &t, we, N, NP, 8, 4);
        else
          relational_backward_sample(dy + b * N * C, u + b * N * C, att + b * N * D, lse + b * N, du + b * N * C,
                                     part + k * REL_SUMS, scratch, &t, we, N, NP, C, D);
      }
    }
    free(scratch);
  }
  if (failed) {
    free(part);
    return 1;
  }
  sum_blocks_in_order(part, blocks, REL_SUMS);
  const float *sbqkv = part + REL_MAX_C * 3 * REL_MAX_C, *swe = sbqkv + 3 * REL_MAX_C;
  const float *sbe = swe + REL_MAX_C * REL_MAX_C;
  for (int64_t o = 0; o < D; ++o) {
    for (int64_t c = 0; c < C; ++c) {
      dwq[o * C + c] = part[c * 3 * D + o];
      dwk[o * C + c] = part[c * 3 * D + D + o];
      dwv[o * C + c] = part[c * 3 * D + 2 * D + o];
    }
    dbq[o] = sbqkv[o], dbk[o] = sbqkv[D + o], dbv[o] = sbqkv[2 * D + o];
  }
  memcpy(dwe, swe, sizeof(float) * (size_t)(C * D));
  memcpy(dbe, sbe, sizeof(float) * (size_t)C);
  free(part);
  return 0;
}

/* ------------------------------------------------- the input gradient of a 4x4, stride-2 convolution of 4 channels */

/* dx (B, H, W, 4) channels_last: the input gradient of a convolution with 4 input channels, a 4x4 kernel, stride 2
 * and padding 1 (the reward network's first layer on stacks of 4 grey frames), from its output gradient gz
 * (B, H / 2, W / 2, O) channels_last and its weight w (O, 4, 4, 4) as PyTorch stores it; H and W even. oneDNN
 * computes it as a strided deconvolution with 4 output channels, at a small fraction of the machine's speed.
 * Here each output-gradient pixel adds its O values times the weight to the 4x4 patch of the input it was
 * computed from: a row of that patch is 4 pixels of 4 channels, 16 contiguous floats of dx, so the 64 sums of a
 * pixel are 4 x 16 vector lanes and every product is an FMA of a broadcast gradient value and a weight row. A
 * sample's sums go into a zero-bordered scratch image of (H + 2) x (W + 2) pixels (the padding's rows and
 * columns receive sums that are dropped), then into dx. Returns 0, 1 when scratch memory could not be
 * allocated, 2 when O is over CONV4_MAX_O. */
#define CONV4_MAX_O 64 /* output channels handled */
int rm_conv4s2_input_grad(const float *gz, const float *w, float *dx, int64_t B, int64_t H, int64_t W, int64_t O,
                          int threads) {
  if (O > CONV4_MAX_O) return 2;
  const int64_t Ho = H / 2, Wo = W / 2, Wp = W + 2, padded = (H + 2) * Wp * 4;
  float wt[CONV4_MAX_O * 64] __attribute__((aligned(64))); /* wt[o][ky][kx * 4 + c] = w[o][c][ky][kx] */
  for (int64_t o = 0; o < O; ++o)
    for (int64_t c = 0; c < 4; ++c)
      for (int64_t ky = 0; ky < 4; ++ky)
        for (int64_t kx = 0; kx < 4; ++kx) wt[o * 64 + ky * 16 + kx * 4 + c] = w[((o * 4 + c) * 4 + ky) * 4 + kx];
  int failed = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
  {
    float *xp = aligned_alloc(64, sizeof(float) * (size_t)((padded + 15) / 16 * 16));
    failed = xp == NULL;
#pragma omp for schedule(static)
    for (int64_t b = 0; b < B; ++b) {
      if (!xp) continue;
      memset(xp, 0, sizeof(float) * (size_t)padded);
      for (int64_t y = 0; y < Ho; ++y)
        for (int64_t x = 0; x < Wo; ++x) {
          const float *g = gz + ((b * Ho + y) * Wo + x) * O;
          float *patch = xp + (2 * y * Wp + 2 * x) * 4; /* the padded image's pixel (2y, 2x) = dx's (2y - 1, 2x - 1) */
#if defined(__AVX2__) && defined(__FMA__) /* immintrin.h included above */
          __m256 acc[8]; /* the patch: 4 rows of 4 pixels x 4 channels */
          for (int t = 0; t < 8; ++t) acc[t] = _mm256_setzero_ps();
          for (int64_t o = 0; o < O; ++o) {
            const __m256 go = _mm256_broadcast_ss(g + o);
            const float *wo = wt + o * 64;
            for (int t = 0; t < 8; ++t) acc[t] = _mm256_fmadd_ps(go, _mm256_load_ps(wo + 8 * t), acc[t]);
          }
          for (int ky = 0; ky < 4; ++ky)
            for (int t = 0; t < 2; ++t) {
              float *d = patch + ky * Wp * 4 + 8 * t;
              _mm256_storeu_ps(d, _mm256_add_ps(_mm256_loadu_ps(d), acc[2 * ky + t]));
            }
#else
          float acc[64] = {0}; /* the patch: 4 rows of 4 pixels x 4 channels */
          for (int64_t o = 0; o < O; ++o) {
            const float go = g[o], *wo = wt + o * 64;
            for (int t = 0; t < 64; ++t) acc[t] += go * wo[t];
          }
          for (int ky = 0; ky < 4; ++ky)
            for (int t = 0; t < 16; ++t) patch[ky * Wp * 4 + t] += acc[ky * 16 + t];
#endif
        }
      for (int64_t r = 0; r < H; ++r)
        memcpy(dx + (b * H + r) * W * 4, xp + ((r + 1) * Wp + 1) * 4, sizeof(float) * (size_t)(W * 4));
    }
    free(xp);
  }
  return failed;
}
