// GSTCN's kernels for the fused paths (deploy/fused.py): the per-vehicle stage (GRU encoder, GRU decoder,
// output layer) as one pass per vehicle, the scene stage's spatial part (input features, embedding, graph
// convolution with the normalised weighted adjacency) as one pass per time step, the means'
// constant-velocity base (GSTCN.tail), the TDE's 3x3 convolutions (fp32 vector registers, or the AMX tile
// unit in split bf16), and the whole forward pass on a team of threads (fused_forward).
//
// Why a vehicle-stage kernel of our own: the stage is 2 x 25 sequential GRU steps on a [vehicles x 32]
// state. In onnxruntime (one thread, 47 us a step here) and in eager PyTorch each step is several small
// library calls; the arithmetic of a step is 2 x 120 x 32 x 96 multiply-adds, a few microseconds. Vehicles
// are independent in this stage, so each group of four vehicles runs its whole recurrence with its state
// in local buffers, the weights (24 KB per GRU at 32 units) in the L1 cache, the matrix-vector products as
// register-blocked vector loops. The caller splits the vehicles across threads.
//
// Equations: torch.nn.GRU's (gates ordered r, z, n; the n gate's hidden product inside r, "linear before
// reset"), the decoder started from the encoder's final state and fed the encoder's outputs, then the
// output layer (models/gstcn.py, GSTCN.vehicle_stage). Weights come transposed, [inputs][3 Hp] with each
// gate padded to Hp units (a multiple of the vector width), so that the vector loops run over gate rows.
#include <torch/extension.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <exception>
#include <functional>
#include <mutex>
#include <string>
#include <cmath>
#include <cstdlib>
#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#define GSTCN_RELAX() _mm_pause()
#else
#define GSTCN_RELAX() std::this_thread::yield()
#endif
#include <thread>
#include <sys/syscall.h>
#include <unistd.h>
#include <vector>

