// Tile binning, front-to-back alpha compositing and its reverse-order backward pass, on the CPU.
//
// Semantics (gsplat classic mode): a Gaussian reaches the pixels of every 16x16 tile its
// screen-space box (mean +- radius) touches; per tile, Gaussians are composited in increasing
// camera depth; alpha = min(alpha_max, opacity * exp(-0.5 d^T conic d)); a Gaussian with
// alpha < alpha_min (or negative exponent) is skipped; a pixel stops before the Gaussian that
// would bring its transmittance to T_min or below.
//
// The pixel loops are written lane-wise over the 256 pixels of a tile so that the compiler
// vectorises them; each tile is one task and threads take tiles dynamically.
#include <torch/types.h>  // not torch/extension.h: no pybind11 and Python headers (2.3x faster to compile)

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "common.h"
#include "ops.h"
#include "parallel.h"
#include "simd.h"

namespace gush3r {
namespace {

struct Grid {
  int width, height, tiles_x, tiles_y, n_tiles;
};

Grid make_grid(int64_t width, int64_t height) {
  Grid g;
  g.width = static_cast<int>(width);
  g.height = static_cast<int>(height);
  g.tiles_x = (g.width + TILE - 1) / TILE;
  g.tiles_y = (g.height + TILE - 1) / TILE;
  g.n_tiles = g.tiles_x * g.tiles_y;
  return g;
}

struct Rect {
  int x0, x1, y0, y1;  // tiles [x0, x1) x [y0, y1)
};

inline int clamp_to_int(float v, int hi) {
  // clamp in float first: far-off means can lie beyond the range of int
  return static_cast<int>(std::min(std::max(v, 0.f), static_cast<float>(hi)));
}

inline Rect tile_rect(const Grid& grid, float mx, float my, int rx, int ry) {
  Rect r;
  const float inv = 1.f / TILE;
  r.x0 = clamp_to_int(std::floor((mx - rx) * inv), grid.tiles_x);
  r.x1 = clamp_to_int(std::ceil((mx + rx) * inv), grid.tiles_x);
  r.y0 = clamp_to_int(std::floor((my - ry) * inv), grid.tiles_y);
  r.y1 = clamp_to_int(std::ceil((my + ry) * inv), grid.tiles_y);
  return r;
}

// Order-preserving map of a float to an unsigned key: keys compare like the floats (negative
// values flip all bits, non-negative ones set the sign bit), so a radix sort sorts by value.
inline uint32_t float_key(float v) {
  uint32_t bits;
  std::memcpy(&bits, &v, sizeof(float));
  return (bits & 0x80000000u) ? ~bits : (bits | 0x80000000u);
}

// What binning needs of one visible Gaussian, packed so that the sort moves it whole and the
// pair passes read their input in order (20 bytes).
struct BinRec {
  uint32_t key;   // float_key(depth)
  int32_t g;      // Gaussian id
  int32_t slot;   // first Gaussian-major pair slot (gauss_offsets[g])
  int16_t x0, x1, y0, y1;  // tiles [x0, x1) x [y0, y1)
};

// The contiguous share [begin, end) of chunk c of n items split into `chunks` parts.
inline int64_t chunk_begin(int64_t n, int64_t c, int64_t chunks) { return n * c / chunks; }

// Stable LSD radix sort of records by key, 8-bit digits, in parallel over up to 64 contiguous
// parts: each pass counts digits per part, gives each part its own run of every bucket (parts
// in order), and scatters. Passes whose digit is the same for every record are skipped (depths
// in a narrow range share their top bits).
void radix_sort_records(std::vector<BinRec>& recs) {
  const int64_t n = static_cast<int64_t>(recs.size());
  if (n < 2) return;
  const int64_t chunks = std::min<int64_t>(64, n / 16384 + 1);
  std::vector<BinRec> tmp(static_cast<size_t>(n));
  std::vector<int64_t> hist(static_cast<size_t>(chunks * 256));
  // which digits vary at all: OR and AND of every key
  uint32_t all_or = 0, all_and = ~0u;
  for (int64_t i = 0; i < n; ++i) {
    all_or |= recs[i].key;
    all_and &= recs[i].key;
  }
  const uint32_t varies = all_or ^ all_and;
  BinRec* src = recs.data();
  BinRec* dst = tmp.data();
  for (int shift = 0; shift < 32; shift += 8) {
    if (((varies >> shift) & 0xFFu) == 0) continue;
    std::fill(hist.begin(), hist.end(), 0);
    parallel_pieces(chunks, [&](int64_t c) {
      int64_t* h = hist.data() + c * 256;
      for (int64_t i = chunk_begin(n, c, chunks); i < chunk_begin(n, c + 1, chunks); ++i)
        ++h[(src[i].key >> shift) & 0xFFu];
    });
    int64_t run = 0;
    for (int b = 0; b < 256; ++b)
      for (int64_t c = 0; c < chunks; ++c) {
        const int64_t k = hist[c * 256 + b];
        hist[c * 256 + b] = run;
        run += k;
      }
    parallel_pieces(chunks, [&](int64_t c) {
      int64_t* h = hist.data() + c * 256;
      for (int64_t i = chunk_begin(n, c, chunks); i < chunk_begin(n, c + 1, chunks); ++i)
        dst[h[(src[i].key >> shift) & 0xFFu]++] = src[i];
    });
    std::swap(src, dst);
  }
  if (src != recs.data()) recs.swap(tmp);
}

}  // namespace

// Bins Gaussians into tiles. radii (N,2) int32 (0,0 = culled), means2d (N,2), depths (N,).
// Returns tile_offsets (n_tiles+1) int32, tile_list (M) int32 of Gaussian ids sorted by tile
// then depth (ties in id order), pair_src (M) int32 (slot of each pair in Gaussian-major
// order), gauss_offsets (N+1) int32 (the Gaussian-major slots of Gaussian g are
// [off[g], off[g+1])).
//
// Steps: tiles per Gaussian and their prefix sums (parallel, two-level); one record per
// visible Gaussian; a parallel radix sort of the records by depth; a stable counting sort of
// the (Gaussian, tile) pairs by tile, in parallel over contiguous parts of the depth order.
std::vector<torch::Tensor> bin_gaussians(torch::Tensor means2d, torch::Tensor depths,
                                         torch::Tensor radii, int64_t width, int64_t height) {
  check_cpu_float(means2d, "means2d", 2);
  check_cpu_float(depths, "depths", 1);
  TORCH_CHECK(radii.device().is_cpu() && radii.scalar_type() == torch::kInt32,
              "gush3r cpu rasterizer: radii must be a CPU int32 tensor");
  TORCH_CHECK(width >= 1 && height >= 1, "gush3r cpu rasterizer: image size must be >= 1");
  TORCH_CHECK(width <= 32767 * TILE && height <= 32767 * TILE,
              "gush3r cpu rasterizer: image sides must be at most ", 32767 * TILE,
              " pixels, got ", width, "x", height);
  means2d = means2d.contiguous();
  depths = depths.contiguous();
  radii = radii.contiguous();
  const Grid grid = make_grid(width, height);
  const int64_t N = means2d.size(0);
  const float* m2 = means2d.data_ptr<float>();
  const float* dp = depths.data_ptr<float>();
  const int32_t* rad = radii.data_ptr<int32_t>();
  auto i32 = torch::TensorOptions().dtype(torch::kInt32);
  auto rect_of = [&](int64_t g) {
    return tile_rect(grid, m2[2 * g], m2[2 * g + 1], rad[2 * g], rad[2 * g + 1]);
  };
  auto visible = [&](int64_t g) { return rad[2 * g] > 0 || rad[2 * g + 1] > 0; };

  // tiles per Gaussian, then per-part sums of pairs and of visible Gaussians
  auto goff_t = torch::empty({N + 1}, i32);
  int32_t* goff = goff_t.data_ptr<int32_t>();
  const int64_t parts = std::min<int64_t>(64, N / 16384 + 1);
  std::vector<int64_t> part_pairs(parts + 1, 0), part_vis(parts + 1, 0);
  parallel_pieces(parts, [&](int64_t p) {
    int64_t pairs = 0, vis = 0;
    for (int64_t g = chunk_begin(N, p, parts); g < chunk_begin(N, p + 1, parts); ++g) {
      int32_t c = 0;
      if (visible(g)) {
        const Rect r = rect_of(g);
        c = (r.x1 - r.x0) * (r.y1 - r.y0);
      }
      goff[g + 1] = c;
      pairs += c;
      vis += c > 0;
    }
    part_pairs[p + 1] = pairs;
    part_vis[p + 1] = vis;
  });
  for (int64_t p = 0; p < parts; ++p) {
    part_pairs[p + 1] += part_pairs[p];
    part_vis[p + 1] += part_vis[p];
  }
  const int64_t M = part_pairs[parts];
  TORCH_CHECK(M < INT32_MAX, "gush3r cpu rasterizer: more than 2^31 tile intersections");
  const int64_t nv = part_vis[parts];
  std::vector<BinRec> recs(static_cast<size_t>(nv));
  goff[0] = 0;
  parallel_pieces(parts, [&](int64_t p) {
    int64_t run = part_pairs[p], out = part_vis[p];
    for (int64_t g = chunk_begin(N, p, parts); g < chunk_begin(N, p + 1, parts); ++g) {
      const int32_t c = goff[g + 1];
      if (c > 0) {
        const Rect r = rect_of(g);
        recs[out++] = BinRec{float_key(dp[g]), static_cast<int32_t>(g),
                             static_cast<int32_t>(run), static_cast<int16_t>(r.x0),
                             static_cast<int16_t>(r.x1), static_cast<int16_t>(r.y0),
                             static_cast<int16_t>(r.y1)};
      }
      run += c;
      goff[g + 1] = static_cast<int32_t>(run);
    }
  });

  radix_sort_records(recs);

  // counting sort of the pairs by tile, in parallel over parts of the depth-sorted records;
  // each part writes its pairs after the earlier parts' pairs of the same tile, so tiles stay
  // depth-sorted.
  const int64_t nchunks = std::min<int64_t>(16, nv / 16384 + 1);
  const int64_t T = grid.n_tiles;
  std::vector<int32_t> counts(static_cast<size_t>(nchunks * T), 0);
  // fn(chunk, record, tile, k) for the k-th tile of each record of each chunk, in order.
  auto for_each_pair = [&](auto fn) {
    parallel_pieces(nchunks, [&](int64_t c) {
      for (int64_t i = chunk_begin(nv, c, nchunks); i < chunk_begin(nv, c + 1, nchunks); ++i) {
        const BinRec& r = recs[i];
        int32_t k = 0;
        for (int ty = r.y0; ty < r.y1; ++ty)
          for (int tx = r.x0; tx < r.x1; ++tx) fn(c, r, ty * grid.tiles_x + tx, k++);
      }
    });
  };
  for_each_pair([&](int64_t c, const BinRec&, int tile, int32_t) { ++counts[c * T + tile]; });
  auto toff_t = torch::empty({T + 1}, i32);
  int32_t* toff = toff_t.data_ptr<int32_t>();
  {
    int64_t run = 0;
    for (int64_t t = 0; t < T; ++t) {
      toff[t] = static_cast<int32_t>(run);
      for (int64_t c = 0; c < nchunks; ++c) {
        const int32_t n = counts[c * T + t];
        counts[c * T + t] = static_cast<int32_t>(run);  // becomes the write cursor
        run += n;
      }
    }
    toff[T] = static_cast<int32_t>(run);
  }
  auto list_t = empty_output({M}, i32);
  auto src_t = empty_output({M}, i32);
  int32_t* list = list_t.data_ptr<int32_t>();
  int32_t* src = src_t.data_ptr<int32_t>();
  for_each_pair([&](int64_t c, const BinRec& r, int tile, int32_t k) {
    const int32_t pos = counts[c * T + tile]++;
    list[pos] = r.g;
    src[pos] = r.slot + k;
  });
  return {toff_t, list_t, src_t, goff_t};
}

namespace {

constexpr int NV = TILE_PIX / LANES;  // vectors per tile

// Pixel centres of a tile, as NV vectors of x and y.
inline void tile_pixels(int x0, int y0, vf* px, vf* py) {
  for (int v = 0; v < NV; ++v) {
    const int p0 = v * LANES;
    for (int l = 0; l < LANES; ++l) {
      px[v][l] = x0 + ((p0 + l) % TILE) + 0.5f;
      py[v][l] = y0 + ((p0 + l) / TILE) + 0.5f;
    }
  }
}

// The vectors of a tile that a Gaussian's screen box (mean +- radius, plus one pixel of
// margin against rounding) overlaps: rows [r0, r1] and halves [h0, h1] (vector = 2 row + half).
// Outside its box a Gaussian's alpha is below alpha_min (the opacity-aware radius is where
// opacity * exp(-0.5 d^T conic d) = alpha_min along each axis), so skipping them is exact --
// unless the extent was capped at 3.33 sigma (opacity > ~255.8 alpha_min, only with a lowered
// alpha_min): then the whole tile is visited, as gsplat does.
struct Span {
  int r0, r1, h0, h1;
};

inline Span box_span(int x0, int y0, float mx, float my, int rx, int ry, bool capped) {
  Span s;
  if (capped) return Span{0, TILE - 1, 0, 1};
  const float xl = mx - rx - 1.f - x0 - 0.5f, xh = mx + rx + 1.f - x0 - 0.5f;  // lane coords
  const float yl = my - ry - 1.f - y0 - 0.5f, yh = my + ry + 1.f - y0 - 0.5f;
  s.r0 = clamp_to_int(std::ceil(yl), TILE);
  s.r1 = clamp_to_int(std::floor(yh) + 1.f, TILE) - 1;
  s.h0 = xl > LANES - 1 ? 1 : 0;
  s.h1 = xh < LANES ? 0 : 1;
  return s;
}

template <int F>
void forward_tiles(const Grid& grid, const float* m2, const float* con, const float* opa,
                   const float* feat, const int32_t* rad, const int32_t* toff,
                   const int32_t* list, float amin,
                   float amax, float tmin, float* out_feat, float* out_T, int32_t* out_last) {
  parallel_pieces(grid.n_tiles, [&](int64_t tile) {
    const int tx = static_cast<int>(tile % grid.tiles_x), ty = static_cast<int>(tile / grid.tiles_x);
    const int x0 = tx * TILE, y0 = ty * TILE;
    vf px[NV], py[NV], T[NV], acc[F][NV];
    vi act[NV], last[NV];
    tile_pixels(x0, y0, px, py);
    int n_active = 0;
    for (int v = 0; v < NV; ++v) {
      act[v] = (px[v] < static_cast<float>(grid.width)) & (py[v] < static_cast<float>(grid.height));
      for (int l = 0; l < LANES; ++l) n_active += act[v][l] ? 1 : 0;
      T[v] = splat(1.f);
      last[v] = splati(-1);
      for (int f = 0; f < F; ++f) acc[f][v] = splat(0.f);
    }
    const int32_t beg = toff[tile], end = toff[tile + 1];
    const vf vamin = splat(amin), vamax = splat(amax), vtmin = splat(tmin), zero = splat(0.f);
    const float capped_op = amin * 255.0f;  // e^(3.33^2 / 2) ~ 255.8, with a margin
    for (int32_t i = beg; i < end && n_active > 0; ++i) {
      const int32_t g = list[i];
      const float gx = m2[2 * g], gy = m2[2 * g + 1];
      const float ca = 0.5f * con[3 * g], cb = con[3 * g + 1], cc = 0.5f * con[3 * g + 2];
      const float op = opa[g];
      float fv[F];
      for (int f = 0; f < F; ++f) fv[f] = feat[g * F + f];
      const vi vidx = splati(i - beg);
      vi done = splati(0);
      const Span sp = box_span(x0, y0, gx, gy, rad[2 * g], rad[2 * g + 1], op > capped_op);
      for (int r = sp.r0; r <= sp.r1; ++r)
      for (int v = 2 * r + sp.h0; v <= 2 * r + sp.h1; ++v) {
        const vf dx = gx - px[v], dy = gy - py[v];
        const vf sigma = (ca * dx * dx + cc * dy * dy) + cb * dx * dy;
        const vf alpha = vmin(op * exp_neg(sigma), vamax);
        const vf nT = T[v] * (1.f - alpha);
        const vi ok = (sigma >= 0.f) & (alpha >= vamin) & act[v];
        const vi fin = ok & (nT <= vtmin);
        const vi take = ok & (nT > vtmin);
        const vf w = select(take, alpha * T[v], zero);
        for (int f = 0; f < F; ++f) acc[f][v] += w * fv[f];
        T[v] = select(take, nT, T[v]);
        act[v] = act[v] & ~fin;
        last[v] = selecti(take, vidx, last[v]);
        done -= fin;  // fin lanes are -1
      }
      for (int l = 0; l < LANES; ++l) n_active -= done[l];
    }
    for (int p = 0; p < TILE_PIX; ++p) {
      const int x = x0 + (p % TILE), y = y0 + (p / TILE);
      if (x >= grid.width || y >= grid.height) continue;
      const int v = p / LANES, l = p % LANES;
      const int64_t pix = static_cast<int64_t>(y) * grid.width + x;
      for (int f = 0; f < F; ++f) out_feat[pix * F + f] = acc[f][v][l];
      out_T[pix] = T[v][l];
      out_last[pix] = last[v][l];
    }
  });
}

template <int F>
void backward_tiles(const Grid& grid, const float* m2, const float* con, const float* opa,
                    const float* feat, const int32_t* rad, const int32_t* toff,
                    const int32_t* list,
                    const int32_t* src, const float* T_final, const int32_t* last_idx,
                    const float* g_feat, const float* g_alpha, float amin, float amax,
                    float* pair_grad) {
  constexpr int G = 6 + F;  // mean2d (2), conic (3), opacity (1), features (F)
  parallel_pieces(grid.n_tiles, [&](int64_t tile) {
    const int32_t beg = toff[tile], end = toff[tile + 1];
    if (end <= beg) return;
    const int tx = static_cast<int>(tile % grid.tiles_x), ty = static_cast<int>(tile / grid.tiles_x);
    const int x0 = tx * TILE, y0 = ty * TILE;
    // B = sum_f gF_f S_f, S_f the features composited behind the current Gaussian: all that
    // dL/dalpha needs of them (B grows by w A per Gaussian, A = sum_f gF_f feature_f)
    vf px[NV], py[NV], T[NV], gAT[NV], gF[F][NV], B[NV];
    vi last[NV];
    tile_pixels(x0, y0, px, py);
    int32_t max_last = -1;
    for (int p = 0; p < TILE_PIX; ++p) {
      const int x = x0 + (p % TILE), y = y0 + (p / TILE);
      const int v = p / LANES, l = p % LANES;
      const bool inside = x < grid.width && y < grid.height;
      const int64_t pix = static_cast<int64_t>(y) * grid.width + x;
      T[v][l] = inside ? T_final[pix] : 1.f;
      last[v][l] = inside ? last_idx[pix] : -1;
      gAT[v][l] = inside ? g_alpha[pix] * T_final[pix] : 0.f;  // dL/dalpha_out * T_N
      for (int f = 0; f < F; ++f) gF[f][v][l] = inside ? g_feat[pix * F + f] : 0.f;
      B[v][l] = 0.f;
      max_last = std::max(max_last, last[v][l]);
    }
    // Pairs behind every pixel's last contributor got no gradient: zero their slots.
    for (int32_t idx = max_last + 1; idx < end - beg; ++idx) {
      float* out = pair_grad + static_cast<int64_t>(src[beg + idx]) * G;
      for (int k = 0; k < G; ++k) out[k] = 0.f;
    }
    const vf vamin = splat(amin), vamax = splat(amax), zero = splat(0.f);
    const float capped_op = amin * 255.0f;  // e^(3.33^2 / 2) ~ 255.8, with a margin
    for (int32_t idx = max_last; idx >= 0; --idx) {
      const int32_t g = list[beg + idx];
      const float gx = m2[2 * g], gy = m2[2 * g + 1];
      const float ca = 0.5f * con[3 * g], cb = con[3 * g + 1], cc = 0.5f * con[3 * g + 2];
      const float op = opa[g];
      float fv[F];
      for (int f = 0; f < F; ++f) fv[f] = feat[g * F + f];
      const vi vidx = splati(idx);
      vf r_mx = zero, r_my = zero, r_ca = zero, r_cb = zero, r_cc = zero, r_op = zero;
      vf r_f[F];
      for (int f = 0; f < F; ++f) r_f[f] = zero;
      const Span sp = box_span(x0, y0, gx, gy, rad[2 * g], rad[2 * g + 1], op > capped_op);
      for (int r = sp.r0; r <= sp.r1; ++r)
      for (int v = 2 * r + sp.h0; v <= 2 * r + sp.h1; ++v) {
        const vf dx = gx - px[v], dy = gy - py[v];
        const vf sigma = (ca * dx * dx + cc * dy * dy) + cb * dx * dy;
        const vf G_ = exp_neg(sigma);
        const vf raw = op * G_;
        const vf alpha = vmin(raw, vamax);
        const vi ok = (sigma >= 0.f) & (alpha >= vamin) & (vidx <= last[v]);
        const vf ra = 1.f / (1.f - alpha);
        const vf Ti = select(ok, T[v] * ra, T[v]);
        const vf w = select(ok, alpha * Ti, zero);
        vf A = gF[0][v] * fv[0];
        for (int f = 1; f < F; ++f) A += gF[f][v] * fv[f];
        for (int f = 0; f < F; ++f) r_f[f] += w * gF[f][v];
        // dL/dalpha = gAT / (1 - alpha) + sum_f gF_f (feature_f Ti - S_f / (1 - alpha))
        const vf v_alpha = (gAT[v] - B[v]) * ra + A * Ti;
        B[v] += w * A;
        T[v] = Ti;
        const vi pass = ok & (raw < vamax);
        const vf v_sig = select(pass, -op * G_ * v_alpha, zero);  // dL/d(sigma)
        r_op += select(pass, G_ * v_alpha, zero);
        r_mx += v_sig * (2.f * ca * dx + cb * dy);
        r_my += v_sig * (2.f * cc * dy + cb * dx);
        r_ca += v_sig * dx * dx;
        r_cb += v_sig * dx * dy;
        r_cc += v_sig * dy * dy;
      }
      float* out = pair_grad + static_cast<int64_t>(src[beg + idx]) * G;
      out[0] = hsum(r_mx);
      out[1] = hsum(r_my);
      out[2] = 0.5f * hsum(r_ca);
      out[3] = hsum(r_cb);
      out[4] = 0.5f * hsum(r_cc);
      out[5] = hsum(r_op);
      for (int f = 0; f < F; ++f) out[6 + f] = hsum(r_f[f]);
    }
  });
}

#define GUSH3R_DISPATCH_F(F_VAL, ...)                                   \
  switch (F_VAL) {                                                      \
    case 1: { constexpr int F = 1; __VA_ARGS__; break; }                \
    case 2: { constexpr int F = 2; __VA_ARGS__; break; }                \
    case 3: { constexpr int F = 3; __VA_ARGS__; break; }                \
    case 4: { constexpr int F = 4; __VA_ARGS__; break; }                \
    default: TORCH_CHECK(false, "gush3r cpu rasterizer: 1 to 4 feature channels, got ", F_VAL); \
  }

}  // namespace

// Composites features (N,F) front to back. Returns out_feat (H,W,F), T_final (H,W) and
// last (H,W) int32: the index, within its tile's list, of the last Gaussian that contributed
// to the pixel (-1 if none).
std::vector<torch::Tensor> rasterize_forward(torch::Tensor means2d, torch::Tensor conics,
                                             torch::Tensor opacities, torch::Tensor feats,
                                             torch::Tensor radii, torch::Tensor tile_offsets,
                                             torch::Tensor tile_list,
                                             int64_t width, int64_t height, double alpha_min,
                                             double alpha_max, double T_min) {
  check_cpu_float(means2d, "means2d", 2);
  check_cpu_float(conics, "conics", 2);
  check_cpu_float(opacities, "opacities", 1);
  check_cpu_float(feats, "feats", 2);
  means2d = means2d.contiguous();
  conics = conics.contiguous();
  opacities = opacities.contiguous();
  feats = feats.contiguous();
  const Grid grid = make_grid(width, height);
  const int64_t F = feats.size(1);
  auto f32 = means2d.options();
  auto out_feat = torch::zeros({height, width, F}, f32);
  auto out_T = torch::ones({height, width}, f32);
  auto out_last = torch::full({height, width}, -1, f32.dtype(torch::kInt32));
  GUSH3R_DISPATCH_F(F, forward_tiles<F>(grid, means2d.data_ptr<float>(), conics.data_ptr<float>(),
                                        opacities.data_ptr<float>(), feats.data_ptr<float>(),
                                        radii.data_ptr<int32_t>(),
                                        tile_offsets.data_ptr<int32_t>(),
                                        tile_list.data_ptr<int32_t>(),
                                        static_cast<float>(alpha_min),
                                        static_cast<float>(alpha_max), static_cast<float>(T_min),
                                        out_feat.data_ptr<float>(), out_T.data_ptr<float>(),
                                        out_last.data_ptr<int32_t>()));
  return {out_feat, out_T, out_last};
}

// Backward of rasterize_forward given dL/d out_feat (H,W,F) and dL/d alpha (H,W), alpha = 1 - T.
// Returns gradients w.r.t. means2d (N,2), conics (N,3), opacities (N,), feats (N,F).
std::vector<torch::Tensor> rasterize_backward(
    torch::Tensor means2d, torch::Tensor conics, torch::Tensor opacities, torch::Tensor feats,
    torch::Tensor radii, torch::Tensor tile_offsets, torch::Tensor tile_list,
    torch::Tensor pair_src, torch::Tensor gauss_offsets, torch::Tensor T_final,
    torch::Tensor last, torch::Tensor g_feat, torch::Tensor g_alpha, int64_t width,
    int64_t height, double alpha_min, double alpha_max) {
  check_cpu_float(g_feat, "grad of the rendered features", 3);
  check_cpu_float(g_alpha, "grad of alpha", 2);
  means2d = means2d.contiguous();
  conics = conics.contiguous();
  opacities = opacities.contiguous();
  feats = feats.contiguous();
  g_feat = g_feat.contiguous();
  g_alpha = g_alpha.contiguous();
  const Grid grid = make_grid(width, height);
  const int64_t N = means2d.size(0);
  const int64_t F = feats.size(1);
  const int64_t G = 6 + F;
  const int64_t M = tile_list.size(0);
  auto f32 = means2d.options();
  auto pair_grad = empty_output({M, G}, f32);
  GUSH3R_DISPATCH_F(F, backward_tiles<F>(grid, means2d.data_ptr<float>(), conics.data_ptr<float>(),
                                         opacities.data_ptr<float>(), feats.data_ptr<float>(),
                                         radii.data_ptr<int32_t>(),
                                         tile_offsets.data_ptr<int32_t>(),
                                         tile_list.data_ptr<int32_t>(), pair_src.data_ptr<int32_t>(),
                                         T_final.data_ptr<float>(), last.data_ptr<int32_t>(),
                                         g_feat.data_ptr<float>(), g_alpha.data_ptr<float>(),
                                         static_cast<float>(alpha_min),
                                         static_cast<float>(alpha_max),
                                         pair_grad.data_ptr<float>()));
  auto v_m2 = empty_output({N, 2}, f32);
  auto v_con = empty_output({N, 3}, f32);
  auto v_op = empty_output({N}, f32);
  auto v_feat = empty_output({N, F}, f32);
  const float* pg = pair_grad.data_ptr<float>();
  const int32_t* goff = gauss_offsets.data_ptr<int32_t>();
  float* o2 = v_m2.data_ptr<float>();
  float* oc = v_con.data_ptr<float>();
  float* oo = v_op.data_ptr<float>();
  float* of = v_feat.data_ptr<float>();
  // deterministic reduction: each Gaussian sums its own contiguous slots
  parallel_range(N, 4096, [&](int64_t b, int64_t e) {
    for (int64_t g = b; g < e; ++g) {
      float acc[10] = {0.f};
      for (int32_t s = goff[g]; s < goff[g + 1]; ++s)
        for (int64_t k = 0; k < G; ++k) acc[k] += pg[static_cast<int64_t>(s) * G + k];
      o2[2 * g] = acc[0];
      o2[2 * g + 1] = acc[1];
      oc[3 * g] = acc[2];
      oc[3 * g + 1] = acc[3];
      oc[3 * g + 2] = acc[4];
      oo[g] = acc[5];
      for (int64_t f = 0; f < F; ++f) of[g * F + f] = acc[6 + f];
    }
  });
  return {v_m2, v_con, v_op, v_feat};
}

}  // namespace gush3r
