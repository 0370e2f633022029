"""Read a built 360V store: buildings, views, per-panorama samples, splits, and convention helpers.

No Blender, no dask: numpy + zarr only (PyTorch optional, for `TorchDataset`).

    from v360.reader import open_dataset
    ds = open_dataset("out/360v.zarr")            # a path or an fsspec URL
    s = ds.sample(ds.buildings[0], view=0, camera="center")
    s["depth"], s["camera_center"], s["validity"]
    for s in ds.samples(split="train", layout_valid=True): ...

A sample holds the per-view arrays of the output contract (conventions.md): color uint8 (H, W, 3),
depth float32 (H, W) (0 = no surface), normal float32 (H, W, 3), semantic / nyu40 / layout uint8
(H, W), boundary_top / boundary_bottom float32 (W,) (theta from the zenith, radians),
boundary_top_valid / boundary_bottom_valid bool (W,), depth_valid bool (H, W); plus metadata:
building, source, building_id, split, view, scan_name, camera, camera_index, position (scan
position, float64 (3,)), camera_center (float64 (3,)), rig_offsets (float64 (4, 3)), baseline_m,
height, width and validity {layout_usable, valid_top_fraction, valid_bottom_fraction,
layout_kind (validity.LAYOUT_KINDS), depth_valid_fraction}; `bottom_source` with arrays=[...]. All positions are in the building's world frame (metres, z up).
"""
from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from v360.conventions import CAMERAS, direction_to_pixel, theta_to_row  # noqa: F401 - re-exported
from v360.errors import DamagedDataError, ReaderError
from v360.pipeline.state import state
from v360.pipeline.io.shards import read_selection
from v360.pipeline.store.vouched import LastShards, check_vouched
from v360.stages.validity import layout_kind_codes
from v360.sample_geometry import (boundary_rows, depth_to_point_cloud, pixel_to_direction,  # noqa: F401
                                  sample_corners, sample_point_cloud)
from v360.splits import S2D3D_FOLD1_TEST, S2D3D_FOLD1_TRAIN, SPLITS, split_of  # noqa: F401

__all__ = ["open_dataset", "V360Dataset", "split_of", "pixel_to_direction", "direction_to_pixel",
           "depth_to_point_cloud", "sample_point_cloud", "boundary_rows", "theta_to_row", "sample_corners", "TorchDataset",
           "CONTRACT_ARRAYS", "ARRAY_STAGE"]

# The arrays of the output contract (conventions.md), returned by default.
CONTRACT_ARRAYS: tuple[str, ...] = ("color", "depth", "normal", "semantic", "nyu40", "layout", "boundary_top",
                                    "boundary_bottom", "boundary_top_valid", "boundary_bottom_valid", "depth_valid")
_VALIDITY = ("layout_usable", "valid_top_fraction", "valid_bottom_fraction", "layout_kind")


# ARRAY_STAGE (which stage writes each array) is derived from the product registry on first use.
def __getattr__(name: str):
    if name == "ARRAY_STAGE":
        return dict(_array_stage())
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@functools.lru_cache(maxsize=1)
def _array_stage() -> dict[str, str]:
    """{array: the stage writing it}, from the product stage registry (no Blender is started)."""
    from v360.product import default_registry

    return dict(default_registry().array_owner)


# ============================================================================ the dataset


@dataclass(frozen=True)
class BuildingMeta:
    source: str
    building_id: str
    n_views: int
    scan_names: tuple
    scan_xyz: np.ndarray  # float64 (V, 3)
    rig_offsets: np.ndarray  # float64 (4, 3)
    baseline_m: float
    height: int
    width: int
    views_per_shard: int
    cameras: tuple
    label_space: str | None
    attrs: dict

    @property
    def name(self) -> str:
        return f"{self.source}/{self.building_id}"

    @property
    def split(self) -> str:
        return split_of(self.source, self.building_id)


