// Embree's nearest-hit and any-hit queries over a batch of rays as an XLA FFI handler (CPU).
//
// Built on first use by jaxpt.kernels.embree (see its docstring), which hands this library
// Embree's entry points (the libembree4 it loaded) through jaxpt_embree_init and registers
// every Embree scene it builds under the int32 handle that the scene's Meshes.nodes carries;
// the handler reads the handle as a runtime input, so no scene is baked into a program.
//
// Semantics are those of embree.py's query: hits count for tmin < t < tmax (Embree is given
// tnear and tfar one float inside), rays that cannot hit (non-finite origin or direction, a
// zero direction, an empty or NaN interval) are never traced, a blocked shadow ray gives
// t = tmin and prim = -1.

#include <sched.h>

#include <algorithm>
#include <atomic>
#include <cfloat>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <mutex>
#include <string>
#include <thread>
#include <unordered_map>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Embree 4's rtcore_ray.h, single ray and 16-wide packets (RTC_MAX_INSTANCE_LEVEL_COUNT 1; the
// instPrimID word is reserved whether or not the library was built with instance arrays).
struct alignas(16) Ray {
  float org_x, org_y, org_z, tnear;
  float dir_x, dir_y, dir_z, time;
  float tfar;
  uint32_t mask, id, flags;
};
struct alignas(16) Hit {
  float Ng_x, Ng_y, Ng_z, u, v;
  uint32_t primID, geomID, instID[1], instPrimID[1];
};
struct RayHit {
  Ray ray;
  Hit hit;
};
struct alignas(64) RayHit16 {
  float org_x[16], org_y[16], org_z[16], tnear[16];
  float dir_x[16], dir_y[16], dir_z[16], time[16];
  float tfar[16];
  uint32_t mask[16], id[16], flags[16];
  float Ng_x[16], Ng_y[16], Ng_z[16], u[16], v[16];
  uint32_t primID[16], geomID[16], instID[1][16], instPrimID[1][16];
};

constexpr uint32_t kInvalid = 0xFFFFFFFFu;

using Intersect1 = void (*)(void*, RayHit*, void*);
using Occluded1 = void (*)(void*, Ray*, void*);
using Packet16 = void (*)(const int*, void*, void*, void*);  // rtcIntersect16 / rtcOccluded16
using SceneRef = void (*)(void*);

struct Api {
  Intersect1 intersect1 = nullptr;
  Occluded1 occluded1 = nullptr;
  Packet16 intersect16 = nullptr;
  Packet16 occluded16 = nullptr;
  SceneRef retain = nullptr;
  SceneRef release = nullptr;
} api;

std::mutex registry_lock;
std::unordered_map<int32_t, void*> registry;  // handle -> RTCScene (retained; null: no triangles)

// One ray's query interval as Embree counts it, or false where the ray cannot hit anything.
inline bool Interval(const float* o, const float* d, float tmin, float tmax, float* tnear, float* tfar) {
  for (int j = 0; j < 3; ++j)
    if (!std::isfinite(o[j]) || !std::isfinite(d[j])) return false;
  if (d[0] == 0.0f && d[1] == 0.0f && d[2] == 0.0f) return false;
  if (!(tmax > tmin) || std::isnan(tmin)) return false;
  // Embree: tnear <= t <= tfar; ours tmin < t < tmax (a denormal tnear may count as 0)
  float lo = std::nextafter(tmin, INFINITY);
  *tnear = tmin >= 0.0f ? std::max(lo, FLT_MIN) : lo;
  *tfar = std::nextafter(tmax, -INFINITY);
  return true;
}

struct Batch {
  const int32_t* handle;
  size_t per_handle;  // rays per handle (the handle's shape leads the rays')
  const float *o, *d, *tmax, *tmin;
  float *t, *u, *v;
  int32_t* prim;
  bool any_hit;
  const std::vector<std::pair<int32_t, void*>>* scenes;

  void* SceneOf(size_t i) const {
    int32_t h = handle[i / per_handle];
    for (const auto& s : *scenes)
      if (s.first == h) return s.second;
    return nullptr;
  }

  void Miss(size_t i) const {
    t[i] = INFINITY;
    prim[i] = -1;
    u[i] = v[i] = 0.0f;
  }

