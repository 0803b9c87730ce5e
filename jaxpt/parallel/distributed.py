"""Rendering on several devices (and several hosts): samples split by pass, one image reduction
per pass. See docs/DISTRIBUTED.md.

The partition. A single-device render runs passes ``q = 0, 1, 2, ...``; pass ``q`` traces the
global sample indices ``s = q*k + j`` (``0 <= j < k_valid(q)``, ``k_valid(q) = clip(spp - q*k, 0,
k)``) of every film cell. With ``D`` devices, *global* pass ``g`` runs the sub-passes ``q = g*D + d``
at once, device ``d`` taking sub-pass ``q``; then the ``D`` partial images are summed (``psum``)
into the running image, which every device holds. Random numbers are keyed by (cell, s, bounce,
purpose), so device ``d`` draws exactly the numbers the single-device render draws for those
samples: the estimator is the single-device one with the same ``k``, and the set of samples is
``{0, ..., spp-1}`` in every cell, each sample traced once, whatever ``D``.

What is bit-identical (same scene, seed, spp, ``spp_per_pass`` k and backend; checked on CPU by
tests/test_distributed.py):

* every sample's radiance, the per-pass ``nonfinite`` and ``segments`` totals and each device's
  partial image, to the single-device pass of the same index q;
* with ``reduction="ordered"`` (all-gather, then the parts added to the running image one by one
  in device order), the D-device image to the plain single-device render with the same k
  (``devices=None, spp_per_pass=k``): the additions happen in the same order;
* with ``reduction="psum"`` (the default), the D-device image to :func:`reference.partitioned_reference`
  (one device: each global pass's partial images summed in device order, then added to the
  running image) wherever the all-reduce sums in device order, as XLA's CPU all-reduce does;
  NCCL's ring order is fixed for a given machine but not device order. Against the plain
  single-device render it differs only by float re-association of whole-pass images
  (~1e-7 relative);
* ``devices=1`` to ``devices=None`` (both reductions).
"""

from __future__ import annotations

import bisect
import functools
import inspect
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .. import options

try:  # jax >= 0.6 has jax.shard_map; earlier versions only the experimental one
    from jax import shard_map as _shard_map
except ImportError:  # pragma: no cover - depends on the installed jax
    from jax.experimental.shard_map import shard_map as _shard_map

AXIS = "devices"


def _check_kwarg() -> str:
    params = inspect.signature(_shard_map).parameters
    return "check_vma" if "check_vma" in params else "check_rep"


def shard_map(f, mesh: Mesh, in_specs, out_specs):
    """``shard_map`` with replication checking off, on old and new jax alike."""
    return _shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, **{_check_kwarg(): False})


# ---------------------------------------------------------------------------------------------
# Processes and devices
# ---------------------------------------------------------------------------------------------


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> bool:
    """Start ``jax.distributed`` for a multi-host render, before any other JAX work.

    Arguments left ``None`` come from the environment: ``JAX_COORDINATOR_ADDRESS`` (read by
    JAX itself), ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` (read here), else JAX's cluster
    auto-detection (SLURM, Open MPI, ...). Nothing is done (returns False) when no coordinator,
    process count or process id is given either way; returns True once initialised."""
    env = os.environ
    if num_processes is None and env.get("JAX_NUM_PROCESSES"):
        num_processes = int(env["JAX_NUM_PROCESSES"])
    if process_id is None and env.get("JAX_PROCESS_ID"):
        process_id = int(env["JAX_PROCESS_ID"])
    wanted = (coordinator, num_processes, process_id) != (None, None, None) or bool(
        env.get("JAX_COORDINATOR_ADDRESS"))
    if not wanted:
        return False
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"num_processes must be >= 1, got {num_processes}")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise ValueError(f"process_id must be in [0, {num_processes}), got {process_id}")
    if getattr(jax.distributed, "is_initialized", lambda: False)():
        return True
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)
    return True


