// Front-to-back alpha compositing of binned 2D Gaussians on the CPU: the same sums as the torch
// compositor of rasterizer.py (alpha = min(0.99, o exp(-power)), contributions below 1/255
// skipped, no early termination), a tile at a time (its pixels the vectorized inner loop)
// instead of padded blocks.
//
// Per Gaussian: means2d (N, 2) pixel coordinates, conics (N, 3) (a, b, c) with
// power = a dx^2 / 2 + b dx dy + c dy^2 / 2, opacities (N), features (N, C).
// Bins: gauss (P) Gaussian ids sorted by tile then depth, start / count (tiles).
// Tiles are parallel (ATen's threads); gradients go to one buffer per thread, summed at the end.

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

namespace {

constexpr float kAlphaMin = 1.0f / 255.0f;
constexpr float kAlphaMax = 0.99f;

struct Inputs {
  const float* mean;
  const float* conic;
  const float* opac;
  const float* feat;
  const int64_t* gauss;
  const int64_t* start;
  const int64_t* count;
  int64_t channels, tiles_x, tiles_y, tile, width, height;
};

Inputs inputs(const torch::Tensor& means2d, const torch::Tensor& conics,
              const torch::Tensor& opacities, const torch::Tensor& features,
              const torch::Tensor& gauss, const torch::Tensor& start, const torch::Tensor& count,
              int64_t tiles_x, int64_t tiles_y, int64_t tile, int64_t width, int64_t height) {
  return {means2d.data_ptr<float>(), conics.data_ptr<float>(), opacities.data_ptr<float>(),
          features.data_ptr<float>(), gauss.data_ptr<int64_t>(), start.data_ptr<int64_t>(),
          count.data_ptr<int64_t>(), features.size(1), tiles_x, tiles_y, tile, width, height};
}

constexpr int kMaxTile = 16;  // tile side at most 16 px: 256 pixels
constexpr int kMaxChannels = 16;

// the pixels of tile t: their coordinates (px, py) and image indices (-1 outside the image)
inline int tile_pixels(const Inputs& in, int64_t t, float* px, float* py, int64_t* index) {
  const int64_t x0 = (t % in.tiles_x) * in.tile, y0 = (t / in.tiles_x) * in.tile;
  int s = 0;
  for (int64_t y = y0; y < y0 + in.tile; ++y)
    for (int64_t x = x0; x < x0 + in.tile; ++x, ++s) {
      px[s] = static_cast<float>(x);
      py[s] = static_cast<float>(y);
      index[s] = (x < in.width && y < in.height) ? y * in.width + x : -1;
    }
  return s;
}

// alpha of Gaussian g at the tile's s pixels: min(0.99, o exp(-power)), 0 below 1/255; live[i]
// says whether it depends on power and opacity (neither cut nor clamped)
inline void alphas_of(const Inputs& in, int64_t g, int s, const float* px, const float* py,
                      float* alpha, float* live) {
  const float mx = in.mean[2 * g], my = in.mean[2 * g + 1];
  const float a = 0.5f * in.conic[3 * g], b = in.conic[3 * g + 1], c = 0.5f * in.conic[3 * g + 2];
  const float o = in.opac[g];
#pragma omp simd
  for (int i = 0; i < s; ++i) {
    const float dx = px[i] - mx, dy = py[i] - my;
    const float power = std::min(a * dx * dx + b * dx * dy + c * dy * dy, 100.0f);
    const float raw = o * std::exp(-power);
    const bool kept = raw >= kAlphaMin;
    alpha[i] = kept ? std::min(raw, kAlphaMax) : 0.0f;
    live[i] = (kept && raw < kAlphaMax) ? 1.0f : 0.0f;
  }
}

}  // namespace

