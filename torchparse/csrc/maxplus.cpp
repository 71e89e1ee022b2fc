// Max-plus window sums for torchparse's most likely pose on the CPU: the operator
// torchparse::window_max (see torchparse/core/native.py, which builds and loads it).
//
// For every plane c < planes, row r < rows, output p < n and inner index i < inner:
//     out[c, r, p, i] = max_q taps[q] + ext[c, r, p + offsets[c % period] + q, i],  q < length
// with ext (planes, rows, n_ext, inner) contiguous. Every index read must lie inside ext, and
// neither ext nor taps may hold NaN or +inf (so no term is NaN and a plain comparison picks
// what torch.maximum would). Each term is one rounded addition, so the result equals the
// tap-by-tap loop of torch operations bit for bit.
//
// Outputs are taken BLOCK at a time, their running maxima held in registers across the taps;
// the (plane, row) lines are shared out by at::parallel_for on torch's own thread pool.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>

namespace {

constexpr int64_t BLOCK = 32;

// best[j] = max_q taps[q] + src[j + q * step] for j < COUNT: a compile-time count, so that
// the whole block's running maxima stay in vector registers
template <typename real, int64_t COUNT>
inline void full_block(const real* __restrict src, real* __restrict dst, const real* __restrict taps, int64_t length,
                       int64_t step) {
  real best[COUNT];
  for (int64_t j = 0; j < COUNT; ++j) best[j] = src[j] + taps[0];
  for (int64_t q = 1; q < length; ++q) {
    const real tap = taps[q];
    const real* __restrict row = src + q * step;
    for (int64_t j = 0; j < COUNT; ++j) {
      const real term = row[j] + tap;
      best[j] = term > best[j] ? term : best[j];
    }
  }
  for (int64_t j = 0; j < COUNT; ++j) dst[j] = best[j];
}

// the same for the last, shorter block of a line (count < BLOCK), straight into dst
template <typename real>
inline void window_block(const real* __restrict src, real* __restrict dst, const real* __restrict taps,
                         int64_t length, int64_t step, int64_t count) {
  if (count == BLOCK) {
    full_block<real, BLOCK>(src, dst, taps, length, step);
    return;
  }
  for (int64_t j = 0; j < count; ++j) dst[j] = src[j] + taps[0];
  for (int64_t q = 1; q < length; ++q) {
    const real tap = taps[q];
    const real* __restrict row = src + q * step;
    for (int64_t j = 0; j < count; ++j) {
      const real term = row[j] + tap;
      dst[j] = term > dst[j] ? term : dst[j];
    }
  }
}

template <typename real>
void window_max_lines(const real* ext, real* out, const real* taps, const int64_t* offsets, int64_t period,
                      int64_t length, int64_t rows, int64_t n_ext, int64_t n, int64_t inner, int64_t begin,
                      int64_t end) {
  for (int64_t line = begin; line < end; ++line) {
    const int64_t c = line / rows;
    const real* in = ext + (line * n_ext + offsets[c % period]) * inner;
    real* dst = out + line * n * inner;
    if (inner == 1) {  // along the line: consecutive outputs are the vector lanes
      for (int64_t p = 0; p < n; p += BLOCK) window_block(in + p, dst + p, taps, length, 1, std::min(BLOCK, n - p));
      continue;
    }
    for (int64_t p = 0; p < n; ++p)  // across lines: the inner index is the lane
      for (int64_t i = 0; i < inner; i += BLOCK)
        window_block(in + p * inner + i, dst + p * inner + i, taps, length, inner, std::min(BLOCK, inner - i));
  }
}

at::Tensor window_max_cpu(const at::Tensor& ext, const at::Tensor& taps, int64_t n, at::IntArrayRef offsets) {
  TORCH_CHECK(ext.dim() == 4, "window_max: ext must be (planes, rows, n_ext, inner), got ", ext.dim(), " dims");
  TORCH_CHECK(ext.is_contiguous(), "window_max: ext must be contiguous");
  TORCH_CHECK(ext.scalar_type() == at::kFloat || ext.scalar_type() == at::kDouble,
              "window_max: ext must be float32 or float64, got ", ext.scalar_type());
  TORCH_CHECK(taps.dim() == 1 && taps.size(0) >= 1, "window_max: taps must be a non-empty 1-d tensor");
  TORCH_CHECK(taps.scalar_type() == ext.scalar_type(), "window_max: taps are ", taps.scalar_type(), ", ext is ",
              ext.scalar_type());
  TORCH_CHECK(n >= 1, "window_max: need at least one output per line, got n = ", n);
  const int64_t planes = ext.size(0), rows = ext.size(1), n_ext = ext.size(2), inner = ext.size(3);
  const int64_t length = taps.size(0), period = static_cast<int64_t>(offsets.size());
  TORCH_CHECK(period >= 1 && planes % period == 0, "window_max: need one offset per plane modulo a period; ",
              period, " offsets for ", planes, " planes");
  for (const int64_t offset : offsets)
    TORCH_CHECK(offset >= 0 && offset + n + length - 1 <= n_ext, "window_max: offset ", offset, ", n = ", n,
                " and ", length, " taps reach outside a line of ", n_ext);
  const at::Tensor kernel = taps.contiguous();
  const std::vector<int64_t> starts(offsets.begin(), offsets.end());
  at::Tensor out = at::empty({planes, rows, n, inner}, ext.options());
  // a task is worth its hand-off from about 2^16 multiply-adds
  const int64_t grain = std::max<int64_t>(1, (int64_t{1} << 16) / std::max<int64_t>(1, n * inner * length));
  AT_DISPATCH_FLOATING_TYPES(ext.scalar_type(), "window_max", [&] {
    const scalar_t* src = ext.data_ptr<scalar_t>();
    const scalar_t* w = kernel.data_ptr<scalar_t>();
    scalar_t* dst = out.data_ptr<scalar_t>();
    at::parallel_for(0, planes * rows, grain, [&](int64_t begin, int64_t end) {
      window_max_lines(src, dst, w, starts.data(), period, length, rows, n_ext, n, inner, begin, end);
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY(torchparse, m) { m.def("window_max(Tensor ext, Tensor taps, int n, int[] offsets) -> Tensor"); }

TORCH_LIBRARY_IMPL(torchparse, CPU, m) { m.impl("window_max", window_max_cpu); }
