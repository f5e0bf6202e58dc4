/* Native row kernels of gpv_pose_core.gcn3d_kernels: compiled at first use (see there) and
   loaded with ctypes. Every function has a torch fallback with the same results. */
#define _GNU_SOURCE /* syscall(), for the AMX permission request */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif
#if defined(__AVX2__) || defined(__AVX512F__)
#include <immintrin.h>
#endif

/* The source's tag (isa.source_tag), passed by the build: a library whose tag differs from
   the shipped source's was built from another version of this file. */
#ifndef GPV_SOURCE_TAG
#define GPV_SOURCE_TAG ""
#endif
const char *gpv_source_tag(void) { return GPV_SOURCE_TAG; }

static inline float bf16_to_f32(uint16_t h) {
    uint32_t u = (uint32_t)h << 16;
    float f;
    memcpy(&f, &u, 4);
    return f;
}

static inline uint16_t f32_to_bf16(float f) {  /* round to nearest even; finite input */
    uint32_t u;
    memcpy(&u, &f, 4);
    u += 0x7FFFu + ((u >> 16) & 1u);
    return (uint16_t)(u >> 16);
}

/* out[r] = ReLU(a0[r] + a1[i1[r]] + a2[i2[r]]), rows of `width` values (fp32). */
void gpv_gather_add_relu_f32(const float *a0, const float *a1, const int64_t *i1,
                             const float *a2, const int64_t *i2, float *out, int64_t rows,
                             int64_t width, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        const float *x = a0 + r * width, *y = a1 + i1[r] * width, *z = a2 + i2[r] * width;
        float *o = out + r * width;
        #pragma omp simd
        for (int64_t w = 0; w < width; ++w) {
            float v = x[w] + y[w] + z[w];
            o[w] = v > 0.0f ? v : 0.0f;
        }
    }
}

#if defined(__AVX512F__) && defined(__AVX512BF16__)
#include <immintrin.h>
#define GPV_HAVE_AVX512BF16 1
static inline __m512 load_bf16x16(const uint16_t *p) {
    __m256i h = _mm256_loadu_si256((const __m256i *)p);
    return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16));
}
#endif

/* The same with bf16 a0, a1 and out and fp32 a2 (summed in fp32 in the same order, result
   rounded to nearest even bf16). Where the compiler targets AVX512-BF16, 16 columns at a time
   with the hardware rounding instruction (the same rounding as f32_to_bf16 for finite
   values). */
void gpv_gather_add_relu_bf16(const uint16_t *a0, const uint16_t *a1, const int64_t *i1,
                              const float *a2, const int64_t *i2, uint16_t *out,
                              int64_t rows, int64_t width, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        const uint16_t *x = a0 + r * width, *y = a1 + i1[r] * width;
        const float *z = a2 + i2[r] * width;
        uint16_t *o = out + r * width;
        int64_t start = 0;
#ifdef GPV_HAVE_AVX512BF16
        const __m512 zero = _mm512_setzero_ps();
        for (; start + 16 <= width; start += 16) {
            __m512 v = _mm512_add_ps(load_bf16x16(x + start), load_bf16x16(y + start));
            v = _mm512_max_ps(_mm512_add_ps(v, _mm512_loadu_ps(z + start)), zero);
            __m256bh packed = _mm512_cvtneps_pbh(v);
            _mm256_storeu_si256((__m256i *)(o + start), (__m256i)packed);
        }
#endif
        for (int64_t w = start; w < width; ++w) {
            float v = bf16_to_f32(x[w]) + bf16_to_f32(y[w]) + z[w];
            o[w] = f32_to_bf16(v > 0.0f ? v : 0.0f);
        }
    }
}

/* out[r] = ReLU(a0[r] + a1[i1[r]] + a2[i2[r]]) from bf16 a0, a1 and fp32 a2 rows with row
   strides ld0, ld1, ld2 (column slices), summed in fp32 left to right and kept in fp32. */
void gpv_gather_add_relu_bf16_f32(const uint16_t *a0, int64_t ld0, const uint16_t *a1,
                                  int64_t ld1, const int64_t *i1, const float *a2,
                                  int64_t ld2, const int64_t *i2, float *out, int64_t rows,
                                  int64_t width, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        const uint16_t *x = a0 + r * ld0, *y = a1 + i1[r] * ld1;
        const float *z = a2 + i2[r] * ld2;
        float *o = out + r * width;
        #pragma omp simd
        for (int64_t w = 0; w < width; ++w) {
            float v = bf16_to_f32(x[w]) + bf16_to_f32(y[w]) + z[w];
            o[w] = v > 0.0f ? v : 0.0f;
        }
    }
}

/* In place on out (rows x c): v = out + (centre[r] + bias), then, when scale is not NULL,
   ReLU(v * scale + shift) (a graph convolution's centre term and the BatchNorm + ReLU after
   it, in one pass; centre rows have stride ld_centre). */
void gpv_centre_affine_relu(float *out, const float *centre, int64_t ld_centre,
                            const float *bias, const float *scale, const float *shift,
                            int64_t rows, int64_t c, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        float *o = out + r * c;
        const float *x = centre + r * ld_centre;
        if (scale == NULL) {
            #pragma omp simd
            for (int64_t j = 0; j < c; ++j) o[j] += x[j] + bias[j];
        } else {
            #pragma omp simd
            for (int64_t j = 0; j < c; ++j) {
                const float v = (o[j] + (x[j] + bias[j])) * scale[j] + shift[j];
                o[j] = v > 0.0f ? v : 0.0f;
            }
        }
    }
}

static inline void finish_row(const float *acc, float *out, int64_t c_num, int64_t s_num,
                              int relu) {
    for (int64_t c = 0; c < c_num; ++c) {
        float total = 0.0f;
        for (int64_t s = 0; s < s_num; ++s) {
            float v = acc[s * c_num + c];
            if (relu && v < 0.0f) v = 0.0f;
            total += v;
        }
        out[c] = total;
    }
}

/* Columns are processed in blocks of GPV_WB so that a block's running maxima stay in vector
   registers across all k neighbours (one load of the gathered row per vector and neighbour). */
#define GPV_WB 64

static inline void surface_block(const float *d, int64_t k, const float *u0, const float *u1,
                                 const float *u2, float *acc) {
    float a[GPV_WB];
    for (int w = 0; w < GPV_WB; ++w) a[w] = -INFINITY;
    for (int64_t j = 0; j < k; ++j) {
        const float d0 = d[3 * j], d1 = d[3 * j + 1], d2 = d[3 * j + 2];
        #pragma omp simd
        for (int w = 0; w < GPV_WB; ++w) {
            float t = d0 * u0[w] + d1 * u1[w] + d2 * u2[w];
            a[w] = t > a[w] ? t : a[w];
        }
    }
    for (int w = 0; w < GPV_WB; ++w) acc[w] = a[w];
}

#if defined(__AVX2__) && defined(__FMA__) && !defined(__AVX512F__)
/* surface_block for widths in whole 32-column blocks on AVX2 + FMA, the four running maxima
   in registers (as graph_rows_avx2; d0 * u0, then two FMAs). */
static inline void surface_rows_avx2(const float *dirs, const float *units, float *out,
                                     int64_t rows, int64_t k, int64_t width, int64_t s_num,
                                     int threads) {
    const float *u0 = units, *u1 = units + width, *u2 = units + 2 * width;
    const int64_t c_num = width / s_num;
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        float acc[width];
        const float *d = dirs + r * k * 3;
        for (int64_t w0 = 0; w0 < width; w0 += 32) {
            __m256 a0 = _mm256_set1_ps(-INFINITY), a1 = a0, a2 = a0, a3 = a0;
            for (int64_t j = 0; j < k; ++j) {
                const __m256 d0 = _mm256_broadcast_ss(d + 3 * j);
                const __m256 d1 = _mm256_broadcast_ss(d + 3 * j + 1);
                const __m256 d2 = _mm256_broadcast_ss(d + 3 * j + 2);
#define GPV_SURFACE_STEP2(ACC, OFF)                                                          \
                {                                                                            \
                    __m256 t = _mm256_mul_ps(d0, _mm256_loadu_ps(u0 + w0 + OFF));            \
                    t = _mm256_fmadd_ps(d1, _mm256_loadu_ps(u1 + w0 + OFF), t);              \
                    t = _mm256_fmadd_ps(d2, _mm256_loadu_ps(u2 + w0 + OFF), t);              \
                    ACC = _mm256_max_ps(t, ACC);                                             \
                }
                GPV_SURFACE_STEP2(a0, 0)
                GPV_SURFACE_STEP2(a1, 8)
                GPV_SURFACE_STEP2(a2, 16)
                GPV_SURFACE_STEP2(a3, 24)
#undef GPV_SURFACE_STEP2
            }
            _mm256_storeu_ps(acc + w0, a0);
            _mm256_storeu_ps(acc + w0 + 8, a1);
            _mm256_storeu_ps(acc + w0 + 16, a2);
            _mm256_storeu_ps(acc + w0 + 24, a3);
        }
        finish_row(acc, out + r * c_num, c_num, s_num, 1);
    }
}
#endif

void gpv_surface_rows(const float *dirs, const float *units, float *out, int64_t rows,
                      int64_t k, int64_t width, int64_t s_num, int threads) {
    const float *u0 = units, *u1 = units + width, *u2 = units + 2 * width;
    const int64_t c_num = width / s_num;
    const int64_t blocked = width - width % GPV_WB;
#if defined(__AVX2__) && defined(__FMA__) && !defined(__AVX512F__)
    if (width % 32 == 0) {
        surface_rows_avx2(dirs, units, out, rows, k, width, s_num, threads);
        return;
    }
#endif
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        float acc[width];
        const float *d = dirs + r * k * 3;
        for (int64_t w0 = 0; w0 < blocked; w0 += GPV_WB)
            surface_block(d, k, u0 + w0, u1 + w0, u2 + w0, acc + w0);
        for (int64_t w = blocked; w < width; ++w) acc[w] = -INFINITY;
        for (int64_t j = 0; j < k; ++j) {
            const float d0 = d[3 * j], d1 = d[3 * j + 1], d2 = d[3 * j + 2];
            for (int64_t w = blocked; w < width; ++w) {
                float t = d0 * u0[w] + d1 * u1[w] + d2 * u2[w];
                acc[w] = t > acc[w] ? t : acc[w];
            }
        }
        finish_row(acc, out + r * c_num, c_num, s_num, 1);
    }
}

static inline void graph_block(const float *d, const int64_t *ix, int64_t k,
                               const float *support, int64_t ld_support, const float *bias,
                               const float *u0, const float *u1, const float *u2, float *acc) {
    float a[GPV_WB];
    for (int w = 0; w < GPV_WB; ++w) a[w] = -INFINITY;
    for (int64_t j = 0; j < k; ++j) {
        const float d0 = d[3 * j], d1 = d[3 * j + 1], d2 = d[3 * j + 2];
        const float *row = support + ix[j] * ld_support;
        #pragma omp simd
        for (int w = 0; w < GPV_WB; ++w) {
            float t = d0 * u0[w] + d1 * u1[w] + d2 * u2[w];
            t = t > 0.0f ? t : 0.0f;
            float p = t * (row[w] + bias[w]);
            a[w] = p > a[w] ? p : a[w];
        }
    }
    for (int w = 0; w < GPV_WB; ++w) acc[w] = a[w];
}

#ifdef __AVX512F__
/* gpv_graph_rows' arithmetic (graph_block) for widths in whole 64-column blocks, the blocks'
   maxima, directions and biases held in registers (the compiler's version of the loop kept
   them in memory: about 1.8x slower). Support rows are fp32 (support, plus bias) or, when
   support is NULL, bf16 (support_bf16, widened exactly; no bias). */
