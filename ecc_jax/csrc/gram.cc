// The sample-and-Gram pass of the closed-form steps (FA-ECC, FA-LK, IC-ECC, SIC), as an XLA
// FFI handler for the CPU.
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
// Layout: the pixels go in chunks (a unit of work for a thread), a chunk in tiles of
// kGroups groups, a group's n pixels in the n lanes of a vector; the arithmetic is
// written once, lane-wise, in GCC's (and Clang's) vector extensions, over a small set of
// loads (`Lanes`) that each instruction set may replace. For a tile:
//   - locate: each group's points are warped, and classed. An interior point (its taps'
//     4 x 4 neighbourhood inside the image: the common case) needs none of the edge
//     rules, and has its image-mask taps gathered; the others take the edge rules, and a
//     valid one among them (at most a thin frame of points) its mask taps one by one.
//   - tile_columns, per channel: an interior point's taps, 12 with the gradients, are
//     gathered (loaded as vectors where a group's taps are consecutive pixels of one
//     channel: a translation's, or a near-rigid warp's, nearly always; the values are
//     the same) and differenced centrally; an edge point takes a scalar path with
//     numpy.gradient's one-sided differences. The columns [G, a, i - offset, 1] of the
//     tile go to a buffer, column by column (G a term of dW/dp at a time, over the tile).
//   - tile_gram: the buffer's Gram sums, per lane in T over the tile (fused multiply-adds,
//     on vectors as wide as the arithmetic goes), then added per lane in double.
// A chunk's lanes are summed at its end; the chunks, shared between the calling thread and
// XLA's intra-op thread pool, are added in chunk order, so the result does not depend on
// the number of threads.
//
// The vector code is chosen once, at run time. On x86-64 built by GCC: AVX-512 (32-byte
// lanes, as AVX2's, with twice the registers and mask registers, and 64-byte Gram sums:
// its 64-byte gathers are slower per element) or AVX2 with FMA, each compiled into
// functions of its own target, so the library itself needs nothing beyond x86-64.
// Elsewhere, or without them: 16-byte vectors (SSE2, NEON) whose gathers load lane by lane.

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <thread>
#include <type_traits>
#include <vector>

#include "xla/ffi/api/ffi.h"

// Clang would need every function on the way in the target too, so it builds the
// portable lanes alone.
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define ECC_JAX_X86_LANES 1
#include <immintrin.h>
// Vectors pass between functions of different targets only in code that is inlined.
#pragma GCC diagnostic ignored "-Wpsabi"
#endif

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kGroups = 16;      // groups of lanes whose columns are buffered together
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
  // Whether every element of the image has a 32-bit index, as the gathers need.
  bool gatherable() const { return H * W * C < (int64_t{1} << 31); }
};

// One non-zero entry of dW/dp_n: G_n += coef * q[i] * X[j] (G_n = coef * q[i] * X[j] for
// the first of G_n's terms).
template <typename T>
struct Term {
  int n, i, j;
  T coef;
  bool first;
};

// The terms of each n in turn, at least one each (0 for a parameter that does not move).
template <typename T>
std::vector<Term<T>> jacobian_terms(const T* dwarp, int64_t N) {
  std::vector<Term<T>> terms;
  for (int n = 0; n < N; ++n) {
    const size_t before = terms.size();
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) {
        T c = dwarp[(n * 3 + i) * 3 + j];
        if (c != 0) terms.push_back({n, i, j, c, terms.size() == before});
      }
    if (terms.size() == before) terms.push_back({n, 0, 0, T(0), true});
  }
  return terms;
}

// ----------------------------------------------------------------------------- lanes
template <typename E, size_t Bytes>
struct VectorOf {
  typedef E type __attribute__((vector_size(Bytes)));
};

