// Fused mean value coordinates + exact Jacobian of the cage map (float64), one point per thread.
//
// Computes, for every point x, the cage map mu'(x) = x + phi(x) . (C' - C), its Jacobian
// J = d mu' / dx and the unnormalised weight sum W, in one pass over the cage faces. The
// derivative is forward-mode: every intermediate quantity carries its gradient with respect to
// the three coordinates of x (a dual number with three tangents), so nothing per point-face pair
// is ever written to memory. The formula, its guards and its constants are exactly those of
// cagegs_ns/ops/mvc.py (Ju, Schaefer, Warren 2005, with the atan2 arc form and q = 1 + cos).
//
// A second entry point gives the MVC weights phi(x) [V] themselves with their gradient [3, V]
// (the basis of every cage map of this source cage: mu'(x) = x + phi(x) . D for any D = C' - C),
// in one pass instead of one per three vertices.
//
// Points the MVC formula cannot differentiate (on a cage vertex, on a face, or with any
// non-finite result) are flagged and left to the PyTorch path, which owns the surface fix-up.
//
// The same file builds as C++ (threads over points; `c++ -x c++`) and as CUDA (`nvcc`). The
// entry points are plain C so Python loads them with ctypes; every array is contiguous:
//   points [P,3] f64, verts [V,3] f64, disp [V,3] f64, faces [F,3] i64,
//   mapped [P,3] f64, jac [P,3,3] f64 (row-major, J[i][j] = d mu'_i / d x_j), wsum [P] f64,
//   flag [P] u8 (1: recompute this point in PyTorch); the basis entry writes basis [P,4,V] f64
//   (row 0 phi, rows 1..3 d phi / dx, dy, dz) instead of mapped and jac.
//
// A third pair of entry points serves cage learning, where the cage vertices are the variables:
// the normalised weights phi [P, V] of points with respect to a cage (including the vertex and
// face snapping of the PyTorch path) and the vector-Jacobian product of phi with respect to the
// cage vertices. Both run one thread per point-face pair and write per-pair results that a
// per-point pass (forward) or PyTorch's sum (backward) reduces in a fixed order, so results are
// deterministic. The derivative is forward-mode with nine tangents, the coordinates of the face's
// three vertices; d(v - x)/dv = I.
//
// A last pair computes cage learning's two patch terms per point (cagegs_ns/cage/losses.py: the
// normal term 1 - |cos| between the deformed patch's PCA normal, refined by two differentiable
// inverse-iteration steps, and the source normal; the point-to-surface term) with their gradients
// with respect to the patch's k deformed neighbours and the point itself.

#include <math.h>
#include <stdint.h>

#ifdef __CUDACC__
#include <cuda_runtime.h>
#define HD __host__ __device__ __forceinline__
#define HD_MEMBER __host__ __device__ __forceinline__
#else
#define HD static inline
#define HD_MEMBER inline
#endif

namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr double kEpsVertex = 1e-12;
constexpr double kEpsFace = 1e-12;
constexpr double kEpsDegenerate = 1e-13;
constexpr double kTiny = 1e-300;

// A dual number with N tangents.
template <int N>
struct DN {
  double v;
  double d[N];
};

template <int N>
HD DN<N> nconst(double v) {
  DN<N> r;
  r.v = v;
  for (int i = 0; i < N; ++i) r.d[i] = 0.0;
  return r;
}
template <int N>
HD DN<N> operator+(const DN<N>& p, const DN<N>& q) {
  DN<N> r;
  r.v = p.v + q.v;
  for (int i = 0; i < N; ++i) r.d[i] = p.d[i] + q.d[i];
  return r;
}
template <int N>
HD DN<N> operator-(const DN<N>& p, const DN<N>& q) {
  DN<N> r;
  r.v = p.v - q.v;
  for (int i = 0; i < N; ++i) r.d[i] = p.d[i] - q.d[i];
  return r;
}
template <int N>
HD DN<N> operator-(double s, const DN<N>& q) {
  DN<N> r;
  r.v = s - q.v;
  for (int i = 0; i < N; ++i) r.d[i] = -q.d[i];
  return r;
}
template <int N>
HD DN<N> operator-(const DN<N>& p, double s) {
  DN<N> r = p;
  r.v = p.v - s;
  return r;
}
template <int N>
HD DN<N> operator*(double s, const DN<N>& q) {
  DN<N> r;
  r.v = s * q.v;
  for (int i = 0; i < N; ++i) r.d[i] = s * q.d[i];
  return r;
}
template <int N>
HD DN<N> operator*(const DN<N>& p, const DN<N>& q) {
  DN<N> r;
  r.v = p.v * q.v;
  for (int i = 0; i < N; ++i) r.d[i] = p.d[i] * q.v + p.v * q.d[i];
  return r;
}
template <int N>
HD DN<N> operator/(const DN<N>& p, const DN<N>& q) {
  const double inv = 1.0 / q.v;
  DN<N> r;
  r.v = p.v * inv;
  for (int i = 0; i < N; ++i) r.d[i] = (p.d[i] - r.v * q.d[i]) * inv;
  return r;
}

HD double nval(double x) { return x; }
HD double nconst_like(double v, double) { return v; }
template <int N>
HD DN<N> nconst_like(double v, const DN<N>&) {
  return nconst<N>(v);
}
template <int N>
HD double nval(const DN<N>& x) { return x.v; }