namespace {

constexpr int kMaxHidden = 128;
constexpr int kMaxInput = 256;
constexpr int kMaxOut = 16;
constexpr int kLanes = 16;  // floats per vector: one AVX-512 register (GCC splits it where the CPU has less)
constexpr int kRows = 4;    // vehicles stepped together, so that each weight vector loaded serves four
typedef float vf __attribute__((vector_size(kLanes * sizeof(float))));

inline float sigmoid(float x) { return 1.0f / (1.0f + std::exp(-x)); }

// g[r] = b + x[r] @ wt for R vehicles: wt [K][G] (G a multiple of kLanes, rows 64-byte aligned), b [G].
// The accumulators stay in registers over the K loop (a plain j-inner loop kept them in memory: 3x slower).
template <int R>
inline void matvec(const float* const* x, int K, const float* wt, const float* b, int G, float* const* g) {
  for (int vb = 0; vb < G; vb += kLanes) {
    vf acc[R];
    const vf bias = *reinterpret_cast<const vf*>(b + vb);
    for (int r = 0; r < R; ++r) acc[r] = bias;
    for (int k = 0; k < K; ++k) {
      const vf w = *reinterpret_cast<const vf*>(wt + static_cast<int64_t>(k) * G + vb);
      for (int r = 0; r < R; ++r) acc[r] += x[r][k] * w;
    }
    for (int r = 0; r < R; ++r) *reinterpret_cast<vf*>(g[r] + vb) = acc[r];
  }
}

#ifdef __AVX512F__
// matvec for four rows and G = 16 NV (NV <= 6; the default GRU's three gates of 32 units are 6, the graph
// convolution's 32 channels 2) with AVX-512 intrinsics: all 4 x NV accumulators at once, so that each step
// of the K loop has 4 NV independent multiply-adds (the generic form has 4 per weight vector, which leaves
// the FMA units waiting on latency), named so that GCC keeps them in registers (an array it spills).
#define GSTCN_MV_ROW(r) __m512 a##r##0 = b0, a##r##1 = b1, a##r##2 = b2, a##r##3 = b3, a##r##4 = b4, a##r##5 = b5;
#define GSTCN_MV_FMA(r)                                                  \
  {                                                                      \
    const __m512 x_ = _mm512_set1_ps(x[r][k]);                           \
    a##r##0 = _mm512_fmadd_ps(x_, w0, a##r##0);                          \
    if constexpr (NV > 1) a##r##1 = _mm512_fmadd_ps(x_, w1, a##r##1);    \
    if constexpr (NV > 2) a##r##2 = _mm512_fmadd_ps(x_, w2, a##r##2);    \
    if constexpr (NV > 3) a##r##3 = _mm512_fmadd_ps(x_, w3, a##r##3);    \
    if constexpr (NV > 4) a##r##4 = _mm512_fmadd_ps(x_, w4, a##r##4);    \
    if constexpr (NV > 5) a##r##5 = _mm512_fmadd_ps(x_, w5, a##r##5);    \
  }
#define GSTCN_MV_STORE(r)                                         \
  _mm512_store_ps(g[r], a##r##0);                                 \
  if constexpr (NV > 1) _mm512_store_ps(g[r] + 16, a##r##1);      \
  if constexpr (NV > 2) _mm512_store_ps(g[r] + 32, a##r##2);      \
  if constexpr (NV > 3) _mm512_store_ps(g[r] + 48, a##r##3);      \
  if constexpr (NV > 4) _mm512_store_ps(g[r] + 64, a##r##4);      \
  if constexpr (NV > 5) _mm512_store_ps(g[r] + 80, a##r##5);

template <int NV>
inline void matvec4(const float* const* x, int K, const float* wt, const float* b, float* const* g) {
  const __m512 z = _mm512_setzero_ps();
  const __m512 b0 = _mm512_load_ps(b), b1 = NV > 1 ? _mm512_load_ps(b + 16) : z,
               b2 = NV > 2 ? _mm512_load_ps(b + 32) : z, b3 = NV > 3 ? _mm512_load_ps(b + 48) : z,
               b4 = NV > 4 ? _mm512_load_ps(b + 64) : z, b5 = NV > 5 ? _mm512_load_ps(b + 80) : z;
  GSTCN_MV_ROW(0) GSTCN_MV_ROW(1) GSTCN_MV_ROW(2) GSTCN_MV_ROW(3)
  for (int k = 0; k < K; ++k) {
    const float* w = wt + static_cast<int64_t>(k) * NV * kLanes;
    const __m512 w0 = _mm512_load_ps(w), w1 = NV > 1 ? _mm512_load_ps(w + 16) : z,
                 w2 = NV > 2 ? _mm512_load_ps(w + 32) : z, w3 = NV > 3 ? _mm512_load_ps(w + 48) : z,
                 w4 = NV > 4 ? _mm512_load_ps(w + 64) : z, w5 = NV > 5 ? _mm512_load_ps(w + 80) : z;
    GSTCN_MV_FMA(0) GSTCN_MV_FMA(1) GSTCN_MV_FMA(2) GSTCN_MV_FMA(3)
  }
  GSTCN_MV_STORE(0) GSTCN_MV_STORE(1) GSTCN_MV_STORE(2) GSTCN_MV_STORE(3)
}
#undef GSTCN_MV_ROW
#undef GSTCN_MV_FMA
#undef GSTCN_MV_STORE
#endif

// g[r] = b + x[r] @ wt for R rows: four rows and up to 6 vectors on the intrinsics above where the CPU has
// AVX-512, the generic matvec otherwise.
template <int R>
inline void products(const float* const* x, int K, const float* wt, const float* b, int G, float* const* g) {
#ifdef __AVX512F__
  if constexpr (R == 4) {
    switch (G / kLanes) {
      case 1: matvec4<1>(x, K, wt, b, g); return;
      case 2: matvec4<2>(x, K, wt, b, g); return;
      case 3: matvec4<3>(x, K, wt, b, g); return;
      case 4: matvec4<4>(x, K, wt, b, g); return;
      case 5: matvec4<5>(x, K, wt, b, g); return;
      case 6: matvec4<6>(x, K, wt, b, g); return;
      default: break;
    }
  }
#endif
  matvec<R>(x, K, wt, b, G, g);
}

#ifdef __AVX512F__
// exp(K x) for S vectors of 16 floats side by side, inline (K = -1 for the sigmoids' exp(-x), 2 for tanh's
// exp(2x), folded into the constants instead of an extra operation): K x = n ln 2 + f with n = round(K x /
// ln 2) and f in [-ln2/2, ln2/2]; with g = f / K = x - n ln2 / K (ln 2 / K in two parts, Cody-Waite: both
// exact multiples of n), e^f = 1 + sum_j c_j K^j g^j, c_j a degree-5 minimax fit of e^f's relative error
// on [-ln2/2, ln2/2] (4.3e-7, a few float roundings; the Taylor polynomial needs degree 7 for 2e-7); 2^n by
// vscalefps. x is first clamped to |K x| <= 88, so that exp(K x) stays finite (the reciprocal's Newton
// step would make inf * 0 = NaN of an inf) and a huge |x| cannot break the range reduction. Each step is
// done for all S vectors before the next: one exp is a chain of ~10 dependent operations, and the S chains
// side by side keep the vector units busy (one vector at a time waited on its chain). The library's vector
// exp is a call per vector; the GRU's gates make 3 exps per unit and step, as much time as their products.
template <int K, int S>
inline void exp_k16(__m512 (&x)[S]) {
  constexpr float kMax = 88.0f / (K < 0 ? -K : K), k = static_cast<float>(K);
  __m512 n[S];
  for (int i = 0; i < S; ++i) {
    // (constant first: min / max return their second operand when one is NaN, so a NaN stays NaN - as
    // written; -ffast-math lets the compiler drop that, and a NaN input's NaN outputs are tested for the
    // whole pass instead: tests/test_deploy.py, test_fused_paths_pass_a_nan_on_as_eager_does)
    x[i] = _mm512_max_ps(_mm512_set1_ps(-kMax), _mm512_min_ps(_mm512_set1_ps(kMax), x[i]));
    n[i] = _mm512_roundscale_ps(_mm512_mul_ps(x[i], _mm512_set1_ps(k * 1.44269504f)), _MM_FROUND_TO_NEAREST_INT);
  }
  for (int i = 0; i < S; ++i) x[i] = _mm512_fnmadd_ps(n[i], _mm512_set1_ps(0.693145752f / k), x[i]);
  for (int i = 0; i < S; ++i) x[i] = _mm512_fnmadd_ps(n[i], _mm512_set1_ps(1.42860677e-6f / k), x[i]);  // g
  constexpr float c[6] = {1.0f, 0.99999374f * k, 0.49999374f * k * k, 0.16687655f * k * k * k,
                          0.041875273f * k * k * k * k, 0.006953325f * k * k * k * k * k};
  __m512 p[S];
  for (int i = 0; i < S; ++i) p[i] = _mm512_fmadd_ps(_mm512_set1_ps(c[5]), x[i], _mm512_set1_ps(c[4]));
  for (int j = 3; j >= 0; --j)
    for (int i = 0; i < S; ++i) p[i] = _mm512_fmadd_ps(p[i], x[i], _mm512_set1_ps(c[j]));
  for (int i = 0; i < S; ++i) x[i] = _mm512_scalef_ps(p[i], n[i]);
}

// 1 / d for 16 floats: the 14-bit reciprocal estimate and one Newton step (about 2^-28, below float's
// rounding), instead of a division (a quarter of the throughput).
inline __m512 reciprocal16(__m512 d) {
  const __m512 r = _mm512_rcp14_ps(d);
  return _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0f)));
}

// The GRU's gates (gru_step's portable loop below, with exp_k16 and reciprocal16) for `rows` vehicles: gi,
// gh their input and hidden products (biases included; row r at gi + r * ldg, gates laid out [r | z | n],
// each Hp wide), h [Hp] at h + r * ldh; r = sigmoid(i_r + h_r), z = sigmoid(i_z + h_z), n = tanh(i_n + r
// h_n) = 1 - 2 / (exp(2a) + 1), h = (1 - z) n + z h. The rows' 16-unit vectors ("slots") go S at a time
// through each step (exp_k16), the rest one at a time.
template <int S>
inline void gate_slots(const float* gi, const float* gh, float* h, int64_t ldg, int64_t ldh, int Hp, int s0) {
  const __m512 one = _mm512_set1_ps(1.0f), two = _mm512_set1_ps(2.0f);
  const int per = Hp / kLanes;
  const float *ig[S], *hg[S];
  float* hs[S];
  for (int i = 0; i < S; ++i) {
    const int r = (s0 + i) / per, u = (s0 + i) % per * kLanes;
    ig[i] = gi + r * ldg + u;
    hg[i] = gh + r * ldg + u;
    hs[i] = h + r * ldh + u;
  }
  __m512 rz[2 * S], a[S];
  for (int i = 0; i < S; ++i) {
    rz[i] = _mm512_add_ps(_mm512_load_ps(ig[i]), _mm512_load_ps(hg[i]));
    rz[S + i] = _mm512_add_ps(_mm512_load_ps(ig[i] + Hp), _mm512_load_ps(hg[i] + Hp));
  }
  exp_k16<-1>(rz);
  for (int i = 0; i < 2 * S; ++i) rz[i] = reciprocal16(_mm512_add_ps(one, rz[i]));
  for (int i = 0; i < S; ++i) a[i] = _mm512_fmadd_ps(rz[i], _mm512_load_ps(hg[i] + 2 * Hp), _mm512_load_ps(ig[i] + 2 * Hp));
  exp_k16<2>(a);
  for (int i = 0; i < S; ++i) {
    const __m512 n = _mm512_fnmadd_ps(two, reciprocal16(_mm512_add_ps(a[i], one)), one);
    _mm512_store_ps(hs[i], _mm512_fmadd_ps(rz[S + i], _mm512_sub_ps(_mm512_load_ps(hs[i]), n), n));  // (1-z) n + z h
  }
}

constexpr int kSlots = 4;  // 8 sigmoid and 4 tanh chains side by side (1, 2, 4, 6 measured: 4 the fastest)

inline void gates_rows(const float* gi, const float* gh, float* h, int64_t ldg, int64_t ldh, int rows, int Hp) {
  const int slots = rows * (Hp / kLanes);
  int s0 = 0;
  for (; s0 + kSlots <= slots; s0 += kSlots) gate_slots<kSlots>(gi, gh, h, ldg, ldh, Hp, s0);
  for (; s0 < slots; ++s0) gate_slots<1>(gi, gh, h, ldg, ldh, Hp, s0);
}
#endif

// One GRU step for R vehicles: h[r] <- GRU(x[r], h[r]). Gates laid out [r | z | n], each padded to Hp
// units with zero weights (a padded unit stays 0: r = z = 1/2, n = tanh(0) = 0).
template <int R>
inline void gru_step(const float* const* x, int K, float (*h)[kMaxHidden], int H, int Hp, const float* wih_t,
                     const float* whh_t, const float* b_ih, const float* b_hh) {
  alignas(64) float gi[R][3 * kMaxHidden], gh[R][3 * kMaxHidden];
  const float* hp[R];
  float *gip[R], *ghp[R];
  for (int r = 0; r < R; ++r) {
    hp[r] = h[r];
    gip[r] = gi[r];
    ghp[r] = gh[r];
  }
  products<R>(x, K, wih_t, b_ih, 3 * Hp, gip);
  products<R>(hp, H, whh_t, b_hh, 3 * Hp, ghp);
#ifdef __AVX512F__
  gates_rows(gi[0], gh[0], h[0], 3 * kMaxHidden, kMaxHidden, R, Hp);
  return;
#endif
  for (int r = 0; r < R; ++r) {
    float* hr = h[r];
    const float *ir = gi[r], *hr_g = gh[r];
#pragma omp simd simdlen(kLanes)  // the 16-lane vector exp / tanh (GCC picks 8 lanes otherwise)
    for (int u = 0; u < Hp; ++u) {
      const float rg = sigmoid(ir[u] + hr_g[u]);
      const float z = sigmoid(ir[Hp + u] + hr_g[Hp + u]);
      // tanh(a) = 1 - 2 / (exp(2a) + 1): one vector exp instead of the dearer vector tanh (exp's overflow
      // to inf gives 1, its underflow -1)
      const float n = 1.0f - 2.0f / (std::exp(2.0f * (ir[2 * Hp + u] + rg * hr_g[2 * Hp + u])) + 1.0f);
      hr[u] = (1.0f - z) * n + z * hr[u];
    }
  }
}

// The output layer for R vehicles: y_r = hb + h_r @ hw, with the outputs along a vector (hw [H][kMaxOut],
// hb [kMaxOut] padded with zeros); h_r at h + r * ldh, vehicle r's outputs written at y + r * ldy, the
// first `rows` vehicles. The R sums side by side in the u loop (one vehicle at a time, each step of its
// chain of H multiply-adds waited on the previous one).
template <int R>
inline void output_layer(const float* h, int64_t ldh, int H, const float* hw, const float* hb, int O, float* y,
                         int64_t ldy, int rows = R) {
  vf acc[R];
  for (int r = 0; r < R; ++r) acc[r] = *reinterpret_cast<const vf*>(hb);
  for (int u = 0; u < H; ++u) {
    const vf w = *reinterpret_cast<const vf*>(hw + u * kMaxOut);
    for (int r = 0; r < R; ++r) acc[r] += h[r * ldh + u] * w;
  }
  for (int r = 0; r < rows; ++r)
    for (int q = 0; q < O; ++q) y[r * ldy + q] = acc[r][q];
}

static_assert(kMaxOut == kLanes, "the output layer runs on one vector of outputs");

// The output layer's weights padded to a vector of outputs (output_layer's hw, hb), from head_w_t [H][O]
// and head_b [O].
struct PaddedHead {
  alignas(64) float hw[kMaxHidden * kMaxOut] = {}, hb[kMaxOut] = {};
  PaddedHead(const torch::Tensor& head_w_t, const torch::Tensor& head_b) {
    const int64_t H = head_w_t.size(0), O = head_b.size(0);
    for (int64_t u = 0; u < H; ++u)
      for (int64_t q = 0; q < O; ++q) hw[u * kMaxOut + q] = head_w_t.data_ptr<float>()[u * O + q];
    for (int64_t q = 0; q < O; ++q) hb[q] = head_b.data_ptr<float>()[q];
  }
};

struct GruWeights {
  const float *wih_t, *whh_t, *b_ih, *b_hh;
};

// Vehicles m0 .. m0 + R - 1: encoder over the F steps from h = 0, decoder from the encoder's final state
// fed the encoder's outputs, output layer -> y [R][F][O].
template <int R>
void vehicles(const float* seq, int64_t m0, int64_t F, int C, int H, int Hp, const GruWeights& e, const GruWeights& d,
              const float* hw, const float* hb, int O, float* out) {
  alignas(64) float h[R][kMaxHidden];
  for (int r = 0; r < R; ++r) std::fill(h[r], h[r] + Hp, 0.0f);
  std::vector<float> enc(static_cast<size_t>(R) * F * Hp);
  const float* x[R];
  for (int64_t t = 0; t < F; ++t) {
    for (int r = 0; r < R; ++r) x[r] = seq + ((m0 + r) * F + t) * C;
    gru_step<R>(x, C, h, H, Hp, e.wih_t, e.whh_t, e.b_ih, e.b_hh);
    for (int r = 0; r < R; ++r) std::copy(h[r], h[r] + Hp, enc.data() + (r * F + t) * Hp);
  }
  for (int64_t t = 0; t < F; ++t) {
    for (int r = 0; r < R; ++r) x[r] = enc.data() + (r * F + t) * Hp;
    gru_step<R>(x, H, h, H, Hp, d.wih_t, d.whh_t, d.b_ih, d.b_hh);
    output_layer<R>(h[0], kMaxHidden, H, hw, hb, O, out + (m0 * F + t) * O, F * O);
  }
}

// A 64-byte aligned scratch buffer of n floats (zeroed), for the vector loads.
struct Aligned {
  float* p;
  explicit Aligned(int64_t n) {
    const size_t bytes = ((static_cast<size_t>(n) * sizeof(float) + 63) / 64) * 64;
    p = static_cast<float*>(std::aligned_alloc(64, bytes ? bytes : 64));
    TORCH_CHECK(p != nullptr, "out of memory");
    std::fill(p, p + n, 0.0f);
  }
  ~Aligned() { std::free(p); }
  Aligned(const Aligned&) = delete;
  Aligned& operator=(const Aligned&) = delete;
};

// ax[i] = inv[i] * sum_j a[i][j] * y[j] for all N rows, y [N][Cp] (Cp a multiple of kLanes), ax [N][Cp]:
// the graph convolution's product, four rows at a time through matvec.
void aggregate(const float* a, const float* y, const float* zeros, int64_t N, int Cp, float* ax) {
  int64_t i = 0;
  for (; i + kRows <= N; i += kRows) {
    const float* rows[kRows];
    float* outs[kRows];
    for (int r = 0; r < kRows; ++r) {
      rows[r] = a + (i + r) * N;
      outs[r] = ax + (i + r) * Cp;
    }
    products<kRows>(rows, static_cast<int>(N), y, zeros, Cp, outs);
  }
  for (; i < N; ++i) {
    const float* rows[1] = {a + i * N};
    float* outs[1] = {ax + i * Cp};
    matvec<1>(rows, static_cast<int>(N), y, zeros, Cp, outs);
  }
}

void check(const torch::Tensor& t, const char* name, int64_t dims) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == torch::kFloat32 && t.is_contiguous() && t.dim() == dims,
              name, ": a contiguous float32 CPU tensor of ", dims, " dimensions is needed");
}

// hist [B, N, T >= min_steps, 2] float32, hist_mask [B, N, T] and veh_mask [B, N] contiguous bool, all CPU.
void check_scene(const torch::Tensor& hist, const torch::Tensor& hist_mask, const torch::Tensor& veh_mask,
                 int64_t min_steps) {
  check(hist, "hist", 4);
  const int64_t B = hist.size(0), N = hist.size(1), T = hist.size(2);
  TORCH_CHECK(T >= min_steps && hist.size(3) == 2 && hist_mask.device().is_cpu() && veh_mask.device().is_cpu() &&
                  hist_mask.scalar_type() == torch::kBool && hist_mask.is_contiguous() && hist_mask.dim() == 3 &&
                  hist_mask.size(0) == B && hist_mask.size(1) == N && hist_mask.size(2) == T &&
                  veh_mask.scalar_type() == torch::kBool && veh_mask.is_contiguous() && veh_mask.dim() == 2 &&
                  veh_mask.size(0) == B && veh_mask.size(1) == N,
              "hist [B, N, T >= ", min_steps, ", 2], hist_mask [B, N, T] and veh_mask [B, N] (contiguous bool) "
              "do not match");
}

// y[c] = b[c] + sum_k w[c][k] x[k] over N vehicles (a 1x1 convolution, channel-major): x [K][N], y [C][N].
void pointwise(const float* w, const float* b, const float* x, int64_t K, int64_t C, int64_t N, float* y) {
  for (int64_t c = 0; c < C; ++c) {
    float* yc = y + c * N;
    for (int64_t i = 0; i < N; ++i) yc[i] = b[c];
    for (int64_t k = 0; k < K; ++k) {
      const float wk = w[c * K + k];
      const float* xk = x + k * N;
#pragma omp simd
      for (int64_t i = 0; i < N; ++i) yc[i] += wk * xk[i];
    }
  }
}

}  // namespace

// seq [M, F, C] (scene-stage features) -> writes the raw output layer [M, F, O] into out, rows begin..end
// (threads share one output tensor). GRU weights come transposed and gate-padded (deploy/fused.py,
// _gate_padded): wih_t [C][3 Hp], whh_t [H][3 Hp], biases [3 Hp]; head_w_t [H][O]. Runs without the GIL.
void vehicle_stage(const torch::Tensor& seq, const torch::Tensor& enc_wih_t, const torch::Tensor& enc_whh_t,
                   const torch::Tensor& enc_b_ih, const torch::Tensor& enc_b_hh, const torch::Tensor& dec_wih_t,
                   const torch::Tensor& dec_whh_t, const torch::Tensor& dec_b_ih, const torch::Tensor& dec_b_hh,
                   const torch::Tensor& head_w_t, const torch::Tensor& head_b, torch::Tensor& out, int64_t begin,
                   int64_t end) {
  check(seq, "seq", 3);
  check(out, "out", 3);
  const int64_t M = seq.size(0), F = seq.size(1), C = seq.size(2);
  const int H = static_cast<int>(enc_whh_t.size(0)), Hp = static_cast<int>(enc_whh_t.size(1) / 3);
  const int O = static_cast<int>(head_b.size(0));
  TORCH_CHECK(Hp % kLanes == 0 && Hp >= H && Hp <= kMaxHidden && C <= kMaxInput && O <= kMaxOut, "hidden ", H,
              " (padded ", Hp, "), input ", C, ", outputs ", O, ": beyond this kernel's limits");
  TORCH_CHECK(enc_whh_t.size(1) % 3 == 0 && enc_wih_t.size(0) == C && enc_wih_t.size(1) == 3 * Hp &&
                  dec_wih_t.size(0) == H && dec_wih_t.size(1) == 3 * Hp && dec_whh_t.size(0) == H &&
                  dec_whh_t.size(1) == 3 * Hp && head_w_t.size(0) == H && head_w_t.size(1) == O,
              "weight shapes do not match the features");
  for (const auto* b : {&enc_b_ih, &enc_b_hh, &dec_b_ih, &dec_b_hh})
    TORCH_CHECK(b->dim() == 1 && b->size(0) == 3 * Hp, "GRU biases must hold 3 x ", Hp, " values");
  TORCH_CHECK(out.size(0) == M && out.size(1) == F && out.size(2) == O, "out must be [M, F, outputs]");
  TORCH_CHECK(0 <= begin && begin <= end && end <= M, "rows ", begin, "..", end, " outside 0..", M);
  for (const auto* t : {&enc_wih_t, &enc_whh_t, &enc_b_ih, &enc_b_hh, &dec_wih_t, &dec_whh_t, &dec_b_ih, &dec_b_hh,
                        &head_w_t, &head_b})
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == torch::kFloat32 && t->is_contiguous(),
                "weights: contiguous float32 CPU tensors");
  for (const auto* t : {&enc_wih_t, &enc_whh_t, &enc_b_ih, &enc_b_hh, &dec_wih_t, &dec_whh_t, &dec_b_ih, &dec_b_hh})
    TORCH_CHECK(reinterpret_cast<uintptr_t>(t->data_ptr()) % 64 == 0, "GRU weights: 64-byte aligned (vector loads)");
  const GruWeights e{enc_wih_t.data_ptr<float>(), enc_whh_t.data_ptr<float>(), enc_b_ih.data_ptr<float>(),
                     enc_b_hh.data_ptr<float>()};
  const GruWeights d{dec_wih_t.data_ptr<float>(), dec_whh_t.data_ptr<float>(), dec_b_ih.data_ptr<float>(),
                     dec_b_hh.data_ptr<float>()};
  const PaddedHead head(head_w_t, head_b);
  const float* s = seq.data_ptr<float>();
  float* o = out.data_ptr<float>();
  const int c = static_cast<int>(C);
  int64_t m = begin;
  for (; m + kRows <= end; m += kRows) vehicles<kRows>(s, m, F, c, H, Hp, e, d, head.hw, head.hb, O, o);
  for (; m < end; ++m) vehicles<1>(s, m, F, c, H, Hp, e, d, head.hw, head.hb, O, o);
}

// ---------------------------------------------------------------------------------------- spatial part
// GSTCN.spatial_stage for the time steps (b, t) with begin <= b * T + t < end: input features (displacement
// and/or position, observed flag), 1x1 embedding, then per graph-convolution layer
// x <- PReLU(W (Lambda^-1/2 A_hat Lambda^-1/2 x) + b) * keep, A_hat from the positions at that step
// (models/gstcn.py, _weights). Written into out [B, T, C, N].
enum Inputs { kDisplacement = 0, kPosition = 1, kBoth = 2 };
enum Adjacency { kReciprocal = 0, kDistance = 1, kOnes = 2 };