// n lanes of T in a vector V, with lane masks B (an integer of T's size: -1 true, 0
// false) and 32-bit pixel indices I, n of each; the Gram sums run on vectors W of
// GramBytes (as wide as the arithmetic goes: no gathers or masks there), added to as many
// doubles D. The loads here go lane by lane; the x86 lanes below replace them with their
// instructions.
template <typename T, size_t Bytes, size_t GramBytes = Bytes>
struct Lanes {
  static constexpr int n = Bytes / sizeof(T);
  using V = typename VectorOf<T, Bytes>::type;
  using B = typename VectorOf<std::conditional_t<sizeof(T) == 4, int32_t, int64_t>, Bytes>::type;
  using I = typename VectorOf<int32_t, 4 * n>::type;
  using W = typename VectorOf<T, GramBytes>::type;
  using D = typename VectorOf<double, GramBytes>::type;

  static V gather(const T* base, I index) {
    V v;
    for (int l = 0; l < n; ++l) v[l] = base[index[l]];
    return v;
  }
  // The bytes at base + index and the next as the low two of an integer, lane by lane
  // (the x86 gathers read four: the caller keeps base + index + 3 inside the array).
  static I gather_pair(const bool* base, I index) {
    I v;
    for (int l = 0; l < n; ++l) v[l] = base[index[l]] | base[index[l] + 1] << 8;
    return v;
  }
  static V load(const T* p) {  // n consecutive elements
    V v;
    std::memcpy(&v, p, sizeof v);
    return v;
  }
  // gather_pair at the consecutive indices 0..n-1 from base.
  static I pair_run(const bool* base) {
    I v;
    for (int l = 0; l < n; ++l) v[l] = base[l] | base[l + 1] << 8;
    return v;
  }
  static B flags(const bool* p) {  // the mask of n bools
    B m;
    for (int l = 0; l < n; ++l) m[l] = -p[l];
    return m;
  }
  // Whether any bit of a vector is set (by words, not lanes: no branch per lane).
  template <typename Vec>
  static bool any_bit(const Vec& v) {
    uint64_t words[sizeof v / 8], all = 0;
    std::memcpy(words, &v, sizeof v);
    for (uint64_t word : words) all |= word;
    return all != 0;
  }
  static bool any(B m) { return any_bit(m); }
  static bool zero(I v) { return !any_bit(v); }  // whether every lane of v is 0
  template <typename Vec>
  static Vec fma(const Vec& a, const Vec& b, const Vec& c) {  // a * b + c (fused on x86)
    return a * b + c;
  }
};

#ifdef ECC_JAX_X86_LANES
#define ECC_JAX_AVX2 __attribute__((target("avx2,fma")))
#define ECC_JAX_AVX512 __attribute__((target("avx2,fma,avx512f,avx512vl,avx512dq,avx512bw")))

// a * b + c in one rounding, on x86's vectors.
using F8 = VectorOf<float, 32>::type;
using F16 = VectorOf<float, 64>::type;
using D4 = VectorOf<double, 32>::type;
using D8 = VectorOf<double, 64>::type;
ECC_JAX_AVX2 inline F8 fused(F8 a, F8 b, F8 c) { return (F8)_mm256_fmadd_ps(a, b, c); }
ECC_JAX_AVX2 inline D4 fused(D4 a, D4 b, D4 c) { return (D4)_mm256_fmadd_pd(a, b, c); }
ECC_JAX_AVX512 inline F16 fused(F16 a, F16 b, F16 c) { return (F16)_mm512_fmadd_ps(a, b, c); }
ECC_JAX_AVX512 inline D8 fused(D8 a, D8 b, D8 c) { return (D8)_mm512_fmadd_pd(a, b, c); }

// 32-byte lanes with AVX2's instructions, for both x86 targets: AVX-512 adds twice the
// registers, mask registers and 64-byte Gram sums (its 64-byte gathers and masks are
// slower per element).
template <typename T, size_t GramBytes>
struct X86 : Lanes<T, 32, GramBytes> {
  using Base = Lanes<T, 32, GramBytes>;
  using V = typename Base::V;
  using B = typename Base::B;
  using I = typename Base::I;
  static constexpr bool f32 = sizeof(T) == 4;

