// The image decoder's last layer and its loss as one kernel (AVX-512): the k2 s1 p1 phase conv
// of nets.layers.ConvDecoder.phases (Cin channels -> the 4C output phases) and the sum of
// squared errors against the image (sse_phases in ln_act.cpp), with every gradient of the
// loss (input, weights, bias) computed in the same pass over each image, so that neither the
// conv's output nor its gradient ([N, H+1, W+1, 4C]: 53 MB each at 1024 64 x 64 RGB images)
// is ever written to memory, and nothing is read twice. oneDNN runs this small-channel conv
// (16 -> 12 channels) at a fraction of its speed on wider layers: conv + loss forward and
// backward took ~100 ms of an fp32 update (bench/README.md, Session 10).
//
// Per image: x (channels-last [H, W, Cin], float or bf16) is copied into a zero-bordered fp32
// buffer xp [H+2, W+2, Cin]. For every phase position (i, j), i <= H, j <= W (P = H+1 rows,
// Q = W+1 columns), the 4C <= 16 phases are one vector:
//   y[i, j, o] = b[o] + sum_{ty, tx, c} w[ty, tx, c, o] xp[i + ty, j + tx, c],
// output pixel (2i - a, 2j - b, c) sits at o = (2a + b) C + c (i - a < H, j - b < W; the other
// positions are read by no pixel), d = y - t at those lanes (0 elsewhere),
//   loss += d^2,  G[i, j] = 2 scale d,
// and then, from G (in the per-thread buffer):
//   dw[ty, tx, c, o] += sum_{i, j} xp[i + ty, j + tx, c] G[i, j, o],   db[o] += sum G[i, j, o],
//   dx[r, s, c] = sum_{ty, tx, o} w[ty, tx, c, o] G[r + 1 - ty, s + 1 - tx, o].
// Same maths as F.conv2d + sse_phases + their backward (float rounding aside: fp32 products
// and sums in another order). A bf16 x with 16 channels runs the conv and dx as AMX tile
// products on bf16 values (run_amx below); other bf16 inputs as fp32 from the bf16 values.
// Optionally the LayerNorm + SiLU before the conv runs here too (Norm). Images are processed
// in fixed chunks whose partial sums (loss, dw, db: fp64) are added in chunk order: the same
// bits for any thread count.
#pragma once

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <sys/syscall.h>
#include <unistd.h>
#include <vector>