static inline void graph_rows_avx512(const float *dirs, const int64_t *index,
                                     const float *support, const uint16_t *support_bf16,
                                     int64_t ld_support, const float *bias, const float *units,
                                     float *out, int64_t rows, int64_t k, int64_t width,
                                     int64_t s_num, int threads) {
    const float *u0 = units, *u1 = units + width, *u2 = units + 2 * width;
    const int64_t c_num = width / s_num;
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        float acc[width];
        const float *d = dirs + r * k * 3;
        const int64_t *ix = index + r * k;
        for (int64_t w0 = 0; w0 < width; w0 += GPV_WB) {
            __m512 a0 = _mm512_set1_ps(-INFINITY), a1 = a0, a2 = a0, a3 = a0;
            const __m512 zero = _mm512_setzero_ps();
            for (int64_t j = 0; j < k; ++j) {
                const __m512 d0 = _mm512_set1_ps(d[3 * j]);
                const __m512 d1 = _mm512_set1_ps(d[3 * j + 1]);
                const __m512 d2 = _mm512_set1_ps(d[3 * j + 2]);
                const int64_t at = ix[j] * ld_support + w0;
#define GPV_GRAPH_STEP(ACC, OFF)                                                             \
                {                                                                            \
                    __m512 t = _mm512_mul_ps(d0, _mm512_loadu_ps(u0 + w0 + OFF));            \
                    t = _mm512_fmadd_ps(d1, _mm512_loadu_ps(u1 + w0 + OFF), t);              \
                    t = _mm512_fmadd_ps(d2, _mm512_loadu_ps(u2 + w0 + OFF), t);              \
                    t = _mm512_max_ps(t, zero);                                              \
                    __m512 f;                                                                \
                    if (support != NULL) {                                                   \
                        f = _mm512_add_ps(_mm512_loadu_ps(support + at + OFF),               \
                                          _mm512_loadu_ps(bias + w0 + OFF));                 \
                    } else {                                                                 \
                        __m256i h = _mm256_loadu_si256(                                      \
                            (const __m256i *)(support_bf16 + at + OFF));                     \
                        f = _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h),  \
                                                                  16));                      \
                    }                                                                        \
                    ACC = _mm512_max_ps(_mm512_mul_ps(t, f), ACC);                           \
                }
                GPV_GRAPH_STEP(a0, 0)
                GPV_GRAPH_STEP(a1, 16)
                GPV_GRAPH_STEP(a2, 32)
                GPV_GRAPH_STEP(a3, 48)
#undef GPV_GRAPH_STEP
            }
            _mm512_storeu_ps(acc + w0, a0);
            _mm512_storeu_ps(acc + w0 + 16, a1);
            _mm512_storeu_ps(acc + w0 + 32, a2);
            _mm512_storeu_ps(acc + w0 + 48, a3);
        }
        finish_row(acc, out + r * c_num, c_num, s_num, 0);
    }
}
#endif

#if defined(__AVX2__) && defined(__FMA__) && !defined(__AVX512F__)
/* graph_block's arithmetic for widths in whole 32-column blocks on AVX2 + FMA: the four
   running maxima (8 columns each) and the broadcast directions stay in the 16 ymm registers
   (the compiler's 64-column loop kept its maxima in memory). Directions as the AVX-512
   version: d0 * u0, then two FMAs. */
#define GPV_WB2 32
static inline void graph_rows_avx2(const float *dirs, const int64_t *index,
                                   const float *support, int64_t ld_support, const float *bias,
                                   const float *units, float *out, int64_t rows, int64_t k,
                                   int64_t width, int64_t s_num, int threads) {
    const float *u0 = units, *u1 = units + width, *u2 = units + 2 * width;
    const int64_t c_num = width / s_num;
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        float acc[width];
        const float *d = dirs + r * k * 3;
        const int64_t *ix = index + r * k;
        for (int64_t w0 = 0; w0 < width; w0 += GPV_WB2) {
            __m256 a0 = _mm256_set1_ps(-INFINITY), a1 = a0, a2 = a0, a3 = a0;
            const __m256 zero = _mm256_setzero_ps();
            for (int64_t j = 0; j < k; ++j) {
                const __m256 d0 = _mm256_broadcast_ss(d + 3 * j);
                const __m256 d1 = _mm256_broadcast_ss(d + 3 * j + 1);
                const __m256 d2 = _mm256_broadcast_ss(d + 3 * j + 2);
                const float *row = support + ix[j] * ld_support + w0;
#define GPV_GRAPH_STEP2(ACC, OFF)                                                            \
                {                                                                            \
                    __m256 t = _mm256_mul_ps(d0, _mm256_loadu_ps(u0 + w0 + OFF));            \
                    t = _mm256_fmadd_ps(d1, _mm256_loadu_ps(u1 + w0 + OFF), t);              \
                    t = _mm256_fmadd_ps(d2, _mm256_loadu_ps(u2 + w0 + OFF), t);              \
                    t = _mm256_max_ps(t, zero);                                              \
                    const __m256 f = _mm256_add_ps(_mm256_loadu_ps(row + OFF),               \
                                                   _mm256_loadu_ps(bias + w0 + OFF));        \
                    ACC = _mm256_max_ps(_mm256_mul_ps(t, f), ACC);                           \
                }
                GPV_GRAPH_STEP2(a0, 0)
                GPV_GRAPH_STEP2(a1, 8)
                GPV_GRAPH_STEP2(a2, 16)
                GPV_GRAPH_STEP2(a3, 24)
#undef GPV_GRAPH_STEP2
            }
            _mm256_storeu_ps(acc + w0, a0);
            _mm256_storeu_ps(acc + w0 + 8, a1);
            _mm256_storeu_ps(acc + w0 + 16, a2);
            _mm256_storeu_ps(acc + w0 + 24, a3);
        }
        finish_row(acc, out + r * c_num, c_num, s_num, 0);
    }
}
#endif

/* support[row] + bias is the support feature (bias: the product's bias, added here so that
   the product X @ W need not be written with it first). */
void gpv_graph_rows(const float *dirs, const int64_t *index, const float *support,
                    int64_t ld_support, const float *bias, const float *units, float *out,
                    int64_t rows, int64_t k, int64_t width, int64_t s_num, int threads) {
    const float *u0 = units, *u1 = units + width, *u2 = units + 2 * width;
    const int64_t c_num = width / s_num;
    const int64_t blocked = width - width % GPV_WB;
#ifdef __AVX512F__
    if (blocked == width) {
        graph_rows_avx512(dirs, index, support, NULL, ld_support, bias, units, out, rows, k,
                          width, s_num, threads);
        return;
    }
#elif defined(__AVX2__) && defined(__FMA__)
    if (width % GPV_WB2 == 0) {
        graph_rows_avx2(dirs, index, support, ld_support, bias, units, out, rows, k, width,
                        s_num, threads);
        return;
    }
#endif
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        float acc[width];
        const float *d = dirs + r * k * 3;
        const int64_t *ix = index + r * k;
        for (int64_t w0 = 0; w0 < blocked; w0 += GPV_WB)
            graph_block(d, ix, k, support + w0, ld_support, bias + w0, u0 + w0, u1 + w0,
                        u2 + w0, acc + w0);
        for (int64_t w = blocked; w < width; ++w) acc[w] = -INFINITY;
        for (int64_t j = 0; j < k; ++j) {
            const float d0 = d[3 * j], d1 = d[3 * j + 1], d2 = d[3 * j + 2];
            const float *row = support + ix[j] * ld_support;
            for (int64_t w = blocked; w < width; ++w) {
                float t = d0 * u0[w] + d1 * u1[w] + d2 * u2[w];
                t = t > 0.0f ? t : 0.0f;
                float p = t * (row[w] + bias[w]);
                acc[w] = p > acc[w] ? p : acc[w];
            }
        }
        finish_row(acc, out + r * c_num, c_num, s_num, 0);
    }
}

/* The neighbour maximum per column with its winner, for training (neighbor_max.py): for each
   row r and column w, best = max_j v_j with v_j = ReLU(d_j . u_w) * support[index_j, w] (or
   ReLU(d_j . u_w) when index is NULL), the first j reaching it (arg), and the winner's ReLU
   value and feature (theta_won, feat_won; feat_won unused when index is NULL). */
/* Column blocks of the argmax kernels, chosen so that a block's running values stay in
   registers over the neighbour loop: with features four per column (16 columns, one 512-bit
   vector each; 64 columns spilled them and ran ~4x slower), without (the surface convolution)
   two (64 columns). The winner's k is kept as a float lane (exact below 2^24). */
#define GPV_AB 16

static inline void argmax_block_features(const float *d, const int64_t *ix, int64_t k,
                                         const float *support, int64_t ld_support,
                                         const float *u0, const float *u1, const float *u2,
                                         float *best, uint8_t *arg, float *theta_won,
                                         float *feat_won) {
    float a[GPV_AB], tw[GPV_AB], fw[GPV_AB], af[GPV_AB];
    for (int w = 0; w < GPV_AB; ++w) { a[w] = -INFINITY; tw[w] = 0.0f; fw[w] = 0.0f; af[w] = 0.0f; }
    for (int64_t j = 0; j < k; ++j) {
        const float d0 = d[3 * j], d1 = d[3 * j + 1], d2 = d[3 * j + 2];
        const float *row = support + ix[j] * ld_support;
        const float jf = (float)j;
        #pragma omp simd
        for (int w = 0; w < GPV_AB; ++w) {
            float t = d0 * u0[w] + d1 * u1[w] + d2 * u2[w];
            t = t > 0.0f ? t : 0.0f;
            const float f = row[w];
            const float p = t * f;
            const int win = p > a[w];
            a[w] = win ? p : a[w];
            tw[w] = win ? t : tw[w];
            fw[w] = win ? f : fw[w];
            af[w] = win ? jf : af[w];
        }
    }
    for (int w = 0; w < GPV_AB; ++w) {
        best[w] = a[w];
        arg[w] = (uint8_t)af[w];
    }
    if (theta_won)
        for (int w = 0; w < GPV_AB; ++w) theta_won[w] = tw[w];
    if (feat_won)
        for (int w = 0; w < GPV_AB; ++w) feat_won[w] = fw[w];
}

static inline void argmax_block_surface(const float *d, int64_t k, const float *u0,
                                        const float *u1, const float *u2, float *best,
                                        uint8_t *arg, float *theta_won) {
    float a[GPV_WB], af[GPV_WB];
    for (int w = 0; w < GPV_WB; ++w) { a[w] = -INFINITY; af[w] = 0.0f; }
    for (int64_t j = 0; j < k; ++j) {
        const float d0 = d[3 * j], d1 = d[3 * j + 1], d2 = d[3 * j + 2];
        const float jf = (float)j;
        #pragma omp simd
        for (int w = 0; w < GPV_WB; ++w) {
            float t = d0 * u0[w] + d1 * u1[w] + d2 * u2[w];
            t = t > 0.0f ? t : 0.0f;
            const int win = t > a[w];
            a[w] = win ? t : a[w];
            af[w] = win ? jf : af[w];
        }
    }
    for (int w = 0; w < GPV_WB; ++w) {
        best[w] = a[w];
        arg[w] = (uint8_t)af[w];
    }
    if (theta_won)
        for (int w = 0; w < GPV_WB; ++w) theta_won[w] = a[w];
}

/* Register-blocked argmax blocks (the compiler's versions of the two loops above spill or
   stay scalar: measured 2-3x slower). Same arithmetic and tie rule: t = d0 * u0, then two
   FMAs; a value wins only when strictly greater (the first k keeps a tie; NaN never wins).
   With features a block is GPV_AVF columns, without GPV_AVS; both divide the network's widths
   (multiples of 64). */
