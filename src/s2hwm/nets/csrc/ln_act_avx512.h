// AVX-512 blocks of the per-row LayerNorm (+ SiLU) of ln_act.cpp: 16 rows of C = 16 K floats
// at a time. The scalar loops there are vectorised by the compiler along a row, but short rows
// (16-64 channels: the conv maps) then spend most of their time in per-row horizontal sums
// and in scalar bf16 conversions. Here the 16 rows' sums are reduced together by one transpose
// tree (~3 operations per row instead of ~9), bf16 <-> fp32 conversions are vector integer
// operations (round to nearest even, NaN -> 0x7FC0: bitwise c10::BFloat16's), and SiLU's
// sigmoid is an inline exp polynomial and a Newton-refined reciprocal (~2 ulp; the scalar loops
// call expf and divide). Same arithmetic otherwise (fp32, two-pass variance, fp32 weight / bias
// partial sums flushed to fp64 every <= 64 rows); the order of the additions within a row
// differs.
#pragma once

#if defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512DQ__)
#define S2HWM_AVX512 1
#include <immintrin.h>

#include <c10/util/BFloat16.h>

#include <cstdint>
#include <type_traits>


namespace s2hwm_avx512 {

inline __m512 load(const float* p) { return _mm512_loadu_ps(p); }
inline __m512 load(const c10::BFloat16* p) {
  const __m256i h = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(p));
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16));
}
inline void store(float* p, __m512 v) { _mm512_storeu_ps(p, v); }
inline void store(c10::BFloat16* p, __m512 v) {
#ifdef __AVX512BF16__
  // one instruction, round to nearest even: c10::BFloat16's bits except for NaN payloads and
  // denormals (flushed to zero), which LayerNorm outputs and gradients do not produce
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(p), (__m256i)_mm512_cvtneps_pbh(v));
  return;
#endif
  const __m512i u = _mm512_castps_si512(v);
  const __m512i lsb = _mm512_and_si512(_mm512_srli_epi32(u, 16), _mm512_set1_epi32(1));
  __m512i r = _mm512_srli_epi32(_mm512_add_epi32(u, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7FFF))), 16);
  r = _mm512_mask_mov_epi32(r, _mm512_cmp_ps_mask(v, v, _CMP_UNORD_Q), _mm512_set1_epi32(0x7FC0));
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(p), _mm512_cvtepi32_epi16(r));
}

// s[i] = sum of the 16 lanes of a[i], for 16 vectors (a is overwritten).
inline __m512 row_sums(__m512* a) {
  // 16 -> 8: 128-bit lanes of a[j] = (row 2j, row 2j, row 2j + 1, row 2j + 1), 4 sums each
  for (int j = 0; j < 8; ++j) {
    const __m512 x = a[2 * j], y = a[2 * j + 1];
    a[j] = _mm512_add_ps(_mm512_shuffle_f32x4(x, y, 0x44), _mm512_shuffle_f32x4(x, y, 0xEE));
  }
  // 8 -> 4: 128-bit lane l of a[j] = row 4j + l, 4 sums
  for (int j = 0; j < 4; ++j) {
    const __m512 x = a[2 * j], y = a[2 * j + 1];
    a[j] = _mm512_add_ps(_mm512_shuffle_f32x4(x, y, 0x88), _mm512_shuffle_f32x4(x, y, 0xDD));
  }
  // 4 -> 2: 128-bit lane l of a[j] = (row 8j + l, row 8j + 4 + l), 2 sums each
  for (int j = 0; j < 2; ++j) {
    const __m512 x = a[2 * j], y = a[2 * j + 1];
    a[j] = _mm512_add_ps(_mm512_shuffle_ps(x, y, 0x44), _mm512_shuffle_ps(x, y, 0xEE));
  }
  // 2 -> 1: float 4l + e = row 4e + l; one permutation puts row i at float i
  const __m512 s = _mm512_add_ps(_mm512_shuffle_ps(a[0], a[1], 0x88), _mm512_shuffle_ps(a[0], a[1], 0xDD));
  const __m512i order = _mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15);
  return _mm512_permutexvar_ps(order, s);
}

