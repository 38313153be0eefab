// Selective-scan recurrence for XLA:CPU, as two XLA FFI handlers (forward and backward).
//
// Per row r, channel d, state n (A, dt, u, B, C already prepared; the caller handles the delta
// bias / softplus / mask, the D skip and the silu(z) gate):
//   h_t[d, n] = exp(dt_t[d] A[d, n]) h_{t-1}[d, n] + dt_t[d] u_t[d] B_t[n],   y_t[d] = sum_n C_t[n] h_t[d, n]
// Shapes (row-major, float32): u, dt, y (R, L, D); B, C (R, L, N); A and dA (R, N, D).
// reverse != 0 runs the recurrence from t = L-1 down to 0. live (R,) int32: rows with live == 0
// (all positions masked) are not computed; their outputs are written as zeros (exact: their dt is 0,
// so h stays 0, and the caller zeroes their output and input gradients).
//
// One (D, N) state per row stays in cache for the whole sequence; rows are split over threads.
// The forward also writes the state entering every chunk of kChunk steps; the backward starts
// from those, recomputes one chunk's states and decays into small buffers and runs the adjoint
// recurrence over them (one exp per state update in each direction):
//   G_t = C_t (x) dy_t + a_{t+1} G_{t+1},  q = G_t a_t h_{t-1}
//   du_t = dt_t sum_n G_t B_t,  ddt_t = sum_n q A + u_t sum_n G_t B_t
//   dB_t = sum_d G_t dt_t u_t,   dC_t = sum_d dy_t h_t,   dA = sum_t q dt_t
#include <algorithm>
#include <cmath>
#include <cstdint>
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

template <typename F>
void ParallelRows(int64_t rows, int64_t work_per_row, F&& fn) {
  int64_t hw = std::max<int64_t>(1, std::thread::hardware_concurrency());
  // Threads only pay off when there is enough work (~>= 2M state updates each).
  int64_t threads = std::min<int64_t>({hw, rows, std::max<int64_t>(1, rows * work_per_row / (1 << 21))});
  if (threads <= 1) {
    ScopedFlushDenormal ftz;
    for (int64_t r = 0; r < rows; ++r) fn(r);
    return;
  }
  std::vector<std::thread> pool;
  pool.reserve(threads);
  for (int64_t k = 0; k < threads; ++k) {
    pool.emplace_back([&, k] {
      ScopedFlushDenormal ftz;
      for (int64_t r = k; r < rows; r += threads) fn(r);
    });
  }
  for (auto& t : pool) t.join();
}

inline int64_t TimeOf(int64_t step, int64_t length, bool reverse) {
  return reverse ? length - 1 - step : step;
}

// One forward step of row `r` at time t: h <- a h + x B; writes y_t (if y != nullptr). The state
// and A are laid out (N, D), so every inner loop runs over the contiguous channel axis.
inline void Step(const Dims& s, const float* __restrict u, const float* __restrict dt,
                 const float* __restrict A, const float* __restrict B, const float* __restrict C,
                 float* __restrict h, float* __restrict y, float* __restrict acc, int64_t r, int64_t t,
                 float* __restrict decay = nullptr) {
  const int64_t D = s.d, N = s.n;
  const float* __restrict u_t = u + (r * s.length + t) * D;
  const float* __restrict dt_t = dt + (r * s.length + t) * D;
  const float* __restrict b_t = B + (r * s.length + t) * N;
  const float* __restrict c_t = C + (r * s.length + t) * N;
  const float* __restrict a_r = A + r * D * N;
  for (int64_t di = 0; di < D; ++di) acc[di] = 0.f;
  for (int64_t ni = 0; ni < N; ++ni) {
    const float bn = b_t[ni], cn = c_t[ni];
    const float* __restrict an = a_r + ni * D;
    float* __restrict hn = h + ni * D;
    if (decay != nullptr) {
      float* __restrict dn = decay + ni * D;
      for (int64_t di = 0; di < D; ++di) {
        const float a = FastExp(dt_t[di] * an[di]);
        const float hv = a * hn[di] + dt_t[di] * u_t[di] * bn;
        dn[di] = a;
        hn[di] = hv;
        acc[di] += hv * cn;
      }
    } else {
      for (int64_t di = 0; di < D; ++di) {
        const float hv = FastExp(dt_t[di] * an[di]) * hn[di] + dt_t[di] * u_t[di] * bn;
        hn[di] = hv;
        acc[di] += hv * cn;
      }
    }
  }
  if (y != nullptr) {
    float* __restrict y_t = y + (r * s.length + t) * D;
    for (int64_t di = 0; di < D; ++di) y_t[di] = acc[di];
  }
}

