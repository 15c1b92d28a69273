// The sample-and-Gram pass of the forward ECC steps, as an XLA FFI handler for the CPU.
//
// It computes exactly what ecc_jax.gram.reference_gram computes (see there for the
// contract), in one pass over the template pixels and without materialising anything
// per pixel: for each pixel, the image (and, with a Jacobian, its gradients) is
// interpolated bilinearly at the warped point (the gradients, numpy.gradient's
// differences of the masked image, straight from the image's taps, so no gradient planes
// are ever formed), the steepest-descent row G = grad I . dW/dp is formed, and the
// pixel's columns [G, a, i - offset, 1] (a: P given columns, e.g. the template) are added
// to the Gram matrix of its channel.
//
// Layout: pixels go in tiles; a tile's columns are written to a small buffer, then its
// Gram sums are taken lane by lane (vectorised by the compiler) and added in double.
// Tiles are grouped into chunks of fixed size, shared between the calling thread and
// XLA's intra-op thread pool; the chunks' sums are added in chunk order, so the result
// does not depend on the number of threads.

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kTile = 64;        // pixels whose columns are buffered together
constexpr int64_t kLanes = 8;        // partial sums per Gram entry (one vector register)
constexpr int64_t kChunk = 4096;     // pixels per unit of work for a thread
constexpr int64_t kMaxColumns = 16;  // N + P + 2

// Where one pair's arrays start (the handler's batch dimensions are broadcast).
template <typename T>
struct Pair {
  const T* image;          // (H, W, C) the masked image, channels last
  const bool* valid;       // (H, W) pixels that may carry interpolation weight; null: all
  const T* grid;           // (K, 2) template points (x, y)
  const T* given;          // (C, P, K) the given columns, pixels last
  const bool* tvalid;      // (K,) template pixels that count
  const T* warp;           // (3, 3) template -> image
  const T* dwarp;          // (N, 3, 3) d warp / d p_n
  const T* offset;         // (C,) image offset
  T* gram;                 // (C, M, M) output, M = N + P + 2
};

struct Shape {
  int64_t C, H, W, K, N, P;
  int64_t M() const { return N + P + 2; }
};

// One non-zero entry of dW/dp_n: G_n += coef * q[i] * X[j].
template <typename T>
struct Term {
  int n, i, j;
  T coef;
};

template <typename T>
std::vector<Term<T>> jacobian_terms(const T* dwarp, int64_t N) {
  std::vector<Term<T>> terms;
  for (int n = 0; n < N; ++n)
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) {
        T c = dwarp[(n * 3 + i) * 3 + j];
        if (c != 0) terms.push_back({n, i, j, c});
      }
  return terms;
}

// The warped points of a tile, lane by lane: u, v in image pixels, h2 the homogeneous
// scale, and the first of the four taps (r0, c0) with the fractions tx, ty.
template <typename T>
struct Points {
  T u[kTile], v[kTile], h2[kTile], tx[kTile], ty[kTile];
  int32_t c0[kTile], r0[kTile];
};

