"""Run independent tasks on a pool of workers: local processes or a Ray cluster.

``eval.sweep`` and ``training.record`` hand their jobs to a ``TaskRunner`` and consume the
results on the driver, in completion order, one at a time; only the driver writes files.

A worker is described by module-level functions of an importable module (``WorkerSpec``):

* ``init(*initargs)``: once per worker process (e.g. torch threads, device, checkpoint);
* ``job(task, data=None) -> result``: one task (a picklable tuple); ``data`` is the raw bytes of
  the task's scenario file when the Ray backend ships scenarios as bytes, else None (the local
  backend calls ``job(task)``); ``task_scene(path, data)`` builds the scene from either.
  The job warms a planner up itself at its first use (``warp_sp.app.cli.warm_up``), in a local
  worker and in a Ray actor alike, so that no recorded cycle time includes kernel loads or first
  allocations.

Backends (``RunnerConfig.backend``):

``local``
    What the entry points did before: with ``in_process`` (or one worker) the jobs run in this
    process (``init`` then ``map``), otherwise on a ``multiprocessing`` spawn pool with
    ``init`` as initializer, ``imap_unordered`` with chunksize 1 (``maxtasksperchild``
    optional).
``ray``
    ``workers`` Ray actors, each calling ``init`` once and then running one ``job`` at a time
    (one task in flight per actor, so a dying actor loses only its running task). The driver
    connects to ``ray_address`` or ``$RAY_ADDRESS``; without either it starts a private local
    cluster with ``num_cpus = workers``. Every actor asks for 1 CPU and ``gpus_per_worker``
    GPUs (fractional values share a GPU; inside the actor the GPU Ray assigned is ``cuda:0``).
    Actors run at the driver's niceness (Ray starts its workers at 15) and with Ray's
    ``OMP_NUM_THREADS`` (= 1); ``RunStats.ray["worker"]`` records both.
    A task whose actor dies (killed, out of memory, node lost) is put back in front of the
    queue and runs on the next free actor; Ray restarts the dead one, which gets tasks again once
    it answers (a worker down for ``ACTOR_DOWN_LIMIT_S`` is given up); after
    ``max_task_retries`` such losses the task is given up and listed in ``TaskRunner.lost``
    (nothing is written for it, so ``--resume`` redoes it). An exception raised by ``job``
    itself is a bug and stops the run, as with the local pool.
    Scenario files travel as bytes (``ship_scenarios="bytes"``: the driver reads each file
    once, puts it in Ray's object store and drops it when its last task is done) or as paths
    (``"paths"``: every node must see the files under the same path, e.g. a shared folder).
"""
from __future__ import annotations

import importlib
import importlib.util
import logging
import multiprocessing as mp
import os
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional

from ..core.errors import UsageError

BACKENDS = ("local", "ray")
ACTOR_PING_S = 0.5  #: [s] between "are you back?" calls to a Ray worker that is restarting
ACTOR_DOWN_LIMIT_S = 600.0  #: [s] a Ray worker that stays down this long is given up
SHIP_MODES = ("bytes", "paths")
RAY_EXTRA_HINT = 'pip install -e ".[ray]"'


class RunnerError(UsageError):
    """A runner cannot start (bad option, Ray missing or unreachable); the message is one line
    (``warp_sp.app.cli.run_main`` prints it and exits with status 2)."""