// The adjoint of one state index n at one step, over all channels: accumulates dA[n, :], the two
// per-channel sums du_t / ddt_t need, and returns (dB_t[n], dC_t[n]).
inline void AdjointState(int64_t D, float bn, float cn, const float* __restrict dt_t,
                         const float* __restrict u_t, const float* __restrict dy_t,
                         const float* __restrict an, const float* __restrict decay_n,
                         const float* __restrict ht, const float* __restrict hp,
                         float* __restrict cd, float* __restrict dan, float* __restrict sum_gb,
                         float* __restrict sum_qa, float* db_out, float* dc_out) {
  float db = 0.f, dc = 0.f;
  for (int64_t di = 0; di < D; ++di) {
    const float a = decay_n[di];
    const float g = cn * dy_t[di] + cd[di];
    const float q = g * a * hp[di];
    sum_gb[di] += g * bn;
    sum_qa[di] += q * an[di];
    dan[di] += q * dt_t[di];
    db += g * dt_t[di] * u_t[di];
    dc += dy_t[di] * ht[di];
    cd[di] = a * g;
  }
  *db_out = db;
  *dc_out = dc;
}

ffi::Error CheckShapes(ffi::Buffer<ffi::F32>& u, ffi::Buffer<ffi::F32>& dt, ffi::Buffer<ffi::F32>& A,
                       ffi::Buffer<ffi::F32>& B, ffi::Buffer<ffi::F32>& C, Dims* s) {
  auto du = u.dimensions(), da = A.dimensions(), db = B.dimensions();
  if (du.size() != 3 || da.size() != 3 || db.size() != 3) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "scan_cpu: u, A, B must be rank 3");
  }
  *s = Dims{du[0], du[1], du[2], db[2]};
  if (dt.dimensions().size() != 3 || dt.element_count() != u.element_count() ||
      C.element_count() != B.element_count() || db[0] != s->rows || db[1] != s->length ||
      da[0] != s->rows || da[1] != s->n || da[2] != s->d) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "scan_cpu: inconsistent shapes");
  }
  return ffi::Error::Success();
}

// Outputs y and the state entering every chunk of kChunk steps (R, ceil(L / kChunk), N, D), the
// residual the backward starts from.
ffi::Error CheckLive(ffi::Buffer<ffi::S32>& live, const Dims& s) {
  if (live.element_count() != s.rows) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "scan_cpu: live must have one entry per row");
  }
  return ffi::Error::Success();
}

ffi::Error ScanFwdImpl(ffi::Buffer<ffi::F32> u, ffi::Buffer<ffi::F32> dt, ffi::Buffer<ffi::F32> A,
                       ffi::Buffer<ffi::F32> B, ffi::Buffer<ffi::F32> C, ffi::Buffer<ffi::S32> live,
                       int64_t reverse, ffi::ResultBuffer<ffi::F32> y, ffi::ResultBuffer<ffi::F32> starts) {
  Dims s;
  if (auto e = CheckShapes(u, dt, A, B, C, &s); e.failure()) return e;
  if (auto e = CheckLive(live, s); e.failure()) return e;
  const int32_t* plive = live.typed_data();
  const float *pu = u.typed_data(), *pdt = dt.typed_data(), *pa = A.typed_data();
  const float *pb = B.typed_data(), *pc = C.typed_data();
  float* py = y->typed_data();
  float* ps = starts->typed_data();
  const int64_t DN = s.d * s.n, chunks = (s.length + kChunk - 1) / kChunk;
  if (starts->element_count() != s.rows * chunks * DN) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "scan_cpu: starts has the wrong size");
  }
  ParallelRows(s.rows, s.length * DN, [&](int64_t r) {
    if (!plive[r]) {
      std::fill(py + r * s.length * s.d, py + (r + 1) * s.length * s.d, 0.f);
      std::fill(ps + r * chunks * DN, ps + (r + 1) * chunks * DN, 0.f);
      return;
    }
    std::vector<float> h(DN, 0.f), acc(s.d);
    for (int64_t st = 0; st < s.length; ++st) {
      if (st % kChunk == 0) std::copy(h.begin(), h.end(), ps + (r * chunks + st / kChunk) * DN);
      Step(s, pu, pdt, pa, pb, pc, h.data(), py, acc.data(), r, TimeOf(st, s.length, reverse != 0));
    }
  });
  return ffi::Error::Success();
}