// Warp the tile's points X and find which samples are valid (ok[lane]): the pixel
// counts, and every tap with a non-zero weight is a valid image pixel. A valid point's
// taps lie inside the image (one exactly on the last row or column takes the taps one
// step back, weights (0, 1)); an invalid one's are set to (0, 0), safe to read.
template <typename T>
void locate(const Pair<T>& p, const Shape& s, const T (&X)[3][kTile], const int32_t* counted,
            Points<T>& pts, int32_t* ok) {
  const T* w = p.warp;
  const int32_t W = static_cast<int32_t>(s.W), H = static_cast<int32_t>(s.H);
  for (int64_t l = 0; l < kTile; ++l) {  // vectorised: no branch
    const T x = X[0][l], y = X[1][l];
    const T h2 = w[6] * x + w[7] * y + w[8];
    const T u = (w[0] * x + w[1] * y + w[2]) / h2, v = (w[3] * x + w[4] * y + w[5]) / h2;
    const bool inside = (u >= -1) & (u < T(W)) & (v >= -1) & (v < T(H));  // false for NaN
    const T us = inside ? u : T(0), vs = inside ? v : T(0);
    int32_t c = static_cast<int32_t>(us), r = static_cast<int32_t>(vs);  // truncation,
    c -= T(c) > us;                                                      // then floor
    r -= T(r) > vs;
    const T tx = us - T(c), ty = vs - T(r);
    // Left of or above the image the first tap carries weight; on the last row or
    // column the second does, unless the point lies exactly on it.
    const bool good = counted[l] & inside & (c >= 0) & (r >= 0) & ((c < W - 1) | (tx == 0)) &
                      ((r < H - 1) | (ty == 0));
    const bool last_col = c == W - 1, last_row = r == H - 1;
    pts.c0[l] = good ? c - last_col : 0, pts.r0[l] = good ? r - last_row : 0;
    pts.tx[l] = last_col ? T(1) : tx, pts.ty[l] = last_row ? T(1) : ty;
    pts.u[l] = u, pts.v[l] = v, pts.h2[l] = h2;
    ok[l] = good;
  }
  if (p.valid == nullptr) return;
  for (int64_t l = 0; l < kTile; ++l) {  // the image mask at the taps of non-zero weight
    const bool* valid = p.valid + pts.r0[l] * s.W + pts.c0[l];
    const bool left = pts.tx[l] != 1, right = pts.tx[l] != 0;
    const bool up = pts.ty[l] != 1, down = pts.ty[l] != 0;
    ok[l] &= (valid[0] | !left | !up) & (valid[1] | !right | !up) &
             (valid[s.W] | !left | !down) & (valid[s.W + 1] | !right | !down);
  }
}

// Numpy.gradient's neighbours of index c on an axis of length n: central differences
// inside, one-sided on the first and last entry.
struct Stencil {
  int64_t lo, hi;
  float scale;
};

inline Stencil stencil(int64_t c, int64_t n) {
  int64_t lo = c > 0 ? c - 1 : 0, hi = c < n - 1 ? c + 1 : n - 1;
  return {lo, hi, hi - lo == 2 ? 0.5f : 1.0f};
}

// Bilinear interpolation at (r0 + ty, c0 + tx) of a channel P (pixel (r, c) at
// P[r * row + c * C]) and, with `gradients`, of its differences along the stencils sx
// (per tap column), sy (per tap row).
template <typename T>
inline void bilinear(const T* P, int64_t row, int64_t C, int64_t r0, int64_t c0,
                     const T (&wx)[2], const T (&wy)[2], const Stencil (&sx)[2],
                     const Stencil (&sy)[2], bool gradients, T& value, T& dx, T& dy) {
  for (int a = 0; a < 2; ++a) {
    const T* line = P + (r0 + a) * row;
    for (int b = 0; b < 2; ++b) {
      const T weight = wy[a] * wx[b];
      const int64_t col = (c0 + b) * C;
      value += weight * line[col];
      if (gradients) {
        dx += weight * T(sx[b].scale) * (line[sx[b].hi * C] - line[sx[b].lo * C]);
        dy += weight * T(sy[a].scale) * (P[sy[a].hi * row + col] - P[sy[a].lo * row + col]);
      }
    }
  }
}

// One channel P of the (H, W, C) image, and with `gradients` its gradients, interpolated
// at the tile's valid points into value, gx, gy (kTile each; 0 where not valid).
template <typename T>
void interpolate(const T* P, const Shape& s, const Points<T>& pts, const int32_t* ok,
                 bool gradients, T* value, T* gx, T* gy) {
  const int64_t H = s.H, W = s.W, C = s.C, row = W * C;  // strides of a column and a row
  for (int64_t l = 0; l < kTile; ++l) {
    T val = 0, dx = 0, dy = 0;
    const int64_t c0 = pts.c0[l], r0 = pts.r0[l];
    const T wx[2] = {1 - pts.tx[l], pts.tx[l]}, wy[2] = {1 - pts.ty[l], pts.ty[l]};
    if (ok[l] && c0 >= 1 && c0 + 2 < W && r0 >= 1 && r0 + 2 < H) {
      // Away from the edges every difference is central: the same sums as below with the
      // stencils' constants folded in (the common case, without a test per tap).
      const T* top = P + r0 * row + c0 * C;  // tap (r0, c0)
      const T* bottom = top + row;
      val = wy[0] * (wx[0] * top[0] + wx[1] * top[C]) +
            wy[1] * (wx[0] * bottom[0] + wx[1] * bottom[C]);
      if (gradients) {
        const T dx0 = wx[0] * (top[C] - top[-C]) + wx[1] * (top[2 * C] - top[0]);
        const T dx1 = wx[0] * (bottom[C] - bottom[-C]) + wx[1] * (bottom[2 * C] - bottom[0]);
        const T dy0 = wy[0] * (bottom[0] - top[-row]) + wy[1] * (bottom[row] - top[0]);
        const T dy1 =
            wy[0] * (bottom[C] - top[C - row]) + wy[1] * (bottom[row + C] - top[C]);
        dx = T(0.5) * (wy[0] * dx0 + wy[1] * dx1);
        dy = T(0.5) * (wx[0] * dy0 + wx[1] * dy1);
      }
    } else if (ok[l]) {
      const Stencil sx[2] = {stencil(c0, W), stencil(c0 + 1, W)};
      const Stencil sy[2] = {stencil(r0, H), stencil(r0 + 1, H)};
      bilinear(P, row, C, r0, c0, wx, wy, sx, sy, gradients, val, dx, dy);
    }
    value[l] = val, gx[l] = dx, gy[l] = dy;
  }
}

