// Native XLA:CPU kernels as XLA FFI handlers: the selective scan (forward and backward, described
// below), the Mamba block's depthwise conv + SiLU (forward and backward) and a stable int32 argsort.
//
// Per row r, position t, channel d, state n (softplus != 0 applies the softplus to delta):
//   dt_t[d] = softplus(delta_t[d]) keep_t      (or delta_t[d] keep_t)
//   h_t[d, n] = exp(dt_t[d] A[d, n]) h_{t-1}[d, n] + dt_t[d] u_t[d] B_t[n]
//   y_t[d] = (sum_n C_t[n] h_t[d, n] + Dskip[d] u_t[d]) keep_t
// The caller adds a delta bias before and applies a silu(z) gate after. keep (R, L) is 0 / 1: a
// masked position leaves the state as it is and outputs 0. Shapes (row-major, float32): u, delta, y
// (R, L, D); B, C (R, L, N); A and dA (R, N, D); Dskip (D,), its gradient per row (R, D).
// reverse != 0 runs the recurrence from t = L-1 down to 0. live (R,) int32: rows with live == 0
// (all positions masked) are not computed; their outputs and gradients are written as zeros (exact:
// their dt is 0, so h stays 0 and every output is multiplied by keep = 0).
//
// One (D, N) state per row stays in cache for the whole sequence; rows are split over threads.
// The forward also writes the state entering every chunk of kChunk steps; the backward starts
// from those, recomputes one chunk's dt, states and decays into small buffers and runs the adjoint
// recurrence over them (one exp per state update in each direction). With dy_t = g_t keep_t:
//   G_t = C_t (x) dy_t + a_{t+1} G_{t+1},  q = G_t a_t h_{t-1}
//   du_t = dt_t sum_n G_t B_t + Dskip dy_t,  ddt_t = sum_n q A + u_t sum_n G_t B_t
//   ddelta_t = ddt_t keep_t sigmoid(delta_t)   (ddt_t keep_t without softplus)
//   dB_t = sum_d G_t dt_t u_t,   dC_t = sum_d dy_t h_t,   dA = sum_t q dt_t,   dDskip = sum_t dy_t u_t
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <thread>
#include <vector>

#if defined(__x86_64__) || defined(__i386__)
#include <xmmintrin.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kChunk = 64;

// exp for x <= 88 (here x = dt * A <= 0), written so the compiler vectorises it: Cephes' expf
// (x = k ln2 + r, |r| <= ln2 / 2, degree-6 polynomial, then 2^k from the exponent bits); relative
// error ~1e-7. Below -87 it returns ~1e-38 instead of a denormal or 0.
inline float FastExp(float x) {
  x = std::min(88.0f, std::max(-87.0f, x));
  const float k = std::floor(x * 1.44269504088896341f + 0.5f);
  // Two-step (Cody-Waite) reduction as fused multiply-adds, which -ffast-math cannot reassociate.
  const float r = __builtin_fmaf(k, 2.12194440e-4f, __builtin_fmaf(k, -0.693359375f, x));
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(k) + 127) << 23;
  return p * __builtin_bit_cast(float, bits);
}

// exp in double precision for x <= 0 (used on the D values of a step, not the D N state updates):
// x = k ln2 + r, |r| <= ln2 / 2, Taylor to r^12 (error < 1e-15), 2^k from the exponent bits.
// Below -700 it returns ~1e-304. Vectorises (4 lanes in AVX2, 8 in AVX-512).
inline double ExpNonPositive(double x) {
  x = std::max(-700.0, std::min(0.0, x));
  const double k = std::floor(x * 1.4426950408889634 + 0.5);
  const double r = __builtin_fma(k, -1.9082149292705877e-10, __builtin_fma(k, -0.6931471803691238, x));
  double p = 1.0 / 479001600.0;
  p = p * r + 1.0 / 39916800.0;
  p = p * r + 1.0 / 3628800.0;
  p = p * r + 1.0 / 362880.0;
  p = p * r + 1.0 / 40320.0;
  p = p * r + 1.0 / 5040.0;
  p = p * r + 1.0 / 720.0;
  p = p * r + 1.0 / 120.0;
  p = p * r + 1.0 / 24.0;
  p = p * r + 1.0 / 6.0;
  p = p * r + 0.5;
  p = p * r + 1.0;
  p = p * r + 1.0;
  // 2^k without a float -> int64 conversion (none in AVX2, it would keep the loop scalar): k + 1023 is
  // an integer in [0, 1023]; added to 2^52 it fills the low mantissa bits, and a shift by 52 moves it
  // into the exponent field.
  const double biased = k + (1023.0 + 4503599627370496.0);
  const uint64_t bits = __builtin_bit_cast(uint64_t, biased) << 52;
  return p * __builtin_bit_cast(double, bits);
}

