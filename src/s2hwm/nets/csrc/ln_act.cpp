// Fused per-row LayerNorm (+ SiLU) over the last axis of a contiguous [M, C] tensor, CPU.
// y = act(LN(x) * w + b); statistics and arithmetic in fp32, x / y / gradients in the input
// dtype (float or bfloat16). The backward recomputes LN(x) and the activation from x and the
// saved per-row mean / rstd instead of storing them. Also: the image loss's sum of squared
// errors and the weight gradient of one-hot inputs (below). See s2hwm/nets/fused.py.
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <c10/util/BFloat16.h>

#include "ln_act_avx512.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <type_traits>
#include <vector>

namespace {

// The AVX-512 row blocks of ln_act_avx512.h where compiled in; set_simd(false) runs the scalar
// loops instead (tests compare the two; bench/fast_paths_ab.py times them).
bool g_simd = true;

// 1 / (1 + e^-z) with e^-z kept finite (z >= -87, where the sigmoid is below 2e-38): under
// -ffast-math an infinite e^-z gives NaN instead of 0. The scalar loops' and the GRU gates'.
inline float sigmoid_finite(float z) { return 1.0f / (1.0f + std::exp(-std::max(z, -87.0f))); }

// CC > 0: the row length as a compile-time constant (rows in stack arrays, unrolled loops).
template <typename T, int64_t CC>
void forward_rows(const T* __restrict__ x, const float* __restrict__ w,
                  const float* __restrict__ b, T* __restrict__ y, float* __restrict__ mean,
                  float* __restrict__ rstd, int64_t M, int64_t C_, float eps, bool silu) {
  const int64_t C = CC > 0 ? CC : C_;
  at::parallel_for(0, M, 512, [&](int64_t begin, int64_t end) {
    constexpr int64_t S = CC > 0 ? CC : 1;
    float stack_v[S];
    std::vector<float> heap_v(CC > 0 ? 0 : C);
    float* __restrict__ v = CC > 0 ? stack_v : heap_v.data();
    const float inv_c = 1.0f / static_cast<float>(C);
#ifdef S2HWM_AVX512
    if constexpr (CC > 0 && CC % 16 == 0) {
      alignas(64) float blk[16 * (CC > 0 ? CC : 16)];
      for (; g_simd && begin + 16 <= end; begin += 16)
        s2hwm_avx512::forward_block<T, static_cast<int>(CC / 16)>(
            x + begin * C, w, b, y + begin * C, mean + begin, rstd + begin, eps, silu, blk);
    }
#endif
    for (int64_t i = begin; i < end; ++i) {
      const T* __restrict__ xr = x + i * C;
      float s = 0.0f;
      for (int64_t c = 0; c < C; ++c) v[c] = static_cast<float>(xr[c]);
      for (int64_t c = 0; c < C; ++c) s += v[c];
      const float m = s * inv_c;
      float q = 0.0f;
      for (int64_t c = 0; c < C; ++c) {
        v[c] -= m;
        q += v[c] * v[c];
      }
      const float r = 1.0f / std::sqrt(q * inv_c + eps);
      mean[i] = m;
      rstd[i] = r;
      T* __restrict__ yr = y + i * C;
      if (silu) {
        for (int64_t c = 0; c < C; ++c) {  // e^-z kept finite: -ffast-math assumes no inf
          const float z = v[c] * r * w[c] + b[c];
          yr[c] = static_cast<T>(z / (1.0f + std::exp(-std::max(z, -87.0f))));
        }
      } else {
        for (int64_t c = 0; c < C; ++c) yr[c] = static_cast<T>(v[c] * r * w[c] + b[c]);
      }
    }
  });
}

template <typename T, int64_t CC>
void backward_rows(const T* __restrict__ x, const T* __restrict__ gy, const float* __restrict__ w,
                   const float* __restrict__ b, const float* __restrict__ mean,
                   const float* __restrict__ rstd, T* __restrict__ gx, double* gw_parts,
                   double* gb_parts, int64_t chunks, int64_t M, int64_t C_, bool silu) {
  const int64_t C = CC > 0 ? CC : C_;
  const int64_t per = (M + chunks - 1) / chunks;
  at::parallel_for(0, chunks, 1, [&](int64_t cb, int64_t ce) {
    constexpr int64_t S = CC > 0 ? 4 * CC : 1;
    float stack_buf[S];
    std::vector<float> heap_buf(CC > 0 ? 0 : 4 * C);
    float* buf = CC > 0 ? stack_buf : heap_buf.data();
    float* __restrict__ xh = buf;
    float* __restrict__ dz = buf + C;
    float* __restrict__ aw = buf + 2 * C;  // fp32 partial sums over <= 64 rows, flushed to fp64
    float* __restrict__ ab = buf + 3 * C;
    const float inv_c = 1.0f / static_cast<float>(C);
    for (int64_t k = cb; k < ce; ++k) {
      double* gw = gw_parts + k * C;
      double* gb = gb_parts + k * C;
      const int64_t begin = k * per, end = std::min(M, begin + per);
      for (int64_t blk = begin; blk < end; blk += 64) {
        const int64_t bend = std::min(end, blk + 64);
        for (int64_t c = 0; c < C; ++c) aw[c] = ab[c] = 0.0f;
        int64_t i = blk;
#ifdef S2HWM_AVX512
        if constexpr (CC > 0 && CC % 16 == 0) {
          alignas(64) float work[32 * (CC > 0 ? CC : 16)];
          for (; g_simd && i + 16 <= bend; i += 16)
            s2hwm_avx512::backward_block<T, static_cast<int>(CC / 16)>(
                x + i * C, gy + i * C, w, b, mean + i, rstd + i, gx + i * C, aw, ab, silu, work);
        }
#endif
        for (; i < bend; ++i) {
          const T* __restrict__ xr = x + i * C;
          const T* __restrict__ gr = gy + i * C;
          const float m = mean[i], r = rstd[i];
          for (int64_t c = 0; c < C; ++c) {
            xh[c] = (static_cast<float>(xr[c]) - m) * r;
            dz[c] = static_cast<float>(gr[c]);
          }
          if (silu) {
            for (int64_t c = 0; c < C; ++c) {
              const float z = xh[c] * w[c] + b[c];
              const float sg = sigmoid_finite(z);
              dz[c] *= sg * (1.0f + z * (1.0f - sg));
            }
          }
          float sa = 0.0f, sb = 0.0f;
          for (int64_t c = 0; c < C; ++c) {
            aw[c] += dz[c] * xh[c];
            ab[c] += dz[c];
            const float d = dz[c] * w[c];
            sa += d;
            sb += d * xh[c];
          }
          sa *= inv_c;
          sb *= inv_c;
          T* __restrict__ gxr = gx + i * C;
          for (int64_t c = 0; c < C; ++c)
            gxr[c] = static_cast<T>(r * (dz[c] * w[c] - sa - xh[c] * sb));
        }
        for (int64_t c = 0; c < C; ++c) {
          gw[c] += aw[c];
          gb[c] += ab[c];
        }
      }
    }
  });
}

#define S2HWM_DISPATCH_C(C, FN, ...)    \
  switch (C) {                           \
    case 16: FN<16>(__VA_ARGS__); break;   \
    case 32: FN<32>(__VA_ARGS__); break;   \
    case 64: FN<64>(__VA_ARGS__); break;   \
    case 128: FN<128>(__VA_ARGS__); break; \
    case 256: FN<256>(__VA_ARGS__); break; \
    default: FN<0>(__VA_ARGS__);           \
  }

template <typename T>
struct Fwd {
  template <int64_t CC>
  static void run(const T* x, const float* w, const float* b, T* y, float* mean, float* rstd,
                  int64_t M, int64_t C, float eps, bool silu) {
    forward_rows<T, CC>(x, w, b, y, mean, rstd, M, C, eps, silu);
  }
};

template <typename T>
struct Bwd {
  template <int64_t CC>
  static void run(const T* x, const T* gy, const float* w, const float* b, const float* mean,
                  const float* rstd, T* gx, double* gwp, double* gbp, int64_t chunks, int64_t M,
                  int64_t C, bool silu) {
    backward_rows<T, CC>(x, gy, w, b, mean, rstd, gx, gwp, gbp, chunks, M, C, silu);
  }
};

void check(const torch::Tensor& x, const torch::Tensor& w, const torch::Tensor& b) {
  TORCH_CHECK(x.device().is_cpu() && x.dim() == 2 && x.is_contiguous(), "x: contiguous CPU [M, C]");
  TORCH_CHECK(x.scalar_type() == at::kFloat || x.scalar_type() == at::kBFloat16, "x: float or bf16");
  TORCH_CHECK(w.scalar_type() == at::kFloat && b.scalar_type() == at::kFloat, "w, b: float");
  TORCH_CHECK(w.is_contiguous() && b.is_contiguous() && w.numel() == x.size(1) && b.numel() == x.size(1),
              "w, b: contiguous [C]");
}

std::vector<torch::Tensor> forward(torch::Tensor x, torch::Tensor w, torch::Tensor b, double eps,
                                   bool silu) {
  check(x, w, b);
  const int64_t M = x.size(0), C = x.size(1);
  auto y = torch::empty_like(x);
  auto opts = x.options().dtype(at::kFloat);
  auto mean = torch::empty({M}, opts), rstd = torch::empty({M}, opts);
  if (x.scalar_type() == at::kFloat) {
    S2HWM_DISPATCH_C(C, Fwd<float>::template run, x.data_ptr<float>(), w.data_ptr<float>(), b.data_ptr<float>(),
                        y.data_ptr<float>(), mean.data_ptr<float>(), rstd.data_ptr<float>(), M, C,
                        static_cast<float>(eps), silu);
  } else {
    S2HWM_DISPATCH_C(C, Fwd<c10::BFloat16>::template run, x.data_ptr<c10::BFloat16>(), w.data_ptr<float>(),
                                b.data_ptr<float>(), y.data_ptr<c10::BFloat16>(),
                                mean.data_ptr<float>(), rstd.data_ptr<float>(), M, C,
                                static_cast<float>(eps), silu);
  }
  return {y, mean, rstd};
}

std::vector<torch::Tensor> backward(torch::Tensor gy, torch::Tensor x, torch::Tensor w,
                                    torch::Tensor b, torch::Tensor mean, torch::Tensor rstd,
                                    bool silu) {
  check(x, w, b);
  TORCH_CHECK(gy.sizes() == x.sizes() && gy.is_contiguous() && gy.scalar_type() == x.scalar_type(),
              "gy: like x");
  const int64_t M = x.size(0), C = x.size(1);
  const int64_t chunks = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (M + 255) / 256));
  auto gx = torch::empty_like(x);
  auto dopts = x.options().dtype(at::kDouble);
  auto gw = torch::zeros({chunks, C}, dopts), gb = torch::zeros({chunks, C}, dopts);
  if (x.scalar_type() == at::kFloat) {
    S2HWM_DISPATCH_C(C, Bwd<float>::template run, x.data_ptr<float>(), gy.data_ptr<float>(), w.data_ptr<float>(),
                         b.data_ptr<float>(), mean.data_ptr<float>(), rstd.data_ptr<float>(),
                         gx.data_ptr<float>(), gw.data_ptr<double>(), gb.data_ptr<double>(), chunks,
                         M, C, silu);
  } else {
    S2HWM_DISPATCH_C(C, Bwd<c10::BFloat16>::template run, x.data_ptr<c10::BFloat16>(), gy.data_ptr<c10::BFloat16>(),
                                 w.data_ptr<float>(), b.data_ptr<float>(), mean.data_ptr<float>(),
                                 rstd.data_ptr<float>(), gx.data_ptr<c10::BFloat16>(),
                                 gw.data_ptr<double>(), gb.data_ptr<double>(), chunks, M, C, silu);
  }
  return {gx, gw.sum(0).to(at::kFloat), gb.sum(0).to(at::kFloat)};
}

