// Differentiable tile-based Gaussian rasteriser for the CPU (forward + hand-written backward).
//
// Semantics: opengs_fusion/render/api.py. Layout of the work:
//   1. project (OpenMP over Gaussians, double precision): camera-frame mean, EWA 2D covariance + eps2d, conic,
//      opacity-aware extent k, exact pixel bounding box of the k-sigma ellipse;
//   2. stable LSD radix sort of the visible Gaussians by camera z, then per-tile lists in depth order;
//   3. rasterise (OpenMP over tiles, SIMD over the pixels of a tile row) front to back, saving the final
//      transmittance and the last contributor of every pixel; the blended depth is the centre z, or in planar mode
//      (RasterSettings.depth_mode) z + s . (p - mu2d) with the per-Gaussian slope s = conic (J W) Sigma W[2, :]^T,
//      selected by a template flag outside the tile loops so the centre-depth loops are unchanged;
//   4. backward: per tile, walk each pixel's list back to front (3DGS scheme), reduce the per-entry 2D gradients
//      over the tile's pixels, then scatter per Gaussian and back-propagate through the projection (double).
#include <torch/extension.h>

#include <omp.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <array>
#include <cmath>
#include <cstdint>
#include <vector>

#include "raster_math.h"
#include "ssim.h"

namespace {

constexpr int kProj = 8;  // per Gaussian: u, v, A, B, C, z, opacity, kk (squared extent)
constexpr int kGrad = 10;  // per entry: du, dv, dA, dB, dC, dopacity, dcolor[3], dz
constexpr int kGradPlanar = 12;  // planar depth mode: + sum w dL/dD dx, sum w dL/dD dy (slope gradient)

struct Settings {
  double fx, fy, cx, cy;
  std::array<double, 16> Tcw;
  int W, H, tile;
  double eps2d, alpha_clamp, min_alpha, t_min, extent_sigma, near_plane;
  std::array<double, 3> bg;
};

Settings make_settings(const std::vector<double>& intr, const std::vector<double>& viewmat, int64_t W, int64_t H,
                       const std::vector<double>& params, const std::vector<double>& bg, int64_t tile) {
  TORCH_CHECK(intr.size() == 4, "intr must hold fx, fy, cx, cy");
  TORCH_CHECK(viewmat.size() == 16, "viewmat must hold 16 values (row-major T_cw)");
  TORCH_CHECK(params.size() == 6, "params must hold eps2d, alpha_clamp, min_alpha, t_min, extent_sigma, near");
  TORCH_CHECK(bg.size() == 3, "background must hold 3 values");
  TORCH_CHECK(tile >= 1 && tile <= 64, "tile_size must be in [1, 64]");
  Settings s{};
  s.fx = intr[0];
  s.fy = intr[1];
  s.cx = intr[2];
  s.cy = intr[3];
  std::copy(viewmat.begin(), viewmat.end(), s.Tcw.begin());
  s.W = static_cast<int>(W);
  s.H = static_cast<int>(H);
  s.tile = static_cast<int>(tile);
  s.eps2d = params[0];
  s.alpha_clamp = params[1];
  s.min_alpha = params[2];
  s.t_min = params[3];
  s.extent_sigma = params[4];
  s.near_plane = params[5];
  std::copy(bg.begin(), bg.end(), s.bg.begin());
  return s;
}

inline void quat_to_rot(const double q[4], double R[9]) {
  const double w = q[0], x = q[1], y = q[2], z = q[3];
  R[0] = 1 - 2 * (y * y + z * z);
  R[1] = 2 * (x * y - w * z);
  R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z);
  R[4] = 1 - 2 * (x * x + z * z);
  R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y);
  R[7] = 2 * (y * z + w * x);
  R[8] = 1 - 2 * (x * x + y * y);
}

// Quantities of one Gaussian's projection that the backward pass needs again.
struct ProjDetail {
  double pc[3];
  double R[9];   // rotation of the normalised quaternion
  double qn[4];  // normalised quaternion
  double qnorm;
  double M[9];   // R diag(s)
  double Sig[9];  // 3D covariance (camera-independent, world frame)
  double Tm[6];  // J W, 2x3
  double cov[3];  // 2D covariance a, b, c (with eps2d)
  double conic[3];
  double bz[2];     // planar mode only (planar_slope): (J W) Sigma W[2, :]^T, covariance of pixel coords with z
  double slope[2];  // planar mode only: slope conic * bz, metres / px
};

// Clamp x/z, y/z to the frustum widened by 30 % of the half-FOV (as gsplat). Returns bit 1 / bit 2 when x / y clip.
inline int clamp_xy(const Settings& s, double xz, double yz, double& cxz, double& cyz) {
  const double tanx = 0.5 * s.W / s.fx, tany = 0.5 * s.H / s.fy;
  const double xpos = (s.W - s.cx) / s.fx + 0.3 * tanx, xneg = s.cx / s.fx + 0.3 * tanx;
  const double ypos = (s.H - s.cy) / s.fy + 0.3 * tany, yneg = s.cy / s.fy + 0.3 * tany;
  int clip = 0;
  cxz = xz;
  cyz = yz;
  if (xz > xpos) { cxz = xpos; clip |= 1; }
  if (xz < -xneg) { cxz = -xneg; clip |= 1; }
  if (yz > ypos) { cyz = ypos; clip |= 2; }
  if (yz < -yneg) { cyz = -yneg; clip |= 2; }
  return clip;
}

