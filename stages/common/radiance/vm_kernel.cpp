// Fused CPU kernel for the VM (vector-matrix) factor lookup of stages/common/radiance/field.py.
//
// One pass per point computes, for each plane pair m and rank r, the bilinear plane value times the linear line
// value, exactly as two grid_sample calls (align_corners=True, zero padding) and a product would, without the
// [3, R, N] intermediates. The backward pass scatters into per-thread gradient buffers (no atomics) and, when
// asked, returns the gradient with respect to the point coordinates (the poses learn through it).
//
// Layouts: planes [3, H, W, R] (the channels-last memory of the field's [3, R, n, n] parameter), lines [3, L, R],
// coords [N, 3] in [-1, 1], output [N, 3R] with column m * R + r.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <cmath>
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

void check_inputs(const torch::Tensor& planes, const torch::Tensor& lines, const torch::Tensor& coords) {
  TORCH_CHECK(planes.device().is_cpu() && lines.device().is_cpu() && coords.device().is_cpu(), "CPU tensors only");
  TORCH_CHECK(planes.scalar_type() == torch::kFloat && lines.scalar_type() == torch::kFloat &&
                  coords.scalar_type() == torch::kFloat,
              "float32 tensors only");
  TORCH_CHECK(planes.dim() == 4 && planes.size(0) == 3 && planes.is_contiguous(), "planes must be [3, H, W, R]");
  TORCH_CHECK(lines.dim() == 3 && lines.size(0) == 3 && lines.is_contiguous(), "lines must be [3, L, R]");
  TORCH_CHECK(lines.size(2) == planes.size(3), "planes and lines differ in rank");
  TORCH_CHECK(coords.dim() == 2 && coords.size(1) == 3 && coords.is_contiguous(), "coords must be [N, 3]");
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
    for (int64_t i = begin; i < end; ++i) {
      const float* x = X + 3 * i;
      for (int m = 0; m < 3; ++m) {
        const Axis ax = axis(x[PLANE_X[m]], W), ay = axis(x[PLANE_Y[m]], H), az = axis(x[LINE_Z[m]], L);
        const float w00 = (1 - ax.t) * (1 - ay.t) * ax.in0 * ay.in0, w01 = ax.t * (1 - ay.t) * ax.in1 * ay.in0;
        const float w10 = (1 - ax.t) * ay.t * ax.in0 * ay.in1, w11 = ax.t * ay.t * ax.in1 * ay.in1;
        const float v0 = (1 - az.t) * az.in0, v1 = az.t * az.in1;
        const float* plane = P + m * H * W * R;
        const float* p00 = plane + (ay.i0 * W + ax.i0) * R;
        const float* p01 = plane + (ay.i0 * W + ax.i1) * R;
        const float* p10 = plane + (ay.i1 * W + ax.i0) * R;
        const float* p11 = plane + (ay.i1 * W + ax.i1) * R;
        const float* l0 = Ln + (m * L + az.i0) * R;
        const float* l1 = Ln + (m * L + az.i1) * R;
        float* o = O + i * 3 * R + m * R;
#pragma omp simd
        for (int64_t r = 0; r < R; ++r) {
          o[r] = (w00 * p00[r] + w01 * p01[r] + w10 * p10[r] + w11 * p11[r]) * (v0 * l0[r] + v1 * l1[r]);
        }
      }
    }
  });
  return out;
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
      std::vector<float> scratch(2 * R);
      float* to_plane = scratch.data();
      float* to_line = scratch.data() + R;
      const int64_t end = std::min(N, (t + 1) * chunk);
      for (int64_t i = t * chunk; i < end; ++i) {
        const float* x = X + 3 * i;
        float dx[3] = {0.f, 0.f, 0.f};
        for (int m = 0; m < 3; ++m) {
          const Axis ax = axis(x[PLANE_X[m]], W), ay = axis(x[PLANE_Y[m]], H), az = axis(x[LINE_Z[m]], L);
          const float w00 = (1 - ax.t) * (1 - ay.t) * ax.in0 * ay.in0, w01 = ax.t * (1 - ay.t) * ax.in1 * ay.in0;
          const float w10 = (1 - ax.t) * ay.t * ax.in0 * ay.in1, w11 = ax.t * ay.t * ax.in1 * ay.in1;
          const float v0 = (1 - az.t) * az.in0, v1 = az.t * az.in1;
          const int64_t o00 = (ay.i0 * W + ax.i0) * R, o01 = (ay.i0 * W + ax.i1) * R;
          const int64_t o10 = (ay.i1 * W + ax.i0) * R, o11 = (ay.i1 * W + ax.i1) * R;
          const float* plane = P + m * H * W * R;
          const float* line = Ln + m * L * R;
          float* gplane = GP + m * H * W * R;
          float* gline = GL + m * L * R;
          const float* g = G + i * 3 * R + m * R;
          const float* l0 = line + az.i0 * R;
          const float* l1 = line + az.i1 * R;
          // Upstream gradients of each rank's plane and line values, then one axpy per corner: separate loops
          // stay vectorisable although corners may coincide (clamped at the border).
          float gx = 0.f, gy = 0.f, gz = 0.f;
#pragma omp simd reduction(+ : gx, gy, gz)
          for (int64_t r = 0; r < R; ++r) {
            const float a00 = plane[o00 + r], a01 = plane[o01 + r], a10 = plane[o10 + r], a11 = plane[o11 + r];
            const float p = w00 * a00 + w01 * a01 + w10 * a10 + w11 * a11;
            const float l = v0 * l0[r] + v1 * l1[r];
            to_plane[r] = g[r] * l;
            to_line[r] = g[r] * p;
            if (GX != nullptr) {
              const float q00 = a00 * ax.in0 * ay.in0, q01 = a01 * ax.in1 * ay.in0;
              const float q10 = a10 * ax.in0 * ay.in1, q11 = a11 * ax.in1 * ay.in1;
              gx += to_plane[r] * ((q01 - q00) * (1 - ay.t) + (q11 - q10) * ay.t);
              gy += to_plane[r] * ((q10 - q00) * (1 - ax.t) + (q11 - q01) * ax.t);
              gz += to_line[r] * (l1[r] * az.in1 - l0[r] * az.in0);
            }
          }
          axpy(gplane + o00, w00, to_plane, R);
          axpy(gplane + o01, w01, to_plane, R);
          axpy(gplane + o10, w10, to_plane, R);
          axpy(gplane + o11, w11, to_plane, R);
          axpy(gline + az.i0 * R, v0, to_line, R);
          axpy(gline + az.i1 * R, v1, to_line, R);
          dx[PLANE_X[m]] += gx * ax.scale;
          dx[PLANE_Y[m]] += gy * ay.scale;
          dx[LINE_Z[m]] += gz * az.scale;
        }
        if (GX != nullptr) {
          for (int k = 0; k < 3; ++k) GX[3 * i + k] = dx[k];
        }
      }
    }
  });
  return {grad_planes.sum(0), grad_lines.sum(0), grad_coords};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, module) {
  module.def("forward", &forward, "VM features [N, 3R] at coords [N, 3]");
  module.def("backward", &backward, "Gradients of the VM features: planes, lines and (optionally) coords");
}
