"""`v360-build --verify [--quick]`: check every done task's outputs against what its marker recorded.

Per building: its zarr.json is a group's and each array's is as the registry declares
(pipeline/store/metadata.py; a damaged one is named, not marked: the build rewrites it and checks the
shards under it). Per completion marker file: it parses and validates (state.Marker.from_json) and
is its task's own (stage, building, shard, views); no path to its outputs goes through a symbolic
link (named with its target); the building's and each output array's zarr.json exist, each shard
object it wrote exists with the recorded size and (not --quick) crc32c and sha256, and (not --quick)
every chunk of its region decodes (zarr's crc32c on stores that have it), each shard checked against
the marker as it is read. A marker file that is torn, invalid or another task's is damage too (never
skipped: "0 damaged" means every marker file was checked). A damaged task is marked
for the next build: its marker is replaced by a failure record "damaged: ..." (only if the marker
is still the one checked, so a build running meanwhile loses nothing), so the next build runs it
again and, through the upstream keys, everything downstream. No lock is taken: it only reads,
apart from those marks. Works on local and fsspec stores.
"""
from __future__ import annotations

import sys
import time
from collections import defaultdict

from v360.errors import DamagedDataError, StoreLinkError, V360Error
from v360.pipeline.state import state
from v360.pipeline.store.metadata import building_fields, group_doc_problem, metadata_problems, registry_declarations
from v360.pipeline.store.store import Store, is_checksummed


def _decode_problems(store: Store, source: str, bid: str, arrays: list[str], views: range,
                     marker: state.Marker) -> list[str]:
    out = []
    for name in arrays:
        try:
            store.read_region(source, bid, name, views, vouched=marker)
        except V360Error as e:
            out.append(str(e))
        except Exception as e:  # noqa: BLE001 - anything else zarr raises is damage too
            out.append(f"array {name}, views {views.start}-{views.stop - 1}: {type(e).__name__}: {e}")
    return out


def _stage_arrays(store: Store, source: str, bid: str) -> dict[str, list[str]]:
    """{stage: its arrays} of one building, from the arrays' own attrs (no config needed); an array
    whose zarr.json cannot be read is left out (its problem is named by _metadata_damage)."""
    out = defaultdict(list)
    try:
        store.building_group(source, bid)
    except (KeyError, DamagedDataError):
        return out
    for name in store.files.list_dirs(Store.group_path(source, bid)):
        try:
            out[store.array(source, bid, name).attrs.get("stage") or "?"].append(name)
        except V360Error:
            continue
    return out


def _shard_views(store: Store, source: str, bid: str):
    """shard -> its views, from the building's attributes (None where they cannot be read: the views
    are then not compared)."""
    try:
        attrs = dict(store.building_group(source, bid).attrs)
        n, per = int(attrs["n_views"]), int(attrs["views_per_shard"])
    except Exception:  # noqa: BLE001 - a missing group or attribute: output_problems names the group
        return lambda shard: None
    return lambda shard: range(shard * per, min((shard + 1) * per, n)) if per > 0 else None


def _metadata_damage(store: Store, registry, source: str, bid: str) -> dict[str, str]:
    """{array or "": what is wrong} with a building's metadata: its group's zarr.json, each array's
    zarr.json against the registry's declaration (dims and views from the building's attrs)."""
    group = Store.group_path(source, bid)
    problem = group_doc_problem(store.files, group)
    if problem is not None:
        return {"": problem}
    if registry is None:
        return {}
    try:
        f = building_fields(dict(store.building_group(source, bid).attrs), f"{group}/zarr.json")
    except KeyError:
        return {}  # no zarr.json: state.output_problems names it for every task
    except DamagedDataError as e:  # attributes of the wrong type or range (the reader's check)
        return {"": str(e)}
    return metadata_problems(store.files, group, registry_declarations(registry), f["n_views"],
                             {"H": f["height"], "W": f["width"]}, f["views_per_shard"])


def verify_store(location: str, *, quick: bool = False, stream=None, registry=None) -> int:
    """Check the store; print per building what is damaged. Returns the number of damaged tasks and
    metadata files. registry: the stage registry whose declarations the arrays' zarr.json must match
    (None: not checked)."""
    stream = stream or sys.stdout
    store = Store(location, create=False)
    files = store.files
    n_checked = n_damaged = n_meta = 0
    unchecksummed: set[str] = set()
    for source, bid in state.buildings_with_markers(files):
        checked, damaged, meta = _verify_building(store, registry, source, bid, quick, unchecksummed)
        n_checked += checked
        n_damaged += sum(1 for _, shard, _ in damaged if shard is not None)
        n_meta += len(meta) + sum(1 for _, shard, _ in damaged if shard is None)
        _print_building(f"{source}/{bid}", damaged, meta, stream)
    if not state.buildings_with_markers(files):
        print(f"store {store.location}: no finished task to check", file=stream)
    if unchecksummed:
        shown = ", ".join(sorted(unchecksummed)[:5]) + (" ..." if len(unchecksummed) > 5 else "")
        print(f"note: {len(unchecksummed)} array(s) carry no chunk checksums (written by an older v360; checked by "
              f"size and sha256 where their markers record them): {shown}", file=stream)
    what = "presence and size" if quick else "presence, size, sha256 and decoding"
    print(f"verify: {n_checked} done task(s) checked ({what}): {n_damaged} damaged"
          + (f", {n_meta} metadata file(s) or marker folder(s) damaged" if n_meta else "")
          + ("; the next v360-build redoes them and their downstream" if n_damaged else "")
          + ("; v360-build rewrites damaged metadata and refuses to go through a link (move the data it points "
             "to into the store)" if n_meta else ""), file=stream)
    stream.flush()
    return n_damaged + n_meta