// exp(x) for x in [-87, 87] (callers clamp): x = n ln2 + r, |r| <= ln2 / 2, e^r by its
// degree-7 Taylor polynomial (truncation < 3e-9 relative), times 2^n by scalef: within ~2 ulp
// of expf, without the call and special cases of glibc's vector expf.
inline __m512 exp_clamped(__m512 x) {
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693145751953125f), x);  // ln2, hi part
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.428606765330187045e-06f), r);   // and lo part
  __m512 p = _mm512_set1_ps(1.0f / 5040);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 720));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 120));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 24));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 6));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.5f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f));
  return _mm512_scalef_ps(p, n);
}

// sigmoid(z) = 1 / (1 + e^-z): the reciprocal by its 14-bit estimate and one Newton step
// (~1 ulp); e^-z clamped at e^87, where sigmoid is below 1e-37 anyway.
inline __m512 sigmoid(__m512 z) {
  const __m512 one = _mm512_set1_ps(1.0f);
  const __m512 x = _mm512_min_ps(_mm512_max_ps(_mm512_sub_ps(_mm512_setzero_ps(), z),
                                               _mm512_set1_ps(-87.0f)),
                                 _mm512_set1_ps(87.0f));
  const __m512 y = _mm512_add_ps(one, exp_clamped(x));
  const __m512 r = _mm512_rcp14_ps(y);
  return _mm512_mul_ps(r, _mm512_fnmadd_ps(y, r, _mm512_set1_ps(2.0f)));
}

// The sigmoid for bf16 outputs (8-bit significands: a relative step of 2^-8): e^-z by a
// degree-5 polynomial after a one-constant range reduction (truncation < 2.5e-6 relative),
// one clamp (z >= -87: e^-z stays finite, where the Newton step would make inf * 0 = NaN;
// large z needs none, scalef goes to 0), the reciprocal as above: ~3e-6
// relative, far below a bf16 step: the bf16 LayerNorm + SiLU outputs differ from those of the
// scalar loops (expf) in ~0.007% of values, by one bf16 step (65536 x 64 normal inputs).
// 15 operations instead of 19: the bf16 kernels 15-25% faster.
inline __m512 sigmoid_bf16(__m512 z_in) {
  const __m512 one = _mm512_set1_ps(1.0f);
  const __m512 z = _mm512_max_ps(z_in, _mm512_set1_ps(-87.0f));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(z, _mm512_set1_ps(-1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  // r = -z - n ln2
  const __m512 r = _mm512_sub_ps(_mm512_setzero_ps(),
                                 _mm512_fmadd_ps(n, _mm512_set1_ps(0.693147180559945309f), z));
  __m512 p = _mm512_set1_ps(1.0f / 120);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 24));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 6));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.5f));
  p = _mm512_fmadd_ps(p, r, one);
  p = _mm512_fmadd_ps(p, r, one);
  const __m512 y = _mm512_add_ps(one, _mm512_scalef_ps(p, n));
  const __m512 rc = _mm512_rcp14_ps(y);
  return _mm512_mul_ps(rc, _mm512_fnmadd_ps(y, rc, _mm512_set1_ps(2.0f)));
}

// sigmoid and SiLU at the precision the output type T keeps.
template <typename T>
inline __m512 sigmoid_t(__m512 z) {
  if constexpr (std::is_same_v<T, c10::BFloat16>) return sigmoid_bf16(z);
  else return sigmoid(z);
}

template <typename T>
inline __m512 silu(__m512 z) { return _mm512_mul_ps(z, sigmoid_t<T>(z)); }

