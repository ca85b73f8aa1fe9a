// One fused pass of USE on the CPU: answers[b] = softmax(logits(q'_b, K) over the valid slots) V,
// or the prior where no slot is valid. An XLA FFI handler; oneshot/cpu_kernel.py builds it once
// per machine into the cache and memory.use calls it for small batches of float32 queries.
//
// XLA:CPU lowers a single query to a GEMV followed by a dozen small fused loops, and runs them on
// one core; at 1,000 pairs x 384 features that is ~55 us here, of which reading K (1.5 MB) is most.
// This handler reads each key row once (four rows at a time, so a query vector load serves four
// FMAs), for every query of the batch while the rows sit in L1, and splits the rows over the
// caller and XLA's intra-op pool. Each chunk of rows folds into its own softmax state
// (max, sum of exp, sum of exp * v); the states are merged by log-sum-exp at the end.
//
// Modes (attribute `mode`), matching memory._logits:
//   0  dot:             logit = k . q'
//   1  cosine:          logit = (k . q') / sqrt(|k|^2 + eps)
//   2  cosine, centred: logit = ((k - c) . q') / sqrt(|k - c|^2 + eps), c = the key mean
// q' is prepared here (centred, normalised, divided by d or t) as memory._prepare does it.
//
// Work claiming: the caller and the helpers take chunks from an atomic counter, and the caller
// waits only for chunks a helper has already taken (and so is running). A helper that starts late
// finds nothing left and returns without touching the buffers, so nothing can deadlock or read
// freed memory, whatever else the pool is doing.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr float kNeg = -std::numeric_limits<float>::infinity();
constexpr int kBlock = 4;  // key rows per register block

// Eight float lanes; GCC and Clang lower this to AVX (two SSE/NEON halves where narrower).
typedef float v8 __attribute__((vector_size(32)));

inline v8 load8(const float* p) {
  v8 v;
  std::memcpy(&v, p, sizeof v);
  return v;
}

inline float hsum(v8 v) {
  float s = 0.f;
  for (int l = 0; l < 8; ++l) s += v[l];
  return s;
}

// out[r] = k_r . q for R consecutive rows of length n starting at k; with SQ, in the same pass,
// sq[r] = |k_r - c|^2 (c null: |k_r|^2), the squared norm cosine needs.
template <int R, bool SQ>
inline void dot_rows(const float* __restrict k, int64_t n, const float* __restrict q, const float* __restrict c,
                     float* out, float* sq) {
  v8 acc[R], acs[R];
  for (int r = 0; r < R; ++r) acc[r] = acs[r] = v8{};
  int64_t i = 0;
  for (; i + 8 <= n; i += 8) {
    const v8 qv = load8(q + i);
    const v8 cv = SQ && c ? load8(c + i) : v8{};
    for (int r = 0; r < R; ++r) {
      const v8 kv = load8(k + r * n + i);
      acc[r] += kv * qv;
      if (SQ) {
        const v8 d = kv - cv;
        acs[r] += d * d;
      }
    }
  }
  for (int r = 0; r < R; ++r) {
    float s = hsum(acc[r]), t = hsum(acs[r]);
    for (int64_t j = i; j < n; ++j) {
      s += k[r * n + j] * q[j];
      const float d = k[r * n + j] - (c ? c[j] : 0.f);
      t += d * d;
    }
    out[r] = s;
    if (SQ) sq[r] = t;
  }
}

template <bool SQ>
inline void dot_block(const float* k, int64_t nb, int64_t n, const float* q, const float* c, float* out, float* sq) {
  if (nb == kBlock) return dot_rows<kBlock, SQ>(k, n, q, c, out, sq);
  for (int64_t t = 0; t < nb; ++t) dot_rows<1, SQ>(k + t * n, n, q, c, out + t, sq + t);
}

using Keys = ffi::Buffer<ffi::F32, 2>;
using Vec = ffi::Buffer<ffi::F32, 1>;
using Mask = ffi::Buffer<ffi::PRED, 1>;
using Out = ffi::ResultBuffer<ffi::F32, 2>;
using Scalar = ffi::Buffer<ffi::F32, 0>;

constexpr int64_t kMinChunkFloats = 65536;  // 256 KB of keys: below this a helper costs more than it saves

struct Job {
  const float* keys;
  const float* values;
  const bool* valid;
  const float* queries;
  const float* centre;  // null unless mode 2
  int64_t capacity, n, m, batch, mode;
  float eps;
  std::vector<int32_t> blocks;  // first rows of the register blocks holding a valid slot
  int64_t chunk_blocks, n_chunks;
  std::vector<float> prepared;  // (batch, n) q'_b
  std::vector<float> cq;        // (batch,) c . q'_b (mode 2)
  std::vector<float> state;  // (n_chunks, batch, 2 + m): max, sum, acc[m]
  std::atomic<int64_t> next{0};
  std::atomic<int64_t> done{0};
};

