// GSTCN's per-vehicle stage (GRU encoder, GRU decoder, output layer) as one pass per vehicle.
//
// Why a kernel of our own: the stage is 2 x 25 sequential GRU steps on a [vehicles x 32] state. In
// onnxruntime (one thread, 47 us a step here) and in eager PyTorch each step is several small library
// calls; the arithmetic of a step is 2 x 120 x 32 x 96 multiply-adds, a few microseconds. Vehicles are
// independent in this stage, so each vehicle runs its whole recurrence with its state in a small local
// buffer, the weights (24 KB per GRU at 32 units) stay in the L1 cache, and the matrix-vector products and
// gates are plain loops the compiler vectorises. The caller splits the vehicles across threads.
//
// Equations: torch.nn.GRU's (gates ordered r, z, n; the n gate's hidden product inside r, "linear before
// reset"), the decoder started from the encoder's final state and fed the encoder's outputs, then the
// output layer (models/gstcn.py, GSTCN.vehicle_stage). Weights come transposed: [inputs][3H], so that the
// inner loop runs over contiguous gate rows.
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr int kMaxHidden = 128;
constexpr int kMaxInput = 256;
constexpr int kMaxOut = 16;

inline float sigmoid(float x) { return 1.0f / (1.0f + std::exp(-x)); }

// h <- GRU(x, h) for one vehicle. x [I], h [H]; wih_t [I][3H], whh_t [H][3H], b_ih [3H], b_hh [3H].
inline void gru_step(const float* x, int I, float* h, int H, const float* wih_t, const float* whh_t,
                     const float* b_ih, const float* b_hh) {
  const int G = 3 * H;
  float gi[3 * kMaxHidden], gh[3 * kMaxHidden];
  for (int j = 0; j < G; ++j) {
    gi[j] = b_ih[j];
    gh[j] = b_hh[j];
  }
  for (int k = 0; k < I; ++k) {
    const float xk = x[k];
    const float* w = wih_t + k * G;
#pragma omp simd
    for (int j = 0; j < G; ++j) gi[j] += xk * w[j];
  }
  for (int k = 0; k < H; ++k) {
    const float hk = h[k];
    const float* w = whh_t + k * G;
#pragma omp simd
    for (int j = 0; j < G; ++j) gh[j] += hk * w[j];
  }
#pragma omp simd
  for (int u = 0; u < H; ++u) {
    const float r = sigmoid(gi[u] + gh[u]);
    const float z = sigmoid(gi[H + u] + gh[H + u]);
    const float n = std::tanh(gi[2 * H + u] + r * gh[2 * H + u]);
    h[u] = (1.0f - z) * n + z * h[u];
  }
}

void check(const torch::Tensor& t, const char* name, int64_t dims) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == torch::kFloat32 && t.is_contiguous() && t.dim() == dims,
              name, ": a contiguous float32 CPU tensor of ", dims, " dimensions is needed");
}

}  // namespace

// seq [M, F, C] (scene-stage features) -> writes the raw output layer [M, F, O] into out (rows begin..end of
// both, so that threads can share one output tensor). Runs without the GIL.
void vehicle_stage(const torch::Tensor& seq, const torch::Tensor& enc_wih_t, const torch::Tensor& enc_whh_t,
                   const torch::Tensor& enc_b_ih, const torch::Tensor& enc_b_hh, const torch::Tensor& dec_wih_t,
                   const torch::Tensor& dec_whh_t, const torch::Tensor& dec_b_ih, const torch::Tensor& dec_b_hh,
                   const torch::Tensor& head_w_t, const torch::Tensor& head_b, torch::Tensor& out, int64_t begin,
                   int64_t end) {
  check(seq, "seq", 3);
  check(out, "out", 3);
  const int64_t M = seq.size(0), F = seq.size(1), C = seq.size(2);
  const int H = static_cast<int>(enc_whh_t.size(0)), O = static_cast<int>(head_b.size(0));
  TORCH_CHECK(H <= kMaxHidden && C <= kMaxInput && O <= kMaxOut, "hidden ", H, ", input ", C, ", outputs ", O,
              ": beyond this kernel's limits (", kMaxHidden, ", ", kMaxInput, ", ", kMaxOut, ")");
  TORCH_CHECK(enc_wih_t.size(0) == C && enc_wih_t.size(1) == 3 * H && dec_wih_t.size(0) == H &&
                  head_w_t.size(0) == H && head_w_t.size(1) == O,
              "weight shapes do not match the features");
  TORCH_CHECK(out.size(0) == M && out.size(1) == F && out.size(2) == O, "out must be [M, F, outputs]");
  TORCH_CHECK(0 <= begin && begin <= end && end <= M, "rows ", begin, "..", end, " outside 0..", M);
  for (const auto* t : {&enc_wih_t, &enc_whh_t, &enc_b_ih, &enc_b_hh, &dec_wih_t, &dec_whh_t, &dec_b_ih, &dec_b_hh,
                        &head_w_t, &head_b})
    TORCH_CHECK(t->scalar_type() == torch::kFloat32 && t->is_contiguous(), "weights: contiguous float32");
  const float* s = seq.data_ptr<float>();
  float* o = out.data_ptr<float>();
  const float *ewi = enc_wih_t.data_ptr<float>(), *ewh = enc_whh_t.data_ptr<float>(), *ebi = enc_b_ih.data_ptr<float>(),
              *ebh = enc_b_hh.data_ptr<float>(), *dwi = dec_wih_t.data_ptr<float>(), *dwh = dec_whh_t.data_ptr<float>(),
              *dbi = dec_b_ih.data_ptr<float>(), *dbh = dec_b_hh.data_ptr<float>(), *hw = head_w_t.data_ptr<float>(),
              *hb = head_b.data_ptr<float>();
  std::vector<float> enc(static_cast<size_t>(F) * H);
  float h[kMaxHidden];
  for (int64_t m = begin; m < end; ++m) {
    std::fill(h, h + H, 0.0f);
    const float* x = s + m * F * C;
    for (int64_t t = 0; t < F; ++t) {
      gru_step(x + t * C, static_cast<int>(C), h, H, ewi, ewh, ebi, ebh);
      std::copy(h, h + H, enc.data() + t * H);
    }
    // the decoder starts from the encoder's final state (h as it is) and reads the encoder's outputs
    float* y = o + m * F * O;
    for (int64_t t = 0; t < F; ++t) {
      gru_step(enc.data() + t * H, H, h, H, dwi, dwh, dbi, dbh);
      float acc[kMaxOut];
      for (int q = 0; q < O; ++q) acc[q] = hb[q];
      for (int u = 0; u < H; ++u)
        for (int q = 0; q < O; ++q) acc[q] += h[u] * hw[u * O + q];
      std::copy(acc, acc + O, y + t * O);
    }
  }
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("vehicle_stage", &vehicle_stage, "GSTCN's per-vehicle stage, rows begin..end (deploy/fused.py)",
        py::call_guard<py::gil_scoped_release>());
}
