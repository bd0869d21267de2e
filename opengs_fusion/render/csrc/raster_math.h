// Small branch-free helpers shared by the forward and backward rasteriser kernels.
//
// Both kernels must take bit-identical per-pixel decisions (extent test, alpha threshold, clamp), so the alpha
// evaluation lives here once and is compiled with -ffp-contract=off.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>
#include <xmmintrin.h>

namespace ogsf {

// exp(x) for x <= 0 (Cephes expf polynomial, ~1 ulp), written without branches so loops over pixels vectorise.
// x is clamped at -60 so that opacity * exp(x) never becomes denormal (slow); any alpha there is far below
// min_alpha, so the clamp does not change the rasteriser's result.
static inline float exp_neg(float x) {
  x = x < -60.0f ? -60.0f : x;
  const float n = std::floor(x * 1.44269504088896341f + 0.5f);
  float r = x - n * 0.693359375f;
  r = r - n * (-2.12194440e-4f);
  const float r2 = r * r;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  const float y = p * r2 + r + 1.0f;
  const int32_t e = (static_cast<int32_t>(n) + 127) << 23;
  float s;
  std::memcpy(&s, &e, sizeof(float));
  return y * s;
}

// Gaussian power 0.5 * d^T Q d with conic Q = [[A, B], [B, C]] and d = (dx, dy).
static inline float power_of(float A, float B, float C, float dx, float dy) {
  return 0.5f * (A * dx * dx + C * dy * dy) + B * dx * dy;
}

// Sets flush-to-zero / denormals-are-zero for the calling thread and restores the previous mode on scope exit.
class ScopedFlushDenormals {
 public:
  ScopedFlushDenormals() : saved_(_mm_getcsr()) { _mm_setcsr(saved_ | 0x8040); }
  ~ScopedFlushDenormals() { _mm_setcsr(saved_); }
  ScopedFlushDenormals(const ScopedFlushDenormals&) = delete;
  ScopedFlushDenormals& operator=(const ScopedFlushDenormals&) = delete;

 private:
  unsigned int saved_;
};

}  // namespace ogsf
