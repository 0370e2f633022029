"""Where the driver sends tasks: building placement (scene affinity) and chains of a shard's tasks
fused into one dask task. Pure functions of the plan's tasks (v360/pipeline/run/schedule.py uses them)."""
from __future__ import annotations

from v360.pipeline.plan.plan import PlannedTask


def is_dataset_task(t: PlannedTask) -> bool:
    return t.spec.per_dataset


def building_placement(todo: dict[str, PlannedTask], slots: dict[str, int],
                       offered: dict[str, dict] | None = None) -> dict[str, str]:
    """{building name: worker address} for the scene-affine tasks (those of source stages, which
    load a building: the render, whose worker keeps the building's scene between shards).

    Buildings go, largest first, to the worker with the least work per thread so far (views of its
    tasks), so each worker builds the scenes of its own buildings only; the tasks stay free to run
    elsewhere (dask's loose restrictions), where work stealing moves them when a worker runs dry.
    offered: {worker: resources it offers}; a building goes only to a worker that offers what its
    tasks ask for (render.device on a GPU: the GPU resource), or nowhere in particular if none does.
    """
    if len(slots) < 2:
        return {}
    work: dict[str, int] = {}
    needs: dict[str, dict] = {}
    for t in todo.values():
        if scene_affine(t):
            work[t.building] = work.get(t.building, 0) + max(1, t.spec.view_stop - t.spec.view_start)
            for name, amount in dict(t.spec.resources).items():
                needs.setdefault(t.building, {})[name] = max(amount, needs.get(t.building, {}).get(name, 0))
    load = {addr: 0.0 for addr in slots}
    out = {}
    for b in sorted(work, key=lambda b: (-work[b], b)):
        fit = [a for a in load if all((offered or {}).get(a, {}).get(k, 0) >= v for k, v in needs.get(b, {}).items())]
        if not fit:
            continue
        addr = min(fit, key=lambda a: (load[a], a))
        out[b] = addr
        load[addr] += work[b] / slots[addr]
    return out


def scene_affine(t: PlannedTask) -> bool:
    return not is_dataset_task(t) and not t.upstream_ids and t.building is not None


def shard_chain(todo: dict[str, PlannedTask], members: list[str], first: str, done, taken) -> list[str]:
    """The tasks to run as one dask task from `first` (just become ready): it, then each later task of
    its shard (`members`, plan order) not yet `taken` (submitted or settled) whose upstream tasks of this
    run have all succeeded (`done(u)`) or come earlier in the chain."""
    chain = [first]
    for m in members[members.index(first) + 1:]:
        if not taken(m) and all(u not in todo or u in chain or done(u) for u in todo[m].upstream_ids):
            chain.append(m)
    return chain


def fusable(t: PlannedTask) -> bool:
    """A task the driver may run in one dask task with others of its shard: a shard task that is not
    scene-affine (placed on its building's worker) and needs no worker resource."""
    return not is_dataset_task(t) and not scene_affine(t) and not t.spec.resources
