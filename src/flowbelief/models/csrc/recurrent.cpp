// One-layer RNN (tanh), GRU and LSTM over padded histories, forward and backward through
// time, for flowbelief.models.native: the last hidden state of each row, at its own length.
//
// The published nets have 4 hidden units and 3 input features, so PyTorch's per-step
// kernels spend their time on overhead. Here each tile of S rows runs in lockstep, every
// quantity an S-wide array (vectorized across rows); rows come sorted by length, so a
// tile runs only to its own longest row. Gates and biases follow PyTorch's layout and
// equations: W_ih [G H, F], W_hh [G H, H], b_ih, b_hh [G H]; G = 1 (RNN), 3 (GRU: r, z, n),
// 4 (LSTM: i, f, g, o).
//
// Layouts: x [B, T, F] (row-major, zero-padded), rows [tiles * S] (row index per lane, -1
// for none), length [tiles * S] (0 for none), steps [tiles] (each tile's longest length),
// offset [tiles] (each tile's first step in saved); out [B, H]. saved holds, per tile and
// step, the fields of each cell (below), each [S]. Weight gradients add into acc [W]
// (W_ih, W_hh, b_ih, b_hh), one row per thread ([threads, W]). Thread p runs tiles p,
// p + threads, ... (sorted by length, so each gets long and short ones alike).
#include "lanes.h"

