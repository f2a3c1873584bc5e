// The k4 s2 p1 transposed conv in bf16 as AMX tile products, for the conv stacks' 16-128
// channel maps under bf16 autocast: the image decoder's three transposed convs and, as the
// same op, the input gradients of the encoder's 16 -> 32, 32 -> 64 and 64 -> 128 convs.
// oneDNN runs these as its strided (brgconv_strided) kernel at about half the speed of its
// forward conv of the same FLOPs (bench/README.md, Session 11).
//
// Computed as four output phases (a, b): output pixel (2i + a, 2j + b), (i, j) in [0, H) x
// [0, W), sums the 2 x 2 window of the 1-padded input at rows i + a + dy, columns j + b + dx
// (dy, dx in {0, 1}) through kernel tap (3 - a - 2 dy, 3 - b - 2 dx). Per phase that is the
// GEMM [H W positions, K = 4 Cin (dy, dx, c)] x [K, Cout], its A tiles read straight from the
// padded channels-last images (see run), Cout / 16 accumulator tiles, the weights as
// VNNI-paired B tiles; both column phases' outputs are written side by side as whole 64-byte
// lines with streaming stores (y from torch::empty is 64-byte aligned). TDPBF16PS multiplies
// bf16 pairs and sums in fp32; one rounding to bf16 at the store (oneDNN's bf16 conv computes
// the same, its sums in another order).
#pragma once

#include "phase_sse.h"  // TileConfig, amx_permitted

#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <c10/util/BFloat16.h>

#include <algorithm>
#include <cstring>
#include <vector>

