// The rasterizer's parallel loops: torch's threads (at::parallel_for) taking small pieces of
// work one at a time, and a fallback to one thread while the machine is busy.
//
// A parallel region ends at a barrier every thread of the team must reach. When another
// process keeps the cores busy, a team thread may wait a whole scheduler slice (milliseconds)
// before it runs, and the caller spins at the barrier meanwhile -- once per region, about 15
// regions per render: a 25 ms render beside a 4-thread torch process took 170 ms that way,
// while one thread took 50. So every region notes when its helper threads start; a helper
// that starts later than LATE_NS after the region opened means the cores are taken, and the
// following regions run on the calling thread alone for BACKOFF_NS, after which one region
// tries the team again. On a quiet machine helpers start within microseconds and nothing
// changes. Taking pieces dynamically also means a late helper finds the work done instead of
// holding back its static share.
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdint>

namespace gush3r {

constexpr int64_t LATE_NS = 2000000;       // 2 ms
constexpr int64_t BACKOFF_NS = 250000000;  // 250 ms

inline int64_t now_ns() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

// Until when (steady-clock ns) the loops run on one thread; shared by every region.
inline std::atomic<int64_t>& serial_until() {
  static std::atomic<int64_t> until{0};
  return until;
}

// How many regions found their helpers late (for tests and benchmarks).
inline std::atomic<int64_t>& late_regions() {
  static std::atomic<int64_t> count{0};
  return count;
}

// fn(i) for every i in [0, n), each exactly once, on torch's threads (at most
// at::get_num_threads()), or on the calling thread alone while the machine is busy.
template <typename Fn>
void parallel_pieces(int64_t n, const Fn& fn) {
  if (n <= 0) return;
  const int64_t threads = std::min<int64_t>(at::get_num_threads(), n);
  if (threads <= 1 || at::in_parallel_region() ||
      now_ns() < serial_until().load(std::memory_order_relaxed)) {
    for (int64_t i = 0; i < n; ++i) fn(i);
    return;
  }
  std::atomic<int64_t> next{0};
  std::atomic<bool> late{false};
  const int64_t opened = now_ns();
  at::parallel_for(0, threads, 1, [&](int64_t, int64_t) {
    if (at::get_thread_num() != 0 && now_ns() - opened > LATE_NS)
      late.store(true, std::memory_order_relaxed);
    for (int64_t i = next.fetch_add(1, std::memory_order_relaxed); i < n;
         i = next.fetch_add(1, std::memory_order_relaxed))
      fn(i);
  });
  if (late.load(std::memory_order_relaxed)) {
    late_regions().fetch_add(1, std::memory_order_relaxed);
    serial_until().store(now_ns() + BACKOFF_NS, std::memory_order_relaxed);
  }
}

// fn(begin, end) over [0, N) in pieces of `grain` items.
template <typename Fn>
void parallel_range(int64_t N, int64_t grain, const Fn& fn) {
  if (N <= 0) return;
  grain = std::max<int64_t>(1, grain);
  const int64_t pieces = (N + grain - 1) / grain;
  parallel_pieces(pieces, [&](int64_t p) { fn(p * grain, std::min(N, (p + 1) * grain)); });
}

}  // namespace gush3r
