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

struct D {
  double v, a, b, c;  // value and d/dx, d/dy, d/dz
};

HD D dconst(double v) { return D{v, 0.0, 0.0, 0.0}; }
HD D operator+(D p, D q) { return D{p.v + q.v, p.a + q.a, p.b + q.b, p.c + q.c}; }
HD D operator-(D p, D q) { return D{p.v - q.v, p.a - q.a, p.b - q.b, p.c - q.c}; }
HD D operator-(double s, D q) { return D{s - q.v, -q.a, -q.b, -q.c}; }
HD D operator-(D p, double s) { return D{p.v - s, p.a, p.b, p.c}; }
HD D operator*(double s, D q) { return D{s * q.v, s * q.a, s * q.b, s * q.c}; }
HD D operator*(D p, D q) {
  return D{p.v * q.v, p.a * q.v + p.v * q.a, p.b * q.v + p.v * q.b, p.c * q.v + p.v * q.c};
}
HD D operator/(D p, D q) {
  const double inv = 1.0 / q.v;
  const double r = p.v * inv;
  return D{r, (p.a - r * q.a) * inv, (p.b - r * q.b) * inv, (p.c - r * q.c) * inv};
}
// sqrt(clamp(x, min=1e-300)), with the clamp's zero gradient below the bound.
HD D dsqrt_clamped(D x) {
  if (!(x.v >= kTiny)) return dconst(sqrt(kTiny));
  const double r = sqrt(x.v);
  const double k = 0.5 / r;
  return D{r, k * x.a, k * x.b, k * x.c};
}
HD D dnorm3(D x, D y, D z) { return dsqrt_clamped(x * x + y * y + z * z); }
HD D dsin(D x) {
  const double cs = cos(x.v);
  return D{sin(x.v), cs * x.a, cs * x.b, cs * x.c};
}
HD D datan2(D y, D x) {
  const double r2 = x.v * x.v + y.v * y.v;
  const double k = r2 > 0.0 ? 1.0 / r2 : 0.0;
  return D{atan2(y.v, x.v), (x.v * y.a - y.v * x.a) * k, (x.v * y.b - y.v * x.b) * k,
           (x.v * y.c - y.v * x.c) * k};
}

struct Corner {
  D ux, uy, uz, dist;
};

// Unit direction from the point to a cage vertex and the distance; d(v - x)/dx = -I.
HD Corner corner(const double* verts, int64_t i, double px, double py, double pz) {
  const D dx{verts[3 * i + 0] - px, -1.0, 0.0, 0.0};
  const D dy{verts[3 * i + 1] - py, 0.0, -1.0, 0.0};
  const D dz{verts[3 * i + 2] - pz, 0.0, 0.0, -1.0};
  const D dist = dnorm3(dx, dy, dz);
  return Corner{dx / dist, dy / dist, dz / dist, dist};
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
  D wsum_d = dconst(0.0);
  for (int64_t f = 0; f < num_f; ++f) {
    const int64_t idx[3] = {faces[3 * f], faces[3 * f + 1], faces[3 * f + 2]};
    Corner u[3];
    for (int k = 0; k < 3; ++k) u[k] = corner(verts, idx[k], px, py, pz);
    D theta[3], sin_t[3];
    for (int k = 0; k < 3; ++k) {
      const Corner& a = u[(k + 1) % 3];
      const Corner& b = u[(k + 2) % 3];
      const D dn = dnorm3(a.ux - b.ux, a.uy - b.uy, a.uz - b.uz);
      const D sm = dnorm3(a.ux + b.ux, a.uy + b.uy, a.uz + b.uz);
      theta[k] = 2.0 * datan2(dn, sm);
    }
    const D h = 0.5 * (theta[0] + theta[1] + theta[2]);
    if (kPi - h.v < kEpsFace) return 1;  // on the face: barycentric weights, handled in PyTorch
    for (int k = 0; k < 3; ++k) sin_t[k] = dsin(theta[k]);
    const double det = u[0].ux.v * (u[1].uy.v * u[2].uz.v - u[1].uz.v * u[2].uy.v) -
                       u[0].uy.v * (u[1].ux.v * u[2].uz.v - u[1].uz.v * u[2].ux.v) +
                       u[0].uz.v * (u[1].ux.v * u[2].uy.v - u[1].uy.v * u[2].ux.v);
    const double sign = (det > 0.0) - (det < 0.0);
    const D sin_h = dsin(h);
    D q[3], s[3];
    bool degenerate = false;
    for (int k = 0; k < 3; ++k) {
      const D den = sin_t[(k + 1) % 3] * sin_t[(k + 2) % 3];
      if (fabs(den.v) < kEpsDegenerate) degenerate = true;
      q[k] = 2.0 * (sin_h * dsin(h - theta[k])) / den;
    }
    if (degenerate) continue;  // the point lies in the face's plane, outside it: no weight
    for (int k = 0; k < 3; ++k) {
      const D prod = (2.0 - q[k]) * q[k];
      if (!(prod.v > 0.0)) { degenerate = true; break; }
      s[k] = sign * dsqrt_clamped(prod);
      if (fabs(s[k].v) <= kEpsDegenerate) { degenerate = true; break; }
    }
    if (degenerate) continue;
    for (int k = 0; k < 3; ++k) {
      const int kp = (k + 1) % 3, km = (k + 2) % 3;
      const D c_p = q[kp] - 1.0, c_m = q[km] - 1.0;
      const D num = theta[k] - c_p * theta[km] - c_m * theta[kp];
      const D w = num / (u[k].dist * sin_t[kp] * s[km]);
      wsum_d = wsum_d + w;
      acc(idx[k], w);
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
  DispSum acc{disp, dconst(0.0), dconst(0.0), dconst(0.0)};
  D wsum_d;
  if (point_weights(p, verts, num_v, faces, num_f, scale, acc, &wsum_d)) return 1;
  const D safe = fabs(wsum_d.v) > kTiny ? wsum_d : dconst(1.0);
  const D m[3] = {acc.s0 / safe, acc.s1 / safe, acc.s2 / safe};
  int bad = 0;
  for (int i = 0; i < 3; ++i) {
    mapped[i] = p[i] + m[i].v;
    jac[3 * i + 0] = (i == 0) + m[i].a;
    jac[3 * i + 1] = (i == 1) + m[i].b;
    jac[3 * i + 2] = (i == 2) + m[i].c;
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
    row[num_v + i] += w.a;
    row[2 * num_v + i] += w.b;
    row[3 * num_v + i] += w.c;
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
  const D safe = fabs(wsum_d.v) > kTiny ? wsum_d : dconst(1.0);
  int bad = !finite(wsum_d.v);
  for (int64_t i = 0; i < num_v; ++i) {
    const D phi = D{row[i], row[num_v + i], row[2 * num_v + i], row[3 * num_v + i]} / safe;
    row[i] = phi.v;
    row[num_v + i] = phi.a;
    row[2 * num_v + i] = phi.b;
    row[3 * num_v + i] = phi.c;
    bad |= !finite(phi.v) | !finite(phi.a) | !finite(phi.b) | !finite(phi.c);
  }
  *wsum = wsum_d.v;
  return bad;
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

#endif
