// Fused CPU kernels of stages/common/radiance/field.py: the VM (vector-matrix) factor lookup, and the shader's
// input encoding.
//
// The lookup:
// One pass per point computes, for each plane pair m and rank r, the bilinear plane value times the linear line
// value, exactly as two grid_sample calls (align_corners=True, zero padding) and a product would, without the
// [3, R, N] intermediates. The backward pass scatters into per-thread gradient buffers (no atomics) and, when
// asked, returns the gradient with respect to the point coordinates (the poses learn through it).
//
// Layouts: planes [3, H, W, R] (the channels-last memory of the field's [3, R, n, n] parameter), lines [3, L, R],
// coords [N, 3] in [-1, 1], output [N, 3R] with column m * R + r.
//
// The density along rays (no gradients: the renderer, and the density-only pass that places surface samples) runs
// the chain of field.py per sample in one pass: the point o + t d of each ray (field frame), its contraction and
// factor coordinates, the occupancy mask's cell, and the sum of the density products + shift (-inf where the mask
// rules the cell out). The softplus and scale are left to torch's vectorised softplus: libm's scalar exp and
// log1p took over a third of the pass.
//
// The compositing of samples along rays (no gradients) is volume.composite's in one pass per ray.
//
// The encoding writes [a, sin(2^k a), cos(2^k a), b, sin(2^k b), cos(2^k b)] per point (field._EncodedInputs's
// layout) straight in the shader's precision, float32 or bfloat16. One polynomial sin / cos per value, then the
// double-angle recurrence for the higher frequencies; the backward recomputes them from the inputs. Without
// gradients, the appearance features, the basis matrix and the encoding are one pass (shader_input).
//
// The density factors' total-variation and L1 regularisers, and their gradients, are one pass each.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <cmath>
#include <cstring>
#include <limits>
#include <type_traits>
#include <vector>

namespace {

// Plane pair m samples columns with coordinate PLANE_X[m], rows with PLANE_Y[m]; its line runs along LINE_Z[m].
constexpr int PLANE_X[3] = {0, 0, 1};
constexpr int PLANE_Y[3] = {1, 2, 2};
constexpr int LINE_Z[3] = {2, 1, 0};

// grid_sample's linear interpolation along one axis of `size` cells (align_corners=True, zero padding): the
// two cell indices (clamped into range), their weights, and whether each lies inside.
struct Axis {
  int64_t i0, i1;
  float t;      // weight of i1
  float in0, in1;  // 1 inside, 0 outside (zero padding)
  float scale;  // d(index) / d(coordinate)
};

inline Axis axis(float coord, int64_t size) {
  Axis a;
  a.scale = 0.5f * static_cast<float>(size - 1);
  const float index = (coord + 1.f) * a.scale;
  const float floor_index = std::floor(index);
  const int64_t i0 = static_cast<int64_t>(floor_index);
  a.t = index - floor_index;
  a.in0 = (i0 >= 0 && i0 < size) ? 1.f : 0.f;
  a.in1 = (i0 + 1 >= 0 && i0 + 1 < size) ? 1.f : 0.f;
  a.i0 = std::min<int64_t>(std::max<int64_t>(i0, 0), size - 1);
  a.i1 = std::min<int64_t>(std::max<int64_t>(i0 + 1, 0), size - 1);
  return a;
}

inline void axpy(float* __restrict__ y, float a, const float* __restrict__ x, int64_t n) {
#pragma omp simd
  for (int64_t r = 0; r < n; ++r) y[r] += a * x[r];
}

void check_factors(const torch::Tensor& planes, const torch::Tensor& lines) {
  TORCH_CHECK(planes.device().is_cpu() && lines.device().is_cpu(), "CPU tensors only");
  TORCH_CHECK(planes.scalar_type() == torch::kFloat && lines.scalar_type() == torch::kFloat, "float32 tensors only");
  TORCH_CHECK(planes.dim() == 4 && planes.size(0) == 3 && planes.is_contiguous(), "planes must be [3, H, W, R]");
  TORCH_CHECK(lines.dim() == 3 && lines.size(0) == 3 && lines.is_contiguous(), "lines must be [3, L, R]");
  TORCH_CHECK(lines.size(2) == planes.size(3), "planes and lines differ in rank");
}

void check_inputs(const torch::Tensor& planes, const torch::Tensor& lines, const torch::Tensor& coords) {
  check_factors(planes, lines);
  TORCH_CHECK(coords.device().is_cpu() && coords.scalar_type() == torch::kFloat, "float32 CPU coords only");
  TORCH_CHECK(coords.dim() == 2 && coords.size(1) == 3 && coords.is_contiguous(), "coords must be [N, 3]");
}

// Pair m's four plane corners and two line ends around point x, with their interpolation weights.
struct Corners {
  float w00, w01, w10, w11, v0, v1;
  const float *p00, *p01, *p10, *p11, *l0, *l1;
};

inline Corners corners(const float* x, int m, const float* P, const float* Ln, int64_t H, int64_t W, int64_t L,
                       int64_t R) {
  const Axis ax = axis(x[PLANE_X[m]], W), ay = axis(x[PLANE_Y[m]], H), az = axis(x[LINE_Z[m]], L);
  const float* plane = P + m * H * W * R;
  return {(1 - ax.t) * (1 - ay.t) * ax.in0 * ay.in0,
          ax.t * (1 - ay.t) * ax.in1 * ay.in0,
          (1 - ax.t) * ay.t * ax.in0 * ay.in1,
          ax.t * ay.t * ax.in1 * ay.in1,
          (1 - az.t) * az.in0,
          az.t * az.in1,
          plane + (ay.i0 * W + ax.i0) * R,
          plane + (ay.i0 * W + ax.i1) * R,
          plane + (ay.i1 * W + ax.i0) * R,
          plane + (ay.i1 * W + ax.i1) * R,
          Ln + (m * L + az.i0) * R,
          Ln + (m * L + az.i1) * R};
}

// The plane value times the line value of rank r at the corners' point.
inline float product(const Corners& c, int64_t r) {
  const float on_plane = c.w00 * c.p00[r] + c.w01 * c.p01[r] + c.w10 * c.p10[r] + c.w11 * c.p11[r];
  return on_plane * (c.v0 * c.l0[r] + c.v1 * c.l1[r]);
}

// The 3R VM products at point x (column m * R + r), as the forward pass and the shader's input both need them.
inline void point_features(const float* x, const float* P, const float* Ln, int64_t H, int64_t W, int64_t L,
                           int64_t R, float* __restrict__ out) {
  for (int m = 0; m < 3; ++m) {
    const Corners c = corners(x, m, P, Ln, H, W, L, R);
    float* o = out + m * R;
#pragma omp simd
    for (int64_t r = 0; r < R; ++r) o[r] = product(c, r);
  }
}

torch::Tensor forward(const torch::Tensor& planes, const torch::Tensor& lines, const torch::Tensor& coords) {
  check_inputs(planes, lines, coords);
  const int64_t H = planes.size(1), W = planes.size(2), R = planes.size(3), L = lines.size(1);
  const int64_t N = coords.size(0);
  auto out = torch::empty({N, 3 * R}, coords.options());
  const float* P = planes.data_ptr<float>();
  const float* Ln = lines.data_ptr<float>();
  const float* X = coords.data_ptr<float>();
  float* O = out.data_ptr<float>();
  at::parallel_for(0, N, 256, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) point_features(X + 3 * i, P, Ln, H, W, L, R, O + i * 3 * R);
  });
  return out;
}