// The columns [G, a, i - offset, 1] of channel c at the tile's pixels into cols[m][lane]
// (zeros where a pixel is not valid).
template <typename T>
void channel_columns(const Pair<T>& p, const Shape& s, const std::vector<Term<T>>& terms,
                     int64_t c, int64_t k0, int64_t n, const Points<T>& pts,
                     const T (&X)[3][kTile], const int32_t* ok, T* cols) {
  T value[kTile], gx[kTile], gy[kTile], q[3][kTile];
  interpolate(p.image + c, s, pts, ok, s.N > 0, value, gx, gy);
  // G_n = q^T (dW/dp_n) X with q = (gx, gy, -(gx u + gy v)) / h2: the chain rule
  // through the perspective division (the affine family has no term with q_2).
  for (int64_t l = 0; l < kTile; ++l) {
    const bool use = ok[l];  // elsewhere h2, u, v may be anything, NaN included
    const T r = 1 / (use ? pts.h2[l] : T(1)), u = use ? pts.u[l] : T(0), v = use ? pts.v[l] : T(0);
    q[0][l] = gx[l] * r, q[1][l] = gy[l] * r;
    q[2][l] = -(gx[l] * u + gy[l] * v) * r;
  }
  std::fill(cols, cols + s.N * kTile, T(0));
  for (const Term<T>& t : terms) {
    T* G = cols + t.n * kTile;
    const T *qi = q[t.i], *xj = X[t.j];
    for (int64_t l = 0; l < kTile; ++l) G[l] += t.coef * qi[l] * xj[l];
  }
  for (int64_t j = 0; j < s.P; ++j) {
    const T* given = p.given + (c * s.P + j) * s.K + k0;
    T* a_col = cols + (s.N + j) * kTile;
    std::fill(a_col + n, a_col + kTile, T(0));
    for (int64_t l = 0; l < n; ++l) {
      const T a = given[l];  // read unconditionally, so that the loop vectorises
      a_col[l] = ok[l] ? a : T(0);
    }
  }
  const T offset = p.offset[c];
  T *i_col = cols + (s.N + s.P) * kTile, *one = i_col + kTile;
  for (int64_t l = 0; l < kTile; ++l) {
    i_col[l] = ok[l] ? value[l] - offset : T(0);
    one[l] = ok[l] ? T(1) : T(0);
  }
}

// acc[a][b] (a <= b) += sum over the tile's lanes of cols[a] * cols[b].
template <typename T>
void tile_gram(const T* cols, int64_t M, double* acc) {
  for (int64_t a = 0; a < M; ++a)
    for (int64_t b = a; b < M; ++b) {
      const T* x = cols + a * kTile;
      const T* y = cols + b * kTile;
      T lanes[kLanes] = {};
      for (int64_t j = 0; j < kTile; j += kLanes)
        for (int64_t l = 0; l < kLanes; ++l) lanes[l] += x[j + l] * y[j + l];
      T sum = 0;
      for (int64_t l = 0; l < kLanes; ++l) sum += lanes[l];
      acc[a * M + b] += sum;
    }
}