// (sum of alpha T features (H, W, C), final transmittance (H, W))
std::vector<torch::Tensor> composite_forward(torch::Tensor means2d, torch::Tensor conics,
                                             torch::Tensor opacities, torch::Tensor features,
                                             torch::Tensor gauss, torch::Tensor start,
                                             torch::Tensor count, int64_t tiles_x,
                                             int64_t tiles_y, int64_t tile, int64_t width,
                                             int64_t height) {
  TORCH_CHECK(tile >= 1 && tile <= kMaxTile, "tile size must be 1..16");
  const Inputs in = inputs(means2d, conics, opacities, features, gauss, start, count, tiles_x,
                           tiles_y, tile, width, height);
  const int64_t ch = in.channels;
  auto acc = torch::zeros({height, width, ch}, features.options());
  auto t_final = torch::ones({height, width}, features.options());
  float* out = acc.data_ptr<float>();
  float* trans = t_final.data_ptr<float>();
  at::parallel_for(0, tiles_x * tiles_y, 16, [&](int64_t begin, int64_t end) {
    constexpr int n_px = kMaxTile * kMaxTile;
    float px[n_px], py[n_px], alpha[n_px], live[n_px], T[n_px];
    int64_t index[n_px];
    std::vector<float> sum(n_px * ch);
    for (int64_t t = begin; t < end; ++t) {
      const int s = tile_pixels(in, t, px, py, index);
      std::fill(T, T + s, 1.0f);
      std::fill(sum.begin(), sum.begin() + s * ch, 0.0f);
      for (int64_t j = in.start[t]; j < in.start[t] + in.count[t]; ++j) {
        const int64_t g = in.gauss[j];
        alphas_of(in, g, s, px, py, alpha, live);
        const float* f = in.feat + g * ch;
        for (int i = 0; i < s; ++i) {
          const float w = alpha[i] * T[i];
          for (int64_t c = 0; c < ch; ++c) sum[i * ch + c] += w * f[c];
          T[i] *= 1.0f - alpha[i];
        }
      }
      for (int i = 0; i < s; ++i) {
        if (index[i] < 0) continue;
        trans[index[i]] = T[i];
        for (int64_t c = 0; c < ch; ++c) out[index[i] * ch + c] = sum[i * ch + c];
      }
    }
  });
  return {acc, t_final};
}

// gradients of means2d, conics, opacities and features from the gradient of the sum (H, W, C)
// and ``tail`` (H, W): what the final transmittance passes on (background and T outputs)
std::vector<torch::Tensor> composite_backward(torch::Tensor means2d, torch::Tensor conics,
                                              torch::Tensor opacities, torch::Tensor features,
                                              torch::Tensor gauss, torch::Tensor start,
                                              torch::Tensor count, int64_t tiles_x,
                                              int64_t tiles_y, int64_t tile, int64_t width,
                                              int64_t height, torch::Tensor grad_acc,
                                              torch::Tensor tail) {
  TORCH_CHECK(tile >= 1 && tile <= kMaxTile, "tile size must be 1..16");
  TORCH_CHECK(features.size(1) <= kMaxChannels, "at most 16 feature channels");
  const Inputs in = inputs(means2d, conics, opacities, features, gauss, start, count, tiles_x,
                           tiles_y, tile, width, height);
  const int64_t n_gauss = means2d.size(0), ch = in.channels;
  const int64_t stride = 6 + ch;  // per Gaussian: mean (2), conic (3), opacity, features
  const int threads = at::get_num_threads();
  std::vector<std::vector<float>> buffers(threads);
  const float* grad = grad_acc.data_ptr<float>();
  const float* tails = tail.data_ptr<float>();
  at::parallel_for(0, tiles_x * tiles_y, 16, [&](int64_t begin, int64_t end) {
    std::vector<float>& buf = buffers[at::get_thread_num()];
    if (buf.empty()) buf.assign(n_gauss * stride, 0.0f);
    constexpr int n_px = kMaxTile * kMaxTile;
    float px[n_px], py[n_px], T[n_px], suffix[n_px], d[n_px], fg[n_px];
    int64_t index[n_px];
    std::vector<float> gp(n_px * ch), alphas, lives, transs;
    for (int64_t t = begin; t < end; ++t) {
      const int64_t first = in.start[t], n = in.count[t];
      if (n == 0) continue;
      const int s = tile_pixels(in, t, px, py, index);
      for (int i = 0; i < s; ++i) {
        T[i] = 1.0f;
        suffix[i] = index[i] < 0 ? 0.0f : tails[index[i]];
        for (int64_t c = 0; c < ch; ++c) gp[i * ch + c] = index[i] < 0 ? 0.0f : grad[index[i] * ch + c];
      }
      alphas.resize(n * s);
      lives.resize(n * s);
      transs.resize(n * s);
      for (int64_t k = 0; k < n; ++k) {  // forward again: alpha and transmittance
        float* alpha = alphas.data() + k * s;
        alphas_of(in, in.gauss[first + k], s, px, py, alpha, lives.data() + k * s);
        float* tr = transs.data() + k * s;
        for (int i = 0; i < s; ++i) {
          tr[i] = T[i];
          T[i] *= 1.0f - alpha[i];
        }
      }
      for (int64_t k = n - 1; k >= 0; --k) {  // back to front, suffix sums of w f . grad
        const int64_t g = in.gauss[first + k];
        const float* alpha = alphas.data() + k * s;
        const float* live = lives.data() + k * s;
        const float* tr = transs.data() + k * s;
        const float* f = in.feat + g * ch;
        float* b = buf.data() + g * stride;
        const float mx = in.mean[2 * g], my = in.mean[2 * g + 1];
        const float qa = in.conic[3 * g], qb = in.conic[3 * g + 1], qc = in.conic[3 * g + 2];
        float g_mx = 0, g_my = 0, g_a = 0, g_b = 0, g_c = 0, g_p = 0, g_f[kMaxChannels] = {};
        for (int i = 0; i < s; ++i) {
          float dot = 0.0f;
          for (int64_t c = 0; c < ch; ++c) dot += f[c] * gp[i * ch + c];
          fg[i] = dot;
          // d loss / d (power - log o) = alpha (suffix / (1 - alpha) - T f . grad), where live
          d[i] = live[i] * alpha[i] * (suffix[i] / (1.0f - alpha[i]) - tr[i] * dot);
        }
        for (int i = 0; i < s; ++i) {
          const float w = alpha[i] * tr[i];
          for (int64_t c = 0; c < ch; ++c) g_f[c] += w * gp[i * ch + c];
          const float dx = px[i] - mx, dy = py[i] - my;
          g_mx -= d[i] * (qa * dx + qb * dy);
          g_my -= d[i] * (qb * dx + qc * dy);
          g_a += d[i] * 0.5f * dx * dx;
          g_b += d[i] * dx * dy;
          g_c += d[i] * 0.5f * dy * dy;
          g_p += d[i];
          suffix[i] += w * fg[i];
        }
        b[0] += g_mx;
        b[1] += g_my;
        b[2] += g_a;
        b[3] += g_b;
        b[4] += g_c;
        b[5] -= g_p / in.opac[g];
        for (int64_t c = 0; c < ch; ++c) b[6 + c] += g_f[c];
      }
    }
  });
  auto total = torch::zeros({n_gauss, stride}, features.options());
  float* tp = total.data_ptr<float>();
  for (const auto& buf : buffers)
    if (!buf.empty())
      for (int64_t i = 0; i < n_gauss * stride; ++i) tp[i] += buf[i];
  return {total.slice(1, 0, 2).contiguous(), total.slice(1, 2, 5).contiguous(),
          total.select(1, 5).contiguous(), total.slice(1, 6, stride).contiguous()};
}