// softplus(x) = max(x, 0) + log1p(exp(-|x|)) (jax.nn.softplus), in double and rounded once to float:
// with y = exp(-|x|) in (0, 1], log1p(y) = 2 atanh(s), s = y / (2 + y) <= 1/3, as its odd series
// to s^31 (truncation < 1e-15, no cancellation for small y).
inline float Softplus(float x) {
  const double y = ExpNonPositive(-std::fabs(static_cast<double>(x)));
  const double s = y / (2.0 + y), s2 = s * s;
  double p = 1.0 / 31.0;
  for (int j = 29; j >= 1; j -= 2) p = p * s2 + 1.0 / j;
  return static_cast<float>(std::max(static_cast<double>(x), 0.0) + 2.0 * s * p);
}

// d softplus / dx = sigmoid(x), in double and rounded once to float.
inline float Sigmoid(float x) {
  const double e = ExpNonPositive(-std::fabs(static_cast<double>(x)));
  return static_cast<float>(x >= 0.0f ? 1.0 / (1.0 + e) : e / (1.0 + e));
}

struct Dims {
  int64_t rows, length, d, n;
};

// Flush denormals to zero while a kernel runs (as XLA's own CPU threads do): decaying states reach
// denormal magnitudes, and arithmetic on denormals is ~100x slower on x86.
class ScopedFlushDenormal {
 public:
#if defined(__x86_64__) || defined(__i386__)
  ScopedFlushDenormal() : saved_(_mm_getcsr()) { _mm_setcsr(saved_ | 0x8040); }
  ~ScopedFlushDenormal() { _mm_setcsr(saved_); }

 private:
  unsigned int saved_;
#endif
};

// Runs fn(r) for every row, the rows split over threads when each thread gets >= min_work units of
// work (default ~2M state updates).
template <typename F>
void ParallelRows(int64_t rows, int64_t work_per_row, F&& fn, int64_t min_work = int64_t{1} << 21) {
  int64_t hw = std::max<int64_t>(1, std::thread::hardware_concurrency());
  int64_t threads = std::min<int64_t>({hw, rows, std::max<int64_t>(1, rows * work_per_row / min_work)});
  if (threads <= 1) {
    ScopedFlushDenormal ftz;
    for (int64_t r = 0; r < rows; ++r) fn(r);
    return;
  }
  // Rows are handed out one at a time, so a thread that shares its core with another XLA op does
  // fewer of them instead of holding the whole kernel back.
  std::atomic<int64_t> next{0};
  auto work = [&] {
    ScopedFlushDenormal ftz;
    for (int64_t r = next.fetch_add(1); r < rows; r = next.fetch_add(1)) fn(r);
  };
  std::vector<std::thread> pool;
  pool.reserve(threads - 1);
  for (int64_t k = 1; k < threads; ++k) pool.emplace_back(work);
  work();  // the calling thread takes rows too
  for (auto& t : pool) t.join();
}

inline int64_t TimeOf(int64_t step, int64_t length, bool reverse) {
  return reverse ? length - 1 - step : step;
}

// dt_t = softplus(delta_t) keep_t (or delta_t keep_t) into dt, and dt_t u_t into du.
inline void PrepareStep(int64_t D, const float* __restrict delta_t, const float* __restrict u_t, float keep,
                        bool softplus, float* __restrict dt, float* __restrict dtu) {
  if (softplus) {
    for (int64_t di = 0; di < D; ++di) dt[di] = Softplus(delta_t[di]) * keep;
  } else {
    for (int64_t di = 0; di < D; ++di) dt[di] = delta_t[di] * keep;
  }
  for (int64_t di = 0; di < D; ++di) dtu[di] = dt[di] * u_t[di];
}

// kLanes channels as one vector (GCC / Clang vector extension): one AVX-512 register where the
// build targets AVX-512 (-march=native on such a CPU; with -mprefer-vector-width=512 the compiler
// keeps it one register), else one AVX2 register. Loaded and stored through memcpy so no alignment
// is assumed. Each lane is one channel, so the lane count changes no forward result; only the
// backward's sums over channels (SumLanes) group their terms differently.
#if defined(__AVX512F__)
constexpr int64_t kLanes = 16;
#else
constexpr int64_t kLanes = 8;
#endif
typedef float VecF __attribute__((vector_size(kLanes * sizeof(float))));