// Sum of squared errors of pred (float or bf16) against a float target with the same strides,
// read as flat arrays; fp64 partial sums per chunk. And its gradient 2 g (pred - target),
// written in pred's dtype and layout.
template <typename T>
double sse_flat(const T* __restrict__ p, const float* __restrict__ t, int64_t n) {
  const int64_t chunks = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), n / 65536));
  const int64_t per = (n + chunks - 1) / chunks;
  std::vector<double> parts(chunks, 0.0);
  at::parallel_for(0, chunks, 1, [&](int64_t cb, int64_t ce) {
    for (int64_t k = cb; k < ce; ++k) {
      const int64_t begin = k * per, end = std::min(n, begin + per);
      double acc = 0.0;
      for (int64_t blk = begin; blk < end; blk += 1024) {
        const int64_t bend = std::min(end, blk + 1024);
        float s = 0.0f;
        for (int64_t i = blk; i < bend; ++i) {
          const float d = static_cast<float>(p[i]) - t[i];
          s += d * d;
        }
        acc += s;
      }
      parts[k] = acc;
    }
  });
  double total = 0.0;
  for (double v : parts) total += v;
  return total;
}

template <typename T>
void sse_grad_flat(const T* __restrict__ p, const float* __restrict__ t, T* __restrict__ g,
                   float scale, int64_t n) {
  at::parallel_for(0, n, 65536, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i)
      g[i] = static_cast<T>(scale * (static_cast<float>(p[i]) - t[i]));
  });
}

void check_sse(const torch::Tensor& p, const torch::Tensor& t) {
  TORCH_CHECK(p.device().is_cpu() && t.device().is_cpu(), "CPU tensors");
  TORCH_CHECK(p.scalar_type() == at::kFloat || p.scalar_type() == at::kBFloat16, "pred: float or bf16");
  TORCH_CHECK(t.scalar_type() == at::kFloat, "target: float");
  TORCH_CHECK(p.sizes() == t.sizes() && p.strides() == t.strides() && p.is_non_overlapping_and_dense(),
              "pred, target: same shape and strides, dense");
}

torch::Tensor sse(torch::Tensor p, torch::Tensor t) {
  check_sse(p, t);
  double v;
  if (p.scalar_type() == at::kFloat) {
    v = sse_flat<float>(p.data_ptr<float>(), t.data_ptr<float>(), p.numel());
  } else {
    v = sse_flat<c10::BFloat16>(p.data_ptr<c10::BFloat16>(), t.data_ptr<float>(), p.numel());
  }
  return torch::full({}, v, t.options());
}

torch::Tensor sse_grad(torch::Tensor p, torch::Tensor t, double scale) {
  check_sse(p, t);
  auto g = torch::empty_like(p);  // preserves the (dense) strides of p
  TORCH_CHECK(g.strides() == p.strides(), "grad layout");
  if (p.scalar_type() == at::kFloat) {
    sse_grad_flat<float>(p.data_ptr<float>(), t.data_ptr<float>(), g.data_ptr<float>(),
                         static_cast<float>(scale), p.numel());
  } else {
    sse_grad_flat<c10::BFloat16>(p.data_ptr<c10::BFloat16>(), t.data_ptr<float>(),
                                 g.data_ptr<c10::BFloat16>(), static_cast<float>(scale), p.numel());
  }
  return g;
}

