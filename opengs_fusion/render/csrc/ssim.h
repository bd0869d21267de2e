// Fused SSIM (Gaussian window, separable, zero padding) and the fused GS-ICP mapping loss on the CPU, forward and
// analytic backward.
//
// For images x (rendered) and y (target), per channel and pixel, with G the normalised 1D Gaussian window applied
// along rows then columns (zero padding, symmetric, hence self-adjoint):
//   mu1 = G*x, mu2 = G*y, e11 = G*(x x), e22 = G*(y y), e12 = G*(x y)
//   A1 = 2 mu1 mu2 + C1, A2 = 2 (e12 - mu1 mu2) + C2, B1 = mu1^2 + mu2^2 + C1, B2 = e11 - mu1^2 + e22 - mu2^2 + C2
//   S = A1 A2 / (B1 B2), L = mean(S)
// dL/dx = G*a + 2 x (G*b) + y (G*c) with a = dS/dmu1 / n, b = dS/de11 / n, c = dS/de12 / n (y is not differentiated).
//
// Work layout (cache-friendly streaming): per (channel, band of rows) job, the five products are blurred along each
// row into a ring of `window` rows, the column pass produces one row of statistics at a time, and the row's SSIM
// and partials a, b, c follow at once; the partials are stored already blurred along rows, so the backward pass is
// a column pass plus the combination. Inner loops run over contiguous pixels and vectorise; the working set of a job
// is a few rows, not whole planes (the whole-plane version was memory-bound at 320x240).
#pragma once

