// The fused affine flow's density pass (x -> z and the summed log-scales), forward and
// backward, and its inverse pass (z -> x, for sampling; see inverse below), for
// flowbelief.models.native.
//
// The paper's flow is tiny (D = 2 features, MADEs with 4 hidden units, K = 10 blocks): with
// one tensor operation per layer, its cost is almost all per-operation overhead. Here the
// whole K-block pass runs in one loop over tiles of S samples; every quantity of a tile is
// an S-wide array, so the compiler vectorizes across samples.
//
// Per block k, for one sample (x: the block's input; biases of the context terms are in
// hc and rc):
//   y = mix_k x (+ eb if k == 0)
//   R == 0 (zuko's MADE):     a = xw_k y + hc_k;  out = ow_k relu(a) + ob_k
//   R > 0 (residual MADE):    h_0 = xw_k y + hc_k;
//                             p_r = inner_kr relu(h_r) + rc_kr;  h_{r+1} = h_r + outer_kr relu(p_r) + outer_b_kr
//                             out = ow_k h_R + ob_k
//   shift = out[:D], s = soft(out[D:]) = raw / (1 + |raw| / L);  x' = y exp(s) + shift
// and the pass returns z (the last x') and the sum of all s. With an input bound B > 0 the
// MADE's first layer takes q(y) = B tanh(y / B) in place of y (flows.squash; B = 0: y).
//
// Layouts (row-major): x, z [B, D]; hc [B, K, H] (per-sample stride hc_stride, 0 to
// broadcast one context); rc [B, K, R, H] (stride rc_stride); mix [K, D, D]; eb [D];
// xw [K, H, D]; inner, outer [K, R, H, H]; outer_b [K, R, H]; ow [K, 2D, H]; ob [K, 2D].
// saved: per tile and block, the fields x, y, then a (R == 0) or h_0..h_R and p_0..p_{R-1},
// each [S]. Weight gradients add into acc [W] (W: the weight sizes in the order above, mix
// first), one row [W] per thread ([threads, W]), which the caller sums; so threads never
// share memory. Batches are split into one contiguous run of tiles per thread.
#include "lanes.h"