#if defined(__AVX512F__)
#define GPV_HAVE_ARGMAX_VEC 1
#define GPV_AVF 32
#define GPV_AVS 64
static inline void argmax_features_vec(const float *d, const int64_t *ix, int64_t k,
                                       const float *support, int64_t ld_support,
                                       const float *u0, const float *u1, const float *u2,
                                       float *best, uint8_t *arg, float *theta_won,
                                       float *feat_won) {
    /* Two 16-column halves in named registers (arrays of vectors here were spilled). */
    const __m512 zero = _mm512_setzero_ps();
    const __m512 ua0 = _mm512_loadu_ps(u0), ub0 = _mm512_loadu_ps(u0 + 16);
    const __m512 ua1 = _mm512_loadu_ps(u1), ub1 = _mm512_loadu_ps(u1 + 16);
    const __m512 ua2 = _mm512_loadu_ps(u2), ub2 = _mm512_loadu_ps(u2 + 16);
    __m512 aa = _mm512_set1_ps(-INFINITY), ab = aa;
    __m512 ta = zero, tb = zero, fa = zero, fb = zero, ka = zero, kb = zero;
    for (int64_t j = 0; j < k; ++j) {
        const __m512 d0 = _mm512_set1_ps(d[3 * j]);
        const __m512 d1 = _mm512_set1_ps(d[3 * j + 1]);
        const __m512 d2 = _mm512_set1_ps(d[3 * j + 2]);
        const __m512 jf = _mm512_set1_ps((float)j);
        const float *row = support + ix[j] * ld_support;
#define GPV_ARGMAX_STEP(A, T, F, K, U0, U1, U2, OFF)                                          \
        {                                                                                    \
            __m512 t = _mm512_fmadd_ps(d2, U2, _mm512_fmadd_ps(d1, U1, _mm512_mul_ps(d0, U0))); \
            t = _mm512_max_ps(t, zero);                                                      \
            const __m512 f = _mm512_loadu_ps(row + OFF);                                     \
            const __m512 v = _mm512_mul_ps(t, f);                                            \
            const __mmask16 m = _mm512_cmp_ps_mask(v, A, _CMP_GT_OQ);                        \
            A = _mm512_mask_mov_ps(A, m, v);                                                 \
            T = _mm512_mask_mov_ps(T, m, t);                                                 \
            F = _mm512_mask_mov_ps(F, m, f);                                                 \
            K = _mm512_mask_mov_ps(K, m, jf);                                                \
        }
        GPV_ARGMAX_STEP(aa, ta, fa, ka, ua0, ua1, ua2, 0)
        GPV_ARGMAX_STEP(ab, tb, fb, kb, ub0, ub1, ub2, 16)
#undef GPV_ARGMAX_STEP
    }
    _mm512_storeu_ps(best, aa);
    _mm512_storeu_ps(best + 16, ab);
    _mm_storeu_si128((__m128i *)arg, _mm512_cvtepi32_epi8(_mm512_cvttps_epi32(ka)));
    _mm_storeu_si128((__m128i *)(arg + 16), _mm512_cvtepi32_epi8(_mm512_cvttps_epi32(kb)));
    if (theta_won) { _mm512_storeu_ps(theta_won, ta); _mm512_storeu_ps(theta_won + 16, tb); }
    if (feat_won) { _mm512_storeu_ps(feat_won, fa); _mm512_storeu_ps(feat_won + 16, fb); }
}

static inline void argmax_surface_vec(const float *d, int64_t k, const float *u0,
                                      const float *u1, const float *u2, float *best,
                                      uint8_t *arg, float *theta_won) {
    const __m512 zero = _mm512_setzero_ps();
    __m512 a[4], kk[4], v0[4], v1[4], v2[4];
    for (int q = 0; q < 4; ++q) {
        a[q] = _mm512_set1_ps(-INFINITY);
        kk[q] = zero;
        v0[q] = _mm512_loadu_ps(u0 + 16 * q);
        v1[q] = _mm512_loadu_ps(u1 + 16 * q);
        v2[q] = _mm512_loadu_ps(u2 + 16 * q);
    }
    for (int64_t j = 0; j < k; ++j) {
        const __m512 d0 = _mm512_set1_ps(d[3 * j]);
        const __m512 d1 = _mm512_set1_ps(d[3 * j + 1]);
        const __m512 d2 = _mm512_set1_ps(d[3 * j + 2]);
        const __m512 jf = _mm512_set1_ps((float)j);
        for (int q = 0; q < 4; ++q) {
            __m512 t = _mm512_fmadd_ps(d2, v2[q],
                                       _mm512_fmadd_ps(d1, v1[q], _mm512_mul_ps(d0, v0[q])));
            t = _mm512_max_ps(t, zero);
            const __mmask16 m = _mm512_cmp_ps_mask(t, a[q], _CMP_GT_OQ);
            a[q] = _mm512_mask_mov_ps(a[q], m, t);
            kk[q] = _mm512_mask_mov_ps(kk[q], m, jf);
        }
    }
    for (int q = 0; q < 4; ++q) {
        _mm512_storeu_ps(best + 16 * q, a[q]);
        _mm_storeu_si128((__m128i *)(arg + 16 * q),
                         _mm512_cvtepi32_epi8(_mm512_cvttps_epi32(kk[q])));
        if (theta_won) _mm512_storeu_ps(theta_won + 16 * q, a[q]);
    }
}
#elif defined(__AVX2__) && defined(__FMA__)
#define GPV_HAVE_ARGMAX_VEC 1
#define GPV_AVF 16
#define GPV_AVS 32
/* 8 lanes' winner indices (exact small floats) -> 8 bytes. */
static inline void store_arg8(uint8_t *arg, __m256 kf) {
    const __m256i ki = _mm256_cvttps_epi32(kf);
    const __m128i w = _mm_packus_epi32(_mm256_castsi256_si128(ki),
                                       _mm256_extracti128_si256(ki, 1));
    _mm_storel_epi64((__m128i *)arg, _mm_packus_epi16(w, w));
}

static inline void argmax_features_vec(const float *d, const int64_t *ix, int64_t k,
                                       const float *support, int64_t ld_support,
                                       const float *u0, const float *u1, const float *u2,
                                       float *best, uint8_t *arg, float *theta_won,
                                       float *feat_won) {
    /* 16 registers: the eight running values stay, the directions are reloaded (L1). */
    const __m256 zero = _mm256_setzero_ps();
    __m256 a[2], tw[2], fw[2], kk[2];
    for (int q = 0; q < 2; ++q) {
        a[q] = _mm256_set1_ps(-INFINITY);
        tw[q] = fw[q] = kk[q] = zero;
    }
    for (int64_t j = 0; j < k; ++j) {
        const __m256 d0 = _mm256_broadcast_ss(d + 3 * j);
        const __m256 d1 = _mm256_broadcast_ss(d + 3 * j + 1);
        const __m256 d2 = _mm256_broadcast_ss(d + 3 * j + 2);
        const __m256 jf = _mm256_set1_ps((float)j);
        const float *row = support + ix[j] * ld_support;
        for (int q = 0; q < 2; ++q) {
            __m256 t = _mm256_mul_ps(d0, _mm256_loadu_ps(u0 + 8 * q));
            t = _mm256_fmadd_ps(d1, _mm256_loadu_ps(u1 + 8 * q), t);
            t = _mm256_fmadd_ps(d2, _mm256_loadu_ps(u2 + 8 * q), t);
            t = _mm256_max_ps(t, zero);
            const __m256 f = _mm256_loadu_ps(row + 8 * q);
            const __m256 v = _mm256_mul_ps(t, f);
            const __m256 m = _mm256_cmp_ps(v, a[q], _CMP_GT_OQ);
            a[q] = _mm256_blendv_ps(a[q], v, m);
            tw[q] = _mm256_blendv_ps(tw[q], t, m);
            fw[q] = _mm256_blendv_ps(fw[q], f, m);
            kk[q] = _mm256_blendv_ps(kk[q], jf, m);
        }
    }
    for (int q = 0; q < 2; ++q) {
        _mm256_storeu_ps(best + 8 * q, a[q]);
        store_arg8(arg + 8 * q, kk[q]);
        if (theta_won) _mm256_storeu_ps(theta_won + 8 * q, tw[q]);
        if (feat_won) _mm256_storeu_ps(feat_won + 8 * q, fw[q]);
    }
}

static inline void argmax_surface_vec(const float *d, int64_t k, const float *u0,
                                      const float *u1, const float *u2, float *best,
                                      uint8_t *arg, float *theta_won) {
    const __m256 zero = _mm256_setzero_ps();
    __m256 a[4], kk[4];
    for (int q = 0; q < 4; ++q) { a[q] = _mm256_set1_ps(-INFINITY); kk[q] = zero; }
    for (int64_t j = 0; j < k; ++j) {
        const __m256 d0 = _mm256_broadcast_ss(d + 3 * j);
        const __m256 d1 = _mm256_broadcast_ss(d + 3 * j + 1);
        const __m256 d2 = _mm256_broadcast_ss(d + 3 * j + 2);
        const __m256 jf = _mm256_set1_ps((float)j);
        for (int q = 0; q < 4; ++q) {
            __m256 t = _mm256_mul_ps(d0, _mm256_loadu_ps(u0 + 8 * q));
            t = _mm256_fmadd_ps(d1, _mm256_loadu_ps(u1 + 8 * q), t);
            t = _mm256_fmadd_ps(d2, _mm256_loadu_ps(u2 + 8 * q), t);
            t = _mm256_max_ps(t, zero);
            const __m256 m = _mm256_cmp_ps(t, a[q], _CMP_GT_OQ);
            a[q] = _mm256_blendv_ps(a[q], t, m);
            kk[q] = _mm256_blendv_ps(kk[q], jf, m);
        }
    }
    for (int q = 0; q < 4; ++q) {
        _mm256_storeu_ps(best + 8 * q, a[q]);
        store_arg8(arg + 8 * q, kk[q]);
        if (theta_won) _mm256_storeu_ps(theta_won + 8 * q, a[q]);
    }
}
#endif

void gpv_neighbor_argmax(const float *dirs, const int64_t *index, const float *support,
                         int64_t ld_support, const float *units, float *best, uint8_t *arg,
                         float *theta_won, float *feat_won, int64_t rows, int64_t k,
                         int64_t width, int64_t s_num, int threads) {
    /* k <= 255 (arg is uint8); theta_won / feat_won may be NULL (not written). With s_num > 1
       (dividing width), best is (rows, width / s_num): the sum over the s_num supports of the
       support-major columns s * (width / s_num) + c, in order of s (the graph and surface
       convolutions' sum), from a row of maxima that never leaves the thread's stack. */
    const int64_t c_num = s_num > 1 ? width / s_num : width;
    const float *u0 = units, *u1 = units + width, *u2 = units + 2 * width;
    const int64_t wb = index ? GPV_AB : GPV_WB;
    const int64_t blocked = width - width % wb;
#ifdef GPV_HAVE_ARGMAX_VEC
    const int64_t vb = index ? GPV_AVF : GPV_AVS;
    const int64_t vec_cols = width - width % vb;
#else
    const int64_t vec_cols = 0;
#endif
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        const float *d = dirs + r * k * 3;
        const int64_t *ix = index ? index + r * k : NULL;
        const int64_t o = r * width;
        float row_best[s_num > 1 ? width : 1];
        float *const brow = s_num > 1 ? row_best : best + o;  /* the row's maxima (brow[w]) */
#ifdef GPV_HAVE_ARGMAX_VEC
        if (ix)
            for (int64_t w0 = 0; w0 < vec_cols; w0 += GPV_AVF)
                argmax_features_vec(d, ix, k, support + w0, ld_support, u0 + w0, u1 + w0,
                                    u2 + w0, brow + w0, arg + o + w0,
                                    theta_won ? theta_won + o + w0 : NULL,
                                    feat_won ? feat_won + o + w0 : NULL);
        else
            for (int64_t w0 = 0; w0 < vec_cols; w0 += GPV_AVS)
                argmax_surface_vec(d, k, u0 + w0, u1 + w0, u2 + w0, brow + w0,
                                   arg + o + w0, theta_won ? theta_won + o + w0 : NULL);
#endif
        if (ix)
            for (int64_t w0 = vec_cols; w0 + GPV_AB <= blocked; w0 += GPV_AB)
                argmax_block_features(d, ix, k, support + w0, ld_support, u0 + w0, u1 + w0,
                                      u2 + w0, brow + w0, arg + o + w0,
                                      theta_won ? theta_won + o + w0 : NULL,
                                      feat_won ? feat_won + o + w0 : NULL);
        else
            for (int64_t w0 = vec_cols; w0 + GPV_WB <= blocked; w0 += GPV_WB)
                argmax_block_surface(d, k, u0 + w0, u1 + w0, u2 + w0, brow + w0,
                                     arg + o + w0, theta_won ? theta_won + o + w0 : NULL);
        const int64_t tail = blocked > vec_cols ? blocked : vec_cols;
        for (int64_t w = tail; w < width; ++w) {
            float a = -INFINITY, tw = 0.0f, fw = 0.0f;
            int64_t ai = 0;
            for (int64_t j = 0; j < k; ++j) {
                float t = d[3 * j] * u0[w] + d[3 * j + 1] * u1[w] + d[3 * j + 2] * u2[w];
                t = t > 0.0f ? t : 0.0f;
                float f = ix ? support[ix[j] * ld_support + w] : 1.0f;
                float p = ix ? t * f : t;
                if (p > a) { a = p; tw = t; fw = f; ai = j; }
            }
            brow[w] = a;
            arg[o + w] = (uint8_t)ai;
            if (theta_won) theta_won[o + w] = tw;
            if (feat_won) feat_won[o + w] = fw;
        }
        if (s_num > 1) {
            float *out = best + r * c_num;
            for (int64_t c = 0; c < c_num; ++c) out[c] = row_best[c];
            for (int64_t q = 1; q < s_num; ++q) {
                const float *part = row_best + q * c_num;
                #pragma omp simd
                for (int64_t c = 0; c < c_num; ++c) out[c] += part[c];
            }
        }
    }
}

