// Portable 8-lane float vectors (GCC/Clang vector extensions): the compiler lowers them to
// AVX, SSE or NEON, so the pixel loops are vectorised whatever the auto-vectoriser decides.
#pragma once

#include <cmath>
#include <cstdint>

#if defined(__AVX__)
#include <immintrin.h>
#endif

namespace gush3r {

constexpr int LANES = 8;
typedef float vf __attribute__((vector_size(32)));
typedef int32_t vi __attribute__((vector_size(32)));

inline vf splat(float v) { return vf{v, v, v, v, v, v, v, v}; }
inline vi splati(int32_t v) { return vi{v, v, v, v, v, v, v, v}; }
inline vf select(vi mask, vf a, vf b) { return mask ? a : b; }
inline vi selecti(vi mask, vi a, vi b) { return mask ? a : b; }
inline float hsum(vf v) {
  return ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7]));
}
inline vf vmin(vf a, vf b) { return a < b ? a : b; }
inline vf vmax(vf a, vf b) { return a > b ? a : b; }

// exp(-s), s clamped to [0, 60] (exp(-60) ~ 1e-26 is far below any alpha threshold, and the
// clamp keeps every product away from slow denormal floats). Range reduction to
// [-ln2/2, ln2/2] and a degree-6 polynomial (Cephes expf coefficients): relative error ~1e-7.
// The forward and backward passes both call this, so they see bit-identical alphas.
inline vf exp_neg(vf s) {
  vf x = vmax(vmin(-s, splat(0.f)), splat(-60.f));
  const vf t = x * 1.44269504088896341f;
  const vi n = __builtin_convertvector(t - 0.5f, vi);  // round to nearest (t <= 0)
  const vf nf = __builtin_convertvector(n, vf);
  vf r = x - nf * 0.693359375f;
  r = r + nf * 2.12194440e-4f;
  vf p = splat(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  const vf e = p * r * r + r + 1.0f;
  const vi bits = (n + 127) << 23;
  return e * (vf)bits;  // same-size vector cast: reinterprets the bits
}

// Lane-wise square root and ceiling: one AVX instruction each where the target has AVX, a
// loop over the lanes (correctly rounded either way) elsewhere.
inline vf vsqrt(vf v) {
#if defined(__AVX__)
  return (vf)_mm256_sqrt_ps((__m256)v);
#else
  vf r;
  for (int l = 0; l < LANES; ++l) r[l] = std::sqrt(v[l]);
  return r;
#endif
}
inline vf vceil(vf v) {
#if defined(__AVX__)
  return (vf)_mm256_ceil_ps((__m256)v);
#else
  vf r;
  for (int l = 0; l < LANES; ++l) r[l] = std::ceil(v[l]);
  return r;
#endif
}
// Natural log lane by lane (the C library's, so it rounds as the scalar code did).
inline vf vlog(vf v) {
  vf r;
  for (int l = 0; l < LANES; ++l) r[l] = std::log(v[l]);
  return r;
}
// Is any lane of a mask (lanes 0 or -1) set?
inline bool any(vi m) {
#if defined(__AVX__)
  return _mm256_movemask_ps((__m256)m) != 0;
#else
  int32_t a = 0;
  for (int l = 0; l < LANES; ++l) a |= m[l];
  return a != 0;
#endif
}
// Lanes base[0], base[stride], ..., base[(LANES-1) stride].
inline vf gather(const float* base, int64_t stride) {
  vf r;
  for (int l = 0; l < LANES; ++l) r[l] = base[l * stride];
  return r;
}
inline vi gatheri(const int32_t* base, int64_t stride) {
  vi r;
  for (int l = 0; l < LANES; ++l) r[l] = base[l * stride];
  return r;
}

// A literal as a float or as a vector of equal lanes, for code written once for both.
template <typename T> inline T lit(float v);
template <> inline float lit<float>(float v) { return v; }
template <> inline vf lit<vf>(float v) { return splat(v); }

}  // namespace gush3r
