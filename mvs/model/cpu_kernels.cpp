// Fused CPU kernels of the fast depth sweep (mvs/model/cpu_kernels.py compiles them on first use).
//
// Each replaces a chain of PyTorch ops that makes several passes over the block's (B N P, C, H, W) squared
// feature differences, the most memory-bound tensors of a plane, with one pass; the arithmetic is the
// same, term for term, as the ops it replaces (tests/test_cpu_kernels.py compares them bit for bit).
// All tensors are float32 and contiguous; "NHWC" means channels innermost.
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <cmath>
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

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("warp_sqdiff", &warp_sqdiff, "warp + squared differences (see above)");
  m.def("weighted_cost", &weighted_cost, "negated view-weighted cost maps (see above)");
}
