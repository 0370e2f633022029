"""What `--status` and `--dry-run` print: per building and stage the task states (as state.py judges
them), warnings, render devices and unchecksummed arrays; the plan's tasks to run."""
from __future__ import annotations

from collections import Counter, defaultdict

from v360.pipeline.plan.plan import Action
from v360.pipeline.state import state


def _done_markers(tasks) -> list:
    return [t.state.marker for t in tasks if t.state is not None and t.state.has_data]


def print_stage_notes(plan, registry, checked: dict) -> None:
    """--dry-run: each stage's own lines about the plan (Stage.describe_plan: the render says the
    device its tasks would use), for the stages the plan has tasks of. checked: {stage: what its
    pre-flight check found}."""
    for s in registry.stages:
        tasks = [t for t in plan.tasks.values() if t.spec.stage == s.name]
        if s.describe_plan is None or not tasks:
            continue
        for line in s.describe_plan(plan.config.params.get(s.name), checked.get(s.name), _done_markers(tasks)):
            print(line)


def print_stage_facts(plan, registry) -> None:
    """--status: each stage's own lines about what is stored (Stage.describe_store: the render says
    the devices the stored renders were made with)."""
    for s in registry.stages:
        if s.describe_store is None:
            continue
        for line in s.describe_store(_done_markers(t for t in plan.tasks.values() if t.spec.stage == s.name)):
            print(line)


def task_warnings(marker) -> list[str]:
    """The warnings a task recorded in its marker (a state.Marker; anything else has none), as text
    ("view V camera C: message" where given)."""
    out = []
    for w in marker.warnings if isinstance(marker, state.Marker) else ():
        if not isinstance(w, dict):
            out.append(str(w))
            continue
        where = " ".join(f"{k} {w[k]}" for k in ("view", "camera") if w.get(k) is not None)
        out.append(f"{where}: {w.get('message', '')}" if where else str(w.get("message", "")))
    return out


def task_state(t) -> str:
    """done / stale / failed / pending of a planned task: its state.py state, or stale where the plan
    recomputes a done task (--rerun, or its upstream will be recomputed)."""
    if t.action == Action.DONE:
        return "done"
    if t.state is not None and t.state.state == state.FAILED:
        return "failed"
    if (t.state is not None and t.state.state == state.STALE) or t.reason.startswith("stale") \
            or t.reason == "rerun requested":
        return "stale"
    return "pending"


def stale_why(t) -> str:
    """The reason of a stale task, as state.py gives it (no "stale: " prefix)."""
    if t.state is not None and t.state.state == state.STALE:
        return t.state.reason
    return t.reason.removeprefix("stale: ")


def print_status(plan, registry, verbose: bool = False) -> None:
    """done / stale / failed / pending and warnings per building and stage; verbose: every warning's text."""
    rows = defaultdict(lambda: defaultdict(Counter))
    errors = defaultdict(list)
    whys = defaultdict(list)
    warns = defaultdict(list)
    for t in plan.tasks.values():
        b = t.building or "(dataset)"
        st = task_state(t)
        rows[b][t.spec.stage][st] += 1
        if t.state is not None and t.state.has_data:  # the warnings of the data in the store
            texts = task_warnings(t.state.marker)
            rows[b][t.spec.stage]["warnings"] += len(texts)
            prefix = f"shard {t.spec.shard}: " if t.spec.shard is not None else ""
            warns[(b, t.spec.stage)] += [prefix + w for w in texts]
        if st == "failed":
            errors[(b, t.spec.stage)].append(t.state.reason.removeprefix("failed before: "))
        elif st == "stale" and stale_why(t) not in whys[(b, t.spec.stage)]:
            whys[(b, t.spec.stage)].append(stale_why(t))
    for info in plan.buildings:
        if info.error:
            print(f"{info.name}: cannot be read: {info.error}")
    for b, stages in rows.items():
        print(b)
        for s in registry.names:
            if s not in stages:
                continue
            c = stages[s]
            line = ", ".join(f"{k} {c[k]}" for k in ("done", "stale", "failed", "pending", "warnings") if c[k])
            print(f"  {s:16s} {line}")
            for e in errors.get((b, s), [])[:3]:
                print(f"    error: {e}")
            for w in whys.get((b, s), [])[:3]:
                print(f"    why: {w}")
            for w in warns.get((b, s), []) if verbose else []:
                print(f"    warning: {w}")
    print_stage_facts(plan, registry)
    n_warn = sum(len(v) for v in warns.values())
    if n_warn and not verbose:
        print(f"{n_warn} warning(s); --status --verbose prints them")