// sqrt(clamp(x, min=1e-300)), sin and atan2 for plain and dual numbers (the clamp's gradient is 0
// below its bound, as in PyTorch).
HD double nsqrt_clamped(double x) { return sqrt(x >= kTiny ? x : kTiny); }
template <int N>
HD DN<N> nsqrt_clamped(const DN<N>& x) {
  if (!(x.v >= kTiny)) return nconst<N>(sqrt(kTiny));
  const double r = sqrt(x.v);
  const double k = 0.5 / r;
  DN<N> out;
  out.v = r;
  for (int i = 0; i < N; ++i) out.d[i] = k * x.d[i];
  return out;
}
HD double nsin(double x) { return sin(x); }
template <int N>
HD DN<N> nsin(const DN<N>& x) {
  const double cs = cos(x.v);
  DN<N> r;
  r.v = sin(x.v);
  for (int i = 0; i < N; ++i) r.d[i] = cs * x.d[i];
  return r;
}
HD double natan2(double y, double x) { return atan2(y, x); }
template <int N>
HD DN<N> natan2(const DN<N>& y, const DN<N>& x) {
  const double r2 = x.v * x.v + y.v * y.v;
  const double k = r2 > 0.0 ? 1.0 / r2 : 0.0;
  DN<N> r;
  r.v = atan2(y.v, x.v);
  for (int i = 0; i < N; ++i) r.d[i] = (x.v * y.d[i] - y.v * x.d[i]) * k;
  return r;
}
template <class T>
HD T nnorm3(const T& x, const T& y, const T& z) {
  return nsqrt_clamped(x * x + y * y + z * z);
}

// The difference v_k - x of a face's corner k, as a plain number or with tangent 3k + c (the
// coordinates of the face's vertices).
template <class T>
struct Seed;
template <>
struct Seed<double> {
  HD_MEMBER static double at(double value, int, int) { return value; }
};
template <int N>
struct Seed<DN<N>> {
  HD_MEMBER static DN<N> at(double value, int k, int c) {
    DN<N> r = nconst<N>(value);
    r.d[3 * k + c] = 1.0;
    return r;
  }
};

constexpr int kRegular = 0, kOnFace = 1, kNoWeight = 2;

// One face's corner weights w[3] from the differences v_k - x of its corners to the point (the
// formula, guards and order of operations of mvc_unnormalised in cagegs_ns/ops/mvc.py). Returns kRegular (w set), kOnFace (pi - h < eps) or
// kNoWeight (the point lies in the face's plane outside it, or a denominator vanishes).
template <class T>
HD void vertex_diffs(const double* p, const double* verts, const int64_t* idx, T* dx, T* dy, T* dz) {
  for (int k = 0; k < 3; ++k) {
    const double* v = verts + 3 * idx[k];
    dx[k] = Seed<T>::at(v[0] - p[0], k, 0);
    dy[k] = Seed<T>::at(v[1] - p[1], k, 1);
    dz[k] = Seed<T>::at(v[2] - p[2], k, 2);
  }
}

template <class T>
HD int face_corner_weights(const T* dx, const T* dy, const T* dz, T* w) {
  T ux[3], uy[3], uz[3], dist[3];
  for (int k = 0; k < 3; ++k) {
    dist[k] = nnorm3(dx[k], dy[k], dz[k]);
    ux[k] = dx[k] / dist[k];
    uy[k] = dy[k] / dist[k];
    uz[k] = dz[k] / dist[k];
  }
  T theta[3], sin_t[3];
  for (int k = 0; k < 3; ++k) {
    const int a = (k + 1) % 3, b = (k + 2) % 3;
    const T dn = nnorm3(ux[a] - ux[b], uy[a] - uy[b], uz[a] - uz[b]);
    const T sm = nnorm3(ux[a] + ux[b], uy[a] + uy[b], uz[a] + uz[b]);
    theta[k] = 2.0 * natan2(dn, sm);
  }
  const T h = 0.5 * (theta[0] + theta[1] + theta[2]);
  if (kPi - nval(h) < kEpsFace) return kOnFace;
  for (int k = 0; k < 3; ++k) sin_t[k] = nsin(theta[k]);
  const double det = nval(ux[0]) * (nval(uy[1]) * nval(uz[2]) - nval(uz[1]) * nval(uy[2])) -
                     nval(uy[0]) * (nval(ux[1]) * nval(uz[2]) - nval(uz[1]) * nval(ux[2])) +
                     nval(uz[0]) * (nval(ux[1]) * nval(uy[2]) - nval(uy[1]) * nval(ux[2]));
  const double sign = (det > 0.0) - (det < 0.0);
  const T sin_h = nsin(h);
  T q[3], s[3];
  for (int k = 0; k < 3; ++k) {
    const T den = sin_t[(k + 1) % 3] * sin_t[(k + 2) % 3];
    if (fabs(nval(den)) < kEpsDegenerate) return kNoWeight;
    q[k] = 2.0 * (sin_h * nsin(h - theta[k])) / den;
  }
  for (int k = 0; k < 3; ++k) {
    const T prod = (2.0 - q[k]) * q[k];
    if (!(nval(prod) > 0.0)) return kNoWeight;
    s[k] = sign * nsqrt_clamped(prod);
    if (fabs(nval(s[k])) <= kEpsDegenerate) return kNoWeight;
  }
  for (int k = 0; k < 3; ++k) {
    const int kp = (k + 1) % 3, km = (k + 2) % 3;
    const T c_p = q[kp] - 1.0, c_m = q[km] - 1.0;
    const T num = theta[k] - c_p * theta[km] - c_m * theta[kp];
    w[k] = num / (dist[k] * sin_t[kp] * s[km]);
  }
  return kRegular;
}