#ifdef __AVX512F__
// 1 / sqrt(x) for 16 floats > 0: the 14-bit estimate and one Newton step (about 2^-27), instead of a square
// root and a division, each a fraction of the throughput (the spatial stage 161 -> 155 us on two threads).
inline __m512 rsqrt16(__m512 x) {
  const __m512 r = _mm512_rsqrt14_ps(x);
  const __m512 hx = _mm512_mul_ps(x, _mm512_set1_ps(0.5f));
  return _mm512_mul_ps(r, _mm512_fnmadd_ps(_mm512_mul_ps(hx, r), r, _mm512_set1_ps(1.5f)));  // r (1.5 - x r^2 / 2)
}

// Row i of the reciprocal-distance A_hat (1 on the diagonal, 1 / max(d, min_distance) off it, 0 where
// either vehicle is absent) into ai [N]; returns the row's degree (its sum).
inline float reciprocal_row(const float* px, const float* py, const float* valid, int64_t N, int64_t i, float md2,
                            float* ai) {
  const __m512 xi = _mm512_set1_ps(px[i]), yi = _mm512_set1_ps(py[i]), vi = _mm512_set1_ps(valid[i]);
  const __m512 floor2 = _mm512_set1_ps(md2), one = _mm512_set1_ps(1.0f);
  const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
  __m512 deg = _mm512_setzero_ps();
  for (int64_t j = 0; j < N; j += kLanes) {
    const __mmask16 m = N - j >= kLanes ? 0xFFFF : static_cast<__mmask16>((1u << (N - j)) - 1);
    const __m512 dx = _mm512_sub_ps(xi, _mm512_maskz_loadu_ps(m, px + j));
    const __m512 dy = _mm512_sub_ps(yi, _mm512_maskz_loadu_ps(m, py + j));
    __m512 w = rsqrt16(_mm512_max_ps(floor2, _mm512_fmadd_ps(dx, dx, _mm512_mul_ps(dy, dy))));
    const __mmask16 self = _mm512_cmpeq_epi32_mask(_mm512_add_epi32(lane, _mm512_set1_epi32(static_cast<int>(j))),
                                                   _mm512_set1_epi32(static_cast<int>(i)));
    w = _mm512_mul_ps(_mm512_mul_ps(_mm512_mask_mov_ps(w, self, one), vi), _mm512_maskz_loadu_ps(m, valid + j));
    _mm512_mask_storeu_ps(ai + j, m, w);
    deg = _mm512_add_ps(deg, w);  // the lanes past N are 0 (valid loaded as 0 there)
  }
  return _mm512_reduce_add_ps(deg);
}
#endif

void spatial_stage(const torch::Tensor& hist, const torch::Tensor& hist_mask, const torch::Tensor& veh_mask,
                   const torch::Tensor& embed_w, const torch::Tensor& embed_b, const torch::Tensor& gcn_w,
                   const torch::Tensor& gcn_b, const torch::Tensor& prelu, int64_t inputs, bool observed,
                   double pos_scale, bool use_gcn, int64_t adjacency, double min_distance, torch::Tensor& out,
                   int64_t begin, int64_t end) {
  check_scene(hist, hist_mask, veh_mask, 1);
  check(out, "out", 4);
  const int64_t B = hist.size(0), N = hist.size(1), T = hist.size(2);
  TORCH_CHECK(embed_w.dim() == 2 && gcn_w.dim() == 3, "embed_w [C, inputs], gcn_w [layers, C, C]");
  const int64_t C = embed_w.size(0), Cin = embed_w.size(1), L = gcn_w.size(0);
  TORCH_CHECK(embed_b.numel() == C && gcn_w.size(1) == C && gcn_w.size(2) == C && gcn_b.dim() == 2 &&
                  gcn_b.size(0) == L && gcn_b.size(1) == C && prelu.numel() == L,
              "embedding / graph-convolution weights do not match ", C, " channels and ", L, " layers");
  TORCH_CHECK(min_distance > 0, "min_distance must be positive (the reciprocal weight of coincident vehicles)");
  const int64_t want_in = (inputs == kBoth ? 4 : 2) + (observed ? 1 : 0);
  TORCH_CHECK(Cin == want_in, "embedding reads ", Cin, " inputs, the options give ", want_in);
  TORCH_CHECK(out.size(0) == B && out.size(1) == T && out.size(2) == C && out.size(3) == N, "out must be [B, T, C, N]");
  TORCH_CHECK(0 <= begin && begin <= end && end <= B * T, "steps ", begin, "..", end, " outside 0..", B * T);
  for (const auto* t : {&embed_w, &embed_b, &gcn_w, &gcn_b, &prelu})
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == torch::kFloat32 && t->is_contiguous(),
                "weights: contiguous float32 CPU tensors");
  const float* h = hist.data_ptr<float>();
  const bool* hm = hist_mask.data_ptr<bool>();
  const bool* vm = veh_mask.data_ptr<bool>();
  const float *ew = embed_w.data_ptr<float>(), *eb = embed_b.data_ptr<float>(), *gw = gcn_w.data_ptr<float>(),
              *gb = gcn_b.data_ptr<float>(), *pa = prelu.data_ptr<float>();
  float* o = out.data_ptr<float>();
  const float inv_scale = static_cast<float>(1.0 / pos_scale);
  const float md2 = static_cast<float>(min_distance * min_distance);
  std::vector<float> feat(Cin * N), x(C * N), a(N * N), inv(N), keep(N), valid(N), px(N), py(N);
  const int Cp = static_cast<int>((C + kLanes - 1) / kLanes * kLanes);
  Aligned yt(N * Cp), axt(N * Cp), xv(N * Cp), zeros(Cp);  // vehicle-major [N][Cp] copies for the products
  // the graph convolutions' 1x1 weights transposed and padded for products(): [L][C inputs][Cp], [L][Cp]
  Aligned gwt(std::max<int64_t>(L, 1) * C * Cp), gbp(std::max<int64_t>(L, 1) * Cp);
  for (int64_t l = 0; l < L; ++l)
    for (int64_t c = 0; c < C; ++c) {
      gbp.p[l * Cp + c] = gb[l * C + c];
      for (int64_t k = 0; k < C; ++k) gwt.p[(l * C + k) * Cp + c] = gw[(l * C + c) * C + k];
    }
  for (int64_t bt = begin; bt < end; ++bt) {
    const int64_t b = bt / T, t = bt % T;
    for (int64_t i = 0; i < N; ++i) {
      const float* p = h + ((b * N + i) * T + t) * 2;
      const float* q = t > 0 ? p - 2 : p;  // the displacement is 0 at the first point
      int64_t k = 0;
      if (inputs != kPosition) {
        feat[k++ * N + i] = p[0] - q[0];
        feat[k++ * N + i] = p[1] - q[1];
      }
      if (inputs != kDisplacement) {
        feat[k++ * N + i] = p[0] * inv_scale;
        feat[k++ * N + i] = p[1] * inv_scale;
      }
      const bool seen = hm[(b * N + i) * T + t];
      if (observed) feat[k++ * N + i] = seen ? 1.0f : 0.0f;
      keep[i] = vm[b * N + i] ? 1.0f : 0.0f;
      valid[i] = (seen && vm[b * N + i]) ? 1.0f : 0.0f;
      px[i] = p[0];
      py[i] = p[1];
    }
    // embedding (1x1 convolution) * keep
    pointwise(ew, eb, feat.data(), Cin, C, N, x.data());
    for (int64_t c = 0; c < C; ++c) {
      float* xc = x.data() + c * N;
#pragma omp simd
      for (int64_t i = 0; i < N; ++i) xc[i] *= keep[i];
    }
    if (use_gcn && L > 0) {
      // A_hat = A + I on present vehicles, its degree and Lambda^-1/2 (0 for absent ones)
      for (int64_t i = 0; i < N; ++i) {
        float* ai = a.data() + i * N;
        float deg = 0.0f;
#ifdef __AVX512F__
        if (adjacency == kReciprocal)  // the default: 16 pairs at a time, 1 / sqrt as rsqrt16
          deg = reciprocal_row(px.data(), py.data(), valid.data(), N, i, md2, ai);
        else
#endif
        {
#pragma omp simd
          for (int64_t j = 0; j < N; ++j) {
            const float dx = px[i] - px[j], dy = py[i] - py[j];
            const float d2 = dx * dx + dy * dy;
            float w = adjacency == kReciprocal ? 1.0f / std::sqrt(std::max(d2, md2))
                    : adjacency == kDistance  ? std::sqrt(d2)
                                              : 1.0f;
            ai[j] = (j == i ? 1.0f : w) * valid[i] * valid[j];
          }
          for (int64_t j = 0; j < N; ++j) deg += ai[j];
        }
        inv[i] = deg > 0.0f ? 1.0f / std::sqrt(std::max(deg, 1e-12f)) : 0.0f;
      }
      for (int64_t l = 0; l < L; ++l) {
        // ax = inv * (A_hat @ (inv * x)): y = inv * x vehicle-major, the product four vehicles at a time
        for (int64_t c = 0; c < C; ++c)
          for (int64_t j = 0; j < N; ++j) yt.p[j * Cp + c] = x[c * N + j] * inv[j];
        aggregate(a.data(), yt.p, zeros.p, N, Cp, axt.p);
        for (int64_t i = 0; i < N; ++i) {
          float* r = axt.p + i * Cp;
#pragma omp simd
          for (int c = 0; c < Cp; ++c) r[c] *= inv[i];
        }
        // 1x1 convolution vehicle-major (four vehicles at a time in registers), then PReLU and keep on
        // the way back to channel-major
        int64_t i = 0;
        for (; i + kRows <= N; i += kRows) {
          const float* rows[kRows];
          float* outs[kRows];
          for (int r = 0; r < kRows; ++r) {
            rows[r] = axt.p + (i + r) * Cp;
            outs[r] = xv.p + (i + r) * Cp;
          }
          products<kRows>(rows, static_cast<int>(C), gwt.p + l * C * Cp, gbp.p + l * Cp, Cp, outs);
        }
        for (; i < N; ++i) {
          const float* rows[1] = {axt.p + i * Cp};
          float* outs[1] = {xv.p + i * Cp};
          matvec<1>(rows, static_cast<int>(C), gwt.p + l * C * Cp, gbp.p + l * Cp, Cp, outs);
        }
        const float alpha = pa[l];
        for (int64_t c = 0; c < C; ++c)
          for (int64_t j = 0; j < N; ++j) {
            const float v = xv.p[j * Cp + c];
            x[c * N + j] = (v >= 0.0f ? v : alpha * v) * keep[j];
          }
      }
    }
    std::copy(x.begin(), x.end(), o + bt * C * N);  // out[b, t] is [C, N], contiguous at (b * T + t) * C * N
  }
}

// ---------------------------------------------------------------------------------------- the means' base
// GSTCN.tail (models/common.py, base_tail / base_velocity) for scenes begin..end: out [B*N, 3, 2], three
// points on a line through each vehicle's last position with its base velocity. own_or_neighbours false:
// the last three history points; true: the velocity over the last observed 0.4 s, else 0.2 s, else the
// reciprocal-distance weighted mean at t0 of the velocities of the scene's vehicles that have one.
void tail_stage(const torch::Tensor& hist, const torch::Tensor& hist_mask, const torch::Tensor& veh_mask,
                bool own_or_neighbours, double min_distance, torch::Tensor& out, int64_t begin, int64_t end) {
  check_scene(hist, hist_mask, veh_mask, 3);
  check(out, "out", 3);
  const int64_t B = hist.size(0), N = hist.size(1), T = hist.size(2);
  TORCH_CHECK(out.size(0) == B * N && out.size(1) == 3 && out.size(2) == 2, "out must be [B*N, 3, 2]");
  TORCH_CHECK(0 <= begin && begin <= end && end <= B, "scenes ", begin, "..", end, " outside 0..", B);
  TORCH_CHECK(min_distance > 0, "min_distance must be positive");
  const float* h = hist.data_ptr<float>();
  const bool* hm = hist_mask.data_ptr<bool>();
  const bool* vm = veh_mask.data_ptr<bool>();
  float* o = out.data_ptr<float>();
  const float md2 = static_cast<float>(min_distance * min_distance);
  std::vector<float> vx(N), vy(N), known(N), lx(N), ly(N);
  for (int64_t b = begin; b < end; ++b) {
    for (int64_t i = 0; i < N; ++i) {
      const float* p = h + (b * N + i) * T * 2;
      const bool* m = hm + (b * N + i) * T;
      const bool v = vm[b * N + i];
      lx[i] = p[(T - 1) * 2];
      ly[i] = p[(T - 1) * 2 + 1];
      if (!own_or_neighbours) {  // the last three points as they are
        std::copy(p + (T - 3) * 2, p + T * 2, o + (b * N + i) * 6);
        continue;
      }
      const bool has4 = v && m[T - 1] && m[T - 3], has2 = v && m[T - 1] && m[T - 2];
      if (has4) {
        vx[i] = (lx[i] - p[(T - 3) * 2]) / 2.0f;
        vy[i] = (ly[i] - p[(T - 3) * 2 + 1]) / 2.0f;
      } else {
        vx[i] = lx[i] - p[(T - 2) * 2];
        vy[i] = ly[i] - p[(T - 2) * 2 + 1];
      }
      known[i] = (has4 || has2) ? 1.0f : 0.0f;
    }
    if (!own_or_neighbours) continue;
    for (int64_t i = 0; i < N; ++i) {
      float ux = vx[i], uy = vy[i];
      if (known[i] == 0.0f) {  // the neighbours' weighted velocity (0 if none has one)
        float tx = 0.0f, ty = 0.0f, ws = 0.0f;
        for (int64_t j = 0; j < N; ++j) {
          const float dx = lx[i] - lx[j], dy = ly[i] - ly[j];
          const float w = known[j] / std::sqrt(std::max(dx * dx + dy * dy, md2));
          tx += w * vx[j] * known[j];
          ty += w * vy[j] * known[j];
          ws += w;
        }
        ws = std::max(ws, 1e-12f);
        ux = tx / ws;
        uy = ty / ws;
      }
      float* q = o + (b * N + i) * 6;
      q[0] = lx[i] - 2.0f * ux;
      q[1] = ly[i] - 2.0f * uy;
      q[2] = lx[i] - ux;
      q[3] = ly[i] - uy;
      q[4] = lx[i];
      q[5] = ly[i];
    }
  }
}