/* This thread's share [*lo, *hi) of c columns inside a parallel region: whole 16-column
   blocks, contiguous, in thread order (the last one may end in a partial block). */
static inline void thread_columns(int64_t c, int64_t *lo, int64_t *hi) {
#ifdef _OPENMP
    const int64_t t = omp_get_thread_num(), nt = omp_get_num_threads();
#else
    const int64_t t = 0, nt = 1;
#endif
    const int64_t blocks = (c + 15) / 16;
    const int64_t end = 16 * (blocks * (t + 1) / nt);
    *lo = 16 * (blocks * t / nt);
    *hi = end < c ? end : c;
}

/* Backward of gpv_neighbor_argmax for the support directions and features. The gradient of
   column w of row r is g[r][w] = grad[r * c_num + w % c_num] (c_num = width: grad is
   (rows, width); c_num = width / s_num: grad is that of gpv_neighbor_argmax's support sum,
   (rows, c_num), shared by the s_num columns it summed). With g' = g * feat_won (g without
   features), zeroed where theta_won <= 0 (the ReLU):
   grad_unit[c][w] += sum_r g'[r][w] * dirs[r][arg[r][w]][c], and (with features)
   grad_features[index[r][arg[r][w]]][w] += g[r][w] * theta_won[r][w]. Each thread owns one
   contiguous column range (whole 16-column blocks) and walks the rows in order over it, so the
   scatter-add has no races and the reads stream (a thread per 64-column block striding over
   the rows was ~1.5x slower); both outputs must be zeroed by the caller. The direction sums
   run in float over blocks of GPV_NB_ROWS rows and are added up in double. */
#define GPV_NB_ROWS 32

/* The winner's direction per column by a permute of the row's k directions (k <= 16: one
   AVX-512 vector, or two AVX2 vectors), instead of the compiler's gathers (measured 3-5x
   slower); the columns [0, vec) of a segment of n columns (pointers at its first column,
   g contiguous over it), the rest scalar. */
#if defined(__AVX512F__)
static inline int64_t argmax_backward_sums_vec(const float *g_in, const float *d,
                                               const uint8_t *arg, const float *theta_won,
                                               const float *feat_won, int64_t k, int64_t n,
                                               float *a0, float *a1, float *a2) {
    if (k > 16) return 0;
    const __m512 zero = _mm512_setzero_ps();
    const __m512i by3 = _mm512_setr_epi32(0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 33, 36, 39,
                                          42, 45);
    const __mmask16 km = (__mmask16)((1u << k) - 1u);
    const __m512 dx = _mm512_mask_i32gather_ps(zero, km, by3, d, 4);
    const __m512 dy = _mm512_mask_i32gather_ps(zero, km, by3, d + 1, 4);
    const __m512 dz = _mm512_mask_i32gather_ps(zero, km, by3, d + 2, 4);
    const int64_t vec = n - n % 16;
    for (int64_t w = 0; w < vec; w += 16) {
        const __m512i j = _mm512_cvtepu8_epi32(_mm_loadu_si128((const __m128i *)(arg + w)));
        __m512 g = _mm512_loadu_ps(g_in + w);
        if (feat_won) g = _mm512_mul_ps(g, _mm512_loadu_ps(feat_won + w));
        const __mmask16 pos = _mm512_cmp_ps_mask(_mm512_loadu_ps(theta_won + w), zero,
                                                 _CMP_GT_OQ);
        g = _mm512_maskz_mov_ps(pos, g);
        _mm512_storeu_ps(a0 + w, _mm512_fmadd_ps(g, _mm512_permutexvar_ps(j, dx),
                                                 _mm512_loadu_ps(a0 + w)));
        _mm512_storeu_ps(a1 + w, _mm512_fmadd_ps(g, _mm512_permutexvar_ps(j, dy),
                                                 _mm512_loadu_ps(a1 + w)));
        _mm512_storeu_ps(a2 + w, _mm512_fmadd_ps(g, _mm512_permutexvar_ps(j, dz),
                                                 _mm512_loadu_ps(a2 + w)));
    }
    return vec;
}
#elif defined(__AVX2__) && defined(__FMA__)
static inline __m256 permute16_ps(__m256 lo, __m256 hi, __m256i j) {
    const __m256 from_lo = _mm256_permutevar8x32_ps(lo, j);
    const __m256 from_hi = _mm256_permutevar8x32_ps(hi, j);
    const __m256 upper = _mm256_castsi256_ps(_mm256_cmpgt_epi32(j, _mm256_set1_epi32(7)));
    return _mm256_blendv_ps(from_lo, from_hi, upper);
}

static inline int64_t argmax_backward_sums_vec(const float *g_in, const float *d,
                                               const uint8_t *arg, const float *theta_won,
                                               const float *feat_won, int64_t k, int64_t n,
                                               float *a0, float *a1, float *a2) {
    if (k > 16) return 0;
    float c[3][16];
    for (int q = 0; q < 16; ++q) {
        const int in = q < k;
        c[0][q] = in ? d[3 * q] : 0.0f;
        c[1][q] = in ? d[3 * q + 1] : 0.0f;
        c[2][q] = in ? d[3 * q + 2] : 0.0f;
    }
    const __m256 x0 = _mm256_loadu_ps(c[0]), x1 = _mm256_loadu_ps(c[0] + 8);
    const __m256 y0 = _mm256_loadu_ps(c[1]), y1 = _mm256_loadu_ps(c[1] + 8);
    const __m256 z0 = _mm256_loadu_ps(c[2]), z1 = _mm256_loadu_ps(c[2] + 8);
    const __m256 zero = _mm256_setzero_ps();
    const int64_t vec = n - n % 8;
    for (int64_t w = 0; w < vec; w += 8) {
        const __m256i j = _mm256_cvtepu8_epi32(_mm_loadl_epi64((const __m128i *)(arg + w)));
        __m256 g = _mm256_loadu_ps(g_in + w);
        if (feat_won) g = _mm256_mul_ps(g, _mm256_loadu_ps(feat_won + w));
        g = _mm256_and_ps(g, _mm256_cmp_ps(_mm256_loadu_ps(theta_won + w), zero,
                                           _CMP_GT_OQ));
        _mm256_storeu_ps(a0 + w, _mm256_fmadd_ps(g, permute16_ps(x0, x1, j),
                                                 _mm256_loadu_ps(a0 + w)));
        _mm256_storeu_ps(a1 + w, _mm256_fmadd_ps(g, permute16_ps(y0, y1, j),
                                                 _mm256_loadu_ps(a1 + w)));
        _mm256_storeu_ps(a2 + w, _mm256_fmadd_ps(g, permute16_ps(z0, z1, j),
                                                 _mm256_loadu_ps(a2 + w)));
    }
    return vec;
}
#endif

/* One row's segment of n columns: g, arg, theta_won, feat_won point at its first column. */
static inline void argmax_backward_sums(const float *g, const float *d, const uint8_t *arg,
                                        const float *theta_won, const float *feat_won,
                                        int64_t k, int64_t n, float *a0, float *a1,
                                        float *a2) {
    int64_t done = 0;
#if defined(__AVX512F__) || (defined(__AVX2__) && defined(__FMA__))
    done = argmax_backward_sums_vec(g, d, arg, theta_won, feat_won, k, n, a0, a1, a2);
#endif
    if (feat_won) {
        #pragma omp simd
        for (int64_t w = done; w < n; ++w) {
            const int64_t j = arg[w];
            const float gt = theta_won[w] > 0.0f ? g[w] * feat_won[w] : 0.0f;
            a0[w] += gt * d[3 * j];
            a1[w] += gt * d[3 * j + 1];
            a2[w] += gt * d[3 * j + 2];
        }
    } else {
        #pragma omp simd
        for (int64_t w = done; w < n; ++w) {
            const int64_t j = arg[w];
            const float gt = theta_won[w] > 0.0f ? g[w] : 0.0f;
            a0[w] += gt * d[3 * j];
            a1[w] += gt * d[3 * j + 1];
            a2[w] += gt * d[3 * j + 2];
        }
    }
}

void gpv_neighbor_argmax_backward(const float *grad, const float *dirs, const int64_t *index,
                                  const uint8_t *arg, const float *theta_won,
                                  const float *feat_won, float *grad_unit,
                                  float *grad_features, int64_t rows, int64_t k,
                                  int64_t width, int64_t c_num, int threads) {
    #pragma omp parallel num_threads(threads)
    {
        int64_t w0, w1;
        thread_columns(width, &w0, &w1);
        const int64_t n = w1 - w0;
        if (n > 0) {
            double s0[n], s1[n], s2[n];  /* sums over all rows: double */
            float a0[n], a1[n], a2[n];
            for (int64_t w = 0; w < n; ++w) { s0[w] = 0.0; s1[w] = 0.0; s2[w] = 0.0; }
            for (int64_t r0 = 0; r0 < rows; r0 += GPV_NB_ROWS) {
                const int64_t r1 = r0 + GPV_NB_ROWS < rows ? r0 + GPV_NB_ROWS : rows;
                for (int64_t w = 0; w < n; ++w) { a0[w] = 0.0f; a1[w] = 0.0f; a2[w] = 0.0f; }
                for (int64_t r = r0; r < r1; ++r) {
                    const int64_t o = r * width;
                    const float *d = dirs + r * k * 3;
                    /* Segments of the range that stay inside one c_num-column span, over which
                       the row's gradient is contiguous. */
                    for (int64_t a = w0; a < w1;) {
                        const int64_t span_end = (a / c_num + 1) * c_num;
                        const int64_t b = span_end < w1 ? span_end : w1;
                        const float *g = grad + r * c_num + a % c_num;
                        argmax_backward_sums(g, d, arg + o + a, theta_won + o + a,
                                             feat_won ? feat_won + o + a : NULL, k, b - a,
                                             a0 + (a - w0), a1 + (a - w0), a2 + (a - w0));
                        if (grad_features) {
                            const int64_t *ix = index + r * k;
                            const uint8_t *aw = arg + o;
                            for (int64_t w = a; w < b; ++w)
                                grad_features[ix[aw[w]] * width + w] +=
                                    g[w - a] * theta_won[o + w];
                        }
                        a = b;
                    }
                }
                for (int64_t w = 0; w < n; ++w) { s0[w] += a0[w]; s1[w] += a1[w]; s2[w] += a2[w]; }
            }
            for (int64_t w = 0; w < n; ++w) {
                grad_unit[w0 + w] += (float)s0[w];
                grad_unit[width + w0 + w] += (float)s1[w];
                grad_unit[2 * width + w0 + w] += (float)s2[w];
            }
        }
    }
}

/* gpv_graph_rows with bf16 support features (widened exactly, products and maxima in fp32):
   AVX-512 only (16 columns per vector, GPV_WB columns per block); elsewhere the caller
   widens to fp32 and uses gpv_graph_rows. Returns 0 when not built with AVX-512. */
int gpv_graph_rows_bf16(const float *dirs, const int64_t *index, const uint16_t *support,
                        int64_t ld_support, const float *units, float *out, int64_t rows,
                        int64_t k, int64_t width, int64_t s_num, int threads) {
#ifdef __AVX512F__
    if (width % GPV_WB != 0) return 0;
    graph_rows_avx512(dirs, index, NULL, support, ld_support, NULL, units, out, rows, k, width,
                      s_num, threads);
    return 1;
#else
    (void)dirs; (void)index; (void)support; (void)ld_support; (void)units; (void)out;
    (void)rows; (void)k; (void)width; (void)s_num; (void)threads;
    return 0;
#endif
}

/* Candidates of a max over points: second holds batch clouds of count rows of width bf16
   values; per cloud and column the maximum m (in fp32); the (row, column) pairs whose value
   is >= m - |m| * rel (in fp32) go, in row-major order, to pair_row / pair_col while fewer
   than capacity. Returns how many pairs there are (the caller retries with more room when
   that exceeds capacity), or -1 when out of memory. */
