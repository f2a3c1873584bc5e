// The weight gradient of a k4 s2 p1 conv / transposed conv in bf16 as AMX tile products.
//
// Both are one sum over the positions (n, y, x) of the stride side's small map
// s [N, h, w, Cs] and the 1-padded windows of the large map l [N, 2h, 2w, Cl]:
//   dW[cs, cl, ky, kx] = sum s[n, y, x, cs] l[n, 2y + ky - 1, 2x + kx - 1, cl]
// For conv2d(x, W [O, I, 4, 4]) the small map is the output gradient (Cs = O) and the large
// map the input; for conv_transpose2d(x, W [I, O, 4, 4]) the small map is the input and the
// large map the output gradient. oneDNN's bf16 weight gradients of the conv stacks' 16-64
// channel layers take 9-25 ms each in the update (bimodal), ~180-450 GFLOP/s; the 4 x 4 side
// (patch_grad's GEMM over strided patches) ~11 ms (bench/README.md, Session 12).
//
// The GEMM C [Cs, (ky, kx, cl)] = A [Cs, K] x B [K, (ky, kx, cl)], K running over the
// positions: one K chunk (32 values) is one position (y, x) in 32 images, paired as VNNI wants
// them: images i and i + 16 of a group of 32 form pair i. Per group two buffers:
// - B: the large map of the 32 images interleaved by pair, [16 pairs][2h + 2][2w + 2][Cl][2],
//   borders zero. A B tile (16 pairs x 16 cl x 2) at tap (ky, kx) and position (y, x) is 16
//   rows one pair-image apart: no gathering per product, every row a 64-byte line.
// - A: the small map transposed, [h w positions][Cs][32]: row cs of position p holds
//   s[image i + 16 e, p, cs] at 2 i + e (a pair interleave, then a 16 x 16 transpose of the
//   32-bit pairs).
// Four accumulator tiles (2 cs blocks x 2 column tiles) in registers over the group's h w
// positions, kept in memory between groups. Images in chunks of 256 with their own partial
// sums, added in chunk order at the end: the same bits for any thread count. TDPBF16PS
// multiplies bf16 pairs and sums in fp32; one rounding to bf16 at the end (oneDNN's bf16
// weight gradient computes the same sums in another order).
#pragma once

#include "deconv_amx.h"     // tile register helpers, align64
#include "ln_act_avx512.h"  // transpose16

#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <c10/util/BFloat16.h>

#include <algorithm>
#include <cstring>
#include <vector>

#if defined(S2HWM_DECONV_AMX)
#define S2HWM_WGRAD_AMX 1
namespace s2hwm_wgrad_amx {

using s2hwm_deconv_amx::align64;
using s2hwm_deconv_amx::load;
using s2hwm_deconv_amx::tdp;

template <int C>
inline void load_acc(const float* p) {
  if constexpr (C == 0) _tile_loadd(0, p, 64);
  else if constexpr (C == 1) _tile_loadd(1, p, 64);
  else if constexpr (C == 2) _tile_loadd(2, p, 64);
  else _tile_loadd(3, p, 64);
}

constexpr int64_t kGroup = 32;     // images per K chunk (16 VNNI pairs)
constexpr int64_t kChunk = 256;    // images per partial sum

// Four accumulators: (cs block 0 / 1) x (column tile 0 / 1), tiles of acc at c[0..3]
// (order (0, 0), (0, 1), (1, 0), (1, 1)), summed over P positions: A tiles at a0 / a1 +
// p a_step, B tiles at b0 / b1 + b_off[p] with row stride b_stride bytes.
inline void group2x2(const uint16_t* a0, const uint16_t* a1, int64_t a_step, const uint16_t* b0,
                     const uint16_t* b1, const int64_t* b_off, int64_t b_stride, int64_t P,
                     float* const c[4]) {
  load_acc<0>(c[0]);
  load_acc<1>(c[1]);
  load_acc<2>(c[2]);
  load_acc<3>(c[3]);
  for (int64_t p = 0; p < P; ++p) {
    load<4>(a0 + p * a_step, 64);
    load<5>(b0 + b_off[p], b_stride);
    tdp<0, 4, 5>();
    load<6>(a1 + p * a_step, 64);
    tdp<2, 6, 5>();
    load<7>(b1 + b_off[p], b_stride);
    tdp<1, 4, 7>();
    tdp<3, 6, 7>();
  }
  s2hwm_deconv_amx::store<0>(c[0], 64);
  s2hwm_deconv_amx::store<1>(c[1], 64);
  s2hwm_deconv_amx::store<2>(c[2], 64);
  s2hwm_deconv_amx::store<3>(c[3], 64);
}

// 16 bf16 of a and 16 of b (32 bytes each) interleaved into one 64-byte line: a0 b0 a1 b1 ..
inline __m512i interleave16(const uint16_t* a, const uint16_t* b) {
  const __m512i idx = _mm512_set_epi16(47, 15, 46, 14, 45, 13, 44, 12, 43, 11, 42, 10, 41, 9,
                                       40, 8, 39, 7, 38, 6, 37, 5, 36, 4, 35, 3, 34, 2, 33, 1,
                                       32, 0);
  const __m512i va = _mm512_castsi256_si512(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(a)));
  const __m512i vb = _mm512_castsi256_si512(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(b)));
  return _mm512_permutex2var_epi16(va, idx, vb);
}