// Barycentric weights b[3] of the point on a face, from the differences of its corners to the
// point and the sub-triangle areas (the PyTorch path's face snapping).
template <class T>
HD void face_barycentric(const T* dx, const T* dy, const T* dz, T* b) {
  T area[3];
  for (int k = 0; k < 3; ++k) {
    const int a = (k + 1) % 3, c = (k + 2) % 3;
    const T cx = dy[a] * dz[c] - dz[a] * dy[c];
    const T cy = dz[a] * dx[c] - dx[a] * dz[c];
    const T cz = dx[a] * dy[c] - dy[a] * dx[c];
    area[k] = nnorm3(cx, cy, cz);
  }
  T total = area[0] + area[1] + area[2];
  if (!(nval(total) >= kTiny)) total = nconst_like(kTiny, total);  // clamp(min=1e-300)
  for (int k = 0; k < 3; ++k) b[k] = area[k] / total;
}

// Three tangents: the derivative with respect to the point x (the exact Jacobian's kernel).
using D = DN<3>;

HD D dvar(double v, double a, double b, double c) {
  D r;
  r.v = v;
  r.d[0] = a;
  r.d[1] = b;
  r.d[2] = c;
  return r;
}

HD bool finite(double x) { return x - x == 0.0; }

// One point's MVC weights, forward-differentiated: calls acc(i, w_i) for every corner weight (cage
// vertex i; a vertex gets one call per face it belongs to) and sets *wsum to the weight sum W.
// Returns 1 when the point must be recomputed in PyTorch (on a vertex or a face).
template <class Acc>
HD int point_weights(const double* p, const double* verts, int64_t num_v, const int64_t* faces,
                     int64_t num_f, double scale, Acc& acc, D* wsum) {
  const double px = p[0], py = p[1], pz = p[2];
  // On a vertex: one-hot weights, no derivative here.
  for (int64_t i = 0; i < num_v; ++i) {
    const double dx = verts[3 * i] - px, dy = verts[3 * i + 1] - py, dz = verts[3 * i + 2] - pz;
    const double d2 = dx * dx + dy * dy + dz * dz;
    if (sqrt(d2 > kTiny ? d2 : kTiny) < kEpsVertex * scale) return 1;
  }
  D wsum_d = nconst<3>(0.0);
  for (int64_t f = 0; f < num_f; ++f) {
    const int64_t idx[3] = {faces[3 * f], faces[3 * f + 1], faces[3 * f + 2]};
    D dx[3], dy[3], dz[3], w[3];
    for (int k = 0; k < 3; ++k) {  // d(v - x)/dx = -I
      const double* v = verts + 3 * idx[k];
      dx[k] = dvar(v[0] - px, -1.0, 0.0, 0.0);
      dy[k] = dvar(v[1] - py, 0.0, -1.0, 0.0);
      dz[k] = dvar(v[2] - pz, 0.0, 0.0, -1.0);
    }
    const int status = face_corner_weights(dx, dy, dz, w);
    if (status == kOnFace) return 1;  // on the face: barycentric weights, handled in PyTorch
    if (status == kNoWeight) continue;  // in the face's plane, outside it: no weight
    for (int k = 0; k < 3; ++k) {
      wsum_d = wsum_d + w[k];
      acc(idx[k], w[k]);
    }
  }
  *wsum = wsum_d;
  return 0;
}

// Sums of the weights times the displacement, sum_i w_i (C' - C)_i, with their gradients.
struct DispSum {
  const double* disp;
  D s0, s1, s2;
  HD_MEMBER void operator()(int64_t i, const D& w) {
    const double* dv = disp + 3 * i;
    s0 = s0 + dv[0] * w;
    s1 = s1 + dv[1] * w;
    s2 = s2 + dv[2] * w;
  }
};

// One point: the cage map, its Jacobian and W. Returns 1 when the point must be recomputed in PyTorch.
HD int point_map_jacobian(const double* p, const double* verts, const double* disp, int64_t num_v,
                          const int64_t* faces, int64_t num_f, double scale, double* mapped,
                          double* jac, double* wsum) {
  DispSum acc{disp, nconst<3>(0.0), nconst<3>(0.0), nconst<3>(0.0)};
  D wsum_d;
  if (point_weights(p, verts, num_v, faces, num_f, scale, acc, &wsum_d)) return 1;
  const D safe = fabs(wsum_d.v) > kTiny ? wsum_d : nconst<3>(1.0);
  const D m[3] = {acc.s0 / safe, acc.s1 / safe, acc.s2 / safe};
  int bad = 0;
  for (int i = 0; i < 3; ++i) {
    mapped[i] = p[i] + m[i].v;
    jac[3 * i + 0] = (i == 0) + m[i].d[0];
    jac[3 * i + 1] = (i == 1) + m[i].d[1];
    jac[3 * i + 2] = (i == 2) + m[i].d[2];
    bad |= !finite(mapped[i]) | !finite(jac[3 * i]) | !finite(jac[3 * i + 1]) | !finite(jac[3 * i + 2]);
  }
  *wsum = wsum_d.v;
  return bad;
}

// The unnormalised weights and their gradients of one point, summed into its row of the output
// [4, V]: row 0 the weights w_i, rows 1..3 d w_i / dx, dy, dz.
struct WeightRows {
  double* row;
  int64_t num_v;
  HD_MEMBER void operator()(int64_t i, const D& w) {
    row[i] += w.v;
    row[num_v + i] += w.d[0];
    row[2 * num_v + i] += w.d[1];
    row[3 * num_v + i] += w.d[2];
  }
};

