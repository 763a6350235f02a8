// Fused CPU kernels of the fast depth sweep (mvs/model/cpu_kernels.py compiles them on first use).
//
// Each replaces a chain of PyTorch ops that makes several passes over the block's (B N P, C, H, W) squared
// feature differences, the most memory-bound tensors of a plane, with one pass; the arithmetic is the
// same, term for term, as the ops it replaces (tests/test_cpu_kernels.py compares them bit for bit), except
// lstm_update, whose exp is its own vectorisable one (within a stated tolerance).
// All tensors are float32 and contiguous; "NHWC" means channels innermost.
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>
#include <limits>


// One output pixel of warp_sqdiff: the bilinear sample of the C channels at (x, y) (zero outside), minus the
// reference, squared; CT > 0 fixes the channel count at compile time (vectorised), 0 reads it from C.
template <int CT>
static inline void sample_sqdiff(const float* s, int64_t Hs, int64_t Ws, int64_t C_, float x, float y,
                                 const float* rr, float* o) {
  const int64_t C = CT > 0 ? CT : C_;
  float acc[CT > 0 ? CT : 256];
  // A coordinate that is not finite samples NaN, as grid_sample does; one far outside samples zeros.
  const float start = (std::isfinite(x) && std::isfinite(y)) ? 0.f : std::numeric_limits<float>::quiet_NaN();
  for (int64_t c = 0; c < C; ++c) acc[c] = start;
  if (start == 0.f) {
    const float xw = std::floor(x), yn = std::floor(y);
    const float fw = x - xw, fe = 1.f - fw, fn = y - yn, fs = 1.f - fn;
    const float wts[4] = {fs * fe, fs * fw, fn * fe, fn * fw};  // nw, ne, sw, se (PyTorch's order)
    const int64_t ix = (int64_t)xw, iy = (int64_t)yn;
    for (int k = 0; k < 4; ++k) {
      const int64_t xx = ix + (k & 1), yy = iy + (k >> 1);
      if (xx < 0 || yy < 0 || xx >= Ws || yy >= Hs) continue;
      const float* t = s + (yy * Ws + xx) * C;
      const float wk = wts[k];
#pragma omp simd
      for (int64_t c = 0; c < C; ++c) acc[c] += t[c] * wk;
    }
  }
#pragma omp simd
  for (int64_t c = 0; c < C; ++c) {
    const float d = acc[c] - rr[c];
    o[c] = d * d;
  }
}

// Warping + squared differences: F.grid_sample(src, grid, bilinear, zeros, align_corners=True) of every
// source, minus the reference features, squared, written straight in the (B, N, P, H, W, C) order that is
// the channels-last (B N P, C, H, W) batch of the view-weight network:
//   out[b, n, p, h, w, :] = (bilinear(src[b*N+n], grid[b*N+n, p*H+h, w]) - ref[b, h, w, :])^2
// src: (B N, Hs, Ws, C) NHWC source features; grid: (B N, P H, W, 2) grid_sample coordinates;
// ref: (B, H, W, C) NHWC reference features.
torch::Tensor warp_sqdiff(torch::Tensor src, torch::Tensor grid, torch::Tensor ref, int64_t N, int64_t P) {
  const int64_t BN = src.size(0), Hs = src.size(1), Ws = src.size(2), C = src.size(3);
  const int64_t B = ref.size(0), H = ref.size(1), W = ref.size(2);
  TORCH_CHECK(C <= 256, "warp_sqdiff: at most 256 channels, got ", C);
  auto out = torch::empty({B, N, P, H, W, C}, src.options());
  const float* S = src.data_ptr<float>();
  const float* G = grid.data_ptr<float>();
  const float* R = ref.data_ptr<float>();
  float* O = out.data_ptr<float>();
  // grid_sample's unnormalisation with align_corners=True, as its CPU kernel computes it
  const float sx = (float(Ws) - 1.f) / 2.f, sy = (float(Hs) - 1.f) / 2.f;
  at::parallel_for(0, BN * P * H, 1, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t bn = row / (P * H), q = row % (P * H), h = q % H, b = bn / N;
      const float* g = G + (bn * P * H + q) * W * 2;
      const float* s = S + bn * Hs * Ws * C;
      const float* r = R + (b * H + h) * W * C;
      float* o = O + row * W * C;
      for (int64_t w = 0; w < W; ++w) {
        const float x = (g[2 * w] + 1.f) * sx, y = (g[2 * w + 1] + 1.f) * sy;
        if (C == 32)
          sample_sqdiff<32>(s, Hs, Ws, C, x, y, r + w * C, o + w * C);
        else
          sample_sqdiff<0>(s, Hs, Ws, C, x, y, r + w * C, o + w * C);
      }
    }
  });
  return out;
}