// The same sum of squared errors for a decoder whose last layer is a k4 s2 p1 transposed conv
// computed as one k2 s1 p1 conv (nets.layers.ConvDecoder.phases): its output Y [N, 4C, H+1,
// W+1] (channels-last: memory [N, H+1, W+1, 4C]) holds output pixel (2i+a, 2j+b, c) at
// Y[n, i+a, j+b, (2a+b)C + c], i < H, j < W. Target: float [N, C, 2H, 2W], channels-last.
// The sum over every pixel is order-free, so no pixel shuffle is needed; the gradient is
// written in Y's layout, zero at the positions no pixel reads.
template <typename T, bool GRAD, int64_t CC>
double sse_phases_impl(const T* __restrict__ y, const float* __restrict__ t, T* __restrict__ g,
                       float scale, int64_t N, int64_t C_, int64_t H, int64_t W) {
  const int64_t C = CC > 0 ? CC : C_;
  const int64_t chunks = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), N));
  const int64_t per = (N + chunks - 1) / chunks;
  std::vector<double> parts(chunks, 0.0);
  const int64_t P = H + 1, Q = W + 1, C4 = 4 * C, C2 = 2 * C;
  at::parallel_for(0, chunks, 1, [&](int64_t cb, int64_t ce) {
    // Phase row a: target pixels (2i+a, 2j+b, c) (2C contiguous floats per j) sit in Y's row
    // i+a at (j+b) * 4C + (2a+b) C + c.
    for (int64_t k = cb; k < ce; ++k) {
      double acc = 0.0;
      for (int64_t n = k * per; n < std::min(N, (k + 1) * per); ++n) {
        for (int64_t i = 0; i < H; ++i) {
          for (int64_t a = 0; a < 2; ++a) {
            const int64_t yoff = (n * P + i + a) * Q * C4;
            const T* __restrict__ yr = y + yoff;
            const float* __restrict__ tr = t + (n * 2 * H + 2 * i + a) * 2 * W * C;
            const int64_t o0 = 2 * a * C, o1 = C4 + (2 * a + 1) * C;  // b = 0, 1
            float s = 0.0f;
            for (int64_t j = 0; j < W; ++j) {
              const T* __restrict__ yj = yr + j * C4;
              const float* __restrict__ tj = tr + j * C2;
              if constexpr (GRAD) {
                T* __restrict__ gj = g + yoff + j * C4;
                for (int64_t c = 0; c < C; ++c) {
                  gj[o0 + c] = static_cast<T>(scale * (static_cast<float>(yj[o0 + c]) - tj[c]));
                  gj[o1 + c] = static_cast<T>(scale * (static_cast<float>(yj[o1 + c]) - tj[C + c]));
                }
              } else {
                for (int64_t c = 0; c < C; ++c) {
                  const float d0 = static_cast<float>(yj[o0 + c]) - tj[c];
                  const float d1 = static_cast<float>(yj[o1 + c]) - tj[C + c];
                  s += d0 * d0 + d1 * d1;
                }
              }
            }
            acc += s;
          }
        }
        if constexpr (GRAD) {  // zeros where no pixel reads: phase a's unused row, b's column
          T* __restrict__ gn = g + n * P * Q * C4;
          for (int64_t a = 0; a < 2; ++a)
            for (int64_t b = 0; b < 2; ++b) {
              const int64_t ch = (2 * a + b) * C, prow = a == 0 ? H : 0, qcol = b == 0 ? W : 0;
              for (int64_t q = 0; q < Q; ++q)
                for (int64_t c = 0; c < C; ++c) gn[(prow * Q + q) * C4 + ch + c] = static_cast<T>(0.0f);
              for (int64_t p = 0; p < P; ++p)
                for (int64_t c = 0; c < C; ++c) gn[(p * Q + qcol) * C4 + ch + c] = static_cast<T>(0.0f);
            }
        }
      }
      parts[k] = acc;
    }
  });
  double total = 0.0;
  for (double v : parts) total += v;
  return total;
}

template <typename T, bool GRAD>
double sse_phases_run(const T* y, const float* t, T* g, float scale, int64_t N, int64_t C,
                      int64_t H, int64_t W) {
  switch (C) {  // RGB and RGB + depth (DSA4) unrolled; other channel counts at run time
    case 3: return sse_phases_impl<T, GRAD, 3>(y, t, g, scale, N, C, H, W);
    case 4: return sse_phases_impl<T, GRAD, 4>(y, t, g, scale, N, C, H, W);
    default: return sse_phases_impl<T, GRAD, 0>(y, t, g, scale, N, C, H, W);
  }
}

void check_phases(const torch::Tensor& y, const torch::Tensor& t) {
  TORCH_CHECK(y.device().is_cpu() && t.device().is_cpu(), "CPU tensors");
  TORCH_CHECK(y.scalar_type() == at::kFloat || y.scalar_type() == at::kBFloat16, "phases: float or bf16");
  TORCH_CHECK(t.scalar_type() == at::kFloat, "target: float");
  TORCH_CHECK(y.dim() == 4 && t.dim() == 4 && y.size(0) == t.size(0) && y.size(1) == 4 * t.size(1) &&
                  y.size(2) * 2 == t.size(2) + 2 && y.size(3) * 2 == t.size(3) + 2,
              "phases [N, 4C, H+1, W+1] for a target [N, C, 2H, 2W]");
  TORCH_CHECK(y.is_contiguous(at::MemoryFormat::ChannelsLast) && t.is_contiguous(at::MemoryFormat::ChannelsLast),
              "phases, target: channels-last");
}

torch::Tensor sse_phases(torch::Tensor y, torch::Tensor t) {
  check_phases(y, t);
  const int64_t N = t.size(0), C = t.size(1), H = t.size(2) / 2, W = t.size(3) / 2;
  double v;
  if (y.scalar_type() == at::kFloat) {
    v = sse_phases_run<float, false>(y.data_ptr<float>(), t.data_ptr<float>(), nullptr, 0.0f, N, C, H, W);
  } else {
    v = sse_phases_run<c10::BFloat16, false>(y.data_ptr<c10::BFloat16>(), t.data_ptr<float>(), nullptr,
                                       0.0f, N, C, H, W);
  }
  return torch::full({}, v, t.options());
}

torch::Tensor sse_phases_grad(torch::Tensor y, torch::Tensor t, double scale) {
  check_phases(y, t);
  const int64_t N = t.size(0), C = t.size(1), H = t.size(2) / 2, W = t.size(3) / 2;
  auto g = torch::empty_like(y, at::MemoryFormat::ChannelsLast);
  if (y.scalar_type() == at::kFloat) {
    sse_phases_run<float, true>(y.data_ptr<float>(), t.data_ptr<float>(), g.data_ptr<float>(),
                           static_cast<float>(scale), N, C, H, W);
  } else {
    sse_phases_run<c10::BFloat16, true>(y.data_ptr<c10::BFloat16>(), t.data_ptr<float>(),
                                   g.data_ptr<c10::BFloat16>(), static_cast<float>(scale), N, C, H, W);
  }
  return g;
}

