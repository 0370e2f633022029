"""`v360-build --verify [--quick]`: check every done task's outputs against what its marker recorded.

Per completion marker file: it parses and validates (state.Marker.from_json) and is its task's own
(stage, building, shard, views); the building's and each output array's zarr.json exist, each
shard object it wrote exists with the recorded size and (not --quick) crc32c and sha256, and (not
--quick) every chunk of its region decodes (zarr's crc32c on stores that have it), each shard checked
against the marker as it is read. A marker file that is torn, invalid or another task's is damage
too (never skipped: "0 damaged" means every marker file was checked). A damaged task is marked
for the next build: its marker is replaced by a failure record "damaged: ..." (only if the marker
is still the one checked, so a build running meanwhile loses nothing), so the next build runs it
again and, through the upstream keys, everything downstream. No lock is taken: it only reads,
apart from those marks. Works on local and fsspec stores.
"""
from __future__ import annotations

import sys
import time
import warnings
from collections import defaultdict

from v360.errors import V360Error

from . import state
from .store import Store, is_checksummed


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
    """{stage: its arrays} of one building, from the arrays' own attrs (no config needed)."""
    out = defaultdict(list)
    try:
        g = store.building_group(source, bid)
    except KeyError:
        return out
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, a in g.arrays():
            out[a.attrs.get("stage") or "?"].append(name)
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


def verify_store(location: str, *, quick: bool = False, stream=None) -> int:
    """Check the store; print per building what is damaged. Returns the number of damaged tasks."""
    stream = stream or sys.stdout
    store = Store(location, create=False)
    files = store.files
    n_checked = n_damaged = 0
    unchecksummed: set[str] = set()
    for source, bid in state.buildings_with_markers(files):
        name = f"{source}/{bid}"
        arrays_of = _stage_arrays(store, source, bid)
        views_of = _shard_views(store, source, bid)
        damaged: list[tuple[str, int, list[str]]] = []
        for stage in files.list_dirs(f"{state.MARKERS}/{source}/{bid}"):
            for fname in files.list_json(state.stage_marker_dir(stage, source, bid)):
                shard = state.shard_of_marker_file(fname)
                if shard is None:
                    continue
                marker = store.read_marker(stage, source, bid, shard)
                if marker is None:
                    continue  # gone since the listing (a build replacing it)
                n_checked += 1
                tid = state.task_id(stage, source, bid, shard)
                if isinstance(marker, state.BadMarker) or state.not_its_task(marker, tid, views_of(shard)):
                    why = marker.why if isinstance(marker, state.BadMarker) else \
                        state.not_its_task(marker, tid, views_of(shard))
                    damaged.append((stage, shard, [why]))
                    _mark_damaged(store, stage, source, bid, shard, marker, [why])
                    continue
                problems = state.output_problems(files, marker, quick=quick)
                arrays = sorted(marker.outputs) or arrays_of.get(stage, [])
                for a in arrays:
                    try:
                        if not is_checksummed(store.array(source, bid, a)):
                            unchecksummed.add(f"{name}/{a}")
                    except V360Error:
                        pass  # its zarr.json is missing: output_problems names it
                if not problems and not quick:
                    problems = _decode_problems(store, source, bid, arrays, marker.views, marker)
                if problems:
                    damaged.append((stage, shard, problems))
                    _mark_damaged(store, stage, source, bid, shard, marker, problems)
        n_damaged += len(damaged)
        if damaged:
            print(f"{name}: {len(damaged)} damaged task(s)", file=stream)
            for stage, shard, problems in damaged:
                print(f"  {stage} shard {shard}: {problems[0]}"
                      + (f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""), file=stream)
        else:
            print(f"{name}: ok", file=stream)
    if not state.buildings_with_markers(files):
        print(f"store {store.location}: no finished task to check", file=stream)
    if unchecksummed:
        shown = ", ".join(sorted(unchecksummed)[:5]) + (" ..." if len(unchecksummed) > 5 else "")
        print(f"note: {len(unchecksummed)} array(s) carry no chunk checksums (written by an older v360; checked by "
              f"size and sha256 where their markers record them): {shown}", file=stream)
    what = "presence and size" if quick else "presence, size, sha256 and decoding"
    print(f"verify: {n_checked} done task(s) checked ({what}): {n_damaged} damaged"
          + ("; the next v360-build redoes them and their downstream" if n_damaged else ""), file=stream)
    stream.flush()
    return n_damaged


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