#ifdef S2HWM_AVX512
namespace s2hwm_phase {

using s2hwm_avx512::load;
using s2hwm_avx512::store;

constexpr int64_t kChunk = 8;   // images per chunk of partial sums
inline bool g_amx = true;      // bf16: AMX tiles where compiled (set_amx: tests, benchmarks)
constexpr int kFwdJ = 11;       // phase positions per forward block (33 = 3 x 11)
constexpr int kDxJ = 8;         // input positions per input-gradient block

struct Shape {
  int64_t N, Cin, H, W, C;  // x [N, H, W, Cin]; target [N, 2H, 2W, C]
  int64_t P() const { return H + 1; }
  int64_t Q() const { return W + 1; }
  int64_t Wp() const { return W + 2; }  // xp row length (positions)
};

// The phases' lanes: o = (2a + b) C + c < 4C. The target of phase position (i, j) is read as
// two masked row loads of 2C floats, pixels (2j - 1, 2j) of rows 2i (a = 0) and 2i - 1 (a = 1),
// and one permutation into lane order (no gather: gathers are slow on these CPUs).
struct Lanes {
  __mmask16 all, a1, b1;
  __m512i perm;  // lane o <- (a ? 16 : 0) + (b ? 0 : C) + c of the two row loads
  int64_t C;
  Lanes(int64_t C_) : C(C_) {
    all = a1 = b1 = 0;
    alignas(64) int32_t idx[16] = {0};
    for (int64_t a = 0; a < 2; ++a)
      for (int64_t b = 0; b < 2; ++b)
        for (int64_t c = 0; c < C; ++c) {
          const int64_t o = (2 * a + b) * C + c;
          all |= static_cast<__mmask16>(1u << o);
          if (a) a1 |= static_cast<__mmask16>(1u << o);
          if (b) b1 |= static_cast<__mmask16>(1u << o);
          idx[o] = static_cast<int32_t>((a ? 16 : 0) + (b ? 0 : C) + c);
        }
    perm = _mm512_load_si512(idx);
  }
  // The lanes a pixel reads at phase position (i, j).
  __mmask16 valid(int64_t i, int64_t j, int64_t H, int64_t W) const {
    __mmask16 m = all;
    if (i == 0) m &= static_cast<__mmask16>(~a1);      // row i - 1 of phase a = 1: none
    if (i == H) m &= a1;                               // row i of phase a = 0: none
    if (j == 0) m &= static_cast<__mmask16>(~b1);
    if (j == W) m &= b1;
    return m;
  }
  // The target vector of phase position (i, j) (0 at lanes no pixel reads); tn: the image
  // [2H, 2W, C].
  __m512 target(const float* tn, int64_t i, int64_t j, int64_t H, int64_t W) const {
    // lanes [0, C): pixel 2j - 1 (j >= 1), [C, 2C): pixel 2j (j < W)
    const __mmask16 lo = static_cast<__mmask16>((1u << C) - 1);
    const __mmask16 cols = static_cast<__mmask16>((j >= 1 ? lo : 0) | (j < W ? lo << C : 0));
    const float* p = tn + (2 * i * 2 * W + 2 * j - 1) * C;
    const __m512 r0 = i < H ? _mm512_maskz_loadu_ps(cols, p) : _mm512_setzero_ps();
    const __m512 r1 = i >= 1 ? _mm512_maskz_loadu_ps(cols, p - 2 * W * C) : _mm512_setzero_ps();
    return _mm512_permutex2var_ps(r0, perm, r1);
  }
  // d = y - target at the lanes a pixel reads at phase position (i, j), 0 elsewhere.
  __m512 error(__m512 y, const float* tn, int64_t i, int64_t j, int64_t H, int64_t W) const {
    return _mm512_maskz_sub_ps(valid(i, j, H, W), y, target(tn, i, j, H, W));
  }
};

// xp: x's image n as fp32 with a zero border. [H+2, W+2, Cin]
template <typename T>
inline void pad_image(const T* __restrict__ x, float* __restrict__ xp, const Shape& s) {
  const int64_t Cin = s.Cin, Wp = s.Wp();
  std::fill(xp, xp + Wp * Cin, 0.0f);                          // top row
  std::fill(xp + (s.H + 1) * Wp * Cin, xp + (s.H + 2) * Wp * Cin, 0.0f);  // bottom row
  for (int64_t r = 0; r < s.H; ++r) {
    float* row = xp + (r + 1) * Wp * Cin;
    std::fill(row, row + Cin, 0.0f);
    std::fill(row + (s.W + 1) * Cin, row + Wp * Cin, 0.0f);
    const T* src = x + r * s.W * Cin;
    for (int64_t k = 0; k < s.W * Cin; k += 16) _mm512_storeu_ps(row + Cin + k, load(src + k));
  }
}

// The decoder's last LayerNorm + SiLU (over Cin = 16 channels per pixel: one vector) fused in
// front of the phase conv: x = silu(LN(y)) of image n into the zero-bordered xp, with each
// pixel's mean and rstd (fp32, two-pass variance: the maths of ln_act.cpp's kernels).
struct Norm {
  const float* w = nullptr;  // [16] weight and bias, or null: no norm (x is the conv's input)
  const float* b = nullptr;
  float eps = 0.0f;
};

// Blocks of 16 pixels: their channel sums by one transpose tree (s2hwm_avx512::row_sums) and
// the 16 rstd by one vector sqrt and division, instead of horizontal sums per pixel; a scalar
// remainder per pixel when H W is not a multiple of 16.
inline __m512 lane(__m512 v, int k) { return _mm512_permutexvar_ps(_mm512_set1_epi32(k), v); }

template <typename T>
inline void norm_image(const T* __restrict__ y, float* __restrict__ xp, float* __restrict__ mean,
                       float* __restrict__ rstd, const Norm& nm, const Shape& s) {
  const int64_t Wp = s.Wp(), HW = s.H * s.W;
  std::fill(xp, xp + Wp * 16, 0.0f);
  std::fill(xp + (s.H + 1) * Wp * 16, xp + (s.H + 2) * Wp * 16, 0.0f);
  for (int64_t r = 0; r < s.H; ++r) {
    float* row = xp + (r + 1) * Wp * 16;
    std::fill(row, row + 16, 0.0f);
    std::fill(row + (s.W + 1) * 16, row + Wp * 16, 0.0f);
  }
  const __m512 w = _mm512_loadu_ps(nm.w), b = _mm512_loadu_ps(nm.b);
  const __m512 sixteenth = _mm512_set1_ps(1.0f / 16);
  auto out = [&](int64_t p, __m512 d, __m512 rs) {  // x of pixel p from d = y - mean
    const __m512 z = _mm512_fmadd_ps(_mm512_mul_ps(d, rs), w, b);
    float* dst = xp + ((p / s.W + 1) * Wp + p % s.W + 1) * 16;
    _mm512_storeu_ps(dst, _mm512_mul_ps(z, s2hwm_avx512::sigmoid(z)));
  };
  int64_t p0 = 0;
  for (; p0 + 16 <= HW; p0 += 16) {
    __m512 v[16], t[16];
    for (int k = 0; k < 16; ++k) t[k] = v[k] = load(y + (p0 + k) * 16);
    const __m512 m = _mm512_mul_ps(s2hwm_avx512::row_sums(t), sixteenth);
    for (int k = 0; k < 16; ++k) {
      v[k] = _mm512_sub_ps(v[k], lane(m, k));
      t[k] = _mm512_mul_ps(v[k], v[k]);
    }
    const __m512 q = s2hwm_avx512::row_sums(t);
    const __m512 rs = _mm512_div_ps(_mm512_set1_ps(1.0f),
                                    _mm512_sqrt_ps(_mm512_add_ps(_mm512_mul_ps(q, sixteenth), _mm512_set1_ps(nm.eps))));
    _mm512_storeu_ps(mean + p0, m);
    _mm512_storeu_ps(rstd + p0, rs);
    for (int k = 0; k < 16; ++k) out(p0 + k, v[k], lane(rs, k));
  }
  for (int64_t p = p0; p < HW; ++p) {
    const __m512 v = load(y + p * 16);
    const float m = _mm512_reduce_add_ps(v) * (1.0f / 16);
    const __m512 d = _mm512_sub_ps(v, _mm512_set1_ps(m));
    const float q = _mm512_reduce_add_ps(_mm512_mul_ps(d, d));
    const float rs = 1.0f / std::sqrt(q * (1.0f / 16) + nm.eps);
    out(p, d, _mm512_set1_ps(rs));
    mean[p] = m;
    rstd[p] = rs;
  }
}

// The norm's backward for image n: dy from dx (fp32 [H W, 16]), gw, gb added to the chunk's
// fp64 sums.
template <typename T>
inline void norm_backward_image(const T* __restrict__ y, const float* __restrict__ dx,
                                const float* __restrict__ mean, const float* __restrict__ rstd,
                                T* __restrict__ dy, double* gw, double* gb, const Norm& nm,
                                const Shape& s) {
  const __m512 w = _mm512_loadu_ps(nm.w), b = _mm512_loadu_ps(nm.b), one = _mm512_set1_ps(1.0f);
  const __m512 sixteenth = _mm512_set1_ps(1.0f / 16);
  const int64_t HW = s.H * s.W;
  __m512 sw = _mm512_setzero_ps(), sb = _mm512_setzero_ps();
  // g (w) and x-hat of pixel p: the gradient at the norm's output through SiLU, times w
  auto grad = [&](int64_t p, __m512& gwv, __m512& xh) {
    xh = _mm512_mul_ps(_mm512_sub_ps(load(y + p * 16), _mm512_set1_ps(mean[p])), _mm512_set1_ps(rstd[p]));
    const __m512 z = _mm512_fmadd_ps(xh, w, b);
    const __m512 sg = s2hwm_avx512::sigmoid(z);
    // silu'(z) = s (1 + z (1 - s))
    const __m512 ds = _mm512_mul_ps(sg, _mm512_fmadd_ps(z, _mm512_sub_ps(one, sg), one));
    const __m512 g = _mm512_mul_ps(_mm512_loadu_ps(dx + p * 16), ds);
    sw = _mm512_fmadd_ps(g, xh, sw);
    sb = _mm512_add_ps(sb, g);
    gwv = _mm512_mul_ps(g, w);
  };
  auto out = [&](int64_t p, __m512 gwv, __m512 xh, __m512 m1, __m512 m2) {
    store(dy + p * 16, _mm512_mul_ps(_mm512_set1_ps(rstd[p]),
                                     _mm512_sub_ps(_mm512_sub_ps(gwv, m1), _mm512_mul_ps(xh, m2))));
  };
  int64_t p0 = 0;
  for (; p0 + 16 <= HW; p0 += 16) {
    __m512 gv[16], xh[16], t1[16], t2[16];
    for (int k = 0; k < 16; ++k) {
      grad(p0 + k, gv[k], xh[k]);
      t1[k] = gv[k];
      t2[k] = _mm512_mul_ps(gv[k], xh[k]);
    }
    const __m512 m1 = _mm512_mul_ps(s2hwm_avx512::row_sums(t1), sixteenth);
    const __m512 m2 = _mm512_mul_ps(s2hwm_avx512::row_sums(t2), sixteenth);
    for (int k = 0; k < 16; ++k) out(p0 + k, gv[k], xh[k], lane(m1, k), lane(m2, k));
  }
  for (int64_t p = p0; p < HW; ++p) {
    __m512 gv, xh;
    grad(p, gv, xh);
    const float m1 = _mm512_reduce_add_ps(gv) * (1.0f / 16);
    const float m2 = _mm512_reduce_add_ps(_mm512_mul_ps(gv, xh)) * (1.0f / 16);
    out(p, gv, xh, _mm512_set1_ps(m1), _mm512_set1_ps(m2));
  }
  alignas(64) float tw[16], tb[16];
  _mm512_store_ps(tw, sw);
  _mm512_store_ps(tb, sb);
  for (int k = 0; k < 16; ++k) {
    gw[k] += tw[k];
    gb[k] += tb[k];
  }
}

// J phase positions (i, j0 .. j0 + J - 1): y, then d and (with grad) G; returns sum d^2.
// Not inlined: inlined into the image loop, GCC kept acc[] on the stack (a store per FMA).
#define S2HWM_BLOCK __attribute__((noinline))

template <int J, bool GRAD>
S2HWM_BLOCK float forward_block(const float* __restrict__ xp, const float* __restrict__ wk,
                           __m512 bias, const float* __restrict__ tn, float* __restrict__ G,
                           float gscale, int64_t i, int64_t j0, const Shape& s, const Lanes& L) {
  const int64_t Cin = s.Cin, Wp = s.Wp();
  __m512 acc[J];
  for (int jj = 0; jj < J; ++jj) acc[jj] = bias;
  for (int64_t ty = 0; ty < 2; ++ty)
    for (int64_t tx = 0; tx < 2; ++tx) {
      const float* xr = xp + ((i + ty) * Wp + j0 + tx) * Cin;
      const float* w = wk + (ty * 2 + tx) * Cin * 16;
      for (int64_t c = 0; c < Cin; ++c) {
        const __m512 wc = _mm512_loadu_ps(w + c * 16);
        for (int jj = 0; jj < J; ++jj)
          acc[jj] = _mm512_fmadd_ps(_mm512_set1_ps(xr[jj * Cin + c]), wc, acc[jj]);
      }
    }
  __m512 sq = _mm512_setzero_ps();
  for (int jj = 0; jj < J; ++jj) {
    const int64_t j = j0 + jj;
    const __m512 d = L.error(acc[jj], tn, i, j, s.H, s.W);
    sq = _mm512_fmadd_ps(d, d, sq);
    if constexpr (GRAD) _mm512_storeu_ps(G + (i * s.Q() + j) * 16, _mm512_mul_ps(d, _mm512_set1_ps(gscale)));
  }
  return _mm512_reduce_add_ps(sq);
}

// dx at J input positions (r, s0 .. s0 + J - 1), channels c0 .. c0 + 15, from G.
template <int J, typename T>
S2HWM_BLOCK void dx_block(const float* __restrict__ G, const float* __restrict__ wt, T* __restrict__ dxn,
                     int64_t r, int64_t s0, int64_t c0, int64_t C4, const Shape& s) {
  const int64_t Cin = s.Cin, Q = s.Q();
  __m512 acc[J];
  for (int jj = 0; jj < J; ++jj) acc[jj] = _mm512_setzero_ps();
  for (int64_t ty = 0; ty < 2; ++ty)
    for (int64_t tx = 0; tx < 2; ++tx) {
      const float* g = G + ((r + 1 - ty) * Q + s0 + 1 - tx) * 16;
      const float* w = wt + (ty * 2 + tx) * 16 * Cin + c0;  // wt[tap, o, c]
      for (int64_t o = 0; o < C4; ++o) {
        const __m512 wo = _mm512_loadu_ps(w + o * Cin);
        for (int jj = 0; jj < J; ++jj)
          acc[jj] = _mm512_fmadd_ps(_mm512_set1_ps(g[jj * 16 + o]), wo, acc[jj]);
      }
    }
  for (int jj = 0; jj < J; ++jj) store(dxn + (r * s.W + s0 + jj) * Cin + c0, acc[jj]);
}

// dw[tap, c0 .. c0 + 15, :] and (tap 0, c0 0) db of one image, from xp and G, added to the
// chunk's fp64 sums.
S2HWM_BLOCK void dw_image(const float* __restrict__ xp, const float* __restrict__ G, double* dw,
                     double* db, const Shape& s) {
  const int64_t Cin = s.Cin, Wp = s.Wp(), P = s.P(), Q = s.Q();
  alignas(64) float tmp[16];
  for (int64_t tap = 0; tap < 4; ++tap) {
    const int64_t ty = tap / 2, tx = tap % 2;
    for (int64_t c0 = 0; c0 < Cin; c0 += 16) {
      __m512 acc[16];
      for (int k = 0; k < 16; ++k) acc[k] = _mm512_setzero_ps();
      __m512 gsum = _mm512_setzero_ps();
      for (int64_t i = 0; i < P; ++i) {
        const float* xr = xp + ((i + ty) * Wp + tx) * Cin + c0;
        const float* gr = G + i * Q * 16;
        for (int64_t j = 0; j < Q; ++j) {
          const __m512 g = _mm512_loadu_ps(gr + j * 16);
          const float* xj = xr + j * Cin;
          for (int k = 0; k < 16; ++k) acc[k] = _mm512_fmadd_ps(_mm512_set1_ps(xj[k]), g, acc[k]);
          if (tap == 0 && c0 == 0) gsum = _mm512_add_ps(gsum, g);
        }
      }
      for (int k = 0; k < 16; ++k) {
        _mm512_store_ps(tmp, acc[k]);
        double* d = dw + (tap * Cin + c0 + k) * 16;
        for (int o = 0; o < 16; ++o) d[o] += tmp[o];
      }
      if (tap == 0 && c0 == 0) {
        _mm512_store_ps(tmp, gsum);
        for (int o = 0; o < 16; ++o) db[o] += tmp[o];
      }
    }
  }
}

// Each chunk's fp64 partial sums (loss; with grad dw [4, Cin, 16], db [16]; with the norm its
// weight and bias [2, 16]), added in chunk order at the end: the same bits for any thread count.
struct Partials {
  int64_t Cin;
  std::vector<double> loss, dw, db, dn;
  Partials(int64_t chunks, int64_t Cin_, bool grad, bool norm)
      : Cin(Cin_), loss(chunks, 0.0), dw(grad ? chunks * 4 * Cin_ * 16 : 0, 0.0),
        db(grad ? chunks * 16 : 0, 0.0), dn(grad && norm ? chunks * 32 : 0, 0.0) {}
  double* dw_at(int64_t k) { return dw.data() + k * 4 * Cin * 16; }
  double* db_at(int64_t k) { return db.data() + k * 16; }
  double* dnw_at(int64_t k) { return dn.data() + k * 32; }
  double* dnb_at(int64_t k) { return dn.data() + k * 32 + 16; }
  void reduce(double* total, std::vector<double>& dw_out, std::vector<double>& db_out,
              std::vector<double>& dnw_out, std::vector<double>& dnb_out) const {
    *total = 0.0;
    for (double v : loss) *total += v;
    const int64_t chunks = static_cast<int64_t>(loss.size());
    for (int64_t k = 0; k < chunks && !dw.empty(); ++k) {
      for (int64_t e = 0; e < 4 * Cin * 16; ++e) dw_out[e] += dw[k * 4 * Cin * 16 + e];
      for (int64_t e = 0; e < 16; ++e) db_out[e] += db[k * 16 + e];
      for (int64_t e = 0; e < 16 && !dn.empty(); ++e) {
        dnw_out[e] += dn[k * 32 + e];
        dnb_out[e] += dn[k * 32 + 16 + e];
      }
    }
  }
};

template <typename T, bool GRAD>
void run(const T* x, const float* wk, const float* b16, const float* t, T* dx, float gscale,
         const Shape& s, double* loss, std::vector<double>& dw, std::vector<double>& db,
         const Norm& nm, std::vector<double>& dnw, std::vector<double>& dnb) {
  const bool norm = nm.w != nullptr;
  const int64_t Cin = s.Cin, P = s.P(), Q = s.Q(), C4 = 4 * s.C;
  const Lanes L(s.C);
  // wt[tap, o, c] = wk[tap, c, o]: the input gradient's weights, c contiguous.
  std::vector<float> wt(4 * 16 * Cin);
  for (int64_t tap = 0; tap < 4; ++tap)
    for (int64_t c = 0; c < Cin; ++c)
      for (int64_t o = 0; o < 16; ++o) wt[(tap * 16 + o) * Cin + c] = wk[(tap * Cin + c) * 16 + o];
  const __m512 bias = _mm512_loadu_ps(b16);
  const int64_t chunks = (s.N + kChunk - 1) / kChunk;
  Partials part(chunks, Cin, GRAD, norm);
  at::parallel_for(0, chunks, 1, [&](int64_t kb, int64_t ke) {
    std::vector<float> xp((s.H + 2) * s.Wp() * Cin), G(GRAD ? P * Q * 16 : 0);
    std::vector<float> stats(norm ? 2 * s.H * s.W : 0), dxb(GRAD && norm ? s.H * s.W * 16 : 0);
    for (int64_t k = kb; k < ke; ++k) {
      double lsum = 0.0;
      for (int64_t n = k * kChunk; n < std::min(s.N, (k + 1) * kChunk); ++n) {
        const T* xn = x + n * s.H * s.W * Cin;
        if (norm) norm_image(xn, xp.data(), stats.data(), stats.data() + s.H * s.W, nm, s);
        else pad_image(xn, xp.data(), s);
        const float* tn = t + n * 4 * s.H * s.W * s.C;
        for (int64_t i = 0; i < P; ++i) {
          float row = 0.0f;
          int64_t j = 0;
          for (; j + kFwdJ <= Q; j += kFwdJ)
            row += forward_block<kFwdJ, GRAD>(xp.data(), wk, bias, tn, G.data(), gscale, i, j, s, L);
          for (; j < Q; ++j)
            row += forward_block<1, GRAD>(xp.data(), wk, bias, tn, G.data(), gscale, i, j, s, L);
          lsum += row;
        }
        if constexpr (GRAD) {
          dw_image(xp.data(), G.data(), part.dw_at(k), part.db_at(k), s);
          T* dxn = dx + n * s.H * s.W * Cin;
          auto dx_rows = [&](auto* out) {
            for (int64_t r = 0; r < s.H; ++r)
              for (int64_t c0 = 0; c0 < Cin; c0 += 16) {
                int64_t sc = 0;
                for (; sc + kDxJ <= s.W; sc += kDxJ) dx_block<kDxJ>(G.data(), wt.data(), out, r, sc, c0, C4, s);
                for (; sc < s.W; ++sc) dx_block<1>(G.data(), wt.data(), out, r, sc, c0, C4, s);
              }
          };
          if (norm) {  // x's gradient stays in the thread's buffer; the norm's backward writes dy
            dx_rows(dxb.data());
            norm_backward_image(xn, dxb.data(), stats.data(), stats.data() + s.H * s.W, dxn,
                                part.dnw_at(k), part.dnb_at(k), nm, s);
          } else {
            dx_rows(dxn);
          }
        }
      }
      part.loss[k] = lsum;
    }
  });
  part.reduce(loss, dw, db, dnw, dnb);
}

// x [N, Cin, H, W] channels-last float / bf16 (Cin a multiple of 16); wk [4, Cin, 16] fp32
// (tap ty 2 + tx, input channel, phase o: 0 for o >= 4C); b16 [16] fp32; target [N, C, 2H, 2W]
// channels-last fp32 (4C <= 16). -> [loss (fp32 scalar: scale * sum d^2), and with grad: dx
// (x's dtype and layout), dwk [4, Cin, 16], db [16] of that loss].
#if defined(__AMX_TILE__) && defined(__AMX_BF16__)
// bf16 x with 16 channels (under autocast): the phase conv and the input gradient as AMX tile
// products (TDPBF16PS: bf16 products, fp32 sums; oneDNN's bf16 convs compute the same), the
// weight and bias gradients as the fp32 FMAs above. A tile row is 32 bf16 of the padded
// input = two neighbouring positions' 16 channels, so row r of the tile at (i + ty, j0) holds
// both column taps of position j0 + r; the 16 rows of one tile are 16 phase positions.
// Forward per 16 positions: C = A(ty 0) B0 + A(ty 1) B1, C[16 positions, 16 phases].
// Input gradient per 16 input positions: C = G16(row r + 1) Bt0 + G16(row r) Bt1 with the
// same trick over the bf16 gradient rows (the gradient rounded to bf16, as the conv's backward
// reads it under autocast).
struct alignas(64) TileConfig {
  uint8_t palette = 1, start_row = 0, reserved[14] = {0};
  uint16_t colsb[16] = {0};
  uint8_t rows[16] = {0};
};

inline bool amx_permitted() {  // Linux: the process asks once for the AMX tile state
  static const bool ok = syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */, 18) == 0;
  return ok;
}