// One point: phi_i = w_i / W and its gradient into row [4, V] (row 0 phi, rows 1..3 d phi / dx, dy,
// dz) and W. Returns 1 when the point must be recomputed in PyTorch.
HD int point_basis(const double* p, const double* verts, int64_t num_v, const int64_t* faces,
                   int64_t num_f, double scale, double* row, double* wsum) {
  for (int64_t i = 0; i < 4 * num_v; ++i) row[i] = 0.0;
  WeightRows acc{row, num_v};
  D wsum_d;
  if (point_weights(p, verts, num_v, faces, num_f, scale, acc, &wsum_d)) return 1;
  const D safe = fabs(wsum_d.v) > kTiny ? wsum_d : nconst<3>(1.0);
  int bad = !finite(wsum_d.v);
  for (int64_t i = 0; i < num_v; ++i) {
    const D phi = dvar(row[i], row[num_v + i], row[2 * num_v + i], row[3 * num_v + i]) / safe;
    row[i] = phi.v;
    row[num_v + i] = phi.d[0];
    row[2 * num_v + i] = phi.d[1];
    row[3 * num_v + i] = phi.d[2];
    bad |= !finite(phi.v) | !finite(phi.d[0]) | !finite(phi.d[1]) | !finite(phi.d[2]);
  }
  *wsum = wsum_d.v;
  return bad;
}


// Forward, one point-face pair: the face's corner weights into wf[3] and its status.
HD void pair_weights(const double* points, const double* verts, const int64_t* faces, int64_t num_f,
                     int64_t pair, double* wf, uint8_t* status) {
  const int64_t p = pair / num_f, f = pair % num_f;
  double dx[3], dy[3], dz[3], w[3] = {0.0, 0.0, 0.0};
  vertex_diffs(points + 3 * p, verts, faces + 3 * f, dx, dy, dz);
  const int st = face_corner_weights(dx, dy, dz, w);
  for (int k = 0; k < 3; ++k) wf[3 * pair + k] = st == kRegular ? w[k] : 0.0;
  status[pair] = (uint8_t)st;
}

// Forward, one point: the row phi [V] from the pairs' weights (in face order), the vertex and face
// snapping, W (raw and as returned: 1 on the surface) and the row's mode: -1 regular, -2 on a
// vertex, f >= 0 on face f (barycentric).
HD void point_phi(const double* points, const double* verts, int64_t num_v, const int64_t* faces,
                  int64_t num_f, int64_t p, const double* wf, const uint8_t* status, double* phi,
                  double* wsum, double* wraw, int32_t* mode) {
  const double* x = points + 3 * p;
  double lo[3] = {verts[0], verts[1], verts[2]}, hi[3] = {verts[0], verts[1], verts[2]};
  for (int64_t i = 1; i < num_v; ++i) {
    for (int c = 0; c < 3; ++c) {
      const double v = verts[3 * i + c];
      lo[c] = v < lo[c] ? v : lo[c];
      hi[c] = v > hi[c] ? v : hi[c];
    }
  }
  const double ex = hi[0] - lo[0], ey = hi[1] - lo[1], ez = hi[2] - lo[2];
  double scale = sqrt(ex * ex + ey * ey + ez * ez);
  scale = scale > kTiny ? scale : kTiny;
  double* row = phi + num_v * p;
  for (int64_t i = 0; i < num_v; ++i) row[i] = 0.0;
  int64_t on_vertex = 0;
  for (int64_t i = 0; i < num_v; ++i) {
    const double dx = verts[3 * i] - x[0], dy = verts[3 * i + 1] - x[1], dz = verts[3 * i + 2] - x[2];
    const double d2 = dx * dx + dy * dy + dz * dz;
    if (sqrt(d2 >= kTiny ? d2 : kTiny) < kEpsVertex * scale) {
      row[i] = 1.0;
      ++on_vertex;
    }
  }
  int32_t m = -1;
  if (on_vertex > 0) {
    for (int64_t i = 0; i < num_v; ++i) row[i] /= (double)on_vertex;
    m = -2;
  } else {
    int64_t first = -1;
    for (int64_t f = 0; f < num_f && first < 0; ++f)
      if (status[num_f * p + f] == kOnFace) first = f;
    if (first >= 0) {
      double dx[3], dy[3], dz[3], b[3];
      vertex_diffs(x, verts, faces + 3 * first, dx, dy, dz);
      face_barycentric(dx, dy, dz, b);
      for (int k = 0; k < 3; ++k) row[faces[3 * first + k]] = b[k];
      m = (int32_t)first;
    } else {
      for (int64_t f = 0; f < num_f; ++f) {
        const double* w = wf + 3 * (num_f * p + f);
        for (int k = 0; k < 3; ++k) row[faces[3 * f + k]] += w[k];
      }
    }
  }
  double total = 0.0;
  for (int64_t i = 0; i < num_v; ++i) total += row[i];
  const double safe = fabs(total) > kTiny ? total : 1.0;
  for (int64_t i = 0; i < num_v; ++i) row[i] /= safe;
  wraw[p] = total;
  wsum[p] = m == -1 ? total : 1.0;
  mode[p] = m;
}

// Backward, one point-face pair: the face's nine vertex-coordinate gradients of <grad_phi[p], phi[p]>
// into gpair[9] (corner k, coordinate c at 3k + c).
HD void pair_weights_vjp(const double* points, const double* verts, int64_t num_v,
                         const int64_t* faces, int64_t num_f, int64_t pair, const double* phi,
                         const double* wraw, const int32_t* mode, const double* grad_phi,
                         double* gpair) {
  const int64_t p = pair / num_f, f = pair % num_f;
  double* out = gpair + 9 * pair;
  for (int i = 0; i < 9; ++i) out[i] = 0.0;
  const int32_t m = mode[p];
  if (m == -2 || (m >= 0 && m != f)) return;
  const int64_t* idx = faces + 3 * f;
  const double* g = grad_phi + num_v * p;
  const double* row = phi + num_v * p;
  // phi = w / W (W the raw sum where |W| > tiny, else 1): dL/dw_j = (g_j - <g, phi>) / W.
  const bool normalised = fabs(wraw[p]) > kTiny;
  double dot = 0.0;
  if (normalised)
    for (int64_t i = 0; i < num_v; ++i) dot += g[i] * row[i];
  const double inv = normalised ? 1.0 / wraw[p] : 1.0;
  double gw[3];
  for (int k = 0; k < 3; ++k) gw[k] = (g[idx[k]] - dot) * inv;
  DN<9> dx[3], dy[3], dz[3], w[3];
  vertex_diffs(points + 3 * p, verts, idx, dx, dy, dz);
  if (m >= 0) {
    face_barycentric(dx, dy, dz, w);
  } else if (face_corner_weights(dx, dy, dz, w) != kRegular) {
    return;
  }
  for (int k = 0; k < 3; ++k)
    for (int i = 0; i < 9; ++i) out[i] += gw[k] * w[k].d[i];
}

