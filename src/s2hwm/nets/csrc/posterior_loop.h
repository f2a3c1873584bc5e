// The RSSM posterior loop (world_model/rssm.py: observe without context) as one C++ forward and
// one C++ backward, without the Python and autograd overhead of ~40 small ops per step on B
// rows (~1 ms per step). Per step, forward: the dense GEMMs as ATen calls, the rest as row loops
// (the LayerNorm kernels of ln_act.cpp, the gates, the sample; z_{t-1} enters as the gather-sum
// of its one-hot rows and the recurrent product runs on the G blocks, not on the dense
// block-diagonal matrix) into preallocated [T, B, ...] buffers; backward: the inputs'
// gradients by the GEMMs and row loops of the derivatives, the weight gradients after the loop
// over all T * B rows (one GEMM each; the recurrent blocks' as one batched product, z's as row
// additions at the one-hot positions). Same maths as the Python loop, float rounding aside.
// Included by ln_act.cpp (one extension module). See world_model/observe_loop.py.
#pragma once

#include "gemm16_amx.h"  // the per-step products as AMX tiles (bf16 autocast)

#include <torch/extension.h>

#include <algorithm>
#include <optional>
#include <vector>

namespace s2hwm_posterior {

using torch::Tensor;

// The per-step product out = x W (+ bias) (+ add) for W [K, N] = m[k ldk + n ldn]: AMX tiles on
// bf16-rounded weights and rows where `amx` (bf16 autocast) and the sizes fit, else ATen.
struct StepGemm {
#ifdef S2HWM_GEMM16_AMX
  std::optional<s2hwm_gemm16::Weights> w;
#endif
  Tensor m;  // ATen's operand [K, N] (a view)
  StepGemm(const Tensor& m_kn, bool amx) : m(m_kn) {
#ifdef S2HWM_GEMM16_AMX
    const int64_t K = m_kn.size(0), N = m_kn.size(1);
    if (amx && s2hwm_gemm16::fits(K, N))
      w = s2hwm_gemm16::prepare(m_kn.data_ptr<float>(), K, N, m_kn.stride(0), m_kn.stride(1));
#else
    (void)amx;
#endif
  }
  // out [B, N] = x [B, K] m (+ bias [N]) (+ add [B, N]); bias and add may be undefined.
  void run(const Tensor& x, const Tensor& bias, const Tensor& add, Tensor& out) const {
#ifdef S2HWM_GEMM16_AMX
    if (w) {
      s2hwm_gemm16::gemm(x.data_ptr<float>(), x.size(0), *w,
                         bias.defined() ? bias.data_ptr<float>() : nullptr,
                         add.defined() ? add.data_ptr<float>() : nullptr, out.data_ptr<float>());
      return;
    }
#endif
    if (add.defined()) at::addmm_out(out, add, x, m);
    else if (bias.defined()) at::addmm_out(out, bias, x, m);
    else at::mm_out(out, x, m);
  }
};

// Step tensors saved by the forward, [T, B, ...] (statistics [T, B, 1]).
enum Saved {
  HIN, PRE1, M1, R1, X, PRE2, M2, R2, G, RESET, CAND, UPDATE, PRE3, M3, R3, Y, SOFT, NSAVED
};

// The GRU's gates and update on the normalised gates g [B, G, 3, d] (BlockGRU.step):
// r = sigmoid(g_0), c = tanh(r g_1), u = sigmoid(g_2 - 1), h = lerp(hin, c, u) (ATen's
// two-branch lerp). SAVE: also write r, c, u (for a backward; else those may be null).
template <bool SAVE = true>
inline void gru_forward(const float* __restrict__ gates, const float* __restrict__ hin,
                        float* __restrict__ reset, float* __restrict__ cand,
                        float* __restrict__ update, float* __restrict__ h, int64_t B,
                        int64_t blocks, int64_t d) {
  for (int64_t n = 0; n < B; ++n)
    for (int64_t b = 0; b < blocks; ++b) {
      const int64_t o = (n * blocks + b) * d, og = (n * blocks + b) * 3 * d;
      for (int64_t j = 0; j < d; ++j) {
        const float r = sigmoid_finite(gates[og + j]);  // ln_act.cpp
        const float c = std::tanh(r * gates[og + d + j]);
        const float u = sigmoid_finite(gates[og + 2 * d + j] - 1.0f);
        const float s = hin[o + j];
        if constexpr (SAVE) {
          reset[o + j] = r;
          cand[o + j] = c;
          update[o + j] = u;
        }
        h[o + j] = u < 0.5f ? s + u * (c - s) : c - (c - s) * (1.0f - u);
      }
    }
}

// The posterior sample of rows of K logits (RSSM._sample, nets.distributions): soft =
// softmax(raw), q = mix + keep soft, F = cumsum(q) (double accumulation, as ATen's CPU
// cumsum), k = min(#{j : F_j <= u}, K - 1); z = one-hot(k), idx = k + s K (row r = n S + s:
// the flat position of the one in z's row n).
inline void sample_forward(const float* __restrict__ raw, const float* __restrict__ noise,
                           float mix, float keep, float* __restrict__ soft, float* __restrict__ z,
                           int64_t* __restrict__ idx, int64_t rows, int64_t S, int64_t K) {
  for (int64_t r = 0; r < rows; ++r) {
    const float* l = raw + r * K;
    float* p = soft + r * K;
    float m = -INFINITY;
    for (int64_t k = 0; k < K; ++k) m = std::max(m, l[k]);
    float sum = 0.0f;
    for (int64_t k = 0; k < K; ++k) {
      p[k] = std::exp(l[k] - m);
      sum += p[k];
    }
    const float inv = 1.0f / sum;
    double acc = 0.0;
    int64_t count = 0;
    for (int64_t k = 0; k < K; ++k) {
      p[k] *= inv;
      acc += static_cast<double>(mix + keep * p[k]);
      count += static_cast<float>(acc) <= noise[r];
    }
    float* zr = z + r * K;
    for (int64_t k = 0; k < K; ++k) zr[k] = 0.0f;
    const int64_t k = std::min(count, K - 1);
    zr[k] = 1.0f;
    idx[r] = k + (r % S) * K;
  }
}

// pre1 = a + W_z zin for rows whose zin is the previous step's sample (one-hot at idx [B, S]),
// or zero where keep is 0: the S rows of WzT [Z, H] at idx added to a's row in order (a
// gather-sum: 32 of 1024 entries of zin are ones), instead of the dense [B, Z] x [Z, H] product.
inline void onehot_input_rows(const float* __restrict__ a, const float* __restrict__ WzT,
                              const int64_t* __restrict__ idx, const float* __restrict__ keep,
                              float* __restrict__ pre, int64_t B, int64_t S, int64_t H) {
  for (int64_t n = 0; n < B; ++n) {
    float* o = pre + n * H;
    const float* an = a + n * H;
    for (int64_t j = 0; j < H; ++j) o[j] = an[j];
    if (keep != nullptr && keep[n] == 0.0f) continue;
    for (int64_t s = 0; s < S; ++s) {
      const float* w = WzT + idx[n * S + s] * H;
      for (int64_t j = 0; j < H; ++j) o[j] += w[j];
    }
  }
}

// out[n, g Wo + j] += sum_k x[n, g Wi + k] M[g, k, j]: a block-diagonal product on B rows
// (G blocks M [G, Wi, Wo]) without the dense matrix's zero blocks. The GRU's recurrent product
// is (Wi, Wo) = (d, 3d) with M the blocks; its input gradient (3d, d) with the blocks
// transposed.
inline void block_product_add(const float* __restrict__ x, const float* __restrict__ M,
                              float* __restrict__ out, int64_t B, int64_t G, int64_t Wi,
                              int64_t Wo) {
  for (int64_t n = 0; n < B; ++n)
    for (int64_t g = 0; g < G; ++g) {
      float* o = out + (n * G + g) * Wo;
      const float* xb = x + (n * G + g) * Wi;
      const float* mb = M + g * Wi * Wo;
      for (int64_t k = 0; k < Wi; ++k) {
        const float v = xb[k];
        const float* m = mb + k * Wo;
        for (int64_t j = 0; j < Wo; ++j) o[j] += v * m[j];
      }
    }
}

// weights: Wz [H, Z], w1, b1 [H], Wi [3D, H], bi [3D] or empty, R [G, d, 3d] (the recurrent
// blocks), w2, b2 [3D], Wph [H, D], w3, b3 [H], Wpo [SK, H], bpo [SK].
// -> {hs [T, B, D], zs [T, B, Z], raws [T, B, SK], idx [T, B, S] (int64: the flat positions
// of zs's ones), saved...}. Each step writes its results into the [T, B, ...] buffers (out=
// ops; no stacking after the loop). z enters step t >= 1 as the previous sample's indices.
inline std::vector<Tensor> forward(Tensor e_proj, Tensor a_proj, Tensor keep,
                                   std::vector<bool> resets, Tensor noise, Tensor h0, Tensor z0,
                                   std::vector<Tensor> W, int64_t S, int64_t K, int64_t blocks,
                                   double unimix, double eps, bool amx) {
  const Tensor &Wz = W[0], &w1 = W[1], &b1 = W[2], &Wi = W[3], &bi = W[4], &R = W[5],
               &w2 = W[6], &b2 = W[7], &Wph = W[8], &w3 = W[9], &b3 = W[10], &Wpo = W[11],
               &bpo = W[12];
  const int64_t T = e_proj.size(0), B = e_proj.size(1), H = e_proj.size(2), D = h0.size(1);
  const int64_t Z = S * K, d = D / blocks;
  TORCH_CHECK(static_cast<int64_t>(resets.size()) == T, "resets: one flag per step");
  TORCH_CHECK(R.dim() == 3 && R.size(0) == blocks && R.size(1) == d && R.size(2) == 3 * d,
              "R: the recurrent blocks [G, d, 3d]");
  const Tensor WzT = Wz.t(), WiT = Wi.t(), WphT = Wph.t(), WpoT = Wpo.t();
  const Tensor WzTc = WzT.contiguous(), Rc = R.contiguous();
  const StepGemm gi(WiT, amx), gph(WphT, amx), gpo(WpoT, amx);
  const auto opts = h0.options();
  const int64_t width[NSAVED] = {D, H, 1, 1, H, 3 * D, 1, 1, 3 * D, D, D, D, H, 1, 1, H, Z};
  std::vector<Tensor> sv(NSAVED);
  for (int i = 0; i < NSAVED; ++i) sv[i] = at::empty({T, B, width[i]}, opts);
  Tensor hs = at::empty({T, B, D}, opts), zs = at::empty({T, B, Z}, opts),
         raws = at::empty({T, B, Z}, opts), idx = at::empty({T, B, S}, opts.dtype(at::kLong));
  int64_t* ip = idx.data_ptr<int64_t>();
  Tensor h = h0;
  auto f = [](const Tensor& x) { return x.data_ptr<float>(); };
  // step t's rows of a saved buffer, by pointer (no tensor view per use)
  float* base[NSAVED];
  for (int i = 0; i < NSAVED; ++i) base[i] = sv[i].data_ptr<float>();
  auto p = [&](int i, int64_t t) { return base[i] + t * B * width[i]; };
  const float fmix = static_cast<float>(unimix / K), fkeep = static_cast<float>(1.0 - unimix);
  const float feps = static_cast<float>(eps);
  for (int64_t t = 0; t < T; ++t) {
    Tensor hin = sv[HIN][t], pre1 = sv[PRE1][t], x = sv[X][t], pre2 = sv[PRE2][t],
           pre3 = sv[PRE3][t], y = sv[Y][t];
    if (resets[t]) {
      const Tensor k = keep[t];
      at::mul_out(hin, h, k);
    } else {
      hin.copy_(h);
    }
    if (t == 0) {  // the start state's z: any values
      at::addmm_out(pre1, a_proj[0], resets[0] ? z0 * keep[0] : z0, WzT);
    } else {
      onehot_input_rows(f(a_proj[t]), f(WzTc), ip + (t - 1) * B * S,
                        resets[t] ? keep[t].data_ptr<float>() : nullptr, f(pre1), B, S, H);
    }
    ln_forward_rows(f(pre1), f(w1), f(b1), f(x), p(M1, t), p(R1, t), B, H, feps, true);
    gi.run(x, bi.numel() ? bi : Tensor(), Tensor(), pre2);
    block_product_add(f(hin), f(Rc), f(pre2), B, blocks, d, 3 * d);
    ln_forward_rows(f(pre2), f(w2), f(b2), p(G, t), p(M2, t), p(R2, t), B, 3 * D, feps, false);
    h = hs[t];
    gru_forward(p(G, t), f(hin), p(RESET, t), p(CAND, t), p(UPDATE, t), f(h), B, blocks, d);
    gph.run(h, Tensor(), e_proj[t], pre3);
    ln_forward_rows(f(pre3), f(w3), f(b3), f(y), p(M3, t), p(R3, t), B, H, feps, true);
    Tensor raw = raws[t];
    gpo.run(y, bpo, Tensor(), raw);
    sample_forward(f(raw), f(noise[t]), fmix, unimix > 0 ? fkeep : 1.0f, p(SOFT, t), f(zs[t]),
                   ip + t * B * S, B * S, S, K);
  }
  std::vector<Tensor> out = {hs, zs, raws, idx};
  out.insert(out.end(), sv.begin(), sv.end());
  return out;
}

// z_t = ST(sample(q)), q = unimix / K + (1 - unimix) softmax(raw): the gradient at raw,
// g_raw = draw + p * (g - sum_k p g) with g = (1 - unimix) g_z per latent (autograd's softmax
// derivative). p = soft [B, S, K]; all [B, S * K].
inline void sample_backward(const float* __restrict__ g_z, const float* __restrict__ soft,
                            const float* __restrict__ draw, float* __restrict__ g_raw,
                            int64_t rows, int64_t K, float keep) {
  for (int64_t r = 0; r < rows; ++r) {
    const float* gz = g_z + r * K;
    const float* p = soft + r * K;
    float dot = 0.0f;
    for (int64_t k = 0; k < K; ++k) dot += keep * gz[k] * p[k];
    for (int64_t k = 0; k < K; ++k)
      g_raw[r * K + k] = draw[r * K + k] + p[k] * (keep * gz[k] - dot);
  }
}

// The GRU gates' derivatives: h = lerp(hin, c, u), c = tanh(r * g_1), r = sigmoid(g_0),
// u = sigmoid(g_2 - 1) with gates g [B, G, 3, d]. g_h [B, D] -> g_hin [B, D] (the part
// through lerp) and g_g [B, 3D].
inline void gru_backward(const float* __restrict__ g_h, const float* __restrict__ hin,
                         const float* __restrict__ reset, const float* __restrict__ cand,
                         const float* __restrict__ update, const float* __restrict__ gates,
                         float* __restrict__ g_hin, float* __restrict__ g_g, int64_t B,
                         int64_t blocks, int64_t d) {
  for (int64_t n = 0; n < B; ++n)
    for (int64_t b = 0; b < blocks; ++b) {
      const int64_t o = (n * blocks + b) * d;  // into [B, G, d] and [B, D]
      const int64_t og = (n * blocks + b) * 3 * d;  // into [B, G, 3, d]
      for (int64_t j = 0; j < d; ++j) {
        const float gh = g_h[o + j], u = update[o + j], c = cand[o + j], r = reset[o + j];
        g_hin[o + j] = gh * (1.0f - u);
        const float g_c = gh * u, g_u = gh * (c - hin[o + j]);
        const float g_tmp = g_c * (1.0f - c * c);
        g_g[og + 2 * d + j] = g_u * (1.0f - u) * u;
        g_g[og + d + j] = g_tmp * r;
        g_g[og + j] = g_tmp * gates[og + d + j] * (1.0f - r) * r;
      }
    }
}

// Gradients of `forward`'s outputs (dhs, dzs, draws: [T, B, ...], zeros where unused; hs: its
// output h_t) ->
// {d e_proj, d a_proj, d h0, d z0, dWz, dw1, db1, dWi, dbi (or empty), dR, dw2, db2, dWph, dw3,
// db3, dWpo, dbpo}. Per step: five [B, .] GEMMs for the inputs' gradients and four loops (the
// sample, the two LayerNorm + SiLU and the gates' LayerNorm: ln_act.cpp's row kernels, their
// weight / bias gradients summed in fp64 over all steps); the weight gradients after the loop.
inline std::vector<Tensor> backward(Tensor dhs, Tensor dzs, Tensor draws, Tensor hs, Tensor idx,
                                    Tensor z0, std::vector<Tensor> sv, Tensor keep,
                                    std::vector<bool> resets, std::vector<Tensor> W, int64_t S,
                                    int64_t K, int64_t blocks, double unimix, bool amx) {
  const Tensor &Wz = W[0], &w1 = W[1], &b1 = W[2], &Wi = W[3], &bi = W[4], &R = W[5],
               &w2 = W[6], &b2 = W[7], &Wph = W[8], &w3 = W[9], &b3 = W[10], &Wpo = W[11];
  const int64_t T = dhs.size(0), B = dhs.size(1), D = dhs.size(2), H = Wz.size(0);
  const int64_t Z = S * K, d = D / blocks;
  for (auto& t : sv) t = t.contiguous();
  const auto opts = dhs.options();
  Tensor DRAW = at::empty({T, B, Z}, opts), DPRE3 = at::empty({T, B, H}, opts),
         DPRE2 = at::empty({T, B, 3 * D}, opts), DPRE1 = at::empty({T, B, H}, opts);
  Tensor acc = at::zeros({6, 3 * D}, opts.dtype(at::kDouble));  // dw1 db1 dw2 db2 dw3 db3
  double* ac = acc.data_ptr<double>();
  Tensor g_gates = at::empty({B, 3 * D}, opts), g_ln = at::empty({B, H}, opts),
         g_hin = at::empty({B, D}, opts);
  Tensor dh = at::zeros({B, D}, opts), dz = at::zeros({B, Z}, opts);
  const Tensor RT = R.transpose(1, 2).contiguous();  // [G, 3d, d]
  const StepGemm gpo(Wpo, amx), gph(Wph, amx), gi(Wi, amx), gz(Wz, amx);
  Tensor g_y = at::empty({B, H}, opts), g_hout = at::empty({B, D}, opts),
         g_x = at::empty({B, H}, opts), g_zin0 = at::empty({B, Z}, opts);
  const float mixkeep = unimix > 0 ? static_cast<float>(1.0 - unimix) : 1.0f;
  auto f = [](const Tensor& x) { return x.data_ptr<float>(); };
  float* base[NSAVED];
  for (int i = 0; i < NSAVED; ++i) base[i] = sv[i].data_ptr<float>();
  for (int64_t t = T - 1; t >= 0; --t) {
    // step t's saved rows (the buffers are contiguous [T, B, width])
    auto at_t = [&](int i) { return base[i] + t * sv[i].stride(0); };
    const Tensor g_h = dhs[t] + dh;
    const Tensor g_z = (dzs[t] + dz).contiguous();
    Tensor g_raw = DRAW[t];
    sample_backward(f(g_z), at_t(SOFT), f(draws[t]), f(g_raw), B * S, K, mixkeep);
    gpo.run(g_raw, Tensor(), Tensor(), g_y);
    const Tensor dpre3_t = DPRE3[t], dpre2_t = DPRE2[t], dpre1_t = DPRE1[t];
    ln_backward_rows(at_t(PRE3), f(g_y), f(w3), f(b3), at_t(M3), at_t(R3), f(dpre3_t),
                     ac + 4 * 3 * D, ac + 5 * 3 * D, B, H, true);
    gph.run(dpre3_t, Tensor(), g_h.contiguous(), g_hout);
    gru_backward(f(g_hout), at_t(HIN), at_t(RESET), at_t(CAND), at_t(UPDATE), at_t(G), f(g_hin),
                 f(g_gates), B, blocks, d);
    ln_backward_rows(at_t(PRE2), f(g_gates), f(w2), f(b2), at_t(M2), at_t(R2), f(dpre2_t),
                     ac + 2 * 3 * D, ac + 3 * 3 * D, B, 3 * D, false);
    Tensor g_prev = g_hin.clone();
    block_product_add(f(dpre2_t), f(RT), f(g_prev), B, blocks, 3 * d, d);
    gi.run(dpre2_t, Tensor(), Tensor(), g_x);
    ln_backward_rows(at_t(PRE1), f(g_x), f(w1), f(b1), at_t(M1), at_t(R1), f(dpre1_t), ac,
                     ac + 3 * D, B, H, true);
    gz.run(dpre1_t, Tensor(), Tensor(), g_zin0);
    Tensor g_zin = g_zin0.clone();  // dz keeps it past the next step's product
    if (resets[t]) {
      const Tensor k = keep[t];
      g_prev = g_prev * k;
      g_zin = g_zin * k;
    }
    dh = g_prev;
    dz = g_zin;
  }
  auto flat = [&](const Tensor& x) { return x.reshape({T * B, x.size(-1)}); };
  const Tensor dWpo = at::mm(flat(DRAW).t(), flat(sv[Y]));
  const Tensor dbpo = flat(DRAW).sum(0);
  const Tensor dWph = at::mm(flat(DPRE3).t(), flat(hs));
  // dR[g] = hin_g^T dpre2_g over all T * B rows (block-major views of the two buffers)
  const Tensor dR = at::bmm(flat(sv[HIN]).view({T * B, blocks, d}).permute({1, 2, 0}),
                            flat(DPRE2).view({T * B, blocks, 3 * d}).transpose(0, 1));
  const Tensor dWi = at::mm(flat(DPRE2).t(), flat(sv[X]));
  const Tensor dbi = bi.numel() ? flat(DPRE2).sum(0) : at::empty({0}, opts);
  // dWz = sum_t dpre1_t^T zin_t: step 0 (the start state's z) as a product, steps >= 1 as
  // row additions at the previous samples' one-hot positions (rows with keep 0: zero)
  const Tensor z0in = resets[0] ? z0 * keep[0] : z0;
  Tensor dWz = at::mm(DPRE1[0].t(), z0in);
  if (T > 1) {
    Tensor g1 = DPRE1.narrow(0, 1, T - 1).reshape({(T - 1) * B, H});
    if (std::any_of(resets.begin() + 1, resets.end(), [](bool r) { return r; }))
      g1 = g1 * keep.narrow(0, 1, T - 1).reshape({(T - 1) * B, 1});
    const Tensor i1 = idx.narrow(0, 0, T - 1).reshape({(T - 1) * B, S});
    dWz.add_(onehot_weight_grad(i1, g1.contiguous(), Z, torch::Tensor()).t());
  }
  const Tensor a32 = acc.to(at::kFloat);
  auto part = [&](int i, int64_t n) { return a32[i].narrow(0, 0, n).clone(); };
  return {DPRE3, DPRE1, dh, dz, dWz, part(0, H), part(1, H), dWi, dbi, dR, part(2, 3 * D),
          part(3, 3 * D), dWph, part(4, H), part(5, H), dWpo, dbpo};
}

}  // namespace s2hwm_posterior