  void Single(size_t lo, size_t hi) const {
    for (size_t i = lo; i < hi; ++i) {
      Miss(i);
      void* scene = SceneOf(i);
      float tnear, tfar;
      if (!scene || !Interval(o + 3 * i, d + 3 * i, tmin[i], tmax[i], &tnear, &tfar)) continue;
      RayHit rh;
      std::memset(&rh, 0, sizeof rh);
      rh.ray = {o[3 * i], o[3 * i + 1], o[3 * i + 2], tnear, d[3 * i], d[3 * i + 1], d[3 * i + 2], 0.0f,
                tfar, kInvalid, 0u, 0u};
      if (any_hit) {
        api.occluded1(scene, &rh.ray, nullptr);
        if (rh.ray.tfar == -INFINITY) t[i] = tmin[i];
        continue;
      }
      rh.hit.primID = rh.hit.geomID = rh.hit.instID[0] = kInvalid;
      api.intersect1(scene, &rh, nullptr);
      if (rh.hit.geomID != kInvalid) {
        t[i] = rh.ray.tfar;
        prim[i] = static_cast<int32_t>(rh.hit.primID);
        u[i] = rh.hit.u;
        v[i] = rh.hit.v;
      }
    }
  }

  // The rays of [lo, hi) that can hit, 16 at a time, in packets of the same scene.
  void Packets(size_t lo, size_t hi) const {
    RayHit16 p;
    alignas(64) int valid[16];
    size_t lane_of[16];
    void* current = nullptr;
    int n = 0;
    auto flush = [&]() {
      if (n == 0) return;
      for (int k = 0; k < 16; ++k) valid[k] = k < n ? -1 : 0;
      if (any_hit) {
        api.occluded16(valid, current, &p, nullptr);
        for (int k = 0; k < n; ++k)
          if (p.tfar[k] == -INFINITY) t[lane_of[k]] = tmin[lane_of[k]];
      } else {
        api.intersect16(valid, current, &p, nullptr);
        for (int k = 0; k < n; ++k) {
          if (p.geomID[k] == kInvalid) continue;
          size_t i = lane_of[k];
          t[i] = p.tfar[k];
          prim[i] = static_cast<int32_t>(p.primID[k]);
          u[i] = p.u[k];
          v[i] = p.v[k];
        }
      }
      n = 0;
    };
    std::memset(&p, 0, sizeof p);
    for (size_t i = lo; i < hi; ++i) {
      Miss(i);
      void* scene = SceneOf(i);
      float tnear, tfar;
      if (!scene || !Interval(o + 3 * i, d + 3 * i, tmin[i], tmax[i], &tnear, &tfar)) continue;
      if (scene != current) {
        flush();
        current = scene;
      }
      p.org_x[n] = o[3 * i], p.org_y[n] = o[3 * i + 1], p.org_z[n] = o[3 * i + 2], p.tnear[n] = tnear;
      p.dir_x[n] = d[3 * i], p.dir_y[n] = d[3 * i + 1], p.dir_z[n] = d[3 * i + 2], p.time[n] = 0.0f;
      p.tfar[n] = tfar, p.mask[n] = kInvalid, p.id[n] = 0u, p.flags[n] = 0u;
      p.primID[n] = p.geomID[n] = p.instID[0][n] = kInvalid;
      lane_of[n++] = i;
      if (n == 16) flush();
    }
    flush();
  }
};

int Cpus() {
  cpu_set_t set;
  if (sched_getaffinity(0, sizeof set, &set) == 0) return std::max(1, CPU_COUNT(&set));
  return std::max(1u, std::thread::hardware_concurrency());
}

constexpr size_t kChunk = 512;              // rays a thread takes at a time
constexpr size_t kMinRaysPerThread = 2048;  // smaller batches run on fewer threads