// ---- cage learning: the patch terms (normal and point-to-surface) of one deformed point ----

constexpr double kDblTiny = 2.2250738585072014e-308;  // torch.finfo(float64).tiny
constexpr double kDblEps = 2.220446049250313e-16;     // torch.finfo(float64).eps

HD void cross3(const double* a, const double* b, double* c) {
  c[0] = a[1] * b[2] - a[2] * b[1];
  c[1] = a[2] * b[0] - a[0] * b[2];
  c[2] = a[0] * b[1] - a[1] * b[0];
}
HD double norm3v(const double* a) { return sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]); }

// Unit eigenvector of the smallest eigenvalue of the symmetric matrix (a00, a11, a22, a01, a02,
// a12): smallest_eigenvector_closed_form of cagegs_ns/cage/losses.py, branch for branch.
HD void smallest_eigenvector3(const double* m, double* out) {
  const double a00 = m[0], a11 = m[1], a22 = m[2], a01 = m[3], a02 = m[4], a12 = m[5];
  const double q = (a00 + a11 + a22) / 3.0;
  const double b00 = a00 - q, b11 = a11 - q, b22 = a22 - q;
  const double off = a01 * a01 + a02 * a02 + a12 * a12;
  double pp = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off) / 6.0;
  const double p = sqrt(pp > 0.0 ? pp : 0.0);
  const double p_safe = p > kDblTiny ? p : kDblTiny;
  const double det_b = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) +
                       a02 * (a01 * a12 - b11 * a02);
  double r = det_b / (2.0 * pow(p_safe, 3.0));
  r = r < -1.0 ? -1.0 : (r > 1.0 ? 1.0 : r);
  const double phi = acos(r) / 3.0;
  const double lam = q + 2.0 * p * cos(phi + 2.0 * kPi / 3.0);
  const double rows[3][3] = {{a00 - lam, a01, a02}, {a01, a11 - lam, a12}, {a02, a12, a22 - lam}};
  double crosses[3][3];
  cross3(rows[0], rows[1], crosses[0]);
  cross3(rows[0], rows[2], crosses[1]);
  cross3(rows[1], rows[2], crosses[2]);
  int best = 0;
  double cn[3];
  for (int i = 0; i < 3; ++i) cn[i] = norm3v(crosses[i]);
  for (int i = 1; i < 3; ++i)
    if (cn[i] > cn[best]) best = i;
  double vec[3] = {crosses[best][0], crosses[best][1], crosses[best][2]};
  double vec_norm = cn[best];
  double rn[3];
  for (int i = 0; i < 3; ++i) rn[i] = norm3v(rows[i]);
  int bi = 0;
  for (int i = 1; i < 3; ++i)
    if (rn[i] > rn[bi]) bi = i;
  const double* big = rows[bi];
  const double big_norm = rn[bi];
  int ai = 0;
  for (int i = 1; i < 3; ++i)
    if (fabs(big[i]) < fabs(big[ai])) ai = i;
  double axis[3] = {0.0, 0.0, 0.0};
  axis[ai] = 1.0;
  double ortho[3];
  cross3(big, axis, ortho);
  double scale = p * p;
  scale = scale > kDblTiny ? scale : kDblTiny;
  if (!(vec_norm > 1e3 * kDblEps * scale)) {
    for (int i = 0; i < 3; ++i) vec[i] = ortho[i];
    vec_norm = norm3v(ortho);
  }
  const bool ok = (vec_norm > kDblTiny) && (big_norm > kDblEps * (fabs(q) + p) + kDblTiny);
  const double div = vec_norm > kDblTiny ? vec_norm : kDblTiny;
  for (int i = 0; i < 3; ++i) out[i] = ok ? vec[i] / div : (i == 0 ? 1.0 : 0.0);
}

// n / clamp(|n|, 1e-300) for a dual 3-vector (the norm's gradient is 0 where n = 0).
template <int N>
HD void normalise3(DN<N>* n) {
  const double s = n[0].v * n[0].v + n[1].v * n[1].v + n[2].v * n[2].v;
  const double r = sqrt(s);
  DN<N> len;
  if (r >= 1e-300) {
    len.v = r;
    for (int i = 0; i < N; ++i) len.d[i] = (n[0].v * n[0].d[i] + n[1].v * n[1].d[i] + n[2].v * n[2].d[i]) / r;
  } else {
    len = nconst<N>(1e-300);
  }
  for (int c = 0; c < 3; ++c) n[c] = n[c] / len;
}