inline VecF LoadV(const float* p) {
  VecF v;
  std::memcpy(&v, p, sizeof v);
  return v;
}

inline void StoreV(float* p, VecF v) { std::memcpy(p, &v, sizeof v); }

// One step of the recurrence for one row: h <- exp(dt A) h + (dt u) B, acc = sum_n C h. The state
// and A are laid out (N, D), so every inner loop runs over the contiguous channel axis; channels go
// in blocks of kLanes whose dt, dt u and acc stay in registers over all n (the sum over n is in the
// same order for every channel as in the scalar tail). With `decay`, the step's exp(dt A) are
// stored there too.
inline void Step(int64_t D, int64_t N, const float* __restrict dt, const float* __restrict dtu,
                 const float* __restrict a_r, const float* __restrict b_t, const float* __restrict c_t,
                 float* __restrict h, float* __restrict acc, float* __restrict decay = nullptr) {
  int64_t d0 = 0;
  for (; d0 + kLanes <= D; d0 += kLanes) {
    const VecF dtv = LoadV(dt + d0), dtuv = LoadV(dtu + d0);
    VecF accv = {};
    for (int64_t ni = 0; ni < N; ++ni) {
      const VecF x = dtv * LoadV(a_r + ni * D + d0);
      VecF a;
      for (int64_t l = 0; l < kLanes; ++l) a[l] = FastExp(x[l]);
      const VecF hv = a * LoadV(h + ni * D + d0) + dtuv * b_t[ni];
      if (decay != nullptr) StoreV(decay + ni * D + d0, a);
      StoreV(h + ni * D + d0, hv);
      accv += hv * c_t[ni];
    }
    StoreV(acc + d0, accv);
  }
  for (; d0 < D; ++d0) {
    float accd = 0.f;
    for (int64_t ni = 0; ni < N; ++ni) {
      const float a = FastExp(dt[d0] * a_r[ni * D + d0]);
      const float hv = a * h[ni * D + d0] + dtu[d0] * b_t[ni];
      if (decay != nullptr) decay[ni * D + d0] = a;
      h[ni * D + d0] = hv;
      accd += hv * c_t[ni];
    }
    acc[d0] = accd;
  }
}

// dB_t[n] and dC_t[n] are sums over channels: they are kept as kLanes partial sums in one vector
// and added in a fixed order at the end (a single running float sum cannot be vectorised
// without reordering it, and its chain of dependent adds would bound the whole loop).
inline float SumLanes(VecF v) {
  float s = 0.f;
  for (int64_t l = 0; l < kLanes; ++l) s += v[l];
  return s;
}

// The adjoint of one state index n at one step, over all channels: accumulates dA[n, :], the two
// per-channel sums du_t / ddt_t need, and returns (dB_t[n], dC_t[n]).
inline void AdjointState(int64_t D, float bn, float cn, const float* __restrict dt_t,
                         const float* __restrict dtu_t, const float* __restrict dy_t,
                         const float* __restrict an, const float* __restrict decay_n,
                         const float* __restrict ht, const float* __restrict hp,
                         float* __restrict cd, float* __restrict dan, float* __restrict sum_gb,
                         float* __restrict sum_qa, float* db_out, float* dc_out) {
  VecF db = {}, dc = {};
  int64_t d0 = 0;
  for (; d0 + kLanes <= D; d0 += kLanes) {
    const VecF a = LoadV(decay_n + d0), dy = LoadV(dy_t + d0);
    const VecF g = cn * dy + LoadV(cd + d0);
    const VecF q = g * a * LoadV(hp + d0);
    StoreV(sum_gb + d0, LoadV(sum_gb + d0) + g * bn);
    StoreV(sum_qa + d0, LoadV(sum_qa + d0) + q * LoadV(an + d0));
    StoreV(dan + d0, LoadV(dan + d0) + q * LoadV(dt_t + d0));
    db += g * LoadV(dtu_t + d0);
    dc += dy * LoadV(ht + d0);
    StoreV(cd + d0, a * g);
  }
  for (; d0 < D; ++d0) {  // channels past the last multiple of kLanes go to lane 0
    const float a = decay_n[d0];
    const float g = cn * dy_t[d0] + cd[d0];
    const float q = g * a * hp[d0];
    sum_gb[d0] += g * bn;
    sum_qa[d0] += q * an[d0];
    dan[d0] += q * dt_t[d0];
    db[0] += g * dtu_t[d0];
    dc[0] += dy_t[d0] * ht[d0];
    cd[d0] = a * g;
  }
  *db_out = SumLanes(db);
  *dc_out = SumLanes(dc);
}