  ECC_JAX_AVX2 static V gather(const T* base, I index) {
    if constexpr (f32) {
      return (V)_mm256_i32gather_ps(base, (__m256i)index, 4);
    } else {  // (the masked form, every lane on: GCC 12 warns of the plain one's undefined start)
      const __m256d on = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
      return (V)_mm256_mask_i32gather_pd(_mm256_setzero_pd(), base, (__m128i)index, on, 8);
    }
  }
  ECC_JAX_AVX2 static I gather_pair(const bool* base, I index) {
    const int* at = reinterpret_cast<const int*>(base);
    if constexpr (f32) return (I)_mm256_i32gather_epi32(at, (__m256i)index, 1) & 0xffff;
    else return (I)_mm_i32gather_epi32(at, (__m128i)index, 1) & 0xffff;
  }
  ECC_JAX_AVX2 static I pair_run(const bool* base) {
    int64_t lo = 0, hi = 0;  // (a bool is a byte, 0 or 1)
    std::memcpy(&lo, base, X86::n), std::memcpy(&hi, base + 1, X86::n);
    const __m128i l = _mm_cvtsi64_si128(lo), h = _mm_cvtsi64_si128(hi);
    if constexpr (f32) return (I)(_mm256_cvtepu8_epi32(l) | _mm256_slli_epi32(_mm256_cvtepu8_epi32(h), 8));
    else return (I)(_mm_cvtepu8_epi32(l) | _mm_slli_epi32(_mm_cvtepu8_epi32(h), 8));
  }
  ECC_JAX_AVX2 static B flags(const bool* p) {
    int64_t bytes = 0;  // (a bool is a byte, 0 or 1)
    std::memcpy(&bytes, p, X86::n);
    const __m128i b = _mm_cvtsi64_si128(bytes);
    return (B)(f32 ? _mm256_cvtepu8_epi32(b) : _mm256_cvtepu8_epi64(b)) != 0;
  }
  ECC_JAX_AVX2 static bool any(B m) { return !_mm256_testz_si256((__m256i)m, (__m256i)m); }
  ECC_JAX_AVX2 static bool zero(I v) {
    if constexpr (f32) return _mm256_testz_si256((__m256i)v, (__m256i)v);
    else return _mm_testz_si128((__m128i)v, (__m128i)v);
  }
  template <typename Vec>
  static Vec fma(const Vec& a, const Vec& b, const Vec& c) {
    return fused(a, b, c);
  }
};
#endif

// n elements from p on: p itself where it has them (count >= n), else the `count` it has
// (none if count <= 0: the end of the pixels) copied to `part`, padded with zeros.
template <typename E, size_t n>
const E* readable(const E* p, int64_t count, E (&part)[n]) {
  if (count >= int64_t(n)) return p;
  std::fill_n(part, n, E(0));
  std::copy_n(p, std::max<int64_t>(count, 0), part);
  return part;
}

// A vector Vec of the first `count` elements from p, zeros after (as `readable`).
template <typename Vec, typename E>
Vec first(const E* p, int64_t count) {
  E part[sizeof(Vec) / sizeof(E)];
  Vec v;
  std::memcpy(&v, readable(p, count, part), sizeof v);
  return v;
}

// The even and the odd elements of the concatenation (lo, hi): x and y of (x, y) pairs.
template <typename L>
void split_pairs(const typename L::V& lo, const typename L::V& hi, typename L::V& even,
                 typename L::V& odd) {
#if defined(__GNUC__) && !defined(__clang__)
  typename L::B index;
  for (int l = 0; l < L::n; ++l) index[l] = 2 * l;
  even = __builtin_shuffle(lo, hi, index), odd = __builtin_shuffle(lo, hi, index + 1);
#else
  for (int l = 0; l < L::n; ++l) {
    const int e = 2 * l % L::n;
    even[l] = l < L::n / 2 ? lo[e] : hi[e], odd[l] = l < L::n / 2 ? lo[e + 1] : hi[e + 1];
  }
#endif
}

template <typename L>
typename L::V floor_of(const typename L::V& x) {
  const typename L::V t = __builtin_convertvector(__builtin_convertvector(x, typename L::I),
                                                  typename L::V);  // truncated
  return t > x ? t - 1 : t;
}