// One point's scatter for the backward pass into the gradient buffers GP [3, H, W, R] and GL [3, L, R], and,
// with kCoords, its coordinate gradient into gx_out [3]. Each rank's upstream plane and line gradients go
// straight into the four corners and two line ends: corners that coincide (clamped at the border) are each a
// whole-vector read-add-write in turn, so no update is lost.
template <bool kCoords>
inline void scatter_point(const float* x, const float* __restrict__ g_point, const float* P, const float* Ln,
                          int64_t H, int64_t W, int64_t L, int64_t R, float* GP, float* GL, float* gx_out) {
  float dx[3] = {0.f, 0.f, 0.f};
  for (int m = 0; m < 3; ++m) {
    const Axis ax = axis(x[PLANE_X[m]], W), ay = axis(x[PLANE_Y[m]], H), az = axis(x[LINE_Z[m]], L);
    const float w00 = (1 - ax.t) * (1 - ay.t) * ax.in0 * ay.in0, w01 = ax.t * (1 - ay.t) * ax.in1 * ay.in0;
    const float w10 = (1 - ax.t) * ay.t * ax.in0 * ay.in1, w11 = ax.t * ay.t * ax.in1 * ay.in1;
    const float s00 = ax.in0 * ay.in0, s01 = ax.in1 * ay.in0, s10 = ax.in0 * ay.in1, s11 = ax.in1 * ay.in1;
    const float v0 = (1 - az.t) * az.in0, v1 = az.t * az.in1;
    const int64_t o00 = (ay.i0 * W + ax.i0) * R, o01 = (ay.i0 * W + ax.i1) * R;
    const int64_t o10 = (ay.i1 * W + ax.i0) * R, o11 = (ay.i1 * W + ax.i1) * R;
    const int64_t plane = m * H * W * R, l0 = (m * L + az.i0) * R, l1 = (m * L + az.i1) * R;
    const float* __restrict__ a00 = P + plane + o00;
    const float* __restrict__ a01 = P + plane + o01;
    const float* __restrict__ a10 = P + plane + o10;
    const float* __restrict__ a11 = P + plane + o11;
    const float* __restrict__ b0 = Ln + l0;
    const float* __restrict__ b1 = Ln + l1;
    const float* __restrict__ g = g_point + m * R;
    float *g00 = GP + plane + o00, *g01 = GP + plane + o01, *g10 = GP + plane + o10, *g11 = GP + plane + o11;
    float *gl0 = GL + l0, *gl1 = GL + l1;
    float gx = 0.f, gy = 0.f, gz = 0.f;
#pragma omp simd reduction(+ : gx, gy, gz)
    for (int64_t r = 0; r < R; ++r) {
      const float on_plane = w00 * a00[r] + w01 * a01[r] + w10 * a10[r] + w11 * a11[r];
      const float on_line = v0 * b0[r] + v1 * b1[r];
      const float to_plane = g[r] * on_line, to_line = g[r] * on_plane;
      g00[r] += w00 * to_plane;
      g01[r] += w01 * to_plane;
      g10[r] += w10 * to_plane;
      g11[r] += w11 * to_plane;
      gl0[r] += v0 * to_line;
      gl1[r] += v1 * to_line;
      if constexpr (kCoords) {
        const float q00 = a00[r] * s00, q01 = a01[r] * s01, q10 = a10[r] * s10, q11 = a11[r] * s11;
        gx += to_plane * ((q01 - q00) * (1 - ay.t) + (q11 - q10) * ay.t);
        gy += to_plane * ((q10 - q00) * (1 - ax.t) + (q11 - q01) * ax.t);
        gz += to_line * (b1[r] * az.in1 - b0[r] * az.in0);
      }
    }
    if constexpr (kCoords) {
      dx[PLANE_X[m]] += gx * ax.scale;
      dx[PLANE_Y[m]] += gy * ay.scale;
      dx[LINE_Z[m]] += gz * az.scale;
    }
  }
  if constexpr (kCoords) {
    for (int k = 0; k < 3; ++k) gx_out[k] = dx[k];
  }
}

