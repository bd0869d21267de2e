// Fused SSIM (Gaussian window, separable, zero padding) forward and analytic backward on the CPU.
//
// For images x (rendered) and y (target), per channel and pixel, with G the normalised 1D Gaussian window applied
// along rows then columns (zero padding, symmetric, hence self-adjoint):
//   mu1 = G*x, mu2 = G*y, e11 = G*(x x), e22 = G*(y y), e12 = G*(x y)
//   A1 = 2 mu1 mu2 + C1, A2 = 2 (e12 - mu1 mu2) + C2, B1 = mu1^2 + mu2^2 + C1, B2 = e11 - mu1^2 + e22 - mu2^2 + C2
//   S = A1 A2 / (B1 B2), L = mean(S)
// dL/dx = G*a + 2 x (G*b) + y (G*c) with a = dS/dmu1 / n, b = dS/de11 / n, c = dS/de12 / n (y is not differentiated).
#pragma once

#include <torch/extension.h>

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

// out = G_rows * G_cols * in for one [H, W] plane; tmp has H*W floats.
inline void blur(const float* in, float* out, float* tmp, int H, int W, const std::vector<float>& g) {
  const int k = static_cast<int>(g.size()), r = k / 2;
  for (int y = 0; y < H; ++y) {
    const float* row = in + static_cast<size_t>(y) * W;
    float* trow = tmp + static_cast<size_t>(y) * W;
    for (int x = 0; x < W; ++x) {
      float acc = 0.f;
      const int j0 = std::max(0, r - x), j1 = std::min(k, W + r - x);
      for (int j = j0; j < j1; ++j) acc += g[j] * row[x + j - r];
      trow[x] = acc;
    }
  }
  for (int y = 0; y < H; ++y) {
    float* orow = out + static_cast<size_t>(y) * W;
    for (int x = 0; x < W; ++x) orow[x] = 0.f;
    const int j0 = std::max(0, r - y), j1 = std::min(k, H + r - y);
    for (int j = j0; j < j1; ++j) {
      const float w = g[j];
      const float* trow = tmp + static_cast<size_t>(y + j - r) * W;
      for (int x = 0; x < W; ++x) orow[x] += w * trow[x];  // vectorises over x
    }
  }
}

// Planes [C, H, W] from an [H, W, C] image.
inline std::vector<float> to_planes(const float* img, int H, int W, int C) {
  std::vector<float> p(static_cast<size_t>(C) * H * W);
  for (int i = 0; i < H * W; ++i)
    for (int c = 0; c < C; ++c) p[static_cast<size_t>(c) * H * W + i] = img[static_cast<size_t>(i) * C + c];
  return p;
}

// Returns (ssim_mean [1] float64, grad [H, W, C] float32 of the mean w.r.t. img when want_grad).
inline std::vector<torch::Tensor> ssim_fwd_bwd(torch::Tensor img, torch::Tensor gt, int64_t window, double sigma,
                                               bool want_grad, double grad_scale) {
  TORCH_CHECK(img.dim() == 3 && img.sizes() == gt.sizes(), "ssim: img and gt must be [H, W, C] of equal size");
  img = img.contiguous().to(torch::kFloat32);
  gt = gt.contiguous().to(torch::kFloat32);
  const int H = static_cast<int>(img.size(0)), W = static_cast<int>(img.size(1)), C = static_cast<int>(img.size(2));
  const size_t P = static_cast<size_t>(H) * W;
  const auto g = gauss_window(static_cast<int>(window), sigma);
  const auto X = to_planes(img.data_ptr<float>(), H, W, C);
  const auto Y = to_planes(gt.data_ptr<float>(), H, W, C);
  const double n = static_cast<double>(P) * C;
  std::vector<double> sums(C, 0.0);
  std::vector<float> grad_planes(want_grad ? static_cast<size_t>(C) * P : 0);

#pragma omp parallel for schedule(static)
  for (int c = 0; c < C; ++c) {
    const float* x = X.data() + c * P;
    const float* y = Y.data() + c * P;
    std::vector<float> tmp(P), prod(P), mu1(P), mu2(P), e11(P), e22(P), e12(P);
    blur(x, mu1.data(), tmp.data(), H, W, g);
    blur(y, mu2.data(), tmp.data(), H, W, g);
    for (size_t i = 0; i < P; ++i) prod[i] = x[i] * x[i];
    blur(prod.data(), e11.data(), tmp.data(), H, W, g);
    for (size_t i = 0; i < P; ++i) prod[i] = y[i] * y[i];
    blur(prod.data(), e22.data(), tmp.data(), H, W, g);
    for (size_t i = 0; i < P; ++i) prod[i] = x[i] * y[i];
    blur(prod.data(), e12.data(), tmp.data(), H, W, g);
    double s = 0;
    // reuse e22 / prod / tmp for the partials a, b, c
    std::vector<float> a(want_grad ? P : 0), b(want_grad ? P : 0), cc(want_grad ? P : 0);
    for (size_t i = 0; i < P; ++i) {
      const double m1 = mu1[i], m2 = mu2[i];
      const double A1 = 2 * m1 * m2 + kC1, A2 = 2 * (e12[i] - m1 * m2) + kC2;
      const double B1 = m1 * m1 + m2 * m2 + kC1, B2 = (e11[i] - m1 * m1) + (e22[i] - m2 * m2) + kC2;
      const double D = B1 * B2;
      const double S = A1 * A2 / D;
      s += S;
      if (want_grad) {
        const double sc = grad_scale / n;
        a[i] = static_cast<float>(sc * (2 * m2 * (A2 - A1) / D - 2 * m1 * S * (B2 - B1) / D));
        b[i] = static_cast<float>(sc * (-S / B2));
        cc[i] = static_cast<float>(sc * (2 * A1 / D));
      }
    }
    sums[c] = s;
    if (want_grad) {
      blur(a.data(), mu1.data(), tmp.data(), H, W, g);   // G*a
      blur(b.data(), e11.data(), tmp.data(), H, W, g);   // G*b
      blur(cc.data(), e12.data(), tmp.data(), H, W, g);  // G*c
      float* gp = grad_planes.data() + c * P;
      for (size_t i = 0; i < P; ++i) gp[i] = mu1[i] + 2 * x[i] * e11[i] + y[i] * e12[i];
    }
  }
  double total = 0;
  for (double v : sums) total += v;
  auto mean = torch::full({1}, total / n, torch::dtype(torch::kFloat64));
  if (!want_grad) return {mean};
  auto grad = torch::empty({H, W, C}, torch::dtype(torch::kFloat32));
  float* gd = grad.data_ptr<float>();
  for (size_t i = 0; i < P; ++i)
    for (int c = 0; c < C; ++c) gd[i * C + c] = grad_planes[static_cast<size_t>(c) * P + i];
  return {mean, grad};
}

}  // namespace ogsf_ssim