ffi::Error ScanBwdImpl(ffi::Buffer<ffi::F32> u, ffi::Buffer<ffi::F32> dt, ffi::Buffer<ffi::F32> A,
                       ffi::Buffer<ffi::F32> B, ffi::Buffer<ffi::F32> C, ffi::Buffer<ffi::S32> live,
                       ffi::Buffer<ffi::F32> dy, ffi::Buffer<ffi::F32> starts_in, int64_t reverse, ffi::ResultBuffer<ffi::F32> du, ffi::ResultBuffer<ffi::F32> ddt,
                       ffi::ResultBuffer<ffi::F32> dA, ffi::ResultBuffer<ffi::F32> dB,
                       ffi::ResultBuffer<ffi::F32> dC) {
  Dims s;
  if (auto e = CheckShapes(u, dt, A, B, C, &s); e.failure()) return e;
  if (auto e = CheckLive(live, s); e.failure()) return e;
  const int32_t* plive = live.typed_data();
  if (dy.element_count() != u.element_count()) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "scan_cpu: dy must have u's shape");
  }
  const float *pu = u.typed_data(), *pdt = dt.typed_data(), *pa = A.typed_data();
  const float *pb = B.typed_data(), *pc = C.typed_data(), *pdy = dy.typed_data();
  float *gu = du->typed_data(), *gdt = ddt->typed_data(), *ga = dA->typed_data();
  float *gb = dB->typed_data(), *gc = dC->typed_data();
  const int64_t L = s.length, D = s.d, N = s.n, DN = s.d * s.n;
  const bool rev = reverse != 0;
  const int64_t chunks = (L + kChunk - 1) / kChunk;
  if (starts_in.element_count() != s.rows * chunks * DN) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "scan_cpu: starts has the wrong size");
  }
  const float* pst = starts_in.typed_data();
  ParallelRows(s.rows, 2 * L * DN, [&](int64_t r) {
    if (!plive[r]) {
      std::fill(gu + r * L * D, gu + (r + 1) * L * D, 0.f);
      std::fill(gdt + r * L * D, gdt + (r + 1) * L * D, 0.f);
      std::fill(gb + r * L * N, gb + (r + 1) * L * N, 0.f);
      std::fill(gc + r * L * N, gc + (r + 1) * L * N, 0.f);
      std::fill(ga + r * DN, ga + (r + 1) * DN, 0.f);
      return;
    }
    std::vector<float> buf(kChunk * DN), dec(kChunk * DN), h(DN, 0.f), carry(DN, 0.f);
    std::vector<float> dA_acc(DN, 0.f), acc(D), sgb(D), sqa(D);
    const float* starts = pst + r * chunks * DN;
    const float* a_r = pa + r * DN;
    for (int64_t c = chunks - 1; c >= 0; --c) {
      const int64_t s0 = c * kChunk, s1 = std::min(L, (c + 1) * kChunk);
      std::copy(starts + c * DN, starts + (c + 1) * DN, h.begin());
      for (int64_t st = s0; st < s1; ++st) {
        Step(s, pu, pdt, pa, pb, pc, h.data(), nullptr, acc.data(), r, TimeOf(st, L, rev),
             dec.data() + (st - s0) * DN);
        std::copy(h.begin(), h.end(), buf.begin() + (st - s0) * DN);
      }
      for (int64_t st = s1 - 1; st >= s0; --st) {
        const int64_t t = TimeOf(st, L, rev);
        const int64_t off_d = (r * L + t) * D, off_n = (r * L + t) * N;
        const float* h_t = buf.data() + (st - s0) * DN;
        const float* h_prev = st > s0 ? buf.data() + (st - s0 - 1) * DN : starts + c * DN;
        const float* dec_t = dec.data() + (st - s0) * DN;
        const float* b_t = pb + off_n;
        const float* c_t = pc + off_n;
        std::fill(sgb.begin(), sgb.end(), 0.f);
        std::fill(sqa.begin(), sqa.end(), 0.f);
        for (int64_t ni = 0; ni < N; ++ni) {
          AdjointState(D, b_t[ni], c_t[ni], pdt + off_d, pu + off_d, pdy + off_d, a_r + ni * D,
                       dec_t + ni * D, h_t + ni * D, h_prev + ni * D, carry.data() + ni * D, dA_acc.data() + ni * D,
                       sgb.data(), sqa.data(), gb + off_n + ni, gc + off_n + ni);
        }
        for (int64_t di = 0; di < D; ++di) {
          gu[off_d + di] = pdt[off_d + di] * sgb[di];
          gdt[off_d + di] = sqa[di] + pu[off_d + di] * sgb[di];
        }
      }
    }
    std::copy(dA_acc.begin(), dA_acc.end(), ga + r * DN);
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(MambakdScanFwd, ScanFwdImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Attr<int64_t>("reverse")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(MambakdScanBwd, ScanBwdImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("reverse")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
