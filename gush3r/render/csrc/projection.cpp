// Projection of 3D Gaussians to screen space (EWA splatting) and view-dependent colour from
// spherical harmonics, forward and backward, on the CPU.
//
// Per Gaussian: camera-space mean t = W m + w; covariance Sigma = M M^T with M = R(q) diag(s);
// camera covariance C = W Sigma W^T; 2D covariance J C J^T + eps2d I with the perspective
// Jacobian J evaluated at the (frustum-clamped) mean, as gsplat's classic mode does.
//
// Both passes run LANES Gaussians at a time in SIMD lanes (simd.h): each block gathers its
// Gaussians' attributes into vectors, computes every lane without branches (a lane mask
// records which are culled) and writes back the lanes that survive. Threads take blocks.
#include <torch/types.h>  // not torch/extension.h: no pybind11 and Python headers (2.3x faster to compile)

#include <algorithm>
#include <cmath>

#include "common.h"
#include "ops.h"
#include "parallel.h"
#include "simd.h"

namespace gush3r {
namespace {

struct Cam {
  float W[9];  // world-to-camera rotation, row-major
  float w[3];  // world-to-camera translation
  float fx, fy, cx, cy;
  float campos[3];  // camera centre in world coordinates
  int width, height;
  float lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg;  // frustum clamp of x/z and y/z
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
  const float tan_fovx = 0.5f * width / c.fx;
  const float tan_fovy = 0.5f * height / c.fy;
  c.lim_x_pos = (width - c.cx) / c.fx + 0.3f * tan_fovx;
  c.lim_x_neg = c.cx / c.fx + 0.3f * tan_fovx;
  c.lim_y_pos = (height - c.cy) / c.fy + 0.3f * tan_fovy;
  c.lim_y_neg = c.cy / c.fy + 0.3f * tan_fovy;
  return c;
}

// C = A B for row-major 3x3 matrices of lanes; A or B may be a float camera matrix.
template <typename TA, typename TB>
inline void matmul3(const TA A[9], const TB B[9], vf C[9]) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      C[i * 3 + j] = A[i * 3 + 0] * B[0 * 3 + j] + A[i * 3 + 1] * B[1 * 3 + j] +
                     A[i * 3 + 2] * B[2 * 3 + j];
}

// C = A B^T
template <typename TB>
inline void matmul3_bt(const vf A[9], const TB B[9], vf C[9]) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      C[i * 3 + j] = A[i * 3 + 0] * B[j * 3 + 0] + A[i * 3 + 1] * B[j * 3 + 1] +
                     A[i * 3 + 2] * B[j * 3 + 2];
}

// C = A^T B
inline void matmul3_at(const float A[9], const vf B[9], vf C[9]) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      C[i * 3 + j] = A[0 * 3 + i] * B[0 * 3 + j] + A[1 * 3 + i] * B[1 * 3 + j] +
                     A[2 * 3 + i] * B[2 * 3 + j];
}

// The attributes of one block of LANES consecutive Gaussians [g0, g0 + LANES), gathered into
// lanes. Lanes past the last Gaussian repeat it and are masked out by `in`.
struct Block {
  vf m[3], q[4], s[3];
  vi in;  // lanes that hold a Gaussian
};

inline Block load_block(const float* pm, const float* pq, const float* ps, int64_t g0,
                        int64_t N) {
  Block B;
  const int64_t last = N - 1;
  for (int l = 0; l < LANES; ++l) {
    const int64_t g = std::min<int64_t>(g0 + l, last);
    for (int i = 0; i < 3; ++i) B.m[i][l] = pm[3 * g + i];
    for (int i = 0; i < 4; ++i) B.q[i][l] = pq[4 * g + i];
    for (int i = 0; i < 3; ++i) B.s[i][l] = ps[3 * g + i];
    B.in[l] = g0 + l <= last ? -1 : 0;
  }
  return B;
}

// Everything the forward pass computes for a block that the backward pass reuses.
struct Proj {
  vf q[4];      // normalised quaternion
  vf qnorm;
  vf R[9];      // rotation of the Gaussian
  vf M[9];      // R diag(s)
  vf C[9];      // camera-space covariance
  vf t[3];      // camera-space mean
  vf ux, uy;    // clamped x/z, y/z used by the Jacobian
  vi clamp_x, clamp_y;
  vf J00, J02, J11, J12;  // the 2x3 Jacobian's non-zero entries (J01 = J10 = 0)
  vf cov[3];    // 2D covariance (a, b, c) incl. eps2d
  vf conic[3];  // inverse of cov (a, b, c)
  vf mean2d[2];
};