void run_chunk(Job& j, int64_t c) {
  const int64_t b0 = c * j.chunk_blocks, b1 = std::min<int64_t>(j.blocks.size(), b0 + j.chunk_blocks);
  const int64_t rows = (b1 - b0) * kBlock;  // logits of this chunk, row t of block i at i * kBlock + t
  const int64_t n = j.n, B = j.batch, m = j.m, w = 2 + m;
  std::vector<float> logits(static_cast<size_t>(B * rows), kNeg);
  float norms[kBlock], dots[kBlock];
  for (int64_t i = b0; i < b1; ++i) {
    const int64_t r = j.blocks[i], nb = std::min<int64_t>(kBlock, j.capacity - r);
    const float* k = j.keys + r * n;
    for (int64_t b = 0; b < B; ++b) {
      const float* q = j.queries + b * n;
      if (j.mode != 0 && b == 0) {  // cosine: the norms come with the first query's dots
        dot_block<true>(k, nb, n, q, j.centre, dots, norms);
        for (int64_t t = 0; t < nb; ++t) norms[t] = 1.f / std::sqrt(norms[t] + j.eps);
      } else {
        dot_block<false>(k, nb, n, q, nullptr, dots, nullptr);
      }
      float* out = logits.data() + b * rows + (i - b0) * kBlock;
      for (int64_t t = 0; t < nb; ++t) {
        if (!j.valid[r + t]) continue;
        float s = dots[t];
        if (j.mode == 2) s -= j.cq[b];
        if (j.mode != 0) s *= norms[t];
        out[t] = s;
      }
    }
  }
  for (int64_t b = 0; b < B; ++b) {
    const float* lg = logits.data() + b * rows;
    float mx = kNeg;
    bool nan = false;
    for (int64_t i = 0; i < rows; ++i) {
      mx = std::max(mx, lg[i]);
      nan |= std::isnan(lg[i]);
    }
    float* st = j.state.data() + (c * B + b) * w;
    st[0] = nan ? std::numeric_limits<float>::quiet_NaN() : mx;  // a NaN feature gives a NaN answer, as on XLA
    if (nan) continue;
    st[1] = 0.f;
    for (int64_t t = 0; t < m; ++t) st[2 + t] = 0.f;
    if (mx == kNeg) continue;
    for (int64_t i = 0; i < rows; ++i) {
      if (lg[i] == kNeg) continue;
      const float e = std::exp(lg[i] - mx);
      st[1] += e;
      const float* v = j.values + (j.blocks[b0 + i / kBlock] + i % kBlock) * m;
      for (int64_t t = 0; t < m; ++t) st[2 + t] += e * v[t];
    }
  }
}

void work(Job& j) {
  for (;;) {
    const int64_t c = j.next.fetch_add(1, std::memory_order_relaxed);
    if (c >= j.n_chunks) return;
    run_chunk(j, c);
    j.done.fetch_add(1, std::memory_order_release);
  }
}

