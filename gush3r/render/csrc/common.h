// Shared constants and small math for the CPU 3DGS rasterizer.
#pragma once

#include <torch/types.h>  // not torch/extension.h: no pybind11 and Python headers (2.3x faster to compile)

#include <cmath>
#include <cstdint>
#include <cstring>

#if defined(__linux__)
#include <sys/mman.h>
#endif

#include "simd.h"

namespace gush3r {

// Every entry point takes CPU float32 tensors of a known rank.
inline void check_cpu_float(const torch::Tensor& t, const char* name, int64_t dim) {
  TORCH_CHECK(t.device().is_cpu(), "gush3r cpu rasterizer: ", name, " must be on the CPU, got ",
              t.device());
  TORCH_CHECK(t.scalar_type() == torch::kFloat32, "gush3r cpu rasterizer: ", name,
              " must be float32, got ", t.scalar_type());
  TORCH_CHECK(t.dim() == dim, "gush3r cpu rasterizer: ", name, " must have ", dim,
              " dimensions, got ", t.dim());
}

// The five attributes of N Gaussians as the entry points take them: checked (CPU, float32:
// means (N,3), quats (N,4), scales (N,3), opacities (N,), sh (N,K,3) by rank) and made
// contiguous in place.
inline void prepare_gaussians(torch::Tensor& means, torch::Tensor& quats, torch::Tensor& scales,
                              torch::Tensor& opacities, torch::Tensor& sh) {
  check_cpu_float(means, "means", 2);
  check_cpu_float(quats, "quats", 2);
  check_cpu_float(scales, "scales", 2);
  check_cpu_float(opacities, "opacities", 1);
  check_cpu_float(sh, "sh", 3);
  means = means.contiguous();
  quats = quats.contiguous();
  scales = scales.contiguous();
  opacities = opacities.contiguous();
  sh = sh.contiguous();
}

// An uninitialised float32/int32 tensor for a large output. On Linux, outputs of 8 MB and
// more are marked for transparent huge pages before their first write: such a buffer is a
// fresh mapping on every call, and faulting it in 4 KB pages costs more than filling it (a
// 1M-Gaussian SH gradient, 192 MB: about 45 ms of page faults on 4 KB pages, 13 on 2 MB ones).
inline torch::Tensor empty_output(at::IntArrayRef sizes, const torch::TensorOptions& options) {
  auto t = torch::empty(sizes, options);
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  const uintptr_t bytes = static_cast<uintptr_t>(t.numel()) * t.element_size();
  constexpr uintptr_t HUGE_PAGE = uintptr_t(2) << 20;
  if (bytes >= 4 * HUGE_PAGE) {
    const uintptr_t p = reinterpret_cast<uintptr_t>(t.data_ptr());
    const uintptr_t b = (p + HUGE_PAGE - 1) & ~(HUGE_PAGE - 1), e = (p + bytes) & ~(HUGE_PAGE - 1);
    if (e > b) madvise(reinterpret_cast<void*>(b), e - b, MADV_HUGEPAGE);  // advice only
  }
#endif
  return t;
}

// The same, filled with zeros.
inline torch::Tensor zeros_output(at::IntArrayRef sizes, const torch::TensorOptions& options) {
  return empty_output(sizes, options).zero_();
}

constexpr int TILE = 16;             // tile side in pixels
constexpr int TILE_PIX = TILE * TILE;  // pixels per tile

// Real spherical-harmonics constants (degree 0..3), the 3DGS basis.
constexpr float SH_C0 = 0.28209479177387814f;
constexpr float SH_C1 = 0.4886025119029199f;
constexpr float SH_C2[5] = {1.0925484305920792f, -1.0925484305920792f, 0.31539156525252005f,
                            -1.0925484305920792f, 0.5462742152960396f};
constexpr float SH_C3[7] = {-0.5900435899266435f, 2.890611442640554f, -0.4570457994644658f,
                            0.3731763325901154f, -0.4570457994644658f, 1.445305721320277f,
                            -0.5900435899266435f};

// The helpers below are templates over T = float or vf (one Gaussian or LANES of them).

// Rotation matrix (row-major 3x3) of the normalised quaternion (w, x, y, z).
template <typename T>
inline void quat_to_rotmat(T w, T x, T y, T z, T R[9]) {
  R[0] = 1.f - 2.f * (y * y + z * z);
  R[1] = 2.f * (x * y - w * z);
  R[2] = 2.f * (x * z + w * y);
  R[3] = 2.f * (x * y + w * z);
  R[4] = 1.f - 2.f * (x * x + z * z);
  R[5] = 2.f * (y * z - w * x);
  R[6] = 2.f * (x * z - w * y);
  R[7] = 2.f * (y * z + w * x);
  R[8] = 1.f - 2.f * (x * x + y * y);
}

// Gradient of a loss w.r.t. (w, x, y, z) given its gradient G w.r.t. R = quat_to_rotmat(q).
template <typename T>
inline void quat_to_rotmat_vjp(T w, T x, T y, T z, const T G[9], T out[4]) {
  out[0] = 2.f * (-z * G[1] + y * G[2] + z * G[3] - x * G[5] - y * G[6] + x * G[7]);
  out[1] = 2.f * (y * G[1] + z * G[2] + y * G[3] - 2.f * x * G[4] - w * G[5] + z * G[6] +
                  w * G[7] - 2.f * x * G[8]);
  out[2] = 2.f * (-2.f * y * G[0] + x * G[1] + w * G[2] + x * G[3] + z * G[5] - w * G[6] +
                  z * G[7] - 2.f * y * G[8]);
  out[3] = 2.f * (-2.f * z * G[0] - w * G[1] + x * G[2] + w * G[3] - 2.f * z * G[4] + y * G[5] +
                  x * G[6] + y * G[7]);
}

// SH basis values b[k] and their partial derivatives d[k][0..2] w.r.t. the (unit) direction
// components, for k < (degree+1)^2. d may be null.
template <typename T>
inline void sh_basis(int degree, T x, T y, T z, T b[16], T (*d)[3]) {
  const T zero = lit<T>(0.f);
  b[0] = lit<T>(SH_C0);
  if (d) { d[0][0] = d[0][1] = d[0][2] = zero; }
  if (degree < 1) return;
  b[1] = -SH_C1 * y;
  b[2] = SH_C1 * z;
  b[3] = -SH_C1 * x;
  if (d) {
    d[1][0] = zero; d[1][1] = lit<T>(-SH_C1); d[1][2] = zero;
    d[2][0] = zero; d[2][1] = zero; d[2][2] = lit<T>(SH_C1);
    d[3][0] = lit<T>(-SH_C1); d[3][1] = zero; d[3][2] = zero;
  }
  if (degree < 2) return;
  const T xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
  b[4] = SH_C2[0] * xy;
  b[5] = SH_C2[1] * yz;
  b[6] = SH_C2[2] * (2.f * zz - xx - yy);
  b[7] = SH_C2[3] * xz;
  b[8] = SH_C2[4] * (xx - yy);
  if (d) {
    d[4][0] = SH_C2[0] * y; d[4][1] = SH_C2[0] * x; d[4][2] = zero;
    d[5][0] = zero; d[5][1] = SH_C2[1] * z; d[5][2] = SH_C2[1] * y;
    d[6][0] = -2.f * SH_C2[2] * x; d[6][1] = -2.f * SH_C2[2] * y; d[6][2] = 4.f * SH_C2[2] * z;
    d[7][0] = SH_C2[3] * z; d[7][1] = zero; d[7][2] = SH_C2[3] * x;
    d[8][0] = 2.f * SH_C2[4] * x; d[8][1] = -2.f * SH_C2[4] * y; d[8][2] = zero;
  }
  if (degree < 3) return;
  b[9] = SH_C3[0] * y * (3.f * xx - yy);
  b[10] = SH_C3[1] * xy * z;
  b[11] = SH_C3[2] * y * (4.f * zz - xx - yy);
  b[12] = SH_C3[3] * z * (2.f * zz - 3.f * xx - 3.f * yy);
  b[13] = SH_C3[4] * x * (4.f * zz - xx - yy);
  b[14] = SH_C3[5] * z * (xx - yy);
  b[15] = SH_C3[6] * x * (xx - 3.f * yy);
  if (d) {
    d[9][0] = 6.f * SH_C3[0] * xy; d[9][1] = SH_C3[0] * (3.f * xx - 3.f * yy); d[9][2] = zero;
    d[10][0] = SH_C3[1] * yz; d[10][1] = SH_C3[1] * xz; d[10][2] = SH_C3[1] * xy;
    d[11][0] = -2.f * SH_C3[2] * xy;
    d[11][1] = SH_C3[2] * (4.f * zz - xx - 3.f * yy);
    d[11][2] = 8.f * SH_C3[2] * yz;
    d[12][0] = -6.f * SH_C3[3] * xz;
    d[12][1] = -6.f * SH_C3[3] * yz;
    d[12][2] = SH_C3[3] * (6.f * zz - 3.f * xx - 3.f * yy);
    d[13][0] = SH_C3[4] * (4.f * zz - 3.f * xx - yy);
    d[13][1] = -2.f * SH_C3[4] * xy;
    d[13][2] = 8.f * SH_C3[4] * xz;
    d[14][0] = 2.f * SH_C3[5] * xz; d[14][1] = -2.f * SH_C3[5] * yz;
    d[14][2] = SH_C3[5] * (xx - yy);
    d[15][0] = SH_C3[6] * (3.f * xx - 3.f * yy); d[15][1] = -6.f * SH_C3[6] * xy; d[15][2] = zero;
  }
}

}  // namespace gush3r
