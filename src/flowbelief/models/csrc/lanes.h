// Helpers shared by the kernels: S-lane reductions and exp, sigmoid and tanh written so that
// the compiler vectorizes them across lanes (the C library's are scalar calls).
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <thread>
#include <vector>

namespace flowbelief {

constexpr int S = 64;  // lanes (samples or rows) per tile

// 2^n for an integral n in the normal range, from its bits
template <typename T>
inline T pow2(T n) {
  if constexpr (sizeof(T) == 8) {
    const int64_t bits = (static_cast<int64_t>(n) + 1023) << 52;
    double scale;
    std::memcpy(&scale, &bits, 8);
    return scale;
  } else {
    const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
    float scale;
    std::memcpy(&scale, &bits, 4);
    return scale;
  }
}

// exp(x), to about an ulp: 2^n exp(r) with |r| <= ln2 / 2 (a Taylor polynomial of degree
// 12 for double, 8 for float), x clamped to the finite range
template <typename T>
inline T lane_exp(T x) {
  constexpr T bound = sizeof(T) == 8 ? T(700) : T(87);
  x = std::min(std::max(x, -bound), bound);
  const T n = std::floor(x * T(1.4426950408889634) + T(0.5));
  const T r = (x - n * T(0.693145751953125)) - n * T(1.4286068203094173e-06);
  T p = T(1.0 / 40320);
  if constexpr (sizeof(T) == 8) {
    p = T(1.0 / 479001600);
    p = p * r + T(1.0 / 39916800);
    p = p * r + T(1.0 / 3628800);
    p = p * r + T(1.0 / 362880);
    p = p * r + T(1.0 / 40320);
  }
  p = p * r + T(1.0 / 5040);
  p = p * r + T(1.0 / 720);
  p = p * r + T(1.0 / 120);
  p = p * r + T(1.0 / 24);
  p = p * r + T(1.0 / 6);
  p = p * r + T(0.5);
  p = p * r + T(1);
  p = p * r + T(1);
  return p * pow2(n);
}

template <typename T>
inline T lane_sigmoid(T a) {
  return T(1) / (T(1) + lane_exp(-a));
}

// tanh(a) = sign(a) (1 - e) / (1 + e), e = exp(-2 |a|)
template <typename T>
inline T lane_tanh(T a) {
  const T e = lane_exp(T(-2) * std::abs(a));
  const T t = (T(1) - e) / (T(1) + e);
  return a < T(0) ? -t : t;
}

// sum over a tile's lanes of a[s] * b[s]
template <typename T>
inline T lane_dot(const T* a, const T* b) {
  T sum = T(0);
#pragma omp simd reduction(+ : sum)
  for (int s = 0; s < S; ++s) sum += a[s] * b[s];
  return sum;
}

template <typename T>
inline T lane_sum(const T* a) {
  T sum = T(0);
#pragma omp simd reduction(+ : sum)
  for (int s = 0; s < S; ++s) sum += a[s];
  return sum;
}

// body(p) for p < parts, p > 0 on new threads (about 20 us each: cheaper than any pool
// hand-off through Python), p = 0 on the caller's
template <typename F>
inline void parallel(int parts, F&& body) {
  if (parts <= 1) {
    body(0);
    return;
  }
  std::vector<std::thread> workers;
  workers.reserve(parts - 1);
  for (int p = 1; p < parts; ++p) workers.emplace_back(body, p);
  body(0);
  for (auto& worker : workers) worker.join();
}

}  // namespace flowbelief