// Image preprocessing: uint8 observations [T, B, C, H, W] (any strides for T and B, each
// image's C x H x W block contiguous) -> float32 [T * B, C, H, W] channels-last through a
// 256-entry table (computed by the caller with the ATen ops it replaces, so the values are
// identical), and optionally the same pixels in bf16 (the encoder's input under autocast)
// from a second table: one pass instead of a permuting cast, two in-place passes and a cast.
// With s2d, the bf16 copy is the 1-padded image in 2 x 2 blocks (space to depth), the input of
// the encoder's first conv as a k2 s1 conv: [N, 4C, H/2 + 1, W/2 + 1] channels-last, entry
// [n, (a, b, c), i, j] = padded pixel (2i + a, 2j + b) of channel c (0 on the border).
std::vector<torch::Tensor> pixels_cl(torch::Tensor obs, torch::Tensor lut, torch::Tensor lut16,
                                     bool s2d) {
  TORCH_CHECK(obs.device().is_cpu() && obs.scalar_type() == at::kByte && obs.dim() == 5,
              "obs: uint8 CPU [T, B, C, H, W]");
  const int64_t T = obs.size(0), B = obs.size(1), C = obs.size(2), H = obs.size(3), W = obs.size(4);
  TORCH_CHECK(obs.stride(4) == 1 && obs.stride(3) == W && obs.stride(2) == H * W,
              "obs: each image's C x H x W block contiguous");
  TORCH_CHECK(lut.scalar_type() == at::kFloat && lut.numel() == 256 && lut.is_contiguous(), "lut: float [256]");
  const bool want16 = lut16.numel() > 0;
  TORCH_CHECK(!want16 || (lut16.scalar_type() == at::kBFloat16 && lut16.numel() == 256 && lut16.is_contiguous()),
              "lut16: bf16 [256] or empty");
  TORCH_CHECK(!s2d || (want16 && H % 2 == 0 && W % 2 == 0), "s2d: a bf16 table and even H, W");
  auto opts = obs.options().dtype(at::kFloat).memory_format(at::MemoryFormat::ChannelsLast);
  auto out = torch::empty({T * B, C, H, W}, opts);
  const int64_t Hs = H / 2 + 1, Ws = W / 2 + 1;
  torch::Tensor out16 =
      !want16 ? torch::Tensor()
      : s2d   ? torch::empty({T * B, 4 * C, Hs, Ws}, opts.dtype(at::kBFloat16))
              : torch::empty({T * B, C, H, W}, opts.dtype(at::kBFloat16));
  const uint8_t* src = obs.data_ptr<uint8_t>();
  const int64_t st = obs.stride(0), sb = obs.stride(1), HW = H * W;
  const float* lt = lut.data_ptr<float>();
  const c10::BFloat16* lt16 = want16 ? lut16.data_ptr<c10::BFloat16>() : nullptr;
  float* dst = out.data_ptr<float>();
  c10::BFloat16* dst16 = want16 ? out16.data_ptr<c10::BFloat16>() : nullptr;
  at::parallel_for(0, T * B, 16, [&](int64_t begin, int64_t end) {
    for (int64_t n = begin; n < end; ++n) {
      const uint8_t* img = src + (n / B) * st + (n % B) * sb;
      float* o = dst + n * HW * C;
      if (s2d) {  // zero the block image (its border is the padding), then place each pixel
        c10::BFloat16* o16 = dst16 + n * Hs * Ws * 4 * C;
        std::memset(static_cast<void*>(o16), 0, sizeof(c10::BFloat16) * Hs * Ws * 4 * C);
        for (int64_t y = 0; y < H; ++y) {
          const int64_t i = (y + 1) / 2, a = (y + 1) % 2;
          for (int64_t x = 0; x < W; ++x) {
            const int64_t j = (x + 1) / 2, b = (x + 1) % 2, p = y * W + x;
            c10::BFloat16* q = o16 + (i * Ws + j) * 4 * C + (2 * a + b) * C;
            for (int64_t c = 0; c < C; ++c) {
              const uint8_t v = img[c * HW + p];
              o[p * C + c] = lt[v];
              q[c] = lt16[v];
            }
          }
        }
      } else if (want16) {
        c10::BFloat16* o16 = dst16 + n * HW * C;
        for (int64_t p = 0; p < HW; ++p)
          for (int64_t c = 0; c < C; ++c) {
            const uint8_t v = img[c * HW + p];
            o[p * C + c] = lt[v];
            o16[p * C + c] = lt16[v];
          }
      } else {
        for (int64_t p = 0; p < HW; ++p)
          for (int64_t c = 0; c < C; ++c) o[p * C + c] = lt[img[c * HW + p]];
      }
    }
  });
  return {out, want16 ? out16 : out};
}

// The 4 x 4 stride-2 windows of a 1-padded channels-last map as rows (nets/patch_grad.py):
// x [N, C, H, W] channels-last -> [N * H/2 * W/2, 16 C], columns (ky, kx, c). Each window row
// ky is up to 4 consecutive pixels of one input row: one copy of <= 4 C entries, zeros at
// the padding.
torch::Tensor conv_patches(torch::Tensor x) {
  TORCH_CHECK(x.device().is_cpu() && x.dim() == 4 && x.is_contiguous(at::MemoryFormat::ChannelsLast),
              "x: channels-last CPU [N, C, H, W]");
  const int64_t N = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  TORCH_CHECK(H % 2 == 0 && W % 2 == 0, "x: even H, W");
  const int64_t Ho = H / 2, Wo = W / 2, es = x.element_size();
  auto out = torch::empty({N * Ho * Wo, 16 * C}, x.options());
  const char* src = static_cast<const char*>(x.data_ptr());
  char* dst = static_cast<char*>(out.data_ptr());
  const int64_t row = 16 * C * es, pix = C * es;
  at::parallel_for(0, N * Ho, 8, [&](int64_t begin, int64_t end) {
    for (int64_t ni = begin; ni < end; ++ni) {
      const int64_t n = ni / Ho, i = ni % Ho;
      for (int64_t j = 0; j < Wo; ++j) {
        char* o = dst + (ni * Wo + j) * row;
        for (int64_t ky = 0; ky < 4; ++ky) {
          char* r = o + ky * 4 * pix;
          const int64_t y = 2 * i + ky - 1;
          if (y < 0 || y >= H) {
            std::memset(r, 0, 4 * pix);
            continue;
          }
          const int64_t x0 = 2 * j - 1;  // window columns x0 .. x0 + 3, clipped to the map
          const int64_t lo = std::max<int64_t>(x0, 0), hi = std::min<int64_t>(x0 + 4, W);
          if (lo > x0) std::memset(r, 0, (lo - x0) * pix);
          std::memcpy(r + (lo - x0) * pix, src + ((n * H + y) * W + lo) * pix, (hi - lo) * pix);
          if (hi < x0 + 4) std::memset(r + (hi - x0) * pix, 0, (x0 + 4 - hi) * pix);
        }
      }
    }
  });
  return out;
}

// Weight gradient of a linear layer on one-hot blocks: z [N, Z] with ones at index [N, S]
// (nets.layers.onehot_linear). dW^T = z^T g is out[index[n, s]] += g[n] for every (n, s):
// N * S row additions instead of a dense [Z, N] x [N, O] product, fp32 accumulation; here for
// rows [begin, end) and the entries of out in [z_lo, z_hi) (out: [Z, O], no write conflicts
// between callers with disjoint rows of out).
template <typename T>
void onehot_grad_rows(const int64_t* __restrict__ index, const T* __restrict__ g,
                      float* __restrict__ out, int64_t begin, int64_t end, int64_t S, int64_t Z,
                      int64_t O, bool* bad, int64_t z_lo, int64_t z_hi) {
  for (int64_t n = begin; n < end; ++n) {
    const T* __restrict__ src = g + n * O;
    for (int64_t s = 0; s < S; ++s) {
      const int64_t j = index[n * S + s];
      if (j < 0 || j >= Z) {
        *bad = true;
        continue;
      }
      if (j < z_lo || j >= z_hi) continue;
      float* __restrict__ dst = out + j * O;
      for (int64_t o = 0; o < O; ++o) dst[o] += static_cast<float>(src[o]);
    }
  }
}

