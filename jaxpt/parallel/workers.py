"""Rendering on a multi-core CPU with one worker process per core.

XLA's CPU client runs a program's independent kernels concurrently on one intra-op thread pool
of ``max(cores, devices)`` threads, shared by every device of the process. One render on one
device is then spread over all cores at well under one core's pace, and two devices' renders
interleave on the same threads. On the 2-core test machine, two processes pinned to a core each
traced 1.2-1.25x the samples/s of one process with two devices at 800x800 (docs/PERF.md).

:func:`render_workers` starts ``workers`` processes (``spawn``). Each is pinned to its own
cores before its JAX starts, so its pool has one thread per core it owns. Each runs the
single-device pass program on its share of the sub-passes of :func:`jaxpt.parallel.distributed.plan`.
That is the partition ``devices=`` uses: worker ``w`` takes the sub-passes device ``w`` would.
Each worker keeps its own running sum. The parent adds the workers' sums once, at the end, in
worker order. So no collective runs per pass, and the estimator is the single-device one with
the same ``spp_per_pass``: the same samples and the same random numbers. Against that render,
the image differs only by the order of the additions.

:class:`WorkerPool` keeps the workers alive from one frame to the next (``jaxpt render
--workers N --all-frames``): each worker compiles the pass program once, and the frames after
the first find it in their process's cache (the same static configuration compiles nothing).

Scripts that call this must guard their top level with ``if __name__ == "__main__":``, as
``multiprocessing``'s spawn start method requires.
"""

from __future__ import annotations

import os
import queue as queue_mod
import time
import traceback
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

_POLL_S = 0.2  # how often the parent checks that its workers are alive


@dataclass
class WorkersResult:
    """What :func:`render_workers` returns.

    ``image`` (H, W, 3) float32 linear radiance; ``spp_done`` samples per pixel traced in all
    (less than asked when stopped early); ``worker_spp`` per worker; ``compile_seconds`` the
    slowest worker's compile; ``render_seconds`` from the first pass's start to the last pass's
    end (the parent's clock, compiles excluded); ``seconds`` the whole call."""

    image: np.ndarray
    spp_done: int
    worker_spp: list[int]
    nonfinite_samples: int
    segments: int
    compile_seconds: float
    render_seconds: float
    seconds: float
    spp_per_pass: int
    stopped: bool = False
    cpus: list[list[int]] = field(default_factory=list)
    features: tuple[str, ...] = ()
    pool_size: int = 0


class Snapshot(NamedTuple):
    """What :meth:`WorkerSession.snapshot` returns: the image of the samples that the workers'
    sums held (``worker_spp`` per worker, in worker order), and ``render_seconds`` from the first
    pass's start to the end of the last pass those sums hold."""

    image: np.ndarray
    worker_spp: list[int]
    render_seconds: float


def default_workers() -> int:
    """One worker per core this process may run on."""
    return len(_cpus())


def _cpus() -> list[int]:
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def _cpu_sets(n: int) -> list[list[int]]:
    """The cores of this process dealt out to ``n`` workers (each gets at least one)."""
    cpus = _cpus()
    if n <= len(cpus):
        return [cpus[i::n] for i in range(n)]
    return [[cpus[i % len(cpus)]] for i in range(n)]


