// The k4 s2 p1 conv in bf16 as AMX tile products: the encoder's 16 -> 32, 32 -> 64 and
// 64 -> 128 convs and, as the same op, the input gradients of the decoder's transposed convs.
// oneDNN's forward conv takes 8-10 ms per layer for 1024 images at 2 threads in the update
// (bench/README.md, Session 12).
//
// One GEMM [h w positions, K = 16 Cin (ky, kx, c)] x [K, Cout] per image: for a kernel row ky
// the window's 4 Cin values (kx, c) are contiguous in the padded channels-last image, so the A
// tiles are read straight from it, 16 positions at one stride (deconv_amx's `group` with four
// window rows): 16 positions of one output row where the output width is a multiple of 16,
// else one position in 16 images. The weights as VNNI-paired B tiles, Cout / 16 accumulator
// tiles; TDPBF16PS multiplies bf16 pairs and sums in fp32, one rounding to bf16 at the store
// (oneDNN's bf16 conv computes the same, its sums in another order).
#pragma once

#include "deconv_amx.h"  // products, ASource, configure_tiles, align64

#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <c10/util/BFloat16.h>

#include <algorithm>
#include <cstring>
#include <vector>

#if defined(S2HWM_DECONV_AMX)
#define S2HWM_CONV_AMX 1
namespace s2hwm_conv_amx {

using s2hwm_deconv_amx::align64;
using s2hwm_deconv_amx::ASource;
using s2hwm_deconv_amx::configure_tiles;
using s2hwm_deconv_amx::products;

// x: N images [H, W, Cin] bf16 (channels-last); bt: the weights as B tiles
// [column tile][chunk][16 pairs][16 outputs x 2]; y: N images [H / 2, W / 2, Cout] bf16.
void run(const uint16_t* x, const uint16_t* bt, uint16_t* y, int64_t N, int64_t Cin,
         int64_t Cout, int64_t H, int64_t W) {
  const int64_t h = H / 2, w = W / 2, Wp = W + 2, chunks = 16 * Cin / 32, NT = Cout / 16;
  const int64_t P = h * w;
  const bool rows = w % 16 == 0;
  const int64_t blocks = rows ? P / 16 : P;  // blocks per image (rows) or per group (images)
  const int64_t G = rows ? std::max<int64_t>(1, 4 / blocks) : 16;
  const int64_t img = ((H + 2) * Wp * Cin + 31) / 32 * 32;  // padded image, elements
  // block kb, row r (rows; images: position kb, any r): the window's top-left in the padded
  // image and the position in the output image, element offsets
  std::vector<int64_t> in_off(blocks * 16), out_off(blocks * 16);
  for (int64_t kb = 0; kb < blocks; ++kb)
    for (int64_t r = 0; r < 16; ++r) {
      const int64_t p = rows ? 16 * kb + r : kb;
      in_off[kb * 16 + r] = (2 * (p / w) * Wp + 2 * (p % w)) * Cin;
      out_off[kb * 16 + r] = p * Cout;
    }
  at::parallel_for(0, (N + G - 1) / G, 1, [&](int64_t gb, int64_t ge) {
    configure_tiles();
    const int64_t nblk = rows ? G * blocks : blocks;
    std::vector<uint16_t> xp_mem(G * img + 32, 0);  // zero borders, interiors per image
    uint16_t* xp = align64(xp_mem.data());
    std::vector<float> c_mem(nblk * 16 * Cout + 16);
    float* cb = align64(c_mem.data());
    for (int64_t g = gb; g < ge; ++g) {
      const int64_t n0 = g * G, ng = std::min(G, N - n0), nb = rows ? ng * blocks : blocks;
      for (int64_t q = 0; q < ng; ++q)
        for (int64_t r = 0; r < H; ++r)
          std::memcpy(xp + q * img + ((r + 1) * Wp + 1) * Cin,
                      x + ((n0 + q) * H + r) * W * Cin, W * Cin * sizeof(uint16_t));
      const int64_t step = NT == 1 ? 4 : 2;  // blocks per accumulator group
      for (int64_t k0 = 0; k0 < nb; k0 += step) {
        const int nr = static_cast<int>(std::min<int64_t>(step, nb - k0));
        ASource src;
        for (int r = 0; r < nr; ++r) {
          const int64_t k = k0 + r;
          src.base[r] = rows ? xp + (k / blocks) * img + in_off[16 * (k % blocks)]
                             : xp + in_off[16 * k];
        }
        src.stride = (rows ? 2 * Cin : img) * 2;
        src.dy_step = Wp * Cin;
        src.per_dy = 4 * Cin / 32;
        src.ndy = 4;
        float* co = cb + k0 * 16 * Cout;
        products(src, nr, bt, chunks, NT, Cout, co);
      }
      for (int64_t k = 0; k < nb; ++k) {  // fp32 -> bf16 rows of Cout
        const int64_t* oo = out_off.data() + 16 * (rows ? k % blocks : k);
        for (int64_t r = 0; r < (rows ? 16 : ng); ++r) {  // images: row r = image n0 + r
          uint16_t* yo = y + (n0 + (rows ? k / blocks : r)) * P * Cout + oo[r];
          const float* c = cb + (k * 16 + r) * Cout;
          for (int64_t t = 0; t < NT; ++t)
            _mm256_storeu_si256(reinterpret_cast<__m256i*>(yo + 16 * t),
                                (__m256i)_mm512_cvtneps_pbh(_mm512_load_ps(c + 16 * t)));
        }
      }
    }
    _tile_release();
  });
}

// Whether conv_amx runs these sizes (else the caller keeps oneDNN): deconv_amx's rule, as the
// tile groups are the same.
inline bool supports(int64_t Cin, int64_t Cout) { return s2hwm_deconv_amx::supports(Cin, Cout); }

// x [N, Cin, H, W] bf16 channels-last (H, W even); weight [Cout, Cin, 4, 4] ->
// y [N, Cout, H / 2, W / 2] bf16 channels-last = conv2d(x, weight, stride 2, padding 1).
torch::Tensor conv_amx(torch::Tensor x, torch::Tensor weight) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == at::kBFloat16 && x.dim() == 4 &&
                  x.is_contiguous(at::MemoryFormat::ChannelsLast),
              "conv_amx: x must be bf16 [N, Cin, H, W] channels-last");
  const int64_t N = x.size(0), Cin = x.size(1), H = x.size(2), W = x.size(3);
  TORCH_CHECK(weight.dim() == 4 && weight.size(1) == Cin && weight.size(2) == 4 &&
                  weight.size(3) == 4,
              "conv_amx: weight must be [Cout, Cin, 4, 4] with Cin = ", Cin, ", got ",
              weight.sizes());
  TORCH_CHECK(H >= 2 && W >= 2 && H % 2 == 0 && W % 2 == 0,
              "conv_amx: the image must have even sizes >= 2, got ", H, " x ", W);
  const int64_t Cout = weight.size(0);
  TORCH_CHECK(supports(Cin, Cout), "conv_amx: unsupported channels Cin ", Cin, ", Cout ", Cout,
              " (Cin a multiple of 16, Cout 16 or a multiple of 32, AMX granted)");
  // bt[column tile t][chunk c][pair row q][output o % 16][e] = weight[o, ch, ky, kx] for the
  // K index k = 32 c + 2 q + e = (ky, kx, ch)
  const auto wc = weight.to(at::kBFloat16).contiguous();
  const uint16_t* wp = reinterpret_cast<const uint16_t*>(wc.data_ptr<c10::BFloat16>());
  const int64_t K = 16 * Cin, chunks = K / 32, NT = Cout / 16;
  std::vector<uint16_t> bt_mem(K * Cout + 32);
  uint16_t* bt = align64(bt_mem.data());
  for (int64_t k = 0; k < K; ++k) {
    const int64_t ky = k / (4 * Cin), kx = (k / Cin) % 4, ch = k % Cin;
    const int64_t c = k / 32, q = (k % 32) / 2;
    for (int64_t o = 0; o < Cout; ++o)
      bt[(((o / 16) * chunks + c) * 16 + q) * 32 + (o % 16) * 2 + k % 2] =
          wp[((o * Cin + ch) * 4 + ky) * 4 + kx];
  }
  auto y = torch::empty({N, Cout, H / 2, W / 2},
                        x.options().memory_format(at::MemoryFormat::ChannelsLast));
  run(reinterpret_cast<const uint16_t*>(x.data_ptr<c10::BFloat16>()), bt,
      reinterpret_cast<uint16_t*>(y.data_ptr<c10::BFloat16>()), N, Cin, Cout, H, W);
  return y;
}

}  // namespace s2hwm_conv_amx
#endif