// out_t: empty, or a float [O, Z] view with unit column stride (e.g. the z columns of a whole
// weight's gradient), which then receives the result transposed (and nothing is returned).
// The Z entries are split between the threads: each adds every row's additions that fall in
// its range, in row order (the same sums for any number of threads; no per-thread buffers to
// sum), and writes its range transposed where out_t is given.
torch::Tensor onehot_weight_grad(torch::Tensor index, torch::Tensor g, int64_t Z,
                                 torch::Tensor out_t) {
  TORCH_CHECK(index.device().is_cpu() && g.device().is_cpu(), "CPU tensors");
  TORCH_CHECK(index.dim() == 2 && index.scalar_type() == at::kLong && index.is_contiguous(),
              "index: contiguous int64 [N, S]");
  TORCH_CHECK(g.dim() == 2 && g.size(0) == index.size(0) && g.is_contiguous() &&
                  (g.scalar_type() == at::kFloat || g.scalar_type() == at::kBFloat16),
              "g: contiguous float or bf16 [N, O]");
  const int64_t N = index.size(0), O = g.size(1);
  const bool transposed = out_t.numel() > 0;
  if (transposed)
    TORCH_CHECK(out_t.scalar_type() == at::kFloat && out_t.dim() == 2 && out_t.size(0) == O &&
                    out_t.size(1) == Z && out_t.stride(1) == 1,
                "out_t: float [O, Z] with unit column stride");
  const int64_t tz = 32, to = 64;  // transpose tiles, below
  const int64_t parts =
      std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (Z + tz - 1) / tz));
  const int64_t span = ((Z + parts - 1) / parts + tz - 1) / tz * tz;  // z entries per part
  auto buf = torch::empty({Z, O}, g.options().dtype(at::kFloat));
  float* src = buf.data_ptr<float>();
  float* dst = transposed ? out_t.data_ptr<float>() : nullptr;
  const int64_t ld = transposed ? out_t.stride(0) : 0;
  const bool bf16 = g.scalar_type() == at::kBFloat16;
  std::vector<char> bad(parts, 0);
  at::parallel_for(0, parts, 1, [&](int64_t p0, int64_t p1) {
    for (int64_t p = p0; p < p1; ++p) {
      const int64_t z_lo = std::min(Z, p * span), z_hi = std::min(Z, z_lo + span);
      std::memset(src + z_lo * O, 0, (z_hi - z_lo) * O * sizeof(float));
      bool b = false;
      if (bf16)
        onehot_grad_rows<c10::BFloat16>(index.data_ptr<int64_t>(), g.data_ptr<c10::BFloat16>(),
                                        src, 0, N, index.size(1), Z, O, &b, z_lo, z_hi);
      else
        onehot_grad_rows<float>(index.data_ptr<int64_t>(), g.data_ptr<float>(), src, 0, N,
                                index.size(1), Z, O, &b, z_lo, z_hi);
      bad[p] = b;
      if (!transposed) continue;
      // transposed in tiles of 32 z x 64 o: a tile's source rows stay in L1 while its
      // destination rows each get 32 contiguous floats (an element-at-a-time column sweep
      // touched a new page per element once O is large: 20 -> 6.5 ms for O = 2048)
      for (int64_t z0 = z_lo; z0 < z_hi; z0 += tz)
        for (int64_t o0 = 0; o0 < O; o0 += to) {
          const int64_t z1 = std::min(z_hi, z0 + tz), o1 = std::min(O, o0 + to);
          for (int64_t o = o0; o < o1; ++o)
            for (int64_t z = z0; z < z1; ++z) dst[o * ld + z] = src[z * O + o];
        }
    }
  });
  for (char b : bad) TORCH_CHECK(!b, "one-hot index outside [0, ", Z, ")");
  return transposed ? torch::Tensor() : buf;
}

// The imagination step's prior sample (nets.distributions: unimix_probs + cdf_index, then the
// one-hot written into the feature buffer), one pass per row of K logits: p = softmax(l),
// q = u / K + (1 - u) p, F = cumsum(q) (double accumulation rounded to float, as ATen's CPU
// cumsum), k = min(#{j : F_j <= noise}, K - 1). Writes the Z = S K floats of each onehot row
// (zeros and S ones) and index = k + s K.
template <typename T>
void unimix_cdf_rows(const T* __restrict__ logits, const float* __restrict__ noise, float unimix,
                     float* __restrict__ onehot, int64_t ostride, int64_t* __restrict__ index,
                     int64_t N, int64_t S, int64_t K) {
  at::parallel_for(0, N, 16, [&](int64_t begin, int64_t end) {
    // q [S, K] -> transposed [K, S]: the cumulative sums then run along k for all S latents at
    // once (vectorised over s) instead of one dependent chain of double additions per latent
    std::vector<float> q(S * K), qt(K * S);
    std::vector<double> acc(S);
    std::vector<int32_t> count(S);
    const float mix = unimix / static_cast<float>(K), keep = 1.0f - unimix;
    for (int64_t n = begin; n < end; ++n) {
      for (int64_t s = 0; s < S; ++s) {
        const T* __restrict__ l = logits + (n * S + s) * K;
        float* __restrict__ e = q.data() + s * K;
        float m = -INFINITY;
        for (int64_t k = 0; k < K; ++k) m = std::max(m, static_cast<float>(l[k]));
        float sum = 0.0f;
        for (int64_t k = 0; k < K; ++k) {
          e[k] = std::exp(static_cast<float>(l[k]) - m);
          sum += e[k];
        }
        const float inv = 1.0f / sum;
        for (int64_t k = 0; k < K; ++k) e[k] = mix + keep * (e[k] * inv);
      }
      for (int64_t s = 0; s < S; ++s)
        for (int64_t k = 0; k < K; ++k) qt[k * S + s] = q[s * K + k];
      const float* __restrict__ u = noise + n * S;
      double* __restrict__ a = acc.data();
      int32_t* __restrict__ c = count.data();
      for (int64_t s = 0; s < S; ++s) {
        a[s] = 0.0;
        c[s] = 0;
      }
      for (int64_t k = 0; k < K; ++k) {
        const float* __restrict__ col = qt.data() + k * S;
        for (int64_t s = 0; s < S; ++s) {
          a[s] += static_cast<double>(col[s]);
          c[s] += static_cast<float>(a[s]) <= u[s] ? 1 : 0;
        }
      }
      float* __restrict__ row = onehot + n * ostride;
      std::fill(row, row + S * K, 0.0f);
      for (int64_t s = 0; s < S; ++s) {
        const int64_t k = std::min<int64_t>(c[s], K - 1);
        row[s * K + k] = 1.0f;
        index[n * S + s] = s * K + k;
      }
    }
  });
}