int64_t gpv_max_candidate_pairs(const uint16_t *second, int64_t batch, int64_t count,
                                int64_t width, float rel, int64_t *pair_row,
                                int64_t *pair_col, int64_t capacity, int threads) {
    float *lim = (float *)malloc((size_t)(batch * width) * sizeof(float));
    if (lim == NULL) return -1;
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t b = 0; b < batch; ++b) {
        const uint16_t *x = second + b * count * width;
        float *best = lim + b * width;
        for (int64_t c = 0; c < width; ++c) best[c] = -INFINITY;
        for (int64_t r = 0; r < count; ++r) {
            #pragma omp simd
            for (int64_t c = 0; c < width; ++c) {
                const float v = bf16_to_f32(x[r * width + c]);
                best[c] = v > best[c] ? v : best[c];
            }
        }
        for (int64_t c = 0; c < width; ++c) best[c] = best[c] - fabsf(best[c]) * rel;
    }
    int64_t total = 0;
    for (int64_t r = 0; r < batch * count; ++r) {
        const uint16_t *x = second + r * width;
        const float *l = lim + (r / count) * width;
        int64_t c = 0;
#ifdef GPV_HAVE_AVX512BF16
        /* 16 columns per compare; most blocks hold no candidate (same test: NaN never). */
        for (; c + 16 <= width; c += 16) {
            __mmask16 m = _mm512_cmp_ps_mask(load_bf16x16(x + c), _mm512_loadu_ps(l + c),
                                             _CMP_GE_OQ);
            while (m) {
                const int w = __builtin_ctz(m);
                m &= m - 1;
                if (total < capacity) { pair_row[total] = r; pair_col[total] = c + w; }
                ++total;
            }
        }
#endif
        for (; c < width; ++c) {
            if (bf16_to_f32(x[c]) >= l[c]) {
                if (total < capacity) { pair_row[total] = r; pair_col[total] = c; }
                ++total;
            }
        }
    }
    free(lim);
    return total;
}

/* out[p] = dot(a[ia[p]], b[ib[p]]) over width fp32 values (row strides lda, ldb). */
void gpv_pair_dots(const float *a, int64_t lda, const int64_t *ia, const float *b,
                   int64_t ldb, const int64_t *ib, int64_t pairs, int64_t width, float *out,
                   int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t p = 0; p < pairs; ++p) {
        const float *x = a + ia[p] * lda, *y = b + ib[p] * ldb;
        float total = 0.0f;
        #pragma omp simd reduction(+:total)
        for (int64_t w = 0; w < width; ++w) total += x[w] * y[w];
        out[p] = total;
    }
}

/* The k smallest entries of selected rows of a distance table, nearest first, equal values
   in column order (reference.smallest_k: a stable sort's first k).
   dist: rows of n floats (row stride ld); sel[r] = row of dist to scan; out[r * k ...] gets
   the column indices. Blocks of 16 columns are first compared with the current k-th value at
   once; most blocks need no insertion. Entries are visited in column order and enter only
   when strictly below the current k-th (and after the equal ones already in), which is the
   stable order; NaN and +inf never enter. Rows that could not be filled with k such entries
   get out[r * k + k - 1] = -1: the caller answers those with the reference. */
static inline void insert_sorted(float *best, int64_t *idx, int64_t k, float v, int64_t c) {
    int64_t p = k - 1;
    while (p > 0 && best[p - 1] > v) {
        best[p] = best[p - 1];
        idx[p] = idx[p - 1];
        --p;
    }
    best[p] = v;
    idx[p] = c;
}

/* The k smallest of row[0 .. n) into idx (nearest first, equal values in column order);
   returns 0 where the row could not be filled (see above). */
#define GPV_LANES 32

static inline int select_k(const float *row, int64_t n, int64_t k, int64_t *idx) {
    float best[k];
    for (int64_t i = 0; i < k; ++i) { best[i] = INFINITY; idx[i] = -1; }
    /* Bound: the k-th smallest of the GPV_LANES column minima of the row read as
       (n / GPV_LANES, GPV_LANES) (entries at distinct places, so at least k entries are <=
       it and every one of the k smallest is too). Entries above the bound are skipped; the rest
       are visited in column order exactly as without the bound, so the selection is the
       same, with few scalar steps. */
    float bound = INFINITY;
    if (k <= GPV_LANES && n >= 4 * GPV_LANES) {
        float lane[GPV_LANES];
        for (int w = 0; w < GPV_LANES; ++w) lane[w] = row[w];
        for (int64_t c = GPV_LANES; c + GPV_LANES <= n; c += GPV_LANES) {
            #pragma omp simd
            for (int w = 0; w < GPV_LANES; ++w)
                lane[w] = row[c + w] < lane[w] ? row[c + w] : lane[w];
        }
        float mins[k];
        for (int64_t i = 0; i < k; ++i) mins[i] = INFINITY;
        for (int w = 0; w < GPV_LANES; ++w) {
            const float m = lane[w];
            if (m < mins[k - 1]) {
                int64_t q = k - 1;
                while (q > 0 && mins[q - 1] > m) { mins[q] = mins[q - 1]; --q; }
                mins[q] = m;
            }
        }
        if (mins[k - 1] == mins[k - 1]) bound = mins[k - 1];  /* NaN: no bound */
    }
    float worst = INFINITY;
    int64_t c0 = 0;
#ifdef __AVX512F__
    const __m512 vbound = _mm512_set1_ps(bound);
    for (; c0 + 16 <= n; c0 += 16) {
        const __m512 v = _mm512_loadu_ps(row + c0);
        unsigned m = _mm512_cmp_ps_mask(v, vbound, _CMP_LE_OQ) &
                     _mm512_cmp_ps_mask(v, _mm512_set1_ps(worst), _CMP_LT_OQ);
        while (m) {
            const int w = __builtin_ctz(m);
            m &= m - 1;
            const float x = row[c0 + w];
            if (x < worst) {
                insert_sorted(best, idx, k, x, c0 + w);
                worst = best[k - 1];
            }
        }
    }
#else
    for (; c0 + 16 <= n; c0 += 16) {
        int any = 0;
        #pragma omp simd reduction(|:any)
        for (int w = 0; w < 16; ++w) any |= (row[c0 + w] < worst) & (row[c0 + w] <= bound);
        if (!any) continue;
        for (int w = 0; w < 16; ++w) {
            const float v = row[c0 + w];
            if (v < worst) {
                insert_sorted(best, idx, k, v, c0 + w);
                worst = best[k - 1];
            }
        }
    }
#endif
    for (; c0 < n; ++c0) {
        const float v = row[c0];
        if (v < worst) {
            insert_sorted(best, idx, k, v, c0);
            worst = best[k - 1];
        }
    }
    return idx[k - 1] >= 0;
}

void gpv_smallest_k(const float *dist, int64_t ld, const int64_t *sel, int64_t rows,
                    int64_t n, int64_t k, int64_t *out, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        int64_t *idx = out + r * k;
        if (!select_k(dist + sel[r] * ld, n, k, idx)) idx[k - 1] = -1;
    }
}

/* Squared distances from target row `flat` (flat index b * n_target + i into target
   (B * n_target, 3)) to the n_source points of cloud b (source_soa: per cloud 3 rows x, y, z
   of n_source values), in the reference's arithmetic: inner = fma(t2, s2, fma(t1, s1,
   t0 * s0)) (the order torch.bmm takes for 3-term products; the caller checks it once with
   gpv_dist_rows); self_mode: (-2 * inner + s_sq[j]) + t_sq[i], else (s_sq[j] + t_sq[i]) -
   2 * inner. Doubling is exact, so contraction to an FMA cannot change either sum. */
static inline void dist_row(const float *target, const float *t_sq, int64_t flat,
                            int64_t n_target, const float *source_soa, const float *s_sq,
                            int64_t n_source, int self_mode, float *row) {
    const int64_t b = flat / n_target;
    const float t0 = target[3 * flat], t1 = target[3 * flat + 1], t2 = target[3 * flat + 2];
    const float tq = t_sq[flat];
    const float *sx = source_soa + b * 3 * n_source, *sy = sx + n_source, *sz = sy + n_source;
    const float *sq = s_sq + b * n_source;
    if (self_mode) {
        #pragma omp simd
        for (int64_t j = 0; j < n_source; ++j) {
            const float inner = fmaf(t2, sz[j], fmaf(t1, sy[j], t0 * sx[j]));
            row[j] = (-2.0f * inner + sq[j]) + tq;
        }
    } else {
        #pragma omp simd
        for (int64_t j = 0; j < n_source; ++j) {
            const float inner = fmaf(t2, sz[j], fmaf(t1, sy[j], t0 * sx[j]));
            row[j] = (sq[j] + tq) - 2.0f * inner;
        }
    }
}

/* The distance rows of sel into out (rows x n_source): lets the caller check once that they
   equal the torch tables bit for bit before trusting gpv_knn. */
void gpv_dist_rows(const float *target, const float *t_sq, const int64_t *sel, int64_t rows,
                   int64_t n_target, const float *source_soa, const float *s_sq,
                   int64_t n_source, int self_mode, float *out) {
    for (int64_t r = 0; r < rows; ++r)
        dist_row(target, t_sq, sel[r], n_target, source_soa, s_sq, n_source, self_mode,
                 out + r * n_source);
}

/* Fused distances + selection (gpv_smallest_k on dist_row): the (B, V, V) distance table
   is never written to memory. */
void gpv_knn(const float *target, const float *t_sq, const int64_t *sel, int64_t rows,
             int64_t n_target, const float *source_soa, const float *s_sq, int64_t n_source,
             int64_t k, int self_mode, int64_t *out, int threads) {
    #pragma omp parallel num_threads(threads)
    {
        float *row = (float *)malloc((size_t)n_source * sizeof(float));
        #pragma omp for schedule(static)
        for (int64_t r = 0; r < rows; ++r) {
            int64_t *idx = out + r * k;
            if (row == NULL) { idx[k - 1] = -1; continue; }
            dist_row(target, t_sq, sel[r], n_target, source_soa, s_sq, n_source, self_mode,
                     row);
            if (!select_k(row, n_source, k, idx)) idx[k - 1] = -1;
        }
        free(row);
    }
}

/* ---- bf16 x bf16 -> fp32 matrix products on AMX tiles ------------------------------------
   torch's CPU matmul rounds a bf16 product's output to bf16; these keep the fp32 accumulator.
   Built only where the compiler targets AMX (-march=native on such a CPU); gpv_amx_compiled()
   says whether it was, and gpv_amx_request() must succeed (Linux grants the tile state per
   process) before gpv_amx_gemm is called. */
#if defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__linux__)
#include <sys/syscall.h>
#include <unistd.h>

#define GPV_ARCH_REQ_XCOMP_PERM 0x1023
#define GPV_XFEATURE_XTILEDATA 18

int gpv_amx_compiled(void) { return 1; }

int gpv_amx_request(void) {
    return syscall(SYS_arch_prctl, GPV_ARCH_REQ_XCOMP_PERM, GPV_XFEATURE_XTILEDATA) == 0;
}

typedef struct {
    uint8_t palette_id;
    uint8_t start_row;
    uint8_t reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
} gpv_tile_config;

/* C (m x n fp32, row stride ldc) = A (m x k bf16, row stride lda) @ B, with B packed as
   gcn3d_kernels.amx_pack writes it: per 16-column block nb and 32-row block kb one 16 x 32
   tile whose row r holds the pairs (B[32 kb + 2 r][16 nb + c], B[32 kb + 2 r + 1][16 nb + c]),
   c = 0..15. m, n and k are multiples of 32. Each thread computes 32 x 32 blocks of C (four
   accumulator tiles) for its share of the groups of 32-column blocks. */
/* Palette 1 with all eight tiles 16 rows x 64 bytes (the layout every kernel here uses). */
static inline void amx_configure(void) {
    gpv_tile_config cfg;
    memset(&cfg, 0, sizeof cfg);
    cfg.palette_id = 1;
    for (int t = 0; t < 8; ++t) { cfg.rows[t] = 16; cfg.colsb[t] = 64; }
    _tile_loadconfig(&cfg);
}

/* Tiles 0..3 = the 32 x 32 fp32 block A[0:32, :] @ B[:, 32 nb : 32 nb + 32] (tile 0 top left,
   1 top right, 2 bottom left, 3 bottom right); a points at A's first row (row stride lda
   elements), B is packed as gcn3d_kernels.amx_pack writes it, kblocks = K / 32. */
static inline void amx_block(const uint16_t *a, int64_t lda, const uint16_t *packed,
                             int64_t nb, int64_t kblocks) {
    const uint16_t *a1 = a + 16 * lda;
    const uint16_t *b0 = packed + 2 * nb * kblocks * 512, *b1 = b0 + kblocks * 512;
    _tile_zero(0);
    _tile_zero(1);
    _tile_zero(2);
    _tile_zero(3);
    for (int64_t kb = 0; kb < kblocks; ++kb) {
        _tile_loadd(4, a + kb * 32, lda * 2);
        _tile_loadd(5, a1 + kb * 32, lda * 2);
        _tile_loadd(6, b0 + kb * 512, 64);
        _tile_loadd(7, b1 + kb * 512, 64);
        _tile_dpbf16ps(0, 4, 6);
        _tile_dpbf16ps(1, 4, 7);
        _tile_dpbf16ps(2, 5, 6);
        _tile_dpbf16ps(3, 5, 7);
    }
}