class V360Dataset:
    """A read-only view of a v360 store (see the module docstring)."""

    def __init__(self, location, registry=None):
        """registry: whose declarations each array's zarr.json must match (default: the product's)."""
        import zarr

        from v360.pipeline.store.metadata import root_damage
        from v360.pipeline.store.store import SCHEMA_VERSION, Files, Store

        if isinstance(location, Store):
            self.location = location.location
            self.root = location.root
            self.files = location.files
        else:
            self.location = str(location)
            self.files = Files(self.location)
            if (damage := root_damage(self.files)) is not None:  # the data and markers are still there
                raise DamagedDataError(f"store {self.location}: is damaged: {damage}; run v360-build to repair it")
            try:
                self.root = zarr.open_group(self.location, mode="r", zarr_format=3)
            except Exception as e:  # noqa: BLE001 - zarr raises several types
                raise ReaderError(f"store {self.location}: cannot be opened as a zarr v3 group ({e})") from None
        schema = self.root.attrs.get("v360_schema")
        if schema != SCHEMA_VERSION:
            raise ReaderError(f"store {self.location}: not a v360 store of schema {SCHEMA_VERSION} "
                              f"(v360_schema = {schema!r})")
        self._registry = registry
        self._read_buildings()  # _meta, and _damaged: building -> why it is not listed (metadata, a link)
        self._chains: dict = {}  # task id -> state.ChainState (the markers alone judge "current")
        self._problems: dict = {}  # task id -> what is wrong with the outputs its marker vouches for
        self._owner_has_markers: dict = {}  # (building, stage) -> whether it has any marker there
        self._array_cache, self._bad_arrays = {}, {}  # building -> {name: zarr.Array}, {name: why it is damaged}
        self._last = LastShards(self.files)  # the last shard object read of each array, checked against its marker
        self.skipped: dict[str, list] = {"unfinished": [], "stale": [], "damaged": []}  # by the last index()

    # ---- what is in the store
    @property
    def buildings(self) -> list[str]:
        """Building names "<source>/<building_id>", sorted."""
        return list(self._meta)

    @property
    def views(self) -> dict[str, int]:
        """Number of views (scan positions) per building."""
        return {k: m.n_views for k, m in self._meta.items()}

    @property
    def cameras(self) -> tuple[str, ...]:
        return CAMERAS

    def building(self, building) -> BuildingMeta:
        return self._meta[self._name(building)]

    def __len__(self) -> int:
        """Panoramas in the store (views x cameras), built or not."""
        return sum(m.n_views * len(m.cameras) for m in self._meta.values())

    def __repr__(self) -> str:
        return (f"<V360Dataset {self.location}: {len(self._meta)} buildings, "
                f"{sum(self.views.values())} views x {len(self.cameras)} cameras>")

    # ---- one sample
    def sample(self, building, view: int, camera=0, arrays=None, done_only: bool = True) -> dict:
        """Arrays and metadata of one panorama. camera: index or name. arrays: names to read
        (default: the contract arrays of the store; "all": every per-view array). done_only
        (default): serve only a current view, else ReaderError (a stage has not finished it, or is
        stale: it consumed upstream outputs recomputed since) or DamagedDataError (data its marker
        vouches for is missing, is not the object its marker records, or fails its checksum; a marker
        that does not validate or is another task's); the markers are checked again after the read
        (a view rewritten meanwhile is read again). done_only=False reads whatever is stored."""
        meta, view = self.building(building), int(view)
        if not 0 <= view < meta.n_views:
            raise ReaderError(f"{meta.name}: view {view} out of range (0..{meta.n_views - 1})")
        c, arrs = self._camera_index(meta, camera), self._handles(meta)
        names = self._array_names(arrs, arrays, meta)
        if (bad := self._bad_array(meta, names)) is not None:  # never served, done_only or not: values misread
            raise DamagedDataError(f"store {self.location}: {meta.name} view {view}: {bad[1]}; v360-build repairs it")
        for _attempt in range(3):
            if done_only:
                tids = self._view_tasks(meta, names, view)
                verdict = self._view_verdict(meta, view, tids)
                if verdict is not None:
                    kind, why = verdict
                    if kind == "damaged":  # (stale and unfinished: a ReaderError naming the stage)
                        raise DamagedDataError(f"store {self.location}: {meta.name} view {view}: {why}; run "
                                               "v360-build --verify, then v360-build to repair it")
                    if kind == "stale":
                        raise ReaderError(f"{meta.name}: view {view} is stale: {why}; its arrays would mix old and "
                                          "new results. Run v360-build, or pass done_only=False to read them anyway")
                    unfinished = [a for a in names if self._chain(tids[a]).state == state.MISSING]
                    stages = sorted({state.parse_task_id(tids[a])[0] for a in unfinished})
                    raise ReaderError(f"{meta.name}: view {view} is not finished for {', '.join(unfinished)} (stage "
                                      f"{', '.join(stages)} has no completion marker for it); its values would be "
                                      "fill values. Finish the build, or pass done_only=False to read them anyway")
                judged = self._signatures(meta, tids)
            try:
                out = {name: self._read(meta, arrs, name, view, c) for name in names}
            except DamagedDataError:  # judged from markers read earlier (a long-lived reader, a rewrite
                # in between): damage is reported only as the markers in the store now judge it
                if not done_only or (_attempt and self._signatures(meta, tids, now=True) == judged):
                    raise
                self._forget(meta)
                continue
            if not done_only or self._signatures(meta, tids, now=True) == judged:
                break
            self._forget(meta)  # a task rewrote part of this view while it was read: judge and read again
        else:
            raise ReaderError(f"{meta.name}: view {view} kept changing while it was read (a build is rewriting it)")
        out.update(self._metadata(meta, arrs, view, c, out))
        return out

    def _read(self, meta: BuildingMeta, arrs: dict, name: str, view: int, c) -> np.ndarray:
        """One array of one view (camera c, or a slice): its whole shard object is read, checked against its
        writer's marker where judged (a shard swapped in is damage), then decoded; any failure: damage, named."""
        if name not in arrs:
            raise DamagedDataError(f"store {self.location}: array {name} of building {meta.name}, view {view}: its "
                                   f"zarr.json is missing (damaged); run v360-build --verify, then v360-build")
        from v360.pipeline.store.store import damaged_read, shard_key
        a = arrs[name]
        rel = f"{meta.name}/{name}/{shard_key(a, view)}"
        try:
            vouched = self._vouching_marker(meta, name, view, arrs)
            checked = self._last.checked(meta.name, name, rel, a, vouched)
            if checked is not None:  # the store's own shard format: only the inner chunks of this view and camera
                fmt, data = checked
                return read_selection(fmt, data, view % fmt.shard_shape[0], c)
            if vouched is not None:  # another codec chain (an older store): zarr decodes, after the bytes are checked
                check_vouched(self.files.read_bytes(rel), rel, name, vouched, None)
            return np.asarray(a[view, c])
        except Exception as e:  # noqa: BLE001 - digest, checksum, zstd or shard index: name the file
            raise damaged_read(self.location, meta.source, meta.building_id, name, range(view, view + 1), rel,
                               e) from None

    def _vouching_marker(self, meta: BuildingMeta, name: str, view: int, arrs: dict):
        """The marker of the task that wrote `name` for `view` if judged current (reads are checked against it)."""
        tid = state.task_id(self._owner(meta, name, arrs), meta.source, meta.building_id,
                            state.shard_of_view(view, meta.views_per_shard))
        ch = self._chains.get(tid)
        return ch.markers.get(tid) if ch is not None and ch.state == state.DONE else None

    def samples(self, *, source: str | None = None, split: str | None = None, layout_valid: bool = False,
                buildings=None, cameras=None, arrays=None, done_only: bool = True,
                layout_kinds=None) -> Iterator[dict]:
        """Iterate samples in store order (building, view, camera), optionally filtered:
        source ("matterport3d", ...), split ("train", "val", "test", "demo"), layout_valid (only
        panoramas with layout_usable: Manhattan layout training), layout_kinds (views of these
        layout_kind codes or names, validity.LAYOUT_KIND_NAMES: e.g. ("flat", "sloped") for
        per-column boundary cues), buildings (names), cameras (names or indices), done_only
        (default: only current views, see `sample`). Views left out as unfinished, stale or damaged
        are counted in `self.skipped` {"unfinished" | "stale" | "damaged": [(building, view, why)]};
        a warning names the stale and damaged ones."""
        for name, view, c in self.index(source=source, split=split, layout_valid=layout_valid, buildings=buildings,
                                        cameras=cameras, arrays=arrays, done_only=done_only,
                                        layout_kinds=layout_kinds):
            try:  # judged again (cached) and checked after the read: a view a build rewrites now is left out
                s = self.sample(name, view, c, arrays=arrays, done_only=done_only)
            except DamagedDataError:
                raise  # never silent: a chunk that fails its checksum stops the iteration, named
            except ReaderError as e:
                self.skipped["stale" if "stale" in str(e) else "unfinished"].append((name, view, str(e)))
                continue
            yield s

    __iter__ = samples

    def index(self, *, source=None, split=None, layout_valid=False, buildings=None, cameras=None, arrays=None,
              done_only=True, layout_kinds=None) -> list[tuple[str, int, int]]:
        """(building, view, camera index) of every sample the filters select."""
        if split is not None and split not in SPLITS:
            raise ReaderError(f"unknown split {split!r} (splits: {', '.join(SPLITS)})")
        try:
            kinds = None if layout_kinds is None else layout_kind_codes(layout_kinds)
        except ValueError as e:
            raise ReaderError(str(e)) from None
        wanted = None if buildings is None else {self._name(b) for b in buildings}
        self.skipped = {"unfinished": [], "stale": [], "damaged": []}
        if done_only and wanted is None:
            self.skipped["damaged"] += [(b, None, why) for b, why in self._damaged.items()]
        out = []
        for name, meta in self._meta.items():
            if source is not None and meta.source != source:
                continue
            if split is not None and meta.split != split:
                continue
            if wanted is not None and name not in wanted:
                continue
            cams = [self._camera_index(meta, c) for c in (cameras if cameras is not None else range(len(meta.cameras)))]
            arrs = self._handles(meta)
            need = set(self._array_names(arrs, arrays, meta))
            need |= {n for n, on in (("layout_usable", layout_valid), ("layout_kind", kinds is not None)) if on}
            done = np.ones(meta.n_views, bool)
            if (bad := self._bad_array(meta, sorted(need))) is not None:
                done[:] = False
                self.skipped["damaged"] += [(name, v, bad[1]) for v in range(meta.n_views)]
            elif done_only:
                for v in range(meta.n_views):
                    verdict = self._view_verdict(meta, v, self._view_tasks(meta, need, v))
                    if verdict is not None:
                        done[v] = False
                        self.skipped[verdict[0]].append((name, v, verdict[1]))
            if (layout_valid and "layout_usable" not in arrs) or (kinds is not None and "layout_kind" not in arrs) \
                    or ((layout_valid or kinds is not None) and not done.any()):
                continue
            usable = self._view_values(meta, arrs, "layout_usable", done).astype(bool) if layout_valid else None
            kind = self._view_values(meta, arrs, "layout_kind", done) if kinds is not None else None
            for v in range(meta.n_views):
                if not done[v]:
                    continue
                for c in cams:
                    if not ((usable is not None and not usable[v, c]) or (kind is not None and kind[v, c] not in kinds)):
                        out.append((name, v, c))
        if self.skipped["stale"] or self.skipped["damaged"]:
            bad = self.skipped["stale"] + self.skipped["damaged"]
            warnings.warn(f"store {self.location}: {len(self.skipped['stale'])} stale and {len(self.skipped['damaged'])} "
                          f"damaged view(s) left out ({'; '.join(f'{b} view {v}: {why}' for b, v, why in bad[:3])}"
                          f"{' ...' if len(bad) > 3 else ''})", stacklevel=3)
        return out

    def _view_values(self, meta: BuildingMeta, arrs: dict, name: str, done: np.ndarray) -> np.ndarray:
        """A per-view array (V, C) of a building, the current views read (each checked against its
        marker), zeros for the others."""
        return np.stack([np.asarray(self._read(meta, arrs, name, v, slice(None))) if done[v]
                         else np.zeros(arrs[name].shape[1:], arrs[name].dtype) for v in range(meta.n_views)])

    def torch_dataset(self, **filters) -> "TorchDataset":
        """A torch.utils.data.Dataset over the selected samples (needs PyTorch)."""
        return TorchDataset(self, **filters)

    # ---- internals
    def _name(self, building) -> str:
        name = "/".join(building) if isinstance(building, (tuple, list)) else str(building)
        if name in self._damaged:
            raise DamagedDataError(f"store {self.location}: building {name} is damaged: {self._damaged[name]}; run "
                                   "v360-build --verify, then v360-build to repair it")
        if name not in self._meta:
            raise ReaderError(f"store {self.location}: no building {name!r}")
        return name

    def _read_buildings(self) -> None:
        """Every building group's BuildingMeta, or why it is damaged (metadata.building_groups)."""
        from v360.pipeline.store.metadata import building_groups

        self._meta, self._damaged, missing = building_groups(self.files, self.root, BuildingMeta)
        if missing or self._damaged:
            warnings.warn(f"store {self.location}: building(s) not listed: " + "; ".join(
                [f"{', '.join(missing)} have completion markers but no zarr.json (their metadata is missing; "
                 "damaged)"] * bool(missing) + [f"{b}: {why}" for b, why in self._damaged.items()])
                + ". Run v360-build --verify, then v360-build to repair them", stacklevel=3)
        self._damaged.update(dict.fromkeys(missing, "the building's zarr.json is missing"))
        self.damaged_buildings: list[str] = sorted(self._damaged)

    def _handles(self, meta: BuildingMeta) -> dict:
        """The building's arrays {name: zarr.Array} whose zarr.json is as declared (the registry's, by default
        the product's as shipped), opened once; the others are in _bad_arrays, with why (metadata.array_handles)."""
        if meta.name not in self._array_cache:
            from v360.pipeline.store.metadata import array_handles, registry_declarations, shipped_declarations

            declared = shipped_declarations() if self._registry is None else registry_declarations(self._registry)
            self._array_cache[meta.name], self._bad_arrays[meta.name] = array_handles(
                self.root, self.files, f"{meta.source}/{meta.building_id}", declared, meta.n_views,
                {"H": meta.height, "W": meta.width}, meta.views_per_shard)
        return self._array_cache[meta.name]

    def _bad_array(self, meta: BuildingMeta, names) -> tuple[str, str] | None:
        """(array, why) of the first of `names` whose zarr.json is damaged, None if none is."""
        bad = self._bad_arrays[meta.name] if self._handles(meta) is not None else {}
        return next(((n, bad[n]) for n in names if n in bad), None)

    def _array_names(self, present: dict, arrays, meta: BuildingMeta | None = None) -> list[str]:
        """The arrays to read. An array whose zarr.json is missing while the stage writing it has
        completion markers is kept (reading it is then damage, named), never silently dropped."""
        asked = CONTRACT_ARRAYS if arrays in (None, "all") else [arrays] if isinstance(arrays, str) else arrays
        bad = self._bad_arrays.get(meta.name, {}) if meta is not None else {}
        recorded = {n for n in asked if n not in present and meta is not None
                    and (n in bad or self._stage_has_markers(meta, _array_stage().get(n)))}
        if arrays is None:
            return [n for n in CONTRACT_ARRAYS if n in present or n in recorded]
        if arrays == "all":
            return sorted(set(present) | recorded | set(bad))
        names = [arrays] if isinstance(arrays, str) else list(arrays)
        missing = [n for n in names if n not in present and n not in recorded]
        if missing:
            raise ReaderError(f"store {self.location}: no array {missing[0]!r} (arrays: {', '.join(sorted(present))})")
        return names

    @staticmethod
    def _camera_index(meta: BuildingMeta, camera) -> int:
        if isinstance(camera, (int, np.integer)):
            if not 0 <= int(camera) < len(meta.cameras):
                raise ReaderError(f"camera {camera} out of range (0..{len(meta.cameras) - 1})")
            return int(camera)
        if camera not in meta.cameras:
            raise ReaderError(f"unknown camera {camera!r} (cameras: {', '.join(meta.cameras)})")
        return list(meta.cameras).index(camera)

    def _owner(self, meta: BuildingMeta, a: str, handles: dict | None = None) -> str:
        handles = self._handles(meta) if handles is None else handles
        owner = (handles[a].attrs.get("stage") if a in handles else None) or _array_stage().get(a)
        if owner is None:
            raise ReaderError(f"store {self.location}: array {a!r} of {meta.name} names no stage that "
                              "writes it, so its finished views are unknown (pass done_only=False)")
        return owner

    def _stage_has_markers(self, meta: BuildingMeta, stage: str | None) -> bool:
        key = (meta.name, stage)
        if stage is not None and key not in self._owner_has_markers:
            self._owner_has_markers[key] = bool(state.shards_with_marker(self.files, stage, meta.source,
                                                                         meta.building_id))
        return stage is not None and self._owner_has_markers[key]

    def _view_tasks(self, meta: BuildingMeta, arrays, view: int) -> dict[str, str]:
        """{array: id of the task that wrote it for `view`}."""
        h, k = self._handles(meta), state.shard_of_view(view, meta.views_per_shard)
        return {a: state.task_id(self._owner(meta, a, h), meta.source, meta.building_id, k) for a in arrays}

    def _chain(self, tid: str) -> "state.ChainState":
        return state.chain_state(self.files, tid, self._chains)

    def _view_verdict(self, meta: BuildingMeta, view: int, tids: dict) -> tuple[str, str] | None:
        """None when the tasks behind these arrays are current, their own and undamaged: state.view_verdict
        (a marker read through a link is damage too)."""
        k = state.shard_of_view(view, meta.views_per_shard)
        views = range(k * meta.views_per_shard, min((k + 1) * meta.views_per_shard, meta.n_views))
        try:
            return state.view_verdict(self.files, tids.values(), self._chains, self._problems, views)
        except DamagedDataError as e:
            return "damaged", str(e)

    def _signatures(self, meta: BuildingMeta, tids: dict, now: bool = False) -> list:
        """Signatures of the markers behind a view, as judged or `now`. A rewrite deletes its marker first and
        renames a new one in last: equal signatures around a read mean no rewrite (fsspec: None, judged once)."""
        chains = [self._chain(tid) for tid in sorted(set(tids.values()))]
        return [self.files.signature(state.marker_rel(*state.parse_task_id(t))) if now else ch.signatures.get(t)
                for ch in chains for t in sorted(ch.markers)]

    def _forget(self, meta: BuildingMeta) -> None:
        """Drop the cached judgement and small arrays of a building's tasks (they changed while being read)."""
        mine = (meta.source, meta.building_id)
        self._chains = {t: v for t, v in self._chains.items() if state.parse_task_id(t)[1:3] != mine}
        self._problems = {t: v for t, v in self._problems.items() if state.parse_task_id(t)[1:3] != mine}
        self._last.forget(meta.name)

    def _metadata(self, meta: BuildingMeta, present: dict, view: int, c: int, read: dict) -> dict:
        position = meta.scan_xyz[view].copy() if view < len(meta.scan_xyz) else np.full(3, np.nan)
        validity = {}
        for name in _VALIDITY:
            if name in present:
                val = np.asarray(read[name] if name in read else self._read(meta, present, name, view, c)).item()
                validity[name] = (bool(val) if name == "layout_usable" else int(val) if name == "layout_kind"
                                  else float(val))
        if "depth_valid" in present:
            dv = read["depth_valid"] if "depth_valid" in read else self._read(meta, present, "depth_valid", view, c)
            validity["depth_valid_fraction"] = float(np.mean(np.asarray(dv)))
        return {
            "building": meta.name, "source": meta.source, "building_id": meta.building_id, "split": meta.split,
            "view": view, "scan_name": str(meta.scan_names[view]) if view < len(meta.scan_names) else str(view),
            "camera": meta.cameras[c], "camera_index": c, "position": position,
            "camera_center": position + meta.rig_offsets[c], "rig_offsets": meta.rig_offsets.copy(),
            "baseline_m": meta.baseline_m, "height": meta.height, "width": meta.width, "validity": validity,
        }


