// Float16 matrix-vector product for text-to-map similarity (opengs_fusion/query/native.py).
//
// rows: float16 [V, D] C-contiguous (voxel embeddings, any length), scale: float32 [V] (1 / row norm, 0 for zero
// rows), q: float32 [D]; returns float32 [V] = scale * (rows @ q) with float32 accumulation. Memory-bound: one pass over V*D*2 bytes, split over `threads` OpenMP threads by row blocks.
#include <torch/extension.h>

#include <immintrin.h>
#include <omp.h>

#include <cstdint>
#include <vector>

namespace {

inline float dot_row(const c10::Half* r, const float* q, int64_t d) {
  int64_t j = 0;
  float acc = 0.0f;
#if defined(__AVX512F__)
  __m512 a0 = _mm512_setzero_ps(), a1 = _mm512_setzero_ps();
  for (; j + 32 <= d; j += 32) {
    __m512 x0 = _mm512_cvtph_ps(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(r + j)));
    __m512 x1 = _mm512_cvtph_ps(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(r + j + 16)));
    a0 = _mm512_fmadd_ps(x0, _mm512_loadu_ps(q + j), a0);
    a1 = _mm512_fmadd_ps(x1, _mm512_loadu_ps(q + j + 16), a1);
  }
  for (; j + 16 <= d; j += 16) {
    __m512 x0 = _mm512_cvtph_ps(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(r + j)));
    a0 = _mm512_fmadd_ps(x0, _mm512_loadu_ps(q + j), a0);
  }
  acc = _mm512_reduce_add_ps(_mm512_add_ps(a0, a1));
#elif defined(__AVX2__) && defined(__F16C__) && defined(__FMA__)
  __m256 a0 = _mm256_setzero_ps(), a1 = _mm256_setzero_ps();
  for (; j + 16 <= d; j += 16) {
    __m256 x0 = _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(r + j)));
    __m256 x1 = _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(r + j + 8)));
    a0 = _mm256_fmadd_ps(x0, _mm256_loadu_ps(q + j), a0);
    a1 = _mm256_fmadd_ps(x1, _mm256_loadu_ps(q + j + 8), a1);
  }
  __m256 s = _mm256_add_ps(a0, a1);
  __m128 h = _mm_add_ps(_mm256_castps256_ps128(s), _mm256_extractf128_ps(s, 1));
  h = _mm_hadd_ps(h, h);
  h = _mm_hadd_ps(h, h);
  acc = _mm_cvtss_f32(h);
#endif
  for (; j < d; ++j) acc += static_cast<float>(r[j]) * q[j];
  return acc;
}

torch::Tensor half_matvec(torch::Tensor rows, torch::Tensor scale, torch::Tensor q, int64_t threads) {
  TORCH_CHECK(rows.dim() == 2 && rows.scalar_type() == torch::kHalf && rows.is_contiguous(),
              "rows must be a contiguous float16 [V, D] tensor");
  TORCH_CHECK(q.dim() == 1 && q.scalar_type() == torch::kFloat && q.is_contiguous(),
              "q must be a contiguous float32 [D] tensor");
  const int64_t v = rows.size(0), d = rows.size(1);
  TORCH_CHECK(scale.dim() == 1 && scale.scalar_type() == torch::kFloat && scale.is_contiguous() && scale.size(0) == v,
              "scale must be a contiguous float32 [V] tensor");
  TORCH_CHECK(q.size(0) == d, "dimension mismatch: rows have D=", d, ", q has ", q.size(0));
  auto out = torch::empty({v}, torch::dtype(torch::kFloat));
  const c10::Half* R = rows.data_ptr<c10::Half>();
  const float* S = scale.data_ptr<float>();
  const float* Q = q.data_ptr<float>();
  float* O = out.data_ptr<float>();
  const int nt = static_cast<int>(threads < 1 ? 1 : threads);
#pragma omp parallel for num_threads(nt) schedule(static)
  for (int64_t i = 0; i < v; ++i) O[i] = S[i] * dot_row(R + i * d, Q, d);
  return out;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("half_matvec", &half_matvec, "scale * (float16 [V, D] @ float32 [D]) -> float32 [V] (float32 accumulation)",
        py::arg("rows"), py::arg("scale"), py::arg("q"), py::arg("threads"));
}