namespace {

using flowbelief::S;
using flowbelief::lane_dot;
using flowbelief::lane_sum;

constexpr int FMAX = 16;
constexpr int HMAX = 16;

enum Cell { RNN = 0, GRU = 1, LSTM = 2 };

inline int gates(int cell) { return cell == RNN ? 1 : cell == GRU ? 3 : 4; }

// saved fields per step: RNN h; GRU r, z, n, hn (W_hn h + b_hn), h; LSTM i, f, g, o, c, h
inline int fields(int cell, int H) { return (cell == RNN ? 1 : cell == GRU ? 5 : 6) * H; }

struct Shape {
  int cell, T, F, H;
};

template <typename T>
struct Weights {
  const T *w_ih, *w_hh, *b_ih, *b_hh;
};

template <typename T>
inline void load_x(const Shape& sh, const T* x, const int64_t* rows, int t, T (*xt)[S]) {
  for (int f = 0; f < sh.F; ++f)
    for (int s = 0; s < S; ++s)
      xt[f][s] = rows[s] >= 0 ? x[(rows[s] * sh.T + t) * sh.F + f] : T(0);
}

// a[g][s] = b[g] + sum_j W[g][j] v[j][s] for g < rows_out
template <typename T>
inline void affine(const T* w, const T* b, int rows_out, int cols, const T (*v)[S],
                   T (*a)[S]) {
  for (int g = 0; g < rows_out; ++g) {
    const T bias = b[g];
    for (int s = 0; s < S; ++s) a[g][s] = bias;
    for (int j = 0; j < cols; ++j) {
      const T wt = w[g * cols + j];
      for (int s = 0; s < S; ++s) a[g][s] += wt * v[j][s];
    }
  }
}

// One step of every lane: h (and c) from x_t and the state before, in place; the gates
// land in gi and gh, and the step's fields in f where it is not null. The whole-history
// forward and the streaming step both run this, so a streamed state equals the batch's
// bit for bit.
template <typename T>
inline void advance(const Shape& sh, const Weights<T>& w, const T (*xt)[S], T (*h)[S],
                    T (*c)[S], T (*gi)[S], T (*gh)[S], T* f) {
  const int H = sh.H, F = sh.F, G = gates(sh.cell);
  affine(w.w_ih, w.b_ih, G * H, F, xt, gi);
  affine(w.w_hh, w.b_hh, G * H, H, h, gh);
  if (sh.cell == RNN) {
    for (int j = 0; j < H; ++j)
      for (int s = 0; s < S; ++s) h[j][s] = flowbelief::lane_tanh(gi[j][s] + gh[j][s]);
    if (f) for (int j = 0; j < H; ++j) std::memcpy(f + j * S, h[j], sizeof(T) * S);
  } else if (sh.cell == GRU) {
    for (int j = 0; j < H; ++j) {
      for (int s = 0; s < S; ++s) {
        const T r = flowbelief::lane_sigmoid(gi[j][s] + gh[j][s]);
        const T z = flowbelief::lane_sigmoid(gi[H + j][s] + gh[H + j][s]);
        const T hn = gh[2 * H + j][s];
        const T n = flowbelief::lane_tanh(gi[2 * H + j][s] + r * hn);
        gi[j][s] = r;
        gi[H + j][s] = z;
        gi[2 * H + j][s] = n;
        gh[2 * H + j][s] = hn;
        h[j][s] = (T(1) - z) * n + z * h[j][s];
      }
    }
    if (f)
      for (int j = 0; j < H; ++j) {
        std::memcpy(f + j * S, gi[j], sizeof(T) * S);
        std::memcpy(f + (H + j) * S, gi[H + j], sizeof(T) * S);
        std::memcpy(f + (2 * H + j) * S, gi[2 * H + j], sizeof(T) * S);
        std::memcpy(f + (3 * H + j) * S, gh[2 * H + j], sizeof(T) * S);
        std::memcpy(f + (4 * H + j) * S, h[j], sizeof(T) * S);
      }
  } else {
    for (int j = 0; j < H; ++j) {
      for (int s = 0; s < S; ++s) {
        const T i = flowbelief::lane_sigmoid(gi[j][s] + gh[j][s]);
        const T fg = flowbelief::lane_sigmoid(gi[H + j][s] + gh[H + j][s]);
        const T g = flowbelief::lane_tanh(gi[2 * H + j][s] + gh[2 * H + j][s]);
        const T o = flowbelief::lane_sigmoid(gi[3 * H + j][s] + gh[3 * H + j][s]);
        c[j][s] = fg * c[j][s] + i * g;
        h[j][s] = o * flowbelief::lane_tanh(c[j][s]);
        gi[j][s] = i;
        gi[H + j][s] = fg;
        gi[2 * H + j][s] = g;
        gi[3 * H + j][s] = o;
      }
    }
    if (f)
      for (int j = 0; j < H; ++j) {
        for (int q = 0; q < 4; ++q)
          std::memcpy(f + (q * H + j) * S, gi[q * H + j], sizeof(T) * S);
        std::memcpy(f + (4 * H + j) * S, c[j], sizeof(T) * S);
        std::memcpy(f + (5 * H + j) * S, h[j], sizeof(T) * S);
      }
  }
}

template <typename T>
void forward(const Shape& sh, const Weights<T>& w, const T* x, const int64_t* rows,
             const int64_t* length, const int64_t* steps, const int64_t* offset,
             int64_t tile_first, int64_t tile_end, int64_t tile_step, T* out, T* saved) {
  const int H = sh.H, NF = fields(sh.cell, H);
  alignas(64) T xt[FMAX][S], h[HMAX][S], c[HMAX][S], gi[4 * HMAX][S], gh[4 * HMAX][S];
  for (int64_t tile = tile_first; tile < tile_end; tile += tile_step) {
    const int64_t* lane_rows = rows + tile * S;
    const int64_t* lane_len = length + tile * S;
    for (int j = 0; j < H; ++j)
      for (int s = 0; s < S; ++s) h[j][s] = c[j][s] = T(0);
    for (int t = 0; t < steps[tile]; ++t) {
      load_x(sh, x, lane_rows, t, xt);
      advance(sh, w, xt, h, c, gi, gh, saved ? saved + (offset[tile] + t) * NF * S : nullptr);
      for (int s = 0; s < S; ++s)
        if (lane_len[s] == t + 1)
          for (int j = 0; j < H; ++j) out[lane_rows[s] * H + j] = h[j][s];
    }
  }
}

// One streaming step of K rows: x [K, F], the state h, c [K, H] (c: LSTM only) to the new
// state h_out, c_out [K, H]; tiles of S rows, tile_first, + tile_step, ... below tile_end.
template <typename T>
void step(const Shape& sh, const Weights<T>& w, int64_t K, const T* x, const T* h_in,
          const T* c_in, int64_t tile_first, int64_t tile_end, int64_t tile_step, T* h_out,
          T* c_out) {
  const int H = sh.H, F = sh.F;
  alignas(64) T xt[FMAX][S], h[HMAX][S], c[HMAX][S], gi[4 * HMAX][S], gh[4 * HMAX][S];
  for (int64_t tile = tile_first; tile < tile_end; tile += tile_step) {
    const int64_t first = tile * S;
    const int lanes = static_cast<int>(std::min<int64_t>(S, K - first));
    for (int s = 0; s < S; ++s) {
      const bool on = s < lanes;
      for (int q = 0; q < F; ++q) xt[q][s] = on ? x[(first + s) * F + q] : T(0);
      for (int j = 0; j < H; ++j) {
        h[j][s] = on ? h_in[(first + s) * H + j] : T(0);
        c[j][s] = on && c_in ? c_in[(first + s) * H + j] : T(0);
      }
    }
    advance(sh, w, xt, h, c, gi, gh, static_cast<T*>(nullptr));
    for (int s = 0; s < lanes; ++s)
      for (int j = 0; j < H; ++j) {
        h_out[(first + s) * H + j] = h[j][s];
        if (c_out) c_out[(first + s) * H + j] = c[j][s];
      }
  }
}

template <typename T>
void backward(const Shape& sh, const Weights<T>& w, const T* x, const int64_t* rows,
              const int64_t* length, const int64_t* steps, const int64_t* offset,
              int64_t tile_first, int64_t tile_end, int64_t tile_step, const T* grad_out,
              const T* saved, T* acc) {
  const int H = sh.H, F = sh.F, G = gates(sh.cell), NF = fields(sh.cell, H);
  const int64_t o_wih = 0, o_whh = o_wih + G * H * F, o_bih = o_whh + G * H * H;
  const int64_t o_bhh = o_bih + G * H;
  alignas(64) T xt[FMAX][S], dh[HMAX][S], dc[HMAX][S], dprev[HMAX][S], zeros[S];
  alignas(64) T dai[4 * HMAX][S], dah[4 * HMAX][S];
  for (int s = 0; s < S; ++s) zeros[s] = T(0);
  for (int64_t tile = tile_first; tile < tile_end; tile += tile_step) {
    const int64_t* lane_rows = rows + tile * S;
    const int64_t* lane_len = length + tile * S;
    for (int j = 0; j < H; ++j)
      for (int s = 0; s < S; ++s) dh[j][s] = dc[j][s] = T(0);
    for (int t = static_cast<int>(steps[tile]) - 1; t >= 0; --t) {
      for (int s = 0; s < S; ++s)
        if (lane_len[s] == t + 1)
          for (int j = 0; j < H; ++j) dh[j][s] += grad_out[lane_rows[s] * H + j];
      const T* f = saved + (offset[tile] + t) * NF * S;
      const T* before = t > 0 ? saved + (offset[tile] + t - 1) * NF * S : nullptr;
      const int h_field = NF / H - 1;  // h is each cell's last field
      auto h_prev = [&](int j) { return before ? before + (h_field * H + j) * S : zeros; };
      if (sh.cell == RNN) {
        for (int j = 0; j < H; ++j)
          for (int s = 0; s < S; ++s) {
            const T hv = f[j * S + s];
            dai[j][s] = dah[j][s] = dh[j][s] * (T(1) - hv * hv);
          }
      } else if (sh.cell == GRU) {
        for (int j = 0; j < H; ++j) {
          const T* hp = h_prev(j);
          for (int s = 0; s < S; ++s) {
            const T r = f[j * S + s], z = f[(H + j) * S + s], n = f[(2 * H + j) * S + s];
            const T hn = f[(3 * H + j) * S + s];
            const T d = dh[j][s];
            const T dan = d * (T(1) - z) * (T(1) - n * n);
            const T daz = d * (hp[s] - n) * z * (T(1) - z);
            const T dar = dan * hn * r * (T(1) - r);
            dai[j][s] = dah[j][s] = dar;
            dai[H + j][s] = dah[H + j][s] = daz;
            dai[2 * H + j][s] = dan;
            dah[2 * H + j][s] = dan * r;
          }
        }
      } else {
        for (int j = 0; j < H; ++j) {
          const T* cp = before ? before + (4 * H + j) * S : zeros;
          for (int s = 0; s < S; ++s) {
            const T i = f[j * S + s], fg = f[(H + j) * S + s], g = f[(2 * H + j) * S + s];
            const T o = f[(3 * H + j) * S + s], cv = f[(4 * H + j) * S + s];
            const T tc = flowbelief::lane_tanh(cv);
            const T d = dh[j][s];
            const T dcv = dc[j][s] + d * o * (T(1) - tc * tc);
            dai[j][s] = dah[j][s] = dcv * g * i * (T(1) - i);
            dai[H + j][s] = dah[H + j][s] = dcv * cp[s] * fg * (T(1) - fg);
            dai[2 * H + j][s] = dah[2 * H + j][s] = dcv * i * (T(1) - g * g);
            dai[3 * H + j][s] = dah[3 * H + j][s] = d * tc * o * (T(1) - o);
            dc[j][s] = dcv * fg;
          }
        }
      }
      load_x(sh, x, lane_rows, t, xt);
      for (int g = 0; g < G * H; ++g) {
        acc[o_bih + g] += lane_sum(dai[g]);
        acc[o_bhh + g] += lane_sum(dah[g]);
        for (int q = 0; q < F; ++q) acc[o_wih + g * F + q] += lane_dot(dai[g], xt[q]);
        for (int j = 0; j < H; ++j) acc[o_whh + g * H + j] += lane_dot(dah[g], h_prev(j));
      }
      // the gradient reaching h_{t-1}: through W_hh, and (GRU) through z directly
      for (int j = 0; j < H; ++j) {
        if (sh.cell == GRU) {
          for (int s = 0; s < S; ++s) dprev[j][s] = dh[j][s] * f[(H + j) * S + s];
        } else {
          for (int s = 0; s < S; ++s) dprev[j][s] = T(0);
        }
      }
      for (int g = 0; g < G * H; ++g)
        for (int j = 0; j < H; ++j) {
          const T wt = w.w_hh[g * H + j];
          for (int s = 0; s < S; ++s) dprev[j][s] += wt * dah[g][s];
        }
      for (int j = 0; j < H; ++j) std::memcpy(dh[j], dprev[j], sizeof(T) * S);
    }
  }
}

}  // namespace