// Whether the `count` bools from p on are all true (a bool is a byte, 0 or 1).
template <int count>
bool all_true(const bool* p) {
  static_assert(count > 0 && count <= 16);
  constexpr int low = count < 8 ? count : 8;
  constexpr uint64_t ones = 0x0101010101010101ull;
  uint64_t lo = 0;
  std::memcpy(&lo, p, low);
  if constexpr (count > low) return lo == ones && all_true<count - low>(p + low);
  else return lo == ones >> (8 * (8 - low));
}

// Whether a group's indices are consecutive (index[l] = index[0] + l): then what a gather
// at them reads is one run of memory, which loads as a vector (the common case for the
// tap corners of a translation or a near-rigid warp, one channel).
template <typename L>
bool consecutive(const typename L::I& index) {
  using I = typename L::I;
  I iota{};  // (a constant: the lanes are set from literals only)
  for (int l = 0; l < L::n; ++l) iota[l] = l;
  return L::zero((index - iota) != (I{} + index[0]));
}

// ----------------------------------------------------------------------------- one group
// A group's points: X = (x, y, 1) on the template, (u, v) = (W X)_{0, 1} / h2 in the
// image, r = 1 / h2; the first of the four taps (r0, c0) and the fractions tx, ty; whether
// the sample is valid (ok) and whether the taps' 4 x 4 neighbourhood lies inside the image
// (interior), whose corner (r0 - 1, c0 - 1) is pixel `corner` (0 where not interior), and
// whether the corners are consecutive pixels (run: the taps of a channel load as vectors).
template <typename L>
struct Located {
  typename L::V X[3], u, v, r, c0, r0, tx, ty;
  typename L::B ok, interior;
  typename L::I corner;
  bool run;
};

// Whether every tap of non-zero weight of a point is a valid image pixel (one point).
inline bool taps_valid(const bool* valid, int64_t W, int64_t r0, int64_t c0, double tx,
                       double ty) {
  const bool* v = valid + r0 * W + c0;
  const bool left = tx != 1, right = tx != 0, up = ty != 1, down = ty != 0;
  return (v[0] | !left | !up) & (v[1] | !right | !up) & (v[W] | !left | !down) &
         (v[W + 1] | !right | !down);
}

// A pair's warp and image size as lane vectors, and the flags that choose locate's paths:
// made once per chunk, not reloaded by every group.
template <typename T, typename L>
struct Frame {
  typename L::V w[9], W, H;  // the warp's entries (row-major), the image's width and height
  typename L::I row;         // W, the pixels of a row
  bool projective;           // the warp's last row is not (0, 0, 1)
  bool gatherable;           // see Shape

  Frame(const T* warp, const Shape& s) : row(typename L::I{} + int32_t(s.W)) {
    for (int i = 0; i < 9; ++i) w[i] = typename L::V{} + warp[i];
    W = typename L::V{} + T(s.W), H = typename L::V{} + T(s.H);
    projective = warp[6] != 0 || warp[7] != 0 || warp[8] != 1;
    gatherable = s.gatherable();
  }
};

// The first taps (r0, c0), the fractions and which samples are valid under the edge
// rules: a valid point's taps lie inside the image (one exactly on the last row or column
// takes the taps one step back, weights (0, 1)); an invalid one's are set to (0, 0).
template <typename T, typename L>
void at_the_edges(const Frame<T, L>& f, const typename L::B& counted, Located<L>& g) {
  using V = typename L::V;
  using B = typename L::B;
  const V zero{}, one = zero + 1, W = f.W, H = f.H;
  const B inside = (g.u >= -1) & (g.u < W) & (g.v >= -1) & (g.v < H);  // false for NaN
  const V us = inside ? g.u : zero, vs = inside ? g.v : zero;
  const V c = floor_of<L>(us), r = floor_of<L>(vs), tx = us - c, ty = vs - r;
  // Left of or above the image the first tap carries weight; on the last row or
  // column the second does, unless the point lies exactly on it.
  g.ok = counted & inside & (c >= 0) & (r >= 0) & ((c < W - 1) | (tx == 0)) &
         ((r < H - 1) | (ty == 0));
  const B last_col = c == W - 1, last_row = r == H - 1;
  g.c0 = g.ok ? (last_col ? c - 1 : c) : zero, g.r0 = g.ok ? (last_row ? r - 1 : r) : zero;
  g.tx = last_col ? one : tx, g.ty = last_row ? one : ty;
}