def use_cpu_cores(n: int | None = None) -> int:
    """Give JAX one CPU device per core (``n``, default ``os.cpu_count()``).

    XLA runs one program on one core, so a CPU render on one device leaves the other cores
    idle; with one device per core, ``devices="all"`` runs one pool per core (one image
    reduction per pass). Only possible before JAX starts its backends, and left alone when the
    user chose a count (``XLA_FLAGS=--xla_force_host_platform_device_count``,
    ``JAX_NUM_CPU_DEVICES``) or when ``JAXPT_CPU_DEVICES`` says otherwise (``1``: one device).
    The command line calls this first thing. Returns the count asked for, 0 when nothing changed.
    """
    env = os.environ.get("JAXPT_CPU_DEVICES")
    if n is None and env:
        if not env.strip().isdigit():
            raise ValueError(f"JAXPT_CPU_DEVICES={env!r}: expected a positive integer")
        n = int(env)
    if n is None:
        n = os.cpu_count() or 1
    if n <= 1 or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "") \
            or os.environ.get("JAX_NUM_CPU_DEVICES"):
        return 0
    try:
        jax.config.update("jax_num_cpu_devices", int(n))
    except (RuntimeError, AttributeError):  # backends already started, or an older JAX
        return 0
    global _CORES_SPLIT
    _CORES_SPLIT = True
    return int(n)


_CORES_SPLIT = False  # use_cpu_cores split the CPU into one device per core


def default_devices():
    """What a command-line render uses without ``--devices``: every device when several
    processes run or when :func:`use_cpu_cores` split the CPU into one device per core, else
    the single-device path (``None``; also when the user forced a host device count)."""
    if jax.process_count() > 1:
        return "all"
    if _CORES_SPLIT and jax.default_backend() == "cpu" and jax.local_device_count() > 1:
        return "all"
    return None


def resolve_devices(devices) -> list | None:
    """``None`` (the plain single-device path), ``"all"``, a count (the first N of
    ``jax.devices()``, every process's) or a sequence of devices -> a list of devices."""
    if devices is None:
        return None
    avail = jax.devices()
    if isinstance(devices, str):
        if devices != "all":
            raise ValueError(f"devices must be None, 'all', a count or a sequence of devices, "
                             f"got {devices!r}")
        out = list(avail)
    elif isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        n = int(devices)
        if not 1 <= n <= len(avail):
            raise ValueError(f"devices={n}: {len(avail)} device(s) available "
                             f"({avail[0].platform}); expected 1..{len(avail)}")
        out = list(avail[:n])
    elif isinstance(devices, Sequence) or hasattr(devices, "__iter__"):
        out = list(devices)
        if not out:
            raise ValueError("devices: an empty sequence")
        if len({d.id for d in out}) != len(out):
            raise ValueError("devices: a device is listed twice")
    else:
        raise ValueError(f"devices must be None, 'all', a count or a sequence of devices, got {devices!r}")
    if jax.process_count() > 1:
        owners = {d.process_index for d in out}
        if owners != set(range(jax.process_count())):
            raise ValueError(f"devices: every process must own at least one of the devices "
                             f"(processes {sorted(owners)} of {jax.process_count()} do); use 'all'")
    return out


# ---------------------------------------------------------------------------------------------
# The partition
# ---------------------------------------------------------------------------------------------


def sub_pass_valid(spp: int, k: int, q: int) -> int:
    """Samples per cell of single-device pass ``q`` (0 once all ``spp`` are handed out)."""
    return max(0, min(k, spp - q * k))


def num_global_passes(spp: int, k: int, n_devices: int) -> int:
    return math.ceil(math.ceil(spp / k) / n_devices)


