"""Run evaluation workers as Ray actors (``--ray ADDRESS`` or ``--ray local``).

Ray is an optional extra (``pip install -e ".[ray]"``) imported only here, only when asked for.
Each actor is one :class:`traj_vln_mj.eval.worker.EvalWorker` (its own planner and world, 1 CPU),
so the scheduler of :mod:`traj_vln_mj.eval.runner` drives actors exactly like local processes. An
actor that dies (its node lost, ``os._exit``, OOM kill) is replaced and its episode retried once.

On a cluster every node needs this package, the scenes and the episode files at the same paths
(or a runtime environment that provides them); results are written by the driver only.
"""

from __future__ import annotations

import contextlib
from typing import Any

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.eval.jobs import Job
from traj_vln_mj.eval.pool import Died, Done, Event, InitFailed, describe_init_error
from traj_vln_mj.eval.worker import THREAD_VARS, EvalWorker, WorkerSettings

LOCAL = "local"


def import_ray() -> Any:
    """``import ray`` or a ConfigError that says how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "--ray needs Ray, an optional extra: pip install -e '.[ray]' (or 'ray[default]'); "
            "without --ray the evaluation runs in local worker processes"
        ) from None
    return ray


class _ActorBody:
    """The actor class body (wrapped with ``ray.remote`` lazily)."""

    def __init__(self, settings: WorkerSettings) -> None:
        self.error: tuple[str, str] = ("", "")
        self.worker: EvalWorker | None = None
        try:
            self.worker = EvalWorker(settings)
        except Exception as exc:
            self.error = describe_init_error(exc)

    def run(self, job: Job, attempt: int) -> tuple[str, Any]:
        if self.worker is None:
            return ("init_failed", self.error)
        return ("done", self.worker.run(job, attempt))

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()


class RayPool:
    """``size`` Ray actors of 1 CPU each; connects to ``address`` (``local`` starts Ray here)."""

    def __init__(self, size: int, settings: WorkerSettings, *, address: str = LOCAL) -> None:
        ray = import_ray()
        self._ray = ray
        self.size = size
        self._owns_ray = False
        if not ray.is_initialized():
            if address == LOCAL:
                ray.init(num_cpus=size, include_dashboard=False, log_to_driver=True)
            else:
                try:
                    ray.init(address=address)
                except (ConnectionError, ValueError, RuntimeError) as exc:
                    raise ConfigError(
                        f"--ray {address!r}: could not connect to a Ray cluster ({exc}); give "
                        "the head's address (e.g. ray://HOST:10001 or HOST:6379, 'auto' for the "
                        "cluster of this node) or 'local' to start Ray on this machine"
                    ) from exc
            self._owns_ray = True
        # one CPU per actor, so one thread per pool (OpenBLAS threads busy-wait otherwise)
        env = {name: "1" for name in THREAD_VARS}
        self._cls = ray.remote(num_cpus=1, max_restarts=0)(_ActorBody).options(
            runtime_env={"env_vars": env}
        )
        self._settings = settings
        self._actors: list[Any] = [self._cls.remote(settings) for _ in range(size)]
        self._futures: dict[Any, int] = {}

    def submit(self, slot: int, job: Job, attempt: int) -> None:
        """Start ``job`` on actor ``slot``."""
        self._futures[self._actors[slot].run.remote(job, attempt)] = slot

    def wait(self, timeout: float) -> list[Event]:
        """Finished jobs and dead actors."""
        if not self._futures:
            return []
        ready, _ = self._ray.wait(list(self._futures), num_returns=1, timeout=timeout)
        events: list[Event] = []
        for ref in ready:
            slot = self._futures.pop(ref)
            try:
                tag, payload = self._ray.get(ref)
            except self._ray.exceptions.RayActorError as exc:
                events.append(
                    Died(
                        slot,
                        f"the Ray actor died ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''})",
                    )
                )
                continue
            except self._ray.exceptions.RayError as exc:
                events.append(Died(slot, f"the Ray task failed ({type(exc).__name__})"))
                continue
            events.append(Done(slot, payload) if tag == "done" else InitFailed(slot, *payload))
        return events

    def restart(self, slot: int) -> None:
        """Replace actor ``slot`` (dead, or hung: then it is killed and its task forgotten)."""
        for ref in [r for r, s in self._futures.items() if s == slot]:
            del self._futures[ref]
        with contextlib.suppress(Exception):  # already gone
            self._ray.kill(self._actors[slot], no_restart=True)
        self._actors[slot] = self._cls.remote(self._settings)

    def close(self, *, terminate: bool = False) -> None:
        """Stop the actors (and Ray, when this pool started it)."""
        ray = self._ray
        if not terminate:
            # a dead actor cannot close; killing it below is enough
            with contextlib.suppress(Exception):
                ray.get([a.close.remote() for a in self._actors], timeout=30)
        for actor in self._actors:
            with contextlib.suppress(Exception):
                ray.kill(actor, no_restart=True)
        self._actors = []
        self._futures.clear()
        if self._owns_ray:
            ray.shutdown()
