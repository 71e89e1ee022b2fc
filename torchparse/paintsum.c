/* The orientation sum of the parse maps on the CPU (see native.py and region.py).
 *
 * For every image b < batch, part k < parts, phase p < phases and frequency f < freqs:
 *     out[b, k, p, f] = sum_{t < half} spec[b, k, t, f] * masks[k, t, p, f]
 *                     + ramps[k, p, f] * sum_{t < half} spec[b, k, t + half, f] * conj(masks[k, t, q, f])
 * over the phases q with flip[k, q] = p. The orientations t + half are those of t turned by pi
 * about the anchor; in the polyphase spectra that is the conjugate of the mirrored phase times a
 * phase ramp, so only half the masks' spectra are stored, and each is read once for two products.
 *
 * spec (batch, parts, 2 * half, freqs) and out (batch, parts, phases, freqs) are interleaved
 * complex. masks and ramps are planar (a real row, then an imaginary row: the products vectorise)
 * and stored block by block, BLOCK frequencies at a time, zero-padded to whole blocks:
 * masks (parts, blocks, half, phases, 2, BLOCK), ramps (parts, blocks, phases, 2, BLOCK), so that
 * a block is one contiguous run of memory (read in strided rows it ran at a third of the speed:
 * the sum is bound by reading the masks). flip (parts, phases). Each block serves every image in
 * turn while it is in the cache.
 *
 * One thread: a second one gained nothing (the memory bus is what limits). Compiled without
 * -ffast-math: the sums keep their order (products may be contracted to fused multiply-adds).
 */
#include <stdint.h>

#define BLOCK 64
#define MAX_PHASES 16 /* strides up to 4; the caller falls back beyond */

#define DEFINE_PAINT_SUM(NAME, REAL)                                                                      \
    static void NAME##_block(const REAL *restrict spec, const REAL *restrict masks,                       \
                             const REAL *restrict ramps, const int64_t *restrict flip,                    \
                             REAL *restrict out, int64_t half, int64_t phases, int64_t freqs,             \
                             int64_t f0, int64_t count) {                                                 \
        REAL ar[MAX_PHASES][BLOCK], ai[MAX_PHASES][BLOCK], br[MAX_PHASES][BLOCK], bi[MAX_PHASES][BLOCK];  \
        REAL xr[BLOCK], xi[BLOCK], yr[BLOCK], yi[BLOCK];                                                  \
        for (int64_t p = 0; p < phases; ++p)                                                              \
            for (int64_t j = 0; j < count; ++j) ar[p][j] = ai[p][j] = br[p][j] = bi[p][j] = 0;            \
        for (int64_t t = 0; t < half; ++t) {                                                              \
            const REAL *x = spec + 2 * (t * freqs + f0), *y = spec + 2 * ((t + half) * freqs + f0);       \
            for (int64_t j = 0; j < count; ++j) {                                                         \
                xr[j] = x[2 * j], xi[j] = x[2 * j + 1], yr[j] = y[2 * j], yi[j] = y[2 * j + 1];           \
            }                                                                                             \
            for (int64_t p = 0; p < phases; ++p) {                                                        \
                const REAL *wr = masks + (t * phases + p) * 2 * BLOCK, *wi = wr + BLOCK;                  \
                REAL *restrict sr = ar[p], *restrict si = ai[p];                                          \
                REAL *restrict ur = br[flip[p]], *restrict ui = bi[flip[p]];                              \
                for (int64_t j = 0; j < count; ++j) {                                                     \
                    sr[j] += xr[j] * wr[j] - xi[j] * wi[j];                                               \
                    si[j] += xr[j] * wi[j] + xi[j] * wr[j];                                               \
                    ur[j] += yr[j] * wr[j] + yi[j] * wi[j];                                               \
                    ui[j] += yi[j] * wr[j] - yr[j] * wi[j];                                               \
                }                                                                                         \
            }                                                                                             \
        }                                                                                                 \
        for (int64_t p = 0; p < phases; ++p) {                                                            \
            const REAL *rr = ramps + p * 2 * BLOCK, *ri = rr + BLOCK;                                     \
            REAL *o = out + 2 * (p * freqs + f0);                                                         \
            for (int64_t j = 0; j < count; ++j) {                                                         \
                o[2 * j] = ar[p][j] + (rr[j] * br[p][j] - ri[j] * bi[p][j]);                              \
                o[2 * j + 1] = ai[p][j] + (rr[j] * bi[p][j] + ri[j] * br[p][j]);                          \
            }                                                                                             \
        }                                                                                                 \
    }                                                                                                     \
                                                                                                          \
    int NAME(const REAL *spec, const REAL *masks, const REAL *ramps, const int64_t *flip, REAL *out,      \
             int64_t batch, int64_t parts, int64_t half, int64_t phases, int64_t freqs) {                 \
        if (phases > MAX_PHASES) return 1;                                                                \
        const int64_t blocks = (freqs + BLOCK - 1) / BLOCK;                                               \
        for (int64_t k = 0; k < parts; ++k) {                                                             \
            for (int64_t block = 0; block < blocks; ++block) {                                            \
                const int64_t f0 = block * BLOCK, count = freqs - f0 < BLOCK ? freqs - f0 : BLOCK;        \
                const REAL *mask = masks + (k * blocks + block) * half * phases * 2 * BLOCK;              \
                const REAL *ramp = ramps + (k * blocks + block) * phases * 2 * BLOCK;                     \
                for (int64_t b = 0; b < batch; ++b) {                                                     \
                    const REAL *s = spec + 2 * (b * parts + k) * 2 * half * freqs;                        \
                    REAL *o = out + 2 * (b * parts + k) * phases * freqs;                                 \
                    NAME##_block(s, mask, ramp, flip + k * phases, o, half, phases, freqs, f0, count);    \
                }                                                                                         \
            }                                                                                             \
        }                                                                                                 \
        return 0;                                                                                         \
    }

DEFINE_PAINT_SUM(paint_sum_f32, float)
DEFINE_PAINT_SUM(paint_sum_f64, double)