// Returns false when the Gaussian is culled (behind near, opacity < min_alpha, degenerate).
inline bool project_one(const Settings& s, const float* m, const float* q, const float* sc, float o, ProjDetail& d,
                        double& u, double& v, double& kk) {
  const auto& T = s.Tcw;
  for (int r = 0; r < 3; ++r) {
    d.pc[r] = T[4 * r] * m[0] + T[4 * r + 1] * m[1] + T[4 * r + 2] * m[2] + T[4 * r + 3];
  }
  const double x = d.pc[0], y = d.pc[1], z = d.pc[2];
  if (!(z > s.near_plane)) return false;
  if (!(static_cast<double>(o) >= s.min_alpha)) return false;
  const double qq = static_cast<double>(q[0]) * q[0] + static_cast<double>(q[1]) * q[1] +
                    static_cast<double>(q[2]) * q[2] + static_cast<double>(q[3]) * q[3];
  d.qnorm = std::sqrt(qq);
  if (!(d.qnorm > 0)) return false;
  for (int i = 0; i < 4; ++i) d.qn[i] = q[i] / d.qnorm;
  quat_to_rot(d.qn, d.R);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) d.M[3 * i + j] = d.R[3 * i + j] * static_cast<double>(sc[j]);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      d.Sig[3 * i + j] = d.M[3 * i] * d.M[3 * j] + d.M[3 * i + 1] * d.M[3 * j + 1] + d.M[3 * i + 2] * d.M[3 * j + 2];
  // Jacobian at the view-frustum-clamped position (3DGS / gsplat): x/z and y/z limited to 1.3x the half-FOV, so
  // Gaussians far off-screen near the camera plane do not get huge footprints.
  double txz, tyz;
  clamp_xy(s, x / z, y / z, txz, tyz);
  const double J[6] = {s.fx / z, 0.0, -s.fx * txz / z, 0.0, s.fy / z, -s.fy * tyz / z};
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 3; ++j)
      d.Tm[3 * i + j] = J[3 * i] * T[j] + J[3 * i + 1] * T[4 + j] + J[3 * i + 2] * T[8 + j];
  double TS[6];
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 3; ++j)
      TS[3 * i + j] = d.Tm[3 * i] * d.Sig[j] + d.Tm[3 * i + 1] * d.Sig[3 + j] + d.Tm[3 * i + 2] * d.Sig[6 + j];
  const double a = TS[0] * d.Tm[0] + TS[1] * d.Tm[1] + TS[2] * d.Tm[2] + s.eps2d;
  const double b = TS[0] * d.Tm[3] + TS[1] * d.Tm[4] + TS[2] * d.Tm[5];
  const double c = TS[3] * d.Tm[3] + TS[4] * d.Tm[4] + TS[5] * d.Tm[5] + s.eps2d;
  const double det = a * c - b * b;
  if (!(det > 0) || !(a > 0) || !(c > 0)) return false;
  d.cov[0] = a;
  d.cov[1] = b;
  d.cov[2] = c;
  d.conic[0] = c / det;
  d.conic[1] = -b / det;
  d.conic[2] = a / det;
  u = s.fx * x / z + s.cx;
  v = s.fy * y / z + s.cy;
  const double k = std::min(s.extent_sigma, std::sqrt(std::max(0.0, 2.0 * std::log(o / s.min_alpha))));
  kk = k * k;
  return std::isfinite(u) && std::isfinite(v) && std::isfinite(d.conic[0]) && std::isfinite(d.conic[2]);
}

// Planar depth slope of a projected Gaussian (after project_one): bz = (J W) Sigma W[2, :]^T, slope = conic bz.
inline void planar_slope(const Settings& s, ProjDetail& d) {
  const auto& T = s.Tcw;
  double Sw[3];  // Sigma W[2, :]^T
  for (int j = 0; j < 3; ++j) Sw[j] = d.Sig[3 * j] * T[8] + d.Sig[3 * j + 1] * T[9] + d.Sig[3 * j + 2] * T[10];
  d.bz[0] = d.Tm[0] * Sw[0] + d.Tm[1] * Sw[1] + d.Tm[2] * Sw[2];
  d.bz[1] = d.Tm[3] * Sw[0] + d.Tm[4] * Sw[1] + d.Tm[5] * Sw[2];
  d.slope[0] = d.conic[0] * d.bz[0] + d.conic[1] * d.bz[1];
  d.slope[1] = d.conic[1] * d.bz[0] + d.conic[2] * d.bz[1];
}

inline uint64_t double_key(double z) {
  uint64_t bits;
  std::memcpy(&bits, &z, sizeof(double));
  return (bits >> 63) ? ~bits : (bits | 0x8000000000000000ULL);
}

// Stable LSD radix sort of ids by key (8 passes of 8 bits).
void radix_sort(std::vector<uint64_t>& keys, std::vector<int32_t>& ids) {
  const size_t n = keys.size();
  std::vector<uint64_t> k2(n);
  std::vector<int32_t> i2(n);
  for (int pass = 0; pass < 8; ++pass) {
    const int shift = pass * 8;
    size_t count[257] = {0};
    bool trivial = true;
    const uint64_t first = n ? ((keys[0] >> shift) & 0xFF) : 0;
    for (size_t i = 0; i < n; ++i) {
      const uint64_t dgt = (keys[i] >> shift) & 0xFF;
      trivial &= (dgt == first);
      ++count[dgt + 1];
    }
    if (trivial) continue;
    for (int b = 0; b < 256; ++b) count[b + 1] += count[b];
    for (size_t i = 0; i < n; ++i) {
      const size_t dst = count[(keys[i] >> shift) & 0xFF]++;
      k2[dst] = keys[i];
      i2[dst] = ids[i];
    }
    keys.swap(k2);
    ids.swap(i2);
  }
}

// One visible Gaussian in depth order, laid out for sequential access by the tile loops.
struct Packed {
  double u, v;
  float A, B, C, z, o, kk, c0, c1, c2;
  int32_t x0, x1, y0, y1, gid;
};

std::vector<Packed> pack(const double* pp, const int32_t* rp, const float* cp, const int32_t* order, int64_t nv,
                         int nthreads) {
  std::vector<Packed> out(static_cast<size_t>(nv));
#pragma omp parallel for schedule(static) num_threads(nthreads)
  for (int64_t i = 0; i < nv; ++i) {
    const int32_t g = order[i];
    const double* pr = pp + kProj * g;
    const int32_t* rr = rp + 4 * g;
    Packed& q = out[i];
    q.u = pr[0];
    q.v = pr[1];
    q.A = static_cast<float>(pr[2]);
    q.B = static_cast<float>(pr[3]);
    q.C = static_cast<float>(pr[4]);
    q.z = static_cast<float>(pr[5]);
    q.o = static_cast<float>(pr[6]);
    q.kk = static_cast<float>(pr[7]);
    q.c0 = cp[3 * g];
    q.c1 = cp[3 * g + 1];
    q.c2 = cp[3 * g + 2];
    q.x0 = rr[0];
    q.x1 = rr[1];
    q.y0 = rr[2];
    q.y1 = rr[3];
    q.gid = g;
  }
  return out;
}

