// A k4 s2 p1 transposed conv to 16 output channels in fp32 (AVX-512), for the maps where
// oneDNN's fp32 kernel is slowest (~110 GFLOP/s): the image decoder's 32 -> 16 channel layer
// (16 x 16 -> 32 x 32) and, as the same op, the input gradient of the encoder's 16 -> 32
// channel conv. Computed as its four output phases: output pixel (2i - a, 2j - b) of phase
// position (i, j) (i <= H, j <= W) sums the 2 x 2 input window at rows i - 1 + ty, columns
// j - 1 + tx (zero outside) through kernel taps kh = (3, 1)[ty] for a = 0, (2, 0)[ty] for
// a = 1 (the same for columns); each phase's 16 channels are one vector, stored straight into
// the channels-last output (no phase layout, no shuffle). Same sums as the transposed conv in
// another order (fp32). See nets/layers.py (deconv16).
#pragma once

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <vector>

#ifdef S2HWM_AVX512
namespace s2hwm_deconv {

constexpr int kJ = 6;  // phase positions per block: 4 phases x 6 = 24 accumulators

// J phase positions (i, j0 ..): all four phases, stored where a pixel reads them.
template <int J>
__attribute__((noinline)) void block(const float* __restrict__ xp, const float* __restrict__ wq,
                                     float* __restrict__ yn, int64_t i, int64_t j0, int64_t Cin,
                                     int64_t H, int64_t W) {
  const int64_t Wp = W + 2;
  __m512 acc[4][J];
  for (int q = 0; q < 4; ++q)
    for (int jj = 0; jj < J; ++jj) acc[q][jj] = _mm512_setzero_ps();
  for (int64_t ty = 0; ty < 2; ++ty)
    for (int64_t tx = 0; tx < 2; ++tx) {
      const float* xr = xp + ((i + ty) * Wp + j0 + tx) * Cin;
      const float* w = wq + (ty * 2 + tx) * Cin * 64;  // [tap, c, phase, 16]
      for (int64_t c = 0; c < Cin; ++c) {
        const __m512 w0 = _mm512_loadu_ps(w + c * 64), w1 = _mm512_loadu_ps(w + c * 64 + 16);
        const __m512 w2 = _mm512_loadu_ps(w + c * 64 + 32), w3 = _mm512_loadu_ps(w + c * 64 + 48);
        for (int jj = 0; jj < J; ++jj) {
          const __m512 v = _mm512_set1_ps(xr[jj * Cin + c]);
          acc[0][jj] = _mm512_fmadd_ps(v, w0, acc[0][jj]);
          acc[1][jj] = _mm512_fmadd_ps(v, w1, acc[1][jj]);
          acc[2][jj] = _mm512_fmadd_ps(v, w2, acc[2][jj]);
          acc[3][jj] = _mm512_fmadd_ps(v, w3, acc[3][jj]);
        }
      }
    }
  for (int jj = 0; jj < J; ++jj) {
    const int64_t j = j0 + jj;
    for (int a = 0; a < 2; ++a)
      for (int b = 0; b < 2; ++b) {
        const int64_t r = 2 * i - a, s = 2 * j - b;
        if (r < 0 || r >= 2 * H || s < 0 || s >= 2 * W) continue;
        _mm512_storeu_ps(yn + (r * 2 * W + s) * 16, acc[2 * a + b][jj]);
      }
  }
}

// x [N, Cin, H, W] float channels-last; weight [Cin, 16, 4, 4] (ConvTranspose2d's) ->
// y [N, 16, 2H, 2W] channels-last.
torch::Tensor deconv16(torch::Tensor x, torch::Tensor weight) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == at::kFloat && x.dim() == 4 &&
                  x.is_contiguous(at::MemoryFormat::ChannelsLast),
              "deconv16: x float [N, Cin, H, W] channels-last");
  const int64_t N = x.size(0), Cin = x.size(1), H = x.size(2), W = x.size(3);
  TORCH_CHECK(weight.scalar_type() == at::kFloat && weight.dim() == 4 && weight.size(0) == Cin &&
                  weight.size(1) == 16 && weight.size(2) == 4 && weight.size(3) == 4,
              "deconv16: weight float [Cin, 16, 4, 4]");
  // wq[tap (ty, tx), c, phase (a, b), o] = weight[c, o, taps[a][ty], taps[b][tx]]
  static const int taps[2][2] = {{3, 1}, {2, 0}};
  const auto w = weight.contiguous();
  const float* wp = w.data_ptr<float>();
  std::vector<float> wq(4 * Cin * 64);
  for (int ty = 0; ty < 2; ++ty)
    for (int tx = 0; tx < 2; ++tx)
      for (int64_t c = 0; c < Cin; ++c)
        for (int a = 0; a < 2; ++a)
          for (int b = 0; b < 2; ++b)
            for (int64_t o = 0; o < 16; ++o)
              wq[(((ty * 2 + tx) * Cin + c) * 4 + 2 * a + b) * 16 + o] =
                  wp[((c * 16 + o) * 4 + taps[a][ty]) * 4 + taps[b][tx]];
  auto y = torch::empty({N, 16, 2 * H, 2 * W}, x.options().memory_format(at::MemoryFormat::ChannelsLast));
  const float* xs = x.data_ptr<float>();
  float* ys = y.data_ptr<float>();
  const int64_t Wp = W + 2, P = H + 1, Q = W + 1;
  at::parallel_for(0, N, 4, [&](int64_t begin, int64_t end) {
    std::vector<float> xp((H + 2) * Wp * Cin, 0.0f);  // zero border, interior per image
    for (int64_t n = begin; n < end; ++n) {
      for (int64_t r = 0; r < H; ++r)
        std::copy(xs + (n * H + r) * W * Cin, xs + (n * H + r + 1) * W * Cin,
                  xp.data() + ((r + 1) * Wp + 1) * Cin);
      float* yn = ys + n * 4 * H * W * 16;
      for (int64_t i = 0; i < P; ++i) {
        int64_t j = 0;
        for (; j + kJ <= Q; j += kJ) block<kJ>(xp.data(), wq.data(), yn, i, j, Cin, H, W);
        switch (Q - j) {  // the rest as one block (one position at a time waits on latency)
          case 5: block<5>(xp.data(), wq.data(), yn, i, j, Cin, H, W); break;
          case 4: block<4>(xp.data(), wq.data(), yn, i, j, Cin, H, W); break;
          case 3: block<3>(xp.data(), wq.data(), yn, i, j, Cin, H, W); break;
          case 2: block<2>(xp.data(), wq.data(), yn, i, j, Cin, H, W); break;
          case 1: block<1>(xp.data(), wq.data(), yn, i, j, Cin, H, W); break;
          default: break;
        }
      }
    }
  });
  return y;
}

}  // namespace s2hwm_deconv
#endif  // S2HWM_AVX512