// Projects a block; returns the mask of lanes not culled before their 2D covariance exists
// (depth outside [near, far], zero quaternion, non-positive determinant).
inline vi project_block(const Cam& cam, const Block& B, float eps2d, float near_plane,
                        float far_plane, Proj& P) {
  for (int i = 0; i < 3; ++i)
    P.t[i] = cam.W[i * 3 + 0] * B.m[0] + cam.W[i * 3 + 1] * B.m[1] + cam.W[i * 3 + 2] * B.m[2] +
             cam.w[i];
  const vf tz = P.t[2];
  vi ok = B.in & (tz >= near_plane) & (tz <= far_plane);
  const vf qn = vsqrt(B.q[0] * B.q[0] + B.q[1] * B.q[1] + B.q[2] * B.q[2] + B.q[3] * B.q[3]);
  ok &= qn > 0.f;
  P.qnorm = qn;
  for (int i = 0; i < 4; ++i) P.q[i] = B.q[i] / qn;
  quat_to_rotmat(P.q[0], P.q[1], P.q[2], P.q[3], P.R);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) P.M[i * 3 + j] = P.R[i * 3 + j] * B.s[j];
  vf Sigma[9], tmp[9];
  matmul3_bt(P.M, P.M, Sigma);       // M M^T
  matmul3(cam.W, Sigma, tmp);        // W Sigma
  matmul3_bt(tmp, cam.W, P.C);       // W Sigma W^T

  const vf rz = 1.f / tz;
  const vf x = P.t[0] * rz, y = P.t[1] * rz;
  P.clamp_x = (x > cam.lim_x_pos) | (x < -cam.lim_x_neg);
  P.clamp_y = (y > cam.lim_y_pos) | (y < -cam.lim_y_neg);
  P.ux = vmin(splat(cam.lim_x_pos), vmax(splat(-cam.lim_x_neg), x));
  P.uy = vmin(splat(cam.lim_y_pos), vmax(splat(-cam.lim_y_neg), y));
  P.J00 = cam.fx * rz;
  P.J02 = -cam.fx * P.ux * rz;
  P.J11 = cam.fy * rz;
  P.J12 = -cam.fy * P.uy * rz;
  // cov2d = J C J^T
  const vf* C = P.C;
  const vf JC00 = P.J00 * C[0] + P.J02 * C[6], JC02 = P.J00 * C[2] + P.J02 * C[8];
  const vf JC11 = P.J11 * C[4] + P.J12 * C[7], JC12 = P.J11 * C[5] + P.J12 * C[8];
  const vf c00 = JC00 * P.J00 + JC02 * P.J02 + eps2d;
  const vf c01 = (P.J00 * C[1] + P.J02 * C[7]) * P.J11 + JC02 * P.J12;
  const vf c11 = JC11 * P.J11 + JC12 * P.J12 + eps2d;
  P.cov[0] = c00;
  P.cov[1] = c01;
  P.cov[2] = c11;
  const vf det = c00 * c11 - c01 * c01;
  ok &= det > 0.f;
  const vf idet = 1.f / det;
  P.conic[0] = c11 * idet;
  P.conic[1] = -c01 * idet;
  P.conic[2] = c00 * idet;
  P.mean2d[0] = cam.fx * x + cam.cx;
  P.mean2d[1] = cam.fy * y + cam.cy;
  return ok;
}

// Unit direction from the camera centre to each mean (0 where the mean is the centre), and
// 1/|v| (0 there).
inline void view_dirs(const Cam& cam, const Block& B, vf dir[3], vf& inv) {
  const vf v0 = B.m[0] - cam.campos[0], v1 = B.m[1] - cam.campos[1], v2 = B.m[2] - cam.campos[2];
  const vf vn = vsqrt(v0 * v0 + v1 * v1 + v2 * v2);
  inv = select(vn > 0.f, 1.f / vn, splat(0.f));
  dir[0] = v0 * inv;
  dir[1] = v1 * inv;
  dir[2] = v2 * inv;
}