std::vector<torch::Tensor> backward(const torch::Tensor& grad_out, const torch::Tensor& planes,
                                    const torch::Tensor& lines, const torch::Tensor& coords, bool coords_grad) {
  check_inputs(planes, lines, coords);
  const int64_t H = planes.size(1), W = planes.size(2), R = planes.size(3), L = lines.size(1);
  const int64_t N = coords.size(0);
  TORCH_CHECK(grad_out.is_contiguous() && grad_out.size(0) == N && grad_out.size(1) == 3 * R, "bad grad_out");
  // Each thread scatters into its own copy of the factor gradients; the copies are summed at the end.
  const int threads = std::max<int>(1, std::min<int64_t>(at::get_num_threads(), (N + 255) / 256));
  auto grad_planes = torch::zeros({threads, 3, H, W, R}, planes.options());
  auto grad_lines = torch::zeros({threads, 3, L, R}, lines.options());
  auto grad_coords = coords_grad ? torch::zeros({N, 3}, coords.options()) : torch::Tensor();
  const float* P = planes.data_ptr<float>();
  const float* Ln = lines.data_ptr<float>();
  const float* X = coords.data_ptr<float>();
  const float* G = grad_out.data_ptr<float>();
  float* GP_all = grad_planes.data_ptr<float>();
  float* GL_all = grad_lines.data_ptr<float>();
  float* GX = coords_grad ? grad_coords.data_ptr<float>() : nullptr;
  const int64_t chunk = (N + threads - 1) / threads;
  at::parallel_for(0, threads, 1, [&](int64_t t_begin, int64_t t_end) {
    for (int64_t t = t_begin; t < t_end; ++t) {
      float* GP = GP_all + t * 3 * H * W * R;
      float* GL = GL_all + t * 3 * L * R;
      const int64_t end = std::min(N, (t + 1) * chunk);
      for (int64_t i = t * chunk; i < end; ++i) {
        if (GX != nullptr) {
          scatter_point<true>(X + 3 * i, G + i * 3 * R, P, Ln, H, W, L, R, GP, GL, GX + 3 * i);
        } else {
          scatter_point<false>(X + 3 * i, G + i * 3 * R, P, Ln, H, W, L, R, GP, GL, nullptr);
        }
      }
    }
  });
  return {grad_planes.sum(0), grad_lines.sum(0), grad_coords};
}

// field.contract(x) / 2 (L-inf contraction, then halved into [-1, 1]).
inline void factor_coords(const float* x, float* out) {
  const float norm = std::max(std::max(std::abs(x[0]), std::abs(x[1])), std::max(std::abs(x[2]), 1e-9f));
  for (int k = 0; k < 3; ++k) out[k] = (norm <= 1.f ? x[k] : (2.f - 1.f / norm) * x[k] / norm) / 2.f;
}

std::vector<torch::Tensor> ray_density(const torch::Tensor& planes, const torch::Tensor& lines,
                                       const torch::Tensor& occupancy, const torch::Tensor& origins,
                                       const torch::Tensor& dirs, const torch::Tensor& depths, double shift) {
  check_factors(planes, lines);
  TORCH_CHECK(origins.is_contiguous() && dirs.is_contiguous() && depths.is_contiguous() && depths.dim() == 2,
              "origins, dirs [B, 3] and depths [B, S] must be contiguous");
  const int64_t B = depths.size(0), S = depths.size(1);
  TORCH_CHECK(origins.scalar_type() == torch::kFloat && dirs.scalar_type() == torch::kFloat &&
                  depths.scalar_type() == torch::kFloat,
              "float32 rays only");
  TORCH_CHECK(origins.size(0) == B && dirs.size(0) == B && origins.size(1) == 3 && dirs.size(1) == 3, "bad rays");
  const bool masked = occupancy.numel() > 0;
  TORCH_CHECK(!masked || (occupancy.scalar_type() == torch::kBool && occupancy.dim() == 3 && occupancy.is_contiguous()),
              "occupancy must be a contiguous bool [M, M, M]");
  const int64_t M = masked ? occupancy.size(0) : 0;
  const int64_t H = planes.size(1), W = planes.size(2), R = planes.size(3), L = lines.size(1);
  auto sigma = torch::empty({B, S}, depths.options());
  auto coords = torch::empty({B * S, 3}, depths.options());
  const float* P = planes.data_ptr<float>();
  const float* Ln = lines.data_ptr<float>();
  const bool* occ = masked ? occupancy.data_ptr<bool>() : nullptr;
  const float* O = origins.data_ptr<float>();
  const float* D = dirs.data_ptr<float>();
  const float* T = depths.data_ptr<float>();
  float* out_sigma = sigma.data_ptr<float>();
  float* out_coords = coords.data_ptr<float>();
  const float shift_f = static_cast<float>(shift);
  at::parallel_for(0, B, 16, [&](int64_t begin, int64_t end) {
    for (int64_t b = begin; b < end; ++b) {
      for (int64_t s = 0; s < S; ++s) {
        const int64_t i = b * S + s;
        const float t = T[i];
        const float x[3] = {O[3 * b] + t * D[3 * b], O[3 * b + 1] + t * D[3 * b + 1], O[3 * b + 2] + t * D[3 * b + 2]};
        float* c = out_coords + 3 * i;
        factor_coords(x, c);
        if (masked) {
          int64_t cell[3];
          for (int k = 0; k < 3; ++k) {
            cell[k] = std::min<int64_t>(std::max<int64_t>(static_cast<int64_t>((c[k] + 1.f) / 2.f * M), 0), M - 1);
          }
          if (!occ[(cell[2] * M + cell[1]) * M + cell[0]]) {
            out_sigma[i] = -std::numeric_limits<float>::infinity();  // softplus(-inf) = 0
            continue;
          }
        }
        // The three pairs' products in one vector loop over the ranks: one reduction per sample, not three.
        const Corners c0 = corners(c, 0, P, Ln, H, W, L, R), c1 = corners(c, 1, P, Ln, H, W, L, R);
        const Corners c2 = corners(c, 2, P, Ln, H, W, L, R);
        float feature = 0.f;
#pragma omp simd reduction(+ : feature)
        for (int64_t r = 0; r < R; ++r) feature += product(c0, r) + product(c1, r) + product(c2, r);
        out_sigma[i] = feature + shift_f;
      }
    }
  });
  return {sigma, coords};
}