def open_dataset(store, registry=None) -> V360Dataset:
    """Open a v360 store (a path, an fsspec URL, or a v360.pipeline.store.store.Store) for reading (registry: see V360Dataset)."""
    return V360Dataset(store, registry)


# ============================================================================ PyTorch adapter

try:  # PyTorch is optional: the adapter exists only where it is installed
    from torch.utils.data import Dataset as _TorchBase  # type: ignore

    _HAVE_TORCH = True
except Exception:  # noqa: BLE001 - ImportError, or a broken torch install
    _TorchBase = object
    _HAVE_TORCH = False


class TorchDataset(_TorchBase):  # type: ignore[misc, valid-type]
    """torch.utils.data.Dataset over a V360Dataset's selected samples (filters as V360Dataset.samples).

    Items are dicts: arrays as torch tensors (colour stays uint8 HWC, as stored), metadata as given
    by `sample` (numpy vectors as float64 tensors; strings and numbers as they are).
    """

    def __init__(self, dataset: V360Dataset, **filters):
        if not _HAVE_TORCH:
            raise ImportError("TorchDataset needs PyTorch (pip install torch); the rest of v360.reader does not")
        self.dataset = dataset
        self.arrays = filters.get("arrays")
        self.done_only = filters.get("done_only", True)
        self.items = dataset.index(**filters)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        import torch

        b, v, c = self.items[i]
        s = self.dataset.sample(b, v, c, arrays=self.arrays, done_only=self.done_only)  # judged again, cached
        return {k: torch.from_numpy(np.ascontiguousarray(x)) if isinstance(x, np.ndarray) else x
                for k, x in s.items()}