extern "C" {

int flowbelief_recurrent_limits(int* f, int* h) {
  *f = FMAX;
  *h = HMAX;
  return 0;
}
int flowbelief_recurrent_fields(int cell, int H) { return fields(cell, H); }

#define FLOWBELIEF_RECURRENT(T, NAME)                                                        \
  void flowbelief_recurrent_forward_##NAME(                                                  \
      int cell, int steps_max, int F, int H, const T* w_ih, const T* w_hh, const T* b_ih,    \
      const T* b_hh, const T* x, const int64_t* rows, const int64_t* length,                 \
      const int64_t* steps, const int64_t* offset, int64_t tiles, int threads, T* out,       \
      T* saved) {                                                                            \
    const Shape sh{cell, steps_max, F, H};                                                   \
    const Weights<T> w{w_ih, w_hh, b_ih, b_hh};                                              \
    flowbelief::parallel(threads, [&](int p) {                                               \
      forward<T>(sh, w, x, rows, length, steps, offset, p, tiles, threads, out, saved);      \
    });                                                                                      \
  }                                                                                          \
  void flowbelief_recurrent_step_##NAME(                                                     \
      int cell, int F, int H, const T* w_ih, const T* w_hh, const T* b_ih, const T* b_hh,   \
      int64_t K, const T* x, const T* h_in, const T* c_in, int threads, T* h_out,            \
      T* c_out) {                                                                            \
    const Shape sh{cell, 1, F, H};                                                           \
    const Weights<T> w{w_ih, w_hh, b_ih, b_hh};                                              \
    const int64_t tiles = (K + S - 1) / S;                                                   \
    flowbelief::parallel(threads, [&](int p) {                                               \
      step<T>(sh, w, K, x, h_in, c_in, p, tiles, threads, h_out, c_out);                     \
    });                                                                                      \
  }                                                                                          \
  void flowbelief_recurrent_backward_##NAME(                                                 \
      int cell, int steps_max, int F, int H, const T* w_ih, const T* w_hh, const T* b_ih,    \
      const T* b_hh, const T* x, const int64_t* rows, const int64_t* length,                 \
      const int64_t* steps, const int64_t* offset, int64_t tiles, int threads,               \
      const T* grad_out, const T* saved, T* acc) {                                           \
    const Shape sh{cell, steps_max, F, H};                                                   \
    const Weights<T> w{w_ih, w_hh, b_ih, b_hh};                                              \
    const int64_t count = int64_t(gates(cell)) * H * (F + H + 2);                            \
    flowbelief::parallel(threads, [&](int p) {                                               \
      backward<T>(sh, w, x, rows, length, steps, offset, p, tiles, threads, grad_out, saved, \
                  acc + p * count);                                                          \
    });                                                                                      \
  }

FLOWBELIEF_RECURRENT(float, f32)
FLOWBELIEF_RECURRENT(double, f64)

}  // extern "C"