ffi::Error CheckShapes(ffi::Buffer<ffi::F32>& u, ffi::Buffer<ffi::F32>& delta, ffi::Buffer<ffi::F32>& A,
                       ffi::Buffer<ffi::F32>& B, ffi::Buffer<ffi::F32>& C, ffi::Buffer<ffi::F32>& dskip,
                       ffi::Buffer<ffi::F32>& keep, ffi::Buffer<ffi::S32>& live, Dims* s) {
  auto du = u.dimensions(), da = A.dimensions(), db = B.dimensions();
  if (du.size() != 3 || da.size() != 3 || db.size() != 3) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "scan_cpu: u, A, B must be rank 3");
  }
  *s = Dims{du[0], du[1], du[2], db[2]};
  if (delta.dimensions().size() != 3 || delta.element_count() != u.element_count() ||
      C.element_count() != B.element_count() || db[0] != s->rows || db[1] != s->length ||
      da[0] != s->rows || da[1] != s->n || da[2] != s->d) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "scan_cpu: inconsistent shapes");
  }
  if (dskip.element_count() != s->d || keep.element_count() != s->rows * s->length ||
      live.element_count() != s->rows) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "scan_cpu: Dskip must be (D,), keep (R, L) and live (R,)");
  }
  return ffi::Error::Success();
}

// Outputs y and the state entering every chunk of kChunk steps (R, ceil(L / kChunk), N, D), the
// residual the backward starts from.
ffi::Error ScanFwdImpl(ffi::Buffer<ffi::F32> u, ffi::Buffer<ffi::F32> delta, ffi::Buffer<ffi::F32> A,
                       ffi::Buffer<ffi::F32> B, ffi::Buffer<ffi::F32> C, ffi::Buffer<ffi::F32> dskip,
                       ffi::Buffer<ffi::F32> keep, ffi::Buffer<ffi::S32> live, int64_t reverse,
                       int64_t softplus, ffi::ResultBuffer<ffi::F32> y, ffi::ResultBuffer<ffi::F32> starts) {
  Dims s;
  if (auto e = CheckShapes(u, delta, A, B, C, dskip, keep, live, &s); e.failure()) return e;
  const int32_t* plive = live.typed_data();
  const float *pu = u.typed_data(), *pde = delta.typed_data(), *pa = A.typed_data();
  const float *pb = B.typed_data(), *pc = C.typed_data(), *pds = dskip.typed_data(), *pk = keep.typed_data();
  float* py = y->typed_data();
  float* ps = starts->typed_data();
  const int64_t L = s.length, D = s.d, N = s.n, DN = s.d * s.n, chunks = (L + kChunk - 1) / kChunk;
  if (starts->element_count() != s.rows * chunks * DN) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "scan_cpu: starts has the wrong size");
  }
  const bool rev = reverse != 0, sp = softplus != 0;
  ParallelRows(s.rows, L * DN, [&](int64_t r) {
    if (!plive[r]) {
      std::fill(py + r * L * D, py + (r + 1) * L * D, 0.f);
      std::fill(ps + r * chunks * DN, ps + (r + 1) * chunks * DN, 0.f);
      return;
    }
    std::vector<float> h(DN, 0.f), acc(D), dt(D), dtu(D);
    const float* a_r = pa + r * DN;
    for (int64_t st = 0; st < L; ++st) {
      if (st % kChunk == 0) std::copy(h.begin(), h.end(), ps + (r * chunks + st / kChunk) * DN);
      const int64_t t = TimeOf(st, L, rev), off_d = (r * L + t) * D, off_n = (r * L + t) * N;
      const float k = pk[r * L + t];
      PrepareStep(D, pde + off_d, pu + off_d, k, sp, dt.data(), dtu.data());
      Step(D, N, dt.data(), dtu.data(), a_r, pb + off_n, pc + off_n, h.data(), acc.data());
      for (int64_t di = 0; di < D; ++di) py[off_d + di] = (acc[di] + pds[di] * pu[off_d + di]) * k;
    }
  });
  return ffi::Error::Success();
}

