"""Dask worker resources of a run: what its tasks ask for (`Stage.resources` -> `TaskSpec.resources`,
e.g. {"GPU": 1} for a GPU render) and whether a cluster offers it.

A task asking for a resource runs only on a worker started with it (`dask worker ... --resources
GPU=1`); a local cluster's workers all offer what the run's tasks ask for (they are this machine).
"""
from __future__ import annotations

from v360.errors import ConfigError


def resources_needed(todo) -> dict:
    """{dask worker resource: the most one task asks for} over the tasks to run (Stage.resources)."""
    need: dict = {}
    for t in todo.values():
        for name, amount in t.spec.resources:
            need[name] = max(need.get(name, 0), amount)
    return need


def check_resources(client, todo, scheduler: str) -> None:
    """Refuse a run whose tasks ask for a resource no worker of the cluster offers (it would wait
    forever), naming the resource and the stages that need it."""
    need = resources_needed(todo)
    if not need:
        return
    offered: dict = {}
    for w in client.scheduler_info(n_workers=-1)["workers"].values():
        for name, amount in (w.get("resources") or {}).items():
            offered[name] = max(offered.get(name, 0), amount)
    for name, amount in sorted(need.items()):
        if offered.get(name, 0) < amount:
            stages = sorted({t.spec.stage for t in todo.values() if dict(t.spec.resources).get(name)})
            raise ConfigError(f"{', '.join(stages)} tasks need dask worker resource {name}={amount:g}, which no "
                              f"worker of {scheduler} offers; start those workers with `--resources {name}=1` "
                              "(README, 'Rendering on GPUs')")