// s: small maps [N, h, w, Cs], l: large maps [N, 2h, 2w, Cl] (bf16 bits, channels-last);
// acc_out: [Cs / 16][16 taps][Cl / 16][16][16] fp32 (tile (cs block, tap, cl block)).
void run(const uint16_t* s, const uint16_t* l, float* acc_out, int64_t N, int64_t Cs, int64_t Cl,
         int64_t h, int64_t w) {
  const int64_t H = 2 * h, W = 2 * w, Hp = H + 2, Wp = W + 2, P = h * w;
  const int64_t nsb = Cs / 16, ncb = Cl / 16, ncol = 16 * ncb, tiles = nsb * ncol;
  const int64_t pimg = Hp * Wp * Cl * 2;  // elements per pair-image of B (a multiple of 32)
  const int64_t nchunks = (N + kChunk - 1) / kChunk;
  // b_off[p]: position p's window top-left (tap (0, 0)) in a pair-image of B
  std::vector<int64_t> b_off(P);
  for (int64_t p = 0; p < P; ++p) b_off[p] = ((2 * (p / w)) * Wp + 2 * (p % w)) * Cl * 2;
  std::vector<float> part_mem(nchunks * tiles * 256 + 16, 0.0f);
  float* part = align64(part_mem.data());
  at::parallel_for(0, nchunks, 1, [&](int64_t cb0, int64_t ce) {
    s2hwm_deconv_amx::configure_tiles();
    std::vector<uint16_t> b_mem(16 * pimg + 32, 0);  // borders stay zero
    uint16_t* bb = align64(b_mem.data());
    std::vector<uint16_t> a_mem(P * Cs * 32 + 32, 0);
    uint16_t* ab = align64(a_mem.data());
    alignas(64) uint32_t z[16][16];
    for (int64_t ch = cb0; ch < ce; ++ch) {
      float* acc = part + ch * tiles * 256;
      const int64_t cn0 = ch * kChunk, cn1 = std::min(N, cn0 + kChunk);
      for (int64_t n0 = cn0; n0 < cn1; n0 += kGroup) {
        const int64_t ng = std::min(kGroup, cn1 - n0);
        // B: pair i = images n0 + i, n0 + i + 16 (zeros for images past the end)
        for (int64_t i = 0; i < 16; ++i) {
          const bool has0 = i < ng, has1 = i + 16 < ng;
          const uint16_t* la = l + (n0 + i) * H * W * Cl;
          const uint16_t* lb = l + (n0 + i + 16) * H * W * Cl;
          for (int64_t Y = 0; Y < H; ++Y) {
            uint16_t* dst = bb + i * pimg + ((Y + 1) * Wp + 1) * Cl * 2;
            if (has0 && has1) {
              for (int64_t X = 0; X < W; ++X)
                for (int64_t c = 0; c < Cl; c += 16)
                  _mm512_store_si512(dst + (X * Cl + c) * 2,
                                     interleave16(la + (Y * W + X) * Cl + c,
                                                  lb + (Y * W + X) * Cl + c));
            } else {  // the last group's tail: scalar, zeros for the missing images
              for (int64_t X = 0; X < W; ++X)
                for (int64_t c = 0; c < Cl; ++c) {
                  dst[(X * Cl + c) * 2] = has0 ? la[(Y * W + X) * Cl + c] : 0;
                  dst[(X * Cl + c) * 2 + 1] = has1 ? lb[(Y * W + X) * Cl + c] : 0;
                }
            }
          }
        }
        // A: [p][cs][2 i + e] = s[n0 + i + 16 e, p, cs]
        for (int64_t p = 0; p < P; ++p)
          for (int64_t c = 0; c < Cs; c += 16) {
            for (int64_t i = 0; i < 16; ++i) {
              const uint16_t* sa = s + ((n0 + i) * P + p) * Cs + c;
              const uint16_t* sb = s + ((n0 + i + 16) * P + p) * Cs + c;
              if (i < ng && i + 16 < ng) {
                _mm512_store_si512(z[i], interleave16(sa, sb));
              } else {
                for (int64_t k = 0; k < 16; ++k)
                  z[i][k] = (i < ng ? uint32_t(sa[k]) : 0u) |
                            (i + 16 < ng ? uint32_t(sb[k]) << 16 : 0u);
              }
            }
            s2hwm_avx512::transpose16(reinterpret_cast<const float*>(&z[0][0]), 16,
                                      reinterpret_cast<float*>(ab + (p * Cs + c) * 32), 16);
          }
        // products: accumulator groups of 2 cs blocks x 2 column tiles (tap, cl block)
        for (int64_t sb = 0; sb < nsb; sb += 2)
          for (int64_t col = 0; col < ncol; col += 2) {
            const uint16_t* a0 = ab + sb * 16 * 32;
            const uint16_t* bcol[2];
            for (int k = 0; k < 2; ++k) {
              const int64_t tap = (col + k) / ncb, cbk = (col + k) % ncb;
              bcol[k] = bb + ((tap / 4) * Wp + tap % 4) * Cl * 2 + cbk * 32;
            }
            float* const c[4] = {acc + (sb * ncol + col) * 256, acc + (sb * ncol + col + 1) * 256,
                                 acc + ((sb + 1) * ncol + col) * 256,
                                 acc + ((sb + 1) * ncol + col + 1) * 256};
            group2x2(a0, a0 + 16 * 32, Cs * 32, bcol[0], bcol[1], b_off.data(), pimg * 2, P, c);
          }
      }
    }
    _tile_release();
  });
  // the chunks' partial sums in chunk order
  std::memcpy(acc_out, part, tiles * 256 * sizeof(float));
  for (int64_t ch = 1; ch < nchunks; ++ch) {
    const float* src = part + ch * tiles * 256;
    for (int64_t k = 0; k < tiles * 256; ++k) acc_out[k] += src[k];
  }
}