// One point p: its patch's deformed positions y_j = deformed[idx[p, j]] (j < k) and x = deformed[p].
// Writes normal_p = 1 - |cos(n_def, normals[p])|, p2f_p = (|o_p| - d)^2 + bend * relu(d - |o_p|)^2
// with d = |(x - centre) . n0| (o_p = offsets[p]), and their gradients tangents[p, slot, c, term]
// (slots 0..k-1 the neighbours, slot k the point; term 0 normal, 1 point-to-surface).
HD void point_patch_terms(const double* deformed, const int64_t* idx, int64_t k, const double* normals,
                          const double* offsets, double bend, int64_t p, double* normal_out,
                          double* p2f_out, double* tangents) {
  const int64_t* nb = idx + k * p;
  double c[3] = {0.0, 0.0, 0.0};
  for (int64_t j = 0; j < k; ++j)
    for (int a = 0; a < 3; ++a) c[a] += deformed[3 * nb[j] + a];
  for (int a = 0; a < 3; ++a) c[a] /= (double)k;
  // covariance, upper triangle: C00, C11, C22, C01, C02, C12
  double C[6] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0};
  for (int64_t j = 0; j < k; ++j) {
    const double z0 = deformed[3 * nb[j]] - c[0], z1 = deformed[3 * nb[j] + 1] - c[1],
                 z2 = deformed[3 * nb[j] + 2] - c[2];
    C[0] += z0 * z0;
    C[1] += z1 * z1;
    C[2] += z2 * z2;
    C[3] += z0 * z1;
    C[4] += z0 * z2;
    C[5] += z1 * z2;
  }
  for (int e = 0; e < 6; ++e) C[e] /= (double)k;
  double n0[3];
  smallest_eigenvector3(C, n0);

  // Normal term: two inverse-iteration steps n <- adj(reg) n / |.| from n0, reg = C + (1e-9 tr C
  // + 1e-30) I, forward-differentiated with respect to the six entries of C.
  DN<6> m[6];
  for (int e = 0; e < 6; ++e) {
    m[e] = nconst<6>(C[e]);
    m[e].d[e] = 1.0;
  }
  const DN<6> shift = 1e-9 * (m[0] + m[1] + m[2]);
  const DN<6> r00 = m[0] + shift + nconst<6>(1e-30), r11 = m[1] + shift + nconst<6>(1e-30),
              r22 = m[2] + shift + nconst<6>(1e-30);
  const DN<6> r01 = m[3], r02 = m[4], r12 = m[5];
  const DN<6> c00 = r11 * r22 - r12 * r12, c01 = r02 * r12 - r01 * r22, c02 = r01 * r12 - r02 * r11;
  const DN<6> c11 = r00 * r22 - r02 * r02, c12 = r01 * r02 - r00 * r12, c22 = r00 * r11 - r01 * r01;
  DN<6> n[3] = {nconst<6>(n0[0]), nconst<6>(n0[1]), nconst<6>(n0[2])};
  for (int it = 0; it < 2; ++it) {
    const DN<6> v0 = c00 * n[0] + c01 * n[1] + c02 * n[2];
    const DN<6> v1 = c01 * n[0] + c11 * n[1] + c12 * n[2];
    const DN<6> v2 = c02 * n[0] + c12 * n[1] + c22 * n[2];
    n[0] = v0;
    n[1] = v1;
    n[2] = v2;
    normalise3<6>(n);
  }
  const double* s = normals + 3 * p;
  const DN<6> cs = s[0] * n[0] + s[1] * n[1] + s[2] * n[2];
  const double sgn = (cs.v > 0.0) - (cs.v < 0.0);
  *normal_out = 1.0 - fabs(cs.v);
  // G: d normal / d C (upper entries), S = G + G^T: d normal / d z_j = S z_j / k
  double S[3][3];
  S[0][0] = -2.0 * sgn * cs.d[0];
  S[1][1] = -2.0 * sgn * cs.d[1];
  S[2][2] = -2.0 * sgn * cs.d[2];
  S[0][1] = S[1][0] = -sgn * cs.d[3];
  S[0][2] = S[2][0] = -sgn * cs.d[4];
  S[1][2] = S[2][1] = -sgn * cs.d[5];

  // Point-to-surface term, n0 held fixed.
  const double* x = deformed + 3 * p;
  const double e = (x[0] - c[0]) * n0[0] + (x[1] - c[1]) * n0[1] + (x[2] - c[2]) * n0[2];
  const double d = fabs(e);
  const double d_src = fabs(offsets[p]);
  const double over = d - d_src;
  *p2f_out = (d_src - d) * (d_src - d) + bend * (over > 0.0 ? over * over : 0.0);
  const double dd = -2.0 * (d_src - d) + 2.0 * bend * (over > 0.0 ? over : 0.0);
  const double se = (e > 0.0) - (e < 0.0);
  const double gx[3] = {dd * se * n0[0], dd * se * n0[1], dd * se * n0[2]};

  // Neighbours: normal through z_j = y_j - centre (and the centre), p2f through the centre.
  double gz[64][3];
  double gz_sum[3] = {0.0, 0.0, 0.0};
  double* t = tangents + 6 * (k + 1) * p;
  for (int64_t j0 = 0; j0 < k; j0 += 64) {
    const int64_t j1 = j0 + 64 < k ? j0 + 64 : k;
    for (int64_t j = j0; j < j1; ++j) {
      const double z[3] = {deformed[3 * nb[j]] - c[0], deformed[3 * nb[j] + 1] - c[1],
                           deformed[3 * nb[j] + 2] - c[2]};
      for (int a = 0; a < 3; ++a) {
        gz[j - j0][a] = (S[a][0] * z[0] + S[a][1] * z[1] + S[a][2] * z[2]) / (double)k;
        gz_sum[a] += gz[j - j0][a];
      }
    }
    for (int64_t j = j0; j < j1; ++j)
      for (int a = 0; a < 3; ++a) t[6 * j + 2 * a] = gz[j - j0][a];
  }
  for (int64_t j = 0; j < k; ++j)
    for (int a = 0; a < 3; ++a) {
      t[6 * j + 2 * a] -= gz_sum[a] / (double)k;
      t[6 * j + 2 * a + 1] = -gx[a] / (double)k;
    }
  for (int a = 0; a < 3; ++a) {
    t[6 * k + 2 * a] = 0.0;
    t[6 * k + 2 * a + 1] = gx[a];
  }
}

}  // namespace

#ifdef __CUDACC__