// each tile's list of Gaussians in ``order`` (front to back): Gaussian g covers the tiles
// x0[g] .. x0[g] + nx[g] - 1 by y0[g] .. y0[g] + ny[g] - 1; returns (gauss, start, count),
// what rasterizer._bin's sort computes, by counting
std::vector<torch::Tensor> tile_lists(torch::Tensor order, torch::Tensor x0, torch::Tensor y0,
                                      torch::Tensor nx, torch::Tensor ny, int64_t tiles_x,
                                      int64_t n_tiles) {
  const int64_t n = order.size(0);
  const int64_t* ord = order.data_ptr<int64_t>();
  const int64_t *gx = x0.data_ptr<int64_t>(), *gy = y0.data_ptr<int64_t>();
  const int64_t *gnx = nx.data_ptr<int64_t>(), *gny = ny.data_ptr<int64_t>();
  auto count = torch::zeros({n_tiles}, order.options());
  int64_t* cnt = count.data_ptr<int64_t>();
  for (int64_t i = 0; i < n; ++i) {
    const int64_t g = ord[i];
    for (int64_t ty = gy[g]; ty < gy[g] + gny[g]; ++ty)
      for (int64_t tx = gx[g]; tx < gx[g] + gnx[g]; ++tx) ++cnt[ty * tiles_x + tx];
  }
  auto start = torch::empty({n_tiles}, order.options());
  int64_t* st = start.data_ptr<int64_t>();
  int64_t total = 0;
  for (int64_t t = 0; t < n_tiles; ++t) {
    st[t] = total;
    total += cnt[t];
  }
  auto gauss = torch::empty({total}, order.options());
  int64_t* out = gauss.data_ptr<int64_t>();
  std::vector<int64_t> fill(st, st + n_tiles);
  for (int64_t i = 0; i < n; ++i) {
    const int64_t g = ord[i];
    for (int64_t ty = gy[g]; ty < gy[g] + gny[g]; ++ty)
      for (int64_t tx = gx[g]; tx < gx[g] + gnx[g]; ++tx) out[fill[ty * tiles_x + tx]++] = g;
  }
  return {gauss, start, count};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  // without the GIL: the tracker's thread runs on while the mapper's thread composites
  m.def("forward", &composite_forward, "composite binned Gaussians (CPU)",
        py::call_guard<py::gil_scoped_release>());
  m.def("backward", &composite_backward, "gradients of composite_forward (CPU)",
        py::call_guard<py::gil_scoped_release>());
  m.def("tile_lists", &tile_lists, "per-tile Gaussian lists in depth order",
        py::call_guard<py::gil_scoped_release>());
}