// Column range [j0, j1] of a tile row touched by a Gaussian's box, widened to whole 8-pixel groups (the row stride
// S is a multiple of 8, so j1 + 1 - j0 is too).
inline void col_range(const Packed& q, int tx0, int S, int& j0, int& j1) {
  j0 = std::max(q.x0 - tx0, 0) & ~7;
  j1 = std::min((q.x1 - tx0) | 7, S - 1);
}

void check_inputs(const torch::Tensor& means, const torch::Tensor& quats, const torch::Tensor& scales,
                  const torch::Tensor& opac, const torch::Tensor& colors) {
  for (const auto* t : {&means, &quats, &scales, &opac, &colors}) {
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == torch::kFloat32 && t->is_contiguous(),
                "inputs must be contiguous float32 CPU tensors");
  }
}

// Front-to-back compositing of every tile (step 3). kPlanar: per-pixel planar depth z + s . (p - mu2d) instead of
// the centre depth z (a compile-time switch, so the centre-depth loop is the same code as without the option).
template <bool kPlanar>
void raster_forward_tiles(const Settings& s, const std::vector<Packed>& pk, const float* psl, const int32_t* off,
                          const int32_t* ep, int ntx, int ntiles, int nthreads, float* colp, float* dep, float* alp,
                          float* tfp, int32_t* lp) {
  const int ts = s.tile;
  const float aclamp = static_cast<float>(s.alpha_clamp), amin = static_cast<float>(s.min_alpha);
  const float tmin = static_cast<float>(s.t_min);
  const int S = (ts + 7) & ~7;  // row stride of the per-tile pixel buffers
  const int P = S * ts;
#pragma omp parallel num_threads(nthreads)
  {
    const ogsf::ScopedFlushDenormals ftz;
    std::vector<float> Tb(P), C0(P), C1(P), C2(P), Db(P);
    std::vector<int32_t> Lb(P), done(P);
#pragma omp for schedule(dynamic, 1)
    for (int t = 0; t < ntiles; ++t) {
      const int tx0 = (t % ntx) * ts, ty0 = (t / ntx) * ts;
      const int tw = std::min(ts, s.W - tx0), th = std::min(ts, s.H - ty0);
      int ndone = 0;
      for (int p = 0; p < P; ++p) {
        const bool inside = (p % S) < tw && (p / S) < th;
        Tb[p] = 1.f;
        C0[p] = C1[p] = C2[p] = Db[p] = 0.f;
        Lb[p] = 0;
        done[p] = inside ? 0 : 1;
        ndone += inside ? 0 : 1;
      }
      const int e0 = off[t], e1 = off[t + 1];
      for (int e = e0; e < e1 && ndone < P; ++e) {
        const Packed& q = pk[ep[e]];
        const float ul = static_cast<float>(q.u - tx0), vl = static_cast<float>(q.v - ty0);
        const float A = q.A, B = q.B, Cc = q.C, z = q.z, o = q.o, kk = q.kk;
        const float c0 = q.c0, c1 = q.c1, c2 = q.c2;
        const float sx = kPlanar ? psl[2 * ep[e]] : 0.f, sy = kPlanar ? psl[2 * ep[e] + 1] : 0.f;
        const int32_t li = e - e0 + 1;
        const int r0 = std::max(q.y0 - ty0, 0), r1 = std::min(q.y1 - ty0, th - 1);
        int j0, j1;
        col_range(q, tx0, S, j0, j1);
        for (int r = r0; r <= r1; ++r) {
          const float dy = (static_cast<float>(r) + 0.5f) - vl;
          const float zrow = kPlanar ? z + sy * dy : z;  // planar depth along this row: zrow + sx * dx
          for (int jb = j0; jb <= j1; jb += 8) {
            const int b = r * S + jb;
            float* __restrict T = Tb.data() + b;
            float* __restrict q0 = C0.data() + b;
            float* __restrict q1 = C1.data() + b;
            float* __restrict q2 = C2.data() + b;
            float* __restrict qd = Db.data() + b;
            int32_t* __restrict L = Lb.data() + b;
            int32_t* __restrict dn = done.data() + b;
            const float x0 = static_cast<float>(jb) + 0.5f - ul;
#pragma GCC ivdep
            for (int k = 0; k < 8; ++k) {
              const float dx = x0 + static_cast<float>(k);
              const float power = ogsf::power_of(A, B, Cc, dx, dy);
              const float a = std::min(aclamp, o * ogsf::exp_neg(-power));
              const bool ok0 = (2.f * power <= kk) & (a >= amin) & (dn[k] == 0);
              const float tt = T[k] * (1.f - a);
              const bool stop = ok0 & (tt <= tmin);
              const bool ok = ok0 & !stop;
              const float w = ok ? a * T[k] : 0.f;
              q0[k] += w * c0;
              q1[k] += w * c1;
              q2[k] += w * c2;
              qd[k] += kPlanar ? w * (zrow + sx * dx) : w * z;
              T[k] = ok ? tt : T[k];
              L[k] = ok ? li : L[k];
              dn[k] = stop ? 1 : dn[k];
            }
          }
        }
        if (((e - e0) & 15) == 15) {
          ndone = 0;
          for (int p = 0; p < P; ++p) ndone += done[p];
        }
      }
      for (int r = 0; r < th; ++r)
        for (int j = 0; j < tw; ++j) {
          const int p = r * S + j;
          const int64_t pix = static_cast<int64_t>(ty0 + r) * s.W + (tx0 + j);
          colp[3 * pix] = C0[p] + Tb[p] * static_cast<float>(s.bg[0]);
          colp[3 * pix + 1] = C1[p] + Tb[p] * static_cast<float>(s.bg[1]);
          colp[3 * pix + 2] = C2[p] + Tb[p] * static_cast<float>(s.bg[2]);
          dep[pix] = Db[p];
          alp[pix] = 1.f - Tb[p];
          tfp[pix] = Tb[p];
          lp[pix] = Lb[p];
        }
    }
  }
}