ffi::Error ScanBwdImpl(ffi::Buffer<ffi::F32> u, ffi::Buffer<ffi::F32> delta, ffi::Buffer<ffi::F32> A,
                       ffi::Buffer<ffi::F32> B, ffi::Buffer<ffi::F32> C, ffi::Buffer<ffi::F32> dskip,
                       ffi::Buffer<ffi::F32> keep, ffi::Buffer<ffi::S32> live, ffi::Buffer<ffi::F32> g,
                       ffi::Buffer<ffi::F32> starts_in, int64_t reverse, int64_t softplus,
                       ffi::ResultBuffer<ffi::F32> du, ffi::ResultBuffer<ffi::F32> ddelta,
                       ffi::ResultBuffer<ffi::F32> dA, ffi::ResultBuffer<ffi::F32> dB,
                       ffi::ResultBuffer<ffi::F32> dC, ffi::ResultBuffer<ffi::F32> dDskip) {
  Dims s;
  if (auto e = CheckShapes(u, delta, A, B, C, dskip, keep, live, &s); e.failure()) return e;
  if (g.element_count() != u.element_count()) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "scan_cpu: the output cotangent must have u's shape");
  }
  const int32_t* plive = live.typed_data();
  const float *pu = u.typed_data(), *pde = delta.typed_data(), *pa = A.typed_data();
  const float *pb = B.typed_data(), *pc = C.typed_data(), *pds = dskip.typed_data(), *pk = keep.typed_data();
  const float* pg = g.typed_data();
  float *gu = du->typed_data(), *gde = ddelta->typed_data(), *ga = dA->typed_data();
  float *gb = dB->typed_data(), *gc = dC->typed_data(), *gds = dDskip->typed_data();
  const int64_t L = s.length, D = s.d, N = s.n, DN = s.d * s.n;
  const bool rev = reverse != 0, sp = softplus != 0;
  const int64_t chunks = (L + kChunk - 1) / kChunk;
  if (starts_in.element_count() != s.rows * chunks * DN) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "scan_cpu: starts has the wrong size");
  }
  const float* pst = starts_in.typed_data();
  ParallelRows(s.rows, 2 * L * DN, [&](int64_t r) {
    if (!plive[r]) {
      std::fill(gu + r * L * D, gu + (r + 1) * L * D, 0.f);
      std::fill(gde + r * L * D, gde + (r + 1) * L * D, 0.f);
      std::fill(gb + r * L * N, gb + (r + 1) * L * N, 0.f);
      std::fill(gc + r * L * N, gc + (r + 1) * L * N, 0.f);
      std::fill(ga + r * DN, ga + (r + 1) * DN, 0.f);
      std::fill(gds + r * D, gds + (r + 1) * D, 0.f);
      return;
    }
    std::vector<float> buf(kChunk * DN), dec(kChunk * DN), dtc(kChunk * D), dtuc(kChunk * D);
    std::vector<float> h(DN, 0.f), carry(DN, 0.f), dA_acc(DN, 0.f), dD_acc(D, 0.f);
    std::vector<float> acc(D), sgb(D), sqa(D), dy(D);
    const float* starts = pst + r * chunks * DN;
    const float* a_r = pa + r * DN;
    for (int64_t c = chunks - 1; c >= 0; --c) {
      const int64_t s0 = c * kChunk, s1 = std::min(L, (c + 1) * kChunk);
      std::copy(starts + c * DN, starts + (c + 1) * DN, h.begin());
      for (int64_t st = s0; st < s1; ++st) {
        const int64_t t = TimeOf(st, L, rev), off_d = (r * L + t) * D, off_n = (r * L + t) * N;
        float* dt = dtc.data() + (st - s0) * D;
        float* dtu = dtuc.data() + (st - s0) * D;
        PrepareStep(D, pde + off_d, pu + off_d, pk[r * L + t], sp, dt, dtu);
        Step(D, N, dt, dtu, a_r, pb + off_n, pc + off_n, h.data(), acc.data(), dec.data() + (st - s0) * DN);
        std::copy(h.begin(), h.end(), buf.begin() + (st - s0) * DN);
      }
      for (int64_t st = s1 - 1; st >= s0; --st) {
        const int64_t t = TimeOf(st, L, rev);
        const int64_t off_d = (r * L + t) * D, off_n = (r * L + t) * N;
        const float k = pk[r * L + t];
        const float* h_t = buf.data() + (st - s0) * DN;
        const float* h_prev = st > s0 ? buf.data() + (st - s0 - 1) * DN : starts + c * DN;
        const float* dec_t = dec.data() + (st - s0) * DN;
        const float* dt = dtc.data() + (st - s0) * D;
        const float* dtu = dtuc.data() + (st - s0) * D;
        const float* b_t = pb + off_n;
        const float* c_t = pc + off_n;
        const float* u_t = pu + off_d;
        for (int64_t di = 0; di < D; ++di) {
          dy[di] = pg[off_d + di] * k;
          dD_acc[di] += dy[di] * u_t[di];
          sgb[di] = 0.f;
          sqa[di] = 0.f;
        }
        for (int64_t ni = 0; ni < N; ++ni) {
          AdjointState(D, b_t[ni], c_t[ni], dt, dtu, dy.data(), a_r + ni * D, dec_t + ni * D, h_t + ni * D,
                       h_prev + ni * D, carry.data() + ni * D, dA_acc.data() + ni * D, sgb.data(), sqa.data(),
                       gb + off_n + ni, gc + off_n + ni);
        }
        const float* __restrict de_t = pde + off_d;
        float* __restrict gu_t = gu + off_d;
        float* __restrict gde_t = gde + off_d;
        float* __restrict ddt = sqa.data();
        for (int64_t di = 0; di < D; ++di) {
          gu_t[di] = dt[di] * sgb[di] + pds[di] * dy[di];
          ddt[di] = (ddt[di] + u_t[di] * sgb[di]) * k;
        }
        if (sp) {
          for (int64_t di = 0; di < D; ++di) gde_t[di] = ddt[di] * Sigmoid(de_t[di]);
        } else {
          for (int64_t di = 0; di < D; ++di) gde_t[di] = ddt[di];
        }
      }
    }
    std::copy(dA_acc.begin(), dA_acc.end(), ga + r * DN);
    std::copy(dD_acc.begin(), dD_acc.end(), gds + r * D);
  });
  return ffi::Error::Success();
}

