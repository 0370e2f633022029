"""`v360-export` command line: select samples through v360.reader, write them in one format.

Exit status: 0 when every selected unit was exported (units the format excludes by rule, e.g.
HorizonNet's non-Manhattan or not layout_usable views, are listed but are not failures); 1 when
some unit failed or some view of the selected buildings is not finished, stale or damaged in the
store (the current ones are still exported);
2 when nothing could be exported (bad arguments, unreadable store, refused folder, wrong height,
empty selection).
"""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from v360.export import files as F
from v360.fileio import local_path
from v360.export.formats import FORMATS, INDEX, Format
from v360.layout.corners import CornerError

HEIGHT_HINT = "rebuild the store with --set render.height={h} (width {w})"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="v360-export", description="Export a built v360 store to the file layout of "
                                "3D60, Pano3D or HorizonNet (see docs/conventions.md, 'Export').")
    p.add_argument("--store", required=True, help="the v360 store (path or URL), as built by v360-build")
    p.add_argument("--format", required=True, choices=sorted(FORMATS), help="target layout")
    p.add_argument("--out", required=True, help="export folder: created, or an empty or earlier v360-export folder")
    p.add_argument("--split", help="only buildings of this split (train, val, test, demo, unknown)")
    p.add_argument("--buildings", nargs="+", metavar="SOURCE/ID", help="only these buildings")
    p.add_argument("--layout-valid", action="store_true", help="only panoramas with layout_usable "
                   "(always on for horizonnet)")
    p.add_argument("--absolute-paths", action="store_true", help="3d60: absolute paths in the split files "
                   "(default: relative to the export folder)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _on_sigterm(signum, frame):  # noqa: ARG001 - signal handler signature
    raise KeyboardInterrupt("SIGTERM")  # unwinds like Ctrl-C: the export folder's journal is closed, temps removed


def main(argv: list[str] | None = None) -> int:
    import signal
    import threading

    args = _parser().parse_args(argv)
    previous = None
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        summary = export(args.store, args.format, args.out, split=args.split, buildings=args.buildings,
                         layout_valid=args.layout_valid, progress=not args.no_progress,
                         absolute_paths=args.absolute_paths)
    except F.ExportError as e:
        print(f"v360-export: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        term = e.args == ("SIGTERM",)
        print(f"v360-export: {'terminated (SIGTERM)' if term else 'interrupted'}; the files written so far are kept, "
              "run the same command again to finish the export", file=sys.stderr)
        return 143 if term else 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    for unit, reason in summary["excluded"]:
        print(f"v360-export: excluded {unit}: {reason}", file=sys.stderr)
    for unit, reason in summary["failed"]:
        print(f"v360-export: FAILED {unit}: {reason}", file=sys.stderr)
    if summary["unfinished"]:
        print(f"v360-export: NOT EXPORTED: {len(summary['unfinished'])} views are not finished in the store "
              f"(run v360-build to finish them): {', '.join(summary['unfinished'][:10])}"
              + (" ..." if len(summary["unfinished"]) > 10 else ""), file=sys.stderr)
    for kind, hint in (("stale", "their stages consumed results recomputed since; run v360-build to update them"),
                       ("damaged", "run v360-build --verify, then v360-build to repair them")):
        views = summary[kind]
        if views:
            print(f"v360-export: NOT EXPORTED: {len(views)} views are {kind} ({hint}): {'; '.join(views[:5])}"
                  + (" ..." if len(views) > 5 else ""), file=sys.stderr)
    c = summary["counts"]
    print(f"v360-export: {summary['exported']} of {summary['selected']} {summary['unit']}s exported as {args.format} "
          f"to {args.out} ({c['written']} files written, {c['skipped']} unchanged); "
          f"{len(summary['excluded'])} excluded, {len(summary['failed'])} failed, "
          f"{len(summary['unfinished'])} not finished in the store, {len(summary['stale'])} stale, "
          f"{len(summary['damaged'])} damaged")
    return 1 if summary["failed"] or summary["unfinished"] or summary["stale"] or summary["damaged"] else 0


def _units(ds, fmt: Format, split, buildings, layout_valid) -> tuple[list, list]:
    """Selected units and (unit, reason) of views left out because a camera is missing."""
    from v360.reader import ReaderError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # left-out views are reported by _left_out
            idx = ds.index(split=split, buildings=buildings, layout_valid=layout_valid or fmt.layout_only,
                           cameras=fmt.cameras, arrays=list(fmt.arrays))
    except ReaderError as e:
        raise F.ExportError(str(e)) from None
    if not fmt.per_view:
        return [(b, v, ds.building(b).cameras[c]) for b, v, c in idx], []
    got: dict = {}
    for b, v, c in idx:
        got.setdefault((b, v), set()).add(ds.building(b).cameras[c])
    units, left = [], []
    for key, cams in got.items():
        missing = [c for c in fmt.cameras if c not in cams]
        if missing:
            left.append((f"{key[0]} view {key[1]}", f"camera(s) {', '.join(missing)} not selected "
                                                       "(not layout_usable or not built)"))
        else:
            units.append(key)
    return units, left


def _left_out(ds, fmt: Format, split, buildings) -> dict[str, list[str]]:
    """Views of the selected buildings that cannot be exported, by why: "unfinished" (a stage has not
    run), "stale" (a stage consumed upstream results recomputed since) and "damaged" (data its
    marker vouches for is missing or changed); the reader judges them (state.py)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # reported by the caller
        ds.index(split=split, buildings=buildings, cameras=fmt.cameras, arrays=list(fmt.arrays))
    out = {}
    for kind in ("unfinished", "stale", "damaged"):
        seen = dict.fromkeys(f"{b}" + (f" view {v}" if v is not None else "") + (f" ({why})" if kind != "unfinished" else "")
                             for b, v, why in ds.skipped[kind])
        out[kind] = list(seen)
    return out


def _refuse_inside_store(location: str, out: Path) -> None:
    """--out must not be inside the store or its report folder (v360-build owns those)."""
    from v360.pipeline.ownership import default_report_dir

    local = local_path(location)
    if local is None:
        return
    store = local.resolve()
    for what, folder in (("store", store), ("report folder", Path(default_report_dir(str(store))).resolve())):
        if out == folder or folder in out.parents:
            raise F.ExportError(f"--out {out}: is inside the {what} {folder}, which v360-build owns; "
                                "choose a folder outside it")


def export(store, fmt_name: str, out, *, split=None, buildings=None, layout_valid=False, progress=True,
           absolute_paths=False) -> dict:
    """Export the selected samples of `store` as `fmt_name` into `out`. Returns a summary dict:
    selected, exported, unit, counts {written, skipped}, excluded [(unit, reason)], failed [(unit, reason)]."""
    from v360.reader import ReaderError, open_dataset

    fmt = FORMATS[fmt_name]
    full = str(Path(out).resolve())
    if absolute_paths:
        if fmt_name != "3d60":
            raise F.ExportError("--absolute-paths applies to --format 3d60 only")
        fmt = fmt.with_absolute_paths(full)
    for word in fmt.forbidden_in_out:
        if word in full:
            raise F.ExportError(f"{full}: the {fmt.name} loader replaces {word!r} in whole paths, and this "
                                f"folder's path contains it; choose another --out")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # damaged buildings are reported with the left-out views
            ds = open_dataset(store)
    except ReaderError as e:
        raise F.ExportError(str(e)) from None
    _refuse_inside_store(ds.location, Path(full))
    units, excluded = _units(ds, fmt, split, buildings, layout_valid)
    left_out = _left_out(ds, fmt, split, buildings)
    unfinished = left_out["unfinished"]
    for name in sorted({u[0] for u in units}):
        meta = ds.building(name)
        if meta.height != fmt.height or meta.width != 2 * fmt.height:
            raise F.ExportError(f"store {ds.location}: building {name} was built at {meta.width}x{meta.height}; "
                                f"{fmt.name} needs {2 * fmt.height}x{fmt.height}: "
                                + HEIGHT_HINT.format(h=fmt.height, w=2 * fmt.height))
    if not units:
        raise F.ExportError(f"store {ds.location}: nothing to export as {fmt.name} with these filters"
                            + (f" ({len(excluded)} views incomplete)" if excluded else "")
                            + (f" ({len(unfinished)} views not finished in the store)" if unfinished else "")
                            + (f" ({len(left_out['stale'])} views stale)" if left_out["stale"] else "")
                            + (f" ({len(left_out['damaged'])} views damaged)" if left_out["damaged"] else ""))
    folder = F.ExportFolder(out, fmt.name, ds.location)
    records, failed = [], []
    seen: dict[str, str] = {}  # file -> the unit that wrote it in this run
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(units), desc=f"v360-export {fmt.name}", unit="view" if fmt.per_view else "pano",
                   file=sys.stderr, disable=None)
    try:
        for unit in units:
            label = " ".join(str(p) for p in unit)
            try:
                cams = fmt.cameras if fmt.per_view else (unit[2],)
                samples = {c: ds.sample(unit[0], unit[1], c, arrays=list(fmt.arrays)) for c in cams}
                written, rec = fmt.unit_files(ds, unit, samples)
                clash = [rel for rel, _ in written if seen.get(rel, label) != label]
                if clash:  # two units would share a file name (e.g. one panorama uuid in two buildings)
                    raise F.ExportError(f"{folder.root / clash[0]}: also the name of {seen[clash[0]]}; not overwriting it")
                for rel, data in written:
                    seen[rel] = label
                    folder.write(rel, data)
                meta = ds.building(unit[0])
                rec.update({"source": meta.source, "building_id": meta.building_id, "view": int(unit[1]),
                            "scan_name": samples[cams[0]]["scan_name"], "cameras": list(cams)})
                records.append(rec)
            except CornerError as e:
                excluded.append((label, f"no Manhattan wall corners: {e}"))
            except (F.ExportError, ReaderError, OSError, ValueError) as e:
                failed.append((label, f"{type(e).__name__}: {e}"))
            if bar is not None:
                bar.update(1)
        if records:
            for rel, data in fmt.finish_files(records):
                folder.write(rel, data)
            index = "".join(json.dumps(r, sort_keys=True) + "\n" for r in records)
            folder.write(INDEX, F.text(index))
        folder.finish()  # the marker lists every file of the export; the journal is folded into it
    finally:
        if bar is not None:
            bar.close()
        folder.close()  # after an error: the journal keeps what was written, interrupted temps removed
    return {"selected": len(units), "exported": len(records), "unit": "view" if fmt.per_view else "panorama",
            "counts": dict(folder.counts), "excluded": excluded, "failed": failed, "unfinished": unfinished,
            "stale": left_out["stale"], "damaged": left_out["damaged"]}


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