class Plan(Sequence):
    """Per global pass, per device: (sub-pass index q, samples per cell k_valid), computed from
    the pass index when asked for (``len``, ``plan[g]``, iteration, slices), so that a plan of
    5e9 samples costs nothing to make. A plan is a chain of segments, each ``(spp, k, n_devices,
    start, lo, hi)``: global passes ``lo <= g < hi`` of :func:`plan` ``(spp, k, n_devices,
    start)``; slicing and ``+`` (:meth:`ShardedState.replan`) make new chains."""

    __slots__ = ("_segments", "_offsets", "_len")

    def __init__(self, segments):
        self._segments = tuple(seg for seg in segments if seg[5] > seg[4])
        offsets, n = [], 0
        for seg in self._segments:
            offsets.append(n)
            n += seg[5] - seg[4]
        self._offsets, self._len = tuple(offsets), n

    def __len__(self) -> int:
        return self._len

    @staticmethod
    def _entries(seg, g: int) -> list[tuple[int, int]]:
        spp, k, n, start, _, _ = seg
        return [(start * n + g * n + d, sub_pass_valid(spp, k, g * n + d)) for d in range(n)]

    def __getitem__(self, i):
        if isinstance(i, slice):
            lo, hi, step = i.indices(self._len)
            if step != 1:
                return [self[j] for j in range(lo, hi, step)]
            return self._sub(lo, max(lo, hi))
        i = int(i)
        if i < 0:
            i += self._len
        if not 0 <= i < self._len:
            raise IndexError(f"global pass {i} out of range (plan of {self._len})")
        j = bisect.bisect_right(self._offsets, i) - 1
        seg = self._segments[j]
        return self._entries(seg, seg[4] + i - self._offsets[j])

    def _sub(self, lo: int, hi: int) -> Plan:
        out = []
        for seg, off in zip(self._segments, self._offsets, strict=True):
            n = seg[5] - seg[4]
            a, b = max(lo - off, 0), min(hi - off, n)
            if a < b:
                out.append(seg[:4] + (seg[4] + a, seg[4] + b))
        return Plan(out)

    def __iter__(self):
        for seg in self._segments:
            for g in range(seg[4], seg[5]):
                yield self._entries(seg, g)

    def __add__(self, other):
        if isinstance(other, Plan):
            return Plan(self._segments + other._segments)
        return NotImplemented

    def __eq__(self, other):
        if isinstance(other, Plan) and self._segments == other._segments:
            return True
        if isinstance(other, (Plan, list, tuple)):
            return len(self) == len(other) and all(a == list(b) for a, b in zip(self, other, strict=True))
        return NotImplemented

    __hash__ = None

    def __repr__(self) -> str:
        return f"Plan({list(self._segments)!r})"


def plan(spp: int, k: int, n_devices: int, start: int = 0) -> Plan:
    """Per global pass, per device: (sub-pass index q, samples per cell k_valid), for ``spp``
    more samples per cell from global pass ``start`` on (sub-passes ``q < start * n_devices``
    are taken: a progressive session that raises its spp continues with fresh sample indices).
    A lazy :class:`Plan`: pass ``g``'s entries are computed from ``g`` when they are asked for."""
    spp, k, n_devices, start = int(spp), int(k), int(n_devices), int(start)
    if k < 1 or n_devices < 1:
        raise ValueError(f"plan needs k >= 1 and n_devices >= 1, got k={k}, n_devices={n_devices}")
    return Plan([(spp, k, n_devices, start, 0, num_global_passes(max(spp, 0), k, n_devices))])


def balanced_spp_per_pass(n_cells: int, spp: int, n_devices: int) -> int:
    """Samples per cell per pass for ``n_devices``: near the single-device default for
    ``ceil(spp / n_devices)`` samples, chosen among [k0/2, 2 k0] to leave the fewest device
    slots idle in the last global pass (ties: the k closest to k0)."""
    from ..integrator.passes import default_spp_per_pass

    per = math.ceil(spp / n_devices)
    k0 = default_spp_per_pass(n_cells, per)
    lo, hi = max(1, math.ceil(k0 / 2)), max(1, min(2 * k0, 256, per))

    def cost(k):
        slots = num_global_passes(spp, k, n_devices) * k * n_devices  # incl. idle ones
        return (slots, abs(math.log(k / k0)))

    return min(range(lo, max(lo, hi) + 1), key=cost)


# ---------------------------------------------------------------------------------------------
# The sharded pass
# ---------------------------------------------------------------------------------------------


def make_mesh(devices: list) -> Mesh:
    return Mesh(np.array(devices, dtype=object), (AXIS,))


