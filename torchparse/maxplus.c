/* Max-plus window sums for torchparse's most likely pose on the CPU (see native.py).
 *
 * For every plane c < planes, row r < rows, output p < n and inner index i < inner:
 *     out[c, r, p, i] = max_q taps[q] + ext[c, r, p + offsets[c % period] + q, i],  q < length
 * with ext (planes, rows, n_ext, inner) and out (planes, rows, n, inner) contiguous. The caller
 * pads ext so that every index read lies inside it, and passes no NaN and no +inf in ext or taps
 * (so that no term is NaN: a plain comparison then picks what torch.maximum would). Each term is
 * one rounded addition, so the result equals the tap-by-tap loop of torch operations.
 *
 * Compiled without -ffast-math: the infinities and NaNs above must keep their IEEE meaning.
 * Outputs are taken BLOCK at a time, their running maxima held in registers across the taps.
 * One thread: split between Python threads it gained nothing (the hand-off costs what the
 * split saves); OpenMP gained 1.4x on this kernel, 2 % of a parse, not worth a second OpenMP
 * runtime beside torch's.
 */
#include <stdint.h>

#define BLOCK 32

/* best[j] = max_q taps[q] + src[j + q * step] for j < count (count <= BLOCK) */
#define DEFINE_WINDOW_MAX(NAME, REAL)                                                                 \
    static inline REAL NAME##_pick(REAL best, REAL term) {                                              \
        return term > best ? term : best;                                             \
    }                                                                                                   \
                                                                                                        \
    static inline void NAME##_block(const REAL *restrict src, REAL *restrict dst, const REAL *restrict taps, \
                                    int64_t length, int64_t step, int64_t count) {                      \
        if (count == BLOCK) {                                                                           \
            REAL best[BLOCK];                                                                           \
            for (int64_t j = 0; j < BLOCK; ++j) best[j] = src[j] + taps[0];                             \
            for (int64_t q = 1; q < length; ++q) {                                                      \
                const REAL tap = taps[q];                                                               \
                const REAL *restrict row = src + q * step;                                              \
                for (int64_t j = 0; j < BLOCK; ++j) best[j] = NAME##_pick(best[j], row[j] + tap);       \
            }                                                                                           \
            for (int64_t j = 0; j < BLOCK; ++j) dst[j] = best[j];                                       \
            return;                                                                                     \
        }                                                                                               \
        for (int64_t j = 0; j < count; ++j) dst[j] = src[j] + taps[0];                                  \
        for (int64_t q = 1; q < length; ++q) {                                                          \
            const REAL tap = taps[q];                                                                   \
            const REAL *restrict row = src + q * step;                                                  \
            for (int64_t j = 0; j < count; ++j) dst[j] = NAME##_pick(dst[j], row[j] + tap);             \
        }                                                                                               \
    }                                                                                                   \
                                                                                                        \
    void NAME(const REAL *ext, REAL *out, const REAL *taps, int64_t length, int64_t planes,             \
              int64_t rows, int64_t n_ext, int64_t n, int64_t inner, const int64_t *offsets,            \
              int64_t period) {                                                                         \
        for (int64_t c = 0; c < planes; ++c) {                                                          \
            const int64_t offset = offsets[c % period];                                                 \
            for (int64_t r = 0; r < rows; ++r) {                                                        \
                const REAL *in = ext + ((c * rows + r) * n_ext + offset) * inner;                       \
                REAL *line = out + (c * rows + r) * n * inner;                                          \
                if (inner == 1) { /* along the line: consecutive outputs are the vector lanes */        \
                    for (int64_t p = 0; p < n; p += BLOCK)                                              \
                        NAME##_block(in + p, line + p, taps, length, 1, n - p < BLOCK ? n - p : BLOCK); \
                    continue;                                                                           \
                }                                                                                       \
                for (int64_t p = 0; p < n; ++p) /* across lines: the inner index is the lane */         \
                    for (int64_t i = 0; i < inner; i += BLOCK)                                          \
                        NAME##_block(in + p * inner + i, line + p * inner + i, taps, length, inner,     \
                                     inner - i < BLOCK ? inner - i : BLOCK);                            \
            }                                                                                           \
        }                                                                                               \
    }

DEFINE_WINDOW_MAX(window_max_f32, float)
DEFINE_WINDOW_MAX(window_max_f64, double)