#ifdef S2HWM_AVX512
// unimix_cdf_rows for S and K multiples of 16 (the cpu and paper presets): the transpose as
// 16 x 16 blocks, the CDF's double accumulators in registers, the S reciprocals as one vector
// loop after the sums. The same maths; the bits of the probabilities can differ from the
// generic function's, because GCC's -ffast-math vectorisation of the shared exp and sum loops
// depends on the function around them (an edit to the generic function's body changed the
// KeyDoor test's trajectory this way: bench/README.md, Session 10). Hence a separate function,
// and the generic one left as it was.
template <typename T>
void unimix_cdf_rows_simd(const T* __restrict__ logits, const float* __restrict__ noise, float unimix,
                     float* __restrict__ onehot, int64_t ostride, int64_t* __restrict__ index,
                     int64_t N, int64_t S, int64_t K) {
  at::parallel_for(0, N, 16, [&](int64_t begin, int64_t end) {
    // q [S, K] -> transposed [K, S]: the cumulative sums then run along k for all S latents at
    // once (vectorised over s) instead of one dependent chain of double additions per latent
    std::vector<float> q(S * K), qt(K * S);
    std::vector<int32_t> count(S);
    std::vector<float> inv(S);
    const float mix = unimix / static_cast<float>(K), keep = 1.0f - unimix;
    for (int64_t n = begin; n < end; ++n) {
      for (int64_t s = 0; s < S; ++s) {
        const T* __restrict__ l = logits + (n * S + s) * K;
        float* __restrict__ e = q.data() + s * K;
        float m = -INFINITY;
        for (int64_t k = 0; k < K; ++k) m = std::max(m, static_cast<float>(l[k]));
        float sum = 0.0f;
        for (int64_t k = 0; k < K; ++k) {
          e[k] = std::exp(static_cast<float>(l[k]) - m);
          sum += e[k];
        }
        inv[s] = sum;
      }
      // the S divisions as one vector loop after the sums (one per latent, each waiting on
      // its sum, were ~20% of this kernel): the same correctly rounded quotients
      for (int64_t s = 0; s < S; ++s) inv[s] = 1.0f / inv[s];
      for (int64_t s = 0; s < S; ++s) {
        float* __restrict__ e = q.data() + s * K;
        const float r = inv[s];
        for (int64_t k = 0; k < K; ++k) e[k] = mix + keep * (e[k] * r);
      }
      for (int64_t s = 0; s < S; s += 16)  // 16 x 16 blocks (the scalar strided stores were
        for (int64_t k = 0; k < K; k += 16)  // ~40% of the kernel)
          s2hwm_avx512::transpose16(q.data() + s * K + k, K, qt.data() + k * S + s, S);
      const float* __restrict__ u = noise + n * S;
      int32_t* __restrict__ c = count.data();
      for (int64_t s = 0; s < S; s += 16) {  // the CDF's accumulators in registers
        __m512d lo = _mm512_setzero_pd(), hi = _mm512_setzero_pd();
        __m512i cnt = _mm512_setzero_si512();
        const __m512 us = _mm512_loadu_ps(u + s);
        for (int64_t k = 0; k < K; ++k) {
          const __m512 q16 = _mm512_loadu_ps(qt.data() + k * S + s);
          lo = _mm512_add_pd(lo, _mm512_cvtps_pd(_mm512_castps512_ps256(q16)));
          hi = _mm512_add_pd(hi, _mm512_cvtps_pd(_mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(q16), 1))));
          const __m512 f = _mm512_insertf32x8(_mm512_castps256_ps512(_mm512_cvtpd_ps(lo)), _mm512_cvtpd_ps(hi), 1);
          cnt = _mm512_mask_add_epi32(cnt, _mm512_cmp_ps_mask(f, us, _CMP_LE_OQ), cnt, _mm512_set1_epi32(1));
        }
        _mm512_storeu_si512(c + s, cnt);
      }
      float* __restrict__ row = onehot + n * ostride;
      std::fill(row, row + S * K, 0.0f);
      for (int64_t s = 0; s < S; ++s) {
        const int64_t k = std::min<int64_t>(c[s], K - 1);
        row[s * K + k] = 1.0f;
        index[n * S + s] = s * K + k;
      }
    }
  });
}

#endif

void unimix_cdf_onehot(torch::Tensor logits, torch::Tensor noise, double unimix,
                       torch::Tensor onehot, torch::Tensor index) {
  TORCH_CHECK(logits.device().is_cpu() && logits.dim() == 3 && logits.is_contiguous() &&
                  (logits.scalar_type() == at::kFloat || logits.scalar_type() == at::kBFloat16),
              "logits: contiguous float or bf16 CPU [N, S, K]");
  const int64_t N = logits.size(0), S = logits.size(1), K = logits.size(2);
  TORCH_CHECK(noise.scalar_type() == at::kFloat && noise.is_contiguous() && noise.dim() == 2 &&
                  noise.size(0) == N && noise.size(1) == S,
              "noise: contiguous float [N, S]");
  TORCH_CHECK(onehot.scalar_type() == at::kFloat && onehot.dim() == 2 && onehot.size(0) == N &&
                  onehot.size(1) == S * K && onehot.stride(1) == 1,
              "onehot: float [N, S K] with unit stride along its rows");
  TORCH_CHECK(index.scalar_type() == at::kLong && index.is_contiguous() && index.dim() == 2 &&
                  index.size(0) == N && index.size(1) == S,
              "index: contiguous int64 [N, S]");
#ifdef S2HWM_AVX512
  if (g_simd && S % 16 == 0 && K % 16 == 0) {
    if (logits.scalar_type() == at::kFloat)
      unimix_cdf_rows_simd<float>(logits.data_ptr<float>(), noise.data_ptr<float>(),
                                  static_cast<float>(unimix), onehot.data_ptr<float>(),
                                  onehot.stride(0), index.data_ptr<int64_t>(), N, S, K);
    else
      unimix_cdf_rows_simd<c10::BFloat16>(logits.data_ptr<c10::BFloat16>(), noise.data_ptr<float>(),
                                          static_cast<float>(unimix), onehot.data_ptr<float>(),
                                          onehot.stride(0), index.data_ptr<int64_t>(), N, S, K);
    return;
  }
#endif
  if (logits.scalar_type() == at::kFloat) {
    unimix_cdf_rows<float>(logits.data_ptr<float>(), noise.data_ptr<float>(),
                           static_cast<float>(unimix), onehot.data_ptr<float>(), onehot.stride(0),
                           index.data_ptr<int64_t>(), N, S, K);
  } else {
    unimix_cdf_rows<c10::BFloat16>(logits.data_ptr<c10::BFloat16>(), noise.data_ptr<float>(),
                                   static_cast<float>(unimix), onehot.data_ptr<float>(),
                                   onehot.stride(0), index.data_ptr<int64_t>(), N, S, K);
  }
}

// A linear layer's output for inputs [z, rest] with z made of one-hot blocks (nets.layers.
// sparse_linear under bf16 autocast): out[n] = sum_s table[index[n, s]] + bias + lin[n], the
// gather-sum of the bf16 weights (as autocast casts them for the dense product), the bias and
// the rest's product `lin` (float or bf16) summed in fp32 and rounded once to bf16. Replaces embedding_bag, two adds of mixed dtypes (fp32 + bf16:
// ATen's slow casting loop) and the cast.
template <typename L>
inline float lin_value(const L* lin, int64_t i) {
  return static_cast<float>(lin[i]);
}

#ifdef S2HWM_AVX512
// 256 outputs as 16 accumulator vectors held in registers (the generic loop below kept them on
// the stack: a load and a store per vector per table row); the same fp32 additions in the same
// order (bias, lin, then the rows in index order), one rounding to bf16 per output.
template <typename L>
inline bool onehot_sum_row256(const int64_t* __restrict__ idx, const c10::BFloat16* __restrict__ table,
                              const float* __restrict__ bias, const L* __restrict__ lin,
                              c10::BFloat16* __restrict__ out, int64_t S, int64_t Z) {
  __m512 a[16];
  for (int v = 0; v < 16; ++v) a[v] = bias ? _mm512_loadu_ps(bias + 16 * v) : _mm512_setzero_ps();
  if (lin)
    for (int v = 0; v < 16; ++v) a[v] = _mm512_add_ps(a[v], s2hwm_avx512::load(lin + 16 * v));
  bool bad = false;
  for (int64_t s = 0; s < S; ++s) {
    const int64_t j = idx[s];
    if (j < 0 || j >= Z) {
      bad = true;
      continue;
    }
    const c10::BFloat16* row = table + j * 256;
    for (int v = 0; v < 16; ++v) a[v] = _mm512_add_ps(a[v], s2hwm_avx512::load(row + 16 * v));
  }
  for (int v = 0; v < 16; ++v) s2hwm_avx512::store(out + 16 * v, a[v]);
  return bad;
}
#endif

// One output row: the fp32 sum of S bf16 table rows + bias + lin, rounded to bf16. OO > 0: the
// row length as a constant (256: the AVX-512 registers version above).
template <typename L, int64_t OO>
inline bool onehot_sum_row(const int64_t* __restrict__ idx, const c10::BFloat16* __restrict__ table,
                           const float* __restrict__ bias, const L* __restrict__ lin,
                           c10::BFloat16* __restrict__ out, int64_t S, int64_t Z, int64_t O_,
                           float* __restrict__ acc_heap) {
#ifdef S2HWM_AVX512
  if constexpr (OO == 256) {
    if (g_simd) return onehot_sum_row256(idx, table, bias, lin, out, S, Z);
  }
#endif
  const int64_t O = OO > 0 ? OO : O_;
  float stack_acc[OO > 0 ? OO : 1];
  float* __restrict__ a = OO > 0 ? stack_acc : acc_heap;
  bool bad = false;
  for (int64_t o = 0; o < O; ++o) a[o] = bias ? bias[o] : 0.0f;
  if (lin)
    for (int64_t o = 0; o < O; ++o) a[o] += lin_value(lin, o);
  for (int64_t s = 0; s < S; ++s) {
    const int64_t j = idx[s];
    if (j < 0 || j >= Z) {
      bad = true;
      continue;
    }
    const uint16_t* __restrict__ row = reinterpret_cast<const uint16_t*>(table + j * O);
    for (int64_t o = 0; o < O; ++o) {
      const uint32_t bits = static_cast<uint32_t>(row[o]) << 16;
      float v;
      std::memcpy(&v, &bits, 4);
      a[o] += v;
    }
  }
  for (int64_t o = 0; o < O; ++o) out[o] = static_cast<c10::BFloat16>(a[o]);
  return bad;
}