@dataclass(frozen=True)
class RunnerConfig:
    """How tasks are run.  See the module docstring for the two backends.

    backend: "local" or "ray".
    workers: worker processes (local) or Ray actors (ray), >= 1.
    ray_address: Ray cluster to connect to (None: $RAY_ADDRESS, else a new local cluster).
    gpus_per_worker: GPUs per Ray actor (>= 0, fractional allowed); ray only.
    ship_scenarios: "bytes" or "paths" (ray only; see the module docstring).
    max_task_retries: how often one task may lose its actor before it is given up (>= 0).
    in_process: local backend: run the jobs in this process even with several workers.
    maxtasksperchild: local pool: restart a worker process after this many tasks (None: never).
    """

    backend: str = "local"
    workers: int = 1
    ray_address: Optional[str] = None
    gpus_per_worker: float = 0.0
    ship_scenarios: str = "bytes"
    max_task_retries: int = 3
    in_process: bool = False
    maxtasksperchild: Optional[int] = None

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"--backend: {self.backend!r} is not one of {', '.join(BACKENDS)}")
        if int(self.workers) < 1:
            raise ValueError(f"--workers: must be >= 1, got {self.workers}")
        if not (self.gpus_per_worker >= 0.0):  # also rejects NaN
            raise ValueError(f"--gpus-per-worker: must be >= 0, got {self.gpus_per_worker}")
        if self.gpus_per_worker > 0 and self.backend != "ray":
            raise ValueError("--gpus-per-worker: only with --backend ray")
        if self.ship_scenarios not in SHIP_MODES:
            raise ValueError(f"--ship-scenarios: {self.ship_scenarios!r} is not one of {', '.join(SHIP_MODES)}")
        if int(self.max_task_retries) < 0:
            raise ValueError(f"max_task_retries: must be >= 0, got {self.max_task_retries}")
        if self.maxtasksperchild is not None and int(self.maxtasksperchild) < 1:
            raise ValueError(f"maxtasksperchild: must be >= 1, got {self.maxtasksperchild}")


@dataclass(frozen=True)
class WorkerSpec:
    """The worker's functions (module level, importable by module name on every node).

    scenario_index: position of the scenario path in each task tuple (shipped as bytes by the
    Ray backend with ship_scenarios="bytes"); None: tasks carry no scenario."""

    init: Callable
    job: Callable
    initargs: tuple = ()
    scenario_index: Optional[int] = None


# --- command line (the same flags for every entry point) ------------------------------------------
def add_runner_arguments(ap) -> None:
    """Add --backend, --ray-address, --gpus-per-worker, --ship-scenarios to an argparse parser."""
    ap.add_argument("--backend", choices=BACKENDS, default="local",
                    help="local processes (default) or Ray actors (needs the ray extra: " + RAY_EXTRA_HINT + ")")
    ap.add_argument("--ray-address", default=None,
                    help="Ray cluster to join (default $RAY_ADDRESS; without it a local cluster with --workers CPUs)")
    ap.add_argument("--gpus-per-worker", type=float, default=0.0,
                    help="GPUs per Ray worker, fractional allowed (e.g. 0.25: four workers share a GPU)")
    ap.add_argument("--ship-scenarios", choices=SHIP_MODES, default="bytes",
                    help="Ray: send scenario files to the workers as bytes (default), or as paths that every "
                         "node sees (shared folder)")


def config_from_args(args, device: str = "cpu", workers: Optional[int] = None, **local) -> RunnerConfig:
    """RunnerConfig from parsed arguments (``add_runner_arguments`` + ``--workers``).  ``workers``:
    the local backend's process count when the entry point decides it (e.g. 1 on CUDA); the Ray
    backend always starts ``--workers`` actors.  Raises RunnerError with a one-line message
    naming the argument."""
    if args.backend == "ray" or workers is None:
        workers = args.workers
    try:
        cfg = RunnerConfig(backend=args.backend, workers=workers, ray_address=args.ray_address,
                           gpus_per_worker=args.gpus_per_worker, ship_scenarios=args.ship_scenarios, **local)
    except ValueError as e:
        raise RunnerError(str(e)) from None
    if cfg.backend == "ray":
        if importlib.util.find_spec("ray") is None:
            raise RunnerError(f"--backend ray: Ray is not installed ({RAY_EXTRA_HINT})")
        address = cfg.ray_address or os.environ.get("RAY_ADDRESS")
        if address:
            _probe(address)
        if device.startswith("cuda") and cfg.gpus_per_worker <= 0:
            raise RunnerError("--gpus-per-worker: --device cuda with --backend ray needs a GPU share per worker "
                              "(e.g. --gpus-per-worker 0.5)")
    return cfg