// models/common.py to_params for rows begin..end: raw output layer [M, F, 5] and tail [M, 3, 2] ->
// params [M, F, 5]: means from the last point (+ the constant velocity of the tail's first and last point
// with cv_residual) plus raw * pos_scale, sigma = exp(clamp(raw, -6, 6)), rho = 0.999 tanh(raw). In the
// kernel rather than PyTorch: the element-wise PyTorch operators would wake its thread pool, whose threads
// then spin on the cores the kernels' threads need.
void params_stage(const torch::Tensor& raw, const torch::Tensor& tail, bool cv_residual, double pos_scale,
                  torch::Tensor& out, int64_t begin, int64_t end) {
  check(raw, "raw", 3);
  check(tail, "tail", 3);
  check(out, "out", 3);
  const int64_t M = raw.size(0), F = raw.size(1);
  TORCH_CHECK(raw.size(2) == 5 && out.size(0) == M && out.size(1) == F && out.size(2) == 5 && tail.size(0) == M &&
                  tail.size(1) == 3 && tail.size(2) == 2,
              "raw [M, F, 5], tail [M, 3, 2] and out [M, F, 5] do not match");
  TORCH_CHECK(0 <= begin && begin <= end && end <= M, "rows ", begin, "..", end, " outside 0..", M);
  const float *r = raw.data_ptr<float>(), *tl = tail.data_ptr<float>();
  float* o = out.data_ptr<float>();
  const float ps = static_cast<float>(pos_scale);
  for (int64_t m = begin; m < end; ++m) {
    const float* q = tl + m * 6;
    const float vx = cv_residual ? (q[4] - q[0]) / 2.0f : 0.0f, vy = cv_residual ? (q[5] - q[1]) / 2.0f : 0.0f;
    for (int64_t t = 0; t < F; ++t) {
      const float* a = r + (m * F + t) * 5;
      float* y = o + (m * F + t) * 5;
      const float step = static_cast<float>(t + 1);
      y[0] = q[4] + a[0] * ps + vx * step;
      y[1] = q[5] + a[1] * ps + vy * step;
      y[2] = std::exp(std::min(std::max(a[2], -6.0f), 6.0f));
      y[3] = std::exp(std::min(std::max(a[3], -6.0f), 6.0f));
      y[4] = std::tanh(a[4]) * 0.999f;
    }
  }
}

// ---------------------------------------------------------------------------------------- the TDE
// GSTCN.temporal_stage: L layers of 3x3 convolutions (padding 1) over the [C x N] plane with the time steps as
// channels (T -> F, then F -> F), y = PReLU(conv(x)) * keep, x <- y for the first layer and x + y after
// (models/gstcn.py, GSTCN.temporal). onnxruntime runs these as im2col + matrix product at about a third of
// this CPU's matrix-product rate (the product is only F = 25 rows high); here each output row of the plane
// is computed directly, the vehicles along the vector lanes and five output channels x four vectors of
// vehicles in registers (20 accumulators, 9 loads per 20 multiply-adds), the weights as broadcast scalars.
//
// Planes are stored padded, [channels][C + 2][W] with a zero border (row 0, row C + 1, column 0 and every
// column past N), so the nine taps are plain unaligned vector loads at column offsets 0, 1, 2.

// The work of one call is shared by `parts` threads that meet at a spinning barrier between stages and
// layers (each TDE layer reads its neighbours' rows of the previous one). Spinning rather than sleeping:
// on these machines waking a sleeping thread costs about 0.1 ms, a third of a stage. A thread that fails
// breaks the barrier, so that the others raise instead of waiting for it forever.
struct SpinBarrier {
  std::atomic<int> waiting{0};
  std::atomic<int> generation{0};
  std::atomic<bool> broken{false};
  int parts = 1;
  explicit SpinBarrier(int n) : parts(n) {}
  void wait() {
    if (parts <= 1) return;
    const int gen = generation.load(std::memory_order_acquire);
    if (waiting.fetch_add(1, std::memory_order_acq_rel) + 1 == parts) {
      waiting.store(0, std::memory_order_relaxed);
      generation.fetch_add(1, std::memory_order_acq_rel);
      return;
    }
    for (int spins = 0; generation.load(std::memory_order_acquire) == gen; ++spins) {
      TORCH_CHECK(!broken.load(std::memory_order_acquire), "another thread of this call failed");  // Team::kBroken
      if (spins > 2000) std::this_thread::yield();  // a thread that is not running yet: give it the core
    }
  }
  void abort() { broken.store(true, std::memory_order_release); }
};

typedef float vfu __attribute__((vector_size(kLanes * sizeof(float)), aligned(4)));  // unaligned loads

constexpr int kTdeVectors = 4;   // vectors of vehicles per block
constexpr int kTdeChannels = 5;  // output channels per block: 5 x 4 accumulators + 4 inputs + 1 weight

// The three column taps of one input row: acc[k][v] += w[dn][k] * row[v vectors + dn], w [3][Fo] (the
// portable form's inner loop, shared by the direct TDE and the Winograd products).
template <int CO, int NV>
inline void tde_taps(const float* row, const float* w, int Fo, vf (&acc)[CO][NV]) {
  for (int dn = 0; dn < 3; ++dn) {
    vf x[NV];
    for (int v = 0; v < NV; ++v) x[v] = *reinterpret_cast<const vfu*>(row + v * kLanes + dn);
    for (int k = 0; k < CO; ++k) {
      const float wk = w[dn * Fo + k];
      for (int v = 0; v < NV; ++v) acc[k][v] += wk * x[v];
    }
  }
}

// Output row c, output channels co0 .. co0 + CO - 1, vehicle vectors v0 .. v0 + NV - 1 of one layer, the
// portable form (GCC's vector extension). in: padded input planes [Cin][C + 2][W]; wt [Cin][3][3][Fo];
// res: the residual planes (or nullptr); out: padded output planes [Fo][C + 2][W]; keep [W] (1 for a
// present vehicle, 0 past N).
template <int CO, int NV>
inline void tde_block(const float* in, int Cin, int64_t plane, int W, const float* wt, int Fo, const float* bias,
                      float alpha, const float* keep, const float* res, float* out, int c, int co0, int v0) {
  vf acc[CO][NV];
  for (int k = 0; k < CO; ++k)
    for (int v = 0; v < NV; ++v) acc[k][v] = vf{} + bias[co0 + k];
  for (int ci = 0; ci < Cin; ++ci) {
    for (int dc = 0; dc < 3; ++dc) {
      const float* row = in + ci * plane + static_cast<int64_t>(c + dc) * W + static_cast<int64_t>(v0) * kLanes;
      tde_taps<CO, NV>(row, wt + ((ci * 3 + dc) * 3) * Fo + co0, Fo, acc);
    }
  }
  for (int k = 0; k < CO; ++k) {
    const int64_t at = (co0 + k) * plane + static_cast<int64_t>(c + 1) * W + 1 + static_cast<int64_t>(v0) * kLanes;
    for (int v = 0; v < NV; ++v) {
      const vf a = acc[k][v];
      vf y = (a >= 0.0f ? a : alpha * a) * *reinterpret_cast<const vfu*>(keep + (v0 + v) * kLanes);
      if (res != nullptr) y += *reinterpret_cast<const vfu*>(res + at + v * kLanes);
      *reinterpret_cast<vfu*>(out + at + v * kLanes) = y;
    }
  }
}

#ifdef __AVX512F__
// The same for CO = 5 with AVX-512 intrinsics and named accumulators: GCC keeps the portable form's
// [5][4] accumulator array on the stack (about 100 GFLOP/s on one core here against about 130 for this).
#define GSTCN_TDE_ACC(k) __m512 a##k##0, a##k##1, a##k##2, a##k##3;
#define GSTCN_TDE_INIT(k)                                          \
  {                                                                \
    const __m512 b_ = _mm512_set1_ps(bias[co0 + k]);               \
    a##k##0 = b_;                                                  \
    a##k##1 = b_;                                                  \
    a##k##2 = b_;                                                  \
    a##k##3 = b_;                                                  \
  }
#define GSTCN_TDE_FMA(k, D)                                              \
  {                                                                      \
    const __m512 w_ = _mm512_set1_ps(w[(D) * Fo + k]);                   \
    a##k##0 = _mm512_fmadd_ps(w_, x0, a##k##0);                          \
    if constexpr (NV > 1) a##k##1 = _mm512_fmadd_ps(w_, x1, a##k##1);    \
    if constexpr (NV > 2) a##k##2 = _mm512_fmadd_ps(w_, x2, a##k##2);    \
    if constexpr (NV > 3) a##k##3 = _mm512_fmadd_ps(w_, x3, a##k##3);    \
  }
#define GSTCN_TDE_TAP(D)                                                           \
  {                                                                                \
    const __m512 x0 = _mm512_loadu_ps(row + (D));                                  \
    const __m512 x1 = NV > 1 ? _mm512_loadu_ps(row + kLanes + (D)) : x0;           \
    const __m512 x2 = NV > 2 ? _mm512_loadu_ps(row + 2 * kLanes + (D)) : x0;       \
    const __m512 x3 = NV > 3 ? _mm512_loadu_ps(row + 3 * kLanes + (D)) : x0;       \
    GSTCN_TDE_FMA(0, D) GSTCN_TDE_FMA(1, D) GSTCN_TDE_FMA(2, D) GSTCN_TDE_FMA(3, D) GSTCN_TDE_FMA(4, D) \
  }
#define GSTCN_TDE_STORE(k, v, a)                                                                      \
  if constexpr (NV > v) {                                                                              \
    const int64_t at = (co0 + k) * plane + static_cast<int64_t>(c + 1) * W + 1 + static_cast<int64_t>(v0 + v) * kLanes; \
    const __mmask16 neg = _mm512_cmp_ps_mask(a, zero, _CMP_LT_OQ);                                     \
    __m512 y = _mm512_mul_ps(_mm512_mask_mul_ps(a, neg, a, slope), _mm512_loadu_ps(keep + (v0 + v) * kLanes)); \
    if (res != nullptr) y = _mm512_add_ps(y, _mm512_loadu_ps(res + at));                               \
    _mm512_storeu_ps(out + at, y);                                                                     \
  }