__global__ void mvc_jacobian_kernel(const double* __restrict__ points, int64_t num_p,
                                    const double* __restrict__ verts, const double* __restrict__ disp,
                                    int64_t num_v, const int64_t* __restrict__ faces, int64_t num_f,
                                    double scale, double* __restrict__ mapped, double* __restrict__ jac,
                                    double* __restrict__ wsum, uint8_t* __restrict__ flag) {
  const int64_t i = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= num_p) return;
  flag[i] = (uint8_t)point_map_jacobian(points + 3 * i, verts, disp, num_v, faces, num_f, scale,
                                        mapped + 3 * i, jac + 9 * i, wsum + i);
}

extern "C" int cagegs_mvc_jacobian_cuda(const double* points, int64_t num_p, const double* verts,
                                        const double* disp, int64_t num_v, const int64_t* faces,
                                        int64_t num_f, double scale, double* mapped, double* jac,
                                        double* wsum, uint8_t* flag, void* stream, int device) {
  if (num_p <= 0) return 0;
  // This library's CUDA runtime keeps its own current device: make it the tensors' one.
  const cudaError_t set = cudaSetDevice(device);
  if (set != cudaSuccess) return (int)set;
  const int threads = 128;
  const int64_t blocks = (num_p + threads - 1) / threads;
  mvc_jacobian_kernel<<<(unsigned)blocks, threads, 0, (cudaStream_t)stream>>>(
      points, num_p, verts, disp, num_v, faces, num_f, scale, mapped, jac, wsum, flag);
  return (int)cudaGetLastError();
}

__global__ void mvc_basis_kernel(const double* __restrict__ points, int64_t num_p,
                                 const double* __restrict__ verts, int64_t num_v,
                                 const int64_t* __restrict__ faces, int64_t num_f, double scale,
                                 double* __restrict__ basis, double* __restrict__ wsum,
                                 uint8_t* __restrict__ flag) {
  const int64_t i = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= num_p) return;
  flag[i] = (uint8_t)point_basis(points + 3 * i, verts, num_v, faces, num_f, scale,
                                 basis + 4 * num_v * i, wsum + i);
}

extern "C" int cagegs_mvc_basis_cuda(const double* points, int64_t num_p, const double* verts,
                                     int64_t num_v, const int64_t* faces, int64_t num_f, double scale,
                                     double* basis, double* wsum, uint8_t* flag, void* stream,
                                     int device) {
  if (num_p <= 0) return 0;
  const cudaError_t set = cudaSetDevice(device);
  if (set != cudaSuccess) return (int)set;
  const int threads = 128;
  const int64_t blocks = (num_p + threads - 1) / threads;
  mvc_basis_kernel<<<(unsigned)blocks, threads, 0, (cudaStream_t)stream>>>(
      points, num_p, verts, num_v, faces, num_f, scale, basis, wsum, flag);
  return (int)cudaGetLastError();
}

__global__ void mvc_pairs_kernel(const double* __restrict__ points, int64_t num_pairs,
                                 const double* __restrict__ verts, const int64_t* __restrict__ faces,
                                 int64_t num_f, double* __restrict__ wf, uint8_t* __restrict__ status) {
  const int64_t pair = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (pair >= num_pairs) return;
  pair_weights(points, verts, faces, num_f, pair, wf, status);
}

__global__ void mvc_phi_kernel(const double* __restrict__ points, int64_t num_p,
                               const double* __restrict__ verts, int64_t num_v,
                               const int64_t* __restrict__ faces, int64_t num_f,
                               const double* __restrict__ wf, const uint8_t* __restrict__ status,
                               double* __restrict__ phi, double* __restrict__ wsum,
                               double* __restrict__ wraw, int32_t* __restrict__ mode) {
  const int64_t p = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (p >= num_p) return;
  point_phi(points, verts, num_v, faces, num_f, p, wf, status, phi, wsum, wraw, mode);
}

__global__ void mvc_pairs_vjp_kernel(const double* __restrict__ points, int64_t num_pairs,
                                     const double* __restrict__ verts, int64_t num_v,
                                     const int64_t* __restrict__ faces, int64_t num_f,
                                     const double* __restrict__ phi, const double* __restrict__ wraw,
                                     const int32_t* __restrict__ mode,
                                     const double* __restrict__ grad_phi, double* __restrict__ gpair) {
  const int64_t pair = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (pair >= num_pairs) return;
  pair_weights_vjp(points, verts, num_v, faces, num_f, pair, phi, wraw, mode, grad_phi, gpair);
}

extern "C" int cagegs_mvc_phi_cuda(const double* points, int64_t num_p, const double* verts,
                                   int64_t num_v, const int64_t* faces, int64_t num_f, double* wf,
                                   uint8_t* status, double* phi, double* wsum, double* wraw,
                                   int32_t* mode, void* stream, int device) {
  if (num_p <= 0) return 0;
  const cudaError_t set = cudaSetDevice(device);
  if (set != cudaSuccess) return (int)set;
  const int threads = 128;
  const int64_t pairs = num_p * num_f;
  mvc_pairs_kernel<<<(unsigned)((pairs + threads - 1) / threads), threads, 0, (cudaStream_t)stream>>>(
      points, pairs, verts, faces, num_f, wf, status);
  mvc_phi_kernel<<<(unsigned)((num_p + threads - 1) / threads), threads, 0, (cudaStream_t)stream>>>(
      points, num_p, verts, num_v, faces, num_f, wf, status, phi, wsum, wraw, mode);
  return (int)cudaGetLastError();
}