template <typename L>
void onehot_sum_rows(const int64_t* __restrict__ index, const c10::BFloat16* __restrict__ table,
                     const float* __restrict__ bias, const L* __restrict__ lin,
                     c10::BFloat16* __restrict__ out, int64_t N, int64_t S, int64_t Z, int64_t O,
                     bool* bad) {
  at::parallel_for(0, N, 64, [&](int64_t begin, int64_t end) {
    std::vector<float> acc(O);
    bool b = false;
    for (int64_t n = begin; n < end; ++n) {
      const L* l = lin ? lin + n * O : nullptr;
      if (O == 256)
        b |= onehot_sum_row<L, 256>(index + n * S, table, bias, l, out + n * O, S, Z, O, nullptr);
      else
        b |= onehot_sum_row<L, 0>(index + n * S, table, bias, l, out + n * O, S, Z, O, acc.data());
    }
    if (b) *bad = true;
  });
}

torch::Tensor onehot_linear_bf16(torch::Tensor index, torch::Tensor table, torch::Tensor bias,
                                 torch::Tensor lin) {
  TORCH_CHECK(index.device().is_cpu() && index.dim() == 2 && index.scalar_type() == at::kLong &&
                  index.is_contiguous(),
              "index: contiguous int64 CPU [N, S]");
  TORCH_CHECK(table.dim() == 2 && table.scalar_type() == at::kBFloat16 && table.is_contiguous(),
              "table: contiguous bf16 [Z, O]");
  const int64_t N = index.size(0), S = index.size(1), Z = table.size(0), O = table.size(1);
  TORCH_CHECK(bias.numel() == 0 || (bias.scalar_type() == at::kFloat && bias.numel() == O &&
                                    bias.is_contiguous()),
              "bias: empty or contiguous float [O]");
  TORCH_CHECK(lin.numel() == 0 || (lin.dim() == 2 && lin.size(0) == N && lin.size(1) == O &&
                                   lin.is_contiguous() &&
                                   (lin.scalar_type() == at::kFloat || lin.scalar_type() == at::kBFloat16)),
              "lin: empty or contiguous float / bf16 [N, O]");
  auto out = torch::empty({N, O}, table.options().dtype(at::kBFloat16));
  bool bad = false;
  const float* b = bias.numel() ? bias.data_ptr<float>() : nullptr;
  if (lin.numel() && lin.scalar_type() == at::kFloat) {
    onehot_sum_rows<float>(index.data_ptr<int64_t>(), table.data_ptr<c10::BFloat16>(), b, lin.data_ptr<float>(),
                           out.data_ptr<c10::BFloat16>(), N, S, Z, O, &bad);
  } else {
    const c10::BFloat16* l = lin.numel() ? lin.data_ptr<c10::BFloat16>() : nullptr;
    onehot_sum_rows<c10::BFloat16>(index.data_ptr<int64_t>(), table.data_ptr<c10::BFloat16>(), b, l,
                                   out.data_ptr<c10::BFloat16>(), N, S, Z, O, &bad);
  }
  TORCH_CHECK(!bad, "index: entries outside [0, ", Z, ")");
  return out;
}

// LayerNorm (+ SiLU) backward of M float rows of C at the saved statistics, the weight / bias
// gradients added to the fp64 accumulators gw, gb [C] (for posterior_loop.h).
inline void ln_backward_rows(const float* x, const float* gy, const float* w, const float* b,
                             const float* mean, const float* rstd, float* gx, double* gw,
                             double* gb, int64_t M, int64_t C, bool silu) {
  S2HWM_DISPATCH_C(C, Bwd<float>::template run, x, gy, w, b, mean, rstd, gx, gw, gb, 1, M, C, silu);
}

// LayerNorm (+ SiLU) forward of M float rows of C: y, mean, rstd (for posterior_loop.h).
inline void ln_forward_rows(const float* x, const float* w, const float* b, float* y,
                            float* mean, float* rstd, int64_t M, int64_t C, float eps,
                            bool silu) {
  S2HWM_DISPATCH_C(C, Fwd<float>::template run, x, w, b, y, mean, rstd, M, C, eps, silu);
}

#include "posterior_loop.h"
#include "phase_sse.h"
#include "deconv.h"
#include "deconv_amx.h"
#include "wgrad_amx.h"
#include "conv_amx.h"

// pre[n, g 3d + j] = gx[n, g 3d + j] + rec[g, n, j] in fp32, the sum rounded to T first (as
// ATen's add of two T tensors); rec in the block-major layout of the block product (bmm).
template <typename T>
void gru_pre_rows(const T* gx, const T* rec, float* pre, int64_t N, int64_t G, int64_t d3) {
  const int64_t G3 = G * d3;
  at::parallel_for(0, N, 64, [&](int64_t begin, int64_t end) {
    for (int64_t n = begin; n < end; ++n) {
      const T* a = gx + n * G3;
      float* o = pre + n * G3;
      for (int64_t g = 0; g < G; ++g) {
        const T* r = rec + (g * N + n) * d3;
        int64_t j0 = 0;
#ifdef S2HWM_AVX512
        for (; j0 + 16 <= d3; j0 += 16) {  // the same bits, 16 at a time
          const __m512 v = _mm512_add_ps(s2hwm_avx512::load(a + g * d3 + j0),
                                         s2hwm_avx512::load(r + j0));
          if constexpr (std::is_same_v<T, float>) {
            s2hwm_avx512::store(o + g * d3 + j0, v);
          } else {
            alignas(64) T tmp[16];
            s2hwm_avx512::store(tmp, v);
            s2hwm_avx512::store(o + g * d3 + j0, s2hwm_avx512::load(tmp));
          }
        }
#endif
        for (int64_t j = j0; j < d3; ++j)
          o[g * d3 + j] = static_cast<float>(static_cast<T>(
              static_cast<float>(a[g * d3 + j]) + static_cast<float>(r[j])));
      }
    }
  });
}