#define GSTCN_TDE_STORES(k) \
  GSTCN_TDE_STORE(k, 0, a##k##0) GSTCN_TDE_STORE(k, 1, a##k##1) GSTCN_TDE_STORE(k, 2, a##k##2) GSTCN_TDE_STORE(k, 3, a##k##3)

template <int NV>
inline void tde_block5(const float* in, int Cin, int64_t plane, int W, const float* wt, int Fo, const float* bias,
                       float alpha, const float* keep, const float* res, float* out, int c, int co0, int v0) {
  GSTCN_TDE_ACC(0) GSTCN_TDE_ACC(1) GSTCN_TDE_ACC(2) GSTCN_TDE_ACC(3) GSTCN_TDE_ACC(4)
  GSTCN_TDE_INIT(0) GSTCN_TDE_INIT(1) GSTCN_TDE_INIT(2) GSTCN_TDE_INIT(3) GSTCN_TDE_INIT(4)
  for (int ci = 0; ci < Cin; ++ci) {
    for (int dc = 0; dc < 3; ++dc) {
      const float* row = in + ci * plane + static_cast<int64_t>(c + dc) * W + static_cast<int64_t>(v0) * kLanes;
      const float* w = wt + ((ci * 3 + dc) * 3) * Fo + co0;
      GSTCN_TDE_TAP(0) GSTCN_TDE_TAP(1) GSTCN_TDE_TAP(2)
    }
  }
  const __m512 zero = _mm512_setzero_ps(), slope = _mm512_set1_ps(alpha);
  GSTCN_TDE_STORES(0) GSTCN_TDE_STORES(1) GSTCN_TDE_STORES(2) GSTCN_TDE_STORES(3) GSTCN_TDE_STORES(4)
}
#undef GSTCN_TDE_ACC
#undef GSTCN_TDE_INIT
#undef GSTCN_TDE_STORE
#undef GSTCN_TDE_STORES
#endif  // GSTCN_TDE_FMA and GSTCN_TDE_TAP stay defined for wino_products5

// Output channels co .. co + CO - 1 for the vehicle vectors v .. v + NV - 1.
template <int CO, int NV>
inline void tde_run(const float* in, int Cin, int64_t plane, int W, const float* wt, int Fo, const float* bias,
                    float alpha, const float* keep, const float* res, float* out, int c, int co, int v) {
#ifdef __AVX512F__
  if constexpr (CO == 5) {
    tde_block5<NV>(in, Cin, plane, W, wt, Fo, bias, alpha, keep, res, out, c, co, v);
    return;
  }
#endif
  tde_block<CO, NV>(in, Cin, plane, W, wt, Fo, bias, alpha, keep, res, out, c, co, v);
}

// All output channels of row c for the vehicle vectors v .. v + NV - 1 (the inner loop over channel
// blocks reuses the same input lines from L1).
template <int NV>
inline void tde_vectors(const float* in, int Cin, int64_t plane, int W, const float* wt, int Fo, const float* bias,
                        float alpha, const float* keep, const float* res, float* out, int c, int v) {
  int co = 0;
  for (; co + kTdeChannels <= Fo; co += kTdeChannels)
    tde_run<kTdeChannels, NV>(in, Cin, plane, W, wt, Fo, bias, alpha, keep, res, out, c, co, v);
  for (; co < Fo; ++co) tde_run<1, NV>(in, Cin, plane, W, wt, Fo, bias, alpha, keep, res, out, c, co, v);
}

// One layer for output rows r0 .. r1 - 1.
void tde_layer(const float* in, int Cin, int64_t plane, int W, const float* wt, int Fo, const float* bias, float alpha,
               const float* keep, const float* res, float* out, int r0, int r1, int Nv) {
  for (int c = r0; c < r1; ++c) {
    int v = 0;
    for (; v + kTdeVectors <= Nv; v += kTdeVectors)
      tde_vectors<kTdeVectors>(in, Cin, plane, W, wt, Fo, bias, alpha, keep, res, out, c, v);
    switch (Nv - v) {
      case 3: tde_vectors<3>(in, Cin, plane, W, wt, Fo, bias, alpha, keep, res, out, c, v); break;
      case 2: tde_vectors<2>(in, Cin, plane, W, wt, Fo, bias, alpha, keep, res, out, c, v); break;
      case 1: tde_vectors<1>(in, Cin, plane, W, wt, Fo, bias, alpha, keep, res, out, c, v); break;
      default: break;
    }
  }
}


// ------------------------------------------------------------- the TDE by Winograd F(m,3) along the rows
// `fused-winograd`: the same layers with m output rows c .. c + m - 1 at a time from the m + 2 input rows
// c .. c + m + 1 (padded) by Winograd's minimal filtering in one dimension (Lavin and Gray, CVPR 2016), the
// column taps (along the vector lanes) kept direct:
//   u = B^T d   (per input channel, whole rows: K = m + 2 transformed rows)
//   g = G w     (the row taps of each weight, deploy/fused.py winograd_rows)
//   m_k = sum over input channels and column taps dn of u_k(shifted by dn) * g_k,   y = A^T m
// K x 3 multiply-adds per input channel and m output rows instead of m x 9: F(2,3) 12 for 2 rows (a third
// fewer), F(4,3) 18 for 4 (half), for a few additions per input value (u, shared by all output channels)
// and per output. fp32 throughout; the results differ from the direct form by rounding (F(4,3)'s larger
// constants round a little more).
template <int M>
struct WinoTile;
template <>
struct WinoTile<2> {
  static constexpr int K = 4;
  static constexpr float BT[4][4] = {{1, 0, -1, 0}, {0, 1, 1, 0}, {0, -1, 1, 0}, {0, 1, 0, -1}};
  static constexpr float AT[2][4] = {{1, 1, 1, 0}, {0, 1, -1, -1}};
};
template <>
struct WinoTile<4> {
  static constexpr int K = 6;
  static constexpr float BT[6][6] = {{4, 0, -5, 0, 1, 0}, {0, -4, -4, 1, 1, 0}, {0, 4, -4, -1, 1, 0},
                                     {0, -2, -1, 2, 1, 0}, {0, 2, -1, -2, 1, 0}, {0, 4, 0, -5, 0, 1}};
  static constexpr float AT[4][6] = {{1, 1, 1, 1, 1, 0}, {0, 1, -1, 2, -2, 0}, {0, 1, 1, 4, 4, 0}, {0, 1, -1, 8, -8, 1}};
};

// m[k][co][v] for k < K, output channels co0 .. co0 + CO - 1 and vehicle vectors v0 .. v0 + NV - 1 of one
// tile of rows; u [K][Cin][W] (this tile's transformed rows), g [K][Cin][3][Fo].
template <int K, int CO, int NV>
inline void wino_products(const float* u, int Cin, int W, const float* g, int Fo, int co0, int v0,
                          float (*m)[CO][NV][kLanes]) {
  for (int k = 0; k < K; ++k) {
    vf acc[CO][NV];
    for (int j = 0; j < CO; ++j)
      for (int v = 0; v < NV; ++v) acc[j][v] = vf{};
    for (int ci = 0; ci < Cin; ++ci) {
      const float* row = u + (static_cast<int64_t>(k) * Cin + ci) * W + static_cast<int64_t>(v0) * kLanes;
      tde_taps<CO, NV>(row, g + ((static_cast<int64_t>(k) * Cin + ci) * 3) * Fo + co0, Fo, acc);
    }
    for (int j = 0; j < CO; ++j)
      for (int v = 0; v < NV; ++v) *reinterpret_cast<vf*>(m[k][j][v]) = acc[j][v];
  }
}

#ifdef __AVX512F__
// The same for CO = 5 with named AVX-512 accumulators (as tde_block5, and for the same reason; its FMA and
// tap macros, which read the weights w[dn * Fo + j] and the rows row + dn as here).
#define GSTCN_WG_ACC(j) __m512 a##j##0 = zero, a##j##1 = zero, a##j##2 = zero, a##j##3 = zero;
#define GSTCN_WG_STORE(j)                                           \
  _mm512_store_ps(m[k][j][0], a##j##0);                             \
  if constexpr (NV > 1) _mm512_store_ps(m[k][j][1], a##j##1);       \
  if constexpr (NV > 2) _mm512_store_ps(m[k][j][2], a##j##2);       \
  if constexpr (NV > 3) _mm512_store_ps(m[k][j][3], a##j##3);

template <int K, int NV>
inline void wino_products5(const float* u, int Cin, int W, const float* g, int Fo, int co0, int v0,
                           float (*m)[5][NV][kLanes]) {
  const __m512 zero = _mm512_setzero_ps();
  for (int k = 0; k < K; ++k) {
    GSTCN_WG_ACC(0) GSTCN_WG_ACC(1) GSTCN_WG_ACC(2) GSTCN_WG_ACC(3) GSTCN_WG_ACC(4)
    for (int ci = 0; ci < Cin; ++ci) {
      const float* row = u + (static_cast<int64_t>(k) * Cin + ci) * W + static_cast<int64_t>(v0) * kLanes;
      const float* w = g + ((static_cast<int64_t>(k) * Cin + ci) * 3) * Fo + co0;
      GSTCN_TDE_TAP(0) GSTCN_TDE_TAP(1) GSTCN_TDE_TAP(2)
    }
    GSTCN_WG_STORE(0) GSTCN_WG_STORE(1) GSTCN_WG_STORE(2) GSTCN_WG_STORE(3) GSTCN_WG_STORE(4)
  }
}
#undef GSTCN_WG_ACC
#undef GSTCN_WG_STORE
#endif
#ifdef __AVX512F__
#undef GSTCN_TDE_FMA
#undef GSTCN_TDE_TAP
#endif

// Output rows c .. c + M - 1, channels co0 .. co0 + CO - 1, vehicle vectors v0 .. v0 + NV - 1: the products,
// then y = PReLU(A^T m + bias) * keep (+ the residual), as tde_block writes them.
template <int M, int CO, int NV>
inline void wino_tile(const float* u, int Cin, int64_t plane, int W, const float* g, int Fo, const float* bias,
                      float alpha, const float* keep, const float* res, float* out, int c, int co0, int v0) {
  using Tile = WinoTile<M>;
  constexpr int K = Tile::K;
  alignas(64) float m[K][CO][NV][kLanes];
#ifdef __AVX512F__
  if constexpr (CO == 5)
    wino_products5<K, NV>(u, Cin, W, g, Fo, co0, v0, m);
  else
#endif
    wino_products<K, CO, NV>(u, Cin, W, g, Fo, co0, v0, m);
  for (int j = 0; j < CO; ++j)
    for (int v = 0; v < NV; ++v) {
      vf mk[K];
      for (int k = 0; k < K; ++k) mk[k] = *reinterpret_cast<const vf*>(m[k][j][v]);
      const vf kv = *reinterpret_cast<const vfu*>(keep + (v0 + v) * kLanes);
      for (int r = 0; r < M; ++r) {
        vf a = vf{} + bias[co0 + j];
        for (int k = 0; k < K; ++k)
          if (Tile::AT[r][k] != 0.0f) a += Tile::AT[r][k] * mk[k];
        const int64_t at = (co0 + j) * plane + static_cast<int64_t>(c + 1 + r) * W + 1 + static_cast<int64_t>(v0 + v) * kLanes;
        vf y = (a >= 0.0f ? a : alpha * a) * kv;
        if (res != nullptr) y += *reinterpret_cast<const vfu*>(res + at);
        *reinterpret_cast<vfu*>(out + at) = y;
      }
    }
}

template <int M, int NV>
inline void wino_vectors(const float* u, int Cin, int64_t plane, int W, const float* g, int Fo, const float* bias,
                         float alpha, const float* keep, const float* res, float* out, int c, int v) {
  int co = 0;
  for (; co + kTdeChannels <= Fo; co += kTdeChannels)
    wino_tile<M, kTdeChannels, NV>(u, Cin, plane, W, g, Fo, bias, alpha, keep, res, out, c, co, v);
  for (; co < Fo; ++co) wino_tile<M, 1, NV>(u, Cin, plane, W, g, Fo, bias, alpha, keep, res, out, c, co, v);
}

// One layer for output rows r0 .. r1 - 1, M at a time (the last rows short of M by the direct tde_layer,
// with the untransformed weights wt); u: this thread's [K][Cin][W] buffer.
template <int M>
void wino_layer(const float* in, int Cin, int64_t plane, int W, const float* g, const float* wt, int Fo,
                const float* bias, float alpha, const float* keep, const float* res, float* out, int r0, int r1,
                int Nv, float* u) {
  using Tile = WinoTile<M>;
  constexpr int K = Tile::K;
  int c = r0;
  for (; c + M <= r1; c += M) {
    for (int ci = 0; ci < Cin; ++ci) {  // u = B^T d over the whole padded rows (the borders stay zero)
      const float* d = in + ci * plane + static_cast<int64_t>(c) * W;
      for (int k = 0; k < K; ++k) {
        float* uk = u + (static_cast<int64_t>(k) * Cin + ci) * W;
        for (int n = 0; n < W; n += kLanes) {
          vf acc = vf{};
          for (int i = 0; i < K; ++i)
            if (Tile::BT[k][i] != 0.0f) acc += Tile::BT[k][i] * *reinterpret_cast<const vfu*>(d + static_cast<int64_t>(i) * W + n);
          *reinterpret_cast<vfu*>(uk + n) = acc;
        }
      }
    }
    int v = 0;
    for (; v + kTdeVectors <= Nv; v += kTdeVectors)
      wino_vectors<M, kTdeVectors>(u, Cin, plane, W, g, Fo, bias, alpha, keep, res, out, c, v);
    switch (Nv - v) {
      case 3: wino_vectors<M, 3>(u, Cin, plane, W, g, Fo, bias, alpha, keep, res, out, c, v); break;
      case 2: wino_vectors<M, 2>(u, Cin, plane, W, g, Fo, bias, alpha, keep, res, out, c, v); break;
      case 1: wino_vectors<M, 1>(u, Cin, plane, W, g, Fo, bias, alpha, keep, res, out, c, v); break;
      default: break;
    }
  }
  if (c < r1) tde_layer(in, Cin, plane, W, wt, Fo, bias, alpha, keep, res, out, c, r1, Nv);
}

// The checks of the TDE's fp32 weights: w0 [T][3][3][F] (the first layer, channels last), w [L - 1][F][3][3][F],
// biases [L][F], prelu [L].
void check_tde_weights(const torch::Tensor& w0, const torch::Tensor& w, const torch::Tensor& bias,
                       const torch::Tensor& prelu, int64_t T) {
  check(w0, "w0", 4);
  const int64_t F = w0.size(3), L = bias.size(0);
  TORCH_CHECK(L >= 1 && w0.size(0) == T && w0.size(1) == 3 && w0.size(2) == 3 && w.dim() == 5 &&
                  w.size(0) == L - 1 && (L == 1 || (w.size(1) == F && w.size(2) == 3 && w.size(3) == 3 &&
                                                    w.size(4) == F)) &&
                  bias.dim() == 2 && bias.size(1) == F && prelu.numel() == L,
              "TDE weights do not match ", T, " history steps");
  for (const auto* t : {&w, &bias, &prelu})
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == torch::kFloat32 && t->is_contiguous(),
                "weights: contiguous float32 CPU tensors");
}

// The TDE's planes and threads, around `layer(l, in, Cin, res, out, r0, r1, Nv)`, which computes output
// rows r0 .. r1 - 1 of layer l: x [B, T, C, N] (spatial_stage's output), veh_mask [B, N] -> out [B*N, F, C]
// (the vehicle stage's input). scratch [parts][2][max(T, F)][C + 2][W] (uninitialised),
// W >= 16 * ceil(N / 16) + 2. This is thread `part` of `parts`: with B >= parts each thread takes whole
// scenes (its own scratch), else all threads share each scene's rows and meet at `barrier` between layers.
template <class Layer>
void temporal_planes(const torch::Tensor& x, const torch::Tensor& veh_mask, int64_t F, int64_t L,
                     torch::Tensor& scratch, torch::Tensor& out, int64_t part, int64_t parts, SpinBarrier& barrier,
                     Layer&& layer) {
  check(x, "x", 4);
  check(out, "out", 3);
  check(scratch, "scratch", 5);
  const int64_t B = x.size(0), T = x.size(1), C = x.size(2), N = x.size(3);
  TORCH_CHECK(veh_mask.device().is_cpu() && veh_mask.scalar_type() == torch::kBool && veh_mask.is_contiguous() &&
                  veh_mask.dim() == 2 && veh_mask.size(0) == B && veh_mask.size(1) == N,
              "veh_mask must be [B, N] contiguous bool");
  const int64_t Nv = (N + kLanes - 1) / kLanes, W = scratch.size(4), Cmax = std::max(T, F);
  const bool by_scene = B >= parts;
  TORCH_CHECK(parts >= 1 && 0 <= part && part < parts && (by_scene || barrier.parts == parts),
              "part ", part, " of ", parts, " does not match the barrier");
  TORCH_CHECK(scratch.size(0) >= (by_scene ? parts : 1) && scratch.size(1) == 2 && scratch.size(2) >= Cmax && scratch.size(3) == C + 2 &&
                  W >= Nv * kLanes + 2,
              "scratch must be [parts, 2, max(T, F), C + 2, W >= 16 ceil(N / 16) + 2]");
  TORCH_CHECK(out.size(0) == B * N && out.size(1) == F && out.size(2) == C, "out must be [B*N, F, C]");
  const int64_t b0 = by_scene ? B * part / parts : 0, b1 = by_scene ? B * (part + 1) / parts : B;
  const int r0 = by_scene ? 0 : static_cast<int>(C * part / parts), r1 = by_scene ? static_cast<int>(C)
                                                                                   : static_cast<int>(C * (part + 1) / parts);
  const int64_t plane = (C + 2) * W;
  float* s = scratch.data_ptr<float>() + (by_scene ? part : 0) * 2 * scratch.size(2) * plane;
  float* buf[2] = {s, s + scratch.size(2) * plane};
  const float* xs = x.data_ptr<float>();
  const bool* vm = veh_mask.data_ptr<bool>();
  float* o = out.data_ptr<float>();
  std::vector<float> keep(W, 0.0f);
  auto sync = [&] { if (!by_scene) barrier.wait(); };
  // the zero border (never written after this): rows 0 and C + 1, and in this thread's rows column 0 and
  // every column past N (the caller's scratch is uninitialised: a torch.zeros would wake PyTorch's threads)
  for (float* q : buf)
    for (int64_t ch = 0; ch < Cmax; ++ch) {
      float* pl = q + ch * plane;
      if (by_scene || part == 0) std::fill(pl, pl + W, 0.0f);  // one writer per border row
      if (by_scene || part == parts - 1) std::fill(pl + (C + 1) * W, pl + (C + 2) * W, 0.0f);
      for (int c = r0; c < r1; ++c) {
        pl[(c + 1) * W] = 0.0f;
        std::fill(pl + (c + 1) * W + 1 + N, pl + (c + 2) * W, 0.0f);
      }
    }
  for (int64_t b = b0; b < b1; ++b) {
    for (int64_t n = 0; n < N; ++n) keep[n] = vm[b * N + n] ? 1.0f : 0.0f;
    for (int64_t ci = 0; ci < T; ++ci)  // this thread's rows of the input into the padded planes
      for (int c = r0; c < r1; ++c)
        std::copy(xs + ((b * T + ci) * C + c) * N, xs + ((b * T + ci) * C + c + 1) * N,
                  buf[0] + ci * plane + (c + 1) * W + 1);
    sync();
    int cur = 0;
    for (int64_t l = 0; l < L; ++l) {
      layer(static_cast<int>(l), buf[cur], static_cast<int>(l == 0 ? T : F), plane, static_cast<int>(W), keep.data(),
            l == 0 ? nullptr : buf[cur], buf[1 - cur], r0, r1, static_cast<int>(Nv));
      cur = 1 - cur;
      sync();
    }
    for (int64_t n = 0; n < N; ++n)  // [F][C][N] -> out[b * N + n][f][c], this thread's rows c
      for (int64_t f = 0; f < F; ++f) {
        const float* src = buf[cur] + f * plane + W + 1 + n;
        float* dst = o + ((b * N + n) * F + f) * C;
        for (int c = r0; c < r1; ++c) dst[c] = src[static_cast<int64_t>(c) * W];
      }
    sync();  // the next scene's input overwrites buf[0]
  }
}

// The TDE, direct 3x3 convolutions (`fused`): temporal_planes with tde_layer; weights check_tde_weights'.
void temporal_stage(const torch::Tensor& x, const torch::Tensor& veh_mask, const torch::Tensor& w0,
                    const torch::Tensor& w, const torch::Tensor& bias, const torch::Tensor& prelu,
                    torch::Tensor& scratch, torch::Tensor& out, int64_t part, int64_t parts, SpinBarrier& barrier) {
  check(x, "x", 4);
  check_tde_weights(w0, w, bias, prelu, x.size(1));
  const int64_t F = w0.size(3);
  const float *pw0 = w0.data_ptr<float>(), *pw = w.data_ptr<float>(), *pb = bias.data_ptr<float>(),
              *pa = prelu.data_ptr<float>();
  temporal_planes(x, veh_mask, F, bias.size(0), scratch, out, part, parts, barrier,
                  [&](int l, const float* in, int Cin, int64_t plane, int W, const float* keep, const float* res,
                      float* o, int r0, int r1, int Nv) {
                    const float* wt = l == 0 ? pw0 : pw + (l - 1) * F * 9 * F;
                    tde_layer(in, Cin, plane, W, wt, static_cast<int>(F), pb + l * F, pa[l], keep, res, o, r0, r1, Nv);
                  });
}

// The TDE by Winograd F(m,3) along the rows (`fused-winograd`): the direct weights (for the rows short of a
// tile) and g0 [K][T][3][F], g [L - 1][K][F][3][F] (G w, deploy/fused.py), K = m + 2 (4: F(2,3), 6: F(4,3));
// wscratch [parts][K][max(T, F)][W] (each thread's transformed rows).
void temporal_stage_winograd(const torch::Tensor& x, const torch::Tensor& veh_mask, const torch::Tensor& w0,
                             const torch::Tensor& w, const torch::Tensor& g0, const torch::Tensor& g,
                             const torch::Tensor& bias, const torch::Tensor& prelu, torch::Tensor& scratch,
                             torch::Tensor& wscratch, torch::Tensor& out, int64_t part, int64_t parts,
                             SpinBarrier& barrier) {
  check(x, "x", 4);
  check_tde_weights(w0, w, bias, prelu, x.size(1));
  const int64_t T = x.size(1), F = w0.size(3), L = bias.size(0);
  check(g0, "g0", 4);
  check(wscratch, "wscratch", 4);
  const int64_t K = g0.size(0);
  TORCH_CHECK((K == 4 || K == 6) && g0.size(1) == T && g0.size(2) == 3 && g0.size(3) == F && g.dim() == 5 &&
                  g.size(0) == L - 1 && (L == 1 || (g.size(1) == K && g.size(2) == F && g.size(3) == 3 && g.size(4) == F)) &&
                  g.is_contiguous() && g.scalar_type() == torch::kFloat32,
              "Winograd TDE weights must be g0 [K][T][3][F] and g [L - 1][K][F][3][F] float32, K 4 or 6");
  TORCH_CHECK(wscratch.size(0) >= parts && wscratch.size(1) == K && wscratch.size(2) >= std::max(T, F) &&
                  wscratch.size(3) == scratch.size(4) && wscratch.size(3) % kLanes == 0,
              "wscratch must be [parts, K, max(T, F), W] with the planes' W (a multiple of 16)");
  const float *pw0 = w0.data_ptr<float>(), *pw = w.data_ptr<float>(), *pg0 = g0.data_ptr<float>(),
              *pg = g.data_ptr<float>(), *pb = bias.data_ptr<float>(), *pa = prelu.data_ptr<float>();
  float* u = wscratch.data_ptr<float>() + part * K * wscratch.size(2) * wscratch.size(3);
  temporal_planes(x, veh_mask, F, L, scratch, out, part, parts, barrier,
                  [&](int l, const float* in, int Cin, int64_t plane, int W, const float* keep, const float* res,
                      float* o, int r0, int r1, int Nv) {
                    const float* wt = l == 0 ? pw0 : pw + (l - 1) * F * 9 * F;
                    const float* gl = l == 0 ? pg0 : pg + (l - 1) * K * F * 3 * F;
                    if (K == 4)
                      wino_layer<2>(in, Cin, plane, W, gl, wt, static_cast<int>(F), pb + l * F, pa[l], keep, res, o,
                                    r0, r1, Nv, u);
                    else
                      wino_layer<4>(in, Cin, plane, W, gl, wt, static_cast<int>(F), pb + l * F, pa[l], keep, res, o,
                                    r0, r1, Nv, u);
                  });
}

// ---------------------------------------------------------------------------------------- the TDE on AMX
// The same layers on the CPU's AMX tile unit (Intel Sapphire Rapids and later: amx_bf16), in "split bf16":
// every fp32 value v is held as hi = bf16(v) and lo = bf16(v - hi), and each product as hi*hi + hi*lo +
// lo*hi, accumulated in fp32 (the dropped lo*lo term and the rounding of lo leave about 2^-16 of each
// product, against fp32's 2^-24). The tile unit does 16 x 16 x 32 multiply-adds per instruction, about
// ten times what the vector units do here, so the three products still cost a fraction of fp32.
//
// Layout: planes channel-last, [C + 2][Wn][32] (32 channels: the steps, padded with zeros), so that the
// 16 vehicles of one output tile under one 3x3 tap are 16 consecutive 64-byte rows, one tile load with no
// im2col. Weights come packed by deploy/fused.py (_amx_weights): per layer, tap (dc, dn), 16-channel
// output block and hi / lo, a 16 x 16 x 2 bf16 tile (the pairs of input channels interleaved, as the tile
// unit reads them); biases as 16 x 16 fp32 tiles (each row the block's biases) that start the accumulators.
#if defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__AVX512BF16__)
#define GSTCN_AMX 1
#endif

// Whether this process may use the tile unit (Linux asks each process to request the tile state once).
bool amx_available() {
#ifdef GSTCN_AMX
  static const bool ok = syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */, 18 /* XTILEDATA */) == 0;
  return ok;
#else
  return false;
#endif
}

#ifdef GSTCN_AMX
namespace {

struct alignas(64) TileConfig {
  uint8_t palette = 1, start_row = 0;
  uint8_t reserved[14] = {};
  uint16_t colsb[16] = {};
  uint8_t rows[16] = {};
};

// This thread's tile registers for the lifetime of the object: all eight 16 rows x 64 bytes (the only
// shape the kernels use), given back however the caller ends (a broken barrier throws).
struct TileSession {
  TileSession() {
    TileConfig cfg;
    for (int t = 0; t < 8; ++t) {
      cfg.rows[t] = 16;
      cfg.colsb[t] = 64;
    }
    _tile_loadconfig(&cfg);
  }
  ~TileSession() { _tile_release(); }
  TileSession(const TileSession&) = delete;
  TileSession& operator=(const TileSession&) = delete;
};

// hi = bf16(v) (round to nearest even), lo = bf16(v - hi), 16 values.
inline void split_bf16(__m512 v, uint16_t* hi, uint16_t* lo) {
  const __m256i h = reinterpret_cast<__m256i>(_mm512_cvtneps_pbh(v));
  const __m512 back = _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16));
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(hi), h);
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(lo), reinterpret_cast<__m256i>(_mm512_cvtneps_pbh(v - back)));
}

}  // namespace
#endif