// Per-entry gradients of every tile, back to front (step 4, first half); kG = kGradPlanar in planar mode (two more
// per-entry sums: sum w dL/dD dx and sum w dL/dD dy, the gradient of the slope s).
template <bool kPlanar>
void raster_backward_tiles(const Settings& s, const std::vector<Packed>& pk, const float* psl, const int32_t* off,
                           const int32_t* ep, int ntx, int ntiles, int nthreads, const float* tfp, const int32_t* lp,
                           const float* gcp, const float* gdp, const float* gap, const std::vector<int64_t>& slot_off,
                           float* eg) {
  constexpr int kG = kPlanar ? kGradPlanar : kGrad;
  const int ts = s.tile;
  const float aclamp = static_cast<float>(s.alpha_clamp), amin = static_cast<float>(s.min_alpha);
  const int S = (ts + 7) & ~7;  // row stride of the per-tile pixel buffers
  const int P = S * ts;
#pragma omp parallel num_threads(nthreads)
  {
    const ogsf::ScopedFlushDenormals ftz;
    std::vector<float> Tb(P), R0(P), R1(P), R2(P), RD(P), RA(P), G0(P), G1(P), G2(P), GD(P), GA(P);
    std::vector<int32_t> Lb(P);
#pragma omp for schedule(dynamic, 1)
    for (int t = 0; t < ntiles; ++t) {
      const int tx0 = (t % ntx) * ts, ty0 = (t / ntx) * ts;
      const int tw = std::min(ts, s.W - tx0), th = std::min(ts, s.H - ty0);
      const int e0 = off[t], e1 = off[t + 1];
      if (e1 == e0) continue;
      int maxlast = 0;
      for (int p = 0; p < P; ++p) {
        const int r = p / S, j = p % S;
        const bool inside = j < tw && r < th;
        const int64_t pix = inside ? static_cast<int64_t>(ty0 + r) * s.W + (tx0 + j) : 0;
        Tb[p] = inside ? tfp[pix] : 1.f;
        Lb[p] = inside ? lp[pix] : 0;
        R0[p] = static_cast<float>(s.bg[0]);
        R1[p] = static_cast<float>(s.bg[1]);
        R2[p] = static_cast<float>(s.bg[2]);
        RD[p] = RA[p] = 0.f;
        G0[p] = inside ? gcp[3 * pix] : 0.f;
        G1[p] = inside ? gcp[3 * pix + 1] : 0.f;
        G2[p] = inside ? gcp[3 * pix + 2] : 0.f;
        GD[p] = inside ? gdp[pix] : 0.f;
        GA[p] = inside ? gap[pix] : 0.f;
        maxlast = std::max(maxlast, Lb[p]);
      }
      for (int li = maxlast - 1; li >= 0; --li) {
        const int e = e0 + li;
        const Packed& q = pk[ep[e]];
        const float ul = static_cast<float>(q.u - tx0), vl = static_cast<float>(q.v - ty0);
        const float A = q.A, B = q.B, Cc = q.C, z = q.z, o = q.o, kk = q.kk;
        const float c0 = q.c0, c1 = q.c1, c2 = q.c2;
        const float sx = kPlanar ? psl[2 * ep[e]] : 0.f, sy = kPlanar ? psl[2 * ep[e] + 1] : 0.f;
        const int r0 = std::max(q.y0 - ty0, 0), r1 = std::min(q.y1 - ty0, th - 1);
        int j0, j1;
        col_range(q, tx0, S, j0, j1);
        alignas(32) float acc[kG][8] = {};
        for (int r = r0; r <= r1; ++r) {
          const float dy = (static_cast<float>(r) + 0.5f) - vl;
          const float zrow = kPlanar ? z + sy * dy : z;
          for (int jb = j0; jb <= j1; jb += 8) {
            const int b = r * S + jb;
            float* __restrict Tp = Tb.data() + b;
            float* __restrict r0p = R0.data() + b;
            float* __restrict r1p = R1.data() + b;
            float* __restrict r2p = R2.data() + b;
            float* __restrict rdp = RD.data() + b;
            float* __restrict rap = RA.data() + b;
            const float* __restrict g0p = G0.data() + b;
            const float* __restrict g1p = G1.data() + b;
            const float* __restrict g2p = G2.data() + b;
            const float* __restrict gdp2 = GD.data() + b;
            const float* __restrict gap2 = GA.data() + b;
            const int32_t* __restrict L = Lb.data() + b;
            const float x0 = static_cast<float>(jb) + 0.5f - ul;
#pragma GCC ivdep
            for (int k = 0; k < 8; ++k) {
              const float dx = x0 + static_cast<float>(k);
              const float power = ogsf::power_of(A, B, Cc, dx, dy);
              const float zp = kPlanar ? zrow + sx * dx : z;  // this Gaussian's depth at the pixel
              const float G = ogsf::exp_neg(-power);
              const float oG = o * G;
              const float a = std::min(aclamp, oG);
              const bool ok = (li < L[k]) & (2.f * power <= kk) & (a >= amin);
              const float Ti = ok ? Tp[k] / (1.f - a) : Tp[k];
              const float w = ok ? a * Ti : 0.f;
              acc[6][k] += w * g0p[k];
              acc[7][k] += w * g1p[k];
              acc[8][k] += w * g2p[k];
              acc[9][k] += w * gdp2[k];
              if constexpr (kPlanar) {
                acc[10][k] += w * gdp2[k] * dx;
                acc[11][k] += w * gdp2[k] * dy;
              }
              const float dLda = Ti * (g0p[k] * (c0 - r0p[k]) + g1p[k] * (c1 - r1p[k]) + g2p[k] * (c2 - r2p[k]) +
                                       gdp2[k] * (zp - rdp[k]) + gap2[k] * (1.f - rap[k]));
              const float na = 1.f - a;
              r0p[k] = ok ? a * c0 + na * r0p[k] : r0p[k];
              r1p[k] = ok ? a * c1 + na * r1p[k] : r1p[k];
              r2p[k] = ok ? a * c2 + na * r2p[k] : r2p[k];
              rdp[k] = ok ? a * zp + na * rdp[k] : rdp[k];
              rap[k] = ok ? a + na * rap[k] : rap[k];
              Tp[k] = Ti;
              const bool nc = ok & (oG <= aclamp);
              const float gpow = nc ? -dLda * a : 0.f;
              acc[5][k] += nc ? dLda * G : 0.f;
              acc[0][k] -= gpow * (A * dx + B * dy);
              acc[1][k] -= gpow * (B * dx + Cc * dy);
              acc[2][k] += gpow * 0.5f * dx * dx;
              acc[3][k] += gpow * dx * dy;
              acc[4][k] += gpow * 0.5f * dy * dy;
            }
          }
        }
        float su = 0, sv = 0, sA = 0, sB = 0, sC = 0, so = 0, s0 = 0, s1 = 0, s2 = 0, sz = 0, ssx = 0, ssy = 0;
        for (int k = 0; k < 8; ++k) {
          if constexpr (kPlanar) {
            ssx += acc[10][k];
            ssy += acc[11][k];
          }
          su += acc[0][k];
          sv += acc[1][k];
          sA += acc[2][k];
          sB += acc[3][k];
          sC += acc[4][k];
          so += acc[5][k];
          s0 += acc[6][k];
          s1 += acc[7][k];
          s2 += acc[8][k];
          sz += acc[9][k];
        }
        const Packed& qe = pk[ep[e]];
        const int tile_x = t % ntx, tile_y = t / ntx;
        const int64_t slot = slot_off[ep[e]] + static_cast<int64_t>(tile_y - qe.y0 / ts) * (qe.x1 / ts - qe.x0 / ts + 1) +
                             (tile_x - qe.x0 / ts);
        float* out = eg + static_cast<size_t>(slot) * kG;
        out[0] = su;
        out[1] = sv;
        out[2] = sA;
        out[3] = sB;
        out[4] = sC;
        out[5] = so;
        out[6] = s0;
        out[7] = s1;
        out[8] = s2;
        out[9] = sz;
        if constexpr (kPlanar) {
          out[10] = ssx;
          out[11] = ssy;
        }
      }
    }
  }
}

