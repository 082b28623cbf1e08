"""Where per-scene work runs: in this process one scene after another, or as Ray tasks.

``local`` runs a job's scenes here in order and stops at the first error, as mapsam always did.
``ray`` runs one Ray task per scene on a cluster (``--address``) or on a Ray instance it starts
here, with ``--num-cpus``/``--num-gpus`` reserved per task. Every worker process loads the
job's models once and keeps them for the scenes it gets next. Results come back in the order the
scenes were given, so the records they make are the local executor's. A scene that raises is
reported with its error while the others finish (:class:`ScenesFailed` then names them all); a
task whose worker died (killed, out of memory, node lost) is started again and resumes from the
scene's stage caches, which the shared filesystem holds. Workers run in the driver's working
directory, so relative paths of the command line mean the same on every node.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

from mapsam.config import option
from mapsam.errors import InputError, ScenesFailed
from mapsam.progress import progress

INSTALL_HINT = "pip install -e '.[cluster]' in a mapsam checkout, or pip install 'mapsam[cluster]'"


@dataclass
class ExecutorConfig:
    """How the scenes of one command are spread over processes and machines (not a setting of
    the results: the run record does not hold it)."""

    executor: Literal["local", "ray"] = option(
        "local", "local: scene after scene in this process; ray: one Ray task per scene"
    )
    address: str | None = option(
        None,
        "Ray cluster to join (HOST:6379 from `ray start --head`, or 'auto'; default: "
        "RAY_ADDRESS if set, else a Ray instance started here for this command)",
    )
    num_cpus: float = option(1.0, "CPUs each Ray task reserves")
    num_gpus: float | None = option(
        None, "GPUs each Ray task reserves (default: 1 when the cluster has GPUs, else 0)"
    )
    max_parallel: int | None = option(
        None, "most scenes in progress at once (default: as many as the resources allow)"
    )
    retries: int = option(
        3, "times a scene is started again when its worker dies (it resumes from its caches)"
    )

    def validate(self) -> ExecutorConfig:
        """Fails at once, before any work, on bad values or a missing Ray."""
        if self.num_cpus < 0 or (self.num_gpus or 0) < 0 or self.retries < 0:
            raise InputError(
                f"num_cpus {self.num_cpus}, num_gpus {self.num_gpus}, retries {self.retries}: "
                "must be >= 0"
            )
        if self.max_parallel is not None and self.max_parallel < 1:
            raise InputError(f"max_parallel {self.max_parallel}: must be >= 1")
        if self.executor == "ray":
            try:
                import ray  # noqa: F401
            except ImportError:
                raise InputError(
                    f"--executor ray needs Ray, which is not installed: {INSTALL_HINT}"
                ) from None
        return self


class SceneJob(Protocol):
    """Work on one scene folder, picklable so that a Ray worker can run it."""

    def models_key(self) -> str:
        """Names the models :meth:`load_models` loads: jobs with the same key share them."""

    def load_models(self) -> Any:
        """The networks the job needs, loaded once per process."""

    def run(self, scene_dir: Path, models: Any) -> Any:
        """The job on one scene; the result travels back to the driver."""


def execute(
    job: SceneJob,
    scene_dirs: Sequence[Path],
    cfg: ExecutorConfig | None = None,
    models: Any = None,
    on_result: Callable[[int, Any], None] | None = None,
) -> list[Any]:
    """``job.run`` on every scene; results in the order of ``scene_dirs``. ``on_result(i, r)``
    is called as scene ``i`` finishes; ``models`` are those the local executor uses (default:
    loaded here)."""
    cfg = cfg or ExecutorConfig()
    if cfg.executor == "ray":
        return _execute_on_ray(job, list(scene_dirs), cfg, on_result)
    models = job.load_models() if models is None else models
    results = []
    for i, scene_dir in enumerate(scene_dirs):
        results.append(job.run(scene_dir, models))
        if on_result is not None:
            on_result(i, results[-1])
    return results


_worker_models: dict[str, Any] = {}
"""In a Ray worker process: the models of the last job it ran, by :meth:`SceneJob.models_key`."""


def _run_in_worker(job: SceneJob, scene_dir: Path, cwd: str) -> Any:
    """A Ray task: the job on one scene, in the driver's working directory, with the models this
    worker loaded for an earlier scene when they are the same."""
    if not os.path.isdir(cwd):
        raise InputError(
            f"{cwd}: the driver's working directory is not on this node; mapsam's Ray executor "
            "needs the scenes and the run folder on a filesystem every node shares"
        )
    os.chdir(cwd)
    key = job.models_key()
    if key not in _worker_models:
        _worker_models.clear()  # one set of networks per process: a new job frees the old ones
        _worker_models[key] = job.load_models()
    return job.run(scene_dir, _worker_models[key])


def _execute_on_ray(
    job: SceneJob,
    scene_dirs: list[Path],
    cfg: ExecutorConfig,
    on_result: Callable[[int, Any], None] | None,
) -> list[Any]:
    import ray

    started = not ray.is_initialized()
    if started:  # tests and notebooks that initialised Ray themselves keep their instance
        ray.init(address=cfg.address, include_dashboard=False)
    try:
        gpus = cfg.num_gpus
        if gpus is None:
            gpus = 1 if ray.cluster_resources().get("GPU", 0) > 0 else 0
        task = ray.remote(_run_in_worker).options(
            num_cpus=cfg.num_cpus,
            num_gpus=gpus,
            max_retries=cfg.retries,
            retry_exceptions=False,  # an error of the scene itself would only happen again
            runtime_env={"env_vars": {"MAPSAM_PROGRESS": "none"}},  # one bar, the driver's
        )
        job_ref, cwd = ray.put(job), os.getcwd()
        limit = cfg.max_parallel or len(scene_dirs)
        waiting = list(enumerate(scene_dirs))
        running: dict[Any, int] = {}
        results: list[Any] = [None] * len(scene_dirs)
        failed: dict[str, str] = {}

        def finished():
            while waiting or running:
                while waiting and len(running) < limit:
                    i, scene_dir = waiting.pop(0)
                    running[task.remote(job_ref, scene_dir, cwd)] = i
                (ref,), _ = ray.wait(list(running), num_returns=1)
                yield running.pop(ref), ref

        bar = progress(
            finished(),
            f"{len(scene_dirs)} scenes on Ray",
            total=len(scene_dirs),
            unit="scene",
            status=lambda: f"{len(failed)} failed" if failed else "",
        )
        for i, ref in bar:
            try:
                results[i] = ray.get(ref)
            except ray.exceptions.RayTaskError as e:
                cause = e.cause if e.cause is not None else e
                failed[Path(scene_dirs[i]).name] = f"{type(cause).__name__}: {cause}"
                continue
            except ray.exceptions.RayError as e:  # the worker died more often than retried
                failed[Path(scene_dirs[i]).name] = f"{type(e).__name__}: {e}"
                continue
            if on_result is not None:
                on_result(i, results[i])
        if failed:
            raise ScenesFailed(failed, len(scene_dirs))
        return results
    finally:
        if started:
            ray.shutdown()