/* Tiles 0..3 (amx_block's 32 x 32 block) to c, row stride ldc floats. */
static inline void amx_store_block(float *c, int64_t ldc) {
    _tile_stored(0, c, ldc * 4);
    _tile_stored(1, c + 16, ldc * 4);
    _tile_stored(2, c + 16 * ldc, ldc * 4);
    _tile_stored(3, c + 16 * ldc + 16, ldc * 4);
}

void gpv_amx_gemm(const uint16_t *a, int64_t lda, const uint16_t *packed, float *c,
                  int64_t ldc, int64_t m, int64_t n, int64_t k, int threads) {
    /* Groups of 8 column blocks (256 columns) per task: each 32-row block of A is loaded
       into L1 once per group rather than once per column block (~15 % faster here). */
    const int64_t kblocks = k / 32, nblocks = n / 32, group = 8;
    const int64_t ngroups = (nblocks + group - 1) / group;
    #pragma omp parallel num_threads(threads)
    {
        amx_configure();
        #pragma omp for schedule(static)
        for (int64_t g = 0; g < ngroups; ++g) {
            const int64_t nb_end = (g + 1) * group < nblocks ? (g + 1) * group : nblocks;
            for (int64_t m0 = 0; m0 < m; m0 += 32) {
                for (int64_t nb = g * group; nb < nb_end; ++nb) {
                    amx_block(a + m0 * lda, lda, packed, nb, kblocks);
                    amx_store_block(c + m0 * ldc + nb * 32, ldc);
                }
            }
        }
        _tile_release();
    }
}

/* The pose heads' first two layers on point rows and their max over each cloud's points
   (network.fast_pose, bf16 with AMX):
     hidden[r] = bf16(ReLU(x[r] @ W1 + a1[i1[r]] + a2[i2[r]]))        (n1 values)
     second_j[r] = hidden[r][j h .. (j + 1) h] @ W2_j                  (c values, j < heads)
     pooled[t][j][b] = max of second_j[r] over the rows r < valid of cloud b = r / count that
                       thread t computed (the caller starts it at -inf and takes the max over t)
   with h = n1 / heads. x is m x k1 bf16 (m and k1 multiples of 32; rows from valid on are
   padding), w1 the packed k1 x n1 weights, a1 bf16 and a2 fp32 rows of n1 values, w2 the
   heads' packed h x c weights one after another, pooled threads x heads x batch x c fp32.
   Products are summed in fp32 on AMX tiles, the first layer's three terms in fp32 left to
   right and rounded once; the second layer is not rounded. Each thread takes blocks of 128
   rows and keeps their hidden rows in its own buffer, so neither layer is written out;
   returns 0 if that buffer cannot be allocated. */
int gpv_amx_heads(const uint16_t *x, int64_t m, int64_t k1, const uint16_t *w1, int64_t n1,
                  const uint16_t *a1, const int64_t *i1, const float *a2, const int64_t *i2,
                  const uint16_t *w2, int64_t heads, int64_t c, float *pooled,
                  int64_t count, int64_t valid, int threads) {
    const int64_t batch = count > 0 ? (valid + count - 1) / count : 0;
    const int64_t block = 128, h = n1 / heads, kb1 = k1 / 32, kb2 = h / 32;
    const int64_t nblocks = (m + block - 1) / block;
    int failed = 0;
    #pragma omp parallel num_threads(threads) reduction(|| : failed)
    {
        uint16_t *hid = aligned_alloc(64, (size_t)(block * n1 * 2));
        float tmp[32 * 32] __attribute__((aligned(64)));
#ifdef _OPENMP
        float *mine = pooled + omp_get_thread_num() * heads * batch * c;
#else
        float *mine = pooled;
#endif
        if (hid == NULL)
            failed = 1;
        else
            amx_configure();
        #pragma omp for schedule(dynamic, 1)
        for (int64_t blk = 0; blk < nblocks; ++blk) {
            if (hid == NULL) continue;
            const int64_t r0 = blk * block, rows = m - r0 < block ? m - r0 : block;
            for (int64_t nb = 0; nb < n1 / 32; ++nb) {
                for (int64_t mm = 0; mm < rows; mm += 32) {
                    amx_block(x + (r0 + mm) * k1, k1, w1, nb, kb1);
                    amx_store_block(tmp, 32);
                    for (int64_t rr = 0; rr < 32; ++rr) {
                        const int64_t row = r0 + mm + rr;
                        const uint16_t *y = a1 + i1[row] * n1 + nb * 32;
                        const float *z = a2 + i2[row] * n1 + nb * 32;
                        const float *t = tmp + rr * 32;
                        uint16_t *o = hid + (mm + rr) * n1 + nb * 32;
#ifdef GPV_HAVE_AVX512BF16
                        const __m512 zero = _mm512_setzero_ps();
                        __m512 v0 = _mm512_add_ps(_mm512_load_ps(t), load_bf16x16(y));
                        __m512 v1 = _mm512_add_ps(_mm512_load_ps(t + 16), load_bf16x16(y + 16));
                        v0 = _mm512_max_ps(_mm512_add_ps(v0, _mm512_loadu_ps(z)), zero);
                        v1 = _mm512_max_ps(_mm512_add_ps(v1, _mm512_loadu_ps(z + 16)), zero);
                        _mm512_storeu_si512((void *)o, (__m512i)_mm512_cvtne2ps_pbh(v1, v0));
#else
                        for (int cc = 0; cc < 32; ++cc) {
                            const float v = (t[cc] + bf16_to_f32(y[cc])) + z[cc];
                            o[cc] = f32_to_bf16(v > 0.0f ? v : 0.0f);
                        }
#endif
                    }
                }
            }
            for (int64_t j = 0; j < heads; ++j) {
                for (int64_t nb = 0; nb < c / 32; ++nb) {
                    for (int64_t mm = 0; mm < rows; mm += 32) {
                        amx_block(hid + mm * n1 + j * h, n1, w2 + j * h * c, nb, kb2);
                        amx_store_block(tmp, 32);
                        for (int64_t rr = 0; rr < 32 && r0 + mm + rr < valid; ++rr) {
                            const int64_t obj = (r0 + mm + rr) / count;
                            float *best = mine + (j * batch + obj) * c + nb * 32;
                            const float *t = tmp + rr * 32;
                            for (int cc = 0; cc < 32; ++cc)
                                best[cc] = t[cc] > best[cc] ? t[cc] : best[cc];
                        }
                    }
                }
            }
        }
        if (hid != NULL) {
            _tile_release();
            free(hid);
        }
    }
    return !failed;
}
#else
int gpv_amx_compiled(void) { return 0; }
int gpv_amx_request(void) { return 0; }
void gpv_amx_gemm(const uint16_t *a, int64_t lda, const uint16_t *packed, float *c,
                  int64_t ldc, int64_t m, int64_t n, int64_t k, int threads) {
    (void)a; (void)lda; (void)packed; (void)c; (void)ldc; (void)m; (void)n; (void)k;
    (void)threads;
}
int gpv_amx_heads(const uint16_t *x, int64_t m, int64_t k1, const uint16_t *w1, int64_t n1,
                  const uint16_t *a1, const int64_t *i1, const float *a2, const int64_t *i2,
                  const uint16_t *w2, int64_t heads, int64_t c, float *pooled,
                  int64_t count, int64_t valid, int threads) {
    (void)x; (void)m; (void)k1; (void)w1; (void)n1; (void)a1; (void)i1; (void)a2; (void)i2;
    (void)w2; (void)heads; (void)c; (void)pooled; (void)count; (void)valid;
    (void)threads;
    return 0;
}
#endif

/* ---- int8 heads: both per-point layers of the pose heads and their max over each cloud -----
   u8 activations (7-bit: 0..127) times 7-bit s8 weights (-63..63; see i8_tile_4x16 for why)
   with exact int32 sums, in the layout gpv_i8_pack makes: for each block of 8 output
   columns, for each quad of 4 inputs, 8 columns x 4 bytes. Per row r of x (K1 inputs):
     z[n]   = acc1[r, n] * sx[r] * sw1[n] + p[r] . pw[:, n] + a1[i1[r], n] + a2[i2[r], n]
     h      = ReLU(z), quantised per row and head to 7 bits with scale sh = max(h) / 127
     s_j[c] = acc2_j[r, c] * sh[r, j] * sw2[j, c]      (H inputs per head)
   and per cloud of `count` consecutive rows the maximum of each s_j column goes to
   pooled[thread][j][cloud][c] (the caller takes the max over threads). Rows are taken in
   blocks of 32 per thread; each block's hidden layer stays in the thread's buffer. */
void gpv_i8_pack(const int8_t *w, int64_t k, int64_t n, int8_t *out) {
    for (int64_t nb = 0; nb < n / 8; ++nb)
        for (int64_t kq = 0; kq < k / 4; ++kq)
            for (int64_t l = 0; l < 8; ++l)
                for (int64_t i = 0; i < 4; ++i)
                    out[((nb * (k / 4) + kq) * 8 + l) * 4 + i] = w[(kq * 4 + i) * n + nb * 8 + l];
}

/* acc (4 x 16 int32, row-major) = a (4 rows, lda bytes apart) x packed columns [16 nb, +16).
   Weights are 7-bit (|w| <= 63, i8_quantize_weights) and activations 7-bit (0..127), so each
   vpmaddubsw pair sum is at most 2 x 127 x 63 = 16002 and two of them (quads q and q + 1) add
   in int16 without saturating (32004 < 2^15) before one vpmaddwd widens them: three multiply
   instructions per 64 products instead of four (the multiply ports bound this loop on AVX2). */
static inline void i8_tile_4x16(const uint8_t *a, int64_t lda, const int8_t *packed, int64_t k,
                                int64_t nb16, int32_t *acc) {
    const int64_t kq = k / 4;
    const int8_t *b0 = packed + (2 * nb16) * kq * 32, *b1 = packed + (2 * nb16 + 1) * kq * 32;
#if defined(__AVX2__)
    const __m256i ones = _mm256_set1_epi16(1);
    __m256i c00 = _mm256_setzero_si256(), c01 = c00, c10 = c00, c11 = c00;
    __m256i c20 = c00, c21 = c00, c30 = c00, c31 = c00;
    int64_t q = 0;
    for (; q + 1 < kq; q += 2) {
        const __m256i v0 = _mm256_loadu_si256((const __m256i *)(b0 + q * 32));
        const __m256i v1 = _mm256_loadu_si256((const __m256i *)(b1 + q * 32));
        const __m256i u0 = _mm256_loadu_si256((const __m256i *)(b0 + q * 32 + 32));
        const __m256i u1 = _mm256_loadu_si256((const __m256i *)(b1 + q * 32 + 32));
        int32_t w, x;
#define GPV_I8_ROW2(i, lo, hi)                                                                 \
        memcpy(&w, a + (i) * lda + q * 4, 4);                                                  \
        memcpy(&x, a + (i) * lda + q * 4 + 4, 4);                                              \
        {                                                                                      \
            const __m256i av = _mm256_set1_epi32(w), ax = _mm256_set1_epi32(x);                \
            lo = _mm256_add_epi32(lo, _mm256_madd_epi16(_mm256_add_epi16(                      \
                _mm256_maddubs_epi16(av, v0), _mm256_maddubs_epi16(ax, u0)), ones));           \
            hi = _mm256_add_epi32(hi, _mm256_madd_epi16(_mm256_add_epi16(                      \
                _mm256_maddubs_epi16(av, v1), _mm256_maddubs_epi16(ax, u1)), ones));           \
        }
        GPV_I8_ROW2(0, c00, c01) GPV_I8_ROW2(1, c10, c11) GPV_I8_ROW2(2, c20, c21)
        GPV_I8_ROW2(3, c30, c31)
#undef GPV_I8_ROW2
    }
    for (; q < kq; ++q) {  /* an odd last quad */
        const __m256i v0 = _mm256_loadu_si256((const __m256i *)(b0 + q * 32));
        const __m256i v1 = _mm256_loadu_si256((const __m256i *)(b1 + q * 32));
        int32_t w;
#define GPV_I8_ROW(i, lo, hi)                                                                  \
        memcpy(&w, a + (i) * lda + q * 4, 4);                                                  \
        {                                                                                      \
            const __m256i av = _mm256_set1_epi32(w);                                           \
            lo = _mm256_add_epi32(lo, _mm256_madd_epi16(_mm256_maddubs_epi16(av, v0), ones));  \
            hi = _mm256_add_epi32(hi, _mm256_madd_epi16(_mm256_maddubs_epi16(av, v1), ones));  \
        }
        GPV_I8_ROW(0, c00, c01) GPV_I8_ROW(1, c10, c11) GPV_I8_ROW(2, c20, c21)
        GPV_I8_ROW(3, c30, c31)
#undef GPV_I8_ROW
    }
    _mm256_storeu_si256((__m256i *)(acc + 0), c00); _mm256_storeu_si256((__m256i *)(acc + 8), c01);
    _mm256_storeu_si256((__m256i *)(acc + 16), c10); _mm256_storeu_si256((__m256i *)(acc + 24), c11);
    _mm256_storeu_si256((__m256i *)(acc + 32), c20); _mm256_storeu_si256((__m256i *)(acc + 40), c21);
    _mm256_storeu_si256((__m256i *)(acc + 48), c30); _mm256_storeu_si256((__m256i *)(acc + 56), c31);
#else
    for (int i = 0; i < 64; ++i) acc[i] = 0;
    for (int64_t q = 0; q < kq; ++q)
        for (int half = 0; half < 2; ++half) {
            const int8_t *b = (half ? b1 : b0) + q * 32;
            for (int i = 0; i < 4; ++i)
                for (int l = 0; l < 8; ++l) {
                    int32_t s = 0;
                    for (int t = 0; t < 4; ++t) s += (int32_t)a[i * lda + q * 4 + t] * b[l * 4 + t];
                    acc[i * 16 + half * 8 + l] += s;
                }
        }
#endif
}