// One BlockGRU update without autograd (imagination): pre = gx + rec (rounded to bf16 when
// both are bf16, as their ATen sum), gates = LN(pre) in fp32, then posterior_loop.h's
// gru_forward: r = sigmoid(g_0), c = tanh(r g_1), u = sigmoid(g_2 - 1), h' = lerp(h, c, u).
// gx: [N, 3D] float or bf16; rec: like gx, or its blocks [G, N, 3d] as the block product
// gives them (no layout copy), or empty; h: [N, D] float -> h' [N, D] float.
torch::Tensor gru_update(torch::Tensor gx, torch::Tensor rec, torch::Tensor h, torch::Tensor w,
                         torch::Tensor b, double eps, int64_t blocks) {
  const int64_t N = h.size(0), D = h.size(1), G3 = 3 * D;
  TORCH_CHECK(h.scalar_type() == at::kFloat && h.is_contiguous() && h.dim() == 2, "h: float [N, D]");
  TORCH_CHECK(gx.sizes() == at::IntArrayRef({N, G3}) && gx.is_contiguous(), "gx: [N, 3D]");
  TORCH_CHECK(w.numel() == G3 && b.numel() == G3 && D % blocks == 0, "w, b: [3D]; D % blocks");
  const bool block_major = rec.dim() == 3;
  TORCH_CHECK(rec.numel() == 0 || rec.scalar_type() == gx.scalar_type(), "rec: gx's dtype");
  TORCH_CHECK(rec.numel() == 0 || rec.sizes() == gx.sizes() ||
                  (block_major && rec.sizes() == at::IntArrayRef({blocks, N, G3 / blocks})),
              "rec: empty, [N, 3D] or [G, N, 3D / G]");
  torch::Tensor pre;
  if (rec.numel() == 0) {
    pre = gx.to(at::kFloat).contiguous();
  } else {
    // [N, 3D] is the block-major layout with one block of N rows; both go through one loop
    const int64_t G = block_major ? blocks : 1;
    auto r = rec.contiguous();
    pre = torch::empty({N, G3}, h.options());
    if (gx.scalar_type() == at::kBFloat16)
      gru_pre_rows<c10::BFloat16>(gx.data_ptr<c10::BFloat16>(), r.data_ptr<c10::BFloat16>(),
                                  pre.data_ptr<float>(), N, G, G3 / G);
    else
      gru_pre_rows<float>(gx.data_ptr<float>(), r.data_ptr<float>(), pre.data_ptr<float>(), N, G,
                          G3 / G);
  }
  auto gates = torch::empty_like(pre), out = torch::empty_like(h);
  auto stats = torch::empty({2, N}, h.options());
  ln_forward_rows(pre.data_ptr<float>(), w.data_ptr<float>(), b.data_ptr<float>(),
                  gates.data_ptr<float>(), stats.data_ptr<float>(), stats.data_ptr<float>() + N,
                  N, G3, static_cast<float>(eps), false);
  const int64_t d = D / blocks;
  const float* g = gates.data_ptr<float>();
  const float* hp = h.data_ptr<float>();
  float* o = out.data_ptr<float>();
  at::parallel_for(0, N, 64, [&](int64_t begin, int64_t end) {  // (r, c, u not kept: no scratch)
    s2hwm_posterior::gru_forward<false>(g + begin * G3, hp + begin * D, nullptr, nullptr, nullptr,
                                        o + begin * D, end - begin, blocks, d);
  });
  return out;
}

// E[b] = sum_k softmax(l)_k b_k of rows of K bf16 logits (the twohot heads' mean), in fp32:
// (sum_k exp(l_k - max) b_k) / sum_k exp(l_k - max), one pass per row instead of a cast,
// a softmax and a product.
torch::Tensor twohot_mean_bf16(torch::Tensor logits, torch::Tensor bins) {
  TORCH_CHECK(logits.device().is_cpu() && logits.scalar_type() == at::kBFloat16 &&
                  logits.is_contiguous() && logits.dim() >= 1,
              "logits: contiguous bf16 CPU [..., K]");
  const int64_t K = logits.size(-1), N = logits.numel() / K;
  TORCH_CHECK(bins.scalar_type() == at::kFloat && bins.is_contiguous() && bins.numel() == K,
              "bins: contiguous float [K]");
  auto shape = logits.sizes().vec();
  shape.pop_back();
  auto out = torch::empty(shape, logits.options().dtype(at::kFloat));
  const c10::BFloat16* l = logits.data_ptr<c10::BFloat16>();
  const float* b = bins.data_ptr<float>();
  float* o = out.data_ptr<float>();
  at::parallel_for(0, N, 256, [&](int64_t begin, int64_t end) {
    std::vector<float> v(K);
    for (int64_t n = begin; n < end; ++n) {
      const c10::BFloat16* r = l + n * K;
      float m = -INFINITY;
      for (int64_t k = 0; k < K; ++k) {
        v[k] = static_cast<float>(r[k]);
        m = std::max(m, v[k]);
      }
      float s = 0.0f, e = 0.0f;
      for (int64_t k = 0; k < K; ++k) {
        const float x = std::exp(v[k] - m);
        s += x;
        e += x * b[k];
      }
      o[n] = e / s;
    }
  });
  return out;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
#ifdef S2HWM_AVX512
  m.attr("has_simd") = true;
#else
  m.attr("has_simd") = false;
#endif
  m.def("set_simd", [](bool on) { g_simd = on; }, "use the AVX-512 row blocks (where compiled)");
  m.def("forward", &forward, "LayerNorm(+SiLU) forward over rows of [M, C]");
  m.def("backward", &backward, "LayerNorm(+SiLU) backward over rows of [M, C]");
  m.def("sse", &sse, "sum of squared errors, pred float/bf16 vs float target");
  m.def("sse_grad", &sse_grad, "scale * (pred - target) in pred's dtype");
  m.def("sse_phases", &sse_phases, "sum of squared errors of a phase-layout decoder output");
  m.def("sse_phases_grad", &sse_phases_grad, "its gradient, in the phases' layout");
  m.def("conv_patches", &conv_patches, "4 x 4 stride-2 windows of a 1-padded channels-last map");
  m.def("pixels_cl", &pixels_cl, "uint8 [T, B, C, H, W] -> float (and bf16) channels-last pixels");
  m.def("unimix_cdf_onehot", &unimix_cdf_onehot, "prior sample of imagination into a one-hot buffer");
  m.def("posterior_forward", &s2hwm_posterior::forward, "RSSM posterior loop, forward");
  m.def("posterior_backward", &s2hwm_posterior::backward, "RSSM posterior loop, backward");
  m.def("onehot_linear_bf16", &onehot_linear_bf16, "one-hot gather-sum + bias + rest, to bf16");
  m.def("gru_update", &gru_update, "BlockGRU update without autograd (LayerNorm gates, fp32)");
  m.def("twohot_mean_bf16", &twohot_mean_bf16, "softmax(logits) . bins of bf16 rows, fp32");
  m.def("onehot_weight_grad", &onehot_weight_grad, "z^T g for one-hot blocks z given by index");
#ifdef S2HWM_AVX512
  m.def("phase_sse", &s2hwm_phase::phase_sse, "decoder phase conv + squared error, with its gradients");
  m.def("deconv16", &s2hwm_deconv::deconv16, "k4 s2 p1 transposed conv to 16 channels, fp32");
  m.def("set_amx", [](bool on) { s2hwm_phase::g_amx = on; }, "phase_sse: AMX tiles for bf16 (where compiled)");
#ifdef S2HWM_DECONV_AMX
  m.def("deconv_amx", &s2hwm_deconv_amx::deconv_amx, "k4 s2 p1 transposed conv, bf16 AMX tiles");
  m.def("set_deconv_amx_stream", [](bool on) { s2hwm_deconv_amx::g_stream = on; },
        "deconv_amx: non-temporal output stores (benchmarks)");
  m.def("deconv_amx_supports", &s2hwm_deconv_amx::supports, "whether deconv_amx runs these sizes");
#endif
#ifdef S2HWM_GEMM16_AMX
  m.def("gemm16_amx", &s2hwm_gemm16::gemm16_amx, "x @ m (+ bias) (+ add) by AMX tiles (tests)");
#endif
#ifdef S2HWM_CONV_AMX
  m.def("conv_amx", &s2hwm_conv_amx::conv_amx, "k4 s2 p1 conv, bf16 AMX tiles");
  m.def("conv_amx_supports", &s2hwm_conv_amx::supports, "whether conv_amx runs these sizes");
#endif
#ifdef S2HWM_WGRAD_AMX
  m.def("wgrad_amx", &s2hwm_wgrad_amx::wgrad_amx, "k4 s2 p1 conv weight gradient, bf16 AMX tiles");
  m.def("wgrad_amx_supports", &s2hwm_wgrad_amx::supports, "whether wgrad_amx runs these sizes");
#endif
#if defined(__AMX_TILE__) && defined(__AMX_BF16__)
  m.attr("has_amx") = true;
#else
  m.attr("has_amx") = false;
#endif
#endif
}