// Alpha compositing without gradients, volume.composite's arithmetic per ray: delta_s the distance to the next
// sample (1e10 after the last) times the ray's step scale, alpha_s = 1 - exp(-sigma_s delta_s), transmittance
// T_s = prod_{j<s} (1 - alpha_j + 1e-10), weight w_s = alpha_s T_s; then sum_s w_s rgb_s (when rgb is given),
// the depth sum_s w_s t_s + (1 - sum_s w_s) t_last and the opacity before the last sample.
std::vector<torch::Tensor> composite(const torch::Tensor& sigma, const torch::Tensor& depths,
                                     const torch::Tensor& step_scale, const torch::Tensor& rgb) {
  TORCH_CHECK(sigma.is_contiguous() && depths.is_contiguous() && step_scale.is_contiguous() && sigma.dim() == 2 &&
                  sigma.sizes() == depths.sizes() && step_scale.dim() == 1 && step_scale.size(0) == sigma.size(0),
              "sigma, depths [B, S] and step_scale [B] must be contiguous");
  TORCH_CHECK(sigma.scalar_type() == torch::kFloat && depths.scalar_type() == torch::kFloat &&
                  step_scale.scalar_type() == torch::kFloat,
              "float32 only");
  const int64_t B = sigma.size(0), S = sigma.size(1);
  const bool coloured = rgb.numel() > 0;
  TORCH_CHECK(!coloured || (rgb.is_contiguous() && rgb.scalar_type() == torch::kFloat && rgb.dim() == 3 &&
                            rgb.size(0) == B && rgb.size(1) == S && rgb.size(2) == 3),
              "rgb must be a contiguous float32 [B, S, 3]");
  auto weights = torch::empty({B, S}, sigma.options());
  auto colour = torch::empty({B, 3}, sigma.options());  // every entry is written
  auto depth = torch::empty({B}, sigma.options());
  auto acc = torch::empty({B}, sigma.options());
  const float* sig = sigma.data_ptr<float>();
  const float* T = depths.data_ptr<float>();
  const float* scale = step_scale.data_ptr<float>();
  const float* C = coloured ? rgb.data_ptr<float>() : nullptr;
  float* W = weights.data_ptr<float>();
  float* out_rgb = colour.data_ptr<float>();
  float* out_depth = depth.data_ptr<float>();
  float* out_acc = acc.data_ptr<float>();
  at::parallel_for(0, B, 64, [&](int64_t begin, int64_t end) {
    for (int64_t b = begin; b < end; ++b) {
      const float* sb = sig + b * S;
      const float* tb = T + b * S;
      float* wb = W + b * S;
      float transmittance = 1.f, before_last = 0.f, total = 0.f, weighted_depth = 0.f;
      float r = 0.f, g = 0.f, bl = 0.f;
      for (int64_t s = 0; s < S; ++s) {
        const float delta = (s + 1 < S ? tb[s + 1] - tb[s] : 1e10f) * scale[b];
        const float alpha = 1.f - std::exp(-sb[s] * delta);
        const float w = alpha * transmittance;
        wb[s] = w;
        transmittance *= 1.f - alpha + 1e-10f;
        total += w;
        if (s + 1 < S) before_last += w;
        weighted_depth += w * tb[s];
        if (coloured) {
          const float* c = C + 3 * (b * S + s);
          r += w * c[0];
          g += w * c[1];
          bl += w * c[2];
        }
      }
      out_rgb[3 * b] = r;
      out_rgb[3 * b + 1] = g;
      out_rgb[3 * b + 2] = bl;
      out_depth[b] = weighted_depth + (1.f - total) * tb[S - 1];
      out_acc[b] = before_last;
    }
  });
  return {weights, colour, depth, acc};
}

// sin and cos of x: Cody-Waite reduction by pi/2, then Cephes' single-precision polynomials on [-pi/4, pi/4].
// Branch-free, so loops over it vectorise; within 2e-7 of libm for |x| < 1e4 (larger values are fixed up by
// the caller with std::sin / std::cos).
__attribute__((always_inline)) inline void sincos_poly(float x, float& s, float& c) {
  const float j = std::nearbyint(x * 0.636619772367581343f);  // floor() would not vectorise
  float r = x - j * 1.5703125f;
  r = r - j * 4.837512969970703125e-4f;
  r = r - j * 7.54978995489188216e-8f;
  const float r2 = r * r;
  const float sp = ((-1.9515295891e-4f * r2 + 8.3321608736e-3f) * r2 - 1.6666654611e-1f) * r2 * r + r;
  const float cp = ((2.443315711809948e-5f * r2 - 1.388731625493765e-3f) * r2 + 4.166664568298827e-2f) * r2 * r2 -
                   0.5f * r2 + 1.f;
  const int q = static_cast<int>(j) & 3;
  const float s_abs = (q & 1) ? cp : sp;
  const float c_abs = (q & 1) ? sp : cp;
  s = (q & 2) ? -s_abs : s_abs;
  c = ((q + 1) & 2) ? -c_abs : c_abs;
}