# --- functions by name (what a Ray worker imports) --------------------------------------------------
def _function_ref(fn: Optional[Callable]) -> Optional[tuple]:
    """(module, name) of a module-level function; ``__main__`` becomes the module it was run as
    (``python -m eval.sweep`` -> ``eval.sweep``), which a Ray worker can import."""
    if fn is None:
        return None
    mod = fn.__module__
    if mod == "__main__":
        spec = getattr(sys.modules["__main__"], "__spec__", None)
        if spec is None or not spec.name:
            raise RunnerError(f"{fn.__qualname__}: run the program as a module (python -m ...) for --backend ray")
        mod = spec.name
    if "." in fn.__qualname__ or "<" in fn.__qualname__:
        raise RunnerError(f"{fn.__qualname__}: a worker function must be defined at module level")
    return mod, fn.__qualname__


def _resolve(ref: Optional[tuple]) -> Optional[Callable]:
    if ref is None:
        return None
    return getattr(importlib.import_module(ref[0]), ref[1])


def task_scene(path: str, data: Optional[bytes] = None):
    """The ``Scene`` of a task's scenario file: built from ``data`` (the file's bytes, shipped by
    the Ray backend) when given, else read from ``path``.  A bad file raises the same
    ``ScenarioError`` text either way (naming ``path``), so skipped records do not depend on how
    the file travelled."""
    import gzip

    from ..scenes.scenario import ScenarioError, build_scene, scenario_id_of

    if data is None:
        return build_scene(path)
    sid = scenario_id_of(path)
    raw = bytes(data)
    if raw[:2] == b"\x1f\x8b":  # as warp_sp.scenes.scenario reads a file
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as e:
            raise ScenarioError(f"{path}: corrupt gzip data ({e})") from None
    try:
        return build_scene(raw, scenario_id=sid)
    except ScenarioError as e:
        msg = str(e)
        if msg.startswith(sid + ": "):
            raise ScenarioError(f"{path}: {msg[len(sid) + 2:]}") from None
        raise


def load_run_scene(path: str, data: Optional[bytes] = None, cache=None, population: Optional[str] = None):
    """The scene a run of the scenario file ``path`` drives: loaded from ``cache`` (a
    ``warp_sp.scenes.scene_cache.SceneCache``: no CommonRoad needed) where it holds the scenario,
    else built (``task_scene``: from ``data`` when the file travelled as bytes); then, with
    ``population`` ("usable", "reachable", "inbox"), checked against it
    (``warp_sp.scenes.splits.check_population``, raising ``NotInPopulation``).  The one loader of
    the per-scenario runs and the lockstep driver."""
    from ..scenes.scenario import scenario_id_of

    sid = scenario_id_of(path)
    scene = cache.load(sid) if cache is not None and sid in cache else task_scene(path, data)
    if population:
        from ..scenes.splits import check_population
        check_population(scene, population)
    return scene


class _RayWorker:
    """Body of one Ray actor: ``init`` once, then ``job`` per task."""

    def __init__(self, init_ref: tuple, initargs: tuple, job_ref: tuple, nice: Optional[int] = None):
        if nice is not None:  # Ray starts workers at niceness 15; run at the driver's, like local workers
            try:
                os.setpriority(os.PRIO_PROCESS, 0, nice)
            except OSError:  # lowering it needs privileges: keep Ray's (describe() records it)
                pass
        self._job = _resolve(job_ref)
        _resolve(init_ref)(*initargs)

    def describe(self) -> dict:
        """The worker process's thread and priority settings (recorded with the run's timings)."""
        torch = sys.modules.get("torch")
        return {"nice": os.getpriority(os.PRIO_PROCESS, 0), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
                "torch_threads": torch.get_num_threads() if torch is not None else None}

    def run(self, task, data):
        return self._job(task, data)


def _probe(address: str, timeout_s: float = 10.0) -> None:
    """Fail fast where nothing listens at a host:port address (ray.init would wait for it)."""
    import socket

    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto" and the like: Ray resolves them and fails quickly itself
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise RunnerError(f"--ray-address {address}: no Ray cluster answers there ({e.strerror or e})") from None


# --- the runner ---------------------------------------------------------------------------------------
@dataclass
class RunStats:
    """What a run did, for the manifest: backend, workers, tasks done, retried and lost."""

    backend: str
    workers: int
    done: int = 0
    retried: int = 0
    lost: int = 0
    ray: dict = field(default_factory=dict)  # version, address, cluster resources, ship mode

    def as_dict(self) -> dict:
        out = {"backend": self.backend, "workers": self.workers, "done": self.done, "retried": self.retried,
               "lost": self.lost}
        if self.ray:
            out["ray"] = self.ray
        return out


