// Projection of 3D Gaussians to screen space (EWA splatting) and view-dependent colour from
// spherical harmonics, forward and backward, on the CPU.
//
// Per Gaussian: camera-space mean t = W m + w; covariance Sigma = M M^T with M = R(q) diag(s);
// camera covariance C = W Sigma W^T; 2D covariance J C J^T + eps2d I with the perspective
// Jacobian J evaluated at the (frustum-clamped) mean, as gsplat's classic mode does.
#include <torch/types.h>  // not torch/extension.h: no pybind11 and Python headers (2.3x faster to compile)
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>

#include "common.h"
#include "ops.h"

namespace gush3r {
namespace {

struct Cam {
  float W[9];  // world-to-camera rotation, row-major
  float w[3];  // world-to-camera translation
  float fx, fy, cx, cy;
  float campos[3];  // camera centre in world coordinates
  int width, height;
};

Cam make_cam(const torch::Tensor& viewmat, const torch::Tensor& K, int width, int height) {
  auto vm = viewmat.contiguous().to(torch::kFloat32);
  auto kk = K.contiguous().to(torch::kFloat32);
  const float* v = vm.data_ptr<float>();
  const float* k = kk.data_ptr<float>();
  Cam c;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.W[i * 3 + j] = v[i * 4 + j];
    c.w[i] = v[i * 4 + 3];
  }
  for (int j = 0; j < 3; ++j) {
    c.campos[j] = -(c.W[0 * 3 + j] * c.w[0] + c.W[1 * 3 + j] * c.w[1] + c.W[2 * 3 + j] * c.w[2]);
  }
  c.fx = k[0];
  c.fy = k[4];
  c.cx = k[2];
  c.cy = k[5];
  c.width = width;
  c.height = height;
  return c;
}

inline void matmul3(const float A[9], const float B[9], float C[9]) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      C[i * 3 + j] = A[i * 3 + 0] * B[0 * 3 + j] + A[i * 3 + 1] * B[1 * 3 + j] +
                     A[i * 3 + 2] * B[2 * 3 + j];
}

// C = A B^T
inline void matmul3_bt(const float A[9], const float B[9], float C[9]) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      C[i * 3 + j] = A[i * 3 + 0] * B[j * 3 + 0] + A[i * 3 + 1] * B[j * 3 + 1] +
                     A[i * 3 + 2] * B[j * 3 + 2];
}

// C = A^T B
inline void matmul3_at(const float A[9], const float B[9], float C[9]) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      C[i * 3 + j] = A[0 * 3 + i] * B[0 * 3 + j] + A[1 * 3 + i] * B[1 * 3 + j] +
                     A[2 * 3 + i] * B[2 * 3 + j];
}

// Everything the forward pass computes for one Gaussian that the backward pass reuses.
struct Proj {
  float q[4];      // normalised quaternion
  float qnorm;
  float R[9];      // rotation of the Gaussian
  float M[9];      // R diag(s)
  float C[9];      // camera-space covariance
  float t[3];      // camera-space mean
  float ux, uy;    // clamped x/z, y/z used by the Jacobian
  bool clamp_x, clamp_y;
  float J[6];      // 2x3 Jacobian, row-major
  float cov[3];    // 2D covariance (a, b, c) incl. eps2d
  float conic[3];  // inverse of cov (a, b, c)
  float mean2d[2];
};

