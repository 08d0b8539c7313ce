/* Nearest-neighbour scan on Intel AMX (bf16 tiles), the inner loop of cea_ros.core.nn_amx.
 *
 * Built by scripts/build_native.py (`make install`) into libnn_amx.so beside it and called
 * through ctypes; the Python side prepares the operands and certifies the result (see nn_amx.py).
 *
 * A: n_t rows of `steps * 32` bf16 (the prepared targets; n_t a multiple of 32).
 * B: the prepared queries, n_q / 16 blocks of `steps` VNNI tiles (16 pairs x 16 queries x 2 bf16);
 *    n_q a multiple of 32.
 * For every query lane q and every block of 32 targets, C = A . B gives an approximation of
 * |t - q|^2 - |q|^2 for the 32 targets; the scan keeps, per query, the smallest block minimum
 * (m1), the first index of the block that holds it (bi, offset by idx0) and the smallest minimum
 * of every other block (m2). The state is updated in place, so several calls (chunks of targets)
 * combine. No allocation, no error path: the caller checks the CPU and asks for the AMX state
 * (nn_amx_init) first.
 */
#define _GNU_SOURCE
#include <cpuid.h>
#include <math.h>
#include <immintrin.h>
#include <stdint.h>
#include <sys/syscall.h>
#include <unistd.h>

#define ARCH_REQ_XCOMP_PERM 0x1023
#define XFEATURE_XTILEDATA 18

typedef struct {
    uint8_t palette_id, start_row, reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
} tilecfg_t;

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

/* Targets per outer chunk: their A rows stay in L2 while every query block passes over them. */
#define TARGET_CHUNK 1024

void nn_amx_scan(const uint16_t *A, int64_t n_t, int64_t steps, int64_t idx0,
                 const uint16_t *B, int64_t n_q, float *m1, int32_t *bi, float *m2) {
    tilecfg_t cfg = {0};
    cfg.palette_id = 1;
    for (int t = 0; t < 8; t++) { cfg.colsb[t] = 64; cfg.rows[t] = 16; }
    _tile_loadconfig(&cfg);
    float buf[4][16][16] __attribute__((aligned(64)));
    const int64_t kp = steps * 32, bstride = steps * 512;
    for (int64_t tc = 0; tc < n_t; tc += TARGET_CHUNK) {
        const int64_t te = tc + TARGET_CHUNK < n_t ? tc + TARGET_CHUNK : n_t;
        for (int64_t qb = 0; qb < n_q; qb += 32) {
            const uint16_t *b0 = B + (qb / 16) * bstride, *b1 = b0 + bstride;
            for (int64_t tb = tc; tb < te; tb += 32) {
                const uint16_t *a0 = A + tb * kp, *a1 = a0 + 16 * kp;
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
                const __m512i blk = _mm512_set1_epi32((int32_t)(idx0 + tb));
                for (int j = 0; j < 2; j++) {
                    const float (*c0)[16] = buf[j], (*c1)[16] = buf[2 + j];
                    __m512 v0 = _mm512_min_ps(_mm512_load_ps(c0[0]), _mm512_load_ps(c1[0]));
                    __m512 v1 = _mm512_min_ps(_mm512_load_ps(c0[1]), _mm512_load_ps(c1[1]));
                    for (int r = 2; r < 16; r += 2) {
                        v0 = _mm512_min_ps(v0, _mm512_min_ps(_mm512_load_ps(c0[r]), _mm512_load_ps(c1[r])));
                        v1 = _mm512_min_ps(v1, _mm512_min_ps(_mm512_load_ps(c0[r + 1]), _mm512_load_ps(c1[r + 1])));
                    }
                    const __m512 v = _mm512_min_ps(v0, v1);
                    float *pm1 = m1 + qb + 16 * j, *pm2 = m2 + qb + 16 * j;
                    const __m512 b = _mm512_loadu_ps(pm1);
                    const __mmask16 lt = _mm512_cmp_ps_mask(v, b, _CMP_LT_OQ);
                    /* m2: the old best when this block wins, else this block's minimum */
                    _mm512_storeu_ps(pm2, _mm512_min_ps(_mm512_loadu_ps(pm2), _mm512_max_ps(b, v)));
                    _mm512_storeu_ps(pm1, _mm512_min_ps(b, v));
                    _mm512_mask_storeu_epi32(bi + qb + 16 * j, lt, blk);
                }
            }
        }
    }
    _tile_release();
}

/* bf16 of a float32, round to nearest even (inputs are finite here). */
static inline uint16_t bf16(float x) {
    uint32_t u;
    __builtin_memcpy(&u, &x, 4);
    u += 0x7fff + ((u >> 16) & 1);
    return (uint16_t)(u >> 16);
}

static inline float f32(uint16_t h) {
    uint32_t u = (uint32_t)h << 16;
    float x;
    __builtin_memcpy(&x, &u, 4);
    return x;
}