/* The same tile with the dot-product instruction vpdpbusd (4 u8 x s8 products summed into
   each int32 lane, no intermediate saturation: exactly the sums above) where the CPU has it:
   AVX-VNNI (VEX; Intel Alder Lake and later, Sapphire Rapids) in the AVX2 build, AVX512-VNNI
   (EVEX, on ymm registers) in the AVX-512 builds. One instruction instead of three per 32
   products. Compiled for that instruction only (a target attribute, not the whole build), so
   the library still loads on CPUs without it; gpv_set_int8_vnni turns it on after the caller
   checked the CPU. */
#if defined(__AVX512F__) && defined(__AVX512VL__)
#define GPV_VNNI_TARGET __attribute__((target("avx512vnni")))
#define GPV_DPBUSD(acc, a, b) _mm256_dpbusd_epi32(acc, a, b)
#define GPV_HAVE_VNNI 1
#elif defined(__AVX2__) && defined(__GNUC__) && (defined(__clang__) || __GNUC__ >= 11)
#define GPV_VNNI_TARGET __attribute__((target("avxvnni")))
#define GPV_DPBUSD(acc, a, b) _mm256_dpbusd_avx_epi32(acc, a, b)
#define GPV_HAVE_VNNI 1
#endif

static int gpv_int8_vnni = 0;

#ifdef GPV_HAVE_VNNI
GPV_VNNI_TARGET __attribute__((noinline))
static void i8_tile_4x16_vnni(const uint8_t *a, int64_t lda, const int8_t *packed, int64_t k,
                              int64_t nb16, int32_t *acc) {
    const int64_t kq = k / 4;
    const int8_t *b0 = packed + (2 * nb16) * kq * 32, *b1 = packed + (2 * nb16 + 1) * kq * 32;
    __m256i c00 = _mm256_setzero_si256(), c01 = c00, c10 = c00, c11 = c00;
    __m256i c20 = c00, c21 = c00, c30 = c00, c31 = c00;
    for (int64_t q = 0; q < kq; ++q) {
        const __m256i v0 = _mm256_loadu_si256((const __m256i *)(b0 + q * 32));
        const __m256i v1 = _mm256_loadu_si256((const __m256i *)(b1 + q * 32));
        int32_t w;
#define GPV_I8_ROW_VNNI(i, lo, hi)                                                             \
        memcpy(&w, a + (i) * lda + q * 4, 4);                                                  \
        {                                                                                      \
            const __m256i av = _mm256_set1_epi32(w);                                           \
            lo = GPV_DPBUSD(lo, av, v0);                                                       \
            hi = GPV_DPBUSD(hi, av, v1);                                                       \
        }
        GPV_I8_ROW_VNNI(0, c00, c01) GPV_I8_ROW_VNNI(1, c10, c11) GPV_I8_ROW_VNNI(2, c20, c21)
        GPV_I8_ROW_VNNI(3, c30, c31)
#undef GPV_I8_ROW_VNNI
    }
    _mm256_storeu_si256((__m256i *)(acc + 0), c00); _mm256_storeu_si256((__m256i *)(acc + 8), c01);
    _mm256_storeu_si256((__m256i *)(acc + 16), c10); _mm256_storeu_si256((__m256i *)(acc + 24), c11);
    _mm256_storeu_si256((__m256i *)(acc + 32), c20); _mm256_storeu_si256((__m256i *)(acc + 40), c21);
    _mm256_storeu_si256((__m256i *)(acc + 48), c30); _mm256_storeu_si256((__m256i *)(acc + 56), c31);
}
#endif

/* Turn the dot-product tile on (1) or off (0); returns whether it is on (0 where this build
   has none). The caller must have checked that the CPU has the instruction. */
int gpv_set_int8_vnni(int on) {
#ifdef GPV_HAVE_VNNI
    gpv_int8_vnni = on ? 1 : 0;
#else
    (void)on;
    gpv_int8_vnni = 0;
#endif
    return gpv_int8_vnni;
}

/* Which instruction the dot-product variant of this build needs ("avx_vnni", "avx512_vnni",
   as /proc/cpuinfo spells them), or "" where it has none. */
const char *gpv_int8_vnni_flag(void) {
#if defined(GPV_HAVE_VNNI) && defined(__AVX512F__)
    return "avx512_vnni";
#elif defined(GPV_HAVE_VNNI)
    return "avx_vnni";
#else
    return "";
#endif
}

static inline void i8_tile(const uint8_t *a, int64_t lda, const int8_t *packed, int64_t k,
                           int64_t nb16, int32_t *acc) {
#ifdef GPV_HAVE_VNNI
    if (gpv_int8_vnni) {
        i8_tile_4x16_vnni(a, lda, packed, k, nb16, acc);
        return;
    }
#endif
    i8_tile_4x16(a, lda, packed, k, nb16, acc);
}

/* o[0..16) = ReLU(acc * s * sw + p . pw[:, col] + y + z), left to right (pw rows ld apart) */
static inline void i8_first_epilogue(const int32_t *acc, float s, const float *sw,
                                     const float *p, const float *pw, int64_t ld,
                                     const float *y, const float *z, float *o) {
#if defined(__AVX2__)
    const __m256 vs = _mm256_set1_ps(s), p0 = _mm256_set1_ps(p[0]);
    const __m256 p1 = _mm256_set1_ps(p[1]), p2 = _mm256_set1_ps(p[2]);
    const __m256 zero = _mm256_setzero_ps();
    for (int l = 0; l < 16; l += 8) {
        __m256 v = _mm256_cvtepi32_ps(_mm256_loadu_si256((const __m256i *)(acc + l)));
        v = _mm256_mul_ps(_mm256_mul_ps(v, vs), _mm256_loadu_ps(sw + l));
        __m256 t = _mm256_mul_ps(p0, _mm256_loadu_ps(pw + l));
        t = _mm256_add_ps(t, _mm256_mul_ps(p1, _mm256_loadu_ps(pw + ld + l)));
        t = _mm256_add_ps(t, _mm256_mul_ps(p2, _mm256_loadu_ps(pw + 2 * ld + l)));
        v = _mm256_add_ps(v, t);
        v = _mm256_add_ps(_mm256_add_ps(v, _mm256_loadu_ps(y + l)), _mm256_loadu_ps(z + l));
        _mm256_storeu_ps(o + l, _mm256_max_ps(v, zero));
    }
#else
    for (int l = 0; l < 16; ++l) {
        float v = ((float)acc[l] * s) * sw[l];
        v += (p[0] * pw[l] + p[1] * pw[ld + l]) + p[2] * pw[2 * ld + l];
        v = (v + y[l]) + z[l];
        o[l] = v > 0.0f ? v : 0.0f;
    }
#endif
}

/* q[0..n) = round(h / scale) with scale = max(h) / 127 (1 for an all-zero row); returns the
   scale. h >= 0; n a multiple of 32. Rounds half to even, as torch.round. The heads' hidden
   rows, in the kernel's inner loop: it multiplies by 1 / scale where gpv_i8_quantize_rows (and
   the torch reference) divide, which can move a value lying at a half step by one level; a
   division here made this kernel 1-4 % slower (AMD EPYC, 5 x 1028 and 5 x 256 rows). */
static inline float i8_quantize_row(const float *h, int64_t n, uint8_t *q) {
    float top = 0.0f;
#if defined(__AVX2__)
    __m256 vmax = _mm256_setzero_ps();
    for (int64_t t = 0; t < n; t += 8) vmax = _mm256_max_ps(vmax, _mm256_loadu_ps(h + t));
    float lanes[8];
    _mm256_storeu_ps(lanes, vmax);
    for (int l = 0; l < 8; ++l) top = lanes[l] > top ? lanes[l] : top;
#else
    for (int64_t t = 0; t < n; ++t) top = h[t] > top ? h[t] : top;
#endif
    const float scale = top > 0.0f ? top / 127.0f : 1.0f;
#if defined(__AVX2__)
    const __m256 inv = _mm256_set1_ps(1.0f / scale);
    const __m256i order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    for (int64_t t = 0; t < n; t += 32) {
        const __m256i v0 = _mm256_cvtps_epi32(_mm256_mul_ps(_mm256_loadu_ps(h + t), inv));
        const __m256i v1 = _mm256_cvtps_epi32(_mm256_mul_ps(_mm256_loadu_ps(h + t + 8), inv));
        const __m256i v2 = _mm256_cvtps_epi32(_mm256_mul_ps(_mm256_loadu_ps(h + t + 16), inv));
        const __m256i v3 = _mm256_cvtps_epi32(_mm256_mul_ps(_mm256_loadu_ps(h + t + 24), inv));
        const __m256i b = _mm256_packus_epi16(_mm256_packs_epi32(v0, v1),
                                              _mm256_packs_epi32(v2, v3));
        _mm256_storeu_si256((__m256i *)(q + t), _mm256_permutevar8x32_epi32(b, order));
    }
#else
    const float inv = 1.0f / scale;
    for (int64_t t = 0; t < n; ++t) q[t] = (uint8_t)lrintf(h[t] * inv);
#endif
    return scale;
}

/* best[0..16) = max(best, acc * s * sw) */
static inline void i8_second_max(const int32_t *acc, float s, const float *sw, float *best) {
#if defined(__AVX2__)
    const __m256 vs = _mm256_set1_ps(s);
    for (int l = 0; l < 16; l += 8) {
        __m256 v = _mm256_cvtepi32_ps(_mm256_loadu_si256((const __m256i *)(acc + l)));
        v = _mm256_mul_ps(_mm256_mul_ps(v, vs), _mm256_loadu_ps(sw + l));
        _mm256_storeu_ps(best + l, _mm256_max_ps(_mm256_loadu_ps(best + l), v));
    }
#else
    for (int l = 0; l < 16; ++l) {
        const float v = ((float)acc[l] * s) * sw[l];
        best[l] = v > best[l] ? v : best[l];
    }
#endif
}

/* The activation quantisation of i8_quantize_rows for a whole matrix: per row r of x (m x k,
   non-negative fp32), scale[r] = max(x[r]) / 127 (1 for an all-zero row) and
   q[r, :] = round_half_even(x[r, :] / scale[r]) clamped to 0..127, with a true division as
   torch's, so the result equals the torch reference bit for bit. Rows are split over threads. */