// Returns false when the Gaussian is culled before its 2D covariance exists.
inline bool project_one(const Cam& cam, const float* m, const float* qin, const float* s,
                        float eps2d, float near_plane, float far_plane, Proj& P) {
  for (int i = 0; i < 3; ++i)
    P.t[i] = cam.W[i * 3 + 0] * m[0] + cam.W[i * 3 + 1] * m[1] + cam.W[i * 3 + 2] * m[2] + cam.w[i];
  const float tz = P.t[2];
  if (!(tz >= near_plane) || !(tz <= far_plane)) return false;
  const float qn = std::sqrt(qin[0] * qin[0] + qin[1] * qin[1] + qin[2] * qin[2] + qin[3] * qin[3]);
  if (!(qn > 0.f)) return false;
  P.qnorm = qn;
  for (int i = 0; i < 4; ++i) P.q[i] = qin[i] / qn;
  quat_to_rotmat(P.q[0], P.q[1], P.q[2], P.q[3], P.R);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) P.M[i * 3 + j] = P.R[i * 3 + j] * s[j];
  float Sigma[9], tmp[9];
  matmul3_bt(P.M, P.M, Sigma);       // M M^T
  matmul3(cam.W, Sigma, tmp);        // W Sigma
  matmul3_bt(tmp, cam.W, P.C);       // W Sigma W^T

  const float tan_fovx = 0.5f * cam.width / cam.fx;
  const float tan_fovy = 0.5f * cam.height / cam.fy;
  const float lim_x_pos = (cam.width - cam.cx) / cam.fx + 0.3f * tan_fovx;
  const float lim_x_neg = cam.cx / cam.fx + 0.3f * tan_fovx;
  const float lim_y_pos = (cam.height - cam.cy) / cam.fy + 0.3f * tan_fovy;
  const float lim_y_neg = cam.cy / cam.fy + 0.3f * tan_fovy;
  const float rz = 1.f / tz;
  const float x = P.t[0] * rz, y = P.t[1] * rz;
  P.clamp_x = x > lim_x_pos || x < -lim_x_neg;
  P.clamp_y = y > lim_y_pos || y < -lim_y_neg;
  P.ux = std::min(lim_x_pos, std::max(-lim_x_neg, x));
  P.uy = std::min(lim_y_pos, std::max(-lim_y_neg, y));
  P.J[0] = cam.fx * rz;
  P.J[1] = 0.f;
  P.J[2] = -cam.fx * P.ux * rz;
  P.J[3] = 0.f;
  P.J[4] = cam.fy * rz;
  P.J[5] = -cam.fy * P.uy * rz;
  // cov2d = J C J^T
  float JC[6];
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 3; ++j)
      JC[i * 3 + j] = P.J[i * 3 + 0] * P.C[0 * 3 + j] + P.J[i * 3 + 1] * P.C[1 * 3 + j] +
                      P.J[i * 3 + 2] * P.C[2 * 3 + j];
  const float c00 = JC[0] * P.J[0] + JC[1] * P.J[1] + JC[2] * P.J[2] + eps2d;
  const float c01 = JC[0] * P.J[3] + JC[1] * P.J[4] + JC[2] * P.J[5];
  const float c11 = JC[3] * P.J[3] + JC[4] * P.J[4] + JC[5] * P.J[5] + eps2d;
  P.cov[0] = c00;
  P.cov[1] = c01;
  P.cov[2] = c11;
  const float det = c00 * c11 - c01 * c01;
  if (!(det > 0.f)) return false;
  const float idet = 1.f / det;
  P.conic[0] = c11 * idet;
  P.conic[1] = -c01 * idet;
  P.conic[2] = c00 * idet;
  P.mean2d[0] = cam.fx * x + cam.cx;
  P.mean2d[1] = cam.fy * y + cam.cy;
  return true;
}

}  // namespace