// The Gram sums of the pixels [k0, k1) of one pair into acc (C, M, M), upper triangles.
template <typename T>
void chunk_gram(const Pair<T>& p, const Shape& s, const std::vector<Term<T>>& terms,
                int64_t k0, int64_t k1, double* acc) {
  const int64_t M = s.M();
  Points<T> pts;
  int32_t counted[kTile], ok[kTile];
  T X[3][kTile], cols[kMaxColumns * kTile];
  for (int64_t t = k0; t < k1; t += kTile) {
    const int64_t n = std::min(kTile, k1 - t);
    // A tile without a pixel that counts adds nothing (e.g. a finished pair of a batch).
    if (std::none_of(p.tvalid + t, p.tvalid + t + n, [](bool v) { return v; })) continue;
    for (int64_t l = 0; l < kTile; ++l) {
      const bool in = l < n;
      X[0][l] = in ? p.grid[2 * (t + l)] : T(0), X[1][l] = in ? p.grid[2 * (t + l) + 1] : T(0);
      X[2][l] = 1;
      counted[l] = in && p.tvalid[t + l];
    }
    locate(p, s, X, counted, pts, ok);
    for (int64_t c = 0; c < s.C; ++c) {
      channel_columns(p, s, terms, c, t, n, pts, X, ok, cols);
      tile_gram(cols, M, acc + c * M * M);
    }
  }
}

// A batch of pairs split into chunks of pixels, done by whichever thread claims them.
template <typename T>
struct Work {
  std::vector<Pair<T>> pairs;
  Shape shape;
  int64_t chunks_per_pair;
  std::vector<std::vector<Term<T>>> terms;
  std::vector<double> sums;  // one C x M x M block per chunk
  std::atomic<int64_t> next{0}, done{0};

  int64_t total() const { return static_cast<int64_t>(pairs.size()) * chunks_per_pair; }
  int64_t block() const { return shape.C * shape.M() * shape.M(); }

  void run() {
    for (int64_t i; (i = next.fetch_add(1)) < total();) {
      const int64_t pair = i / chunks_per_pair, chunk = i % chunks_per_pair;
      const int64_t k0 = chunk * kChunk, k1 = std::min(k0 + kChunk, shape.K);
      chunk_gram(pairs[pair], shape, terms[pair], k0, k1, sums.data() + i * block());
      done.fetch_add(1, std::memory_order_release);
    }
  }

  void finish() const {
    const int64_t M = shape.M();
    for (int64_t pair = 0; pair < static_cast<int64_t>(pairs.size()); ++pair) {
      for (int64_t e = 0; e < block(); ++e) {
        double total_e = 0;
        for (int64_t chunk = 0; chunk < chunks_per_pair; ++chunk)
          total_e += sums[(pair * chunks_per_pair + chunk) * block() + e];
        const int64_t c = e / (M * M), a = (e / M) % M, b = e % M;
        if (a <= b) {
          pairs[pair].gram[e] = static_cast<T>(total_e);
          pairs[pair].gram[(c * M + b) * M + a] = static_cast<T>(total_e);
        }
      }
    }
  }
};

// The offset of element `index` of a batch (shape `batch`) in a buffer whose leading
// dimensions are `dims` (each 1, broadcast, or the batch's) over `inner` elements.
int64_t batch_offset(int64_t index, const std::vector<int64_t>& batch,
                     ffi::AnyBuffer::Dimensions dims, int64_t inner) {
  int64_t offset = 0, stride = inner;
  for (int64_t d = static_cast<int64_t>(batch.size()) - 1; d >= 0; --d) {
    const int64_t i = index % batch[d];
    index /= batch[d];
    if (dims[d] != 1) offset += i * stride;
    stride *= dims[d];
  }
  return offset;
}

int64_t trailing(ffi::AnyBuffer::Dimensions dims, int64_t rank) {
  int64_t n = 1;
  for (int64_t d = static_cast<int64_t>(dims.size()) - rank; d < static_cast<int64_t>(dims.size());
       ++d)
    n *= dims[d];
  return n;
}

