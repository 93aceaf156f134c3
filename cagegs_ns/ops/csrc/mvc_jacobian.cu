// Fused mean value coordinates + exact Jacobian of the cage map (float64), one point per thread.
//
// Computes, for every point x, the cage map mu'(x) = x + phi(x) . (C' - C), its Jacobian
// J = d mu' / dx and the unnormalised weight sum W, in one pass over the cage faces. The
// derivative is forward-mode: every intermediate quantity carries its gradient with respect to
// the three coordinates of x (a dual number with three tangents), so nothing per point-face pair
// is ever written to memory. The formula, its guards and its constants are exactly those of
// cagegs_ns/ops/mvc.py (Ju, Schaefer, Warren 2005, with the atan2 arc form and q = 1 + cos).
//
// Points the MVC formula cannot differentiate (on a cage vertex, on a face, or with any
// non-finite result) are flagged and left to the PyTorch path, which owns the surface fix-up.
//
// The same file builds as C++ (threads over points; `c++ -x c++`) and as CUDA (`nvcc`). The
// entry points are plain C so Python loads them with ctypes; every array is contiguous:
//   points [P,3] f64, verts [V,3] f64, disp [V,3] f64, faces [F,3] i64,
//   mapped [P,3] f64, jac [P,3,3] f64 (row-major, J[i][j] = d mu'_i / d x_j), wsum [P] f64,
//   flag [P] u8 (1: recompute this point in PyTorch).

#include <math.h>
#include <stdint.h>

#ifdef __CUDACC__
#include <cuda_runtime.h>
#define HD __host__ __device__ __forceinline__
#else
#define HD static inline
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

// One point: returns 1 when the point must be recomputed in PyTorch.
HD int point_map_jacobian(const double* p, const double* verts, const double* disp, int64_t num_v,
                          const int64_t* faces, int64_t num_f, double scale, double* mapped,
                          double* jac, double* wsum) {
  const double px = p[0], py = p[1], pz = p[2];
  // On a vertex: one-hot weights, no derivative here.
  for (int64_t i = 0; i < num_v; ++i) {
    const double dx = verts[3 * i] - px, dy = verts[3 * i + 1] - py, dz = verts[3 * i + 2] - pz;
    const double d2 = dx * dx + dy * dy + dz * dz;
    if (sqrt(d2 > kTiny ? d2 : kTiny) < kEpsVertex * scale) return 1;
  }
  D wsum_d = dconst(0.0), s0 = dconst(0.0), s1 = dconst(0.0), s2 = dconst(0.0);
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
      const double* dv = disp + 3 * idx[k];
      wsum_d = wsum_d + w;
      s0 = s0 + dv[0] * w;
      s1 = s1 + dv[1] * w;
      s2 = s2 + dv[2] * w;
    }
  }
  const D safe = fabs(wsum_d.v) > kTiny ? wsum_d : dconst(1.0);
  const D m[3] = {s0 / safe, s1 / safe, s2 / safe};
  const double pc[3] = {px, py, pz};
  int bad = 0;
  for (int i = 0; i < 3; ++i) {
    mapped[i] = pc[i] + m[i].v;
    jac[3 * i + 0] = (i == 0) + m[i].a;
    jac[3 * i + 1] = (i == 1) + m[i].b;
    jac[3 * i + 2] = (i == 2) + m[i].c;
    bad |= !finite(mapped[i]) | !finite(jac[3 * i]) | !finite(jac[3 * i + 1]) | !finite(jac[3 * i + 2]);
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

#else

#include <thread>
#include <vector>

extern "C" int cagegs_mvc_jacobian_cpu(const double* points, int64_t num_p, const double* verts,
                                       const double* disp, int64_t num_v, const int64_t* faces,
                                       int64_t num_f, double scale, double* mapped, double* jac,
                                       double* wsum, uint8_t* flag, int num_threads) {
  auto run = [=](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      flag[i] = (uint8_t)point_map_jacobian(points + 3 * i, verts, disp, num_v, faces, num_f, scale,
                                            mapped + 3 * i, jac + 9 * i, wsum + i);
    }
  };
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

#endif