// ---------------------------------------------------------------------------------------------
// The Mamba block's depthwise conv over L with its SiLU: x (R, L, C), kernel (K, C), bias (C,);
// causal: pre_t = bias + sum_k kernel[k] x_{t-(K-1)+k}; anti-causal: pre_t = bias + sum_k kernel[k]
// x_{t+(K-1)-k} (zero outside 0..L-1); out = silu(pre). The backward recomputes pre and returns dx
// and per-row partial kernel / bias gradients (R, K, C), (R, C).

ffi::Error CheckConv(ffi::Buffer<ffi::F32>& x, ffi::Buffer<ffi::F32>& kernel, ffi::Buffer<ffi::F32>& bias,
                     int64_t* rows, int64_t* length, int64_t* ch, int64_t* ks) {
  auto dx = x.dimensions(), dk = kernel.dimensions();
  if (dx.size() != 3 || dk.size() != 2 || dk[1] != dx[2] || bias.element_count() != dx[2]) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "conv1d: x (R, L, C), kernel (K, C), bias (C,)");
  }
  *rows = dx[0];
  *length = dx[1];
  *ch = dx[2];
  *ks = dk[0];
  return ffi::Error::Success();
}

// pre-activation of row r at time t into out[0..C).
inline void ConvPre(const float* __restrict xr, const float* __restrict kern, const float* __restrict bias,
                    int64_t L, int64_t C, int64_t K, int64_t t, bool anti, float* __restrict out) {
  for (int64_t c = 0; c < C; ++c) out[c] = bias[c];
  for (int64_t k = 0; k < K; ++k) {
    const int64_t src = anti ? t + (K - 1) - k : t - (K - 1) + k;
    if (src < 0 || src >= L) continue;
    const float* __restrict xs = xr + src * C;
    const float* __restrict kk = kern + k * C;
    for (int64_t c = 0; c < C; ++c) out[c] += kk[c] * xs[c];
  }
}

inline float SigmoidF(float v) { return 1.0f / (1.0f + FastExp(-v)); }

ffi::Error ConvFwdImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> kernel, ffi::Buffer<ffi::F32> bias,
                       int64_t anti_causal, ffi::ResultBuffer<ffi::F32> out) {
  int64_t R, L, C, K;
  if (auto e = CheckConv(x, kernel, bias, &R, &L, &C, &K); e.failure()) return e;
  const float *px = x.typed_data(), *pk = kernel.typed_data(), *pb = bias.typed_data();
  float* po = out->typed_data();
  const bool anti = anti_causal != 0;
  ParallelRows(R, L * C, [&](int64_t r) {
    const float* xr = px + r * L * C;
    float* orow = po + r * L * C;
    for (int64_t t = 0; t < L; ++t) {
      float* o = orow + t * C;
      ConvPre(xr, pk, pb, L, C, K, t, anti, o);
      for (int64_t c = 0; c < C; ++c) o[c] = o[c] * SigmoidF(o[c]);
    }
  }, int64_t{1} << 18);
  return ffi::Error::Success();
}