// Per-Gaussian sums of the per-entry gradients (contiguous slots, fixed order: deterministic).
template <int kG>
void reduce_entries(const std::vector<Packed>& pk, const std::vector<int64_t>& slot_off, const float* eg, double* gg,
                    int nthreads) {
  const int64_t nv = static_cast<int64_t>(pk.size());
#pragma omp parallel for schedule(static) num_threads(nthreads)
  for (int64_t i = 0; i < nv; ++i) {
    double* dst = gg + static_cast<size_t>(pk[i].gid) * kG;
    for (int64_t sl = slot_off[i]; sl < slot_off[i + 1]; ++sl) {
      const float* src = eg + static_cast<size_t>(sl) * kG;
      for (int k = 0; k < kG; ++k) dst[k] += src[k];
    }
  }
}

}  // namespace

// Returns {color[H,W,3], depth[H,W], alpha[H,W], proj[N,8] (float64), rect[N,4] int32 (px0, px1, py0, py1, or -1),
//          tile_offsets[ntiles+1] int32, entries[E] int32, T_final[H,W], last[H,W] int32, order[nv] int32,
//          slope[N,2] float64 (planar-depth slopes, m / px; [0, 2] when planar is false)}.
std::vector<torch::Tensor> rasterize_forward(const torch::Tensor& means, const torch::Tensor& quats,
                                             const torch::Tensor& scales, const torch::Tensor& opac,
                                             const torch::Tensor& colors, const std::vector<double>& intr,
                                             const std::vector<double>& viewmat, int64_t W, int64_t H,
                                             const std::vector<double>& params, const std::vector<double>& bgv,
                                             int64_t tile, bool planar) {
  check_inputs(means, quats, scales, opac, colors);
  const Settings s = make_settings(intr, viewmat, W, H, params, bgv, tile);
  const int64_t N = means.size(0);
  const int nthreads = std::max(1, at::get_num_threads());
  auto f32 = torch::TensorOptions().dtype(torch::kFloat32);
  auto i32 = torch::TensorOptions().dtype(torch::kInt32);
  auto proj = torch::zeros({N, kProj}, torch::TensorOptions().dtype(torch::kFloat64));
  auto rect = torch::full({N, 4}, -1, i32);
  auto slope = torch::zeros({planar ? N : 0, 2}, torch::TensorOptions().dtype(torch::kFloat64));
  double* slp = slope.data_ptr<double>();
  const float* mp = means.data_ptr<float>();
  const float* qp = quats.data_ptr<float>();
  const float* sp = scales.data_ptr<float>();
  const float* op = opac.data_ptr<float>();
  const float* cp = colors.data_ptr<float>();
  double* pp = proj.data_ptr<double>();
  int32_t* rp = rect.data_ptr<int32_t>();
  const int ts = s.tile;
  const int ntx = (s.W + ts - 1) / ts, nty = (s.H + ts - 1) / ts, ntiles = ntx * nty;
  const bool timing = std::getenv("OGSF_RASTER_TIMING") != nullptr;
  auto t_start = std::chrono::steady_clock::now();
  auto lap = [&](const char* what) {
    if (!timing) return;
    auto now = std::chrono::steady_clock::now();
    std::fprintf(stderr, "[raster] %s %.2f ms\n", what, std::chrono::duration<double, std::milli>(now - t_start).count());
    t_start = now;
  };

#pragma omp parallel for schedule(static) num_threads(nthreads)
  for (int64_t g = 0; g < N; ++g) {
    ProjDetail d;
    double u, v, kk;
    if (!project_one(s, mp + 3 * g, qp + 4 * g, sp + 3 * g, op[g], d, u, v, kk)) continue;
    const double k = std::sqrt(kk);
    const double rx = k * std::sqrt(d.cov[0]), ry = k * std::sqrt(d.cov[2]);
    // Pixel centres p + 0.5 inside [u - rx, u + rx]; a small margin keeps the box a superset of the float test.
    const double mx = 1e-3 + 1e-6 * std::abs(u) + 1e-6 * rx, my = 1e-3 + 1e-6 * std::abs(v) + 1e-6 * ry;
    const double fx0 = std::ceil(u - rx - 0.5 - mx), fx1 = std::floor(u + rx - 0.5 + mx);
    const double fy0 = std::ceil(v - ry - 0.5 - my), fy1 = std::floor(v + ry - 0.5 + my);
    const int x0 = static_cast<int>(std::max(0.0, fx0)), x1 = static_cast<int>(std::min<double>(s.W - 1, fx1));
    const int y0 = static_cast<int>(std::max(0.0, fy0)), y1 = static_cast<int>(std::min<double>(s.H - 1, fy1));
    if (fx0 > s.W - 1 || fx1 < 0 || fy0 > s.H - 1 || fy1 < 0 || x0 > x1 || y0 > y1) continue;
    double* pr = pp + kProj * g;
    pr[0] = u;
    pr[1] = v;
    pr[2] = d.conic[0];
    pr[3] = d.conic[1];
    pr[4] = d.conic[2];
    pr[5] = d.pc[2];
    pr[6] = op[g];
    pr[7] = kk;
    if (planar) {
      planar_slope(s, d);
      slp[2 * g] = d.slope[0];
      slp[2 * g + 1] = d.slope[1];
    }
    int32_t* rr = rp + 4 * g;
    rr[0] = x0;
    rr[1] = x1;
    rr[2] = y0;
    rr[3] = y1;
  }

  // Depth order of the visible Gaussians (ties broken by index: the sort is stable).
  std::vector<uint64_t> keys;
  std::vector<int32_t> order;
  keys.reserve(N);
  order.reserve(N);
  for (int64_t g = 0; g < N; ++g) {
    if (rp[4 * g] < 0) continue;
    keys.push_back(double_key(pp[kProj * g + 5]));
    order.push_back(static_cast<int32_t>(g));
  }
  lap("project");
  radix_sort(keys, order);
  lap("sort");

  const int64_t nv = static_cast<int64_t>(order.size());
  auto order_t = torch::from_blob(order.data(), {nv}, i32).clone();
  const std::vector<Packed> pk = pack(pp, rp, cp, order.data(), nv, nthreads);
  // Binning: each thread counts, then fills, the entries of one contiguous chunk of the depth order, so every
  // tile's list stays depth-sorted and the result does not depend on the thread count.
  const int nchunks = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(nthreads, nv / 4096 + 1)));
  std::vector<int32_t> ccount(static_cast<size_t>(nchunks) * ntiles, 0);