class WorkerPool:
    """CPU worker processes (one per core by default, each pinned to its own cores) that render
    one :class:`WorkerSession` after another: ``WorkerSession(scene, ..., pool=pool)`` for each
    frame. The processes start with the first session's ``compile()`` and keep their JAX, and so
    their compiled programs, until ``close()`` (or the end of a ``with`` block). A session that
    fails or is interrupted before its workers are done ends the pool's processes, and a later
    session on it raises. Float32 and float64 scenes cannot share a pool (the workers start
    JAX in one mode)."""

    def __init__(self, workers: int | None = None):
        n = default_workers() if workers is None else int(workers)
        if n < 1:
            raise ValueError(f"workers must be >= 1, got {n}")
        self.n_workers, self.cpus = n, _cpu_sets(n)
        self.procs: list = []
        self.x64: bool | None = None
        self.ended = False  # the processes were ended (close, or a failed session)
        self.busy = False  # a session has jobs out on the workers

    def check(self, x64: bool) -> None:
        """Raise unless a session of this precision may run on the pool."""
        if self.ended:
            raise RuntimeError("this worker pool was closed (or a render on it failed)")
        if self.procs and bool(x64) != self.x64:
            raise ValueError("a worker pool renders float32 or float64 scenes, not both: "
                             f"its workers run with x64 {'on' if self.x64 else 'off'}")

    def start(self, x64: bool) -> None:
        """Start the processes (once)."""
        self.check(x64)
        if self.procs:
            return
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self.messages, self.stop, self.snap = ctx.Queue(), ctx.Event(), ctx.Value("i", 0)
        self._jobs = [ctx.Queue() for _ in range(self.n_workers)]
        self.x64 = bool(x64)
        self.procs = [ctx.Process(target=_worker, name=f"jaxpt-worker-{w}", daemon=True,
                                  args=(w, self.cpus[w], self.x64, self._jobs[w], self.messages, self.stop,
                                        self.snap))
                      for w in range(self.n_workers)]
        _start_blocking_sigint(self.procs)

    def submit(self, jobs) -> None:
        """Hand job ``jobs[w]`` to worker ``w`` (the previous session's workers are all done)."""
        if self.busy:
            raise RuntimeError("a render is still running on this worker pool")
        self.stop.clear()
        self.busy = True
        for q, job in zip(self._jobs, jobs, strict=True):
            q.put(job)

    def close(self, at_once: bool = False) -> None:
        """End the processes: each after its current job, or ``at_once``."""
        if self.ended:
            return
        if not at_once and not self.busy:
            for q in getattr(self, "_jobs", []):
                q.put(None)
            for p in self.procs:
                p.join(timeout=5)
        for p in self.procs:
            if p.is_alive():
                p.terminate()
            p.join(timeout=5)
        self.ended = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class WorkerSession:
    """A render on CPU worker processes, with :class:`jaxpt.RenderSession`'s progressive
    interface: ``compile()`` starts the workers and waits for their programs, ``passes()``
    yields a :class:`jaxpt.render.PassInfo` after each worker's pass, and ``image()`` adds the
    workers' sums. Leaving ``passes()`` early (``break``) stops every worker after its current
    pass; the image then holds the samples done. ``snapshot()`` (between passes) asks every
    worker for its sum after its current pass and returns the image so far, without stopping
    them.

    Args:
      scene: a built :class:`jaxpt.Scene` (sent to the workers as numpy arrays).
      spp, key, spp_per_pass: as for :class:`jaxpt.RenderSession`; ``spp_per_pass`` defaults to
        the multi-device choice (:func:`jaxpt.parallel.distributed.balanced_spp_per_pass`).
      workers: processes (default: one per core this process may run on, or the pool's).
      pool: a :class:`WorkerPool` to render on (its processes stay alive for the next session);
        default: a pool of the session's own, ended when its workers are done.
      session_kw: the other :class:`RenderSession` options (depth, filter, nee, pool_size,
        variant, rng, light_sampling, fences); ``devices`` is not allowed.

    A worker that fails raises ``RuntimeError`` with its error, and the other workers are
    ended. The workers ignore SIGINT: a Ctrl-C reaches this process alone. One during
    ``compile()`` ends the workers at once. One during ``passes()`` stops them after their
    current pass, as ``break`` does, and a further one while they finish ends them at once.
    """

    def __init__(self, scene, *, spp: int, workers: int | None = None, key=0,
                 spp_per_pass: int | None = None, pool: WorkerPool | None = None, **session_kw):
        import jax

        from . import distributed
        from ..render import RenderSession

        if "devices" in session_kw or getattr(session_kw.get("execution"), "devices", None) is not None:
            raise ValueError("CPU workers render on one CPU device each; devices= is not allowed")
        if spp_per_pass is None and session_kw.get("execution") is not None:
            spp_per_pass = session_kw["execution"].spp_per_pass
        if pool is not None and workers is not None and int(workers) != pool.n_workers:
            raise ValueError(f"workers={workers} but the pool has {pool.n_workers}")
        self._own_pool = pool is None
        self._pool = WorkerPool(workers) if pool is None else pool
        n = self._pool.n_workers
        # Every option is validated here, before anything starts (this compiles nothing).
        probe = RenderSession(scene, spp=spp, key=key, spp_per_pass=spp_per_pass or 1, **session_kw)
        k = spp_per_pass or distributed.balanced_spp_per_pass(probe.cfg.layout.n_cells, spp, n)
        if k != probe.cfg.spp_per_pass:  # the workers' own configuration (its pool size is reported)
            probe = RenderSession(scene, spp=spp, key=key, spp_per_pass=k, **session_kw)
        self.spp, self.n_workers, self.cfg, self.features = int(spp), n, probe.cfg, probe.features
        self._plan = [_SubPasses(w, n, int(spp), int(k)) for w in range(n)]
        # numpy leaves and an int seed: nothing the workers unpickle may start their JAX early
        self._args = (jax.tree_util.tree_map(np.asarray, scene), spp, probe.seed, k, session_kw)
        self._x64 = np.dtype(self._args[0].camera.eye.dtype) == np.float64
        self._pool.check(self._x64)
        self.cpus = self._pool.cpus
        self.spp_done = self.nonfinite_samples = self.segments = 0
        self.device_spp = [0] * n
        self.compile_seconds = None
        self.render_seconds = 0.0
        self.stopped = False
        self._started = False  # compile() has handed the jobs out
        self._totals: dict[int, np.ndarray] = {}
        self._first = self._last = None
        self._ends = [0.0] * n  # each worker's last pass end (the workers' perf_counter clock)
        self._ended = False  # close() has run: no sums will come
        self._check_at = 0.0

    @property
    def done(self) -> bool:
        return len(self._totals) == self.n_workers

    def compile(self) -> float:
        """Start the workers (once) and wait until each has compiled; the slowest's seconds."""
        if self.compile_seconds is not None:
            return self.compile_seconds
        scene_np, spp, key, k, session_kw = self._args
        try:
            self._pool.start(self._x64)
            self._pool.submit([(scene_np, spp, key, k, plan, session_kw) for plan in self._plan])
            self._started = True
            ready: dict[int, float] = {}
            while len(ready) < self.n_workers:
                msg = self._next()
                if msg[0] == "compiled":
                    ready[msg[1]] = msg[2]
                else:  # a worker with no sub-pass may be done before another has compiled
                    self._handle(msg)
        except BaseException:
            self._abort()
            raise
        self.compile_seconds = max(ready.values())
        return self.compile_seconds

    def passes(self):
        """Yield a PassInfo after each worker's pass, until every worker is done."""
        from ..render import PassInfo

        self.compile()
        finished = False
        try:
            while not self.done:
                info = self._handle(self._next())
                if info is not None:
                    yield PassInfo(self.spp_done, info[0], info[1])
            finished = True
        finally:
            if not finished:  # break, or KeyboardInterrupt: stop after the current passes
                self.stop()

    def stop(self) -> None:
        """Stop every worker after its current pass and collect their sums; a KeyboardInterrupt
        meanwhile ends them at once."""
        if self.done or not self._started or self._ended:
            return
        self.stopped = True
        self._pool.stop.set()
        try:
            while not self.done:
                self._handle(self._next())
        except BaseException:
            self.close()
            raise
        self.close()

    def close(self) -> None:
        """End the workers at once if they are still running (a shared pool's too). Done, they
        have been let go already if the pool is the session's own (see ``_handle``), and a
        shared pool's stay for the next session."""
        if not self._started:
            return
        if not self.done:
            self._abort()
        self._ended = True

    def _abort(self) -> None:
        """End the pool's processes at once (a failure, or an interrupt before they are done)."""
        self._pool.close(at_once=True)
        self._ended = True

    @property
    def _procs(self) -> list:
        return self._pool.procs

    def image(self) -> np.ndarray:
        """The estimate of the samples done, (H, W, 3) float32: the workers' sums added in worker
        order (stops the workers first if they are still running)."""
        if not self.done:
            if self._started:
                self.stop()
            else:
                raise RuntimeError("no pass has run: call compile() and passes() first")
        if not self.done:
            raise RuntimeError("the workers were ended before they returned their images")
        return _estimate([self._totals[w] for w in range(self.n_workers)], self.spp_done)

    def snapshot(self) -> Snapshot:
        """The estimate of the samples done so far, (H, W, 3) float32, while the workers go on:
        each running worker sends its sum after its current pass (a finished one's final sum
        counts as it is). The sums are added in worker order and divided by their samples."""
        self.compile()
        if self.done or self._ended:
            return Snapshot(self.image(), list(self.device_spp), self.render_seconds)
        snap = self._pool.snap
        with snap.get_lock():
            snap.value += 1
            gen = snap.value
        got: dict[int, tuple[np.ndarray, int, float]] = {}  # worker: (sum, spp, end of its pass)
        try:
            while any(w not in self._totals and w not in got for w in range(self.n_workers)):
                msg = self._next()
                if msg[0] == "sum":
                    if msg[2] == gen:
                        got[msg[1]] = (msg[3], msg[4], msg[5])
                else:
                    self._handle(msg)
        except BaseException:
            self.close()
            raise
        parts = [got[w] if w in got else (self._totals[w], self.device_spp[w], self._ends[w])
                 for w in range(self.n_workers)]
        spp = [n for _, n, _ in parts]
        ends = [t for _, n, t in parts if n]
        return Snapshot(_estimate([t for t, _, _ in parts], sum(spp)), spp,
                        max(ends) - self._first if ends else 0.0)

    def _next(self):
        """The next message; raises if a worker failed or died without sending its sum."""
        while True:
            now = time.monotonic()
            if now >= self._check_at:  # also while messages flow: a dead worker sends none
                self._check_at = now + 1.0
                self._check_alive()
            try:
                msg = self._pool.messages.get(timeout=_POLL_S)
            except queue_mod.Empty:
                self._check_alive()
                continue
            return self._checked(msg)

    def _checked(self, msg):
        if msg[0] == "error":
            self.close()
            raise RuntimeError(f"render worker {msg[1]} failed:\n{msg[2]}")
        return msg

    def _check_alive(self) -> None:
        procs = self._pool.procs
        dead = [w for w, p in enumerate(procs) if w not in self._totals and not p.is_alive()]
        if not dead:
            return
        while True:  # a worker exits right after sending its sum: read what it sent first
            try:
                self._handle(self._checked(self._pool.messages.get(timeout=_POLL_S)))
            except queue_mod.Empty:
                break
        dead = [w for w in dead if w not in self._totals]
        if dead:
            self.close()
            raise RuntimeError(f"render worker {dead[0]} exited with status {procs[dead[0]].exitcode} "
                               f"before returning its image")

    def _handle(self, msg):
        """Book one message; returns (nonfinite, seconds) for a pass, else None."""
        kind, w = msg[0], msg[1]
        if kind == "pass":
            _, _, kv, nf, seg, t0, t1 = msg
            self._first = t0 if self._first is None else min(self._first, t0)
            self._last = t1 if self._last is None else max(self._last, t1)
            self.render_seconds = self._last - self._first
            self._ends[w] = t1
            self.spp_done += kv
            self.device_spp[w] += kv
            self.nonfinite_samples += nf
            self.segments += seg
            return nf, t1 - t0
        if kind == "done":
            self._totals[w] = msg[2]
            if self.done:
                self._pool.busy = False
                if self._own_pool:  # nothing more for these workers: let them exit
                    self._pool.close()
                    self._ended = True
        return None


