"""Where the batch's Dask workers come from: a LocalCluster on this machine (a worker process per
core, one thread each), a scheduler someone already runs (``--scheduler tcp://HOST:8786``), or a
Slurm / PBS allocation through dask-jobqueue (``--cluster slurm --cluster-config FILE``; the
example file is ``jobqueue_example.yaml`` beside this module)."""

from __future__ import annotations

import os
from pathlib import Path

# A worker that dies mid-take is not retried by the scheduler on its own (its default is 3 times,
# silently): the batch's --retries does it, so that every attempt is a manifest row.
# (A worker may also hold takes queued behind the one it runs: the batch requeues those, unstarted,
# without counting an attempt, when their worker dies.)
SCHEDULER_CONFIG = {"distributed.scheduler.allowed-failures": 0}
DASHBOARD_ADDRESS = ":8787"  # Dask's usual port; a free one is taken when it is in use
JOBQUEUE_EXAMPLE = Path(__file__).with_name("jobqueue_example.yaml")
JOBQUEUE_KINDS = ("slurm", "pbs")


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def local_cluster(workers: int | None = None):
    import dask
    from distributed import LocalCluster

    with dask.config.set(SCHEDULER_CONFIG):
        return LocalCluster(n_workers=workers or default_workers(), threads_per_worker=1, processes=True,
                            dashboard_address=DASHBOARD_ADDRESS)


def jobqueue_cluster(kind: str, config_path: str | Path | None = None, jobs: int = 1, start: bool = True):
    """A dask-jobqueue cluster of ``kind`` (slurm | pbs) configured by the YAML at ``config_path``
    (dask's ``jobqueue.<kind>`` section; see jobqueue_example.yaml); ``jobs`` batch jobs asked for
    when ``start``. Needs the ``batch`` extra (dask-jobqueue)."""
    import dask
    import yaml

    if kind not in JOBQUEUE_KINDS:
        raise ValueError(f"--cluster must be one of {', '.join(JOBQUEUE_KINDS)}, got {kind!r}")
    try:
        import dask_jobqueue
    except ImportError as exc:
        raise ValueError(f"--cluster {kind} needs dask-jobqueue (pip install -e \".[batch]\"): {exc}") from exc
    settings = {}
    if config_path is not None:
        try:
            settings = yaml.safe_load(Path(config_path).read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ValueError(f"{config_path}: not a readable dask-jobqueue config ({exc})") from exc
        if not isinstance(settings.get("jobqueue", {}).get(kind), dict):
            raise ValueError(f"{config_path}: no 'jobqueue.{kind}' section")
    cluster_class = {"slurm": dask_jobqueue.SLURMCluster, "pbs": dask_jobqueue.PBSCluster}[kind]
    # As arguments (the file's keys are the arguments' names, dashed as in dask's config): the
    # cluster reads dask's config again each time it makes a job, after any `with` here has ended.
    arguments = {key.replace("-", "_"): value for key, value in settings.get("jobqueue", {}).get(kind, {}).items()}
    with dask.config.set(SCHEDULER_CONFIG):
        cluster = cluster_class(**arguments)
    if start:
        cluster.scale(jobs=jobs)
    return cluster