// Warp the group of pixels [k, k + count) (count <= 0: none) and find which samples are
// valid: the pixel counts, and every tap with a non-zero weight is a valid image pixel.
template <typename T, typename L>
void locate(const Pair<T>& p, const Shape& s, const Frame<T, L>& f, int64_t k, int64_t count,
            Located<L>& g) {
  using V = typename L::V;
  using B = typename L::B;
  using I = typename L::I;
  constexpr int n = L::n;
  const V zero{}, one = zero + 1;
  split_pairs<L>(first<V>(p.grid + 2 * k, 2 * count), first<V>(p.grid + 2 * k + n, 2 * count - n),
                 g.X[0], g.X[1]);
  g.X[2] = one;
  bool part[n];
  const B counted = L::flags(readable(p.tvalid + k, count, part));
  const V *w = f.w, x = g.X[0], y = g.X[1];
  g.u = w[0] * x + w[1] * y + w[2], g.v = w[3] * x + w[4] * y + w[5], g.r = one;
  if (f.projective) {  // (else h2 = 1: no division)
    const V h2 = w[6] * x + w[7] * y + w[8];
    g.u /= h2, g.v /= h2, g.r /= h2;
  }
  // Interior: floor(u) in [1, W - 3], floor(v) in [1, H - 3]. A group of interior points
  // (the common case) needs none of the edge rules.
  g.interior = counted & (g.u >= 1) & (g.u < f.W - 2) & (g.v >= 1) & (g.v < f.H - 2);
  if (!f.gatherable) g.interior = B{};
  if (L::any(~g.interior)) {
    at_the_edges<T, L>(f, counted, g);
  } else {
    g.c0 = floor_of<L>(g.u), g.r0 = floor_of<L>(g.v), g.tx = g.u - g.c0, g.ty = g.v - g.r0;
    g.ok = g.interior;
  }
  g.corner = __builtin_convertvector(g.interior ? g.r0 - 1 : zero, I) * f.row +
             __builtin_convertvector(g.interior ? g.c0 - 1 : zero, I);
  g.run = consecutive<L>(g.corner);
  if (p.valid == nullptr) return;  // no image mask: every tap may carry weight
  const bool* at = p.valid + (g.run ? g.corner[0] : 0);
  // A run whose two tap rows are valid throughout (every group away from a mask's edge)
  // keeps its samples as they are.
  const bool valid_run =
      g.run && all_true<n + 1>(at + s.W + 1) && all_true<n + 1>(at + 2 * s.W + 1);
  if (!valid_run && L::any(g.interior)) {  // the mask at the four taps, bytes [00, 01, 10, 11]
    const typename L::I top = g.run ? L::pair_run(at + s.W + 1)
                                    : L::gather_pair(p.valid, g.corner + f.row + 1),
                        bottom = g.run ? L::pair_run(at + 2 * s.W + 1)
                                       : L::gather_pair(p.valid, g.corner + 2 * f.row + 1);
    const B taps = __builtin_convertvector(top | bottom << 16, B);
    // Inside, the left and upper taps always carry weight, the others where tx, ty != 0.
    const B row_needs = 0x1 | ((g.tx != 0) & 0x100);
    const B needed = row_needs | ((g.ty != 0) & row_needs) << 16;
    g.ok &= ~g.interior | ((taps & needed) == needed);
  }
  const B edge = g.ok & ~g.interior;
  if (L::any(edge))
    for (int l = 0; l < n; ++l)
      if (edge[l])
        g.ok[l] =
            -taps_valid(p.valid, s.W, int64_t(g.r0[l]), int64_t(g.c0[l]), g.tx[l], g.ty[l]);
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
// P[(r * W + c) * C]) and, with `gradients`, of its differences along numpy.gradient's
// stencils (one point, anywhere in the image).
template <typename T>
void bilinear(const T* P, const Shape& s, int64_t r0, int64_t c0, T tx, T ty, bool gradients,
              T& value, T& dx, T& dy) {
  const int64_t C = s.C, row = s.W * C;
  const T wx[2] = {1 - tx, tx}, wy[2] = {1 - ty, ty};
  const Stencil sx[2] = {stencil(c0, s.W), stencil(c0 + 1, s.W)};
  const Stencil sy[2] = {stencil(r0, s.H), stencil(r0 + 1, s.H)};
  value = dx = dy = 0;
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

// The interpolated channel and, with `gradients`, its gradients at a group's points.
template <typename L>
struct Sample {
  typename L::V value, gx, gy;
};

// A channel interpolated at a group's valid interior points from its taps,
// tap(dr, dc) at (r0 + dr, c0 + dc) for dr, dc in [-1, 2]: every difference is central (0
// at the other points).
template <typename T, typename L, typename Tap>
void from_taps(const Located<L>& g, bool gradients, const Tap& tap, Sample<L>& out) {
  using V = typename L::V;
  const V wx0 = 1 - g.tx, wx1 = g.tx, wy0 = 1 - g.ty, wy1 = g.ty;
  const V t0 = tap(0, 0), t1 = tap(0, 1), b0 = tap(1, 0), b1 = tap(1, 1);  // top, bottom
  const typename L::B use = g.ok & g.interior;
  out.value = use ? wy0 * (wx0 * t0 + wx1 * t1) + wy1 * (wx0 * b0 + wx1 * b1) : V{};
  if (gradients) {
    const V dx0 = wx0 * (t1 - tap(0, -1)) + wx1 * (tap(0, 2) - t0);
    const V dx1 = wx0 * (b1 - tap(1, -1)) + wx1 * (tap(1, 2) - b0);
    const V dy0 = wy0 * (b0 - tap(-1, 0)) + wy1 * (tap(2, 0) - t0);
    const V dy1 = wy0 * (b1 - tap(-1, 1)) + wy1 * (tap(2, 1) - t1);
    out.gx = use ? T(0.5) * (wy0 * dx0 + wy1 * dx1) : V{};
    out.gy = use ? T(0.5) * (wx0 * dy0 + wx1 * dy1) : V{};
  } else {
    out.gx = out.gy = V{};
  }
}

// A channel P interpolated at a group's valid interior points (from_taps), its taps
// loaded as vectors where the corners are consecutive pixels of one channel, else gathered.
template <typename T, typename L>
void gathered(const T* P, const Shape& s, const Located<L>& g, bool gradients, Sample<L>& out) {
  const int64_t C = s.C, row = s.W * C;
  if (C == 1 && g.run) {
    const T* first_corner = P + g.corner[0];
    const auto load = [&](int64_t dr, int64_t dc) {
      return L::load(first_corner + (dr + 1) * row + (dc + 1));
    };
    from_taps<T, L>(g, gradients, load, out);
  } else {
    const typename L::I corner = g.corner * int32_t(C);
    const auto gather = [&](int64_t dr, int64_t dc) {
      return L::gather(P + (dr + 1) * row + (dc + 1) * C, corner);
    };
    from_taps<T, L>(g, gradients, gather, out);
  }
}

// A channel P of the (H, W, C) image, and with `gradients` its gradients, interpolated at
// a group's valid points (0 elsewhere).
template <typename T, typename L>
void interpolate(const T* P, const Shape& s, const Located<L>& g, bool gradients,
                 Sample<L>& out) {
  if (L::any(g.interior)) gathered<T, L>(P, s, g, gradients, out);
  else out = Sample<L>{};
  const typename L::B edge = g.ok & ~g.interior;
  if (L::any(edge))
    for (int l = 0; l < L::n; ++l)
      if (edge[l]) {
        T value, dx, dy;
        bilinear(P, s, int64_t(g.r0[l]), int64_t(g.c0[l]), g.tx[l], g.ty[l], gradients, value,
                 dx, dy);
        out.value[l] = value, out.gx[l] = dx, out.gy[l] = dy;
      }
}

// ----------------------------------------------------------------------------- one tile
// The columns [G, a, i - offset, 1] of channel c at a tile's pixels [k, k + count), one
// group of each in g[j], into cols[m * groups + j] (zeros where a sample is not valid).
template <typename T, typename L, int64_t groups>
void tile_columns(const Pair<T>& p, const Shape& s, const std::vector<Term<T>>& terms,
                  int64_t c, int64_t k, int64_t count, const Located<L>* g, typename L::V* cols) {
  using V = typename L::V;
  const V zero{}, one = zero + 1;
  const V offset = zero + p.offset[c];
  V q[3][groups];
  for (int64_t j = 0; j < groups; ++j) {
    Sample<L> i;
    interpolate<T, L>(p.image + c, s, g[j], s.N > 0, i);
    // G_n = q^T (dW/dp_n) X with q = (gx, gy, -(gx u + gy v)) / h2: the chain rule
    // through the perspective division (the affine family has no term with q_2). Where
    // a sample is not valid, r, u, v may be anything, NaN included.
    const V r = g[j].ok ? g[j].r : zero, u = g[j].ok ? g[j].u : zero, v = g[j].ok ? g[j].v : zero;
    q[0][j] = i.gx * r, q[1][j] = i.gy * r, q[2][j] = -(i.gx * u + i.gy * v) * r;
    cols[(s.N + s.P) * groups + j] = g[j].ok ? i.value - offset : zero;
    cols[(s.N + s.P + 1) * groups + j] = g[j].ok ? one : zero;
  }
  for (int64_t a = 0; a < s.P; ++a) {
    const T* given = p.given + (c * s.P + a) * s.K + k;
    for (int64_t j = 0; j < groups; ++j)
      cols[(s.N + a) * groups + j] = g[j].ok ? first<V>(given + j * L::n, count - j * L::n) : zero;
  }
  for (const Term<T>& t : terms) {  // a term at a time over the tile: no indexing per group
    V* G = cols + t.n * groups;
    for (int64_t j = 0; j < groups; ++j)
      G[j] = L::fma(t.coef * q[t.i][j], g[j].X[t.j], t.first ? zero : G[j]);
  }
}

// The double sums of a Gram entry, lane by lane (aligned: on the heap too).
template <typename L>
struct alignas(sizeof(typename L::D)) Sums {
  typename L::D lanes;
};

// A vector's lanes as doubles: floats folded in halves (one addition more, in float) to
// fit one vector.
template <typename L>
typename L::D in_double(const typename L::W& v) {
  if constexpr (sizeof(v[0]) == sizeof(double)) {
    return v;
  } else {
    using Half = typename VectorOf<std::remove_reference_t<decltype(v[0])>, sizeof v / 2>::type;
    Half lo, hi;
    std::memcpy(&lo, &v, sizeof lo);
    std::memcpy(&hi, reinterpret_cast<const char*>(&v) + sizeof lo, sizeof hi);
    return __builtin_convertvector(lo + hi, typename L::D);
  }
}

// sums[a * M + b] (a <= b) += the sums of columns a and b over the tile (`size` elements
// of T each, from cols), lane by lane: in T over the tile, then in double.
template <typename L, size_t size>
void tile_gram(const void* cols, int64_t M, Sums<L>* sums) {
  using W = typename L::W;
  constexpr int64_t m = size * sizeof(W{}[0]) / sizeof(W);  // vectors W per column
  auto load = [cols](int64_t a, int64_t j) {  // (memcpy: the buffer holds vectors V)
    W w;
    std::memcpy(&w, static_cast<const char*>(cols) + (a * m + j) * sizeof(W), sizeof w);
    return w;
  };
  for (int64_t a = 0; a < M; ++a) {
    W x[m];
    for (int64_t j = 0; j < m; ++j) x[j] = load(a, j);
    for (int64_t b = a; b < M; ++b) {
      W sum = x[0] * load(b, 0);
      for (int64_t j = 1; j < m; ++j) sum = L::fma(x[j], load(b, j), sum);
      sums[a * M + b].lanes += in_double<L>(sum);
    }
  }
}

// The Gram sums of the pixels [k0, k1) of one pair into acc (C, M, M), upper triangles.
template <typename T, typename L>
void chunk_gram(const Pair<T>& p, const Shape& s, const std::vector<Term<T>>& terms,
                int64_t k0, int64_t k1, double* acc) {
  constexpr int64_t groups = kGroups, tile = groups * L::n;
  const int64_t M = s.M();
  std::vector<Sums<L>> sums(s.C * M * M);
  const Frame<T, L> frame(p.warp, s);
  Located<L> located[groups];
  alignas(64) typename L::V cols[kMaxColumns * groups];
  for (int64_t t = k0; t < k1; t += tile) {
    const int64_t count = std::min(tile, k1 - t);
    // A tile without a pixel that counts adds nothing (e.g. a finished pair of a batch).
    if (std::none_of(p.tvalid + t, p.tvalid + t + count, [](bool v) { return v; })) continue;
    for (int64_t j = 0; j < groups; ++j)
      locate<T, L>(p, s, frame, t + j * L::n, count - j * L::n, located[j]);
    for (int64_t c = 0; c < s.C; ++c) {
      tile_columns<T, L, groups>(p, s, terms, c, t, count, located, cols);
      tile_gram<L, tile>(cols, M, sums.data() + c * M * M);
    }
  }
  for (int64_t e = 0; e < s.C * M * M; ++e)
    for (size_t l = 0; l < sizeof(Sums<L>) / sizeof(double); ++l) acc[e] += sums[e].lanes[l];
}

template <typename T>
using ChunkGram = void (*)(const Pair<T>&, const Shape&, const std::vector<Term<T>>&, int64_t,
                           int64_t, double*);

#ifdef ECC_JAX_X86_LANES
// chunk_gram on the x86 lanes: everything it calls is inlined, so compiled for the target.
template <typename T>
ECC_JAX_AVX2 __attribute__((flatten)) void chunk_gram_avx2(const Pair<T>& p, const Shape& s,
                                                           const std::vector<Term<T>>& terms,
                                                           int64_t k0, int64_t k1, double* acc) {
  chunk_gram<T, X86<T, 32>>(p, s, terms, k0, k1, acc);
}

template <typename T>
ECC_JAX_AVX512 __attribute__((flatten)) void chunk_gram_avx512(
    const Pair<T>& p, const Shape& s, const std::vector<Term<T>>& terms, int64_t k0, int64_t k1,
    double* acc) {
  chunk_gram<T, X86<T, 64>>(p, s, terms, k0, k1, acc);
}
#endif

// chunk_gram on the widest lanes this CPU has, or on narrower ones that the environment's
// ECC_JAX_CPU_LANES names ("avx2", "portable": for the tests of those paths).
template <typename T>
ChunkGram<T> chosen_chunk_gram() {
  const char* named = std::getenv("ECC_JAX_CPU_LANES");
  const std::string lanes = named ? named : "";
#ifdef ECC_JAX_X86_LANES
  __builtin_cpu_init();
  const bool avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  const bool avx512 = avx2 && __builtin_cpu_supports("avx512f") &&
                      __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512bw") &&
                      __builtin_cpu_supports("avx512vl");
  if (avx512 && lanes != "avx2" && lanes != "portable") return chunk_gram_avx512<T>;
  if (avx2 && lanes != "portable") return chunk_gram_avx2<T>;
#endif
  return chunk_gram<T, Lanes<T, 16>>;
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
    static const ChunkGram<T> chosen = chosen_chunk_gram<T>();
    for (int64_t i; (i = next.fetch_add(1)) < total();) {
      const int64_t pair = i / chunks_per_pair, chunk = i % chunks_per_pair;
      const int64_t k0 = chunk * kChunk, k1 = std::min(k0 + kChunk, shape.K);
      chosen(pairs[pair], shape, terms[pair], k0, k1, sums.data() + i * block());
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