#pragma omp parallel for schedule(static, 1) num_threads(nthreads)
  for (int c = 0; c < nchunks; ++c) {
    int32_t* cnt = ccount.data() + static_cast<size_t>(c) * ntiles;
    for (int64_t i = nv * c / nchunks; i < nv * (c + 1) / nchunks; ++i) {
      const Packed& q = pk[i];
      for (int ty = q.y0 / ts; ty <= q.y1 / ts; ++ty)
        for (int tx = q.x0 / ts; tx <= q.x1 / ts; ++tx) ++cnt[ty * ntx + tx];
    }
  }
  std::vector<int32_t> counts(ntiles + 1, 0);
  for (int t = 0; t < ntiles; ++t) {
    int32_t acc = counts[t];
    for (int c = 0; c < nchunks; ++c) {
      int32_t& v = ccount[static_cast<size_t>(c) * ntiles + t];
      const int32_t n = v;
      v = acc;  // becomes this chunk's cursor into tile t
      acc += n;
    }
    counts[t + 1] = acc;
  }
  auto tile_offsets = torch::from_blob(counts.data(), {ntiles + 1}, i32).clone();
  const int32_t* off = tile_offsets.data_ptr<int32_t>();
  auto entries = torch::empty({static_cast<int64_t>(off[ntiles])}, i32);
  int32_t* ep = entries.data_ptr<int32_t>();
#pragma omp parallel for schedule(static, 1) num_threads(nthreads)
  for (int c = 0; c < nchunks; ++c) {
    int32_t* cur = ccount.data() + static_cast<size_t>(c) * ntiles;
    for (int64_t i = nv * c / nchunks; i < nv * (c + 1) / nchunks; ++i) {
      const Packed& q = pk[i];
      for (int ty = q.y0 / ts; ty <= q.y1 / ts; ++ty)
        for (int tx = q.x0 / ts; tx <= q.x1 / ts; ++tx) ep[cur[ty * ntx + tx]++] = static_cast<int32_t>(i);
    }
  }
  lap("bin");
  auto color = torch::empty({H, W, 3}, f32);
  auto depth = torch::empty({H, W}, f32);
  auto alpha = torch::empty({H, W}, f32);
  auto tfinal = torch::empty({H, W}, f32);
  auto last = torch::empty({H, W}, i32);
  float* colp = color.data_ptr<float>();
  float* dep = depth.data_ptr<float>();
  float* alp = alpha.data_ptr<float>();
  float* tfp = tfinal.data_ptr<float>();
  int32_t* lp = last.data_ptr<int32_t>();
  std::vector<float> psl;  // planar slopes in depth order (float32, as the kernel uses them)
  if (planar) {
    psl.resize(static_cast<size_t>(2 * nv));
    for (int64_t i = 0; i < nv; ++i) {
      psl[2 * i] = static_cast<float>(slp[2 * order[i]]);
      psl[2 * i + 1] = static_cast<float>(slp[2 * order[i] + 1]);
    }
  }
  if (planar) {
    raster_forward_tiles<true>(s, pk, psl.data(), off, ep, ntx, ntiles, nthreads, colp, dep, alp, tfp, lp);
  } else {
    raster_forward_tiles<false>(s, pk, nullptr, off, ep, ntx, ntiles, nthreads, colp, dep, alp, tfp, lp);
  }
  lap("raster");
  return {color, depth, alpha, proj, rect, tile_offsets, entries, tfinal, last, order_t, slope};
}