// Whether wgrad_amx runs these sizes (else the caller keeps oneDNN / the patch GEMM).
inline bool supports(int64_t Cs, int64_t Cl) {
  return s2hwm_phase::amx_permitted() && Cs >= 32 && Cs % 32 == 0 && Cl >= 16 && Cl % 16 == 0;
}

// small [N, Cs, h, w], large [N, Cl, 2h, 2w], both bf16 channels-last ->
// dW [Cs, Cl, 4, 4] bf16: dW[cs, cl, ky, kx] = sum small[n, cs, y, x] large[n, cl, 2y + ky - 1,
// 2x + kx - 1] (zero outside): conv2d's weight gradient for (output gradient, input), a
// transposed conv's for (input, output gradient).
torch::Tensor wgrad_amx(torch::Tensor small, torch::Tensor large) {
  for (const auto* t : {&small, &large})
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == at::kBFloat16 && t->dim() == 4 &&
                    t->is_contiguous(at::MemoryFormat::ChannelsLast),
                "wgrad_amx: small and large must be bf16 [N, C, H, W] channels-last");
  const int64_t N = small.size(0), Cs = small.size(1), h = small.size(2), w = small.size(3);
  const int64_t Cl = large.size(1);
  TORCH_CHECK(large.size(0) == N && large.size(2) == 2 * h && large.size(3) == 2 * w,
              "wgrad_amx: large must be [", N, ", Cl, ", 2 * h, ", ", 2 * w, "], got ",
              large.sizes());
  TORCH_CHECK(h >= 1 && w >= 1, "wgrad_amx: empty map ", h, " x ", w);
  TORCH_CHECK(supports(Cs, Cl), "wgrad_amx: unsupported channels Cs ", Cs, ", Cl ", Cl,
              " (Cs a multiple of 32, Cl a multiple of 16, AMX granted)");
  const int64_t ncb = Cl / 16, tiles = Cs / 16 * 16 * ncb;
  std::vector<float> acc_mem(tiles * 256 + 16);
  float* acc = align64(acc_mem.data());
  run(reinterpret_cast<const uint16_t*>(small.data_ptr<c10::BFloat16>()),
      reinterpret_cast<const uint16_t*>(large.data_ptr<c10::BFloat16>()), acc, N, Cs, Cl, h, w);
  auto out = torch::empty({Cs, Cl, 4, 4}, small.options().memory_format(at::MemoryFormat::Contiguous));
  c10::BFloat16* o = out.data_ptr<c10::BFloat16>();
  for (int64_t cs = 0; cs < Cs; ++cs)
    for (int64_t tap = 0; tap < 16; ++tap)
      for (int64_t cl = 0; cl < Cl; ++cl) {
        const int64_t tile = ((cs / 16) * 16 + tap) * ncb + cl / 16;
        o[(cs * Cl + cl) * 16 + tap] =
            c10::BFloat16(acc[tile * 256 + (cs % 16) * 16 + cl % 16]);
      }
  return out;
}

}  // namespace s2hwm_wgrad_amx
#endif