ffi::Error Query(ffi::Buffer<ffi::S32> handle, ffi::Buffer<ffi::F32> o, ffi::Buffer<ffi::F32> d,
                 ffi::Buffer<ffi::F32> tmax, ffi::Buffer<ffi::F32> tmin, ffi::ResultBuffer<ffi::F32> t,
                 ffi::ResultBuffer<ffi::S32> prim, ffi::ResultBuffer<ffi::F32> u,
                 ffi::ResultBuffer<ffi::F32> v, int64_t any_hit, int64_t threads, int64_t width) {
  const size_t N = tmax.element_count();
  const size_t nh = handle.element_count();
  if (o.element_count() != 3 * N || d.element_count() != 3 * N || tmin.element_count() != N ||
      t->element_count() != N)
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "jaxpt_embree_query: inconsistent shapes");
  if (N == 0) return ffi::Error::Success();
  if (nh == 0 || N % nh != 0)
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "jaxpt_embree_query: a handle per ray batch expected");
  if (!api.intersect1) return ffi::Error(ffi::ErrorCode::kFailedPrecondition, "jaxpt_embree_query: no Embree");

  // The scenes the batch names, retained while it runs
  const int32_t* hs = handle.typed_data();
  std::vector<std::pair<int32_t, void*>> scenes;
  {
    std::lock_guard<std::mutex> g(registry_lock);
    for (size_t i = 0; i < nh; ++i) {
      if (i > 0 && hs[i] == hs[i - 1]) continue;
      bool seen = false;
      for (const auto& s : scenes) seen = seen || s.first == hs[i];
      if (seen) continue;
      auto it = registry.find(hs[i]);
      if (it == registry.end()) {
        for (auto& s : scenes)
          if (s.second) api.release(s.second);
        return ffi::Error(ffi::ErrorCode::kNotFound,
                          "no Embree scene " + std::to_string(hs[i]) +
                              " in this process (jaxpt.kernels.embree.prepare(scene) builds it)");
      }
      if (it->second) api.retain(it->second);
      scenes.emplace_back(hs[i], it->second);
    }
  }

  Batch b{hs, N / nh, o.typed_data(), d.typed_data(), tmax.typed_data(), tmin.typed_data(), t->typed_data(),
          u->typed_data(), v->typed_data(), prim->typed_data(), any_hit != 0, &scenes};
  const bool packets = width == 16;
  std::atomic<size_t> next{0};
  auto work = [&]() {
    for (size_t lo; (lo = next.fetch_add(kChunk)) < N;) {
      size_t hi = std::min(N, lo + kChunk);
      if (packets)
        b.Packets(lo, hi);
      else
        b.Single(lo, hi);
    }
  };
  size_t nt = threads > 0 ? static_cast<size_t>(threads) : static_cast<size_t>(Cpus());
  nt = std::max<size_t>(1, std::min(nt, N / kMinRaysPerThread));
  std::vector<std::thread> pool;
  for (size_t k = 1; k < nt; ++k) {
    try {
      pool.emplace_back(work);
    } catch (...) {  // no more threads: the others do the work
      break;
    }
  }
  work();
  for (auto& th : pool) th.join();
  for (auto& s : scenes)
    if (s.second) api.release(s.second);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(jaxpt_embree_query, Query,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::S32>>()  // handle: the rays' leading dims
                                  .Arg<ffi::Buffer<ffi::F32>>()  // o (..., 3)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // d (..., 3)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // tmax (...)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // tmin (...)
                                  .Ret<ffi::Buffer<ffi::F32>>()  // t
                                  .Ret<ffi::Buffer<ffi::S32>>()  // prim
                                  .Ret<ffi::Buffer<ffi::F32>>()  // u
                                  .Ret<ffi::Buffer<ffi::F32>>()  // v
                                  .Attr<int64_t>("any_hit")
                                  .Attr<int64_t>("threads")   // 0: the CPUs this process may use
                                  .Attr<int64_t>("width"));  // 1 (rtcIntersect1) or 16 (packets)

extern "C" {

// Version of this interface (the Python side checks it).
int jaxpt_embree_ffi_version() { return 1; }

// Embree's entry points, from the library the Python side loaded.
void jaxpt_embree_init(void* intersect1, void* occluded1, void* intersect16, void* occluded16, void* retain,
                       void* release) {
  std::lock_guard<std::mutex> g(registry_lock);
  api.intersect1 = reinterpret_cast<Intersect1>(intersect1);
  api.occluded1 = reinterpret_cast<Occluded1>(occluded1);
  api.intersect16 = reinterpret_cast<Packet16>(intersect16);
  api.occluded16 = reinterpret_cast<Packet16>(occluded16);
  api.retain = reinterpret_cast<SceneRef>(retain);
  api.release = reinterpret_cast<SceneRef>(release);
}

// Name the Embree scene (null: one without triangles) by handle; replaces an earlier one.
void jaxpt_embree_register(int32_t handle, void* scene) {
  std::lock_guard<std::mutex> g(registry_lock);
  if (scene) api.retain(scene);
  auto it = registry.find(handle);
  if (it != registry.end()) {
    if (it->second) api.release(it->second);
    it->second = scene;
  } else {
    registry.emplace(handle, scene);
  }
}

void jaxpt_embree_unregister(int32_t handle) {
  std::lock_guard<std::mutex> g(registry_lock);
  auto it = registry.find(handle);
  if (it == registry.end()) return;
  if (it->second) api.release(it->second);
  registry.erase(it);
}

}  // extern "C"