namespace {

using flowbelief::S;
using flowbelief::lane_dot;
using flowbelief::lane_sum;

constexpr int DMAX = 8;     // limits the caller checks
constexpr int HMAX = 16;
constexpr int RMAX = 4;

struct Shape {
  int64_t batch;
  int K, D, H, R;
  double log_slope;
  double bound;  // the MADE's input bound (0: none)
};

template <typename T>
struct Weights {
  const T *mix, *eb, *xw, *inner, *outer, *outer_b, *ow, *ob;
};

// the number of weights (the length of one thread's gradient accumulator)
inline int64_t weight_count(const Shape& s) {
  const int64_t K = s.K, D = s.D, H = s.H, R = s.R;
  return K * D * D + D + K * H * D + 2 * K * R * H * H + K * R * H + K * 2 * D * H + K * 2 * D;
}

// saved numbers per sample and block: x, y, h_0..h_R, p_0..p_{R-1} (R = 0: x, y, a)
inline int fields(const Shape& s) { return 2 * s.D + (2 * s.R + 1) * s.H; }

// the MADE's outputs (shifts, then raw log-scales) of one block from its last layer's
// input (relu(a) for zuko's MADE, h_R for the residual one)
// the soft bound of a MADE's raw log-scale: raw / (1 + |raw| / L)
template <typename T>
inline T soft_log_scale(T raw, T L) {
  return raw / (T(1) + std::abs(raw) / L);
}

// q(y) = B tanh(y / B), the MADE's view of its input (B = 0: y itself)
template <typename T>
inline T squash(T y, T B) {
  return B > T(0) ? B * flowbelief::lane_tanh(y / B) : y;
}

// y = bias + mix x, lane by lane: a block's mixing (or, with its inverse, the inverse's);
// bias may be null (none)
template <typename T>
inline void mix_lanes(int D, const T* mix, const T* bias, const T (*x)[S], T (*y)[S]) {
  for (int i = 0; i < D; ++i) {
    const T b = bias ? bias[i] : T(0);
    for (int s = 0; s < S; ++s) y[i][s] = b;
    for (int j = 0; j < D; ++j) {
      const T wt = mix[i * D + j];
      for (int s = 0; s < S; ++s) y[i][s] += wt * x[j][s];
    }
  }
}

template <typename T>
inline void made_out(const Shape& sh, const Weights<T>& w, int k, const T (*act)[S],
                     T (*out)[S]) {
  const int D = sh.D, H = sh.H;
  for (int m = 0; m < 2 * D; ++m) {
    const T* row = w.ow + (static_cast<int64_t>(k) * 2 * D + m) * H;
    const T bias = w.ob[k * 2 * D + m];
    for (int s = 0; s < S; ++s) out[m][s] = bias;
    for (int j = 0; j < H; ++j) {
      const T wt = row[j];
      for (int s = 0; s < S; ++s) out[m][s] += wt * act[j][s];
    }
  }
}

// act = relu(h) (zuko's MADE) or h (residual)
template <typename T>
inline void last_input(const Shape& sh, const T (*h)[S], T (*act)[S]) {
  for (int j = 0; j < sh.H; ++j)
    for (int s = 0; s < S; ++s) act[j][s] = sh.R == 0 ? std::max(h[j][s], T(0)) : h[j][s];
}

// one block's MADE on a tile, its context terms already in h[0] (hc) and p[r] (rc): adds
// xw_k y to h[0] (y == nullptr: y = 0), runs the layers, and gives the outputs (shifts, raw
// log-scales); h and p keep every layer's values
template <typename T>
inline void made(const Shape& sh, const Weights<T>& w, int k, const T (*y)[S],
                 T (*h)[HMAX][S], T (*p)[HMAX][S], T (*act)[S], T (*out)[S]) {
  const int D = sh.D, H = sh.H, R = sh.R;
  const T* xw = w.xw + static_cast<int64_t>(k) * H * D;
  if (y) {
    const T B = T(sh.bound);
    alignas(64) T q[DMAX][S];
    for (int i = 0; i < D; ++i)
      for (int s = 0; s < S; ++s) q[i][s] = squash(y[i][s], B);
    for (int j = 0; j < H; ++j)
      for (int i = 0; i < D; ++i) {
        const T wt = xw[j * D + i];
        for (int s = 0; s < S; ++s) h[0][j][s] += wt * q[i][s];
      }
  }
  for (int r = 0; r < R; ++r) {
    const int64_t kr = static_cast<int64_t>(k) * R + r;
    const T* inner = w.inner + kr * H * H;
    const T* outer = w.outer + kr * H * H;
    for (int i = 0; i < H; ++i)
      for (int j = 0; j < H; ++j) {
        const T wt = inner[i * H + j];
        for (int s = 0; s < S; ++s) p[r][i][s] += wt * std::max(h[r][j][s], T(0));
      }
    for (int i = 0; i < H; ++i) {
      const T bias = w.outer_b[kr * H + i];
      for (int s = 0; s < S; ++s) h[r + 1][i][s] = h[r][i][s] + bias;
      for (int j = 0; j < H; ++j) {
        const T wt = outer[i * H + j];
        for (int s = 0; s < S; ++s) h[r + 1][i][s] += wt * std::max(p[r][j][s], T(0));
      }
    }
  }
  last_input(sh, h[R], act);
  made_out(sh, w, k, act, out);
}

template <typename T>
void forward(const Shape& sh, const Weights<T>& w, const T* x, const T* hc, int64_t hc_stride,
             const T* rc, int64_t rc_stride, int64_t tile_begin, int64_t tile_end, T* z, T* ladj,
             T* saved) {
  const int K = sh.K, D = sh.D, H = sh.H, R = sh.R;
  const T L = T(sh.log_slope);
  const int F = fields(sh);
  alignas(64) T cur[DMAX][S], y[DMAX][S], out[2 * DMAX][S], total[S];
  alignas(64) T h[(RMAX + 1)][HMAX][S], p[RMAX][HMAX][S], act[HMAX][S];
  for (int64_t tile = tile_begin; tile < tile_end; ++tile) {
    const int64_t b0 = tile * S;
    const int n = static_cast<int>(std::min<int64_t>(S, sh.batch - b0));
    for (int i = 0; i < D; ++i)
      for (int s = 0; s < S; ++s) cur[i][s] = s < n ? x[(b0 + s) * D + i] : T(0);
    for (int s = 0; s < S; ++s) total[s] = T(0);
    for (int k = 0; k < K; ++k) {
      T* keep = saved ? saved + (tile * K + k) * F * S : nullptr;
      mix_lanes<T>(D, w.mix + static_cast<int64_t>(k) * D * D, k == 0 ? w.eb : nullptr, cur, y);
      for (int j = 0; j < H; ++j)
        for (int s = 0; s < S; ++s)
          h[0][j][s] = s < n ? hc[(b0 + s) * hc_stride + k * H + j] : T(0);
      for (int r = 0; r < R; ++r)
        for (int i = 0; i < H; ++i)
          for (int s = 0; s < S; ++s)
            p[r][i][s] = s < n ? rc[(b0 + s) * rc_stride + (k * R + r) * H + i] : T(0);
      made(sh, w, k, y, h, p, act, out);
      if (keep) {
        T* f = keep;
        for (int i = 0; i < D; ++i, f += S) std::memcpy(f, cur[i], sizeof(T) * S);
        for (int i = 0; i < D; ++i, f += S) std::memcpy(f, y[i], sizeof(T) * S);
        for (int r = 0; r <= R; ++r)
          for (int j = 0; j < H; ++j, f += S) std::memcpy(f, h[r][j], sizeof(T) * S);
        for (int r = 0; r < R; ++r)
          for (int j = 0; j < H; ++j, f += S) std::memcpy(f, p[r][j], sizeof(T) * S);
      }
      for (int i = 0; i < D; ++i) {
        for (int s = 0; s < S; ++s) {
          const T raw = out[D + i][s];
          const T ls = soft_log_scale(raw, L);
          cur[i][s] = y[i][s] * flowbelief::lane_exp(ls) + out[i][s];
          total[s] += ls;
        }
      }
    }
    for (int s = 0; s < n; ++s) {
      for (int i = 0; i < D; ++i) z[(b0 + s) * D + i] = cur[i][s];
      ladj[b0 + s] = total[s];
    }
  }
}

template <typename T>
void backward(const Shape& sh, const Weights<T>& w, const T* grad_z, const T* grad_ladj,
              const T* saved, int64_t tile_begin, int64_t tile_end, T* grad_x, T* grad_hc,
              T* grad_rc, T* acc) {
  const int K = sh.K, D = sh.D, H = sh.H, R = sh.R;
  const T L = T(sh.log_slope);
  const int F = fields(sh);
  // offsets of each weight's gradient in acc
  const int64_t o_mix = 0, o_eb = o_mix + K * D * D, o_xw = o_eb + D;
  const int64_t o_inner = o_xw + K * H * D, o_outer = o_inner + K * R * H * H;
  const int64_t o_outer_b = o_outer + K * R * H * H, o_ow = o_outer_b + K * R * H;
  const int64_t o_ob = o_ow + K * 2 * D * H;
  alignas(64) T gx[DMAX][S], gy[DMAX][S], gout[2 * DMAX][S], gl[S], out[2 * DMAX][S];
  alignas(64) T h[(RMAX + 1)][HMAX][S], p[RMAX][HMAX][S], gh[HMAX][S], gp[HMAX][S];
  alignas(64) T act[HMAX][S], t[HMAX][S], q[DMAX][S], gq[DMAX][S];
  for (int64_t tile = tile_begin; tile < tile_end; ++tile) {
    const int64_t b0 = tile * S;
    const int n = static_cast<int>(std::min<int64_t>(S, sh.batch - b0));
    // padded lanes get zero upstream gradients, so they add nothing to the weights'
    for (int i = 0; i < D; ++i)
      for (int s = 0; s < S; ++s) gx[i][s] = s < n ? grad_z[(b0 + s) * D + i] : T(0);
    for (int s = 0; s < S; ++s) gl[s] = s < n ? grad_ladj[b0 + s] : T(0);
    for (int k = K - 1; k >= 0; --k) {
      const T* f = saved + (tile * K + k) * F * S;
      const T* xin = f;
      const T* yv = f + D * S;
      const T* hs = f + 2 * D * S;
      for (int r = 0; r <= R; ++r)
        for (int j = 0; j < H; ++j) std::memcpy(h[r][j], hs + (r * H + j) * S, sizeof(T) * S);
      for (int r = 0; r < R; ++r)
        for (int j = 0; j < H; ++j)
          std::memcpy(p[r][j], hs + ((R + 1 + r) * H + j) * S, sizeof(T) * S);
      last_input(sh, h[R], act);
      made_out(sh, w, k, act, out);
      for (int i = 0; i < D; ++i) {
        for (int s = 0; s < S; ++s) {
          const T raw = out[D + i][s];
          const T denom = T(1) + std::abs(raw) / L;
          const T scale = flowbelief::lane_exp(raw / denom);
          const T yy = yv[i * S + s];
          gout[i][s] = gx[i][s];
          gy[i][s] = gx[i][s] * scale;
          gout[D + i][s] = (gx[i][s] * yy * scale + gl[s]) / (denom * denom);
        }
      }
      // output layer
      for (int j = 0; j < H; ++j) for (int s = 0; s < S; ++s) gh[j][s] = T(0);
      for (int m = 0; m < 2 * D; ++m) {
        const int64_t row = static_cast<int64_t>(k) * 2 * D + m;
        acc[o_ob + row] += lane_sum(gout[m]);
        const T* weights = w.ow + row * H;
        for (int j = 0; j < H; ++j) {
          acc[o_ow + row * H + j] += lane_dot(gout[m], act[j]);
          const T wt = weights[j];
          for (int s = 0; s < S; ++s) gh[j][s] += wt * gout[m][s];
        }
      }
      if (R == 0)
        for (int j = 0; j < H; ++j)
          for (int s = 0; s < S; ++s) gh[j][s] = h[0][j][s] > T(0) ? gh[j][s] : T(0);
      // residual blocks, last first
      for (int r = R - 1; r >= 0; --r) {
        const int64_t kr = static_cast<int64_t>(k) * R + r;
        const T* inner = w.inner + kr * H * H;
        const T* outer = w.outer + kr * H * H;
        for (int j = 0; j < H; ++j)
          for (int s = 0; s < S; ++s) t[j][s] = std::max(p[r][j][s], T(0));
        for (int j = 0; j < H; ++j) for (int s = 0; s < S; ++s) gp[j][s] = T(0);
        for (int i = 0; i < H; ++i) {
          acc[o_outer_b + kr * H + i] += lane_sum(gh[i]);
          for (int j = 0; j < H; ++j) {
            acc[o_outer + (kr * H + i) * H + j] += lane_dot(gh[i], t[j]);
            const T wt = outer[i * H + j];
            for (int s = 0; s < S; ++s) gp[j][s] += wt * gh[i][s];
          }
        }
        for (int j = 0; j < H; ++j)
          for (int s = 0; s < S; ++s) gp[j][s] = p[r][j][s] > T(0) ? gp[j][s] : T(0);
        if (grad_rc)
          for (int s = 0; s < n; ++s)
            for (int j = 0; j < H; ++j)
              grad_rc[((b0 + s) * K * R + kr) * H + j] = gp[j][s];
        for (int j = 0; j < H; ++j)
          for (int s = 0; s < S; ++s) t[j][s] = std::max(h[r][j][s], T(0));
        for (int i = 0; i < H; ++i) {
          for (int j = 0; j < H; ++j) {
            acc[o_inner + (kr * H + i) * H + j] += lane_dot(gp[i], t[j]);
            const T wt = inner[i * H + j];
            for (int s = 0; s < S; ++s) gh[j][s] += h[r][j][s] > T(0) ? wt * gp[i][s] : T(0);
          }
        }
      }
      // gh is now the gradient of h_0 (or a): the context term and the first layer
      if (grad_hc)
        for (int s = 0; s < n; ++s)
          for (int j = 0; j < H; ++j) grad_hc[((b0 + s) * K + k) * H + j] = gh[j][s];
      const T* xw = w.xw + static_cast<int64_t>(k) * H * D;
      // the first layer saw q(y): its gradient reaches y times q'(y) = 1 - (q / B)^2
      const T B = T(sh.bound);
      for (int i = 0; i < D; ++i)
        for (int s = 0; s < S; ++s) {
          q[i][s] = squash(yv[i * S + s], B);
          gq[i][s] = T(0);
        }
      for (int j = 0; j < H; ++j) {
        for (int i = 0; i < D; ++i) {
          acc[o_xw + (static_cast<int64_t>(k) * H + j) * D + i] += lane_dot(gh[j], q[i]);
          const T wt = xw[j * D + i];
          for (int s = 0; s < S; ++s) gq[i][s] += wt * gh[j][s];
        }
      }
      for (int i = 0; i < D; ++i)
        for (int s = 0; s < S; ++s) {
          const T slope = B > T(0) ? T(1) - (q[i][s] / B) * (q[i][s] / B) : T(1);
          gy[i][s] += gq[i][s] * slope;
        }
      if (k == 0)
        for (int i = 0; i < D; ++i) acc[o_eb + i] += lane_sum(gy[i]);
      const T* mix = w.mix + static_cast<int64_t>(k) * D * D;
      for (int j = 0; j < D; ++j) for (int s = 0; s < S; ++s) gx[j][s] = T(0);
      for (int i = 0; i < D; ++i) {
        for (int j = 0; j < D; ++j) {
          acc[o_mix + (static_cast<int64_t>(k) * D + i) * D + j] += lane_dot(gy[i], xin + j * S);
          const T wt = mix[i * D + j];
          for (int s = 0; s < S; ++s) gx[j][s] += wt * gy[i][s];
        }
      }
    }
    if (grad_x)
      for (int s = 0; s < n; ++s)
        for (int i = 0; i < D; ++i) grad_x[(b0 + s) * D + i] = gx[i][s];
  }
}

// The inverse pass (z -> x, for sampling; no gradient), block K-1 first. Row b of z uses
// context b % C (C contexts: z holds [N, C, D] samples, flattened). Per block k:
//   x = off_k + z inv_k (the first pass: the MADE at input 0, per context; see contexts)
//   passes - 1 times:  x = (z - shift(x)) / exp(s(x))  (the MADE at the current x)
//   z = mix_k^-1 x (+ loc if k == 0)
// Here w.mix holds the inverse matrices and w.eb the exit bias (loc, or zeros); first
// [C, K, 2D] holds each context's (off, inv) per block.

// the first pass of every block for contexts [c_begin, c_end): off = -shift inv and
// inv = exp(-s) at input 0, contexts as lanes
template <typename T>
void first_passes(const Shape& sh, const Weights<T>& w, int64_t contexts, const T* hc,
                  const T* rc, int64_t tile_begin, int64_t tile_end, T* first) {
  const int K = sh.K, D = sh.D, H = sh.H, R = sh.R;
  const T L = T(sh.log_slope);
  alignas(64) T out[2 * DMAX][S], h[(RMAX + 1)][HMAX][S], p[RMAX][HMAX][S], act[HMAX][S];
  for (int64_t tile = tile_begin; tile < tile_end; ++tile) {
    const int64_t c0 = tile * S;
    const int n = static_cast<int>(std::min<int64_t>(S, contexts - c0));
    for (int k = 0; k < K; ++k) {
      for (int j = 0; j < H; ++j)
        for (int s = 0; s < S; ++s) h[0][j][s] = s < n ? hc[((c0 + s) * K + k) * H + j] : T(0);
      for (int r = 0; r < R; ++r)
        for (int j = 0; j < H; ++j)
          for (int s = 0; s < S; ++s)
            p[r][j][s] = s < n ? rc[(((c0 + s) * K + k) * R + r) * H + j] : T(0);
      made<T>(sh, w, k, nullptr, h, p, act, out);
      for (int s = 0; s < n; ++s) {
        T* row = first + ((c0 + s) * K + k) * 2 * D;
        for (int i = 0; i < D; ++i) {
          const T raw = out[D + i][s];
          const T inv = flowbelief::lane_exp(-soft_log_scale(raw, L));
          row[i] = -out[i][s] * inv;
          row[D + i] = inv;
        }
      }
    }
  }
}

template <typename T>
void inverse(const Shape& sh, const Weights<T>& w, int passes, int64_t contexts, const T* z,
             const T* hc, const T* rc, const T* first, int64_t tile_begin, int64_t tile_end,
             T* x) {
  const int K = sh.K, D = sh.D, H = sh.H, R = sh.R;
  const T L = T(sh.log_slope);
  alignas(64) T zt[DMAX][S], cur[DMAX][S], out[2 * DMAX][S];
  alignas(64) T h[(RMAX + 1)][HMAX][S], p[RMAX][HMAX][S], act[HMAX][S];
  int64_t context[S];
  for (int64_t tile = tile_begin; tile < tile_end; ++tile) {
    const int64_t b0 = tile * S;
    const int n = static_cast<int>(std::min<int64_t>(S, sh.batch - b0));
    for (int s = 0; s < S; ++s) context[s] = s < n ? (b0 + s) % contexts : 0;
    for (int i = 0; i < D; ++i)
      for (int s = 0; s < S; ++s) zt[i][s] = s < n ? z[(b0 + s) * D + i] : T(0);
    for (int k = K - 1; k >= 0; --k) {
      for (int i = 0; i < D; ++i)
        for (int s = 0; s < S; ++s) {
          const T* row = first + (context[s] * K + k) * 2 * D;
          cur[i][s] = row[i] + zt[i][s] * row[D + i];
        }
      for (int pass = 1; pass < passes; ++pass) {
        for (int j = 0; j < H; ++j)
          for (int s = 0; s < S; ++s) h[0][j][s] = hc[(context[s] * K + k) * H + j];
        for (int r = 0; r < R; ++r)
          for (int j = 0; j < H; ++j)
            for (int s = 0; s < S; ++s) p[r][j][s] = rc[((context[s] * K + k) * R + r) * H + j];
        made<T>(sh, w, k, cur, h, p, act, out);
        for (int i = 0; i < D; ++i)
          for (int s = 0; s < S; ++s) {
            const T raw = out[D + i][s];
            const T ls = soft_log_scale(raw, L);
            cur[i][s] = (zt[i][s] - out[i][s]) / flowbelief::lane_exp(ls);
          }
      }
      mix_lanes<T>(D, w.mix + static_cast<int64_t>(k) * D * D, k == 0 ? w.eb : nullptr, cur,
                   zt);
    }
    for (int s = 0; s < n; ++s)
      for (int i = 0; i < D; ++i) x[(b0 + s) * D + i] = zt[i][s];
  }
}

}  // namespace