/* The query operand: for query q, K column k of [qh, qh, ql, 1, 1, 1, 0 ..] of -2 (q - c), packed
 * as VNNI tiles [query block of 16][step][pair k/2][query in block][k % 2]; n_pad (a multiple of 32)
 * rows, those past n_q zero. qnorm[q] = |q - c| (float32). */
void nn_amx_queries(const float *queries, int64_t n_q, int64_t o, const float *center, int64_t steps,
                    int64_t n_pad, uint16_t *out, float *qnorm) {
    const int64_t kp = steps * 32;
    __builtin_memset(out, 0, (size_t)(n_pad * kp) * 2);
    for (int64_t q = 0; q < n_q; q++) {
        const int64_t blk = q / 16, lane = q % 16;
        uint16_t *base = out + blk * steps * 512;
        float s = 0.0f;
        for (int64_t k = 0; k < 3 * o + 3; k++) {
            uint16_t v;
            if (k < 3 * o) {
                const int64_t i = k % o;
                const float d = queries[q * o + i] - center[i];
                const float x = -2.0f * d;
                const uint16_t h = bf16(x);
                v = k < 2 * o ? h : bf16(x - f32(h));
                if (k < o) s += d * d;
            } else {
                v = 0x3f80; /* 1.0 */
            }
            const int64_t step = k / 32, kk = k % 32;
            base[step * 512 + (kk / 2) * 32 + lane * 2 + (kk % 2)] = v;
        }
        qnorm[q] = sqrtf(s);
    }
}

/* Upper bound of |approx - (|t|^2 - 2 q.t)| for |q - c| = qnorm, |t - c| <= tmax (see nn_amx.py). */
double nn_amx_bound(double qnorm, double tmax, int64_t o, int64_t steps) {
    const double u = 1.0 / 256.0, e = 1.0 / 16777216.0, qt = qnorm * tmax;
    const double kp = (double)(steps * 32);
    return 2.0 * 3.1 * u * u * qt + e * 2.0 * kp * 1.01 * (4.0 * qt + tmax * tmax)
           + e * (double)(o + 2) * tmax * tmax + 1e-6 * (qnorm + tmax) * (qnorm + tmax) + 1e-28;
}

/* Finish a scan: a query is certified when m2 - m1 > 2 E; then its float32 nearest row among the 32
 * of block bi[q] (rows < n_t, valid, by direct |q - t|^2, first index on ties) goes to idx / d2.
 * Otherwise idx = -1 and d2 = +inf (the caller searches it again); a query with no valid row at
 * all (m1 = m2 = +inf) gets idx = -1, d2 = +inf and counts as certified. Returns the number of
 * uncertified queries. */
int64_t nn_amx_finish(const float *targets, const uint8_t *valid, int64_t n_t, int64_t o,
                      const float *queries, const float *qnorm, double tmax, int64_t steps,
                      const float *m1, const float *m2, const int32_t *bi, int64_t n_q,
                      int64_t *idx, float *d2) {
    int64_t redo = 0;
    const __mmask16 tailmask = (__mmask16)((1u << (o % 16)) - 1u);
    for (int64_t q = 0; q < n_q; q++) {
        idx[q] = -1;
        d2[q] = __builtin_inff();
        if (isinf(m1[q]) && m1[q] > 0 && isinf(m2[q]) && m2[q] > 0) continue;  /* nothing valid */
        const double gap = (double)m2[q] - (double)m1[q];
        if (!(isfinite(m1[q]) && gap > 2.0 * nn_amx_bound(qnorm[q], tmax, o, steps))) { redo++; continue; }
        const float *qq = queries + q * o;
        float best = __builtin_inff();
        int64_t arg = -1;
        const int64_t end = bi[q] + 32 < n_t ? bi[q] + 32 : n_t;
        for (int64_t t = bi[q]; t < end; t++) {
            if (valid && !valid[t]) continue;
            const float *tt = targets + t * o;
            __m512 acc = _mm512_setzero_ps();
            int64_t k = 0;
            for (; k + 16 <= o; k += 16) {
                const __m512 d = _mm512_sub_ps(_mm512_loadu_ps(qq + k), _mm512_loadu_ps(tt + k));
                acc = _mm512_fmadd_ps(d, d, acc);
            }
            if (k < o) {
                const __m512 d = _mm512_sub_ps(_mm512_maskz_loadu_ps(tailmask, qq + k),
                                               _mm512_maskz_loadu_ps(tailmask, tt + k));
                acc = _mm512_fmadd_ps(d, d, acc);
            }
            const float s = _mm512_reduce_add_ps(acc);
            if (s < best) { best = s; arg = t; }  /* NaN rows never win */
        }
        if (arg < 0) { redo++; continue; }
        idx[q] = arg;
        d2[q] = best;
    }
    return redo;
}