extern "C" int cagegs_mvc_phi_vjp_cuda(const double* points, int64_t num_p, const double* verts,
                                       int64_t num_v, const int64_t* faces, int64_t num_f,
                                       const double* phi, const double* wraw, const int32_t* mode,
                                       const double* grad_phi, double* gpair, void* stream,
                                       int device) {
  if (num_p <= 0) return 0;
  const cudaError_t set = cudaSetDevice(device);
  if (set != cudaSuccess) return (int)set;
  const int threads = 128;
  const int64_t pairs = num_p * num_f;
  mvc_pairs_vjp_kernel<<<(unsigned)((pairs + threads - 1) / threads), threads, 0,
                         (cudaStream_t)stream>>>(points, pairs, verts, num_v, faces, num_f, phi, wraw,
                                                 mode, grad_phi, gpair);
  return (int)cudaGetLastError();
}

__global__ void patch_terms_kernel(const double* __restrict__ deformed, int64_t num_p,
                                   const int64_t* __restrict__ idx, int64_t k,
                                   const double* __restrict__ normals, const double* __restrict__ offsets,
                                   double bend, double* __restrict__ normal_out,
                                   double* __restrict__ p2f_out, double* __restrict__ tangents) {
  const int64_t p = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (p >= num_p) return;
  point_patch_terms(deformed, idx, k, normals, offsets, bend, p, normal_out + p, p2f_out + p, tangents);
}

extern "C" int cagegs_patch_terms_cuda(const double* deformed, int64_t num_p, const int64_t* idx,
                                       int64_t k, const double* normals, const double* offsets,
                                       double bend, double* normal_out, double* p2f_out,
                                       double* tangents, void* stream, int device) {
  if (num_p <= 0) return 0;
  const cudaError_t set = cudaSetDevice(device);
  if (set != cudaSuccess) return (int)set;
  const int threads = 64;
  patch_terms_kernel<<<(unsigned)((num_p + threads - 1) / threads), threads, 0, (cudaStream_t)stream>>>(
      deformed, num_p, idx, k, normals, offsets, bend, normal_out, p2f_out, tangents);
  return (int)cudaGetLastError();
}

#else

#include <thread>
#include <vector>

namespace {

// Runs fn(begin, end) over [0, num_p) on up to num_threads threads (at least 64 points each).
template <class Fn>
int parallel_points(int64_t num_p, int num_threads, const Fn& run) {
  int64_t workers = num_threads > 1 ? num_threads : 1;
  if (workers > num_p / 64) workers = num_p / 64 > 1 ? num_p / 64 : 1;
  if (workers == 1) {
    run(0, num_p);
    return 0;
  }
  std::vector<std::thread> pool;
  const int64_t step = (num_p + workers - 1) / workers;
  try {
    for (int64_t w = 1; w < workers; ++w) {
      const int64_t begin = w * step, end = begin + step < num_p ? begin + step : num_p;
      if (begin < end) pool.emplace_back(run, begin, end);
    }
  } catch (...) {
    for (auto& t : pool) t.join();
    return 1;  // could not start threads
  }
  run(0, step < num_p ? step : num_p);
  for (auto& t : pool) t.join();
  return 0;
}

}  // namespace

extern "C" int cagegs_mvc_jacobian_cpu(const double* points, int64_t num_p, const double* verts,
                                       const double* disp, int64_t num_v, const int64_t* faces,
                                       int64_t num_f, double scale, double* mapped, double* jac,
                                       double* wsum, uint8_t* flag, int num_threads) {
  return parallel_points(num_p, num_threads, [=](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      flag[i] = (uint8_t)point_map_jacobian(points + 3 * i, verts, disp, num_v, faces, num_f, scale,
                                            mapped + 3 * i, jac + 9 * i, wsum + i);
    }
  });
}

extern "C" int cagegs_mvc_basis_cpu(const double* points, int64_t num_p, const double* verts,
                                    int64_t num_v, const int64_t* faces, int64_t num_f, double scale,
                                    double* basis, double* wsum, uint8_t* flag, int num_threads) {
  return parallel_points(num_p, num_threads, [=](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      flag[i] = (uint8_t)point_basis(points + 3 * i, verts, num_v, faces, num_f, scale,
                                     basis + 4 * num_v * i, wsum + i);
    }
  });
}

extern "C" int cagegs_mvc_phi_cpu(const double* points, int64_t num_p, const double* verts,
                                  int64_t num_v, const int64_t* faces, int64_t num_f, double* wf,
                                  uint8_t* status, double* phi, double* wsum, double* wraw,
                                  int32_t* mode, int num_threads) {
  return parallel_points(num_p, num_threads, [=](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      for (int64_t f = 0; f < num_f; ++f) pair_weights(points, verts, faces, num_f, num_f * i + f, wf, status);
      point_phi(points, verts, num_v, faces, num_f, i, wf, status, phi, wsum, wraw, mode);
    }
  });
}

extern "C" int cagegs_mvc_phi_vjp_cpu(const double* points, int64_t num_p, const double* verts,
                                      int64_t num_v, const int64_t* faces, int64_t num_f,
                                      const double* phi, const double* wraw, const int32_t* mode,
                                      const double* grad_phi, double* gpair, int num_threads) {
  return parallel_points(num_p, num_threads, [=](int64_t begin, int64_t end) {
    for (int64_t pair = begin * num_f; pair < end * num_f; ++pair)
      pair_weights_vjp(points, verts, num_v, faces, num_f, pair, phi, wraw, mode, grad_phi, gpair);
  });
}

extern "C" int cagegs_patch_terms_cpu(const double* deformed, int64_t num_p, const int64_t* idx,
                                      int64_t k, const double* normals, const double* offsets,
                                      double bend, double* normal_out, double* p2f_out,
                                      double* tangents, int num_threads) {
  return parallel_points(num_p, num_threads, [=](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p)
      point_patch_terms(deformed, idx, k, normals, offsets, bend, p, normal_out + p, p2f_out + p, tangents);
  });
}

#endif