// x [B, T, C, N], veh_mask [B, N]; wpack [L][9][2][2][16][16][2] bf16 (as int16), bias_tiles [L][2][16][16];
// prelu [L] -> out [B*N, F, C]. scratch_bf16 [parts][2 buffers][2 hi/lo][C + 2][Wn][32] int16 and
// scratch_f32 [parts][2][C + 2][Wn][32] float32 (uninitialised), Wn >= 16 ceil(N / 16) + 2. Threads as in
// temporal_stage. T <= 32 and F <= 32.
void temporal_stage_amx(const torch::Tensor& x, const torch::Tensor& veh_mask, const torch::Tensor& wpack,
                        const torch::Tensor& bias_tiles, const torch::Tensor& prelu, int64_t F,
                        torch::Tensor& scratch_bf16, torch::Tensor& scratch_f32, torch::Tensor& out, int64_t part,
                        int64_t parts, SpinBarrier& barrier) {
#ifndef GSTCN_AMX
  TORCH_CHECK(false, "this build has no AMX (the CPU lacks amx_bf16 / avx512_bf16)");
#else
  TORCH_CHECK(amx_available(), "the operating system refused this process the AMX tile state");
  check(x, "x", 4);
  check(out, "out", 3);
  check(scratch_f32, "scratch_f32", 5);
  check(bias_tiles, "bias_tiles", 4);
  const int64_t B = x.size(0), T = x.size(1), C = x.size(2), N = x.size(3), L = prelu.numel();
  TORCH_CHECK(veh_mask.device().is_cpu() && veh_mask.scalar_type() == torch::kBool && veh_mask.is_contiguous() &&
                  veh_mask.dim() == 2 && veh_mask.size(0) == B && veh_mask.size(1) == N,
              "veh_mask must be [B, N] contiguous bool");
  TORCH_CHECK(T <= 32 && F <= 32 && L >= 1, "the AMX TDE takes at most 32 history and 32 future steps");
  TORCH_CHECK(wpack.scalar_type() == torch::kInt16 && wpack.is_contiguous() && wpack.numel() == L * 9 * 2 * 2 * 512 &&
                  bias_tiles.size(0) == L && bias_tiles.size(1) == 2 && bias_tiles.size(2) == 16 &&
                  bias_tiles.size(3) == 16 && prelu.scalar_type() == torch::kFloat32 && prelu.is_contiguous(),
              "packed TDE weights do not match ", L, " layers");
  const int64_t Nv = (N + kLanes - 1) / kLanes, Wn = scratch_f32.size(3);
  const bool by_scene = B >= parts;
  TORCH_CHECK(parts >= 1 && 0 <= part && part < parts && (by_scene || barrier.parts == parts),
              "part ", part, " of ", parts, " does not match the barrier");
  const int64_t S = by_scene ? parts : 1;
  TORCH_CHECK(scratch_bf16.scalar_type() == torch::kInt16 && scratch_bf16.is_contiguous() &&
                  scratch_bf16.dim() == 6 && scratch_bf16.size(0) >= S && scratch_bf16.size(1) == 2 &&
                  scratch_bf16.size(2) == 2 && scratch_bf16.size(3) == C + 2 && scratch_bf16.size(4) == Wn &&
                  scratch_bf16.size(5) == 32 && scratch_f32.size(0) >= S && scratch_f32.size(1) == 2 &&
                  scratch_f32.size(2) == C + 2 && scratch_f32.size(3) == Wn && scratch_f32.size(4) == 32 &&
                  Wn >= Nv * kLanes + 2,
              "AMX scratch must be [parts, 2, 2, C + 2, Wn, 32] int16 and [parts, 2, C + 2, Wn, 32] float32");
  TORCH_CHECK(out.size(0) == B * N && out.size(1) == F && out.size(2) == C, "out must be [B*N, F, C]");
  const int64_t b0 = by_scene ? B * part / parts : 0, b1 = by_scene ? B * (part + 1) / parts : B;
  const int r0 = by_scene ? 0 : static_cast<int>(C * part / parts);
  const int r1 = by_scene ? static_cast<int>(C) : static_cast<int>(C * (part + 1) / parts);
  const int64_t plane = (C + 2) * Wn * 32;  // elements of one buffer
  const int64_t si = by_scene ? part : 0;
  uint16_t* hb = reinterpret_cast<uint16_t*>(scratch_bf16.data_ptr<int16_t>()) + si * 4 * plane;
  float* fb = scratch_f32.data_ptr<float>() + si * 2 * plane;
  uint16_t* hi[2] = {hb, hb + 2 * plane};
  uint16_t* lo[2] = {hb + plane, hb + 3 * plane};
  float* ms[2] = {fb, fb + plane};
  const uint16_t* wp = reinterpret_cast<const uint16_t*>(wpack.data_ptr<int16_t>());
  const float *bt = bias_tiles.data_ptr<float>(), *pa = prelu.data_ptr<float>(), *xs = x.data_ptr<float>();
  const bool* vm = veh_mask.data_ptr<bool>();
  float* o = out.data_ptr<float>();
  auto sync = [&] { if (!by_scene) barrier.wait(); };
  // the zero border: rows 0 and C + 1 (first / last part), column 0 and the columns past N in own rows
  for (int k = 0; k < 2; ++k) {
    auto zero_cols = [&](int64_t row, int64_t c0, int64_t c1) {
      std::fill(hi[k] + (row * Wn + c0) * 32, hi[k] + (row * Wn + c1) * 32, 0);
      std::fill(lo[k] + (row * Wn + c0) * 32, lo[k] + (row * Wn + c1) * 32, 0);
      std::fill(ms[k] + (row * Wn + c0) * 32, ms[k] + (row * Wn + c1) * 32, 0.0f);
    };
    if (by_scene || part == 0) zero_cols(0, 0, Wn);  // one writer per border row
    if (by_scene || part == parts - 1) zero_cols(C + 1, 0, Wn);
    for (int c = r0; c < r1; ++c) {
      zero_cols(c + 1, 0, 1);
      zero_cols(c + 1, N + 1, Wn);
    }
  }
  const TileSession tiles;
  alignas(64) float acc[16][32];
  std::vector<float> keep(Nv * kLanes, 0.0f);
  for (int64_t b = b0; b < b1; ++b) {
    for (int64_t n = 0; n < N; ++n) keep[n] = vm[b * N + n] ? 1.0f : 0.0f;
    // this thread's rows of the input, channel-last, split into hi / lo (the steps past T zero)
    // (a gather per 16 steps: step ci of (c, n) is C * N floats after step ci - 1)
    const __m512i step = _mm512_mullo_epi32(_mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
                                            _mm512_set1_epi32(static_cast<int>(C * N)));
    const __mmask16 m0 = T >= 16 ? 0xFFFF : static_cast<__mmask16>((1u << T) - 1);
    const __mmask16 m1 = T <= 16 ? 0 : T >= 32 ? 0xFFFF : static_cast<__mmask16>((1u << (T - 16)) - 1);
    const float* xb = xs + b * T * C * N;
    for (int c = r0; c < r1; ++c)
      for (int64_t n = 0; n < N; ++n) {
        const float* px = xb + c * N + n;
        const int64_t at = ((c + 1) * Wn + n + 1) * 32;
        const __m512 z = _mm512_setzero_ps();
        split_bf16(_mm512_mask_i32gather_ps(z, m0, step, px, 4), hi[0] + at, lo[0] + at);
        split_bf16(m1 ? _mm512_mask_i32gather_ps(z, m1, step, px + 16 * C * N, 4) : z, hi[0] + at + 16,
                   lo[0] + at + 16);
      }
    sync();
    int cur = 0;
    for (int64_t l = 0; l < L; ++l) {
      const uint16_t* wl = wp + l * 9 * 2 * 2 * 512;
      const float* bl = bt + l * 2 * 256;
      const __m512 slope = _mm512_set1_ps(pa[l]), zero = _mm512_setzero_ps();
      // a column of 16 vehicles at a time down the rows: the three input rows a block reads stay in L1
      // for the next row's block (row-major order read them from L2)
      for (int64_t j = 0; j < Nv; ++j)
        for (int c = r0; c < r1; ++c) {
          _tile_loadd(0, bl, 64);
          _tile_loadd(1, bl + 256, 64);
          for (int tap = 0; tap < 9; ++tap) {
            const int64_t at = ((c + tap / 3) * Wn + j * 16 + tap % 3) * 32;
            const uint16_t* w = wl + tap * 2 * 2 * 512;  // [2 output blocks][hi, lo][512]
            // the two accumulators' products alternate, so that each waits less on its previous one
            _tile_loadd(2, hi[cur] + at, 64);
            _tile_loadd(4, w, 64);
            _tile_loadd(6, w + 1024, 64);
            _tile_dpbf16ps(0, 2, 4);
            _tile_dpbf16ps(1, 2, 6);
            _tile_loadd(3, lo[cur] + at, 64);
            _tile_dpbf16ps(0, 3, 4);
            _tile_dpbf16ps(1, 3, 6);
            _tile_loadd(5, w + 512, 64);
            _tile_loadd(7, w + 1536, 64);
            _tile_dpbf16ps(0, 2, 5);
            _tile_dpbf16ps(1, 2, 7);
          }
          _tile_stored(0, &acc[0][0], 128);
          _tile_stored(1, &acc[0][16], 128);
          // PReLU, keep, residual; the layer's output as fp32 (the next residual) and hi / lo
          for (int q = 0; q < 16; ++q) {
            const int64_t n = j * 16 + q, at = ((c + 1) * Wn + n + 1) * 32;
            const __m512 kq = _mm512_set1_ps(keep[n]);
            for (int h = 0; h < 2; ++h) {
              const __m512 a = _mm512_load_ps(&acc[q][16 * h]);
              __m512 y = _mm512_mul_ps(_mm512_mask_mul_ps(a, _mm512_cmp_ps_mask(a, zero, _CMP_LT_OQ), a, slope), kq);
              if (l > 0) y = _mm512_add_ps(y, _mm512_loadu_ps(ms[cur] + at + 16 * h));
              _mm512_storeu_ps(ms[1 - cur] + at + 16 * h, y);
              split_bf16(y, hi[1 - cur] + at + 16 * h, lo[1 - cur] + at + 16 * h);
            }
          }
        }
      cur = 1 - cur;
      sync();
    }
    for (int64_t n = 0; n < N; ++n) {  // [C][N][F] -> out[b * N + n][f][c] (one vehicle's [F][C] in L1 at a time)
      float* dst = o + (b * N + n) * F * C;
      for (int c = r0; c < r1; ++c) {
        const float* src = ms[cur] + ((c + 1) * Wn + n + 1) * 32;
        for (int64_t f = 0; f < F; ++f) dst[f * C + c] = src[f];
      }
    }
    sync();
  }
#endif
}