#if defined(S2HWM_AVX512) && defined(__AMX_TILE__) && defined(__AMX_BF16__)
#define S2HWM_DECONV_AMX 1
namespace s2hwm_deconv_amx {

// Tile registers: accumulators 0-3, A and B in 4-7; a group is NR blocks x NC column
// tiles (NR NC = 4 accumulators). Tiles are not renamed: a load waits for the products that
// read the register's last value, so consecutive loads go to alternating registers. One
// column tile (4 x 1): A in 4 / 6 by block, B in 5 / 7 by chunk. Two (2 x 2): A in 4 / 6,
// B in 5 / 7, products in the order (0, 0), (1, 0), (0, 1), (1, 1), so that the next chunk's
// first loads wait only for the second and third product. The tile macros stringify their
// register arguments: literal numbers only, hence the ladders.
template <int REG>
inline void load(const void* p, int64_t stride) {
  if constexpr (REG == 4) _tile_loadd(4, p, stride);
  else if constexpr (REG == 5) _tile_loadd(5, p, stride);
  else if constexpr (REG == 6) _tile_loadd(6, p, stride);
  else _tile_loadd(7, p, stride);
}

template <int C, int A, int B>
inline void tdp() {
  static_assert(C >= 0 && C < 4 && (A == 4 || A == 6) && (B == 5 || B == 7), "tdp registers");
  if constexpr (A == 4 && B == 5) {
    if constexpr (C == 0) _tile_dpbf16ps(0, 4, 5);
    else if constexpr (C == 1) _tile_dpbf16ps(1, 4, 5);
    else if constexpr (C == 2) _tile_dpbf16ps(2, 4, 5);
    else _tile_dpbf16ps(3, 4, 5);
  } else if constexpr (A == 4 && B == 7) {
    if constexpr (C == 0) _tile_dpbf16ps(0, 4, 7);
    else if constexpr (C == 1) _tile_dpbf16ps(1, 4, 7);
    else if constexpr (C == 2) _tile_dpbf16ps(2, 4, 7);
    else _tile_dpbf16ps(3, 4, 7);
  } else if constexpr (A == 6 && B == 5) {
    if constexpr (C == 0) _tile_dpbf16ps(0, 6, 5);
    else if constexpr (C == 1) _tile_dpbf16ps(1, 6, 5);
    else if constexpr (C == 2) _tile_dpbf16ps(2, 6, 5);
    else _tile_dpbf16ps(3, 6, 5);
  } else {
    if constexpr (C == 0) _tile_dpbf16ps(0, 6, 7);
    else if constexpr (C == 1) _tile_dpbf16ps(1, 6, 7);
    else if constexpr (C == 2) _tile_dpbf16ps(2, 6, 7);
    else _tile_dpbf16ps(3, 6, 7);
  }
}

template <int C>
inline void zero() {
  if constexpr (C == 0) _tile_zero(0);
  else if constexpr (C == 1) _tile_zero(1);
  else if constexpr (C == 2) _tile_zero(2);
  else _tile_zero(3);
}

template <int C>
inline void store(float* p, int64_t stride) {
  if constexpr (C == 0) _tile_stored(0, p, stride);
  else if constexpr (C == 1) _tile_stored(1, p, stride);
  else if constexpr (C == 2) _tile_stored(2, p, stride);
  else _tile_stored(3, p, stride);
}

// Block r's A tiles: 16 rows of the padded images at one stride (2 Cin contiguous values per
// window row).
struct ASource {
  const uint16_t* base[4];  // block r's window row dy = 0
  int64_t stride;           // tile row stride in bytes
  int64_t dy_step;          // elements from window row dy = 0 to dy = 1
  int64_t per_dy;           // K chunks per window row
  int64_t ndy = 2;          // window rows (4 for conv_amx's forward conv)
};

// One K chunk of a group with one column tile: B (register BR) x the NR blocks' A tiles.
template <int NR, int BR, int R = 0>
inline void column_chunk(const ASource& a, int64_t off) {
  if constexpr (R < NR) {
    constexpr int A = R % 2 == 0 ? 4 : 6;
    load<A>(a.base[R] + off, a.stride);
    tdp<R, A, BR>();
    column_chunk<NR, BR, R + 1>(a, off);
  }
}

template <int N, int I = 0>
inline void zero_all() {
  if constexpr (I < N) {
    zero<I>();
    zero_all<N, I + 1>();
  }
}

template <int NR, int NC, int I = 0>
inline void store_all(float* c_out, int64_t Cout) {
  if constexpr (I < NR * NC) {  // accumulator I = (block I / NC, column tile I % NC)
    store<I>(c_out + (I / NC) * 16 * Cout + 16 * (I % NC), Cout * 4);
    store_all<NR, NC, I + 1>(c_out, Cout);
  }
}

// NR blocks (16 tile rows each) x NC column tiles (16 output channels each):
// C = sum over the K chunks c of A(r, c) B(c, t). bt: the first column tile's B tiles
// [chunk][16][32] (the next column tile's follow after `chunks` tiles); c_out: the group's
// [NR 16, Cout] fp32 at its first column.
template <int NR, int NC>
void group(const ASource& a, const uint16_t* bt, int64_t chunks, int64_t Cout, float* c_out) {
  static_assert((NC == 1 && NR >= 1 && NR <= 4) || (NC == 2 && NR >= 1 && NR <= 2), "group");
  zero_all<NR * NC>();
  const uint16_t* b = bt;  // chunk c = dy per_dy + e: window row dy, values 32 e ..
  int64_t c = 0;
  for (int64_t dy = 0; dy < a.ndy; ++dy)
    for (int64_t e = 0; e < a.per_dy; ++e, ++c, b += 512) {
      const int64_t off = dy * a.dy_step + 32 * e;
      if constexpr (NC == 1) {
        if (c % 2 == 0) {
          load<5>(b, 64);
          column_chunk<NR, 5>(a, off);
        } else {
          load<7>(b, 64);
          column_chunk<NR, 7>(a, off);
        }
      } else {
        load<4>(a.base[0] + off, a.stride);
        load<5>(b, 64);
        tdp<0, 4, 5>();
        if constexpr (NR == 2) {
          load<6>(a.base[1] + off, a.stride);
          tdp<2, 6, 5>();
        }
        load<7>(b + 512 * chunks, 64);
        tdp<1, 4, 7>();
        if constexpr (NR == 2) tdp<3, 6, 7>();
      }
    }
  store_all<NR, NC>(c_out, Cout);
}

// All eight tile registers as 16 rows x 64 bytes (the calling thread's configuration).
inline void configure_tiles() {
  s2hwm_phase::TileConfig cfg;
  for (int i = 0; i < 8; ++i) {
    cfg.colsb[i] = 64;
    cfg.rows[i] = 16;
  }
  _tile_loadconfig(&cfg);
}

// nr <= 4 (one column tile, NT == 1) or nr <= 2 (column tile pairs) blocks of src against all
// NT column tiles of bt: C = A B into co ([nr 16, Cout] fp32).
inline void products(const ASource& src, int nr, const uint16_t* bt, int64_t chunks, int64_t NT,
                     int64_t Cout, float* co) {
  if (NT == 1) {
    switch (nr) {
      case 4: group<4, 1>(src, bt, chunks, Cout, co); break;
      case 3: group<3, 1>(src, bt, chunks, Cout, co); break;
      case 2: group<2, 1>(src, bt, chunks, Cout, co); break;
      default: group<1, 1>(src, bt, chunks, Cout, co); break;
    }
    return;
  }
  for (int64_t t = 0; t < NT; t += 2) {
    const uint16_t* bq = bt + t * chunks * 512;
    if (nr == 2) group<2, 2>(src, bq, chunks, Cout, co + 16 * t);
    else group<1, 2>(src, bq, chunks, Cout, co + 16 * t);
  }
}

inline bool g_stream = true;  // non-temporal output stores (set_deconv_amx_stream: benchmarks)

// 32 fp32 values rounded to bf16 into one 64-byte line (p 64-byte aligned), non-temporal.
inline void stream_line(uint16_t* p, __m512 lo, __m512 hi) {
  const __m256i l = (__m256i)_mm512_cvtneps_pbh(lo), h = (__m256i)_mm512_cvtneps_pbh(hi);
  const __m512i v = _mm512_inserti64x4(_mm512_castsi256_si512(l), h, 1);
  if (g_stream) _mm512_stream_si512(reinterpret_cast<__m512i*>(p), v);
  else _mm512_store_si512(reinterpret_cast<__m512i*>(p), v);
}

template <typename T>
inline T* align64(T* p) {  // the first 64-byte boundary at or after p
  return reinterpret_cast<T*>((reinterpret_cast<uintptr_t>(p) + 63) & ~uintptr_t(63));
}

// x: N images [H, W, Cin] bf16 (channels-last); bt: the weights as B tiles
// [phase][column tile][chunk][16 pairs][16 outputs x 2]; y: N images [2H, 2W, Cout] bf16.
// A block is 16 tile rows at one stride: where W is a multiple of 16, 16 positions of one image
// row (windows Cin apart); else (the 4 x 4 and 8 x 8 maps) one position in 16 images (windows
// one padded image apart), which needs no gathering copies and computes no padding positions
// (16 positions of the padded rows read as one sequence, the first version, computed 1.25-2x the
// products: 5.9 -> 3.6 ms at 4 x 4, 6.1 -> 4.4 ms at 8 x 8, 1 thread). Images in groups of G,
// each padded into its own buffer; per phase the blocks in groups of 4 (one column tile) or 2
// (column tile pairs), one pass over K each.
void run(const uint16_t* x, const uint16_t* bt, uint16_t* y, int64_t N, int64_t Cin,
         int64_t Cout, int64_t H, int64_t W) {
  const int64_t Wp = W + 2, K = 4 * Cin, chunks = K / 32, NT = Cout / 16, per_dy = 2 * Cin / 32;
  const int64_t P = H * W;
  // rows: a block is 16 positions of one image row (W a multiple of 16); else a block is one
  // position in 16 images (G = 16 padded images, `img` apart: the tile's row stride)
  const bool rows = W % 16 == 0;
  const int64_t blocks = rows ? P / 16 : P;  // blocks per image (rows) or per group (images)
  const int64_t G = rows ? std::max<int64_t>(1, 4 / blocks) : 16;
  const int64_t img = ((H + 2) * Wp * Cin + 31) / 32 * 32, oimg = 4 * P * Cout;  // elements
  // block kb, row r (rows; images: position kb, any r): the window's top-left in the padded
  // image (phase (0, 0), dy = 0) and the pixel (2i, 2j) in the output image, element offsets
  std::vector<int64_t> in_off(blocks * 16), out_off(blocks * 16);
  for (int64_t kb = 0; kb < blocks; ++kb)
    for (int64_t r = 0; r < 16; ++r) {
      const int64_t p = rows ? 16 * kb + r : kb, i = p / W, j = p % W;
      in_off[kb * 16 + r] = (i * Wp + j) * Cin;
      out_off[kb * 16 + r] = (2 * i * 2 * W + 2 * j) * Cout;
    }
  at::parallel_for(0, (N + G - 1) / G, 1, [&](int64_t gb, int64_t ge) {
    configure_tiles();
    const int64_t nblk = rows ? G * blocks : blocks;  // blocks per group and phase
    // zero borders, interiors per image; 64-byte aligned, as are all tile rows for Cin >= 32
    // (a row split over two cache lines costs ~40% in the products)
    std::vector<uint16_t> xp_mem(G * img + 32, 0);
    uint16_t* xp = align64(xp_mem.data());
    std::vector<float> c_mem(2 * nblk * 16 * Cout + 16);  // products of phases (a, 0), (a, 1)
    float* Cb[2] = {align64(c_mem.data()), align64(c_mem.data()) + nblk * 16 * Cout};
    for (int64_t g = gb; g < ge; ++g) {
      const int64_t n0 = g * G, ng = std::min(G, N - n0), nb = rows ? ng * blocks : blocks;
      for (int64_t q = 0; q < ng; ++q)
        for (int64_t r = 0; r < H; ++r)
          std::memcpy(xp + q * img + ((r + 1) * Wp + 1) * Cin,
                      x + ((n0 + q) * H + r) * W * Cin, W * Cin * sizeof(uint16_t));
      for (int a = 0; a < 2; ++a) {
        for (int b = 0; b < 2; ++b) {
          const uint16_t* bp = bt + (2 * a + b) * NT * chunks * 512;
          const int64_t win = (a * Wp + b) * Cin;
          const int64_t step = NT == 1 ? 4 : 2;  // blocks per group
          for (int64_t k0 = 0; k0 < nb; k0 += step) {
            const int nr = static_cast<int>(std::min<int64_t>(step, nb - k0));
            ASource src;
            for (int r = 0; r < nr; ++r) {  // rows: block k = image k / blocks, k % blocks
              const int64_t k = k0 + r;
              src.base[r] = rows ? xp + (k / blocks) * img + in_off[16 * (k % blocks)] + win
                                 : xp + in_off[16 * k] + win;
            }
            src.stride = (rows ? Cin : img) * 2;
            src.dy_step = Wp * Cin;
            src.per_dy = per_dy;
            float* co = Cb[b] + k0 * 16 * Cout;
            products(src, nr, bp, chunks, NT, Cout, co);
          }
        }
        // fp32 -> bf16: output pixels (2i + a, 2j) and (2i + a, 2j + 1) side by side, 2 Cout
        // values = whole 64-byte lines, stored past the caches (the output is 8-33 MB)
        for (int64_t k = 0; k < nb; ++k) {
          const int64_t* oo = out_off.data() + 16 * (rows ? k % blocks : k);
          const float* c0 = Cb[0] + k * 16 * Cout;
          const float* c1 = Cb[1] + k * 16 * Cout;
          for (int64_t r = 0; r < (rows ? 16 : ng); ++r) {  // images: row r = image n0 + r
            uint16_t* yo = y + (n0 + (rows ? k / blocks : r)) * oimg + a * 2 * W * Cout + oo[r];
            if (NT == 1) {
              stream_line(yo, _mm512_load_ps(c0 + r * 16), _mm512_load_ps(c1 + r * 16));
            } else {
              for (int64_t t = 0; t < NT; t += 2)
                stream_line(yo + 16 * t, _mm512_load_ps(c0 + r * Cout + 16 * t),
                            _mm512_load_ps(c0 + r * Cout + 16 * t + 16));
              for (int64_t t = 0; t < NT; t += 2)
                stream_line(yo + Cout + 16 * t, _mm512_load_ps(c1 + r * Cout + 16 * t),
                            _mm512_load_ps(c1 + r * Cout + 16 * t + 16));
            }
          }
        }
      }
    }
    _mm_sfence();
    _tile_release();
  });
}

// Whether deconv_amx runs these sizes (else the caller keeps oneDNN).
inline bool supports(int64_t Cin, int64_t Cout) {
  return s2hwm_phase::amx_permitted() && Cin >= 16 && Cin % 16 == 0 &&
         (Cout == 16 || (Cout >= 32 && Cout % 32 == 0));
}

// x [N, Cin, H, W] bf16 channels-last; weight [Cin, Cout, 4, 4] (ConvTranspose2d's) ->
// y [N, Cout, 2H, 2W] bf16 channels-last = conv_transpose2d(x, weight, stride 2, padding 1).
torch::Tensor deconv_amx(torch::Tensor x, torch::Tensor weight) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == at::kBFloat16 && x.dim() == 4 &&
                  x.is_contiguous(at::MemoryFormat::ChannelsLast),
              "deconv_amx: x must be bf16 [N, Cin, H, W] channels-last");
  const int64_t N = x.size(0), Cin = x.size(1), H = x.size(2), W = x.size(3);
  TORCH_CHECK(weight.dim() == 4 && weight.size(0) == Cin && weight.size(2) == 4 &&
                  weight.size(3) == 4,
              "deconv_amx: weight must be [Cin, Cout, 4, 4] with Cin = ", Cin, ", got ",
              weight.sizes());
  const int64_t Cout = weight.size(1);
  TORCH_CHECK(H >= 1 && W >= 1, "deconv_amx: empty image ", H, " x ", W);
  TORCH_CHECK(supports(Cin, Cout), "deconv_amx: unsupported channels Cin ", Cin, ", Cout ", Cout,
              " (Cin a multiple of 16, Cout 16 or a multiple of 32, AMX granted)");
  // bt[phase (a, b)][column tile t][chunk c][pair row q][output o % 16][e] = weight[ch, o, ky, kx]
  // for K index k = 32 c + 2 q + e = (dy, dx, ch), ky = 3 - a - 2 dy, kx = 3 - b - 2 dx
  const auto w = weight.to(at::kBFloat16).contiguous();
  const uint16_t* wp = reinterpret_cast<const uint16_t*>(w.data_ptr<c10::BFloat16>());
  const int64_t K = 4 * Cin, chunks = K / 32, NT = Cout / 16;
  std::vector<uint16_t> bt_mem(4 * K * Cout + 32);
  uint16_t* bt = align64(bt_mem.data());
  for (int a = 0; a < 2; ++a)
    for (int b = 0; b < 2; ++b)
      for (int64_t k = 0; k < K; ++k) {
        const int64_t dy = k / (2 * Cin), dx = (k / Cin) % 2, ch = k % Cin;
        const int64_t ky = 3 - a - 2 * dy, kx = 3 - b - 2 * dx, c = k / 32, q = (k % 32) / 2;
        for (int64_t o = 0; o < Cout; ++o)
          bt[((((2 * a + b) * NT + o / 16) * chunks + c) * 16 + q) * 32 + (o % 16) * 2 + k % 2] =
              wp[((ch * Cout + o) * 4 + ky) * 4 + kx];
      }
  auto y = torch::empty({N, Cout, 2 * H, 2 * W},
                        x.options().memory_format(at::MemoryFormat::ChannelsLast));
  const uint16_t* xs = reinterpret_cast<const uint16_t*>(x.data_ptr<c10::BFloat16>());
  uint16_t* ys = reinterpret_cast<uint16_t*>(y.data_ptr<c10::BFloat16>());
  run(xs, bt, ys, N, Cin, Cout, H, W);
  return y;
}

}  // namespace s2hwm_deconv_amx
#endif
