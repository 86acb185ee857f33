// One fast pass over a scene's values before rendering: are all of them usable?
#include <torch/types.h>  // not torch/extension.h: no pybind11 and Python headers (2.3x faster to compile)

#include <atomic>
#include <cstring>

#include "common.h"
#include "ops.h"
#include "parallel.h"

namespace gush3r {
namespace {

// 1 where the float is NaN or +-inf (all exponent bits set), else 0; branch-free so that the
// loops below vectorise.
inline uint32_t not_finite(float v) {
  uint32_t b;
  std::memcpy(&b, &v, sizeof(float));
  return (b & 0x7f800000u) == 0x7f800000u;
}

inline uint32_t any_not_finite(const float* p, int64_t n) {
  uint32_t bad = 0;
  for (int64_t i = 0; i < n; ++i) bad |= not_finite(p[i]);
  return bad;
}

}  // namespace

// True when every value is finite, every scale > 0, every opacity in [0, 1] and no quaternion
// is zero: the checks of Gaussians.validate(check_values=True, quat_atol=inf), in one parallel
// pass at memory speed. Callers run the detailed Python check (which names the field, the
// count and the first index) only when this returns false.
bool all_valid(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
               torch::Tensor opacities, torch::Tensor sh) {
  prepare_gaussians(means, quats, scales, opacities, sh);
  const int64_t N = means.size(0);
  const int64_t KS = sh.size(1) * 3;
  const float* pm = means.data_ptr<float>();
  const float* pq = quats.data_ptr<float>();
  const float* ps = scales.data_ptr<float>();
  const float* po = opacities.data_ptr<float>();
  const float* psh = sh.data_ptr<float>();
  std::atomic<bool> ok{true};
  parallel_range(N, 16384, [&](int64_t b, int64_t e) {
    if (!ok.load(std::memory_order_relaxed)) return;
    uint32_t bad = any_not_finite(pm + 3 * b, 3 * (e - b)) | any_not_finite(pq + 4 * b, 4 * (e - b)) |
                   any_not_finite(ps + 3 * b, 3 * (e - b)) | any_not_finite(po + b, e - b) |
                   any_not_finite(psh + KS * b, KS * (e - b));
    for (int64_t i = 3 * b; i < 3 * e; ++i) bad |= !(ps[i] > 0.f);
    for (int64_t i = b; i < e; ++i) bad |= !(po[i] >= 0.f && po[i] <= 1.f);
    for (int64_t g = b; g < e; ++g) {
      const float* q = pq + 4 * g;
      bad |= (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]) == 0.f;
    }
    if (bad) ok.store(false, std::memory_order_relaxed);
  });
  return ok.load();
}

}  // namespace gush3r