// means (N,3), quats (N,4), scales (N,3), opacities (N,), sh (N,K,3); viewmat (4,4) world-to-camera;
// K (3,3). Returns means2d (N,2), conics (N,3), depths (N,), radii (N,2) int32 (0 = culled),
// colors (N,3) = max(0, 0.5 + SH(dir)) with dir from the camera centre to the mean.
std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor quats,
                                           torch::Tensor scales, torch::Tensor opacities,
                                           torch::Tensor sh, torch::Tensor viewmat,
                                           torch::Tensor K, int64_t width, int64_t height,
                                           int64_t sh_degree, double eps2d, double near_plane,
                                           double far_plane, double alpha_min) {
  check_cpu_float(means, "means", 2);
  check_cpu_float(quats, "quats", 2);
  check_cpu_float(scales, "scales", 2);
  check_cpu_float(opacities, "opacities", 1);
  check_cpu_float(sh, "sh", 3);
  check_cpu_float(viewmat, "viewmat", 2);
  check_cpu_float(K, "K", 2);
  TORCH_CHECK(sh_degree >= 0 && sh_degree <= 3 && (sh_degree + 1) * (sh_degree + 1) <= sh.size(1),
              "gush3r cpu rasterizer: sh_degree must be in 0..3 and fit sh's ", sh.size(1),
              " coefficients, got ", sh_degree);
  means = means.contiguous();
  quats = quats.contiguous();
  scales = scales.contiguous();
  opacities = opacities.contiguous();
  sh = sh.contiguous();
  const int64_t N = means.size(0);
  const int64_t KB = sh.size(1);
  const Cam cam = make_cam(viewmat, K, static_cast<int>(width), static_cast<int>(height));
  auto f32 = means.options();
  auto means2d = torch::zeros({N, 2}, f32);
  auto conics = torch::zeros({N, 3}, f32);
  auto depths = torch::zeros({N}, f32);
  auto colors = torch::zeros({N, 3}, f32);
  auto radii = torch::zeros({N, 2}, f32.dtype(torch::kInt32));
  const float* pm = means.data_ptr<float>();
  const float* pq = quats.data_ptr<float>();
  const float* ps = scales.data_ptr<float>();
  const float* po = opacities.data_ptr<float>();
  const float* psh = sh.data_ptr<float>();
  float* o2 = means2d.data_ptr<float>();
  float* oc = conics.data_ptr<float>();
  float* od = depths.data_ptr<float>();
  float* ocol = colors.data_ptr<float>();
  int32_t* orad = radii.data_ptr<int32_t>();
  const float e2 = static_cast<float>(eps2d), np = static_cast<float>(near_plane),
              fp = static_cast<float>(far_plane), amin = static_cast<float>(alpha_min);
  const int deg = static_cast<int>(sh_degree);

  at::parallel_for(0, N, 2048, [&](int64_t b, int64_t e) {
    for (int64_t g = b; g < e; ++g) {
      Proj P;
      if (!project_one(cam, pm + 3 * g, pq + 4 * g, ps + 3 * g, e2, np, fp, P)) continue;
      const float op = po[g];
      if (!(op >= amin)) continue;
      // opacity-aware extent (gsplat): where op * exp(-r^2/2) falls below alpha_min
      const float extend = std::min(3.33f, std::sqrt(2.f * std::log(op / amin)));
      // radii are capped at 2^30 px so that they fit an int (such a box covers any image)
      const float rx = std::min(std::ceil(extend * std::sqrt(P.cov[0])), 1073741824.f);
      const float ry = std::min(std::ceil(extend * std::sqrt(P.cov[2])), 1073741824.f);
      if (rx <= 0.f && ry <= 0.f) continue;
      if (P.mean2d[0] + rx <= 0.f || P.mean2d[0] - rx >= cam.width || P.mean2d[1] + ry <= 0.f ||
          P.mean2d[1] - ry >= cam.height)
        continue;
      orad[2 * g] = static_cast<int32_t>(rx);
      orad[2 * g + 1] = static_cast<int32_t>(ry);
      o2[2 * g] = P.mean2d[0];
      o2[2 * g + 1] = P.mean2d[1];
      oc[3 * g] = P.conic[0];
      oc[3 * g + 1] = P.conic[1];
      oc[3 * g + 2] = P.conic[2];
      od[g] = P.t[2];
      // colour
      float v[3] = {pm[3 * g] - cam.campos[0], pm[3 * g + 1] - cam.campos[1],
                    pm[3 * g + 2] - cam.campos[2]};
      const float vn = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
      const float inv = vn > 0.f ? 1.f / vn : 0.f;
      float basis[16];
      sh_basis(deg, v[0] * inv, v[1] * inv, v[2] * inv, basis, nullptr);
      const float* shg = psh + g * KB * 3;
      const int nb = (deg + 1) * (deg + 1);
      for (int c = 0; c < 3; ++c) {
        float acc = 0.5f;
        for (int k = 0; k < nb; ++k) acc += basis[k] * shg[k * 3 + c];
        ocol[3 * g + c] = acc > 0.f ? acc : 0.f;
      }
    }
  });
  return {means2d, conics, depths, radii, colors};
}