// ---------------------------------------------------------------------------------------- GRUs on AMX
// vehicle_stage with the GRUs' matrix products on the tile unit, in split bf16 as the AMX TDE: 16 vehicles
// at a time (one tile of rows), all F input products of a GRU at once before its recurrence (they do not
// depend on the state: the encoder's inputs are the features, the decoder's the encoder's outputs), then
// per step the hidden product [16 x Hp] x [Hp x 3 Hp] on tiles and the gates (gates_rows) on vector
// registers. The products were two thirds of the fp32 vehicle stage's work. Weights packed by
// deploy/fused.py (_amx_gru): per 32-input block, 16-column block and hi / lo, a [16 pairs][16][2] bf16
// tile (inputs padded to a multiple of 32 with zeros); biases as [16 x 16] fp32 tiles, each row one
// block's biases, that start the accumulators.
#ifdef GSTCN_AMX
namespace {

// rows r < rows of a [16 x K] fp32 block (row r at src + r * ld) as hi / lo bf16 A tiles [KB][16][32], the
// inputs past K and the rows past `rows` zero.
inline void split_rows(const float* src, int64_t ld, int rows, int K, int KB, uint16_t* hi, uint16_t* lo) {
  for (int kb = 0; kb < KB; ++kb)
    for (int r = 0; r < 16; ++r)
      for (int half = 0; half < 2; ++half) {
        const int k0 = kb * 32 + half * 16;
        const int n = r < rows ? std::max(0, std::min(16, K - k0)) : 0;
        const __m512 v = _mm512_maskz_loadu_ps(static_cast<__mmask16>((1u << n) - 1), src + r * ld + k0);
        const int64_t at = (kb * 16 + r) * 32 + half * 16;
        split_bf16(v, hi + at, lo + at);
      }
}

// g (16 rows, row stride ld floats) = bias + A W for the 3 Hp = 16 Jb columns: A as split_rows leaves it,
// W packed [KB][Jb][hi, lo][512], bias tiles [Jb][256]. Two column blocks at a time (accumulators 0 and 1).
inline void tile_products(const uint16_t* ahi, const uint16_t* alo, int KB, const uint16_t* w, const float* bias,
                          int Jb, float* g, int64_t ld) {
  for (int j = 0; j < Jb; j += 2) {
    const bool two = j + 1 < Jb;
    _tile_loadd(0, bias + j * 256, 64);
    if (two) _tile_loadd(1, bias + (j + 1) * 256, 64);
    for (int kb = 0; kb < KB; ++kb) {
      const uint16_t* wb = w + (kb * Jb + j) * 1024;
      _tile_loadd(2, ahi + kb * 512, 64);
      _tile_loadd(3, alo + kb * 512, 64);
      _tile_loadd(4, wb, 64);
      _tile_loadd(5, wb + 512, 64);
      _tile_dpbf16ps(0, 2, 4);
      _tile_dpbf16ps(0, 2, 5);
      _tile_dpbf16ps(0, 3, 4);
      if (two) {
        _tile_loadd(6, wb + 1024, 64);
        _tile_loadd(7, wb + 1536, 64);
        _tile_dpbf16ps(1, 2, 6);
        _tile_dpbf16ps(1, 2, 7);
        _tile_dpbf16ps(1, 3, 6);
      }
    }
    _tile_stored(0, g + j * 16, ld * sizeof(float));
    if (two) _tile_stored(1, g + (j + 1) * 16, ld * sizeof(float));
  }
}

struct AmxGru {
  const uint16_t *wih, *whh;
  const float *bih, *bhh;
  int KBi;  // 32-input blocks of the input product
};

// scratch of one thread, kept between calls (allocated per call they were mapped and unmapped each time),
// for kGroups groups of 16 vehicles
constexpr int kGroups = 2;
struct AmxScratch {
  std::vector<float> raw;
  float* gi[kGroups];  // [F][16][G3]: a GRU's input products for the group's vehicles
  float* enc[kGroups];  // [F][16][Hp]: the encoder's outputs
  float* gh[kGroups];  // [16][G3]
  float* h[kGroups];  // [16][Hp]
  uint16_t *hi[kGroups], *lo[kGroups];  // [KB][16][32]
  void fit(int64_t F, int G3, int Hp, int KB) {
    const int64_t per = F * 16 * G3 + F * 16 * Hp + 16 * G3 + 16 * Hp + KB * 512;  // floats (hi + lo: KB * 512)
    const int64_t n = kGroups * per + 16;
    if (static_cast<int64_t>(raw.size()) < n) raw.assign(n, 0.0f);
    float* p = reinterpret_cast<float*>((reinterpret_cast<uintptr_t>(raw.data()) + 63) & ~uintptr_t(63));
    for (int g = 0; g < kGroups; ++g, p += per) {  // every part a multiple of 16 floats: 64-byte aligned
      gi[g] = p;
      enc[g] = gi[g] + F * 16 * G3;
      gh[g] = enc[g] + F * 16 * Hp;
      h[g] = gh[g] + 16 * G3;
      hi[g] = reinterpret_cast<uint16_t*>(h[g] + 16 * Hp);
      lo[g] = hi[g] + KB * 512;
    }
  }
};

// Vehicles m0 .. m0 + rows - 1 (rows <= 16 kGroups): vehicles<R>'s recurrences with the products on tiles.
// The groups of 16 go through each step together (the products of every group, then the gates of every
// group), so that one group's gates run on the vector units while the next group's products are still on
// the tile unit (one group alone waits for its products, then its gates, in turn).
void vehicles_amx(const float* seq, int64_t m0, int rows, int64_t F, int C, int H, int Hp, const AmxGru& e,
                  const AmxGru& d, const float* hw, const float* hb, int O, float* out, AmxScratch& s) {
  const int G3 = 3 * Hp, Jb = G3 / 16, KBh = (Hp + 31) / 32, groups = (rows + 15) / 16;
  int n[kGroups];
  for (int g = 0; g < groups; ++g) n[g] = std::min(16, rows - 16 * g);
  auto gru = [&](const AmxGru& w, bool last) {
    for (int g = 0; g < groups; ++g)  // the input products of every step
      for (int64_t t = 0; t < F; ++t) {
        if (last)  // the decoder is fed the encoder's outputs
          split_rows(s.enc[g] + t * 16 * Hp, Hp, n[g], Hp, w.KBi, s.hi[g], s.lo[g]);
        else
          split_rows(seq + (m0 + 16 * g) * F * C + t * C, F * C, n[g], C, w.KBi, s.hi[g], s.lo[g]);
        tile_products(s.hi[g], s.lo[g], w.KBi, w.wih, w.bih, Jb, s.gi[g] + t * 16 * G3, G3);
      }
    for (int64_t t = 0; t < F; ++t) {
      for (int g = 0; g < groups; ++g) {
        split_rows(s.h[g], Hp, 16, Hp, KBh, s.hi[g], s.lo[g]);
        tile_products(s.hi[g], s.lo[g], KBh, w.whh, w.bhh, Jb, s.gh[g], G3);
      }
      for (int g = 0; g < groups; ++g) {
        // the group's padding rows (past n[g]) keep their zero state: their products are computed with the
        // tile's other rows, their gates not
        gates_rows(s.gi[g] + t * 16 * G3, s.gh[g], s.h[g], G3, Hp, n[g], Hp);
        if (!last) {
          std::copy(s.h[g], s.h[g] + 16 * Hp, s.enc[g] + t * 16 * Hp);
          continue;
        }
        output_layer<16>(s.h[g], Hp, H, hw, hb, O, out + ((m0 + 16 * g) * F + t) * O, F * O, n[g]);
      }
    }
  };
  for (int g = 0; g < groups; ++g) std::fill(s.h[g], s.h[g] + 16 * Hp, 0.0f);
  gru(e, false);
  gru(d, true);  // from the encoder's final state
}

}  // namespace
#endif