class TaskRunner:
    """``with TaskRunner(spec, config) as r: for result in r.imap(tasks): ...``

    Results come in completion order (not task order).  Leaving the ``with`` block stops the
    workers (and a local Ray cluster this runner started)."""

    def __init__(self, spec: WorkerSpec, config: RunnerConfig):
        self.spec = spec
        self.config = config
        self.stats = RunStats(config.backend, int(config.workers))
        self.lost: list = []  # (task, one-line reason) of tasks given up after max_task_retries
        self._pool = None
        self._actors: list = []
        self._ray_connected = False

    def __enter__(self) -> "TaskRunner":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(ok=exc_type is None)

    def close(self, ok: bool = True) -> None:
        if self._pool is not None:
            if ok:
                self._pool.close()
                self._pool.join()
            else:
                self._pool.terminate()
            self._pool = None
        if self._actors:
            import ray
            for a in self._actors:
                try:
                    ray.kill(a, no_restart=True)
                except Exception:  # noqa: BLE001  an actor that is already gone
                    pass
            self._actors = []
        if self._ray_connected:
            import ray
            ray.shutdown()  # also stops the local cluster this runner started
            self._ray_connected = False

    def imap(self, tasks: Iterable) -> Iterator:
        tasks = list(tasks)
        if self.config.backend == "ray":
            return self._ray_imap(tasks)
        return self._local_imap(tasks)

    # --- local -----------------------------------------------------------------------------------
    def _local_imap(self, tasks: list) -> Iterator:
        s, c = self.spec, self.config
        if c.workers <= 1 or c.in_process:
            s.init(*s.initargs)
            it = map(s.job, tasks)
        else:
            self._pool = mp.get_context("spawn").Pool(c.workers, initializer=s.init, initargs=s.initargs,
                                                      maxtasksperchild=c.maxtasksperchild)
            it = self._pool.imap_unordered(s.job, tasks, chunksize=1)
        for res in it:
            self.stats.done += 1
            yield res

    # --- ray -------------------------------------------------------------------------------------
    def _connect(self):
        import ray
        c = self.config
        address = c.ray_address or os.environ.get("RAY_ADDRESS") or None
        kw = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
        if address:
            _probe(address)
        try:
            if address:
                ray.init(address=address, **kw)
            else:  # "local": always a new private cluster, never a stray one found on this machine
                ray.init(address="local", num_cpus=int(c.workers), **kw)
        except Exception as e:  # noqa: BLE001  unreachable address, bad flag, ...
            where = f"--ray-address {address}" if address else "a local Ray cluster"
            raise RunnerError(f"--backend ray: cannot start or join {where} ({type(e).__name__}: "
                              f"{str(e).splitlines()[0] if str(e) else ''})") from None
        self._ray_connected = True
        self.stats.ray = {"version": ray.__version__, "address": address or "local",
                          "cluster_resources": {k: v for k, v in ray.cluster_resources().items()
                                                if k in ("CPU", "GPU", "memory")},
                          "ship_scenarios": c.ship_scenarios, "gpus_per_worker": c.gpus_per_worker,
                          "max_task_retries": c.max_task_retries}
        gpus = float(ray.cluster_resources().get("GPU", 0.0))
        if c.gpus_per_worker > gpus:
            raise RunnerError(f"--gpus-per-worker: {c.gpus_per_worker} GPUs per worker, but the cluster has {gpus:g}")
        return ray

    def _ray_imap(self, tasks: list) -> Iterator:
        s, c = self.spec, self.config
        refs = (_function_ref(s.init), _function_ref(s.job))
        ray = self._connect()
        actor_cls = ray.remote(_RayWorker)
        opts = dict(num_cpus=1, max_restarts=-1, max_task_retries=0, max_concurrency=1)
        if c.gpus_per_worker > 0:
            opts["num_gpus"] = c.gpus_per_worker
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        self._actors = [actor_cls.options(**opts).remote(refs[0], tuple(s.initargs), refs[1], nice)
                        for _ in range(int(c.workers))]
        retryable = (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError,
                     ray.exceptions.NodeDiedError, ray.exceptions.OutOfMemoryError)

        ship_bytes = c.ship_scenarios == "bytes" and s.scenario_index is not None
        left = Counter(t[s.scenario_index] for t in tasks) if ship_bytes else Counter()
        stored: dict = {}  # scenario path -> ObjectRef of its bytes (dropped after its last task)

        def data_of(task):
            if not ship_bytes:
                return None
            path = task[s.scenario_index]
            if path not in stored:
                try:
                    stored[path] = ray.put(Path(path).read_bytes())
                except OSError:
                    stored[path] = None  # the worker gets the path and records the failure as usual
            return stored[path]

        def finished(task):
            if ship_bytes:
                path = task[s.scenario_index]
                left[path] -= 1
                if left[path] <= 0:
                    stored.pop(path, None)

        def first_line(e, last=False) -> str:
            lines = str(e).strip().splitlines() or [type(e).__name__]
            return (lines[-1] if last else lines[0])[:300]

        pending = deque(enumerate(tasks))
        free = deque(range(len(self._actors)))
        inflight: dict = {}  # ObjectRef -> ("task", actor, task index, task) or ("ping", actor, None, None)
        back_at: dict = {}  # actor whose worker died -> when to ask again whether it is back
        down_since: dict = {}  # actor -> when it went down (given up after ACTOR_DOWN_LIMIT_S)
        losses: Counter = Counter()
        n_tasks = 0  # tasks in flight
        while pending or n_tasks:
            now = time.monotonic()
            for a in [a for a, due in back_at.items() if due <= now]:
                del back_at[a]  # a restarting actor is not sent a task before it answers
                inflight[self._actors[a].describe.remote()] = ("ping", a, None, None)
            while free and pending:
                a = free.popleft()
                i, t = pending.popleft()
                inflight[self._actors[a].run.remote(t, data_of(t))] = ("task", a, i, t)
                n_tasks += 1
            if not inflight:  # every actor is restarting: wait for the next ping
                if not back_at:
                    raise RunnerError("--backend ray: every Ray worker is gone")
                time.sleep(max(0.0, min(back_at.values()) - time.monotonic()))
                continue
            timeout = max(0.0, min(back_at.values()) - now) if back_at else None
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=timeout)
            if not ready:
                continue
            kind, a, i, t = inflight.pop(ready[0])
            n_tasks -= kind == "task"
            try:
                res = ray.get(ready[0])
            except retryable as e:
                if getattr(e, "actor_init_failed", False):  # init() raised: no retry can help
                    raise RunnerError(f"--backend ray: a worker failed to start ({first_line(e, last=True)})") from None
                down_since.setdefault(a, time.monotonic())
                if time.monotonic() - down_since[a] > ACTOR_DOWN_LIMIT_S:
                    self.stats.ray.setdefault("workers_given_up", 0)
                    self.stats.ray["workers_given_up"] += 1
                else:
                    back_at[a] = time.monotonic() + ACTOR_PING_S
                if kind == "task":
                    losses[i] += 1
                    if losses[i] > c.max_task_retries:
                        self.lost.append((t, f"{type(e).__name__}: {first_line(e)}"))
                        self.stats.lost += 1
                        finished(t)
                    else:  # first in line for the next free actor
                        self.stats.retried += 1
                        pending.appendleft((i, t))
                continue
            except ray.exceptions.RayTaskError as e:  # job() raised: a bug, as fatal as in the local pool
                raise e.as_instanceof_cause() from None
            down_since.pop(a, None)
            free.append(a)
            if kind == "ping":
                continue
            finished(t)
            self.stats.done += 1
            yield res
        try:  # Ray gives its workers OMP_NUM_THREADS = num_cpus (1 here): record what they ran with
            if free:
                self.stats.ray["worker"] = ray.get(self._actors[free[0]].describe.remote(), timeout=60)
        except Exception:  # noqa: BLE001  an actor lost at the very end: the run is still complete
            pass


def check_runner_args(ap, args) -> None:
    """Validate the runner flags right after parsing (before anything is written): one argparse
    error line naming the flag."""
    try:
        config_from_args(args, device=args.device)
    except RunnerError as e:
        ap.error(str(e))