// Forward of rows [i0, i0 + 16): y, mean, rstd. buf: 16 * C floats.
template <typename T, int K>
inline void forward_block(const T* __restrict__ x, const float* __restrict__ w,
                          const float* __restrict__ b, T* __restrict__ y, float* __restrict__ mean,
                          float* __restrict__ rstd, float eps, bool act, float* __restrict__ buf) {
  constexpr int C = 16 * K;
  const __m512 inv_c = _mm512_set1_ps(1.0f / C);
  __m512 part[16];
  for (int r = 0; r < 16; ++r) {
    __m512 s = _mm512_setzero_ps();
    for (int k = 0; k < K; ++k) {
      const __m512 v = load(x + r * C + 16 * k);
      _mm512_storeu_ps(buf + r * C + 16 * k, v);
      s = _mm512_add_ps(s, v);
    }
    part[r] = s;
  }
  const __m512 m = _mm512_mul_ps(row_sums(part), inv_c);
  alignas(64) float ms[16];
  _mm512_store_ps(ms, m);
  for (int r = 0; r < 16; ++r) {
    const __m512 mr = _mm512_set1_ps(ms[r]);
    __m512 q = _mm512_setzero_ps();
    for (int k = 0; k < K; ++k) {
      const __m512 d = _mm512_sub_ps(_mm512_loadu_ps(buf + r * C + 16 * k), mr);
      _mm512_storeu_ps(buf + r * C + 16 * k, d);
      q = _mm512_fmadd_ps(d, d, q);
    }
    part[r] = q;
  }
  const __m512 var = _mm512_add_ps(_mm512_mul_ps(row_sums(part), inv_c), _mm512_set1_ps(eps));
  const __m512 rs = _mm512_div_ps(_mm512_set1_ps(1.0f), _mm512_sqrt_ps(var));
  _mm512_storeu_ps(mean, m);
  _mm512_storeu_ps(rstd, rs);
  alignas(64) float rr[16];
  _mm512_store_ps(rr, rs);
  for (int r = 0; r < 16; ++r) {
    const __m512 sr = _mm512_set1_ps(rr[r]);
    for (int k = 0; k < K; ++k) {
      __m512 z = _mm512_mul_ps(_mm512_loadu_ps(buf + r * C + 16 * k), sr);
      z = _mm512_fmadd_ps(z, _mm512_loadu_ps(w + 16 * k), _mm512_loadu_ps(b + 16 * k));
      store(y + r * C + 16 * k, act ? silu<T>(z) : z);
    }
  }
}