extern "C" {

int flowbelief_tile() { return S; }
int flowbelief_limits(int* d, int* h, int* r) {
  *d = DMAX;
  *h = HMAX;
  *r = RMAX;
  return 0;
}
int flowbelief_fields(int D, int H, int R) { return fields(Shape{0, 0, D, H, R, 0.0, 0.0}); }

#define FLOWBELIEF_KERNELS(T, NAME)                                                          \
  void flowbelief_forward_##NAME(int64_t batch, int K, int D, int H, int R, double log_slope, \
                                 double bound, const T* mix, const T* eb, const T* xw,       \
                                 const T* inner,                                             \
                                 const T* outer, const T* outer_b, const T* ow, const T* ob, \
                                 const T* x, const T* hc, int64_t hc_stride, const T* rc,    \
                                 int64_t rc_stride, int threads, T* z, T* ladj, T* saved) {  \
    const Shape sh{batch, K, D, H, R, log_slope, bound};                                     \
    const Weights<T> w{mix, eb, xw, inner, outer, outer_b, ow, ob};                          \
    const int64_t tiles = (batch + S - 1) / S;                                               \
    flowbelief::parallel(threads, [&](int p) {                                               \
      forward<T>(sh, w, x, hc, hc_stride, rc, rc_stride, tiles * p / threads,                \
                 tiles * (p + 1) / threads, z, ladj, saved);                                 \
    });                                                                                      \
  }                                                                                          \
  void flowbelief_backward_##NAME(int64_t batch, int K, int D, int H, int R,                 \
                                  double log_slope, double bound, const T* mix, const T* eb, \
                                  const T* xw,                                               \
                                  const T* inner, const T* outer, const T* outer_b,          \
                                  const T* ow, const T* ob, const T* grad_z,                 \
                                  const T* grad_ladj, const T* saved, int threads,           \
                                  T* grad_x, T* grad_hc, T* grad_rc, T* acc) {               \
    const Shape sh{batch, K, D, H, R, log_slope, bound};                                     \
    const Weights<T> w{mix, eb, xw, inner, outer, outer_b, ow, ob};                          \
    const int64_t tiles = (batch + S - 1) / S;                                               \
    flowbelief::parallel(threads, [&](int p) {                                               \
      backward<T>(sh, w, grad_z, grad_ladj, saved, tiles * p / threads,                      \
                  tiles * (p + 1) / threads, grad_x, grad_hc, grad_rc,                       \
                  acc + p * weight_count(sh));                                               \
    });                                                                                      \
  }                                                                                          \
  void flowbelief_inverse_##NAME(int64_t batch, int64_t contexts, int K, int D, int H, int R, \
                                 int passes, double log_slope, double bound,                 \
                                 const T* mix_inverse,                                       \
                                 const T* loc, const T* xw, const T* inner, const T* outer,  \
                                 const T* outer_b, const T* ow, const T* ob, const T* z,     \
                                 const T* hc, const T* rc, int threads, int context_threads, \
                                 T* first, T* x) {                                           \
    const Shape sh{batch, K, D, H, R, log_slope, bound};                                     \
    const Weights<T> w{mix_inverse, loc, xw, inner, outer, outer_b, ow, ob};                 \
    const int64_t context_tiles = (contexts + S - 1) / S;                                    \
    flowbelief::parallel(context_threads, [&](int p) {                                       \
      first_passes<T>(sh, w, contexts, hc, rc, context_tiles * p / context_threads,          \
                      context_tiles * (p + 1) / context_threads, first);                     \
    });                                                                                      \
    const int64_t tiles = (batch + S - 1) / S;                                               \
    flowbelief::parallel(threads, [&](int p) {                                               \
      inverse<T>(sh, w, passes, contexts, z, hc, rc, first, tiles * p / threads,             \
                 tiles * (p + 1) / threads, x);                                              \
    });                                                                                      \
  }

FLOWBELIEF_KERNELS(float, f32)
FLOWBELIEF_KERNELS(double, f64)

}  // extern "C"
