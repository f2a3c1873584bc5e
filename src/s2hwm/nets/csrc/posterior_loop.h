// The RSSM posterior loop (world_model/rssm.py: observe without context) as one C++ forward and
// one C++ backward: the same ATen ops per step as the Python loop (so the forward is bitwise
// the Python loop's), without the Python and autograd overhead of ~40 small ops per step on B
// rows (~1 ms per step). The backward applies autograd's own derivative ops (silu_backward,
// native_layer_norm_backward, _softmax_backward_data, sigmoid/tanh_backward, lerp's
// derivative) step by step for the inputs' gradients, and computes the five weight
// gradients as one GEMM each over all T * B rows instead of T products with B rows.
// Included by ln_act.cpp (one extension module). See world_model/observe_loop.py.
#pragma once

#include <torch/extension.h>

#include <vector>

namespace s2hwm_posterior {

using torch::Tensor;

// Step tensors saved by the forward, stacked over time: index names in `kSaved`.
enum Saved {
  ZIN, HIN, PRE1, M1, R1, LN1, X, PRE2, M2, R2, G, RESET, CAND, UPDATE, HOUT, PRE3, M3, R3, LN3, Y,
  SOFT, NSAVED
};

// weights: Wz [H, Z], w1, b1 [H], Wi [3D, H], bi [3D] or empty, R [D, 3D], w2, b2 [3D],
// Wph [H, D], w3, b3 [H], Wpo [SK, H], bpo [SK].
// -> {hs [T, B, D], zs [T, B, Z], raws [T, B, SK], saved...}
inline std::vector<Tensor> forward(Tensor e_proj, Tensor a_proj, Tensor keep,
                                   std::vector<bool> resets, Tensor noise, Tensor h0, Tensor z0,
                                   std::vector<Tensor> W, int64_t S, int64_t K, int64_t blocks,
                                   double unimix, double eps) {
  const Tensor &Wz = W[0], &w1 = W[1], &b1 = W[2], &Wi = W[3], &bi = W[4], &R = W[5],
               &w2 = W[6], &b2 = W[7], &Wph = W[8], &w3 = W[9], &b3 = W[10], &Wpo = W[11],
               &bpo = W[12];
  const int64_t T = e_proj.size(0), B = e_proj.size(1), H = e_proj.size(2), D = h0.size(1);
  TORCH_CHECK(static_cast<int64_t>(resets.size()) == T, "resets: one flag per step");
  const Tensor WzT = Wz.t(), WphT = Wph.t();
  const c10::optional<Tensor> bias_i = bi.numel() ? c10::optional<Tensor>(bi) : c10::nullopt;
  const Tensor classes = at::arange(K, h0.options().dtype(at::kLong));
  const Tensor mix = at::scalar_tensor(unimix / K, h0.options());
  std::vector<std::vector<Tensor>> saved(NSAVED);
  std::vector<Tensor> hs, zs, raws;
  Tensor h = h0, z = z0;
  for (int64_t t = 0; t < T; ++t) {
    if (resets[t]) {
      const Tensor k = keep[t];
      h = h * k;
      z = z * k;
    }
    saved[ZIN].push_back(z);
    saved[HIN].push_back(h);
    const Tensor pre1 = at::addmm(a_proj[t], z, WzT);
    auto ln1 = at::native_layer_norm(pre1, {H}, w1, b1, eps);
    const Tensor x = at::silu(std::get<0>(ln1));
    const Tensor pre2 = at::addmm(at::linear(x, Wi, bias_i), h, R);
    auto ln2 = at::native_layer_norm(pre2, {3 * D}, w2, b2, eps);
    const Tensor g = std::get<0>(ln2).view({B, blocks, 3, D / blocks});
    const Tensor reset = at::sigmoid(g.select(2, 0));
    const Tensor cand = at::tanh(reset * g.select(2, 1));
    const Tensor update = at::sigmoid(g.select(2, 2) - 1.0);
    h = at::lerp(h, cand.reshape({B, D}), update.reshape({B, D}));
    const Tensor pre3 = at::addmm(e_proj[t], h, WphT);
    auto ln3 = at::native_layer_norm(pre3, {H}, w3, b3, eps);
    const Tensor y = at::silu(std::get<0>(ln3));
    const Tensor raw = at::linear(y, Wpo, bpo);
    const Tensor soft = at::_softmax(raw.view({B, S, K}), -1, false);
    const Tensor probs = unimix > 0 ? at::add(mix, soft, 1.0 - unimix) : soft;
    const Tensor idx = (probs.cumsum(-1) <= noise[t].unsqueeze(-1)).sum(-1).clamp_(c10::nullopt, K - 1);
    z = (idx.unsqueeze(-1) == classes).to(probs.scalar_type()).view({B, S * K});
    for (auto [i, v] : {std::pair{PRE1, pre1}, {M1, std::get<1>(ln1)}, {R1, std::get<2>(ln1)},
                        {LN1, std::get<0>(ln1)}, {X, x}, {PRE2, pre2}, {M2, std::get<1>(ln2)},
                        {R2, std::get<2>(ln2)}, {G, std::get<0>(ln2)}, {RESET, reset}, {CAND, cand}, {UPDATE, update},
                        {HOUT, h}, {PRE3, pre3}, {M3, std::get<1>(ln3)}, {R3, std::get<2>(ln3)},
                        {LN3, std::get<0>(ln3)}, {Y, y}, {SOFT, soft}})
      saved[i].push_back(v);
    hs.push_back(h);
    zs.push_back(z);
    raws.push_back(raw);
  }
  std::vector<Tensor> out = {at::stack(hs), at::stack(zs), at::stack(raws)};
  for (auto& s : saved) out.push_back(at::stack(s));
  return out;
}

// Gradients of `forward`'s outputs (dhs, dzs, draws: [T, B, ...], zeros where unused) ->
// {d e_proj, d a_proj, d h0, d z0, dWz, dw1, db1, dWi, dbi (or empty), dR, dw2, db2, dWph, dw3,
// db3, dWpo, dbpo}.
inline std::vector<Tensor> backward(Tensor dhs, Tensor dzs, Tensor draws, std::vector<Tensor> sv,
                                    Tensor keep, std::vector<bool> resets, std::vector<Tensor> W,
                                    int64_t S, int64_t K, int64_t blocks, double unimix) {
  const Tensor &Wz = W[0], &w1 = W[1], &b1 = W[2], &Wi = W[3], &bi = W[4], &R = W[5],
               &w2 = W[6], &b2 = W[7], &Wph = W[8], &w3 = W[9], &b3 = W[10], &Wpo = W[11];
  const int64_t T = dhs.size(0), B = dhs.size(1), D = dhs.size(2), H = Wz.size(0);
  const int64_t d = D / blocks;
  const std::array<bool, 3> all = {true, true, true};
  Tensor dh = at::zeros({B, D}, dhs.options()), dz = at::zeros({B, S * K}, dhs.options());
  Tensor dw1 = at::zeros_like(w1), db1 = at::zeros_like(b1), dw2 = at::zeros_like(w2),
         db2 = at::zeros_like(b2), dw3 = at::zeros_like(w3), db3 = at::zeros_like(b3);
  Tensor DRAW = at::empty_like(draws), DPRE3 = at::empty({T, B, H}, dhs.options()),
         DPRE2 = at::empty({T, B, 3 * D}, dhs.options()), DPRE1 = at::empty({T, B, H}, dhs.options());
  for (int64_t t = T - 1; t >= 0; --t) {
    auto at_t = [&](int i) { return sv[i][t]; };
    const Tensor g_h = dhs[t] + dh;
    const Tensor g_z = dzs[t] + dz;
    // z = ST(sample(probs)); probs = unimix / K + (1 - unimix) softmax(raw)
    Tensor g_soft = g_z.view({B, S, K});
    if (unimix > 0) g_soft = g_soft * (1.0 - unimix);
    const Tensor g_raw = draws[t] + at::_softmax_backward_data(g_soft, at_t(SOFT), -1, at::kFloat).view({B, S * K});
    DRAW[t].copy_(g_raw);
    const Tensor g_ln3 = at::silu_backward(at::mm(g_raw, Wpo), at_t(LN3));
    auto l3 = at::native_layer_norm_backward(g_ln3, at_t(PRE3), {H}, at_t(M3), at_t(R3), w3, b3, all);
    const Tensor g_pre3 = std::get<0>(l3);
    dw3 += std::get<1>(l3);
    db3 += std::get<2>(l3);
    DPRE3[t].copy_(g_pre3);
    const Tensor g_hout = g_h + at::mm(g_pre3, Wph);
    // h = lerp(hin, cand, update)
    const Tensor hin = at_t(HIN), update = at_t(UPDATE).reshape({B, D}), cand = at_t(CAND).reshape({B, D});
    Tensor g_hin = g_hout * (1.0 - update);  // autograd's lerp derivatives
    const Tensor g_cand = (g_hout * update).view({B, blocks, d});
    const Tensor g_update = (g_hout * (cand - hin)).view({B, blocks, d});
    const Tensor reset = at_t(RESET), pre2 = at_t(PRE2);
    const Tensor g2 = at::sigmoid_backward(g_update, at_t(UPDATE));
    const Tensor g_tmp = at::tanh_backward(g_cand, at_t(CAND));
    // cand = tanh(reset * g_1), reset = sigmoid(g_0) on the gates g = LN(pre2) [B, blocks, 3, d]
    const Tensor g1 = g_tmp * reset;
    const Tensor g0 = at::sigmoid_backward(g_tmp * at_t(G).view({B, blocks, 3, d}).select(2, 1), reset);
    const Tensor g_g = at::stack({g0, g1, g2}, 2).view({B, 3 * D});
    auto l2 = at::native_layer_norm_backward(g_g, pre2, {3 * D}, at_t(M2), at_t(R2), w2, b2, all);
    const Tensor g_pre2 = std::get<0>(l2);
    dw2 += std::get<1>(l2);
    db2 += std::get<2>(l2);
    DPRE2[t].copy_(g_pre2);
    g_hin = g_hin + at::mm(g_pre2, R.t());
    const Tensor g_ln1 = at::silu_backward(at::mm(g_pre2, Wi), at_t(LN1));
    auto l1 = at::native_layer_norm_backward(g_ln1, at_t(PRE1), {H}, at_t(M1), at_t(R1), w1, b1, all);
    const Tensor g_pre1 = std::get<0>(l1);
    dw1 += std::get<1>(l1);
    db1 += std::get<2>(l1);
    DPRE1[t].copy_(g_pre1);
    Tensor g_zin = at::mm(g_pre1, Wz);
    if (resets[t]) {
      const Tensor k = keep[t];
      g_hin = g_hin * k;
      g_zin = g_zin * k;
    }
    dh = g_hin;
    dz = g_zin;
  }
  auto flat = [&](const Tensor& x) { return x.reshape({T * B, x.size(-1)}); };
  const Tensor dWpo = at::mm(flat(DRAW).t(), flat(sv[Y]));
  const Tensor dbpo = flat(DRAW).sum(0);
  const Tensor dWph = at::mm(flat(DPRE3).t(), flat(sv[HOUT]));
  const Tensor dR = at::mm(flat(sv[HIN]).t(), flat(DPRE2));
  const Tensor dWi = at::mm(flat(DPRE2).t(), flat(sv[X]));
  const Tensor dbi = bi.numel() ? flat(DPRE2).sum(0) : at::empty({0}, dhs.options());
  const Tensor dWz = at::mm(flat(DPRE1).t(), flat(sv[ZIN]));
  return {DPRE3, DPRE1, dh, dz, dWz, dw1, db1, dWi, dbi, dR, dw2, db2, dWph, dw3, db3, dWpo, dbpo};
}

}  // namespace s2hwm_posterior