ffi::Error ConvBwdImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> kernel, ffi::Buffer<ffi::F32> bias,
                       ffi::Buffer<ffi::F32> g, int64_t anti_causal, ffi::ResultBuffer<ffi::F32> dx,
                       ffi::ResultBuffer<ffi::F32> dkernel, ffi::ResultBuffer<ffi::F32> dbias) {
  int64_t R, L, C, K;
  if (auto e = CheckConv(x, kernel, bias, &R, &L, &C, &K); e.failure()) return e;
  if (g.element_count() != x.element_count()) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "conv1d: the output cotangent must have x's shape");
  }
  const float *px = x.typed_data(), *pk = kernel.typed_data(), *pb = bias.typed_data(), *pg = g.typed_data();
  float *gx = dx->typed_data(), *gk = dkernel->typed_data(), *gb = dbias->typed_data();
  const bool anti = anti_causal != 0;
  ParallelRows(R, 2 * L * C, [&](int64_t r) {
    const float* xr = px + r * L * C;
    const float* grow = pg + r * L * C;
    std::vector<float> dpre(L * C);
    float* dk = gk + r * K * C;
    float* db = gb + r * C;
    std::fill(dk, dk + K * C, 0.f);
    std::fill(db, db + C, 0.f);
    for (int64_t t = 0; t < L; ++t) {
      float* dp = dpre.data() + t * C;
      ConvPre(xr, pk, pb, L, C, K, t, anti, dp);
      const float* gt = grow + t * C;
      for (int64_t c = 0; c < C; ++c) {
        const float v = dp[c], sg = SigmoidF(v);
        dp[c] = gt[c] * sg * (1.0f + v * (1.0f - sg));
        db[c] += dp[c];
      }
      for (int64_t k = 0; k < K; ++k) {
        const int64_t src = anti ? t + (K - 1) - k : t - (K - 1) + k;
        if (src < 0 || src >= L) continue;
        const float* xs = xr + src * C;
        float* dkk = dk + k * C;
        for (int64_t c = 0; c < C; ++c) dkk[c] += dp[c] * xs[c];
      }
    }
    // dx_s = sum_k kernel[k] dpre_{t(s, k)}, t the output position that read x_s through tap k.
    float* gxr = gx + r * L * C;
    for (int64_t sidx = 0; sidx < L; ++sidx) {
      float* o = gxr + sidx * C;
      for (int64_t c = 0; c < C; ++c) o[c] = 0.f;
      for (int64_t k = 0; k < K; ++k) {
        const int64_t t = anti ? sidx - (K - 1) + k : sidx + (K - 1) - k;
        if (t < 0 || t >= L) continue;
        const float* dp = dpre.data() + t * C;
        const float* kk = pk + k * C;
        for (int64_t c = 0; c < C; ++c) o[c] += kk[c] * dp[c];
      }
    }
  }, int64_t{1} << 18);
  return ffi::Error::Success();
}

// Stable argsort of int32 keys along the last axis (perm[i] = the row of the i-th smallest key,
// ties in row order): LSD radix sort over the keys with the sign bit flipped (so unsigned order is
// signed order), 8-bit digits, one counting pass for all four histograms, and the passes whose
// digit is the same for every key skipped. O(n) per row instead of a comparison sort's O(n log n).
ffi::Error ArgsortImpl(ffi::Buffer<ffi::S32> keys, ffi::ResultBuffer<ffi::S32> perm) {
  const auto dims = keys.dimensions();
  const int64_t n = dims.size() == 0 ? 1 : dims.back();
  if (n == 0) return ffi::Error::Success();
  if (n >= (int64_t{1} << 31)) return ffi::Error(ffi::ErrorCode::kInvalidArgument, "argsort: too many keys");
  const int64_t rows = static_cast<int64_t>(keys.element_count()) / n;
  const int32_t* kin = keys.typed_data();
  int32_t* pout = perm->typed_data();
  ParallelRows(rows, n, [&](int64_t r) {
    std::vector<uint32_t> k0(n), k1(n);
    std::vector<int32_t> i0(n), i1(n);
    std::vector<int64_t> hist(4 * 256, 0);
    const int32_t* kr = kin + r * n;
    for (int64_t i = 0; i < n; ++i) {
      const uint32_t k = static_cast<uint32_t>(kr[i]) ^ 0x80000000u;
      k0[i] = k;
      i0[i] = static_cast<int32_t>(i);
      for (int p = 0; p < 4; ++p) ++hist[p * 256 + ((k >> (8 * p)) & 255u)];
    }
    for (int p = 0; p < 4; ++p) {
      int64_t* h = hist.data() + p * 256;
      if (*std::max_element(h, h + 256) == n) continue;  // every key has this digit: order unchanged
      int64_t sum = 0;
      for (int b = 0; b < 256; ++b) {
        const int64_t c = h[b];
        h[b] = sum;
        sum += c;
      }
      for (int64_t i = 0; i < n; ++i) {
        const int64_t dst = h[(k0[i] >> (8 * p)) & 255u]++;
        k1[dst] = k0[i];
        i1[dst] = i0[i];
      }
      k0.swap(k1);
      i0.swap(i1);
    }
    std::copy(i0.begin(), i0.end(), pout + r * n);
  }, int64_t{1} << 20);
  return ffi::Error::Success();
}

}  // namespace