// vehicle_stage with the GRUs on AMX (above): enc / dec [wih pack, whh pack, bih tiles, bhh tiles] as
// deploy/fused.py (_amx_gru) packs them, then head_w_t [H][O], head_b [O]; rows begin..end of seq [M, F, C].
void vehicle_stage_amx(const torch::Tensor& seq, const torch::Tensor& enc_wih, const torch::Tensor& enc_whh,
                       const torch::Tensor& enc_bih, const torch::Tensor& enc_bhh, const torch::Tensor& dec_wih,
                       const torch::Tensor& dec_whh, const torch::Tensor& dec_bih, const torch::Tensor& dec_bhh,
                       const torch::Tensor& head_w_t, const torch::Tensor& head_b, torch::Tensor& out, int64_t begin,
                       int64_t end) {
#ifndef GSTCN_AMX
  TORCH_CHECK(false, "this build has no AMX (the CPU lacks amx_bf16 / avx512_bf16)");
#else
  TORCH_CHECK(amx_available(), "the operating system refused this process the AMX tile state");
  check(seq, "seq", 3);
  check(out, "out", 3);
  const int64_t M = seq.size(0), F = seq.size(1), C = seq.size(2);
  const int H = static_cast<int>(head_w_t.size(0)), O = static_cast<int>(head_b.size(0));
  // packs [KB][Jb][2][16][16][2] int16, bias tiles [Jb][16][16] float32
  for (const auto* t : {&enc_wih, &enc_whh, &dec_wih, &dec_whh})
    TORCH_CHECK(t->scalar_type() == torch::kInt16 && t->is_contiguous() && t->dim() == 6 && t->size(2) == 2 &&
                    t->size(3) == 16 && t->size(4) == 16 && t->size(5) == 2,
                "AMX GRU weights: [KB, Jb, 2, 16, 16, 2] int16 packs");
  for (const auto* t : {&enc_bih, &enc_bhh, &dec_bih, &dec_bhh}) check(*t, "AMX GRU bias tiles", 3);
  const int Jb = static_cast<int>(enc_bih.size(0)), G3 = 16 * Jb, Hp = G3 / 3;
  TORCH_CHECK(G3 % 3 == 0 && Hp % kLanes == 0 && Hp >= H && Hp <= kMaxHidden && O <= kMaxOut, "hidden ", H,
              " (padded ", Hp, "), outputs ", O, ": beyond this kernel's limits");
  const int KBh = (Hp + 31) / 32;
  TORCH_CHECK(enc_wih.size(0) == (C + 31) / 32 && dec_wih.size(0) == KBh && enc_whh.size(0) == KBh &&
                  dec_whh.size(0) == KBh && enc_wih.size(1) == Jb && enc_whh.size(1) == Jb && dec_wih.size(1) == Jb &&
                  dec_whh.size(1) == Jb && head_w_t.size(1) == O,
              "AMX GRU weights do not match ", C, " features and ", Hp, " padded hidden units");
  for (const auto* t : {&enc_bih, &enc_bhh, &dec_bih, &dec_bhh})
    TORCH_CHECK(t->size(0) == Jb && t->size(1) == 16 && t->size(2) == 16, "AMX GRU bias tiles: [Jb, 16, 16]");
  TORCH_CHECK(out.size(0) == M && out.size(1) == F && out.size(2) == O, "out must be [M, F, outputs]");
  TORCH_CHECK(0 <= begin && begin <= end && end <= M, "rows ", begin, "..", end, " outside 0..", M);
  auto u16 = [](const torch::Tensor& t) { return reinterpret_cast<const uint16_t*>(t.data_ptr<int16_t>()); };
  const AmxGru e{u16(enc_wih), u16(enc_whh), enc_bih.data_ptr<float>(), enc_bhh.data_ptr<float>(),
                 static_cast<int>(enc_wih.size(0))};
  const AmxGru d{u16(dec_wih), u16(dec_whh), dec_bih.data_ptr<float>(), dec_bhh.data_ptr<float>(), KBh};
  const PaddedHead head(head_w_t, head_b);
  thread_local AmxScratch scratch;
  scratch.fit(F, G3, Hp, std::max(static_cast<int>(enc_wih.size(0)), KBh));
  const TileSession tiles;
  const float* sq = seq.data_ptr<float>();
  float* o = out.data_ptr<float>();
  for (int64_t m = begin; m < end; m += 16 * kGroups)
    vehicles_amx(sq, m, static_cast<int>(std::min<int64_t>(16 * kGroups, end - m)), F, static_cast<int>(C), H, Hp, e,
                 d, head.hw, head.hb, O, o, scratch);
#endif
}

// ---------------------------------------------------------------------------------------- the whole pass
// A predictor's threads: parts - 1 worker threads of its own plus the caller. Handing each stage to a
// Python thread pool cost a sleeping thread's wake-up (about 0.1 ms on these VMs) per stage, and each
// Python-level call on a worker a wait for the GIL; here the caller hands the whole forward pass over
// once, in C++, and the workers spin for `spin_ms` after a pass before they sleep (back-to-back calls find
// them awake; an idle predictor leaves the cores to the rest of the stack).
class Team {
 public:
  Team(int parts, double spin_ms) : parts_(std::max(1, parts)), spin_(std::chrono::duration<double, std::milli>(spin_ms)) {
    for (int i = 1; i < parts_; ++i) threads_.emplace_back([this, i] { work(i); });
  }
  ~Team() {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      stop_ = true;
    }
    wake_.notify_all();
    for (auto& t : threads_) t.join();
  }
  int parts() const { return parts_; }

  // job(i) on every part (the caller takes 0); returns when all have ended, rethrowing the first part's own
  // error (not the "another thread failed" of the parts it stopped).
  void run(const std::function<void(int)>& job) {
    TORCH_CHECK(getpid() == pid_, "this predictor's threads do not exist in a forked process: build the predictor "
                "after the fork");
    std::lock_guard<std::mutex> one_call(calls_);
    errors_.assign(parts_, nullptr);
    job_ = &job;
    done_.store(0, std::memory_order_relaxed);
    {
      std::lock_guard<std::mutex> lock(mutex_);
      ticket_.fetch_add(1, std::memory_order_release);
    }
    wake_.notify_all();
    try {
      job(0);
    } catch (...) {
      errors_[0] = std::current_exception();
    }
    for (int spins = 0; done_.load(std::memory_order_acquire) < parts_ - 1; ++spins)
      if (spins > 2000) std::this_thread::yield();
    std::exception_ptr first = nullptr;
    for (auto& e : errors_) {
      if (!e) continue;
      if (!first) first = e;
      try {
        std::rethrow_exception(e);
      } catch (const std::exception& x) {
        if (std::string(x.what()).find(kBroken) == std::string::npos) std::rethrow_exception(e);
      }
    }
    if (first) std::rethrow_exception(first);
  }

  static constexpr const char* kBroken = "another thread of this call failed";

 private:
  void work(int i) {
    uint64_t seen = 0;
    for (;;) {
      const auto until = std::chrono::steady_clock::now() + spin_;
      while (ticket_.load(std::memory_order_acquire) == seen && std::chrono::steady_clock::now() < until)
        GSTCN_RELAX();
      if (ticket_.load(std::memory_order_acquire) == seen) {
        std::unique_lock<std::mutex> lock(mutex_);
        wake_.wait(lock, [&] { return stop_ || ticket_.load(std::memory_order_acquire) != seen; });
        if (stop_) return;
      }
      seen = ticket_.load(std::memory_order_acquire);
      try {
        (*job_)(i);
      } catch (...) {
        errors_[i] = std::current_exception();
      }
      done_.fetch_add(1, std::memory_order_acq_rel);
    }
  }

  const int parts_;
  const pid_t pid_ = getpid();  // threads do not survive a fork
  const std::chrono::duration<double, std::milli> spin_;
  std::vector<std::thread> threads_;
  std::mutex mutex_, calls_;
  std::condition_variable wake_;
  bool stop_ = false;
  std::atomic<uint64_t> ticket_{0};
  std::atomic<int> done_{0};
  const std::function<void(int)>* job_ = nullptr;
  std::vector<std::exception_ptr> errors_;
};

// GSTCN's forward pass on the kernels, on the team's threads: spatial_stage (time steps split) and
// tail_stage (scenes split), the TDE (tde: 0 temporal_stage, 1 temporal_stage_amx, 2 temporal_stage_winograd),
// vehicle_stage (vehicle_stage_amx with tde 1) and params_stage (vehicles split), a barrier between the
// stages. Weights as deploy/fused.py packs them: spatial [embed_w, embed_b, gcn_w, gcn_b, prelu], tde
// [w0, w, bias, prelu], AMX [wpack, bias_tiles, prelu] or Winograd [w0, w, g0, g, bias, prelu], vehicle
// [10 tensors, vehicle_stage's]; buffers [spatial, feats, tail, raw, out, scratch...].
// fail_part >= 0 makes that part fail before the first barrier (for the tests of the error path).
void fused_forward(Team& team, const torch::Tensor& hist, const torch::Tensor& hist_mask,
                   const torch::Tensor& veh_mask, const std::vector<torch::Tensor>& sw, int64_t inputs,
                   bool observed, double pos_scale, bool use_gcn, int64_t adjacency, double min_distance,
                   bool own_or_neighbours, int64_t tde, const std::vector<torch::Tensor>& tw, int64_t F,
                   const std::vector<torch::Tensor>& vw, bool cv_residual, std::vector<torch::Tensor> bufs,
                   int64_t fail_part, torch::Tensor& stamps) {
  TORCH_CHECK(0 <= tde && tde <= 2, "fused_forward: tde must be 0 (fp32), 1 (AMX) or 2 (Winograd)");
  const bool amx = tde == 1;
  const size_t n_tw[3] = {4, 3, 6}, n_bufs[3] = {6, 7, 7};
  TORCH_CHECK(sw.size() == 5 && tw.size() == n_tw[tde] && vw.size() == 10 && bufs.size() == n_bufs[tde],
              "fused_forward: weights or buffers do not match the path");
  const int parts = team.parts();
  const int64_t B = hist.size(0), N = hist.size(1), T = hist.size(2), M = B * N;
  SpinBarrier barrier(parts);
  auto cut = [&](int64_t n, int i) { return std::make_pair(n * i / parts, n * (i + 1) / parts); };
  // stamps [parts][4] float64 (or empty): each part's clock (us) at its start, after the spatial stage's
  // barrier, after the TDE's barrier and at its end, for `gstcn bench infer`'s per-stage split
  const bool stamp = stamps.numel() > 0;
  TORCH_CHECK(!stamp || (stamps.scalar_type() == torch::kFloat64 && stamps.is_contiguous() && stamps.numel() == 4 * parts),
              "stamps must be an empty tensor or [parts, 4] float64");
  double* st = stamp ? stamps.data_ptr<double>() : nullptr;
  auto clock = [&](int i, int k) {
    if (stamp)
      st[i * 4 + k] = std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now().time_since_epoch()).count();
  };
  team.run([&](int i) {
    try {
      clock(i, 0);
      auto [s0, s1] = cut(B * T, i);
      spatial_stage(hist, hist_mask, veh_mask, sw[0], sw[1], sw[2], sw[3], sw[4], inputs, observed, pos_scale,
                    use_gcn, adjacency, min_distance, bufs[0], s0, s1);
      auto [b0, b1] = cut(B, i);
      tail_stage(hist, hist_mask, veh_mask, own_or_neighbours, min_distance, bufs[2], b0, b1);
      // before a barrier, so that the other parts are waiting there when this one fails
      TORCH_CHECK(i != fail_part, "part ", i, " failed on purpose (fail_part)");
      barrier.wait();
      clock(i, 1);
      if (amx)
        temporal_stage_amx(bufs[0], veh_mask, tw[0], tw[1], tw[2], F, bufs[5], bufs[6], bufs[1], i, parts, barrier);
      else if (tde == 2)
        temporal_stage_winograd(bufs[0], veh_mask, tw[0], tw[1], tw[2], tw[3], tw[4], tw[5], bufs[5], bufs[6], bufs[1],
                                i, parts, barrier);
      else
        temporal_stage(bufs[0], veh_mask, tw[0], tw[1], tw[2], tw[3], bufs[5], bufs[1], i, parts, barrier);
      barrier.wait();
      clock(i, 2);
      auto [m0, m1] = cut(M, i);
      (amx ? vehicle_stage_amx : vehicle_stage)(bufs[1], vw[0], vw[1], vw[2], vw[3], vw[4], vw[5], vw[6], vw[7],
                                                vw[8], vw[9], bufs[3], m0, m1);
      params_stage(bufs[3], bufs[2], cv_residual, pos_scale, bufs[4], m0, m1);
      clock(i, 3);
    } catch (...) {
      barrier.abort();  // the other parts raise at their next wait instead of waiting forever
      throw;
    }
  });
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("vehicle_stage", &vehicle_stage, "GSTCN's per-vehicle stage, rows begin..end (deploy/fused.py)",
        py::call_guard<py::gil_scoped_release>());
  m.def("spatial_stage", &spatial_stage, "GSTCN.spatial_stage, time steps begin..end (deploy/fused.py)",
        py::call_guard<py::gil_scoped_release>());
  m.def("params_stage", &params_stage, "models.common.to_params, rows begin..end (deploy/fused.py)",
        py::call_guard<py::gil_scoped_release>());
  py::class_<SpinBarrier>(m, "SpinBarrier", py::module_local())
      .def(py::init<int>())
      .def("wait", &SpinBarrier::wait, py::call_guard<py::gil_scoped_release>())
      .def("abort", &SpinBarrier::abort);
  m.def("temporal_stage", &temporal_stage, "GSTCN.temporal_stage (the TDE), thread part of parts (deploy/fused.py)",
        py::call_guard<py::gil_scoped_release>());
  m.def("temporal_stage_winograd", &temporal_stage_winograd,
        "GSTCN.temporal_stage by Winograd F(2,3) along the rows (deploy/fused.py)", py::call_guard<py::gil_scoped_release>());
  py::class_<Team>(m, "Team", py::module_local()).def(py::init<int, double>()).def_property_readonly("parts", &Team::parts);
  m.def("fused_forward", &fused_forward, "GSTCN's whole forward pass on the kernels (deploy/fused.py)",
        py::call_guard<py::gil_scoped_release>());
  m.def("amx_available", &amx_available, "whether this process may use the AMX tile unit");
  m.def("temporal_stage_amx", &temporal_stage_amx, "GSTCN.temporal_stage on AMX, split bf16 (deploy/fused.py)",
        py::call_guard<py::gil_scoped_release>());
  m.def("vehicle_stage_amx", &vehicle_stage_amx, "vehicle_stage with the GRUs' products on AMX, split bf16",
        py::call_guard<py::gil_scoped_release>());
  m.def("tail_stage", &tail_stage, "GSTCN.tail, scenes begin..end (deploy/fused.py)",
        py::call_guard<py::gil_scoped_release>());
}