// The nb x 3 SH coefficients of the block's lanes (sh is (N, KB, 3)).
inline void load_sh(const float* psh, int64_t KB, int nb, int64_t g0, int64_t N,
                    vf shv[16][3]) {
  const int64_t stride = KB * 3;
  if (g0 + LANES <= N) {
    const float* base = psh + g0 * stride;
    for (int k = 0; k < nb; ++k)
      for (int c = 0; c < 3; ++c) shv[k][c] = gather(base + k * 3 + c, stride);
    return;
  }
  for (int l = 0; l < LANES; ++l) {
    const float* src = psh + std::min<int64_t>(g0 + l, N - 1) * stride;
    for (int k = 0; k < nb; ++k)
      for (int c = 0; c < 3; ++c) shv[k][c][l] = src[k * 3 + c];
  }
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
  prepare_gaussians(means, quats, scales, opacities, sh);
  check_cpu_float(viewmat, "viewmat", 2);
  check_cpu_float(K, "K", 2);
  TORCH_CHECK(sh_degree >= 0 && sh_degree <= 3 && (sh_degree + 1) * (sh_degree + 1) <= sh.size(1),
              "gush3r cpu rasterizer: sh_degree must be in 0..3 and fit sh's ", sh.size(1),
              " coefficients, got ", sh_degree);
  const int64_t N = means.size(0);
  const int64_t KB = sh.size(1);
  const Cam cam = make_cam(viewmat, K, static_cast<int>(width), static_cast<int>(height));
  auto f32 = means.options();
  auto means2d = zeros_output({N, 2}, f32);
  auto conics = zeros_output({N, 3}, f32);
  auto depths = zeros_output({N}, f32);
  auto colors = zeros_output({N, 3}, f32);
  auto radii = zeros_output({N, 2}, f32.dtype(torch::kInt32));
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
  const int nb = (deg + 1) * (deg + 1);
  const int64_t blocks = (N + LANES - 1) / LANES;

  parallel_range(blocks, 256, [&](int64_t bb, int64_t be) {
    for (int64_t blk = bb; blk < be; ++blk) {
      const int64_t g0 = blk * LANES;
      const Block B = load_block(pm, pq, ps, g0, N);
      Proj P;
      vi ok = project_block(cam, B, e2, np, fp, P);
      vf op;
      for (int l = 0; l < LANES; ++l) op[l] = po[std::min<int64_t>(g0 + l, N - 1)];
      ok &= op >= amin;
      if (!any(ok)) continue;
      // opacity-aware extent (gsplat): where op * exp(-r^2/2) falls below alpha_min
      const vf extend = vmin(splat(3.33f), vsqrt(2.f * vlog(op / amin)));
      // radii are capped at 2^30 px so that they fit an int (such a box covers any image)
      const vf rx = vmin(vceil(extend * vsqrt(P.cov[0])), splat(1073741824.f));
      const vf ry = vmin(vceil(extend * vsqrt(P.cov[2])), splat(1073741824.f));
      ok &= (rx > 0.f) | (ry > 0.f);
      ok &= (P.mean2d[0] + rx > 0.f) & (P.mean2d[0] - rx < static_cast<float>(cam.width)) &
            (P.mean2d[1] + ry > 0.f) & (P.mean2d[1] - ry < static_cast<float>(cam.height));
      if (!any(ok)) continue;
      // colour
      vf dir[3], inv;
      view_dirs(cam, B, dir, inv);
      vf basis[16];
      sh_basis(deg, dir[0], dir[1], dir[2], basis, static_cast<vf(*)[3]>(nullptr));
      vf shv[16][3];
      load_sh(psh, KB, nb, g0, N, shv);
      vf col[3];
      for (int c = 0; c < 3; ++c) {
        vf acc = splat(0.5f);
        for (int k = 0; k < nb; ++k) acc += basis[k] * shv[k][c];
        col[c] = vmax(acc, splat(0.f));
      }
      for (int l = 0; l < LANES; ++l) {
        if (!ok[l]) continue;
        const int64_t g = g0 + l;
        orad[2 * g] = static_cast<int32_t>(rx[l]);
        orad[2 * g + 1] = static_cast<int32_t>(ry[l]);
        o2[2 * g] = P.mean2d[0][l];
        o2[2 * g + 1] = P.mean2d[1][l];
        for (int i = 0; i < 3; ++i) oc[3 * g + i] = P.conic[i][l];
        od[g] = P.t[2][l];
        for (int c = 0; c < 3; ++c) ocol[3 * g + c] = col[c][l];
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
  // every element is written once below (zeros for the Gaussians not drawn)
  auto vm = empty_output(means.sizes(), means.options());
  auto vq = empty_output(quats.sizes(), quats.options());
  auto vs = empty_output(scales.sizes(), scales.options());
  auto vsh = empty_output(sh.sizes(), sh.options());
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
  const int64_t blocks = (N + LANES - 1) / LANES;
  const vf zero = splat(0.f);
  auto write_zeros = [&](int64_t g) {
    for (int j = 0; j < 3; ++j) om[3 * g + j] = 0.f;
    for (int i = 0; i < 4; ++i) oq[4 * g + i] = 0.f;
    for (int j = 0; j < 3; ++j) os[3 * g + j] = 0.f;
    std::fill(osh + g * KB * 3, osh + (g + 1) * KB * 3, 0.f);
  };

  parallel_range(blocks, 256, [&](int64_t bb, int64_t be) {
    for (int64_t blk = bb; blk < be; ++blk) {
      const int64_t g0 = blk * LANES;
      const int lanes = static_cast<int>(std::min<int64_t>(LANES, N - g0));
      vi drawn;
      for (int l = 0; l < LANES; ++l) {
        const int64_t g = std::min<int64_t>(g0 + l, N - 1);
        drawn[l] = (g0 + l < N && (prad[2 * g] > 0 || prad[2 * g + 1] > 0)) ? -1 : 0;
      }
      vi ok = drawn;
      Proj P;
      Block B;
      if (any(drawn)) {
        B = load_block(pm, pq, ps, g0, N);
        ok &= project_block(cam, B, e2, np, fp, P);
      }
      if (!any(ok)) {
        for (int l = 0; l < lanes; ++l) write_zeros(g0 + l);
        continue;
      }
      // incoming gradients of the block's lanes
      vf gm[2], gq[3], gdep, gcl_in[3];
      for (int l = 0; l < LANES; ++l) {
        const int64_t g = std::min<int64_t>(g0 + l, N - 1);
        gm[0][l] = g2[2 * g];
        gm[1][l] = g2[2 * g + 1];
        for (int i = 0; i < 3; ++i) gq[i][l] = gc[3 * g + i];
        gdep[l] = gd[g];
        for (int c = 0; c < 3; ++c) gcl_in[c][l] = gcol[3 * g + c];
      }
      vf vt[3];  // gradient w.r.t. the camera-space mean
      const vf tz = P.t[2], rz = 1.f / tz, rz2 = rz * rz;
      // mean2d = (fx tx/tz + cx, fy ty/tz + cy)
      vt[0] = gm[0] * cam.fx * rz;
      vt[1] = gm[1] * cam.fy * rz;
      vt[2] = -(gm[0] * cam.fx * P.t[0] + gm[1] * cam.fy * P.t[1]) * rz2;
      vt[2] += gdep;
      // conic = inverse(cov):  dL/dcov = -Q G Q with G the symmetric gradient of Q
      const vf qa = P.conic[0], qb = P.conic[1], qc = P.conic[2];
      const vf Ga = gq[0], Gb = 0.5f * gq[1], Gc = gq[2];
      const vf QG00 = qa * Ga + qb * Gb, QG01 = qa * Gb + qb * Gc;
      const vf QG10 = qb * Ga + qc * Gb, QG11 = qb * Gb + qc * Gc;
      const vf S00 = -(QG00 * qa + QG01 * qb);
      const vf S01 = -(QG00 * qb + QG01 * qc);
      const vf S11 = -(QG10 * qb + QG11 * qc);
      // cov = J C J^T:  dL/dC = J^T GS J ; dL/dJ = 2 GS J C, with J = [[J00 0 J02],[0 J11 J12]]
      const vf GSJ[6] = {S00 * P.J00, S01 * P.J11, S00 * P.J02 + S01 * P.J12,
                         S01 * P.J00, S11 * P.J11, S01 * P.J02 + S11 * P.J12};
      vf GC[9];
      GC[0] = P.J00 * GSJ[0];
      GC[1] = P.J00 * GSJ[1];
      GC[2] = P.J00 * GSJ[2];
      GC[3] = P.J11 * GSJ[3];
      GC[4] = P.J11 * GSJ[4];
      GC[5] = P.J11 * GSJ[5];
      GC[6] = P.J02 * GSJ[0] + P.J12 * GSJ[3];
      GC[7] = P.J02 * GSJ[1] + P.J12 * GSJ[4];
      GC[8] = P.J02 * GSJ[2] + P.J12 * GSJ[5];
      vf GJ[6];
      for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j)
          GJ[i * 3 + j] = 2.f * (GSJ[i * 3 + 0] * P.C[0 * 3 + j] + GSJ[i * 3 + 1] * P.C[1 * 3 + j] +
                                 GSJ[i * 3 + 2] * P.C[2 * 3 + j]);
      // J00 = fx/tz, J02 = -fx ux/tz, J11 = fy/tz, J12 = -fy uy/tz, ux = tx/tz unless clamped
      vt[2] += -GJ[0] * cam.fx * rz2 - GJ[4] * cam.fy * rz2;
      {
        const vf dux_dtx = select(P.clamp_x, zero, rz);
        const vf dux_dtz = select(P.clamp_x, zero, -P.t[0] * rz2);
        vt[0] += GJ[2] * (-cam.fx * dux_dtx * rz);
        vt[2] += GJ[2] * (-cam.fx * dux_dtz * rz + cam.fx * P.ux * rz2);
        const vf duy_dty = select(P.clamp_y, zero, rz);
        const vf duy_dtz = select(P.clamp_y, zero, -P.t[1] * rz2);
        vt[1] += GJ[5] * (-cam.fy * duy_dty * rz);
        vt[2] += GJ[5] * (-cam.fy * duy_dtz * rz + cam.fy * P.uy * rz2);
      }
      // C = W Sigma W^T:  dL/dSigma = W^T GC W
      vf tmp[9], GSig[9];
      matmul3_at(cam.W, GC, tmp);
      matmul3(tmp, cam.W, GSig);
      // Sigma = M M^T:  dL/dM = (GSig + GSig^T) M
      vf GSym[9];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) GSym[i * 3 + j] = GSig[i * 3 + j] + GSig[j * 3 + i];
      vf GM[9];
      matmul3(GSym, P.M, GM);
      vf GR[9], gs[3];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) GR[i * 3 + j] = GM[i * 3 + j] * B.s[j];
      for (int j = 0; j < 3; ++j)
        gs[j] = GM[0 * 3 + j] * P.R[0 * 3 + j] + GM[1 * 3 + j] * P.R[1 * 3 + j] +
                GM[2 * 3 + j] * P.R[2 * 3 + j];
      vf gqn[4], gquat[4];
      quat_to_rotmat_vjp(P.q[0], P.q[1], P.q[2], P.q[3], GR, gqn);
      const vf dotq = gqn[0] * P.q[0] + gqn[1] * P.q[1] + gqn[2] * P.q[2] + gqn[3] * P.q[3];
      for (int i = 0; i < 4; ++i) gquat[i] = (gqn[i] - P.q[i] * dotq) / P.qnorm;
      // t = W m + w
      vf gmean[3];
      for (int j = 0; j < 3; ++j)
        gmean[j] = cam.W[0 * 3 + j] * vt[0] + cam.W[1 * 3 + j] * vt[1] + cam.W[2 * 3 + j] * vt[2];
      // colour = max(0, 0.5 + sum_k basis_k(dir) sh_k)
      vf dir[3], inv;
      view_dirs(cam, B, dir, inv);
      vf basis[16], dbasis[16][3];
      sh_basis(deg, dir[0], dir[1], dir[2], basis, dbasis);
      vf shv[16][3];
      load_sh(psh, KB, nb, g0, N, shv);
      vf gcl[3];
      for (int c = 0; c < 3; ++c) {
        vf acc = splat(0.5f);
        for (int k = 0; k < nb; ++k) acc += basis[k] * shv[k][c];
        gcl[c] = select(acc >= 0.f, gcl_in[c], zero);
      }
      vf gdir[3] = {zero, zero, zero};
      for (int k = 0; k < nb; ++k) {
        const vf sg = shv[k][0] * gcl[0] + shv[k][1] * gcl[1] + shv[k][2] * gcl[2];
        gdir[0] += sg * dbasis[k][0];
        gdir[1] += sg * dbasis[k][1];
        gdir[2] += sg * dbasis[k][2];
      }
      if (deg > 0) {
        const vf dd = gdir[0] * dir[0] + gdir[1] * dir[1] + gdir[2] * dir[2];
        for (int j = 0; j < 3; ++j) gmean[j] += (gdir[j] - dir[j] * dd) * inv;  // inv = 0 at |v| = 0
      }
      for (int l = 0; l < lanes; ++l) {
        const int64_t g = g0 + l;
        if (!ok[l]) {
          write_zeros(g);
          continue;
        }
        for (int j = 0; j < 3; ++j) om[3 * g + j] = gmean[j][l];
        for (int i = 0; i < 4; ++i) oq[4 * g + i] = gquat[i][l];
        for (int j = 0; j < 3; ++j) os[3 * g + j] = gs[j][l];
        float* oshg = osh + g * KB * 3;
        for (int k = 0; k < nb; ++k)
          for (int c = 0; c < 3; ++c) oshg[k * 3 + c] = basis[k][l] * gcl[c][l];
        std::fill(oshg + nb * 3, oshg + KB * 3, 0.f);  // bands above sh_degree
      }
    }
  });
  return {vm, vq, vs, vsh};
}

}  // namespace gush3r