// The inputs both scan handlers take first (the arguments CheckShapes checks).
static auto ScanInputs() {
  return ffi::Ffi::Bind()
      .Arg<ffi::Buffer<ffi::F32>>()   // u
      .Arg<ffi::Buffer<ffi::F32>>()   // delta
      .Arg<ffi::Buffer<ffi::F32>>()   // A
      .Arg<ffi::Buffer<ffi::F32>>()   // B
      .Arg<ffi::Buffer<ffi::F32>>()   // C
      .Arg<ffi::Buffer<ffi::F32>>()   // Dskip
      .Arg<ffi::Buffer<ffi::F32>>()   // keep
      .Arg<ffi::Buffer<ffi::S32>>();  // live
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(MambakdScanFwd, ScanFwdImpl,
                              ScanInputs()
                                  .Attr<int64_t>("reverse")
                                  .Attr<int64_t>("softplus")
                                  .Ret<ffi::Buffer<ffi::F32>>()   // y
                                  .Ret<ffi::Buffer<ffi::F32>>()); // starts

XLA_FFI_DEFINE_HANDLER_SYMBOL(MambakdScanBwd, ScanBwdImpl,
                              ScanInputs()
                                  .Arg<ffi::Buffer<ffi::F32>>()   // cotangent of y
                                  .Arg<ffi::Buffer<ffi::F32>>()   // starts
                                  .Attr<int64_t>("reverse")
                                  .Attr<int64_t>("softplus")
                                  .Ret<ffi::Buffer<ffi::F32>>()   // du
                                  .Ret<ffi::Buffer<ffi::F32>>()   // ddelta
                                  .Ret<ffi::Buffer<ffi::F32>>()   // dA
                                  .Ret<ffi::Buffer<ffi::F32>>()   // dB
                                  .Ret<ffi::Buffer<ffi::F32>>()   // dC
                                  .Ret<ffi::Buffer<ffi::F32>>()); // dDskip per row

XLA_FFI_DEFINE_HANDLER_SYMBOL(MambakdConvFwd, ConvFwdImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()   // x
                                  .Arg<ffi::Buffer<ffi::F32>>()   // kernel
                                  .Arg<ffi::Buffer<ffi::F32>>()   // bias
                                  .Attr<int64_t>("anti_causal")
                                  .Ret<ffi::Buffer<ffi::F32>>()); // silu(conv)

XLA_FFI_DEFINE_HANDLER_SYMBOL(MambakdConvBwd, ConvBwdImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()   // x
                                  .Arg<ffi::Buffer<ffi::F32>>()   // kernel
                                  .Arg<ffi::Buffer<ffi::F32>>()   // bias
                                  .Arg<ffi::Buffer<ffi::F32>>()   // cotangent of the output
                                  .Attr<int64_t>("anti_causal")
                                  .Ret<ffi::Buffer<ffi::F32>>()   // dx
                                  .Ret<ffi::Buffer<ffi::F32>>()   // dkernel per row
                                  .Ret<ffi::Buffer<ffi::F32>>()); // dbias per row

XLA_FFI_DEFINE_HANDLER_SYMBOL(MambakdArgsortS32, ArgsortImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::S32>>()   // keys
                                  .Ret<ffi::Buffer<ffi::S32>>()); // stable argsort along the last axis