#include <torch/extension.h>

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace ogsf_ssim {

constexpr double kC1 = 0.01 * 0.01;
constexpr double kC2 = 0.03 * 0.03;

inline std::vector<float> gauss_window(int size, double sigma) {
  std::vector<float> g(size);
  double sum = 0;
  for (int i = 0; i < size; ++i) {
    const double x = i - (size - 1) / 2.0;
    g[i] = static_cast<float>(std::exp(-(x * x) / (2 * sigma * sigma)));
    sum += g[i];
  }
  for (auto& v : g) v = static_cast<float>(v / sum);
  return g;
}

// out[x] = sum_j g[j] pad[x + j], x in [0, W): the row pass over a zero-padded row (pad has W + k - 1 values).
inline void row_pass(const float* __restrict pad, float* __restrict out, int W, const float* g, int k) {
  for (int x = 0; x < W; ++x) out[x] = g[0] * pad[x];
  for (int j = 1; j < k; ++j) {
    const float w = g[j];
    const float* __restrict p = pad + j;
    for (int x = 0; x < W; ++x) out[x] += w * p[x];
  }
}

// Image access: channel c of an [H, W, C] image, optionally multiplied by a [H, W] mask (1 = keep).
struct Plane {
  const float* img;
  const float* mask;  // may be null
  int W, C, c;
  inline float at(int y, int x) const {
    const size_t i = static_cast<size_t>(y) * W + x;
    const float v = img[i * C + c];
    return mask ? v * mask[i] : v;
  }
};

struct SsimResult {
  double sum = 0;  // sum of S over all pixels and channels
};

// Forward over all channels; when hb != null, also writes the row-blurred partials (a, b, c) of channel c to
// hb[(3 c + 0..2) * H * W] (scaled by `scale`).
inline double ssim_forward(const Plane* xs, const Plane* ys, int C, int H, int W, const std::vector<float>& g,
                           double scale, float* hb) {
  const int k = static_cast<int>(g.size()), r = k / 2;
  const size_t P = static_cast<size_t>(H) * W;
  const int nth = std::max(1, omp_get_max_threads());
  const int bands = std::max(1, std::min(H, nth));
  const int jobs = C * bands;
  std::vector<double> sums(jobs, 0.0);
#pragma omp parallel for schedule(dynamic, 1)
  for (int job = 0; job < jobs; ++job) {
    const int c = job / bands, b = job % bands;
    const int y0 = static_cast<int>(static_cast<int64_t>(H) * b / bands);
    const int y1 = static_cast<int>(static_cast<int64_t>(H) * (b + 1) / bands);
    const Plane& X = xs[c];
    const Plane& Y = ys[c];
    // ring[s][slot][W]: row-blurred statistic s of image row (slot ring index)
    std::vector<float> ring(static_cast<size_t>(5) * k * W), pad(static_cast<size_t>(5) * (W + k - 1), 0.f);
    std::vector<float> st(static_cast<size_t>(5) * W), pa(W), pb(W), pc(W), pads(static_cast<size_t>(3) * (W + k - 1), 0.f);
    std::vector<int> slot_row(k, -1);
    auto row_stats = [&](int iy) {
      const int slot = iy % k;
      if (slot_row[slot] == iy) return;
      slot_row[slot] = iy;
      float* p0 = pad.data();
      const int L = W + k - 1;
      for (int x = 0; x < W; ++x) {
        const float xv = X.at(iy, x), yv = Y.at(iy, x);
        p0[r + x] = xv;
        p0[L + r + x] = yv;
        p0[2 * L + r + x] = xv * xv;
        p0[3 * L + r + x] = yv * yv;
        p0[4 * L + r + x] = xv * yv;
      }
      for (int s = 0; s < 5; ++s)
        row_pass(p0 + s * L, ring.data() + (static_cast<size_t>(s) * k + slot) * W, W, g.data(), k);
    };
    double s_sum = 0;
    for (int y = y0; y < y1; ++y) {
      const int j0 = std::max(0, r - y), j1 = std::min(k, H + r - y);
      for (int j = j0; j < j1; ++j) row_stats(y + j - r);
      for (int s = 0; s < 5; ++s) {
        float* __restrict o = st.data() + static_cast<size_t>(s) * W;
        for (int x = 0; x < W; ++x) o[x] = 0.f;
        for (int j = j0; j < j1; ++j) {
          const float w = g[j];
          const float* __restrict src = ring.data() + (static_cast<size_t>(s) * k + (y + j - r) % k) * W;
          for (int x = 0; x < W; ++x) o[x] += w * src[x];
        }
      }
      const float* mu1 = st.data();
      const float* mu2 = mu1 + W;
      const float* e11 = mu1 + 2 * W;
      const float* e22 = mu1 + 3 * W;
      const float* e12 = mu1 + 4 * W;
      for (int x = 0; x < W; ++x) {
        const double m1 = mu1[x], m2 = mu2[x];
        const double A1 = 2 * m1 * m2 + kC1, A2 = 2 * (e12[x] - m1 * m2) + kC2;
        const double B1 = m1 * m1 + m2 * m2 + kC1, B2 = (e11[x] - m1 * m1) + (e22[x] - m2 * m2) + kC2;
        const double D = B1 * B2;
        const double S = A1 * A2 / D;
        s_sum += S;
        if (hb) {
          pa[x] = static_cast<float>(scale * (2 * m2 * (A2 - A1) / D - 2 * m1 * S * (B2 - B1) / D));
          pb[x] = static_cast<float>(scale * (-S / B2));
          pc[x] = static_cast<float>(scale * (2 * A1 / D));
        }
      }
      if (hb) {
        const int L = W + k - 1;
        std::copy(pa.begin(), pa.end(), pads.begin() + r);
        std::copy(pb.begin(), pb.end(), pads.begin() + L + r);
        std::copy(pc.begin(), pc.end(), pads.begin() + 2 * L + r);
        for (int s = 0; s < 3; ++s)
          row_pass(pads.data() + s * L, hb + (static_cast<size_t>(3 * c + s)) * P + static_cast<size_t>(y) * W, W,
                   g.data(), k);
      }
    }
    sums[job] = s_sum;
  }
  double total = 0;
  for (double v : sums) total += v;
  return total;
}

// Backward: grad[y, x, c] = (G_col * hb_a) + 2 x (G_col * hb_b) + y (G_col * hb_c), times mask when set.
// out_scale multiplies the result; accumulate adds into grad instead of overwriting.
inline void ssim_backward(const Plane* xs, const Plane* ys, int C, int H, int W, const std::vector<float>& g,
                          const float* hb, float* grad, float out_scale, bool accumulate) {
  const int k = static_cast<int>(g.size()), r = k / 2;
  const size_t P = static_cast<size_t>(H) * W;
  const int nth = std::max(1, omp_get_max_threads());
  const int bands = std::max(1, std::min(H, nth));
  const int jobs = C * bands;
#pragma omp parallel for schedule(dynamic, 1)
  for (int job = 0; job < jobs; ++job) {
    const int c = job / bands, b = job % bands;
    const int y0 = static_cast<int>(static_cast<int64_t>(H) * b / bands);
    const int y1 = static_cast<int>(static_cast<int64_t>(H) * (b + 1) / bands);
    std::vector<float> gs(static_cast<size_t>(3) * W);
    for (int y = y0; y < y1; ++y) {
      const int j0 = std::max(0, r - y), j1 = std::min(k, H + r - y);
      for (int s = 0; s < 3; ++s) {
        float* __restrict o = gs.data() + static_cast<size_t>(s) * W;
        for (int x = 0; x < W; ++x) o[x] = 0.f;
        for (int j = j0; j < j1; ++j) {
          const float w = g[j];
          const float* __restrict src = hb + static_cast<size_t>(3 * c + s) * P + static_cast<size_t>(y + j - r) * W;
          for (int x = 0; x < W; ++x) o[x] += w * src[x];
        }
      }
      const Plane& X = xs[c];
      const Plane& Y = ys[c];
      for (int x = 0; x < W; ++x) {
        const size_t i = static_cast<size_t>(y) * W + x;
        float v = gs[x] + 2 * X.at(y, x) * gs[W + x] + Y.at(y, x) * gs[2 * W + x];
        if (X.mask) v *= X.mask[i];
        v *= out_scale;
        float& dst = grad[i * C + c];
        dst = accumulate ? dst + v : v;
      }
    }
  }
}

// Returns (ssim_mean [1] float64, grad [H, W, C] float32 of grad_scale * mean w.r.t. img when want_grad).
inline std::vector<torch::Tensor> ssim_fwd_bwd(torch::Tensor img, torch::Tensor gt, int64_t window, double sigma,
                                               bool want_grad, double grad_scale) {
  TORCH_CHECK(img.dim() == 3 && img.sizes() == gt.sizes(), "ssim: img and gt must be [H, W, C] of equal size");
  img = img.contiguous().to(torch::kFloat32);
  gt = gt.contiguous().to(torch::kFloat32);
  const int H = static_cast<int>(img.size(0)), W = static_cast<int>(img.size(1)), C = static_cast<int>(img.size(2));
  const size_t P = static_cast<size_t>(H) * W;
  const auto g = gauss_window(static_cast<int>(window), sigma);
  std::vector<Plane> xs, ys;
  for (int c = 0; c < C; ++c) {
    xs.push_back({img.data_ptr<float>(), nullptr, W, C, c});
    ys.push_back({gt.data_ptr<float>(), nullptr, W, C, c});
  }
  const double n = static_cast<double>(P) * C;
  std::vector<float> hb(want_grad ? static_cast<size_t>(3 * C) * P : 0);
  const double total = ssim_forward(xs.data(), ys.data(), C, H, W, g, grad_scale / n, want_grad ? hb.data() : nullptr);
  auto mean = torch::full({1}, total / n, torch::dtype(torch::kFloat64));
  if (!want_grad) return {mean};
  auto grad = torch::empty({H, W, C}, torch::dtype(torch::kFloat32));
  ssim_backward(xs.data(), ys.data(), C, H, W, g, hb.data(), grad.data_ptr<float>(), 1.f, false);
  return {mean, grad};
}

// GS-ICP mapping loss, fused:
//   L = w_l1 sum_valid mean_c |c - c*| / n + w_ssim (1 - SSIM(c m, c* m)) + w_depth sum_valid |d - d*| / div / n,
// valid = m = (d* > 0), n = max(1, #valid). color, gt_color: [H, W, 3] float32; depth, gt_depth: [H, W] float32.
// Returns {loss [1] float64, l1, ssim, depth terms [3] float64, d_color [H, W, 3], d_depth [H, W]} (gradients of L).
inline std::vector<torch::Tensor> mapping_loss_fwd_bwd(torch::Tensor color, torch::Tensor depth, torch::Tensor gt_color,
                                                       torch::Tensor gt_depth, double w_l1, double w_ssim,
                                                       double w_depth, double depth_div, int64_t window, double sigma) {
  TORCH_CHECK(color.dim() == 3 && color.sizes() == gt_color.sizes(), "mapping_loss: colour shapes differ");
  TORCH_CHECK(depth.dim() == 2 && depth.sizes() == gt_depth.sizes(), "mapping_loss: depth shapes differ");
  TORCH_CHECK(color.size(0) == depth.size(0) && color.size(1) == depth.size(1), "mapping_loss: colour/depth size");
  color = color.contiguous().to(torch::kFloat32);
  gt_color = gt_color.contiguous().to(torch::kFloat32);
  depth = depth.contiguous().to(torch::kFloat32);
  gt_depth = gt_depth.contiguous().to(torch::kFloat32);
  const int H = static_cast<int>(color.size(0)), W = static_cast<int>(color.size(1)), C = static_cast<int>(color.size(2));
  const int64_t P = static_cast<int64_t>(H) * W;
  const float* cp = color.data_ptr<float>();
  const float* gp = gt_color.data_ptr<float>();
  const float* dp = depth.data_ptr<float>();
  const float* gdp = gt_depth.data_ptr<float>();
  std::vector<float> mask(P);
  int64_t nvalid = 0;
  for (int64_t i = 0; i < P; ++i) {
    mask[i] = gdp[i] > 0 ? 1.f : 0.f;
    nvalid += gdp[i] > 0;
  }
  const double n = std::max<double>(1.0, static_cast<double>(nvalid));
  auto d_color = torch::empty({H, W, C}, torch::dtype(torch::kFloat32));
  auto d_depth = torch::empty({H, W}, torch::dtype(torch::kFloat32));
  float* dcp = d_color.data_ptr<float>();
  float* ddp = d_depth.data_ptr<float>();
  const float kc = static_cast<float>(w_l1 / (C * n)), kd = static_cast<float>(w_depth / (depth_div * n));
  double l1 = 0, dl = 0;
#pragma omp parallel for schedule(static) reduction(+ : l1, dl)
  for (int64_t i = 0; i < P; ++i) {
    const float m = mask[i];
    double rowl1 = 0;
    for (int c = 0; c < C; ++c) {
      const float e = cp[i * C + c] - gp[i * C + c];
      rowl1 += std::fabs(e);
      dcp[i * C + c] = m * kc * static_cast<float>((e > 0) - (e < 0));
    }
    l1 += m * rowl1 / C;
    const float e = dp[i] - gdp[i];
    dl += m * std::fabs(e);
    ddp[i] = m * kd * static_cast<float>((e > 0) - (e < 0));
  }
  l1 /= n;
  dl /= depth_div * n;
  const auto g = gauss_window(static_cast<int>(window), sigma);
  std::vector<Plane> xs, ys;
  for (int c = 0; c < C; ++c) {
    xs.push_back({cp, mask.data(), W, C, c});
    ys.push_back({gp, mask.data(), W, C, c});
  }
  const double np = static_cast<double>(P) * C;
  std::vector<float> hb(static_cast<size_t>(3 * C) * P);
  const double s = ssim_forward(xs.data(), ys.data(), C, H, W, g, 1.0 / np, hb.data()) / np;
  ssim_backward(xs.data(), ys.data(), C, H, W, g, hb.data(), dcp, static_cast<float>(-w_ssim), true);
  const double loss = w_l1 * l1 + w_ssim * (1.0 - s) + w_depth * dl;
  auto terms = torch::tensor({l1, s, dl}, torch::dtype(torch::kFloat64));
  return {torch::full({1}, loss, torch::dtype(torch::kFloat64)), terms, d_color, d_depth};
}

}  // namespace ogsf_ssim