// Returns {d_means[N,3], d_quats[N,4], d_scales[N,3], d_opacities[N], d_colors[N,3]} (float32). planar / slope:
// the depth mode and the forward's slope output.
std::vector<torch::Tensor> rasterize_backward(
    const torch::Tensor& g_color, const torch::Tensor& g_depth, const torch::Tensor& g_alpha,
    const torch::Tensor& means, const torch::Tensor& quats, const torch::Tensor& scales, const torch::Tensor& opac,
    const torch::Tensor& colors, const std::vector<double>& intr, const std::vector<double>& viewmat, int64_t W,
    int64_t H, const std::vector<double>& params, const std::vector<double>& bgv, int64_t tile,
    const torch::Tensor& proj, const torch::Tensor& rect, const torch::Tensor& tile_offsets,
    const torch::Tensor& entries, const torch::Tensor& tfinal, const torch::Tensor& last,
    const torch::Tensor& order, bool planar, const torch::Tensor& slope) {
  check_inputs(means, quats, scales, opac, colors);
  const Settings s = make_settings(intr, viewmat, W, H, params, bgv, tile);
  const int64_t N = means.size(0);
  const int nthreads = std::max(1, at::get_num_threads());
  const float* gcp = g_color.data_ptr<float>();
  const float* gdp = g_depth.data_ptr<float>();
  const float* gap = g_alpha.data_ptr<float>();
  const float* cp = colors.data_ptr<float>();
  const double* pp = proj.data_ptr<double>();
  const int32_t* rp = rect.data_ptr<int32_t>();
  const int32_t* off = tile_offsets.data_ptr<int32_t>();
  const int32_t* ep = entries.data_ptr<int32_t>();
  const float* tfp = tfinal.data_ptr<float>();
  const int32_t* lp = last.data_ptr<int32_t>();
  const int ts = s.tile;
  const int ntx = (s.W + ts - 1) / ts, nty = (s.H + ts - 1) / ts, ntiles = ntx * nty;
  const int64_t E = entries.size(0);
  const int kG = planar ? kGradPlanar : kGrad;
  TORCH_CHECK(!planar || (slope.size(0) == N && slope.scalar_type() == torch::kFloat64 && slope.is_contiguous()),
              "rasterize_backward: planar mode needs the forward's [N, 2] float64 slopes");
  std::vector<float> eg(static_cast<size_t>(E) * kG, 0.f);
  const bool timing = std::getenv("OGSF_RASTER_TIMING") != nullptr;
  auto t_start = std::chrono::steady_clock::now();
  auto lap = [&](const char* what) {
    if (!timing) return;
    auto now = std::chrono::steady_clock::now();
    std::fprintf(stderr, "[raster-bwd] %s %.2f ms\n", what,
                 std::chrono::duration<double, std::milli>(now - t_start).count());
    t_start = now;
  };
  const std::vector<Packed> pk = pack(pp, rp, cp, order.data_ptr<int32_t>(), order.size(0), nthreads);
  // Per-entry gradients are stored grouped by Gaussian (slot = the entry's tile within the Gaussian's tile box, in
  // row-major order), so the per-Gaussian sums below are contiguous, parallel and independent of the thread count.
  const int64_t nv = order.size(0);
  std::vector<int64_t> slot_off(static_cast<size_t>(nv) + 1, 0);
  for (int64_t i = 0; i < nv; ++i) {
    const Packed& q = pk[i];
    slot_off[i + 1] = slot_off[i] + static_cast<int64_t>(q.x1 / ts - q.x0 / ts + 1) * (q.y1 / ts - q.y0 / ts + 1);
  }
  TORCH_CHECK(slot_off[nv] == E, "rasterize_backward: entry count does not match the tile boxes");
  std::vector<float> psl;  // planar slopes in depth order (same float32 values as the forward used)
  if (planar) {
    const double* slp = slope.data_ptr<double>();
    const int32_t* ordp = order.data_ptr<int32_t>();
    psl.resize(static_cast<size_t>(2 * nv));
    for (int64_t i = 0; i < nv; ++i) {
      psl[2 * i] = static_cast<float>(slp[2 * ordp[i]]);
      psl[2 * i + 1] = static_cast<float>(slp[2 * ordp[i] + 1]);
    }
  }
  lap("pack");

  if (planar) {
    raster_backward_tiles<true>(s, pk, psl.data(), off, ep, ntx, ntiles, nthreads, tfp, lp, gcp, gdp, gap, slot_off,
                                eg.data());
  } else {
    raster_backward_tiles<false>(s, pk, nullptr, off, ep, ntx, ntiles, nthreads, tfp, lp, gcp, gdp, gap, slot_off,
                                 eg.data());
  }

  lap("tiles");
  // Per-Gaussian sums of the entries (contiguous slots, fixed order: deterministic).
  std::vector<double> gg(static_cast<size_t>(N) * kG, 0.0);
  if (planar) {
    reduce_entries<kGradPlanar>(pk, slot_off, eg.data(), gg.data(), nthreads);
  } else {
    reduce_entries<kGrad>(pk, slot_off, eg.data(), gg.data(), nthreads);
  }

  lap("reduce");
  auto f32 = torch::TensorOptions().dtype(torch::kFloat32);
  auto d_means = torch::zeros({N, 3}, f32), d_quats = torch::zeros({N, 4}, f32);
  auto d_scales = torch::zeros({N, 3}, f32), d_opac = torch::zeros({N}, f32), d_colors = torch::zeros({N, 3}, f32);
  float* dm = d_means.data_ptr<float>();
  float* dq = d_quats.data_ptr<float>();
  float* ds = d_scales.data_ptr<float>();
  float* dop = d_opac.data_ptr<float>();
  float* dc = d_colors.data_ptr<float>();
  const float* mp = means.data_ptr<float>();
  const float* qp = quats.data_ptr<float>();
  const float* sp = scales.data_ptr<float>();
  const float* op = opac.data_ptr<float>();
  const auto& Tw = s.Tcw;

#pragma omp parallel for schedule(static) num_threads(nthreads)
  for (int64_t g = 0; g < N; ++g) {
    if (rp[4 * g] < 0) continue;
    const double* gr = gg.data() + static_cast<size_t>(g) * kG;
    dop[g] = static_cast<float>(gr[5]);
    dc[3 * g] = static_cast<float>(gr[6]);
    dc[3 * g + 1] = static_cast<float>(gr[7]);
    dc[3 * g + 2] = static_cast<float>(gr[8]);
    ProjDetail d;
    double u, v, kk;
    if (!project_one(s, mp + 3 * g, qp + 4 * g, sp + 3 * g, op[g], d, u, v, kk)) continue;
    const double x = d.pc[0], y = d.pc[1], z = d.pc[2];
    const double fx = s.fx, fy = s.fy;
    // Planar depth D += w (z + s . (p - mu2d)), s = Q bz: d/dmu2d = -s dL/dz-sum; dL/ds -> conic (dQ = gs bz^T,
    // added to the conic gradients) and bz (dbz = Q gs), bz = Tm Sig w3 with w3 = W[2, :]^T.
    double gbz[2] = {0.0, 0.0};
    double grp[kGradPlanar];  // planar: the entry sums with the slope's chain added (centre: gr used as is)
    if (planar) {
      planar_slope(s, d);
      std::copy(gr, gr + kGradPlanar, grp);
      const double gsx = gr[10], gsy = gr[11];
      grp[0] -= d.slope[0] * gr[9];
      grp[1] -= d.slope[1] * gr[9];
      grp[2] += gsx * d.bz[0];
      grp[3] += gsx * d.bz[1] + gsy * d.bz[0];
      grp[4] += gsy * d.bz[1];
      gbz[0] = d.conic[0] * gsx + d.conic[1] * gsy;
      gbz[1] = d.conic[1] * gsx + d.conic[2] * gsy;
      gr = grp;
    }
    double gpc[3] = {gr[0] * fx / z, gr[1] * fy / z, -gr[0] * fx * x / (z * z) - gr[1] * fy * y / (z * z) + gr[9]};
    // conic -> 2D covariance: dL/dcov = -Q G Q, G = [[gA, gB/2], [gB/2, gC]].
    const double QA = d.conic[0], QB = d.conic[1], QC = d.conic[2];
    const double GA = gr[2], GB = 0.5 * gr[3], GC = gr[4];
    // QG = Q * G
    const double m00 = QA * GA + QB * GB, m01 = QA * GB + QB * GC;
    const double m10 = QB * GA + QC * GB, m11 = QB * GB + QC * GC;
    // -(QG) Q
    const double S00 = -(m00 * QA + m01 * QB), S01 = -(m00 * QB + m01 * QC);
    const double S11 = -(m10 * QB + m11 * QC);
    const double Gs[4] = {S00, S01, S01, S11};
    // dL/dSigma = T^T Gs T ; dL/dT = 2 Gs T Sigma
    double GsT[6];
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 3; ++j) GsT[3 * i + j] = Gs[2 * i] * d.Tm[j] + Gs[2 * i + 1] * d.Tm[3 + j];
    double gSig[9];
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) gSig[3 * i + j] = d.Tm[i] * GsT[j] + d.Tm[3 + i] * GsT[3 + j];
    double gT[6];
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 3; ++j)
        gT[3 * i + j] =
            2.0 * (GsT[3 * i] * d.Sig[j] + GsT[3 * i + 1] * d.Sig[3 + j] + GsT[3 * i + 2] * d.Sig[6 + j]);
    if (planar) {
      const double w3[3] = {Tw[8], Tw[9], Tw[10]};
      double Sw[3], vT[3];  // Sig w3, Tm^T gbz
      for (int j = 0; j < 3; ++j) {
        Sw[j] = d.Sig[3 * j] * w3[0] + d.Sig[3 * j + 1] * w3[1] + d.Sig[3 * j + 2] * w3[2];
        vT[j] = d.Tm[j] * gbz[0] + d.Tm[3 + j] * gbz[1];
      }
      for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j) gT[3 * i + j] += gbz[i] * Sw[j];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) gSig[3 * i + j] += 0.5 * (vT[i] * w3[j] + w3[i] * vT[j]);
    }
    // dL/dJ = dL/dT W^T (W = rotation part of T_cw)
    double gJ[6];
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 3; ++j)
        gJ[3 * i + j] = gT[3 * i] * Tw[4 * j] + gT[3 * i + 1] * Tw[4 * j + 1] + gT[3 * i + 2] * Tw[4 * j + 2];
    const double z2 = z * z, z3 = z2 * z;
    double txz, tyz;
    const int clip = clamp_xy(s, x / z, y / z, txz, tyz);
    gpc[2] += gJ[0] * (-fx / z2) + gJ[4] * (-fy / z2);
    if (clip & 1) {
      gpc[2] += gJ[2] * (fx * txz / z2);  // J02 = -fx L / z with L constant
    } else {
      gpc[0] += gJ[2] * (-fx / z2);
      gpc[2] += gJ[2] * (2 * fx * x / z3);
    }
    if (clip & 2) {
      gpc[2] += gJ[5] * (fy * tyz / z2);
    } else {
      gpc[1] += gJ[5] * (-fy / z2);
      gpc[2] += gJ[5] * (2 * fy * y / z3);
    }
    for (int j = 0; j < 3; ++j)
      dm[3 * g + j] = static_cast<float>(Tw[j] * gpc[0] + Tw[4 + j] * gpc[1] + Tw[8 + j] * gpc[2]);
    // Sigma = M M^T: dL/dM = 2 gSig M (gSig symmetric)
    double gM[9];
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j)
        gM[3 * i + j] = 2.0 * (gSig[3 * i] * d.M[j] + gSig[3 * i + 1] * d.M[3 + j] + gSig[3 * i + 2] * d.M[6 + j]);
    double gR[9];
    for (int j = 0; j < 3; ++j) {
      double acc = 0;
      for (int i = 0; i < 3; ++i) {
        acc += gM[3 * i + j] * d.R[3 * i + j];
        gR[3 * i + j] = gM[3 * i + j] * static_cast<double>(sp[3 * g + j]);
      }
      ds[3 * g + j] = static_cast<float>(acc);
    }
    const double w = d.qn[0], qx = d.qn[1], qy = d.qn[2], qz = d.qn[3];
    double gq[4];
    gq[0] = 2 * (-qz * gR[1] + qy * gR[2] + qz * gR[3] - qx * gR[5] - qy * gR[6] + qx * gR[7]);
    gq[1] = 2 * (qy * gR[1] + qz * gR[2] + qy * gR[3] - 2 * qx * gR[4] - w * gR[5] + qz * gR[6] + w * gR[7] -
                 2 * qx * gR[8]);
    gq[2] = 2 * (-2 * qy * gR[0] + qx * gR[1] + w * gR[2] + qx * gR[3] + qz * gR[5] - w * gR[6] + qz * gR[7] -
                 2 * qy * gR[8]);
    gq[3] = 2 * (-2 * qz * gR[0] - w * gR[1] + qx * gR[2] + w * gR[3] - 2 * qz * gR[4] + qy * gR[5] + qx * gR[6] +
                 qy * gR[7]);
    const double dotq = gq[0] * d.qn[0] + gq[1] * d.qn[1] + gq[2] * d.qn[2] + gq[3] * d.qn[3];
    for (int i = 0; i < 4; ++i) dq[4 * g + i] = static_cast<float>((gq[i] - d.qn[i] * dotq) / d.qnorm);
  }
  lap("per-gaussian");
  return {d_means, d_quats, d_scales, d_opac, d_colors};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &rasterize_forward, "Gaussian rasteriser forward (CPU)");
  m.def("backward", &rasterize_backward, "Gaussian rasteriser backward (CPU)");
  m.def("ssim", &ogsf_ssim::ssim_fwd_bwd, "fused SSIM forward (+ analytic gradient) (CPU)");
  m.def("mapping_loss", &ogsf_ssim::mapping_loss_fwd_bwd, "fused GS-ICP mapping loss forward + gradients (CPU)");
}