// Backward of project_forward for the Gaussians with radii > 0. Inputs are the forward inputs
// and the gradients w.r.t. means2d (N,2), conics (N,3), depths (N,), colors (N,3).
// Returns gradients w.r.t. means (N,3), quats (N,4), scales (N,3), sh (N,K,3).
std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor quats,
                                            torch::Tensor scales, torch::Tensor sh,
                                            torch::Tensor viewmat, torch::Tensor K,
                                            int64_t width, int64_t height, int64_t sh_degree,
                                            double eps2d, double near_plane, double far_plane,
                                            torch::Tensor radii, torch::Tensor v_means2d,
                                            torch::Tensor v_conics, torch::Tensor v_depths,
                                            torch::Tensor v_colors) {
  check_cpu_float(v_means2d, "grad of means2d", 2);
  check_cpu_float(v_conics, "grad of conics", 2);
  check_cpu_float(v_depths, "grad of depths", 1);
  check_cpu_float(v_colors, "grad of colors", 2);
  TORCH_CHECK(sh_degree >= 0 && sh_degree <= 3, "gush3r cpu rasterizer: sh_degree must be in 0..3");
  means = means.contiguous();
  quats = quats.contiguous();
  scales = scales.contiguous();
  sh = sh.contiguous();
  radii = radii.contiguous();
  v_means2d = v_means2d.contiguous();
  v_conics = v_conics.contiguous();
  v_depths = v_depths.contiguous();
  v_colors = v_colors.contiguous();
  const int64_t N = means.size(0);
  const int64_t KB = sh.size(1);
  const Cam cam = make_cam(viewmat, K, static_cast<int>(width), static_cast<int>(height));
  auto vm = torch::zeros_like(means);
  auto vq = torch::zeros_like(quats);
  auto vs = torch::zeros_like(scales);
  auto vsh = torch::zeros_like(sh);
  const float* pm = means.data_ptr<float>();
  const float* pq = quats.data_ptr<float>();
  const float* ps = scales.data_ptr<float>();
  const float* psh = sh.data_ptr<float>();
  const int32_t* prad = radii.data_ptr<int32_t>();
  const float* g2 = v_means2d.data_ptr<float>();
  const float* gc = v_conics.data_ptr<float>();
  const float* gd = v_depths.data_ptr<float>();
  const float* gcol = v_colors.data_ptr<float>();
  float* om = vm.data_ptr<float>();
  float* oq = vq.data_ptr<float>();
  float* os = vs.data_ptr<float>();
  float* osh = vsh.data_ptr<float>();
  const float e2 = static_cast<float>(eps2d), np = static_cast<float>(near_plane),
              fp = static_cast<float>(far_plane);
  const int deg = static_cast<int>(sh_degree);
  const int nb = (deg + 1) * (deg + 1);

  at::parallel_for(0, N, 2048, [&](int64_t b, int64_t e) {
    for (int64_t g = b; g < e; ++g) {
      if (prad[2 * g] <= 0 && prad[2 * g + 1] <= 0) continue;
      Proj P;
      if (!project_one(cam, pm + 3 * g, pq + 4 * g, ps + 3 * g, e2, np, fp, P)) continue;
      float vt[3] = {0.f, 0.f, 0.f};  // gradient w.r.t. the camera-space mean
      const float tz = P.t[2], rz = 1.f / tz, rz2 = rz * rz;
      // mean2d = (fx tx/tz + cx, fy ty/tz + cy)
      const float gmx = g2[2 * g], gmy = g2[2 * g + 1];
      vt[0] += gmx * cam.fx * rz;
      vt[1] += gmy * cam.fy * rz;
      vt[2] += -(gmx * cam.fx * P.t[0] + gmy * cam.fy * P.t[1]) * rz2;
      vt[2] += gd[g];
      // conic = inverse(cov):  dL/dcov = -Q G Q with G the symmetric gradient of Q
      const float qa = P.conic[0], qb = P.conic[1], qc = P.conic[2];
      const float Ga = gc[3 * g], Gb = 0.5f * gc[3 * g + 1], Gc = gc[3 * g + 2];
      // Q G
      const float QG00 = qa * Ga + qb * Gb, QG01 = qa * Gb + qb * Gc;
      const float QG10 = qb * Ga + qc * Gb, QG11 = qb * Gb + qc * Gc;
      // (Q G) Q
      const float S00 = -(QG00 * qa + QG01 * qb);
      const float S01 = -(QG00 * qb + QG01 * qc);
      const float S11 = -(QG10 * qb + QG11 * qc);
      const float GS[4] = {S00, S01, S01, S11};  // symmetric 2x2, row-major
      // cov = J C J^T:  dL/dC = J^T GS J ; dL/dJ = 2 GS J C
      float GSJ[6];
      for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j)
          GSJ[i * 3 + j] = GS[i * 2 + 0] * P.J[0 * 3 + j] + GS[i * 2 + 1] * P.J[1 * 3 + j];
      float GC[9];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
          GC[i * 3 + j] = P.J[0 * 3 + i] * GSJ[0 * 3 + j] + P.J[1 * 3 + i] * GSJ[1 * 3 + j];
      float GJ[6];
      for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j)
          GJ[i * 3 + j] = 2.f * (GSJ[i * 3 + 0] * P.C[0 * 3 + j] + GSJ[i * 3 + 1] * P.C[1 * 3 + j] +
                                 GSJ[i * 3 + 2] * P.C[2 * 3 + j]);
      // J00 = fx/tz, J02 = -fx ux/tz, J11 = fy/tz, J12 = -fy uy/tz, ux = tx/tz unless clamped
      vt[2] += -GJ[0] * cam.fx * rz2 - GJ[4] * cam.fy * rz2;
      {
        float dux_dtx = P.clamp_x ? 0.f : rz, dux_dtz = P.clamp_x ? 0.f : -P.t[0] * rz2;
        vt[0] += GJ[2] * (-cam.fx * dux_dtx * rz);
        vt[2] += GJ[2] * (-cam.fx * dux_dtz * rz + cam.fx * P.ux * rz2);
        float duy_dty = P.clamp_y ? 0.f : rz, duy_dtz = P.clamp_y ? 0.f : -P.t[1] * rz2;
        vt[1] += GJ[5] * (-cam.fy * duy_dty * rz);
        vt[2] += GJ[5] * (-cam.fy * duy_dtz * rz + cam.fy * P.uy * rz2);
      }
      // C = W Sigma W^T:  dL/dSigma = W^T GC W
      float tmp[9], GSig[9];
      matmul3_at(cam.W, GC, tmp);
      matmul3(tmp, cam.W, GSig);
      // Sigma = M M^T:  dL/dM = (GSig + GSig^T) M
      float GSym[9];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) GSym[i * 3 + j] = GSig[i * 3 + j] + GSig[j * 3 + i];
      float GM[9];
      matmul3(GSym, P.M, GM);
      const float* s = ps + 3 * g;
      float GR[9];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) GR[i * 3 + j] = GM[i * 3 + j] * s[j];
      for (int j = 0; j < 3; ++j)
        os[3 * g + j] = GM[0 * 3 + j] * P.R[0 * 3 + j] + GM[1 * 3 + j] * P.R[1 * 3 + j] +
                        GM[2 * 3 + j] * P.R[2 * 3 + j];
      float gqn[4];
      quat_to_rotmat_vjp(P.q[0], P.q[1], P.q[2], P.q[3], GR, gqn);
      const float dotq = gqn[0] * P.q[0] + gqn[1] * P.q[1] + gqn[2] * P.q[2] + gqn[3] * P.q[3];
      for (int i = 0; i < 4; ++i) oq[4 * g + i] = (gqn[i] - P.q[i] * dotq) / P.qnorm;
      // t = W m + w
      for (int j = 0; j < 3; ++j)
        om[3 * g + j] = cam.W[0 * 3 + j] * vt[0] + cam.W[1 * 3 + j] * vt[1] + cam.W[2 * 3 + j] * vt[2];
      // colour = max(0, 0.5 + sum_k basis_k(dir) sh_k)
      const float* m = pm + 3 * g;
      float v[3] = {m[0] - cam.campos[0], m[1] - cam.campos[1], m[2] - cam.campos[2]};
      const float vn = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
      const float inv = vn > 0.f ? 1.f / vn : 0.f;
      const float dir[3] = {v[0] * inv, v[1] * inv, v[2] * inv};
      float basis[16];
      float dbasis[16][3];
      sh_basis(deg, dir[0], dir[1], dir[2], basis, dbasis);
      const float* shg = psh + g * KB * 3;
      float* oshg = osh + g * KB * 3;
      float gcl[3];
      for (int c = 0; c < 3; ++c) {
        float acc = 0.5f;
        for (int k = 0; k < nb; ++k) acc += basis[k] * shg[k * 3 + c];
        gcl[c] = acc >= 0.f ? gcol[3 * g + c] : 0.f;
      }
      float gdir[3] = {0.f, 0.f, 0.f};
      for (int k = 0; k < nb; ++k) {
        float sg = 0.f;
        for (int c = 0; c < 3; ++c) {
          oshg[k * 3 + c] = basis[k] * gcl[c];
          sg += shg[k * 3 + c] * gcl[c];
        }
        gdir[0] += sg * dbasis[k][0];
        gdir[1] += sg * dbasis[k][1];
        gdir[2] += sg * dbasis[k][2];
      }
      if (deg > 0 && vn > 0.f) {
        const float dd = gdir[0] * dir[0] + gdir[1] * dir[1] + gdir[2] * dir[2];
        for (int j = 0; j < 3; ++j) om[3 * g + j] += (gdir[j] - dir[j] * dd) * inv;
      }
    }
  });
  return {vm, vq, vs, vsh};
}

}  // namespace gush3r
