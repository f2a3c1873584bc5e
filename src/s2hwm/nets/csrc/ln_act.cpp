// Fused per-row LayerNorm (+ SiLU) over the last axis of a contiguous [M, C] tensor, CPU.
// y = act(LN(x) * w + b); statistics and arithmetic in fp32, x / y / gradients in the input
// dtype (float or bfloat16). The backward recomputes LN(x) and the activation from x and the
// saved per-row mean / rstd instead of storing them. Also: the image loss's sum of squared
// errors and the weight gradient of one-hot inputs (below). See s2hwm/nets/fused.py.
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <c10/util/BFloat16.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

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
        for (int64_t c = 0; c < C; ++c) {
          const float z = v[c] * r * w[c] + b[c];
          yr[c] = static_cast<T>(z / (1.0f + std::exp(-z)));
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
        for (int64_t i = blk; i < bend; ++i) {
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
              const float sg = 1.0f / (1.0f + std::exp(-z));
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

// Weight gradient of a linear layer on one-hot blocks: z [N, Z] with ones at index [N, S]
// (nets.layers.onehot_linear). dW^T = z^T g is out[index[n, s]] += g[n] for every (n, s):
// N * S row additions instead of a dense [Z, N] x [N, O] product. fp32 accumulation, one
// [Z, O] buffer per chunk of rows (no write conflicts), summed at the end.
template <typename T>
void onehot_grad_rows(const int64_t* __restrict__ index, const T* __restrict__ g,
                      float* __restrict__ out, int64_t begin, int64_t end, int64_t S, int64_t Z,
                      int64_t O, bool* bad) {
  for (int64_t n = begin; n < end; ++n) {
    const T* __restrict__ src = g + n * O;
    for (int64_t s = 0; s < S; ++s) {
      const int64_t j = index[n * S + s];
      if (j < 0 || j >= Z) {
        *bad = true;
        continue;
      }
      float* __restrict__ dst = out + j * O;
      for (int64_t o = 0; o < O; ++o) dst[o] += static_cast<float>(src[o]);
    }
  }
}

torch::Tensor onehot_weight_grad(torch::Tensor index, torch::Tensor g, int64_t Z) {
  TORCH_CHECK(index.device().is_cpu() && g.device().is_cpu(), "CPU tensors");
  TORCH_CHECK(index.dim() == 2 && index.scalar_type() == at::kLong && index.is_contiguous(),
              "index: contiguous int64 [N, S]");
  TORCH_CHECK(g.dim() == 2 && g.size(0) == index.size(0) && g.is_contiguous() &&
                  (g.scalar_type() == at::kFloat || g.scalar_type() == at::kBFloat16),
              "g: contiguous float or bf16 [N, O]");
  const int64_t N = index.size(0), S = index.size(1), O = g.size(1);
  const int64_t chunks = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), N / 512));
  const int64_t per = (N + chunks - 1) / chunks;
  auto buf = torch::zeros({chunks, Z, O}, g.options().dtype(at::kFloat));
  std::vector<char> bad(chunks, 0);
  at::parallel_for(0, chunks, 1, [&](int64_t cb, int64_t ce) {
    for (int64_t k = cb; k < ce; ++k) {
      const int64_t begin = k * per, end = std::min(N, begin + per);
      bool b = false;
      float* out = buf.data_ptr<float>() + k * Z * O;
      if (g.scalar_type() == at::kFloat) {
        onehot_grad_rows<float>(index.data_ptr<int64_t>(), g.data_ptr<float>(), out, begin, end,
                                S, Z, O, &b);
      } else {
        onehot_grad_rows<c10::BFloat16>(index.data_ptr<int64_t>(), g.data_ptr<c10::BFloat16>(),
                                        out, begin, end, S, Z, O, &b);
      }
      bad[k] = b;
    }
  });
  for (char b : bad) TORCH_CHECK(!b, "one-hot index outside [0, ", Z, ")");
  return chunks == 1 ? buf[0] : buf.sum(0);
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "LayerNorm(+SiLU) forward over rows of [M, C]");
  m.def("backward", &backward, "LayerNorm(+SiLU) backward over rows of [M, C]");
  m.def("sse", &sse, "sum of squared errors, pred float/bf16 vs float target");
  m.def("sse_grad", &sse_grad, "scale * (pred - target) in pred's dtype");
  m.def("onehot_weight_grad", &onehot_weight_grad, "z^T g for one-hot blocks z given by index");
}