// The negated view-weighted cost maps of a block, -C(d) (paper eq. 2):
//   out[b, p, h, w, :] = -(sum_n sq[b, n, p, h, w, :] * (1 + weight[b, n, p, h, w])) / N
// sq: (B, N, P, H, W, C) from warp_sqdiff; weight: (B, N, P, H, W) view weights. out: (B, P, H, W, C), the
// channels-last (B P, C, H, W) input of the first cell.
torch::Tensor weighted_cost(torch::Tensor sq, torch::Tensor weight) {
  const int64_t B = sq.size(0), N = sq.size(1), P = sq.size(2), H = sq.size(3), W = sq.size(4), C = sq.size(5);
  auto out = torch::empty({B, P, H, W, C}, sq.options());
  const float* S = sq.data_ptr<float>();
  const float* Wt = weight.data_ptr<float>();
  float* O = out.data_ptr<float>();
  const int64_t plane = P * H * W;
  at::parallel_for(0, B * P * H, 1, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / (P * H), q = row % (P * H);
      for (int64_t w = 0; w < W; ++w) {
        float* o = O + (row * W + w) * C;
        for (int64_t n = 0; n < N; ++n) {
          const int64_t pix = (b * N + n) * plane + q * W + w;
          const float f = 1.f + Wt[pix];
          const float* s = S + pix * C;
          if (n == 0) {
            #pragma omp simd
            for (int64_t c = 0; c < C; ++c) o[c] = s[c] * f;
          } else {
            #pragma omp simd
            for (int64_t c = 0; c < C; ++c) o[c] += s[c] * f;
          }
        }
        #pragma omp simd
        for (int64_t c = 0; c < C; ++c) o[c] = -(o[c] / float(N));
      }
    }
  });
  return out;
}