// Backward of rows [i0, i0 + 16): gx, and the fp32 weight / bias partial sums aw, ab [C] added
// to. buf: 32 * C floats.
template <typename T, int K>
inline void backward_block(const T* __restrict__ x, const T* __restrict__ gy,
                           const float* __restrict__ w, const float* __restrict__ b,
                           const float* __restrict__ mean, const float* __restrict__ rstd,
                           T* __restrict__ gx, float* __restrict__ aw, float* __restrict__ ab,
                           bool act, float* __restrict__ buf) {
  constexpr int C = 16 * K;
  float* __restrict__ xh = buf;           // [16, C] normalised x
  float* __restrict__ dz = buf + 16 * C;  // [16, C] gradient at the LayerNorm's output
  const __m512 one = _mm512_set1_ps(1.0f);
  __m512 pa[16], pb[16];
  for (int r = 0; r < 16; ++r) {
    const __m512 mr = _mm512_set1_ps(mean[r]), sr = _mm512_set1_ps(rstd[r]);
    __m512 sa = _mm512_setzero_ps(), sb = _mm512_setzero_ps();
    for (int k = 0; k < K; ++k) {
      const int o = r * C + 16 * k;
      const __m512 h = _mm512_mul_ps(_mm512_sub_ps(load(x + o), mr), sr);
      __m512 g = load(gy + o);
      const __m512 wk = _mm512_loadu_ps(w + 16 * k);
      if (act) {
        const __m512 z = _mm512_fmadd_ps(h, wk, _mm512_loadu_ps(b + 16 * k));
        const __m512 sg = sigmoid_t<T>(z);
        // g *= sg * (1 + z * (1 - sg))
        g = _mm512_mul_ps(g, _mm512_mul_ps(sg, _mm512_fmadd_ps(z, _mm512_sub_ps(one, sg), one)));
      }
      _mm512_storeu_ps(xh + o, h);
      _mm512_storeu_ps(dz + o, g);
      const __m512 d = _mm512_mul_ps(g, wk);
      sa = _mm512_add_ps(sa, d);
      sb = _mm512_fmadd_ps(d, h, sb);
    }
    pa[r] = sa;
    pb[r] = sb;
  }
  // weight / bias gradients over the block's rows: two independent chains per channel group
  for (int k = 0; k < K; ++k) {
    __m512 w0 = _mm512_setzero_ps(), w1 = w0, b0 = w0, b1 = w0;
    for (int r = 0; r < 16; r += 2) {
      const int o = r * C + 16 * k;
      const __m512 g0 = _mm512_loadu_ps(dz + o), g1 = _mm512_loadu_ps(dz + o + C);
      w0 = _mm512_fmadd_ps(g0, _mm512_loadu_ps(xh + o), w0);
      w1 = _mm512_fmadd_ps(g1, _mm512_loadu_ps(xh + o + C), w1);
      b0 = _mm512_add_ps(b0, g0);
      b1 = _mm512_add_ps(b1, g1);
    }
    _mm512_storeu_ps(aw + 16 * k, _mm512_add_ps(_mm512_loadu_ps(aw + 16 * k), _mm512_add_ps(w0, w1)));
    _mm512_storeu_ps(ab + 16 * k, _mm512_add_ps(_mm512_loadu_ps(ab + 16 * k), _mm512_add_ps(b0, b1)));
  }
  const __m512 inv_c = _mm512_set1_ps(1.0f / C);
  alignas(64) float sa[16], sb[16];
  _mm512_store_ps(sa, _mm512_mul_ps(row_sums(pa), inv_c));
  _mm512_store_ps(sb, _mm512_mul_ps(row_sums(pb), inv_c));
  for (int r = 0; r < 16; ++r) {
    const __m512 sr = _mm512_set1_ps(rstd[r]), ar = _mm512_set1_ps(sa[r]), br = _mm512_set1_ps(sb[r]);
    for (int k = 0; k < K; ++k) {
      const int o = r * C + 16 * k;
      // r * (dz w - sa - xh sb)
      const __m512 d = _mm512_mul_ps(_mm512_loadu_ps(dz + o), _mm512_loadu_ps(w + 16 * k));
      const __m512 g = _mm512_sub_ps(_mm512_sub_ps(d, ar), _mm512_mul_ps(_mm512_loadu_ps(xh + o), br));
      store(gx + o, _mm512_mul_ps(sr, g));
    }
  }
}

// dst[c * dstride + r] = src[r * sstride + c] for a 16 x 16 block of floats: two rounds of
// in-lane unpacks and two of 128-bit lane shuffles (exact: values are only moved).
inline void transpose16(const float* src, int64_t sstride, float* dst, int64_t dstride) {
  __m512 r[16], t[16];
  for (int i = 0; i < 16; ++i) r[i] = _mm512_loadu_ps(src + i * sstride);
  for (int i = 0; i < 16; i += 2) {
    t[i] = _mm512_unpacklo_ps(r[i], r[i + 1]);
    t[i + 1] = _mm512_unpackhi_ps(r[i], r[i + 1]);
  }
  for (int i = 0; i < 16; i += 4) {
    const __m512d a = _mm512_castps_pd(t[i]), b = _mm512_castps_pd(t[i + 1]);
    const __m512d c = _mm512_castps_pd(t[i + 2]), d = _mm512_castps_pd(t[i + 3]);
    r[i] = _mm512_castpd_ps(_mm512_unpacklo_pd(a, c));
    r[i + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(a, c));
    r[i + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(b, d));
    r[i + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(b, d));
  }
  for (int h = 0; h < 16; h += 8)
    for (int i = 0; i < 4; ++i) {
      t[h + i] = _mm512_shuffle_f32x4(r[h + i], r[h + 4 + i], 0x88);
      t[h + 4 + i] = _mm512_shuffle_f32x4(r[h + i], r[h + 4 + i], 0xDD);
    }
  for (int i = 0; i < 8; ++i) {
    r[i] = _mm512_shuffle_f32x4(t[i], t[8 + i], 0x88);
    r[8 + i] = _mm512_shuffle_f32x4(t[i], t[8 + i], 0xDD);
  }
  for (int i = 0; i < 16; ++i) _mm512_storeu_ps(dst + i * dstride, r[i]);
}

}  // namespace s2hwm_avx512
#endif
