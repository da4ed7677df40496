"""Where the per-clip work runs: one process (``serial``) or a Ray pool (``ray``), one interface.

``open_engine(EngineOptions(engine="ray", workers=N, address=None))`` gives an engine whose
``map(spec, items, progress)`` runs ``spec.build()(index, name, payload)`` once per item and
returns a `MapResult`: the values by item index (sorted, so completion order never shows) and
the items that failed with their error. The caller merges the values itself, with the same code
on both engines (`eventad.runtime.eval.evaluate` merges clips into the metrics).

- ``spec``: a picklable object with ``build() -> worker`` (``worker(index, name, payload) ->
  value``); a worker is built once per process and reused for every item of the spec (the
  ray engine keeps one per actor, keyed by the spec's digest, so a quantize fallback loop
  reuses its actors for every candidate bundle).
- Faults: an item whose worker raises is tried ``1 + retries`` times (Ray: the actor method's
  ``max_task_retries`` with ``retry_exceptions``; serial: a loop), then reported in
  ``MapResult.failed`` as {index, name, error}; a worker process that dies (killed, OOM) is
  restarted by Ray (``max_restarts``) and its in-flight item is run again there. The driver
  keeps one value per index: an item is never lost or counted twice.
- `FolderBytes`: a folder's files as bytes, for specs that ship a bundle through Ray's object
  store to nodes that do not share the driver's filesystem.

Ray is optional (``pip install .[scale]``): it is imported only by the ray engine, and asking
for it without Ray installed is an InputError naming the extra. docs/scale.md.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from eventad.runtime.core.errors import InputError

ENGINES = ("serial", "ray")
INSTALL_HINT = "pip install 'eventad-deploy[scale]' (or pip install .[scale])"


class Spec(Protocol):
    """What an engine maps: builds the per-process worker."""

    def build(self) -> Callable[[int, str, Any], Any]: ...


@dataclass(frozen=True)
class EngineOptions:
    """``engine`` serial | ray; ``workers`` Ray actors (None: os.cpu_count(), or the cluster's
    CPUs with ``address``); ``address`` Ray's own address ("auto", "ray://host:10001",
    "host:6379"), None = start a local runtime; ``retries`` extra attempts of a failing item;
    ``transfer`` how a bundle reaches the workers: "path" (shared filesystem), "object"
    (bytes in Ray's object store), "auto" (path locally, object with ``address``)."""

    engine: str = "serial"
    workers: int | None = None
    address: str | None = None
    retries: int = 1
    transfer: str = "auto"

    def __post_init__(self) -> None:
        src = "EngineOptions"
        if self.engine not in ENGINES:
            raise InputError("--engine", "", expected=" or ".join(ENGINES), got=repr(self.engine))
        w = self.workers
        if w is not None and (isinstance(w, bool) or not isinstance(w, int) or w < 1):
            raise InputError("--workers", "", expected="an integer >= 1", got=repr(w))
        if isinstance(self.retries, bool) or not isinstance(self.retries, int) or self.retries < 0:
            raise InputError("--retries", "", expected=">= 0", got=repr(self.retries))
        if self.transfer not in ("auto", "path", "object"):
            raise InputError(
                src, "", field="transfer", expected="auto, path or object", got=self.transfer
            )
        if self.engine == "serial" and self.address is not None:
            raise InputError("--address", "only used with --engine ray")

    @property
    def ships_bytes(self) -> bool:
        """Whether bundles travel as bytes in the object store (see ``transfer``)."""
        if self.transfer == "auto":
            return self.engine == "ray" and self.address is not None
        return self.transfer == "object"


@dataclass
class MapResult:
    """``values``: index -> value (ascending index); ``failed``: [{index, name, error}]
    (ascending index); ``timings``: index -> {"s": seconds in the worker (the successful
    attempt on Ray), "cpu_s": CPU seconds of the worker process (all its threads) meanwhile,
    "open_s": of which building the worker (opening the bundle: the first item
    of a worker), "worker": "pid<N>", "attempts" (serial only; Ray retries inside)};
    ``workers``: how many ran; ``startup_s``: starting the pool (Ray runtime + actors)."""

    values: dict[int, Any] = field(default_factory=dict)
    failed: list[dict[str, Any]] = field(default_factory=list)
    timings: dict[int, dict[str, Any]] = field(default_factory=dict)
    workers: int = 1
    startup_s: float = 0.0


class ItemError(Exception):
    """An item's failure as it crosses processes: the original ``Type: message`` as text
    (the project's InputError does not pickle: its constructor takes keywords)."""


def error_text(exc: BaseException) -> str:
    """``Type: message`` (first line) of the original exception; a Ray task error is unwrapped."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        exc = cause
    if isinstance(exc, ItemError):
        return str(exc)
    msg = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {msg[0] if msg else ''}".rstrip(": ")


def spec_digest(spec: object) -> str:
    """sha256 of the pickled spec: the key a worker caches its built worker under."""
    try:
        blob = pickle.dumps(spec, protocol=5)
    except (pickle.PicklingError, TypeError, AttributeError):
        import cloudpickle  # ships with Ray; only specs holding closures need it

        blob = cloudpickle.dumps(spec, protocol=5)
    return hashlib.sha256(blob).hexdigest()


# --------------------------------------------------------------------------------------------
# a folder as bytes (bundles to cluster nodes without a shared filesystem)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FolderBytes:
    """Every file of a folder (relative name -> bytes) and a digest of them all."""

    name: str
    files: tuple[tuple[str, bytes], ...]
    digest: str

    @classmethod
    def from_dir(cls, folder: str | Path) -> FolderBytes:
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError(folder, "no such folder")
        files = tuple(
            (p.relative_to(folder).as_posix(), p.read_bytes())
            for p in sorted(folder.rglob("*"))
            if p.is_file()
        )
        h = hashlib.sha256()
        for rel, data in files:
            h.update(rel.encode() + b"\0" + hashlib.sha256(data).digest())
        return cls(folder.name, files, h.hexdigest())

    @property
    def n_bytes(self) -> int:
        return sum(len(d) for _, d in self.files)

    def materialise(self, root: str | Path | None = None) -> Path:
        """Write the files under ``root`` (default: the temp dir) / eventad-<digest>/<name>;
        an existing complete copy is reused. Returns that folder."""
        base = Path(root or tempfile.gettempdir()) / f"eventad-{self.digest[:16]}"
        out = base / self.name
        done = base / ".complete"
        if done.is_file():
            return out
        tmp = Path(tempfile.mkdtemp(prefix=".part-", dir=_mkdir(base)))
        for rel, data in self.files:
            p = tmp / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        try:
            os.replace(tmp, out)
        except OSError:  # another worker on this node won the race: use its copy
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
        done.touch()
        return out


def _mkdir(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p


# --------------------------------------------------------------------------------------------
# engines
# --------------------------------------------------------------------------------------------


class SerialEngine:
    """Every item in this process, in order."""

    name = "serial"

    def __init__(self, options: EngineOptions) -> None:
        self.options = options
        self.workers = 1
        self.startup_s = 0.0
        self._cache: tuple[str, Any] | None = None

    def _worker(self, spec: Spec) -> tuple[Any, float]:
        """(the spec's worker, seconds spent building it now: 0 when cached)."""
        key = spec_digest(spec)
        t0 = time.perf_counter()
        if self._cache is None or self._cache[0] != key:
            self._cache = None  # free the previous worker (sessions) first
            self._cache = (key, spec.build())
        return self._cache[1], time.perf_counter() - t0

    def map(
        self,
        spec: Spec,
        items: Sequence[tuple[int, str, Any]],
        progress: Callable[[int, int, str], None] | None = None,
    ) -> MapResult:
        out = MapResult(workers=1)
        worker = None
        for k, (index, name, payload) in enumerate(items):
            attempts, t0, c0, open_s = 0, time.perf_counter(), time.process_time(), 0.0
            while True:
                attempts += 1
                try:
                    if worker is None:
                        worker, open_s = self._worker(spec)
                    out.values[index] = worker(index, name, payload)
                    break
                except Exception as exc:  # same semantics as Ray's retried tasks
                    if attempts > self.options.retries:
                        out.failed.append({"index": index, "clip": name, "error": error_text(exc)})
                        break
            out.timings[index] = {
                "s": time.perf_counter() - t0,
                "cpu_s": time.process_time() - c0,
                "open_s": open_s,
                "worker": f"pid{os.getpid()}",
                "attempts": attempts,
            }
            if progress:
                progress(k + 1, len(items), name)
        return out

    def close(self) -> None:
        self._cache = None


class RayEngine:
    """A pool of ``workers`` Ray actors (1 CPU each); items are handed out one at a time to
    the first free actor (dynamic load balance), results merged by index."""

    name = "ray"

    def __init__(self, options: EngineOptions) -> None:
        try:
            import ray
        except ImportError:
            raise InputError(
                "--engine", f"'ray' needs Ray, which is not installed: {INSTALL_HINT}"
            ) from None
        t0 = time.perf_counter()
        self.options = options
        self._ray = ray
        self._started = False
        self._actors: list[Any] = []
        if not ray.is_initialized():
            kw: dict[str, Any] = {
                "include_dashboard": False,
                "log_to_driver": False,
                "logging_level": "WARNING",
            }
            if options.address is None:
                kw["num_cpus"] = options.workers or os.cpu_count() or 1
            try:
                ray.init(address=options.address, **kw)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise InputError(
                    "--address", f"cannot start or join Ray ({error_text(exc)})"
                ) from None
            self._started = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = options.workers or max(1, cpus)
        if self.workers > cpus:  # 1-CPU actors beyond the CPUs would wait forever
            self.close()
            raise InputError(
                "--workers",
                "more workers than the Ray runtime has CPUs",
                expected=f"<= {cpus}",
                got=self.workers,
            )
        actor_cls = _actor_class(ray, options.retries)
        self._actors = [actor_cls.remote() for _ in range(self.workers)]
        ray.get([a.ready.remote() for a in self._actors])
        self.startup_s = time.perf_counter() - t0

    def map(
        self,
        spec: Spec,
        items: Sequence[tuple[int, str, Any]],
        progress: Callable[[int, int, str], None] | None = None,
    ) -> MapResult:
        ray = self._ray
        out = MapResult(workers=len(self._actors), startup_s=self.startup_s)
        key = spec_digest(spec)
        spec_ref = [ray.put(spec)]  # nested: resolved by the actor only when not cached
        queue = list(items)[::-1]
        inflight: dict[Any, tuple[Any, tuple[int, str, Any]]] = {}
        free = list(self._actors)
        done = 0
        while queue or inflight:
            while free and queue:
                actor = free.pop()
                item = queue.pop()
                ref = actor.run.remote(key, spec_ref, *item)
                inflight[ref] = (actor, item)
            ready, _ = ray.wait(list(inflight), num_returns=1)
            ref = ready[0]
            actor, (index, name, _payload) = inflight.pop(ref)
            if index in out.values or any(f["index"] == index for f in out.failed):
                raise RuntimeError(f"engine: item {index} ({name}) returned twice")
            try:
                value, timing = ray.get(ref)
                out.values[index] = value
                out.timings[index] = timing
                free.append(actor)
            except ray.exceptions.RayActorError as exc:  # restarts exhausted: drop the actor
                out.failed.append({"index": index, "clip": name, "error": error_text(exc)})
                self._actors.remove(actor)
                if not self._actors:
                    for i, n, _p in queue[::-1]:
                        out.failed.append({"index": i, "clip": n, "error": "no Ray worker left"})
                    queue.clear()
            except Exception as exc:  # the item raised on every attempt
                out.failed.append({"index": index, "clip": name, "error": error_text(exc)})
                free.append(actor)
            done += 1
            if progress:
                progress(done, len(items), name)
        out.values = dict(sorted(out.values.items()))
        out.timings = dict(sorted(out.timings.items()))
        out.failed.sort(key=lambda f: f["index"])
        return out

    def worker_pids(self) -> list[int]:
        """The process ids of the live actors (tests kill one)."""
        return self._ray.get([a.pid.remote() for a in self._actors])

    def close(self) -> None:
        for a in self._actors:
            self._ray.kill(a)
        self._actors = []
        if self._started:
            self._ray.shutdown()
            self._started = False


_ACTOR: dict[int, Any] = {}


def _actor_class(ray: Any, retries: int) -> Any:
    """The Ray actor class (made once per retry count; Ray is imported only here)."""
    if retries in _ACTOR:
        return _ACTOR[retries]

    @ray.remote(
        num_cpus=1,
        max_restarts=max(1, retries + 1),
        max_task_retries=retries,
        # one CPU per actor: numba's parallel graph kernels and OpenMP get one thread too
        runtime_env={"env_vars": {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}},
    )
    class ClipWorker:
        """Builds a spec's worker once (cached by digest) and runs items through it."""

        def __init__(self) -> None:
            self._key: str | None = None
            self._worker: Any = None

        def ready(self) -> bool:
            return True

        def pid(self) -> int:
            return os.getpid()

        @ray.method(retry_exceptions=True)
        def run(self, key: str, spec_ref: list, index: int, name: str, payload: Any) -> tuple:
            t0, c0 = time.perf_counter(), time.process_time()
            if self._key != key:
                self._worker = None
                self._worker = ray.get(spec_ref[0]).build()
                self._key = key
            open_s = time.perf_counter() - t0
            try:
                value = self._worker(index, name, payload)
            except Exception as exc:
                raise ItemError(error_text(exc)) from None
            return value, {
                "s": time.perf_counter() - t0,
                "cpu_s": time.process_time() - c0,
                "open_s": open_s,
                "worker": f"pid{os.getpid()}",
            }

    _ACTOR[retries] = ClipWorker
    return ClipWorker


Engine = SerialEngine | RayEngine


@contextmanager
def open_engine(options: EngineOptions | None = None) -> Iterator[Engine]:
    """The engine of ``options`` (default serial), closed (actors killed, a Ray runtime this
    started shut down) on exit."""
    options = options or EngineOptions()
    eng: Engine = RayEngine(options) if options.engine == "ray" else SerialEngine(options)
    try:
        yield eng
    finally:
        eng.close()
