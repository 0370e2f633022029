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
depth_valid_fraction}. All positions are in the building's world frame (metres, z up).
"""
from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from v360 import conventions
from v360.conventions import CAMERAS, depth_to_points, direction_to_pixel, theta_to_row
from v360.errors import DamagedDataError, ReaderError
from v360.pipeline import state
from v360.pipeline.shards import ShardFormat, read_selection
from v360.splits import S2D3D_FOLD1_TEST, S2D3D_FOLD1_TRAIN, SPLITS, split_of  # noqa: F401

__all__ = ["open_dataset", "V360Dataset", "split_of", "pixel_to_direction", "direction_to_pixel",
           "depth_to_point_cloud", "sample_point_cloud", "boundary_rows", "theta_to_row", "sample_corners", "TorchDataset",
           "CONTRACT_ARRAYS", "ARRAY_STAGE"]

# The arrays of the output contract (conventions.md), returned by default.
CONTRACT_ARRAYS: tuple[str, ...] = ("color", "depth", "normal", "semantic", "nyu40", "layout", "boundary_top",
                                    "boundary_bottom", "boundary_top_valid", "boundary_bottom_valid", "depth_valid")
_VALIDITY = ("layout_usable", "valid_top_fraction", "valid_bottom_fraction")
_SMALL = 4096  # elements per camera up to which a view's array is read for all its cameras at once


# ARRAY_STAGE (which stage writes each array) is derived from the product registry on first use.
def __getattr__(name: str):
    if name == "ARRAY_STAGE":
        return dict(_array_stage())
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@functools.lru_cache(maxsize=1)
def _array_stage() -> dict[str, str]:
    """{array: the stage writing it}, from the product stage registry (no Blender is started)."""
    from v360.pipeline.registry import default_registry

    return dict(default_registry().array_owner)


# ============================================================================ convention helpers


@functools.lru_cache(maxsize=8)
def _directions(height: int, width: int) -> np.ndarray:
    d = conventions.pixel_directions(height, width)
    d.setflags(write=False)
    return d


def pixel_to_direction(u, v, height: int, width: int | None = None) -> np.ndarray:
    """Unit world-frame ray direction(s) float64 (..., 3) of integer pixel column(s) u and row(s) v
    (pixel centres), per conventions.pixel_directions. Inverse: `direction_to_pixel`."""
    width = 2 * height if width is None else width
    return _directions(int(height), int(width))[np.asarray(v, np.intp), np.asarray(u, np.intp)]


def depth_to_point_cloud(depth: np.ndarray, camera_center, valid: np.ndarray | None = None,
                         color: np.ndarray | None = None):
    """Points float64 (N, 3) in the building frame of the pixels with valid depth (default depth > 0),
    row-major; with `color` also their colours uint8 (N, 3)."""
    pts = depth_to_points(np.asarray(depth), np.asarray(camera_center, np.float64))
    mask = (np.asarray(depth) > 0) & (True if valid is None else np.asarray(valid, bool))
    return pts[mask] if color is None else (pts[mask], np.asarray(color)[mask])


def sample_point_cloud(sample: dict, with_color: bool = False):
    """The point cloud of one sample (depth_valid pixels, or depth > 0 without the mask)."""
    return depth_to_point_cloud(sample["depth"], sample["camera_center"], sample.get("depth_valid"),
                                sample.get("color") if with_color else None)


def boundary_rows(theta: np.ndarray, height: int, valid: np.ndarray | None = None) -> np.ndarray:
    """Boundary theta (W,) -> continuous row coordinate float64 (W,) (0 = top edge of row 0), NaN where
    invalid; see conventions.theta_to_row."""
    y = theta_to_row(theta, height)
    return y if valid is None else np.where(np.asarray(valid, bool), y, np.nan)


def sample_corners(sample: dict):
    """Wall corners of one sample (v360.layout.corners.wall_corners on its boundaries, validity and
    normals; with `column_status` in the sample, soffit / beam / opening columns place no wall): a WallCorners with x (continuous column), theta_top, theta_bottom, occlusion, all (N,).
    Raises v360.layout.corners.CornerError for views whose walls are not Manhattan."""
    from v360.layout.corners import layout_top_valid, wall_corners

    need = ("normal", "boundary_top", "boundary_bottom", "boundary_top_valid", "boundary_bottom_valid")
    missing = [k for k in need if k not in sample]
    if missing:
        raise ReaderError(f"sample_corners needs the arrays {', '.join(need)}; the sample lacks {', '.join(missing)}")
    return wall_corners(sample["boundary_top"], sample["boundary_bottom"], sample["normal"],
                        layout_top_valid(sample["boundary_top_valid"], sample.get("column_status")),
                        sample["boundary_bottom_valid"])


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

    def __init__(self, location):
        import zarr

        from v360.pipeline.store import SCHEMA_VERSION, Store, Files

        if isinstance(location, Store):
            self.location = location.location
            self.root = location.root
            self.files = location.files
        else:
            self.location = str(location)
            try:
                self.root = zarr.open_group(self.location, mode="r", zarr_format=3)
            except Exception as e:  # noqa: BLE001 - zarr raises several types
                raise ReaderError(f"store {self.location}: cannot be opened as a zarr v3 group ({e})") from None
            self.files = Files(self.location)
        schema = self.root.attrs.get("v360_schema")
        if schema != SCHEMA_VERSION:
            raise ReaderError(f"store {self.location}: not a v360 store of schema {SCHEMA_VERSION} "
                              f"(v360_schema = {schema!r})")
        self._meta: dict[str, BuildingMeta] = {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for source, g in sorted(self.root.groups()):
                for bid, bg in sorted(g.groups()):
                    self._meta[f"{source}/{bid}"] = self._read_meta(source, bid, bg)
        # Buildings with completion markers but no group metadata: damage, named (a build repairs it).
        self.damaged_buildings: list[str] = [
            f"{s}/{b}" for s, b in state.buildings_with_markers(self.files) if f"{s}/{b}" not in self._meta]
        if self.damaged_buildings:
            warnings.warn(f"store {self.location}: building(s) {', '.join(self.damaged_buildings)} have completion "
                          "markers but no zarr.json (their metadata is missing; damaged): not listed. Run "
                          "v360-build --verify, then v360-build to repair them", stacklevel=2)
        self._chains: dict = {}  # task id -> state.ChainState (the markers alone judge "current")
        self._problems: dict = {}  # task id -> what is wrong with the outputs its marker vouches for
        self._owner_has_markers: dict = {}  # (building, stage) -> whether it has any marker there
        self._array_cache: dict = {}  # building -> {name: zarr.Array}
        self._small: dict = {}  # array -> ((building, view), its small array for every camera): the last read
        self._shards: dict = {}  # array -> ((building, shard), the shard object's bytes): the last read
        self._formats: dict = {}  # (building, array) -> shards.ShardFormat or None (read through zarr)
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
        name = self._name(building)
        return self._meta[name]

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
        vouches for is missing or fails its checksum); the markers are checked again after the read
        (a view rewritten meanwhile is read again). done_only=False reads whatever is stored."""
        meta, view = self.building(building), int(view)
        if not 0 <= view < meta.n_views:
            raise ReaderError(f"{meta.name}: view {view} out of range (0..{meta.n_views - 1})")
        c, arrs = self._camera_index(meta, camera), self._handles(meta)
        names = self._array_names(arrs, arrays, meta)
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
            out = {name: self._read(meta, arrs, name, view, c) for name in names}
            if not done_only or self._signatures(meta, tids, now=True) == judged:
                break
            self._forget(meta)  # a task rewrote part of this view while it was read: judge and read again
        else:
            raise ReaderError(f"{meta.name}: view {view} kept changing while it was read (a build is rewriting it)")
        out.update(self._metadata(meta, arrs, view, c, out))
        return out

    def _read(self, meta: BuildingMeta, arrs: dict, name: str, view: int, c) -> np.ndarray:
        """One array of one view (camera c, or a slice), a decoding failure named as damage."""
        if name not in arrs:
            raise DamagedDataError(f"store {self.location}: array {name} of building {meta.name}, view {view}: its "
                                   f"zarr.json is missing (damaged); run v360-build --verify, then v360-build")
        a = arrs[name]
        try:
            fmt = self._format(meta, name, a)
            if fmt is not None:  # the store's own shard format: only the inner chunks of this view and camera
                return read_selection(fmt, self._shard_data(meta, name, a, view), view % fmt.shard_shape[0], c)
            if not isinstance(c, int) or not self.files.local or a.size > _SMALL * a.shape[0] * a.shape[1]:
                return np.asarray(a[view, c])
            # small, local (marker signatures see a rewrite): all cameras of the view in one read, kept
            key, hit = (meta.name, view), self._small.get(name)
            if hit is None or hit[0] != key:
                hit = self._small[name] = (key, np.asarray(a[view]))
            return hit[1][c].copy()
        except Exception as e:  # noqa: BLE001 - checksum, zstd or shard index: name the file
            from v360.pipeline.store import damaged_read, shard_key

            raise damaged_read(self.location, meta.source, meta.building_id, name, range(view, view + 1),
                               f"{meta.name}/{name}/{shard_key(a, view)}", e) from None

    def _format(self, meta: BuildingMeta, name: str, a):
        """The array's shards.ShardFormat, None for another codec chain (older stores: read through zarr)."""
        key = (meta.name, name)
        if key not in self._formats:
            self._formats[key] = ShardFormat.of(a)
        return self._formats[key]

    def _shard_data(self, meta: BuildingMeta, name: str, a, view: int) -> bytes | None:
        """The whole object of the shard holding `view` (None: not stored, all fill value). The last
        shard read of each array is kept: in store order the next 4 x views_per_shard - 1 samples read
        it again. Whole, not a byte range: a file read is cheap beside a decode, and a whole object
        can be checked as one. Dropped with the building's judgement when its markers change (_forget)."""
        from v360.pipeline.store import shard_key

        k = view // a.shards[0]
        hit = self._shards.get(name)
        if hit is not None and hit[0] == (meta.name, k):
            return hit[1]
        data = self.files.read_bytes(f"{meta.source}/{meta.building_id}/{name}/{shard_key(a, view)}")
        self._shards[name] = ((meta.name, k), data)
        return data

    def samples(self, *, source: str | None = None, split: str | None = None, layout_valid: bool = False,
                buildings=None, cameras=None, arrays=None, done_only: bool = True) -> Iterator[dict]:
        """Iterate samples in store order (building, view, camera), optionally filtered:
        source ("matterport3d", ...), split ("train", "val", "test", "demo"), layout_valid (only
        panoramas with layout_usable), buildings (names), cameras (names or indices), done_only
        (default: only current views, see `sample`). Views left out as unfinished, stale or damaged
        are counted in `self.skipped` {"unfinished" | "stale" | "damaged": [(building, view, why)]};
        a warning names the stale and damaged ones."""
        for name, view, c in self.index(source=source, split=split, layout_valid=layout_valid, buildings=buildings,
                                        cameras=cameras, arrays=arrays, done_only=done_only):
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
              done_only=True) -> list[tuple[str, int, int]]:
        """(building, view, camera index) of every sample the filters select."""
        if split is not None and split not in SPLITS:
            raise ReaderError(f"unknown split {split!r} (splits: {', '.join(SPLITS)})")
        wanted = None if buildings is None else {self._name(b) for b in buildings}
        self.skipped = {"unfinished": [], "stale": [], "damaged": []}
        if done_only and wanted is None:
            self.skipped["damaged"] += [(b, None, "the building's zarr.json is missing") for b in self.damaged_buildings]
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
            if layout_valid:
                need.add("layout_usable")
            done = np.ones(meta.n_views, bool)
            if done_only:
                for v in range(meta.n_views):
                    verdict = self._view_verdict(meta, v, self._view_tasks(meta, need, v))
                    if verdict is not None:
                        done[v] = False
                        self.skipped[verdict[0]].append((name, v, verdict[1]))
            usable = None
            if layout_valid:
                if "layout_usable" not in arrs or not done.any():
                    continue
                try:
                    usable = np.asarray(arrs["layout_usable"][:], bool)
                except Exception:  # noqa: BLE001 - a damaged shard: read the current views one by one, named
                    usable = np.stack([np.asarray(self._read(meta, arrs, "layout_usable", v, slice(None)), bool)
                                       if done[v] else np.zeros(arrs["layout_usable"].shape[1:], bool) for v in range(meta.n_views)])
            for v in range(meta.n_views):
                if not done[v]:
                    continue
                for c in cams:
                    if usable is not None and not usable[v, c]:
                        continue
                    out.append((name, v, c))
        if self.skipped["stale"] or self.skipped["damaged"]:
            bad = self.skipped["stale"] + self.skipped["damaged"]
            warnings.warn(f"store {self.location}: {len(self.skipped['stale'])} stale and {len(self.skipped['damaged'])} "
                          f"damaged view(s) left out ({'; '.join(f'{b} view {v}: {why}' for b, v, why in bad[:3])}"
                          f"{' ...' if len(bad) > 3 else ''})", stacklevel=3)
        return out

    def torch_dataset(self, **filters) -> "TorchDataset":
        """A torch.utils.data.Dataset over the selected samples (needs PyTorch)."""
        return TorchDataset(self, **filters)

    # ---- internals
    def _name(self, building) -> str:
        name = "/".join(building) if isinstance(building, (tuple, list)) else str(building)
        if name not in self._meta:
            raise ReaderError(f"store {self.location}: no building {name!r}")
        return name

    def _handles(self, meta: BuildingMeta) -> dict:
        """The building's arrays {name: zarr.Array}, opened once (metadata is read once per array)."""
        if meta.name not in self._array_cache:
            g = self.root[f"{meta.source}/{meta.building_id}"]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self._array_cache[meta.name] = dict(g.arrays())
        return self._array_cache[meta.name]

    def _array_names(self, present: dict, arrays, meta: BuildingMeta | None = None) -> list[str]:
        """The arrays to read. An array whose zarr.json is missing while the stage writing it has
        completion markers is kept (reading it is then damage, named), never silently dropped."""
        asked = CONTRACT_ARRAYS if arrays in (None, "all") else [arrays] if isinstance(arrays, str) else arrays
        recorded = {n for n in asked if n not in present and meta is not None
                    and self._stage_has_markers(meta, _array_stage().get(n))}
        if arrays is None:
            return [n for n in CONTRACT_ARRAYS if n in present or n in recorded]
        if arrays == "all":
            return sorted(set(present) | recorded)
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

    @staticmethod
    def _read_meta(source: str, bid: str, g) -> BuildingMeta:
        a = dict(g.attrs)
        xyz = np.asarray(a.get("scan_xyz") or np.zeros((0, 3)), np.float64).reshape(-1, 3)
        n = int(a.get("n_views", len(xyz)))
        baseline = float(a.get("baseline_m", conventions.DEFAULT_BASELINE_M))
        rig = np.asarray(a.get("rig_offsets") or conventions.rig_offsets(baseline), np.float64).reshape(-1, 3)
        h = int(a.get("height", 0))
        return BuildingMeta(source=source, building_id=bid, n_views=n,
                            scan_names=tuple(a.get("scan_names") or (f"view {i}" for i in range(n))),
                            scan_xyz=xyz, rig_offsets=rig, baseline_m=baseline, height=h,
                            width=int(a.get("width", 2 * h)), views_per_shard=max(1, int(a.get("views_per_shard", n or 1))),
                            cameras=tuple(a.get("cameras") or CAMERAS), label_space=a.get("label_space"), attrs=a)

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
        """None when every task behind these arrays is current and its outputs are as its marker
        recorded; else ("unfinished" | "stale" | "damaged", why): state.view_verdict."""
        return state.view_verdict(self.files, tids.values(), self._chains, self._problems)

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
        self._small = {a: v for a, v in self._small.items() if v[0][0] != meta.name}
        self._shards = {a: v for a, v in self._shards.items() if v[0][0] != meta.name}

    def _metadata(self, meta: BuildingMeta, present: dict, view: int, c: int, read: dict) -> dict:
        position = meta.scan_xyz[view].copy() if view < len(meta.scan_xyz) else np.full(3, np.nan)
        validity = {}
        for name in _VALIDITY:
            if name in present:
                val = np.asarray(read[name] if name in read else self._read(meta, present, name, view, c)).item()
                validity[name] = bool(val) if name == "layout_usable" else float(val)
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


def open_dataset(store) -> V360Dataset:
    """Open a v360 store (a path, an fsspec URL, or a v360.pipeline.store.Store) for reading."""
    return V360Dataset(store)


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