void gpv_i8_quantize_rows(const float *x, int64_t m, int64_t k, uint8_t *q, float *scale,
                          int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < m; ++r) {
        const float *xr = x + r * k;
        uint8_t *qr = q + r * k;
        float top = 0.0f;
        int64_t t = 0;
#if defined(__AVX2__)
        __m256 vmax = _mm256_setzero_ps();
        for (; t + 8 <= k; t += 8) vmax = _mm256_max_ps(vmax, _mm256_loadu_ps(xr + t));
        float lanes[8];
        _mm256_storeu_ps(lanes, vmax);
        for (int l = 0; l < 8; ++l) top = lanes[l] > top ? lanes[l] : top;
#endif
        for (; t < k; ++t) top = xr[t] > top ? xr[t] : top;
        float s = top / 127.0f;
        if (!(s > 0.0f)) s = 1.0f;
        scale[r] = s;
        t = 0;
#if defined(__AVX2__)
        const __m256 vs = _mm256_set1_ps(s), lo = _mm256_setzero_ps();
        const __m256 hi = _mm256_set1_ps(127.0f);
        for (; t + 8 <= k; t += 8) {
            __m256 v = _mm256_div_ps(_mm256_loadu_ps(xr + t), vs);
            v = _mm256_round_ps(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
            v = _mm256_min_ps(_mm256_max_ps(v, lo), hi);
            const __m256i i32 = _mm256_cvtps_epi32(v);
            const __m128i i16 = _mm_packs_epi32(_mm256_castsi256_si128(i32),
                                                _mm256_extracti128_si256(i32, 1));
            _mm_storel_epi64((__m128i *)(qr + t), _mm_packus_epi16(i16, i16));
        }
#endif
        for (; t < k; ++t) {
            float v = nearbyintf(xr[t] / s);
            v = v < 0.0f ? 0.0f : (v > 127.0f ? 127.0f : v);
            qr[t] = (uint8_t)v;
        }
    }
}

/* A plain int8 product for the pose heads' level-1 / level-2 terms: out (M x N fp32) =
   (x @ W) * sx[r] * sw[n] for u8 rows x (M x K, 7-bit, M a multiple of 4) and 7-bit s8
   weights W (-63..63) in gpv_i8_pack's layout (N a multiple of 16), exact int32 sums. Threads
   take column blocks of 16 (so each block's packed weights stay in L1 while every row block
   passes over them). */
void gpv_i8_gemm(const uint8_t *x, const float *sx, int64_t m, int64_t k, const int8_t *w,
                 const float *sw, int64_t n, float *out, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t nb = 0; nb < n / 16; ++nb) {
        int32_t acc[64];
        for (int64_t r0 = 0; r0 < m; r0 += 4) {
            i8_tile(x + r0 * k, k, w, k, nb, acc);
            for (int i = 0; i < 4; ++i) {
                const float s = sx[r0 + i];
                float *o = out + (r0 + i) * n + nb * 16;
                for (int l = 0; l < 16; ++l) o[l] = (float)acc[i * 16 + l] * s * sw[nb * 16 + l];
            }
        }
    }
}

int gpv_i8_heads(const uint8_t *x, const float *sx, int64_t m, int64_t k1, const int8_t *w1,
                 const float *sw1, int64_t n1, const float *p, const float *pw,
                 const float *a1, const int64_t *i1, const float *a2, const int64_t *i2,
                 const int8_t *w2, const float *sw2, int64_t heads, int64_t c, float *pooled,
                 int64_t count, int64_t valid, int threads) {
    const int64_t batch = count > 0 ? (valid + count - 1) / count : 0;
    const int64_t block = 32, h = n1 / heads;
    const int64_t nblocks = (m + block - 1) / block;
    int failed = 0;
    #pragma omp parallel num_threads(threads) reduction(|| : failed)
    {
        float *hid = aligned_alloc(64, (size_t)(block * n1) * sizeof(float));
        uint8_t *hq = aligned_alloc(64, (size_t)(block * n1));
        float *sh = malloc((size_t)(block * heads) * sizeof(float));
        int32_t acc[64];
#ifdef _OPENMP
        float *mine = pooled + omp_get_thread_num() * heads * batch * c;
#else
        float *mine = pooled;
#endif
        if (hid == NULL || hq == NULL || sh == NULL) failed = 1;
        #pragma omp for schedule(dynamic, 1)
        for (int64_t blk = 0; blk < nblocks; ++blk) {
            if (failed) continue;
            const int64_t r0 = blk * block, rows = m - r0 < block ? m - r0 : block;
            /* first layer, its epilogue and ReLU: fp32 hidden rows in hid */
            for (int64_t nb = 0; nb < n1 / 16; ++nb)
                for (int64_t rr = 0; rr < rows; rr += 4) {
                    i8_tile(x + (r0 + rr) * k1, k1, w1, k1, nb, acc);
                    for (int i = 0; i < 4; ++i) {
                        const int64_t row = r0 + rr + i, col = nb * 16;
                        i8_first_epilogue(acc + i * 16, sx[row], sw1 + col, p + row * 3,
                                          pw + col, n1, a1 + i1[row] * n1 + col,
                                          a2 + i2[row] * n1 + col, hid + (rr + i) * n1 + col);
                    }
                }
            /* 7-bit quantisation of each row's hidden values, per head */
            for (int64_t rr = 0; rr < rows; ++rr)
                for (int64_t j = 0; j < heads; ++j)
                    sh[rr * heads + j] = i8_quantize_row(hid + rr * n1 + j * h, h,
                                                         hq + rr * n1 + j * h);
            /* second layers and the max over each cloud's rows */
            for (int64_t j = 0; j < heads; ++j)
                for (int64_t nb = 0; nb < c / 16; ++nb)
                    for (int64_t rr = 0; rr < rows; rr += 4) {
                        i8_tile(hq + rr * n1 + j * h, n1, w2 + j * h * c, h, nb, acc);
                        for (int i = 0; i < 4 && r0 + rr + i < valid; ++i) {
                            const int64_t row = r0 + rr + i, obj = row / count;
                            i8_second_max(acc + i * 16, sh[(rr + i) * heads + j],
                                          sw2 + j * c + nb * 16,
                                          mine + (j * batch + obj) * c + nb * 16);
                        }
                    }
        }
        free(hid);
        free(hq);
        free(sh);
    }
    return !failed;
}

/* ---- Batch norm with batch statistics + ReLU over rows (R, C), row-major fp32 (training) ----
   y = max(x * scale + shift, 0) with per-column scale = weight / sqrt(var + eps) and
   shift = bias - mean * scale. The column sums are taken over blocks of GPV_BN_BLOCK rows in
   float and added to per-thread double partials ((threads, 2, C), zeroed by the caller, summed
   by the caller in thread order): the results depend on the thread count, never on timing.
   The backward recomputes the ReLU mask from x with the same float operations as the forward
   (no contraction in ISO C mode), so it needs neither y nor a stored mask. */
#define GPV_BN_BLOCK 32

static inline int gpv_thread_num(void) {
#ifdef _OPENMP
    return omp_get_thread_num();
#else
    return 0;
#endif
}

/* One row's contribution to a block's float column sums: without g, of d = x - centre and
   d * d; with g, of m * g and m * g * d, where m = (x * scale + shift > 0). */
static inline void bn_row_sums(const float *xr, const float *gr, const float *scale,
                               const float *shift, const float *centre, int64_t c, float *a1,
                               float *a2) {
    if (gr == NULL) {
        #pragma omp simd
        for (int64_t j = 0; j < c; ++j) {
            const float d = xr[j] - centre[j];
            a1[j] += d;
            a2[j] += d * d;
        }
    } else {
        #pragma omp simd
        for (int64_t j = 0; j < c; ++j) {
            const float v = xr[j] * scale[j] + shift[j];
            const float mg = v > 0.0f ? gr[j] : 0.0f;
            a1[j] += mg;
            a2[j] += mg * (xr[j] - centre[j]);
        }
    }
}

/* Column sums of bn_row_sums over all rows into partials[t, 0 | 1, :] (g may be NULL).
   Returns 0 where a thread could not allocate its block sums (the partials are then
   incomplete). */
static int bn_column_sums(const float *x, const float *g, const float *scale,
                          const float *shift, const float *centre, int64_t rows, int64_t c,
                          double *partials, int threads) {
    const int64_t blocks = (rows + GPV_BN_BLOCK - 1) / GPV_BN_BLOCK;
    int failed = 0;
    #pragma omp parallel num_threads(threads) reduction(|| : failed)
    {
        double *s1 = partials + (int64_t)gpv_thread_num() * 2 * c, *s2 = s1 + c;
        float *a1 = malloc((size_t)(2 * c) * sizeof(float)), *a2 = a1 + c;
        failed = a1 == NULL;
        #pragma omp for schedule(static)
        for (int64_t b = 0; b < blocks; ++b) {
            if (a1 == NULL) continue;
            const int64_t r1 = (b + 1) * GPV_BN_BLOCK < rows ? (b + 1) * GPV_BN_BLOCK : rows;
            memset(a1, 0, (size_t)(2 * c) * sizeof(float));
            for (int64_t r = b * GPV_BN_BLOCK; r < r1; ++r)
                bn_row_sums(x + r * c, g ? g + r * c : NULL, scale, shift, centre, c, a1, a2);
            for (int64_t j = 0; j < c; ++j) {
                s1[j] += a1[j];
                s2[j] += a2[j];
            }
        }
        free(a1);
    }
    return !failed;
}

/* partials[t, 0, j] += sum of (x - centre[j]), partials[t, 1, j] += sum of its square.
   Returns 0 if out of memory. */
int gpv_bn_sums(const float *x, const float *centre, int64_t rows, int64_t c,
                double *partials, int threads) {
    return bn_column_sums(x, NULL, NULL, NULL, centre, rows, c, partials, threads);
}

/* y = max(x * scale + shift, 0). */
void gpv_bn_relu_apply(const float *x, const float *scale, const float *shift, float *y,
                       int64_t rows, int64_t c, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        const float *xr = x + r * c;
        float *yr = y + r * c;
        #pragma omp simd
        for (int64_t j = 0; j < c; ++j) {
            const float v = xr[j] * scale[j] + shift[j];
            yr[j] = v > 0.0f ? v : 0.0f;
        }
    }
}

/* With m = (x * scale + shift > 0): partials[t, 0, j] += sum of m * g and
   partials[t, 1, j] += sum of m * g * (x - centre[j]). Returns 0 if out of memory. */
int gpv_bn_relu_grad_sums(const float *g, const float *x, const float *scale,
                          const float *shift, const float *centre, int64_t rows, int64_t c,
                          double *partials, int threads) {
    return bn_column_sums(x, g, scale, shift, centre, rows, c, partials, threads);
}

/* dx = m * g * scale + k1 + k2 * (x - centre): the batch-norm input gradient (per-column k1,
   k2; centred so that k1 stays of the gradient's size). */
void gpv_bn_relu_grad_input(const float *g, const float *x, const float *scale,
                            const float *shift, const float *centre, const float *k1,
                            const float *k2, float *dx, int64_t rows, int64_t c, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        const float *xr = x + r * c, *gr = g + r * c;
        float *o = dx + r * c;
        #pragma omp simd
        for (int64_t j = 0; j < c; ++j) {
            const float v = xr[j] * scale[j] + shift[j];
            const float mg = v > 0.0f ? gr[j] * scale[j] : 0.0f;
            o[j] = mg + (k1[j] + k2[j] * (xr[j] - centre[j]));
        }
    }
}

/* out[r] = table[rows[r, 0]] + table[rows[r, 1]], rows of c values (indices checked by the
   caller). */
void gpv_row_pair_sum(const float *table, const int64_t *rows, float *out, int64_t n,
                      int64_t c, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < n; ++r) {
        const float *a = table + rows[2 * r] * c, *b = table + rows[2 * r + 1] * c;
        float *o = out + r * c;
        #pragma omp simd
        for (int64_t j = 0; j < c; ++j) o[j] = a[j] + b[j];
    }
}

/* The gradient of gpv_row_pair_sum for the table: gtable[rows[r, i]] += grad[r] for every r
   in order, i = 0 then 1, into a zeroed gtable (table_rows x c). Each thread owns one
   contiguous range of columns (multiples of 16), so there is no race and the sums do not
   depend on the thread count. */
void gpv_row_pair_sum_backward(const float *grad, const int64_t *rows, int64_t n, int64_t c,
                               float *gtable, int threads) {
    #pragma omp parallel num_threads(threads)
    {
        int64_t lo, hi;
        thread_columns(c, &lo, &hi);
        if (lo < hi) {
            for (int64_t r = 0; r < n; ++r) {
                const float *g = grad + r * c;
                float *a = gtable + rows[2 * r] * c, *b = gtable + rows[2 * r + 1] * c;
                #pragma omp simd
                for (int64_t j = lo; j < hi; ++j) a[j] += g[j];
                #pragma omp simd
                for (int64_t j = lo; j < hi; ++j) b[j] += g[j];
            }
        }
    }
}