@dataclass(frozen=True)
class _SubPasses:
    """Worker ``w``'s share of :func:`jaxpt.parallel.distributed.plan` ``(spp, k, n)``: the ``(q, k_valid)``
    of sub-passes ``q = w, w + n, w + 2n, ...``, made as they are iterated, so that a plan's size
    (and the job sent to the worker) does not grow with spp."""

    w: int
    n: int
    spp: int
    k: int

    def __iter__(self):
        from .distributed import num_global_passes, sub_pass_valid

        for g in range(num_global_passes(self.spp, self.k, self.n)):
            q = g * self.n + self.w
            yield q, sub_pass_valid(self.spp, self.k, q)


def _estimate(sums, spp: int) -> np.ndarray:
    """The workers' running sums added in worker order, divided by their samples: float32."""
    acc = sums[0]
    for total in sums[1:]:
        acc = acc + total
    if spp == 0:
        return np.zeros(acc.shape, np.float32)
    return (acc / acc.dtype.type(spp)).astype(np.float32)


def render_workers(scene, *, spp: int, workers: int | None = None, key=0, spp_per_pass: int | None = None,
                   progress=None, **session_kw) -> WorkersResult:
    """Render one built frame on ``workers`` CPU worker processes (default: one per core); see
    :class:`WorkerSession` for the arguments.

    ``progress``: optional callable, called with the samples per pixel done so far after each
    worker's pass; if it returns True, the workers stop after their current pass and the result
    holds the image of the samples done (``stopped``)."""
    t_start = time.perf_counter()
    s = WorkerSession(scene, spp=spp, workers=workers, key=key, spp_per_pass=spp_per_pass, **session_kw)
    try:
        s.compile()
        for info in s.passes():
            if progress is not None and progress(info.spp_done):
                break
        image = s.image()
    finally:
        s.close()
    return WorkersResult(
        image=image, spp_done=s.spp_done, worker_spp=list(s.device_spp),
        nonfinite_samples=s.nonfinite_samples, segments=s.segments, compile_seconds=s.compile_seconds,
        render_seconds=s.render_seconds, seconds=time.perf_counter() - t_start,
        spp_per_pass=s.cfg.spp_per_pass, stopped=s.stopped, cpus=s.cpus, features=s.features,
        pool_size=s.cfg.pool_size)