def print_unchecksummed(store, infos, plan=None) -> None:
    """--status: name the arrays whose chunks carry no crc32c (stores written before v360 added it).
    A building whose every task in `plan` is done, with markers recording crc32c on all their
    outputs, is not opened (its arrays' metadata are one GET each on an object store)."""
    from v360.errors import V360Error

    from v360.pipeline.state.state import Marker, unchecksummed_arrays
    from v360.pipeline.store.store import is_checksummed

    if not hasattr(store, "root"):
        return
    vouched: dict[str, bool] = {}  # building -> every task done and its outputs recorded as checksummed
    for t in (plan.tasks.values() if plan is not None else ()):
        if t.building is not None:
            marker = t.state.marker if t.state is not None else None
            vouched[t.building] = vouched.get(t.building, True) and t.action == Action.DONE and marker is not None \
                and isinstance(marker, Marker) and bool(marker.outputs) and not unchecksummed_arrays(marker)
    names = []
    for info in infos:
        if info.error or vouched.get(info.name) or not store.has_building(info.source, info.building_id):
            continue
        for name in store.files.list_dirs(store.group_path(info.source, info.building_id)):
            try:
                if not is_checksummed(store.array(info.source, info.building_id, name)):
                    names.append(f"{info.name}/{name}")
            except V360Error:
                continue  # damaged or not an array: print_metadata_damage names it
    if names:
        shown = ", ".join(names[:4]) + (" ..." if len(names) > 4 else "")
        print(f"note: {len(names)} array(s) are unchecksummed (no crc32c on their chunks: written by an older "
              f"v360; a changed bit there is not detected on read): {shown}")


def print_metadata_damage(store, registry, infos, dims: dict, views_per_shard: int) -> None:
    """--status: each building's zarr.json (and attributes) and each array's, judged against the
    registry's declarations (pipeline/store/metadata.py); a build rewrites what is damaged, then checks the
    shards under it. A link on the way is named as it is (the build refuses it)."""
    from v360.errors import DamagedDataError, StoreLinkError

    from v360.pipeline.store.metadata import (building_fields, group_doc_problem, metadata_problems,
                                              registry_declarations)

    if not hasattr(store, "root"):
        return
    array_dims = {k: v for k, v in dims.items() if k in ("H", "W", "K")}
    repair = "; v360-build rewrites it from the stage declarations, then checks the shards under it"
    for info in infos:
        if info.error:
            continue
        group = store.group_path(info.source, info.building_id)
        try:
            problem = group_doc_problem(store.files, group)
            if problem is None and store.has_building(info.source, info.building_id):
                building_fields(dict(store.building_group(info.source, info.building_id).attrs), f"{group}/zarr.json")
            found = [problem] if problem else list(metadata_problems(
                store.files, group, registry_declarations(registry), len(info.scan_names), array_dims,
                views_per_shard).values())
        except StoreLinkError as e:
            found = [str(e)]
        except DamagedDataError as e:  # the building's attributes (metadata.building_fields)
            found = [str(e)]
        for why in found:
            print(f"damaged: {why}" + ("" if "is a symbolic link (to " in why else repair))


def print_plan(plan, selected) -> None:
    n_run = 0
    for t in plan.tasks.values():
        if t.action == Action.DONE:
            continue
        if t.action == Action.RUN:
            n_run += 1
            print(f"run   {t.id}: {t.reason}")
        elif selected is not None and t.spec.stage not in selected:
            print(f"stale {t.id}: {t.reason} (not selected)")
        else:
            print(f"block {t.id}: {t.reason}")
    print(f"{n_run} task(s) to run, {sum(1 for t in plan.tasks.values() if t.action == Action.DONE)} done")