template <ffi::DataType DT>
ffi::Error forward_gram(ffi::ThreadPool pool, ffi::AnyBuffer image, ffi::AnyBuffer valid,
                        ffi::AnyBuffer grid, ffi::AnyBuffer given, ffi::AnyBuffer tvalid,
                        ffi::AnyBuffer warp, ffi::AnyBuffer dwarp, ffi::AnyBuffer offset,
                        ffi::Result<ffi::AnyBuffer> gram) {
  using T = ffi::NativeType<DT>;
  auto out = gram->dimensions();
  const int64_t L = static_cast<int64_t>(out.size()) - 3;  // batch dimensions
  auto idims = image.dimensions(), ddims = dwarp.dimensions(), gdims = given.dimensions();
  if (L < 0 || static_cast<int64_t>(idims.size()) != L + 3 ||
      static_cast<int64_t>(ddims.size()) != L + 3 || static_cast<int64_t>(gdims.size()) != L + 3)
    return ffi::Error::InvalidArgument("forward_gram: unexpected ranks");
  Shape s{idims[L + 2], idims[L], idims[L + 1], grid.dimensions()[L], ddims[L], gdims[L + 1]};
  if (s.M() > kMaxColumns) return ffi::Error::InvalidArgument("forward_gram: too many columns");
  std::vector<int64_t> batch(out.begin(), out.begin() + L);
  int64_t B = 1;
  for (int64_t b : batch) B *= b;

  auto work = std::make_shared<Work<T>>();
  work->shape = s;
  work->chunks_per_pair = std::max<int64_t>(1, (s.K + kChunk - 1) / kChunk);
  for (int64_t b = 0; b < B; ++b) {
    auto at = [&](ffi::AnyBuffer buf, int64_t rank) {
      return batch_offset(b, batch, buf.dimensions(), trailing(buf.dimensions(), rank));
    };
    const bool* valid_at = valid.element_count() ? valid.typed_data<bool>() + at(valid, 2) : nullptr;
    Pair<T> p{image.typed_data<T>() + at(image, 3),   valid_at,
              grid.typed_data<T>() + at(grid, 2),     given.typed_data<T>() + at(given, 3),
              tvalid.typed_data<bool>() + at(tvalid, 1), warp.typed_data<T>() + at(warp, 2),
              dwarp.typed_data<T>() + at(dwarp, 3),   offset.typed_data<T>() + at(offset, 1),
              gram->typed_data<T>() + b * s.C * s.M() * s.M()};
    work->terms.push_back(jacobian_terms(p.dwarp, s.N));
    work->pairs.push_back(p);
  }
  work->sums.assign(work->total() * work->block(), 0.0);

  const int64_t helpers = std::min<int64_t>(pool.num_threads(), work->total() - 1);
  for (int64_t h = 0; h < helpers; ++h) pool.Schedule([work] { work->run(); });
  work->run();
  while (work->done.load(std::memory_order_acquire) < work->total()) std::this_thread::yield();
  work->finish();
  return ffi::Error::Success();
}

}  // namespace

#define ECC_JAX_FORWARD_GRAM(NAME, DT)                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME, forward_gram<DT>, \
                                ffi::Ffi::Bind()        \
                                    .Ctx<ffi::ThreadPool>() \
                                    .Arg<ffi::AnyBuffer>() \
                                    .Arg<ffi::AnyBuffer>() \
                                    .Arg<ffi::AnyBuffer>() \
                                    .Arg<ffi::AnyBuffer>() \
                                    .Arg<ffi::AnyBuffer>() \
                                    .Arg<ffi::AnyBuffer>() \
                                    .Arg<ffi::AnyBuffer>() \
                                    .Arg<ffi::AnyBuffer>() \
                                    .Ret<ffi::AnyBuffer>());

ECC_JAX_FORWARD_GRAM(ecc_jax_forward_gram_f32, ffi::DataType::F32)
ECC_JAX_FORWARD_GRAM(ecc_jax_forward_gram_f64, ffi::DataType::F64)

#ifndef ECC_JAX_BUILT_WITH_JAXLIB
#define ECC_JAX_BUILT_WITH_JAXLIB "0"
#endif

// The jaxlib whose XLA FFI headers this library was built with (setup.py): a jaxlib older
// than that cannot run its handlers, so ecc_jax.gram registers them only under one as new.
extern "C" const char* ecc_jax_built_with_jaxlib() { return ECC_JAX_BUILT_WITH_JAXLIB; }