def _start_blocking_sigint(procs) -> None:
    """Start the workers with SIGINT blocked in this thread. The mask is inherited through
    ``exec``, so a Ctrl-C while a worker's Python starts up cannot kill it. This process still
    gets its SIGINT, through its other threads or once the mask is restored."""
    import signal

    if not hasattr(signal, "pthread_sigmask"):
        for p in procs:
            p.start()
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        for p in procs:
            p.start()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _worker(w, cpus, x64, jobs, messages, stop, snap):
    """One worker: pin, start a one-device CPU JAX, then for each job from ``jobs`` (until
    None) run its sub-passes and send back its sum (and, after a pass, its sum so far when the
    parent has asked for a snapshot: ``snap`` grew)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop (SIGINT is
    # also still blocked, from the parent's mask)
    try:
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, cpus)  # before JAX starts: its pool gets one thread per core here
        flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
                 if "xla_force_host_platform_device_count" not in f]
        os.environ["XLA_FLAGS"] = " ".join(flags)
        os.environ.pop("JAX_NUM_CPU_DEVICES", None)
        import jax

        jax.config.update("jax_platforms", "cpu")
        try:
            jax.config.update("jax_num_cpu_devices", 1)
        except AttributeError:  # an older JAX: one CPU device is its default anyway
            pass
        if x64:
            jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp

        from ..render import RenderSession

        seen = 0
        while (job := jobs.get()) is not None:
            scene_np, spp, key, k, passes, session_kw = job
            scene = jax.tree_util.tree_map(jnp.asarray, scene_np)
            s = RenderSession(scene, spp=spp, key=key, spp_per_pass=k, **session_kw)
            messages.put(("compiled", w, s.compile()))  # a frame like the last: found in the cache
            for q, kv in passes:
                if kv == 0 or stop.is_set():
                    continue
                segments = s.segments
                info = s.run_sub_pass(q, kv)
                t1 = time.perf_counter()
                messages.put(("pass", w, kv, info.nonfinite, s.segments - segments, t1 - info.seconds, t1))
                gen = snap.value
                if gen > seen:
                    seen = gen
                    messages.put(("sum", w, gen, s.running_sum(), s.spp_done, t1))
            messages.put(("done", w, s.running_sum()))
    except BaseException:  # noqa: BLE001 -- reported to the parent, which raises it
        messages.put(("error", w, traceback.format_exc()))
