/* Exact nearest neighbours with an Intel AMX filter: the native half of cea_ros/core/nn_amx.py.
 *
 * Built by scripts/build_native.py (`make install`) into libnn_amx.so beside this file and called
 * through ctypes. No allocation, no error path: the caller checks nn_amx_supported() and asks for
 * the AMX state (nn_amx_init) first, and passes well-formed arrays.
 *
 * Targets are prepared rows of `steps * 32` bf16 (K columns): [t (O), |t|^2 hi, |t|^2 lo, 0 ..]
 * with t centred on c; queries are packed as VNNI tiles of [-2 q (O), 1, 1, 0 ..]. Their product
 * approximates |t|^2 - 2 q.t = |q - t|^2 - |q|^2 to within nn_amx_bound(). nn_amx_scan() writes
 * the smallest approximation of every block of 32 targets for every query; nn_amx_select() keeps
 * the blocks that may hold the nearest row under that bound and finds it among their rows by
 * direct float32 |q - t|^2 (first index on ties).
 */
#define _GNU_SOURCE
#include <cpuid.h>
#include <immintrin.h>
#include <math.h>
#include <stdint.h>
#include <sys/syscall.h>
#include <unistd.h>

#define ARCH_REQ_XCOMP_PERM 0x1023
#define XFEATURE_XTILEDATA 18

/* Only the functions that use AVX-512 or AMX are compiled for them, so that the probes below
 * (nn_amx_abi, nn_amx_supported, nn_amx_init) are safe to call on any x86-64 CPU. */
#define AMX_TARGET __attribute__((target("avx512f,avx512bw,amx-tile,amx-bf16")))

typedef struct {
    uint8_t palette_id, start_row, reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
} tilecfg_t;

/* The interface version; cea_ros/core/nn_amx.py refuses a library with another one. */
int nn_amx_abi(void) { return 2; }

/* 1 when the CPU has AVX-512 F/BW, AMX-TILE and AMX-BF16 (CPUID leaf 7), else 0. */
int nn_amx_supported(void) {
    unsigned int a, b, c, d;
    if (!__get_cpuid_count(7, 0, &a, &b, &c, &d)) return 0;
    const int avx512 = (b >> 16 & 1) && (b >> 30 & 1);
    const int amx = (d >> 24 & 1) && (d >> 22 & 1);
    return avx512 && amx;
}