def _verify_building(store: Store, registry, source: str, bid: str, quick: bool, unchecksummed: set) -> tuple:
    """(markers checked, [(stage, shard or None, problems)] damaged, {array: problem} of its metadata)
    of one building; each damaged task's marker is replaced by a failure record."""
    files = store.files
    damaged: list[tuple[str, int | None, list[str]]] = []
    try:
        arrays_of = _stage_arrays(store, source, bid)
        meta = _metadata_damage(store, registry, source, bid)
    except StoreLinkError:
        arrays_of, meta = {}, {}  # the tasks' outputs go through the link: output_problems names it
    views_of = _shard_views(store, source, bid)
    try:
        stages = files.list_dirs(f"{state.MARKERS}/{source}/{bid}")
    except StoreLinkError as e:
        stages, damaged = [], [("markers", None, [str(e)])]
    n_checked = 0
    for stage in stages:
        try:
            names = files.list_json(state.stage_marker_dir(stage, source, bid))
        except StoreLinkError as e:
            damaged.append((stage, None, [str(e)]))
            continue
        for shard in (state.shard_of_marker_file(fname) for fname in names):
            if shard is None:
                continue
            try:
                marker = store.read_marker(stage, source, bid, shard)
            except StoreLinkError as e:
                damaged.append((stage, shard, [str(e)]))
                continue
            if marker is None:
                continue  # gone since the listing (a build replacing it)
            n_checked += 1
            problems = _task_problems(store, stage, source, bid, shard, marker, views_of(shard), quick,
                                      sorted(marker.outputs) if isinstance(marker, state.Marker) and marker.outputs
                                      else arrays_of.get(stage, []), meta, unchecksummed)
            if problems:
                damaged.append((stage, shard, problems))
                _mark_damaged(store, stage, source, bid, shard, marker, problems)
    return n_checked, damaged, meta


def _task_problems(store: Store, stage: str, source: str, bid: str, shard: int, marker, views, quick: bool,
                   arrays: list[str], meta: dict, unchecksummed: set) -> list[str]:
    """What is wrong with one done task: its marker (no JSON, invalid, another task's), then its shards."""
    tid = state.task_id(stage, source, bid, shard)
    if isinstance(marker, state.BadMarker):
        return [marker.why]
    other = state.not_its_task(marker, tid, views)
    if other:
        return [other]
    problems = state.output_problems(store.files, marker, quick=quick)
    for a in arrays:
        try:
            if not is_checksummed(store.array(source, bid, a)):
                unchecksummed.add(f"{source}/{bid}/{a}")
        except V360Error:
            pass  # its zarr.json is missing or damaged: named above
    if not problems and not quick:
        readable = [a for a in arrays if a not in meta]  # a damaged zarr.json is rewritten, not its shards
        problems = _decode_problems(store, source, bid, readable, marker.views, marker)
    return problems


def _print_building(name: str, damaged: list, meta: dict, stream) -> None:
    if not (damaged or meta):
        print(f"{name}: ok", file=stream)
        return
    print(f"{name}: {len(damaged)} damaged task(s)" + (f", {len(meta)} damaged metadata file(s)" if meta
                                                       else ""), file=stream)
    for problem in meta.values():
        print(f"  metadata: {problem} (v360-build rewrites it from the declaration, then checks the "
              "shards under it)", file=stream)
    for stage, shard, problems in damaged:
        where = f"{stage} shard {shard}" if shard is not None else stage
        print(f"  {where}: {problems[0]}"
              + (f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""), file=stream)


def _mark_damaged(store: Store, stage: str, source: str, bid: str, shard: int, marker, problems: list[str]) -> None:
    """Replace the marker (a Marker, or a BadMarker) by a failure record, unless a build replaced the
    marker meanwhile."""
    tid = state.task_id(stage, source, bid, shard)
    store.write_failure(stage, source, bid, shard, {
        "key": marker.key if isinstance(marker, state.Marker) and marker.task == tid else None, "task": tid,
        "time": time.time(),
        "error": f"damaged: {problems[0]}" + (f" (+{len(problems) - 1} more)" if len(problems) > 1 else "")})
    now = store.read_marker(stage, source, bid, shard)
    if now is not None and now == marker:
        store.delete_marker(stage, source, bid, shard)
    else:  # rewritten by a build meanwhile: the new marker stands; the record would only mislead
        store.clear_failure(stage, source, bid, shard)