inline uint16_t bf16_bits(float v) { return c10::BFloat16(v).x; }  // round to nearest even

template <bool GRAD>
void run_amx(const c10::BFloat16* x, const float* wk, const float* b16, const float* t,
             c10::BFloat16* dx, float gscale, const Shape& s, double* loss, std::vector<double>& dw,
             std::vector<double>& db, const Norm& nm, std::vector<double>& dnw,
             std::vector<double>& dnb) {
  const bool norm = nm.w != nullptr;
  const int64_t Cin = 16, P = s.P(), Q = s.Q(), Wp = s.Wp();
  const Lanes L(s.C);
  // B[ty]: K = (tx, c) 32, N = phase o 16, VNNI pairs: B[k / 2][2 o + k % 2]
  // Bt[ty]: K = (position s: tx 1, s + 1: tx 0; o) 32, N = c 16
  alignas(64) uint16_t B[2][16 * 32], Bt[2][16 * 32];
  for (int ty = 0; ty < 2; ++ty)
    for (int k = 0; k < 32; ++k)
      for (int n = 0; n < 16; ++n) {
        const int tx = k / 16, c = k % 16;
        B[ty][(k / 2) * 32 + 2 * n + k % 2] = bf16_bits(wk[((ty * 2 + tx) * Cin + c) * 16 + n]);
        const int txt = k < 16 ? 1 : 0, o = k % 16;
        Bt[ty][(k / 2) * 32 + 2 * n + k % 2] = bf16_bits(wk[((ty * 2 + txt) * Cin + n) * 16 + o]);
      }
  const __m512 bias = _mm512_loadu_ps(b16);
  const int64_t chunks = (s.N + kChunk - 1) / kChunk;
  const int64_t ptiles = (Q + 15) / 16, xtiles = (s.W + 15) / 16;
  Partials part(chunks, Cin, GRAD, norm);
  at::parallel_for(0, chunks, 1, [&](int64_t kb, int64_t ke) {
    TileConfig cfg;
    for (int i = 0; i < 7; ++i) {
      cfg.colsb[i] = 64;
      cfg.rows[i] = 16;
    }
    _tile_loadconfig(&cfg);
    _tile_loadd(3, B[0], 64);
    _tile_loadd(4, B[1], 64);
    if (GRAD) {
      _tile_loadd(5, Bt[0], 64);
      _tile_loadd(6, Bt[1], 64);
    }
    // tiles read up to 16 positions past a row's start: slack at the buffers' ends
    std::vector<float> xp((s.H + 2) * Wp * Cin), G(GRAD ? P * Q * 16 : 0);
    std::vector<uint16_t> xq(((s.H + 2) * Wp + 32) * Cin, 0), G16(GRAD ? (P * Q + 32) * 16 : 0, 0);
    std::vector<float> stats(norm ? 2 * s.H * s.W : 0), dxb(GRAD ? s.H * s.W * 16 : 0);
    alignas(64) float C[16 * 16];
    for (int64_t k = kb; k < ke; ++k) {
      double lsum = 0.0;
      for (int64_t n = k * kChunk; n < std::min(s.N, (k + 1) * kChunk); ++n) {
        const c10::BFloat16* xn = x + n * s.H * s.W * Cin;
        if (norm) norm_image(xn, xp.data(), stats.data(), stats.data() + s.H * s.W, nm, s);
        else pad_image(xn, xp.data(), s);
        // the bf16 copy the tiles read; xp keeps the same rounded values, so that the weight
        // gradient reads the input the products read (as the bf16 conv's backward does)
        for (int64_t e = 0; e < (s.H + 2) * Wp * Cin; e += 16) {
          const __m256bh h = _mm512_cvtneps_pbh(_mm512_loadu_ps(xp.data() + e));
          _mm256_storeu_si256(reinterpret_cast<__m256i*>(xq.data() + e), (__m256i)h);
          if (GRAD) _mm512_storeu_ps(xp.data() + e, _mm512_cvtpbh_ps(h));
        }
        const float* tn = t + n * 4 * s.H * s.W * s.C;
        for (int64_t i = 0; i < P; ++i) {
          __m512 sq = _mm512_setzero_ps();
          for (int64_t pt = 0; pt < ptiles; ++pt) {
            const int64_t j0 = pt * 16;
            _tile_zero(0);
            _tile_loadd(1, xq.data() + (i * Wp + j0) * Cin, 32);
            _tile_loadd(2, xq.data() + ((i + 1) * Wp + j0) * Cin, 32);
            _tile_dpbf16ps(0, 1, 3);
            _tile_dpbf16ps(0, 2, 4);
            _tile_stored(0, C, 64);
            for (int64_t jj = 0; jj < std::min<int64_t>(16, Q - j0); ++jj) {
              const int64_t j = j0 + jj;
              const __m512 y = _mm512_add_ps(_mm512_load_ps(C + jj * 16), bias);
              const __m512 d = L.error(y, tn, i, j, s.H, s.W);
              sq = _mm512_fmadd_ps(d, d, sq);
              if constexpr (GRAD) {
                const __m512 g = _mm512_mul_ps(d, _mm512_set1_ps(gscale));
                const int64_t at = (i * Q + j) * 16;
                _mm512_storeu_ps(G.data() + at, g);
                _mm256_storeu_si256(reinterpret_cast<__m256i*>(G16.data() + at),
                                    (__m256i)_mm512_cvtneps_pbh(g));
              }
            }
          }
          lsum += _mm512_reduce_add_ps(sq);
        }
        if constexpr (GRAD) {
          dw_image(xp.data(), G.data(), part.dw_at(k), part.db_at(k), s);
          for (int64_t r = 0; r < s.H; ++r)
            for (int64_t xt = 0; xt < xtiles; ++xt) {
              const int64_t s0 = xt * 16;
              _tile_zero(0);
              _tile_loadd(1, G16.data() + ((r + 1) * Q + s0) * 16, 32);  // ty 0: row r + 1
              _tile_loadd(2, G16.data() + (r * Q + s0) * 16, 32);        // ty 1: row r
              _tile_dpbf16ps(0, 1, 5);
              _tile_dpbf16ps(0, 2, 6);
              _tile_stored(0, C, 64);
              const int64_t cnt = std::min<int64_t>(16, s.W - s0);
              if (norm) {
                std::copy(C, C + cnt * 16, dxb.data() + (r * s.W + s0) * 16);
              } else {
                c10::BFloat16* dxn = dx + (n * s.H * s.W + r * s.W + s0) * Cin;
                for (int64_t e = 0; e < cnt; ++e) store(dxn + e * 16, _mm512_load_ps(C + e * 16));
              }
            }
          if (norm)
            norm_backward_image(xn, dxb.data(), stats.data(), stats.data() + s.H * s.W,
                                dx + n * s.H * s.W * Cin, part.dnw_at(k), part.dnb_at(k), nm, s);
        }
      }
      part.loss[k] = lsum;
    }
    _tile_release();
  });
  part.reduce(loss, dw, db, dnw, dnb);
}
#endif  // AMX