def global_array(x, sharding: NamedSharding):
    """A global array from a host value every process holds in full (works multi-host)."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def replicate(tree, mesh: Mesh):
    rep = NamedSharding(mesh, PartitionSpec())
    return jax.tree_util.tree_map(lambda a: global_array(a, rep), tree)


def _accumulate(total, part, reduction: str, n: int):
    """``total`` plus every device's ``part``: one all-reduce (``psum``), or (``ordered``) an
    all-gather and the parts added to ``total`` one by one in device order, exactly as the
    single-device render adds its passes."""
    if reduction == "psum":
        return total + jax.lax.psum(part, AXIS)
    g = jax.lax.all_gather(part, AXIS)  # (n, H, W, 3) on every device
    acc = total
    for i in range(n):
        acc = acc + g[i]
    return acc


@functools.lru_cache(maxsize=16)
def make_step(cfg, mesh: Mesh, reduction: options.Reduction = "psum"):
    """The jitted global pass: (scene, total, seed, q[D], k_valid[D]) -> (total', nonfinite,
    segments); ``total`` is donated and, like scene and seed, replicated on the mesh. Cached
    per (cfg, mesh, reduction): a second render of the same configuration compiles nothing."""
    from ..integrator.passes import pass_body

    options.check("reduction", reduction)
    n = mesh.devices.size

    def local(scene, total, seed, q, kv):
        part, nonfinite, segments = pass_body(scene, jnp.zeros_like(total), seed, q[0], kv[0], cfg)
        return (_accumulate(total, part, reduction, n), jax.lax.psum(nonfinite, AXIS),
                jax.lax.psum(segments, AXIS))

    rep, sh = PartitionSpec(), PartitionSpec(AXIS)
    f = shard_map(local, mesh, in_specs=(rep, rep, rep, sh, sh), out_specs=(rep, rep, rep))
    return jax.jit(f, donate_argnums=(1,))


def host_value(x) -> np.ndarray:
    """A replicated global array's value on this host (one addressable copy)."""
    return np.asarray(x.addressable_data(0)) if hasattr(x, "addressable_data") else np.asarray(x)


@dataclass
class ShardedState:
    """The multi-device part of a RenderSession."""

    devices: list
    mesh: Mesh
    reduction: str
    step_fn: object
    scene: object  # replicated on the mesh
    seed: object
    plan: Plan  # per global pass: [(q, k_valid)] per device (lazy)
    device_spp: list  # samples per cell done, per device

    def replan(self, start: int, remaining: int, k: int) -> None:
        """Hand out ``remaining`` more samples per cell from global pass ``start`` on."""
        self.plan = self.plan[:start] + plan(remaining, k, len(self.devices), start)

    def pass_args(self, g: int):
        entries = self.plan[g]
        sh = NamedSharding(self.mesh, PartitionSpec(AXIS))
        q = global_array(np.array([e[0] for e in entries], np.int32), sh)
        kv = global_array(np.array([e[1] for e in entries], np.int32), sh)
        return q, kv


def sharded_state(scene, cfg, seed: int, spp: int, devices: list, reduction: str) -> ShardedState:
    mesh = make_mesh(devices)
    rep = NamedSharding(mesh, PartitionSpec())
    return ShardedState(devices=devices, mesh=mesh, reduction=reduction,
                        step_fn=make_step(cfg, mesh, reduction), scene=replicate(scene, mesh),
                        seed=global_array(np.uint32(seed), rep),
                        plan=plan(spp, cfg.spp_per_pass, len(devices)),
                        device_spp=[0] * len(devices))


def zeros_replicated(shape, dtype, mesh: Mesh):
    return global_array(np.zeros(shape, dtype), NamedSharding(mesh, PartitionSpec()))


# ---------------------------------------------------------------------------------------------
# Measurements
# ---------------------------------------------------------------------------------------------


def time_reduction(devices: list, shape, dtype=np.float32, reduction: str = "psum",
                   repeats: int = 20) -> float:
    """Seconds of one image reduction (as a pass does it) on ``devices``, median of ``repeats``
    after a warm-up: an upper bound on what each pass spends in the reduction (inside a pass
    it is fused with the accumulation and may overlap nothing else)."""
    import time

    mesh = make_mesh(devices)
    n = len(devices)
    rep = PartitionSpec()

    def local(x):
        return _accumulate(x, x, reduction, n)

    f = jax.jit(shard_map(local, mesh, in_specs=(rep,), out_specs=rep))
    x = zeros_replicated(shape, dtype, mesh)
    f(x).block_until_ready()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        x = f(x)
        x.block_until_ready()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))