constexpr float EXACT_RANGE = 1e4f;

// sin(2^k x) and cos(2^k x) for k < f of `count` contiguous values, at sines[v * f + k] (likewise cosines): a
// point's block of channels and frequencies is then contiguous, in the encoding's own column order.
void sincos_frequencies_any(const float* __restrict__ x, int64_t count, int64_t f, float* __restrict__ sines,
                            float* __restrict__ cosines) {
  if (f == 0) return;
  int64_t outside = 0;  // values beyond the polynomials' range, NaN included
#pragma omp simd reduction(+ : outside)
  for (int64_t v = 0; v < count; ++v) {
    sincos_poly(x[v], sines[v * f], cosines[v * f]);
    outside += std::abs(x[v]) < EXACT_RANGE ? 0 : 1;
  }
  for (int64_t v = 0; outside > 0 && v < count; ++v) {
    if (!(std::abs(x[v]) < EXACT_RANGE)) {
      sines[v * f] = std::sin(x[v]);
      cosines[v * f] = std::cos(x[v]);
    }
  }
  for (int64_t k = 1; k < f; ++k) {
#pragma omp simd
    for (int64_t v = 0; v < count; ++v) {
      const float s = sines[v * f + k - 1], c = cosines[v * f + k - 1];
      sines[v * f + k] = 2.f * s * c;
      cosines[v * f + k] = (c - s) * (c + s);
    }
  }
}

// The same for a frequency count known at compile time, with every value in the polynomials' range: the
// recurrence stays in registers instead of reloading the previous frequency from its strided slot.
template <int F>
void sincos_frequencies_fixed(const float* __restrict__ x, int64_t count, float* __restrict__ sines,
                              float* __restrict__ cosines) {
#pragma omp simd
  for (int64_t v = 0; v < count; ++v) {
    float s, c;
    sincos_poly(x[v], s, c);
    sines[v * F] = s;
    cosines[v * F] = c;
    for (int k = 1; k < F; ++k) {
      const float s_next = 2.f * s * c, c_next = (c - s) * (c + s);
      s = s_next;
      c = c_next;
      sines[v * F + k] = s;
      cosines[v * F + k] = c;
    }
  }
}

void sincos_frequencies(const float* __restrict__ x, int64_t count, int64_t f, float* __restrict__ sines,
                        float* __restrict__ cosines) {
  if (f == 0) return;
  int64_t outside = 0;  // NaN included
#pragma omp simd reduction(+ : outside)
  for (int64_t v = 0; v < count; ++v) outside += std::abs(x[v]) < EXACT_RANGE ? 0 : 1;
  const bool in_range = outside == 0;
  if (in_range && f == 1) return sincos_frequencies_fixed<1>(x, count, sines, cosines);
  if (in_range && f == 2) return sincos_frequencies_fixed<2>(x, count, sines, cosines);
  if (in_range && f == 3) return sincos_frequencies_fixed<3>(x, count, sines, cosines);
  if (in_range && f == 4) return sincos_frequencies_fixed<4>(x, count, sines, cosines);
  sincos_frequencies_any(x, count, f, sines, cosines);
}

constexpr int64_t ENCODE_ROWS = 64;  // points per block: their sines and cosines stay in cache

int64_t encoded_width(int64_t c, int64_t f) { return c * (1 + 2 * f); }

// Float to bfloat16 with rounding to nearest even, as c10::BFloat16 does, but in a form that vectorises.
inline uint16_t to_bfloat16_bits(float value) {
  uint32_t bits;
  std::memcpy(&bits, &value, sizeof bits);
  const uint32_t rounded = (bits + 0x7FFFu + ((bits >> 16) & 1u)) >> 16;
  return std::isnan(value) ? uint16_t{0x7FC0} : static_cast<uint16_t>(rounded);
}

inline float from_bfloat16_bits(uint16_t bits) {
  const uint32_t wide = static_cast<uint32_t>(bits) << 16;
  float value;
  std::memcpy(&value, &wide, sizeof value);
  return value;
}

inline void store(c10::BFloat16* __restrict__ out, const float* __restrict__ in, int64_t n) {
  auto* bits = reinterpret_cast<uint16_t*>(out);
#pragma omp simd
  for (int64_t v = 0; v < n; ++v) bits[v] = to_bfloat16_bits(in[v]);
}

inline float load(const float* in, int64_t v) { return in[v]; }
inline float load(const c10::BFloat16* in, int64_t v) { return from_bfloat16_bits(reinterpret_cast<const uint16_t*>(in)[v]); }

inline float* put(float* __restrict__ row, const float* __restrict__ in, int64_t n) {
  if (n > 0) std::memcpy(row, in, n * sizeof(float));  // with no frequencies `in` is an empty buffer's null
  return row + n;
}

