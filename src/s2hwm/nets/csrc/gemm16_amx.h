// Small-batch products x [B, K] (fp32) @ W [K, N] -> fp32 by AMX tiles, for the posterior
// loop's per-step GEMMs under bf16 autocast (B = 16 rows: one tile of rows). MKL's fp32 GEMM
// streams each step's ~2 MB of fp32 weights and takes 50-70 us per product there; with the
// weights prepared once per call as VNNI-paired bf16 tiles (half the bytes) and the rows
// rounded to bf16 in the kernel, a product is a few tile loads and TDPBF16PS per 16 outputs
// (bench/README.md, Session 12). bf16 products summed in fp32, the output and the added bias
// or matrix in fp32 (autocast's bf16 matmul would also round the output to bf16).
#pragma once

#include "deconv_amx.h"  // configure_tiles, align64, amx_permitted

#include <torch/extension.h>
#include <c10/util/BFloat16.h>

#include <vector>

#if defined(S2HWM_DECONV_AMX)
#define S2HWM_GEMM16_AMX 1
namespace s2hwm_gemm16 {

// The B operand [K, N] as tiles [N / 16][K / 32][16 pairs][16 outputs x 2] of bf16. Move-only:
// bv points into mem, which a copy would not carry along.
struct Weights {
  std::vector<uint16_t> mem;
  uint16_t* bv = nullptr;
  int64_t K = 0, N = 0;
  Weights() = default;
  Weights(const Weights&) = delete;
  Weights& operator=(const Weights&) = delete;
  Weights(Weights&&) = default;
  Weights& operator=(Weights&&) = default;
};

inline bool fits(int64_t K, int64_t N) {
  return s2hwm_phase::amx_permitted() && K % 32 == 0 && N % 32 == 0 && K >= 32 && N >= 32;
}

// B[k, n] = m[k ldk + n ldn] (fp32) rounded to bf16.
inline Weights prepare(const float* m, int64_t K, int64_t N, int64_t ldk, int64_t ldn) {
  Weights w;
  w.K = K;
  w.N = N;
  w.mem.assign(K * N + 32, 0);
  w.bv = s2hwm_deconv_amx::align64(w.mem.data());
  const int64_t chunks = K / 32;
  for (int64_t k = 0; k < K; ++k)
    for (int64_t n = 0; n < N; ++n)
      w.bv[(((n / 16) * chunks + k / 32) * 16 + (k % 32) / 2) * 32 + (n % 16) * 2 + k % 2] =
          c10::BFloat16(m[k * ldk + n * ldn]).x;
  return w;
}

// out [B, N] = x [B, K] @ B (+ bias [N]) (+ add [B, N]), all fp32 row-major.
inline void gemm(const float* x, int64_t B, const Weights& w, const float* bias, const float* add,
                 float* out) {
  const int64_t K = w.K, N = w.N, chunks = K / 32;
  std::vector<uint16_t> a_mem(16 * K + 32);
  uint16_t* a = s2hwm_deconv_amx::align64(a_mem.data());
  alignas(64) float c[16 * 32];
  s2hwm_deconv_amx::configure_tiles();
  for (int64_t r0 = 0; r0 < B; r0 += 16) {
    const int64_t nb = std::min<int64_t>(16, B - r0);
    for (int64_t r = 0; r < 16; ++r)  // the rows in bf16, zeros past B
      for (int64_t k = 0; k < K; k += 16) {
        const __m512 v = r < nb ? _mm512_loadu_ps(x + (r0 + r) * K + k) : _mm512_setzero_ps();
        _mm256_store_si256(reinterpret_cast<__m256i*>(a + r * K + k),
                           (__m256i)_mm512_cvtneps_pbh(v));
      }
    for (int64_t nt = 0; nt < N / 16; nt += 2) {
      const uint16_t* b0 = w.bv + nt * chunks * 512;
      const uint16_t* b1 = b0 + chunks * 512;
      _tile_zero(0);
      _tile_zero(1);
      for (int64_t ch = 0; ch < chunks; ++ch) {
        _tile_loadd(4, a + ch * 32, K * 2);
        _tile_loadd(5, b0 + ch * 512, 64);
        _tile_dpbf16ps(0, 4, 5);
        _tile_loadd(7, b1 + ch * 512, 64);
        _tile_dpbf16ps(1, 4, 7);
      }
      _tile_stored(0, c, 128);
      _tile_stored(1, c + 16, 128);
      for (int64_t r = 0; r < nb; ++r) {
        float* o = out + (r0 + r) * N + nt * 16;
        for (int h = 0; h < 2; ++h) {
          __m512 v = _mm512_load_ps(c + r * 32 + 16 * h);
          if (bias) v = _mm512_add_ps(v, _mm512_loadu_ps(bias + nt * 16 + 16 * h));
          if (add) v = _mm512_add_ps(v, _mm512_loadu_ps(add + (r0 + r) * N + nt * 16 + 16 * h));
          _mm512_storeu_ps(o + 16 * h, v);
        }
      }
    }
  }
  _tile_release();
}

// For tests: x [B, K] @ m [K, N] (+ bias [N] or empty) (+ add [B, N] or empty), fp32 CPU.
inline torch::Tensor gemm16_amx(torch::Tensor x, torch::Tensor m, torch::Tensor bias,
                                torch::Tensor add) {
  TORCH_CHECK(x.scalar_type() == at::kFloat && m.scalar_type() == at::kFloat && x.dim() == 2 &&
                  m.dim() == 2 && x.is_contiguous() && x.size(1) == m.size(0),
              "gemm16_amx: x [B, K] contiguous and m [K, N], fp32");
  TORCH_CHECK(fits(m.size(0), m.size(1)), "gemm16_amx: K and N must be multiples of 32, got ",
              m.size(0), " x ", m.size(1));
  const Weights w = prepare(m.data_ptr<float>(), m.size(0), m.size(1), m.stride(0), m.stride(1));
  auto out = torch::empty({x.size(0), m.size(1)}, x.options());
  const auto b = bias.numel() ? bias.contiguous() : bias;
  const auto a = add.numel() ? add.contiguous() : add;
  gemm(x.data_ptr<float>(), x.size(0), w, b.numel() ? b.data_ptr<float>() : nullptr,
       a.numel() ? a.data_ptr<float>() : nullptr, out.data_ptr<float>());
  return out;
}

}  // namespace s2hwm_gemm16
#endif