// exp(x) for float32, written so that the compiler vectorises a loop of it (the C library's expf is a call
// per element): Cody-Waite range reduction x = n ln2 + r, |r| <= ln2 / 2, Cephes' degree-7 polynomial for
// e^r, and 2^n built in the exponent bits. Relative error about 2 ulp on [-87, 88]; clamped outside (e^x
// under float32's smallest normal reads as it, over its largest as about 2^128 / 1.4: sigmoid and tanh below
// saturate to exactly 0 / 1 / -1 there, as PyTorch's do). NaN in gives NaN out.
__attribute__((always_inline)) static inline float exp_vec(float x) {
  float xc = x > -87.33f ? x : -87.33f;  // selects, not fmin/fmax: they vectorise (-fno-trapping-math)
  xc = xc < 88.37f ? xc : 88.37f;
  const float n = std::floor(xc * 1.44269504088896341f + 0.5f);
  float r = xc - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const int32_t bits = ((int32_t)n + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return x != x ? x : p * scale;
}

__attribute__((always_inline)) static inline float sigmoid_vec(float x) { return 1.f / (1.f + exp_vec(-x)); }

// tanh(x) = 1 - 2 / (e^(2x) + 1): absolute error about 2e-7 (relative error grows only where |tanh| < 1e-6).
__attribute__((always_inline)) static inline float tanh_vec(float x) { return 1.f - 2.f / (exp_vec(2.f * x) + 1.f); }

// The pixels of lstm_update; FRESH: no state yet (c = i g), EXTRA: add e to c. Templated so that the inner
// loop has no branch and vectorises.
template <bool FRESH, bool EXTRA>
static void lstm_rows(const float* G, float* Cs, float* Hs, const float* E, int64_t pixels, int64_t hd) {
  at::parallel_for(0, pixels, 256, [&](int64_t begin, int64_t end) {
    for (int64_t px = begin; px < end; ++px) {
      const float* __restrict g = G + px * 4 * hd;
      float* __restrict cc = Cs + px * hd;
      float* __restrict hh = Hs + px * hd;
      const float* __restrict e = EXTRA ? E + px * hd : nullptr;
      #pragma omp simd
      for (int64_t k = 0; k < hd; ++k) {
        const float i = sigmoid_vec(g[k]), f = sigmoid_vec(g[hd + k]), o = sigmoid_vec(g[2 * hd + k]);
        const float gg = tanh_vec(g[3 * hd + k]);
        float cn = FRESH ? i * gg : f * cc[k] + i * gg;
        if (EXTRA) cn += e[k];
        cc[k] = cn;
        hh[k] = o * tanh_vec(cn);
      }
    }
  });
}

// The ConvLSTM update of one cell for one plane, in one pass over the gates (instead of seven over
// channel slices of a channels-last tensor):
//   i, f, o = sigmoid(gates[..., 0:hd]), sigmoid(gates[..., hd:2hd]), sigmoid(gates[..., 2hd:3hd])
//   g = tanh(gates[..., 3hd:4hd]);  c = f * c + i * g (c = i * g when there is no state yet) [+ extra]
//   h = o * tanh(c)
// gates: (B, H, W, 4 hd) NHWC pre-activations; c: (B, H, W, hd), updated in place (an empty tensor for the
// first plane: a new c is returned); extra: (B, H, W, hd) added to c (the non-local term) or empty.
// Returns (h, c), both (B, H, W, hd). Not bit-identical to PyTorch's Sleef functions: within the error of
// exp_vec above (tests/test_cpu_kernels.py states the tolerance).
std::vector<torch::Tensor> lstm_update(torch::Tensor gates, torch::Tensor c, torch::Tensor extra) {
  const int64_t pixels = gates.size(0) * gates.size(1) * gates.size(2), hd = gates.size(3) / 4;
  TORCH_CHECK(gates.size(3) == 4 * hd, "lstm_update: gate channels must be 4 hd, got ", gates.size(3));
  const bool fresh = c.numel() == 0, has_extra = extra.numel() > 0;
  auto h = torch::empty({gates.size(0), gates.size(1), gates.size(2), hd}, gates.options());
  if (fresh) c = torch::empty_like(h);
  const float* G = gates.data_ptr<float>();
  const float* E = has_extra ? extra.data_ptr<float>() : nullptr;
  float* Cs = c.data_ptr<float>();
  float* Hs = h.data_ptr<float>();
  if (fresh)
    lstm_rows<true, false>(G, Cs, Hs, E, pixels, hd);
  else if (has_extra)
    lstm_rows<false, true>(G, Cs, Hs, E, pixels, hd);
  else
    lstm_rows<false, false>(G, Cs, Hs, E, pixels, hd);
  return {h, c};
}

// GroupNorm statistics -> the per-channel (scale, shift) that normalise and apply the affine map, as
// group_norm_nhwc of mvs/model/fast_sweep.py computes them: sums in double, biased variance clamped at 0.
static void gn_affine(const double* s1, const double* s2, int64_t count, int64_t C, int64_t G, double eps,
                      const float* gamma, const float* beta, float* scale, float* shift) {
  const int64_t per = C / G;
  for (int64_t g = 0; g < G; ++g) {
    double a = 0, b = 0;
    for (int64_t k = 0; k < per; ++k) a += s1[g * per + k], b += s2[g * per + k];
    const double n = double(count * per), mean = a / n, var = std::max(b / n - mean * mean, 0.0);
    const double rstd = 1.0 / std::sqrt(var + eps);
    for (int64_t k = 0; k < per; ++k) {
      const int64_t c = g * per + k;
      scale[c] = float(rstd * double(gamma[c]));
      shift[c] = float(-mean * rstd * double(gamma[c]) + double(beta[c]));
    }
  }
}

// The view-weight network after its first convolution (mvs/model/cost.py, ViewWeightNet), per image:
//   a = relu(GN0(x));  b = relu(GN1(W1 a));  z = relu(a + GN2(W2 b));  out = sigmoid(w_out . z + b_out)
// x: (M, H, W, C) NHWC output of conv_in; w1, w2: (C, C) 1x1 weights; w_out: (C,); gn: (3, 2, C) gamma and
// beta of the three GroupNorms (G groups, eps). Returns (M, H, W). The GroupNorms need whole-image
// statistics, so each image takes four passes over its C channels (the later ones recompute the earlier
// stages instead of storing them): a few bytes a pixel instead of the dozen full tensors of the ops.
// normed = relu(in * scale + shift) (a GroupNorm's affine map, then ReLU); out = Wm normed (a 1x1 conv,
// Wm: (C, C) row-major). out may alias in.
template <int C>
__attribute__((always_inline)) static inline void norm_relu_matvec(const float* in, const float* scale,
                                                                   const float* shift, const float* Wm,
                                                                   float* normed, float* out) {
  for (int c = 0; c < C; ++c) normed[c] = std::max(in[c] * scale[c] + shift[c], 0.f);
  for (int o = 0; o < C; ++o) {
    float t = 0.f;
    for (int c = 0; c < C; ++c) t += Wm[o * C + c] * normed[c];
    out[o] = t;
  }
}

template <int C>
static void view_weight_image(const float* xm, int64_t HW, const float* W1, const float* W2, const float* WO,
                              float bo, const float* GN, int64_t G, double eps, float* om) {
  constexpr int64_t CHUNK = 512;  // pixels summed in float before the double accumulators
  float sc[3][C], sh[3][C];
  for (int stage = 0; stage < 4; ++stage) {
    double s1[C], s2[C];
    for (int c = 0; c < C; ++c) s1[c] = s2[c] = 0.0;
    for (int64_t p0 = 0; p0 < HW; p0 += CHUNK) {
      const int64_t p1 = std::min(HW, p0 + CHUNK);
      float t1[C], t2[C];
      for (int c = 0; c < C; ++c) t1[c] = t2[c] = 0.f;
      #pragma omp simd reduction(+ : t1[:C], t2[:C])
      for (int64_t p = p0; p < p1; ++p) {
        float a[C], y[C], v[C];
        for (int c = 0; c < C; ++c) v[c] = xm[p * C + c];
        if (stage >= 1) norm_relu_matvec<C>(v, sc[0], sh[0], W1, a, v);  // a = relu(GN0(x)), v = W1 a
        if (stage >= 2) norm_relu_matvec<C>(v, sc[1], sh[1], W2, y, v);  // b = relu(GN1(W1 a)), v = W2 b
        if (stage == 3) {
          float t = bo;
          for (int c = 0; c < C; ++c) t += WO[c] * std::max(a[c] + (v[c] * sc[2][c] + sh[2][c]), 0.f);
          om[p] = sigmoid_vec(t);
        } else {
          for (int c = 0; c < C; ++c) t1[c] += v[c], t2[c] += v[c] * v[c];
        }
      }
      for (int c = 0; c < C; ++c) s1[c] += t1[c], s2[c] += t2[c];
    }
    if (stage < 3) gn_affine(s1, s2, HW, C, G, eps, GN + stage * 2 * C, GN + stage * 2 * C + C, sc[stage], sh[stage]);
  }
}

torch::Tensor view_weight_tail(torch::Tensor x, torch::Tensor w1, torch::Tensor w2, torch::Tensor w_out,
                               double b_out, torch::Tensor gn, int64_t G, double eps) {
  const int64_t M = x.size(0), HW = x.size(1) * x.size(2), C = x.size(3);
  TORCH_CHECK((C == 4 || C == 8) && C % G == 0, "view_weight_tail: 4 or 8 channels in G groups, got ", C, ", ", G);
  auto out = torch::empty({M, x.size(1), x.size(2)}, x.options());
  const float* X = x.data_ptr<float>();
  const float* W1 = w1.data_ptr<float>();
  const float* W2 = w2.data_ptr<float>();
  const float* WO = w_out.data_ptr<float>();
  const float* GN = gn.data_ptr<float>();
  float* O = out.data_ptr<float>();
  const float bo = float(b_out);
  at::parallel_for(0, M, 1, [&](int64_t begin, int64_t end) {
    for (int64_t m = begin; m < end; ++m) {
      if (C == 4)
        view_weight_image<4>(X + m * HW * C, HW, W1, W2, WO, bo, GN, G, eps, O + m * HW);
      else
        view_weight_image<8>(X + m * HW * C, HW, W1, W2, WO, bo, GN, G, eps, O + m * HW);
    }
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("warp_sqdiff", &warp_sqdiff, "warp + squared differences (see above)");
  m.def("weighted_cost", &weighted_cost, "negated view-weighted cost maps (see above)");
  m.def("lstm_update", &lstm_update, "ConvLSTM pointwise update (see above)");
  m.def("view_weight_tail", &view_weight_tail, "view-weight network after conv_in (see above)");
}