// Rows [begin, end) of the encoding of a (ca channels, a_pe frequencies) and b (cb, b_pe), whose pointers hold
// those rows. The rows are put together in float32, in `out` itself or, for bfloat16, in scratch that is then
// converted in one contiguous pass: six short converting stores per row cost more than the sines and cosines.
template <typename T>
void encode_rows(const float* a, int64_t ca, int64_t a_pe, const float* b, int64_t cb, int64_t b_pe, int64_t begin,
                 int64_t end, T* out, std::vector<float>& scratch) {
  constexpr bool in_float = std::is_same<T, float>::value;
  const int64_t n = end - begin, width = encoded_width(ca, a_pe) + encoded_width(cb, b_pe);
  const int64_t na = n * ca * a_pe, nb = n * cb * b_pe;
  scratch.resize(2 * na + 2 * nb + (in_float ? 0 : n * width));
  float* a_sin = scratch.data();
  float* a_cos = a_sin + na;
  float* b_sin = a_cos + na;
  float* b_cos = b_sin + nb;
  float* rows;
  if constexpr (in_float) {
    rows = out + begin * width;
  } else {
    rows = b_cos + nb;
  }
  sincos_frequencies(a, n * ca, a_pe, a_sin, a_cos);
  sincos_frequencies(b, n * cb, b_pe, b_sin, b_cos);
  for (int64_t i = 0; i < n; ++i) {
    float* row = rows + i * width;
    row = put(row, a + i * ca, ca);
    row = put(row, a_sin + i * ca * a_pe, ca * a_pe);
    row = put(row, a_cos + i * ca * a_pe, ca * a_pe);
    row = put(row, b + i * cb, cb);
    row = put(row, b_sin + i * cb * b_pe, cb * b_pe);
    put(row, b_cos + i * cb * b_pe, cb * b_pe);
  }
  if constexpr (!in_float) store(out + begin * width, rows, n * width);
}

template <typename T>
void encode_backward_block(const T* grad, int64_t width, int64_t col, const float* in, int64_t c, int64_t f,
                           int64_t begin, int64_t end, float* grad_in, std::vector<float>& scratch) {
  const int64_t count = (end - begin) * c;
  scratch.resize(2 * f * count);
  float* sines = scratch.data();
  float* cosines = sines + f * count;
  sincos_frequencies(in + begin * c, count, f, sines, cosines);
  for (int64_t i = begin; i < end; ++i) {
    const T* row = grad + i * width + col;
    const float* s = sines + (i - begin) * c * f;
    const float* cs = cosines + (i - begin) * c * f;
    float* g = grad_in + i * c;
    for (int64_t j = 0; j < c; ++j) {
      float sum = load(row, j);
      float scale = 1.f;
      for (int64_t k = 0; k < f; ++k) {
        const int64_t v = j * f + k;
        sum += scale * (load(row + c, v) * cs[v] - load(row + c + c * f, v) * s[v]);
        scale *= 2.f;
      }
      g[j] = sum;
    }
  }
}

void check_encode_inputs(const torch::Tensor& a, const torch::Tensor& b, int64_t a_pe, int64_t b_pe) {
  for (const auto* x : {&a, &b}) {
    TORCH_CHECK(x->device().is_cpu() && x->scalar_type() == torch::kFloat && x->dim() == 2 && x->is_contiguous(),
                "inputs must be contiguous float32 [N, C] CPU tensors");
  }
  TORCH_CHECK(a.size(0) == b.size(0), "inputs differ in their number of points");
  TORCH_CHECK(a_pe >= 0 && b_pe >= 0, "frequencies must be non-negative");
}

// `rows` >= N rows out, those past N zero (the caller pads to a shape its matmuls have seen).
torch::Tensor encode(const torch::Tensor& a, const torch::Tensor& b, int64_t a_pe, int64_t b_pe, bool bfloat16,
                     int64_t rows) {
  check_encode_inputs(a, b, a_pe, b_pe);
  const int64_t N = a.size(0), ca = a.size(1), cb = b.size(1);
  TORCH_CHECK(rows >= N, "rows must be at least the number of points");
  const int64_t width = encoded_width(ca, a_pe) + encoded_width(cb, b_pe);
  auto out = torch::empty({rows, width}, a.options().dtype(bfloat16 ? torch::kBFloat16 : torch::kFloat));
  out.narrow(0, N, rows - N).zero_();
  const auto run = [&](auto* O) {
    at::parallel_for(0, N, ENCODE_ROWS, [&](int64_t begin, int64_t end) {
      std::vector<float> scratch;
      for (int64_t r = begin; r < end; r += ENCODE_ROWS) {
        const int64_t stop = std::min(end, r + ENCODE_ROWS);
        encode_rows(a.data_ptr<float>() + r * ca, ca, a_pe, b.data_ptr<float>() + r * cb, cb, b_pe, r, stop, O,
                    scratch);
      }
    });
  };
  if (bfloat16) {
    run(out.data_ptr<c10::BFloat16>());
  } else {
    run(out.data_ptr<float>());
  }
  return out;
}

constexpr int64_t BASIS_LANES = 32;  // basis outputs held in registers (zero-padded); wider bases take the plain loop