// Queries arrive raw and are prepared here as memory._prepare does (no XLA ops for them):
// q' = (q - c_q) / |q - c_q| (cosine) * exp(-log_scale), c_q the query centre (empty: none).
ffi::Error Attend(ffi::ThreadPool pool, Keys keys, Keys values, Mask valid, Keys queries, Vec query_centre,
                  Vec key_centre, Scalar log_scale, Vec prior, int64_t mode, float eps, int64_t max_threads,
                  Out answers) {
  const auto kd = keys.dimensions(), vd = values.dimensions(), qd = queries.dimensions();
  const int64_t C = kd[0], n = kd[1], m = vd[1], B = qd[0];
  const int64_t nqc = query_centre.dimensions()[0], nkc = key_centre.dimensions()[0];
  if (vd[0] != C || valid.dimensions()[0] != C || qd[1] != n || (nqc != 0 && nqc != n) ||
      nkc != (mode == 2 ? n : 0) || prior.dimensions()[0] != m || answers->dimensions()[0] != B ||
      answers->dimensions()[1] != m)
    return ffi::Error::InvalidArgument("oneshot_attend_f32: inconsistent shapes");
  if (mode < 0 || mode > 2) return ffi::Error::InvalidArgument("oneshot_attend_f32: mode must be 0, 1 or 2");

  auto job = std::make_shared<Job>();
  Job& j = *job;
  j.keys = keys.typed_data();
  j.values = values.typed_data();
  j.valid = valid.typed_data();
  j.centre = mode == 2 ? key_centre.typed_data() : nullptr;
  j.capacity = C, j.n = n, j.m = m, j.batch = B, j.mode = mode, j.eps = eps;
  j.prepared.assign(queries.typed_data(), queries.typed_data() + B * n);
  const float* qc = nqc ? query_centre.typed_data() : nullptr;
  const float scale = std::exp(-*log_scale.typed_data());
  for (int64_t b = 0; b < B; ++b) {
    float* q = j.prepared.data() + b * n;
    if (qc) for (int64_t i = 0; i < n; ++i) q[i] -= qc[i];
    float f = scale;
    if (mode != 0) {
      float ss = 0.f;
      dot_rows<1, false>(q, n, q, nullptr, &ss, nullptr);
      f /= std::sqrt(ss + eps);
    }
    for (int64_t i = 0; i < n; ++i) q[i] *= f;
  }
  j.queries = j.prepared.data();
  if (mode == 2) {
    j.cq.resize(B);
    for (int64_t b = 0; b < B; ++b) {
      float s = 0.f;
      dot_rows<1, false>(j.centre, n, j.queries + b * n, nullptr, &s, nullptr);
      j.cq[b] = s;
    }
  }
  // Only register blocks that hold a valid slot are read (a memory filling up reads its pairs,
  // not its capacity); they are split into chunks of at least kMinChunkFloats of keys, at most
  // two per thread (so a helper that starts late still finds work).
  for (int64_t r = 0; r < C; r += kBlock) {
    bool any = false;
    for (int64_t t = r; t < std::min<int64_t>(C, r + kBlock); ++t) any |= j.valid[t];
    if (any) j.blocks.push_back(static_cast<int32_t>(r));
  }
  const int64_t nblocks = static_cast<int64_t>(j.blocks.size());
  // The pool has a thread per core, and the caller is one of them (async dispatch) or the Python
  // thread (sync): either way at most num_threads() run at once without oversubscribing cores.
  const int64_t threads = std::max<int64_t>(1, std::min<int64_t>(max_threads, pool.num_threads()));
  int64_t chunks = std::min<int64_t>(2 * threads, nblocks * kBlock * n / kMinChunkFloats);
  chunks = std::max<int64_t>(1, std::min<int64_t>(chunks, nblocks));
  j.chunk_blocks = std::max<int64_t>(1, (nblocks + chunks - 1) / chunks);
  j.n_chunks = nblocks == 0 ? 0 : (nblocks + j.chunk_blocks - 1) / j.chunk_blocks;
  j.state.assign(static_cast<size_t>(j.n_chunks * B * (2 + m)), 0.f);
  const int64_t helpers = std::min<int64_t>(threads - 1, j.n_chunks - 1);
  for (int64_t h = 0; h < helpers; ++h) pool.Schedule([job]() { work(*job); });
  work(j);
  // Chunks still running belong to helpers that took them; spin briefly, then yield the core
  // (a helper may be waiting for this very core when threads outnumber cores).
  for (int spins = 0; j.done.load(std::memory_order_acquire) < j.n_chunks; ++spins) {
    if (spins < 256) {
#if defined(__x86_64__) || defined(__i386__)
      __builtin_ia32_pause();
#endif
    } else {
      std::this_thread::yield();
    }
  }

  // Merge the chunk states of each query.
  float* out = answers->typed_data();
  const float* pr = prior.typed_data();
  const int64_t w = 2 + m;
  for (int64_t b = 0; b < B; ++b) {
    float mx = kNeg;
    bool nan = false;
    for (int64_t c = 0; c < j.n_chunks; ++c) {
      mx = std::max(mx, j.state[(c * B + b) * w]);
      nan |= std::isnan(j.state[(c * B + b) * w]);
    }
    float* o = out + b * m;
    if (nan) {
      for (int64_t t = 0; t < m; ++t) o[t] = std::numeric_limits<float>::quiet_NaN();
      continue;
    }
    if (mx == kNeg) {
      for (int64_t t = 0; t < m; ++t) o[t] = pr[t];
      continue;
    }
    double s = 0.0;
    std::vector<double> acc(m, 0.0);
    for (int64_t c = 0; c < j.n_chunks; ++c) {
      const float* st = j.state.data() + (c * B + b) * w;
      if (st[0] == kNeg) continue;
      const double a = std::exp(static_cast<double>(st[0]) - mx);
      s += a * st[1];
      for (int64_t t = 0; t < m; ++t) acc[t] += a * st[2 + t];
    }
    for (int64_t t = 0; t < m; ++t) o[t] = static_cast<float>(acc[t] / s);
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(OneshotAttendF32, Attend,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<Keys>()  // keys (C, n)
                                  .Arg<Keys>()  // values (C, m)
                                  .Arg<Mask>()  // valid (C,)
                                  .Arg<Keys>()    // raw queries (B, n)
                                  .Arg<Vec>()     // query centre (n,), or (0,): none
                                  .Arg<Vec>()     // key mean (n,) in mode 2, else (0,)
                                  .Arg<Scalar>()  // log d (dot) or log t (cosine)
                                  .Arg<Vec>()     // prior (m,)
                                  .Attr<int64_t>("mode")
                                  .Attr<float>("eps")
                                  .Attr<int64_t>("max_threads")
                                  .Ret<Keys>());  // answers (B, m)