// With a norm (nw, nb [16], Cin = 16): x is the LayerNorm + SiLU's input y and the conv reads
// silu(LN(y)); dx is then y's gradient, followed by dnw, dnb [16].
std::vector<torch::Tensor> phase_sse(torch::Tensor x, torch::Tensor wk, torch::Tensor b16,
                                     torch::Tensor t, double scale, bool grad, torch::Tensor nw,
                                     torch::Tensor nb, double eps) {
  TORCH_CHECK(x.device().is_cpu() && t.device().is_cpu(), "phase_sse: CPU tensors");
  TORCH_CHECK(x.scalar_type() == at::kFloat || x.scalar_type() == at::kBFloat16, "phase_sse: x float or bf16");
  TORCH_CHECK(x.dim() == 4 && x.size(1) % 16 == 0 && x.is_contiguous(at::MemoryFormat::ChannelsLast),
              "phase_sse: x [N, Cin, H, W] channels-last, Cin a multiple of 16");
  TORCH_CHECK(t.scalar_type() == at::kFloat && t.dim() == 4 && t.is_contiguous(at::MemoryFormat::ChannelsLast),
              "phase_sse: target float [N, C, 2H, 2W] channels-last");
  const Shape s{x.size(0), x.size(1), x.size(2), x.size(3), t.size(1)};
  TORCH_CHECK(t.size(0) == s.N && t.size(2) == 2 * s.H && t.size(3) == 2 * s.W && 4 * s.C <= 16,
              "phase_sse: target [N, C, 2H, 2W] with 4C <= 16 for x [N, Cin, H, W]");
  TORCH_CHECK(wk.scalar_type() == at::kFloat && wk.is_contiguous() && wk.dim() == 3 && wk.size(0) == 4 &&
                  wk.size(1) == s.Cin && wk.size(2) == 16,
              "phase_sse: wk float [4, Cin, 16]");
  TORCH_CHECK(b16.scalar_type() == at::kFloat && b16.is_contiguous() && b16.numel() == 16, "phase_sse: b16 float [16]");
  Norm nm;
  if (nw.numel() > 0) {
    TORCH_CHECK(s.Cin == 16 && nw.scalar_type() == at::kFloat && nb.scalar_type() == at::kFloat &&
                    nw.is_contiguous() && nb.is_contiguous() && nw.numel() == 16 && nb.numel() == 16,
                "phase_sse: the norm needs Cin = 16 and float [16] weight and bias");
    nm.w = nw.data_ptr<float>();
    nm.b = nb.data_ptr<float>();
    nm.eps = static_cast<float>(eps);
  }
  std::vector<double> dnw(16, 0.0), dnb(16, 0.0);
  const float gscale = static_cast<float>(2.0 * scale);
  double loss = 0.0;
  std::vector<double> dw(grad ? 4 * s.Cin * 16 : 0, 0.0), db(grad ? 16 : 0, 0.0);
  torch::Tensor dx;
  if (grad) dx = torch::empty_like(x, at::MemoryFormat::ChannelsLast);
  const float* wp = wk.data_ptr<float>();
  const float* bp = b16.data_ptr<float>();
  const float* tp = t.data_ptr<float>();
  if (x.scalar_type() == at::kFloat) {
    const float* xp = x.data_ptr<float>();
    if (grad) run<float, true>(xp, wp, bp, tp, dx.data_ptr<float>(), gscale, s, &loss, dw, db, nm, dnw, dnb);
    else run<float, false>(xp, wp, bp, tp, nullptr, gscale, s, &loss, dw, db, nm, dnw, dnb);
  } else {
    const c10::BFloat16* xp = x.data_ptr<c10::BFloat16>();
#if defined(__AMX_TILE__) && defined(__AMX_BF16__)
    if (s.Cin == 16 && g_amx && amx_permitted()) {
      if (grad) run_amx<true>(xp, wp, bp, tp, dx.data_ptr<c10::BFloat16>(), gscale, s, &loss, dw, db, nm, dnw, dnb);
      else run_amx<false>(xp, wp, bp, tp, nullptr, gscale, s, &loss, dw, db, nm, dnw, dnb);
    } else
#endif
    if (grad) run<c10::BFloat16, true>(xp, wp, bp, tp, dx.data_ptr<c10::BFloat16>(), gscale, s, &loss, dw, db, nm, dnw, dnb);
    else run<c10::BFloat16, false>(xp, wp, bp, tp, nullptr, gscale, s, &loss, dw, db, nm, dnw, dnb);
  }
  auto fopts = t.options().memory_format(at::MemoryFormat::Contiguous);
  std::vector<torch::Tensor> out{torch::full({}, loss * scale, fopts)};
  if (grad) {
    auto dwt = torch::empty({4, s.Cin, 16}, fopts), dbt = torch::empty({16}, fopts);
    float* dwp = dwt.data_ptr<float>();
    for (int64_t e = 0; e < 4 * s.Cin * 16; ++e) dwp[e] = static_cast<float>(dw[e]);
    for (int64_t e = 0; e < 16; ++e) dbt.data_ptr<float>()[e] = static_cast<float>(db[e]);
    out.push_back(dx);
    out.push_back(dwt);
    out.push_back(dbt);
    if (nm.w) {
      auto dnwt = torch::empty({16}, fopts), dnbt = torch::empty({16}, fopts);
      for (int64_t e = 0; e < 16; ++e) {
        dnwt.data_ptr<float>()[e] = static_cast<float>(dnw[e]);
        dnbt.data_ptr<float>()[e] = static_cast<float>(dnb[e]);
      }
      out.push_back(dnwt);
      out.push_back(dnbt);
    }
  }
  return out;
}

}  // namespace s2hwm_phase
#endif  // S2HWM_AVX512