// The shader's input at points without gradients, field.VMField.radiance's chain up to its MLP in one pass per block
// of ENCODE_ROWS points, which stays in cache: the appearance VM features [3R], the basis matrix's product
// (basis_t [3R, D], the transposed weight), then encode's layout of it and the view directions. The features and
// the basis output are never written out: on a CPU with little memory bandwidth, their round trips cost more than
// the arithmetic.
torch::Tensor shader_input(const torch::Tensor& planes, const torch::Tensor& lines, const torch::Tensor& coords,
                           const torch::Tensor& basis_t, const torch::Tensor& viewdirs, int64_t a_pe, int64_t b_pe,
                           bool bfloat16, int64_t rows) {
  check_inputs(planes, lines, coords);
  const int64_t H = planes.size(1), W = planes.size(2), R = planes.size(3), L = lines.size(1);
  const int64_t N = coords.size(0), K = 3 * R;
  TORCH_CHECK(basis_t.scalar_type() == torch::kFloat && basis_t.dim() == 2 && basis_t.size(0) == K &&
                  basis_t.is_contiguous(),
              "basis_t must be a contiguous float32 [3R, D]");
  const int64_t D = basis_t.size(1);
  check_encode_inputs(coords, viewdirs, a_pe, b_pe);
  TORCH_CHECK(rows >= N, "rows must be at least the number of points");
  const int64_t cb = viewdirs.size(1);
  const int64_t width = encoded_width(D, a_pe) + encoded_width(cb, b_pe);
  auto out = torch::empty({rows, width}, coords.options().dtype(bfloat16 ? torch::kBFloat16 : torch::kFloat));
  out.narrow(0, N, rows - N).zero_();
  const float* P = planes.data_ptr<float>();
  const float* Ln = lines.data_ptr<float>();
  const float* X = coords.data_ptr<float>();
  const float* Bt = basis_t.data_ptr<float>();
  const float* V = viewdirs.data_ptr<float>();
  std::vector<float> padded_basis(D <= BASIS_LANES ? K * BASIS_LANES : 0, 0.f);
  for (int64_t k = 0; D <= BASIS_LANES && k < K; ++k) std::copy(Bt + k * D, Bt + (k + 1) * D, &padded_basis[k * BASIS_LANES]);
  const auto run = [&](auto* O) {
    at::parallel_for(0, N, ENCODE_ROWS, [&](int64_t begin, int64_t end) {
      std::vector<float> scratch, features(K), basis_out(ENCODE_ROWS * D);
      for (int64_t r = begin; r < end; r += ENCODE_ROWS) {
        const int64_t stop = std::min(end, r + ENCODE_ROWS);
        for (int64_t i = r; i < stop; ++i) {
          point_features(X + 3 * i, P, Ln, H, W, L, R, features.data());
          float* y = basis_out.data() + (i - r) * D;
          if (D <= BASIS_LANES) {
            float acc[BASIS_LANES] = {};  // a fixed width the compiler keeps in vector registers
            for (int64_t k = 0; k < K; ++k) {
              const float fk = features[k];
              const float* b = padded_basis.data() + k * BASIS_LANES;
#pragma omp simd
              for (int64_t d = 0; d < BASIS_LANES; ++d) acc[d] += fk * b[d];
            }
            std::copy(acc, acc + D, y);
          } else {
            std::fill(y, y + D, 0.f);
            for (int64_t k = 0; k < K; ++k) axpy(y, features[k], Bt + k * D, D);
          }
        }
        encode_rows(basis_out.data(), D, a_pe, V + r * cb, cb, b_pe, r, stop, O, scratch);
      }
    });
  };
  if (bfloat16) {
    run(out.data_ptr<c10::BFloat16>());
  } else {
    run(out.data_ptr<float>());
  }
  return out;
}

std::vector<torch::Tensor> encode_backward(const torch::Tensor& grad, const torch::Tensor& a, const torch::Tensor& b,
                                           int64_t a_pe, int64_t b_pe) {
  check_encode_inputs(a, b, a_pe, b_pe);
  const int64_t N = a.size(0), ca = a.size(1), cb = b.size(1);
  const int64_t width = encoded_width(ca, a_pe) + encoded_width(cb, b_pe);
  TORCH_CHECK(grad.is_contiguous() && grad.dim() == 2 && grad.size(0) >= N && grad.size(1) == width, "bad grad");
  auto grad_a = torch::empty_like(a);
  auto grad_b = torch::empty_like(b);
  TORCH_CHECK(grad.scalar_type() == torch::kFloat || grad.scalar_type() == torch::kBFloat16,
              "grad must be float32 or bfloat16");
  const auto run = [&](const auto* G) {
    at::parallel_for(0, N, ENCODE_ROWS, [&](int64_t begin, int64_t end) {
      std::vector<float> scratch;
      for (int64_t r = begin; r < end; r += ENCODE_ROWS) {
        const int64_t stop = std::min(end, r + ENCODE_ROWS);
        encode_backward_block(G, width, 0, a.data_ptr<float>(), ca, a_pe, r, stop, grad_a.data_ptr<float>(), scratch);
        encode_backward_block(G, width, encoded_width(ca, a_pe), b.data_ptr<float>(), cb, b_pe, r, stop,
                              grad_b.data_ptr<float>(), scratch);
      }
    });
  };
  if (grad.scalar_type() == torch::kBFloat16) {
    run(grad.data_ptr<c10::BFloat16>());
  } else {
    run(grad.data_ptr<float>());
  }
  return {grad_a, grad_b};
}

// The density factors' regularisers (field.tv_loss and field.l1_loss), values and gradients, each in one pass over
// the factors: the autograd path builds a dozen full-size temporaries for them every step. Sums are accumulated in
// double per row of a plane; the gradient of |x| at 0 is 0, as torch's.
struct RegulariserSums {
  double rows = 0, columns = 0, line = 0, plane_abs = 0, line_abs = 0;
  RegulariserSums operator+(const RegulariserSums& o) const {
    return {rows + o.rows, columns + o.columns, line + o.line, plane_abs + o.plane_abs, line_abs + o.line_abs};
  }
};

// The divisors of field.py's means: squared differences between rows, between columns and along the lines;
// plane and line values.
struct RegulariserCounts {
  double rows, columns, line, plane, line_values;
};

