"""Two v360 stores compared array for array and marker key for marker key (issue 27: a build by the
code before a refactoring equals one by the code after it).

    python tests/helpers/compare_stores.py STORE_A STORE_B      # exit 0: equal; 1: the differences

Reads the stores with zarr and json only (no v360 code), so the code under comparison does not judge
itself. Compared:
- the files of the store, by relative path (each only in one store is a difference), except the
  run's bookkeeping files below;
- every array: its zarr.json exactly, its values exactly (NaN equal to NaN, dtype included);
- every group's zarr.json exactly (the building attributes: scan names and positions, rig, ...);
- every completion marker and failure record: the same keys at every depth, and equal values, except
  the values of VOLATILE keys (times, host, pid, the random output ids), whose keys must still be there.
Not compared (named in the result): BOOKKEEPING files of the run (owner, lock, the input hash cache
with its absolute paths and mtimes, the object stores' caches).
"""
from __future__ import annotations

import fnmatch
import json
import sys
from pathlib import Path

import numpy as np

# marker keys whose values differ between two runs of the same code (dotted paths; * = any one key)
VOLATILE = ("started", "finished", "seconds", "host", "pid", "output_id", "inputs.*.output_id",
            "facts.render.scene_s", "facts.render.load_s", "facts.render.camera_s", "facts.render.scene_reused",
            "facts.render.cpus")
BOOKKEEPING = ("_v360/owner.json", "_v360/build.lock", "_v360/input-hashes.json", "_v360/marker-cache/*",
               "_v360/building-index/*")
MARKERS = "_v360/markers/"


def _files(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}


def _volatile(path: str) -> bool:
    return any(fnmatch.fnmatchcase(path, pat) for pat in VOLATILE)


def json_differences(a, b, path: str = "") -> list[str]:
    """Where two JSON values differ: a key in one only (at any depth), or a value (except VOLATILE)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{path + '.' if path else ''}{k}: key only in A" for k in sorted(set(a) - set(b))]
        out += [f"{path + '.' if path else ''}{k}: key only in B" for k in sorted(set(b) - set(a))]
        for k in sorted(set(a) & set(b)):
            out += json_differences(a[k], b[k], f"{path}.{k}" if path else str(k))
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b) and not _volatile(path):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in json_differences(x, y, f"{path}[{i}]")]
    if _volatile(path) or (a == b and type(a) is type(b)):
        return []
    return [f"{path}: {json.dumps(a)[:80]} != {json.dumps(b)[:80]}"]


def _array_values(root: Path, rel_dir: str):
    import zarr

    return zarr.open_array(store=str(root / rel_dir), mode="r")[...]


def compare_stores(a: str | Path, b: str | Path) -> dict:
    """{"differences": [...], "arrays": n compared, "markers": n, "groups": n, "not_compared": [...]}."""
    a, b = Path(a), Path(b)
    fa, fb = _files(a), _files(b)
    skip = {f for f in fa | fb if any(fnmatch.fnmatchcase(f, pat) for pat in BOOKKEEPING)}
    diffs = [f"{f}: only in A" for f in sorted(fa - fb - skip)] + [f"{f}: only in B" for f in sorted(fb - fa - skip)]
    n_arrays = n_markers = n_groups = 0
    for f in sorted((fa & fb) - skip):
        if f.startswith(MARKERS):
            n_markers += 1
            ja, jb = (json.loads((r / f).read_text(encoding="utf-8")) for r in (a, b))
            diffs += [f"{f}: {d}" for d in json_differences(ja, jb)]
        elif f == "zarr.json" or f.endswith("/zarr.json"):
            ja, jb = (json.loads((r / f).read_text(encoding="utf-8")) for r in (a, b))
            if ja != jb:
                diffs += [f"{f}: {d}" for d in json_differences(ja, jb) or ["differs"]]
            if ja.get("node_type") == "array":
                n_arrays += 1
                va, vb = (_array_values(r, f.rpartition("/")[0]) for r in (a, b))
                if va.dtype != vb.dtype or va.shape != vb.shape:
                    diffs.append(f"{f}: dtype/shape {va.dtype}{va.shape} != {vb.dtype}{vb.shape}")
                elif not np.array_equal(va, vb, equal_nan=va.dtype.kind in "fc"):
                    bad = np.argwhere(~((va == vb) | ((va != va) & (vb != vb))) if va.dtype.kind in "fc"
                                      else va != vb)
                    diffs.append(f"{f.rpartition('/')[0]}: {len(bad)} value(s) differ, first at {tuple(bad[0])}")
            else:
                n_groups += 1
    return {"differences": diffs, "arrays": n_arrays, "markers": n_markers, "groups": n_groups,
            "not_compared": sorted(skip) + [f"marker values of {', '.join(VOLATILE)}"]}


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    r = compare_stores(*argv)
    for d in r["differences"]:
        print(d)
    print(json.dumps({k: (len(v) if k == "differences" else v) for k, v in r.items()}, indent=1))
    return 1 if r["differences"] else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