/* Ask the kernel for the AMX tile state of this process (Linux >= 5.16). 0 on success. */
int nn_amx_init(void) { return syscall(SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 ? 0 : -1; }

/* bf16 of a finite float32, round to nearest even. */
AMX_TARGET static inline uint16_t bf16(float x) {
    uint32_t u;
    __builtin_memcpy(&u, &x, 4);
    u += 0x7fff + ((u >> 16) & 1);
    return (uint16_t)(u >> 16);
}

/* The query operand: query q's K columns [-2 (q - c) (O), 1, 1, 0 ..] in bf16, packed as VNNI
 * tiles [block of 16 queries][step][pair k/2][query in block][k % 2]; n_pad rows (a multiple of 32),
 * those past n_q zero. qnorm[q] = |q - c| in float32. */
AMX_TARGET void nn_amx_queries(const float *queries, int64_t n_q, int64_t o, const float *center, int64_t steps,
                    int64_t n_pad, uint16_t *out, float *qnorm) {
    __builtin_memset(out, 0, (size_t)(n_pad * steps * 32) * 2);
    for (int64_t q = 0; q < n_q; q++) {
        uint16_t *base = out + (q / 16) * steps * 512 + (q % 16) * 2;
        float s = 0.0f;
        for (int64_t k = 0; k < o + 2; k++) {
            uint16_t v = 0x3f80; /* 1.0 */
            if (k < o) {
                const float d = queries[q * o + k] - center[k];
                s += d * d;
                v = bf16(-2.0f * d);
            }
            base[(k / 32) * 512 + ((k % 32) / 2) * 32 + (k % 2)] = v;
        }
        qnorm[q] = sqrtf(s);
    }
}

/* Upper bound of |approx - (|t|^2 - 2 q.t)| for |q - c| = qnorm and |t - c| <= tmax: bf16 rounding
 * of both operands (2 (2u + u^2) |q| |t| on -2 q.t), |t|^2 in two bf16 parts (u^2 |t|^2) and in
 * float32 ((O + 2) e |t|^2), float32 accumulation of 2K roundings, and twice the relative error
 * of a float32 |q - t|^2 over O terms ((O + 2) e (|q| + |t|)^2 each): a row whose direct float32
 * distance may tie the nearest one's is never filtered out. u = 2^-8 (bf16), e = 2^-24 (float32).
 * As a*|q||t| + b*|t|^2 + c*|q|^2 + d. */
static void bound_coefficients(double o, double kp, double *a, double *b, double *c, double *d) {
    const double u = 1.0 / 256.0, e = 1.0 / 16777216.0, slack = 2.02 * (o + 2.0) * e;
    *a = 2.0 * (2.0 * u + u * u) + 2.0 * kp * e * 1.01 * 2.02 + 2.0 * slack;
    *b = u * u + (o + 2.0) * e + 2.0 * kp * e * 1.01 + slack;
    *c = slack;
    *d = 1e-28;
}

double nn_amx_bound(double qnorm, double tmax, int64_t o, int64_t steps) {
    double a, b, c, d;
    bound_coefficients((double)o, (double)(steps * 32), &a, &b, &c, &d);
    return a * qnorm * tmax + b * tmax * tmax + c * qnorm * qnorm + d;
}

/* bmin[b * n_pad + q] = min over the 32 targets of block b of the approximation, for the n_t
 * targets of A (a multiple of 32) and the n_pad packed queries of B (a multiple of 32). */
AMX_TARGET void nn_amx_scan(const uint16_t *A, int64_t n_t, int64_t steps, const uint16_t *B, int64_t n_pad,
                 float *bmin) {
    tilecfg_t cfg = {0};
    cfg.palette_id = 1;
    for (int t = 0; t < 8; t++) { cfg.colsb[t] = 64; cfg.rows[t] = 16; }
    _tile_loadconfig(&cfg);
    float buf[4][16][16] __attribute__((aligned(64)));
    const int64_t kp = steps * 32, bstride = steps * 512;
    for (int64_t tb = 0; tb < n_t; tb += 32) {
        const uint16_t *a0 = A + tb * kp, *a1 = a0 + 16 * kp;
        float *out = bmin + (tb / 32) * n_pad;
        for (int64_t qb = 0; qb < n_pad; qb += 32) {
            const uint16_t *b0 = B + (qb / 16) * bstride, *b1 = b0 + bstride;
            /* tiles: 0-3 accumulators (target half x query half), 4-5 targets, 6-7 queries */
            _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
            for (int64_t s = 0; s < steps; s++) {
                _tile_loadd(4, a0 + s * 32, kp * 2);
                _tile_loadd(5, a1 + s * 32, kp * 2);
                _tile_loadd(6, b0 + s * 512, 64);
                _tile_loadd(7, b1 + s * 512, 64);
                _tile_dpbf16ps(0, 4, 6);
                _tile_dpbf16ps(1, 4, 7);
                _tile_dpbf16ps(2, 5, 6);
                _tile_dpbf16ps(3, 5, 7);
            }
            _tile_stored(0, buf[0], 64);
            _tile_stored(1, buf[1], 64);
            _tile_stored(2, buf[2], 64);
            _tile_stored(3, buf[3], 64);
            for (int j = 0; j < 2; j++) {
                const float (*c0)[16] = buf[j], (*c1)[16] = buf[2 + j];
                __m512 v0 = _mm512_min_ps(_mm512_load_ps(c0[0]), _mm512_load_ps(c1[0]));
                __m512 v1 = _mm512_min_ps(_mm512_load_ps(c0[1]), _mm512_load_ps(c1[1]));
                for (int r = 2; r < 16; r += 2) {
                    v0 = _mm512_min_ps(v0, _mm512_min_ps(_mm512_load_ps(c0[r]), _mm512_load_ps(c1[r])));
                    v1 = _mm512_min_ps(v1, _mm512_min_ps(_mm512_load_ps(c0[r + 1]), _mm512_load_ps(c1[r + 1])));
                }
                _mm512_storeu_ps(out + qb + 16 * j, _mm512_min_ps(v0, v1));
            }
        }
    }
    _tile_release();
}

AMX_TARGET static inline float direct(const float *q, const float *t, int64_t o, __mmask16 tail) {
    __m512 acc = _mm512_setzero_ps();
    int64_t k = 0;
    for (; k + 16 <= o; k += 16) {
        const __m512 d = _mm512_sub_ps(_mm512_loadu_ps(q + k), _mm512_loadu_ps(t + k));
        acc = _mm512_fmadd_ps(d, d, acc);
    }
    if (k < o) {
        const __m512 d = _mm512_sub_ps(_mm512_maskz_loadu_ps(tail, q + k), _mm512_maskz_loadu_ps(tail, t + k));
        acc = _mm512_fmadd_ps(d, d, acc);
    }
    return _mm512_reduce_add_ps(acc);
}

/* For the n_q queries of one scan (bmin with row stride n_pad, n_blocks blocks; btmax[b] = the
 * largest |t - c| among block b's valid rows): the float32 nearest valid target of each query by
 * direct |q - t|^2, searched only in the blocks whose minimum minus the bound does not exceed the
 * smallest (block minimum plus bound); blocks in order, rows in order, strict < (first index on
 * ties). idx = -1 and d2 = +inf when no target is valid. targets (n_t x o float32) are the raw
 * rows, valid (n_t bytes) or NULL; work holds 2 * n_q floats. Returns the number of (query, block)
 * evaluations, a measure of how well the filter worked. */
AMX_TARGET int64_t nn_amx_select(const float *bmin, int64_t n_blocks, int64_t n_pad, const float *btmax,
                      const float *qnorm, int64_t n_q, int64_t o, int64_t steps,
                      const float *targets, const uint8_t *valid, int64_t n_t,
                      const float *queries, int64_t *idx, float *d2, float *work) {
    double a, b2, c, d;
    bound_coefficients((double)o, (double)(steps * 32), &a, &b2, &c, &d);
    /* the bound in float32 arithmetic, made safe by a factor above its rounding */
    const float fa = (float)(a * 1.0001), fb = (float)(b2 * 1.0001);
    float *ub = work, *cq = work + n_q;
    for (int64_t q = 0; q < n_q; q++) {
        ub[q] = INFINITY;
        cq[q] = (float)((c * qnorm[q] * qnorm[q] + d) * 1.0001);
        idx[q] = -1;
        d2[q] = INFINITY;
    }
    const int64_t nv = n_q / 16 * 16; /* full vectors of 16 queries; the rest one by one */
    for (int64_t blk = 0; blk < n_blocks; blk++) {
        const float *m = bmin + blk * n_pad;
        const float at = fa * btmax[blk], bt = fb * btmax[blk] * btmax[blk];
        const __m512 vat = _mm512_set1_ps(at), vbt = _mm512_set1_ps(bt);
        for (int64_t q = 0; q < nv; q += 16) {
            const __m512 e = _mm512_add_ps(_mm512_fmadd_ps(vat, _mm512_loadu_ps(qnorm + q), vbt), _mm512_loadu_ps(cq + q));
            _mm512_storeu_ps(ub + q, _mm512_min_ps(_mm512_loadu_ps(ub + q), _mm512_add_ps(_mm512_loadu_ps(m + q), e)));
        }
        for (int64_t q = nv; q < n_q; q++) {
            const float v = m[q] + (at * qnorm[q] + bt + cq[q]);
            ub[q] = v < ub[q] ? v : ub[q];
        }
    }
    const __mmask16 tail = (__mmask16)((1u << (o % 16)) - 1u);
    int64_t evals = 0;
    for (int64_t blk = 0; blk < n_blocks; blk++) {
        const float *m = bmin + blk * n_pad;
        const float at = fa * btmax[blk], bt = fb * btmax[blk] * btmax[blk];
        const __m512 vat = _mm512_set1_ps(at), vbt = _mm512_set1_ps(bt), vinf = _mm512_set1_ps(INFINITY);
        const int64_t end = blk * 32 + 32 < n_t ? blk * 32 + 32 : n_t;
        for (int64_t q0 = 0; q0 < n_q; q0 += 16) {
            uint32_t cand;
            if (q0 < nv) {
                const __m512 mv = _mm512_loadu_ps(m + q0);
                const __m512 e = _mm512_add_ps(_mm512_fmadd_ps(vat, _mm512_loadu_ps(qnorm + q0), vbt), _mm512_loadu_ps(cq + q0));
                cand = _mm512_cmp_ps_mask(mv, vinf, _CMP_LT_OQ)
                       & _mm512_cmp_ps_mask(_mm512_sub_ps(mv, e), _mm512_loadu_ps(ub + q0), _CMP_LE_OQ);
            } else {
                cand = 0;
                for (int64_t q = q0; q < n_q; q++)
                    if (m[q] < INFINITY && m[q] - (at * qnorm[q] + bt + cq[q]) <= ub[q]) cand |= 1u << (q - q0);
            }
            while (cand) {
                const int64_t q = q0 + __builtin_ctz(cand);
                cand &= cand - 1;
                evals++;
                const float *qq = queries + q * o;
                for (int64_t t = blk * 32; t < end; t++) {
                    if (valid && !valid[t]) continue;
                    const float s = direct(qq, targets + t * o, o, tail);
                    if (s < d2[q]) { d2[q] = s; idx[q] = t; } /* NaN rows never win */
                }
            }
        }
    }
    return evals;
}