RegulariserCounts regulariser_counts(int64_t H, int64_t W, int64_t R, int64_t L) {
  TORCH_CHECK(H > 1 && W > 1 && L > 1, "the regularisers need factors of at least two cells a side");
  return {3.0 * R * (H - 1) * W, 3.0 * R * H * (W - 1), 3.0 * R * (L - 1), 3.0 * R * H * W, 3.0 * R * L};
}

torch::Tensor regularisers(const torch::Tensor& planes, const torch::Tensor& lines) {
  check_factors(planes, lines);
  const int64_t H = planes.size(1), W = planes.size(2), R = planes.size(3), L = lines.size(1);
  const RegulariserCounts n = regulariser_counts(H, W, R, L);
  const float* P = planes.data_ptr<float>();
  const float* Ln = lines.data_ptr<float>();
  const RegulariserSums sums = at::parallel_reduce(
      0, 3 * H, 8, RegulariserSums{},
      [&](int64_t begin, int64_t end, RegulariserSums acc) {
        for (int64_t row = begin; row < end; ++row) {
          const int64_t y = row % H;
          const float* p = P + row * W * R;
          double rows = 0, columns = 0, plane_abs = 0;
          for (int64_t i = 0; i < W * R; ++i) {
            plane_abs += std::abs(p[i]);
            if (i + R < W * R) columns += double(p[i + R] - p[i]) * double(p[i + R] - p[i]);
            if (y + 1 < H) rows += double(p[i + W * R] - p[i]) * double(p[i + W * R] - p[i]);
          }
          acc.rows += rows;
          acc.columns += columns;
          acc.plane_abs += plane_abs;
        }
        return acc;
      },
      [](const RegulariserSums& a, const RegulariserSums& b) { return a + b; });
  double line = 0, line_abs = 0;
  for (int64_t m = 0; m < 3; ++m) {
    for (int64_t i = 0; i < L * R; ++i) {
      const float v = Ln[m * L * R + i];
      line_abs += std::abs(v);
      if (i + R < L * R) line += double(Ln[m * L * R + i + R] - v) * double(Ln[m * L * R + i + R] - v);
    }
  }
  auto out = torch::empty({2}, planes.options());
  out[0] = sums.rows / n.rows + sums.columns / n.columns + line / n.line;
  out[1] = sums.plane_abs / n.plane + line_abs / n.line_values;
  return out;
}

inline float sign_of(float v) { return v > 0.f ? 1.f : (v < 0.f ? -1.f : 0.f); }

std::vector<torch::Tensor> regularisers_backward(const torch::Tensor& planes, const torch::Tensor& lines,
                                                 double grad_tv, double grad_l1) {
  check_factors(planes, lines);
  const int64_t H = planes.size(1), W = planes.size(2), R = planes.size(3), L = lines.size(1);
  const RegulariserCounts n = regulariser_counts(H, W, R, L);
  auto grad_planes = torch::empty_like(planes);
  auto grad_lines = torch::empty_like(lines);
  const float* P = planes.data_ptr<float>();
  const float* Ln = lines.data_ptr<float>();
  float* GP = grad_planes.data_ptr<float>();
  float* GL = grad_lines.data_ptr<float>();
  const float c_rows = float(2 * grad_tv / n.rows), c_columns = float(2 * grad_tv / n.columns);
  const float c_line = float(2 * grad_tv / n.line);
  const float c_plane_abs = float(grad_l1 / n.plane), c_line_abs = float(grad_l1 / n.line_values);
  at::parallel_for(0, 3 * H, 8, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t y = row % H;
      const float* p = P + row * W * R;
      float* g = GP + row * W * R;
      for (int64_t i = 0; i < W * R; ++i) {
        const float v = p[i];
        float d = 0.f;
        if (y > 0) d += c_rows * (v - p[i - W * R]);
        if (y + 1 < H) d -= c_rows * (p[i + W * R] - v);
        if (i >= R) d += c_columns * (v - p[i - R]);
        if (i + R < W * R) d -= c_columns * (p[i + R] - v);
        g[i] = d + c_plane_abs * sign_of(v);
      }
    }
  });
  for (int64_t m = 0; m < 3; ++m) {
    const float* l = Ln + m * L * R;
    float* g = GL + m * L * R;
    for (int64_t i = 0; i < L * R; ++i) {
      float d = 0.f;
      if (i >= R) d += c_line * (l[i] - l[i - R]);
      if (i + R < L * R) d -= c_line * (l[i + R] - l[i]);
      g[i] = d + c_line_abs * sign_of(l[i]);
    }
  }
  return {grad_planes, grad_lines};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, module) {
  module.def("forward", &forward, "VM features [N, 3R] at coords [N, 3]");
  module.def("backward", &backward, "Gradients of the VM features: planes, lines and (optionally) coords");
  module.def("ray_density", &ray_density, "Density before softplus [B, S] and factor coords [B*S, 3] along rays");
  module.def("composite", &composite, "Weights [B, S], rgb [B, 3], depth [B] and opacity [B] of rays (no gradients)");
  module.def("encode", &encode, "The shader input [a, sin, cos, b, sin, cos] at 2^k, k < a_pe / b_pe, zero-padded");
  module.def("shader_input", &shader_input, "The shader's input at points: VM features, basis, encoding (no gradients)");
  module.def("encode_backward", &encode_backward, "Gradients of the encoding with respect to a and b");
  module.def("regularisers", &regularisers, "[tv, l1] of the density factors (field.tv_loss, field.l1_loss)");
  module.def("regularisers_backward", &regularisers_backward, "Gradients of grad_tv * tv + grad_l1 * l1");
}
