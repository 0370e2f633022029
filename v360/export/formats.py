"""The three export layouts: which v360 arrays go into which file, under which name.

Each format names the files of one *unit* (3D60 and Pano3D: one view with all its cameras;
HorizonNet: one panorama) from the building's metadata alone (`unit_names`, so the exporter can
give every name to one unit before any job runs), turns the unit's samples into items
`(relative path, encoder kind, payload)` (`unit_items`, the conversion; files.encode makes the bytes)
and, at the end, writes its split files. Names are
built only from characters the loaders cannot misread (see each class). The mapping of arrays is
documented in docs/conventions.md ("Export").
"""
from __future__ import annotations

import hashlib
import json
import re

import numpy as np

from v360.conventions import row_to_theta, theta_to_row
from v360.export import files as F
from v360.layout.corners import CornerError, WallCorners, corners_to_boundaries, layout_top_valid, wall_corners

NORMALS_SIDECAR = "v360-normals.json"
INDEX = "v360-index.jsonl"
_SAFE = re.compile(r"[A-Za-z0-9_-]+")
_HEX32 = re.compile(r"[0-9a-f]{32}")


def hex_id(*parts: str) -> str:
    """A 32-hex-digit id of `parts` (stable across runs)."""
    return hashlib.md5("/".join(parts).encode("utf-8")).hexdigest()


def scan_uuid(source: str, building_id: str, scan_name: str) -> str:
    """The panorama uuid used in names: the scan name when it is one already (Matterport3D), else a
    hex id of (source, building, scan name). Hex digits contain none of the loaders' slot words."""
    return scan_name if _HEX32.fullmatch(scan_name) else hex_id(source, building_id, scan_name)


def scan_name_of(meta, view: int) -> str:
    """A view's scan name as the reader gives it (`sample["scan_name"]`)."""
    return str(meta.scan_names[view]) if view < len(meta.scan_names) else str(view)


def safe_name(name: str, forbidden: tuple[str, ...] = ()) -> str:
    """`name` when it is plain ([A-Za-z0-9_-]) and contains no forbidden word (any case), else a
    16-hex-digit id of it (the index file maps it back)."""
    if _SAFE.fullmatch(name) and not any(w in name.lower() for w in forbidden):
        return name
    return hex_id(name)[:16]


def normals_sidecar(fmt: str) -> bytes:
    info = {
        "format": fmt,
        "written_by": "v360-export",
        "frame": "the building's world frame (metres, z up); cameras are not rotated: the centre column "
                 "of a panorama looks along +y, column 3W/4 along +x, the top row along +z",
        "channels": "as OpenCV reads the EXR: channel 0 = x, 1 = y, 2 = z (stored as EXR channels B, G, R)",
        "orientation": "unit normals facing the camera (n . ray < 0)",
        "invalid": [0.0, 0.0, 0.0],
    }
    return F.text(json.dumps(info, indent=1) + "\n")


def depth_with_inf(sample: dict) -> np.ndarray:
    """float32 (H, W): radial depth in metres, +inf where the depth is not valid (depth_valid false)."""
    d = np.asarray(sample["depth"], np.float32)
    valid = np.asarray(sample["depth_valid"], bool) if "depth_valid" in sample else d > 0
    return np.where(valid & (d > 0), d, np.float32(np.inf)).astype(np.float32)


def boundary_pixel_rows(theta: np.ndarray, valid: np.ndarray, height: int) -> np.ndarray:
    """float32 (W,): boundary theta -> continuous row y = theta * H / pi (0 = top edge), 0 where invalid."""
    theta = np.asarray(theta, np.float64)
    ok = np.asarray(valid, bool) & np.isfinite(theta)
    return np.where(ok, theta_to_row(theta, height), 0.0).astype(np.float32)


class Format:
    name = ""
    cameras: tuple[str, ...] = ()
    height = 256
    arrays: tuple[str, ...] = ()
    per_view = True          # a unit is a view with all `cameras` (else one panorama)
    layout_only = False      # export only layout_usable panoramas
    forbidden_in_out: tuple[str, ...] = ()  # words the loader replaces in whole paths

    def unit_names(self, meta, unit) -> list[str]:
        """The relative paths of the files of `unit`, from the building's metadata `meta` alone (the
        same paths, in the same order, as unit_items gives)."""
        raise NotImplementedError

    def unit_items(self, meta, unit, samples: dict) -> tuple[list[tuple[str, str, object]], dict]:
        """(items [(relative path, files.encode kind, payload)], the unit's index record)."""
        raise NotImplementedError

    def finish_files(self, records: list[dict]) -> list[tuple[str, bytes]]:
        raise NotImplementedError


class ThreeD60(Format):
    """3D60: `<Matterport3D|Stanford2D3D>/<view>_<uuid>_{color,depth,normal}_0_{Left_Down,Right,Up}_0.0.{png,exr}`,
    split files `3d60_<split>.txt` with 9 paths per row, relative to the export folder (or absolute,
    `with_absolute_paths`). The loader
    finds a row's slots by substring of the lower-cased path; only the class folder, digits, hex and
    the slot words appear in a path, so each path matches exactly its own slot."""

    name = "3d60"
    cameras = ("center", "right", "up")
    placement = {"center": "Left_Down", "right": "Right", "up": "Up"}
    arrays = ("color", "depth", "depth_valid", "normal")

    @staticmethod
    def class_folder(meta) -> str:
        s2d3d = meta.source == "stanford2d3d" or meta.label_space == "s2d3d_class"
        return "Stanford2D3D" if s2d3d else "Matterport3D"

    KINDS = (("color", "png"), ("depth", "exr"), ("normal", "exr"))

    def _stem(self, meta, view: int, cam: str) -> str:
        uid = scan_uuid(meta.source, meta.building_id, scan_name_of(meta, view))
        return f"{self.class_folder(meta)}/{view}_{uid}_{{}}_0_{self.placement[cam]}_0.0"

    def unit_names(self, meta, unit):
        view = unit[1]
        return [self._stem(meta, view, cam).format(kind) + "." + ext for cam in self.cameras for kind, ext in self.KINDS]

    def unit_items(self, meta, unit, samples):
        view = unit[1]
        out, paths = [], {"color": [], "depth": [], "normal": []}
        for cam in self.cameras:
            s = samples[cam]
            stem = self._stem(meta, view, cam)
            payload = {"color": ("png_rgb", s["color"]), "depth": ("exr", depth_with_inf(s)),
                       "normal": ("exr", s["normal"])}
            for kind, ext in self.KINDS:
                rel = stem.format(kind) + "." + ext
                out.append((rel, *payload[kind]))
                paths[kind].append(rel)
        row = paths["color"] + paths["depth"] + paths["normal"]
        return out, {"row": " ".join(self.path_prefix + r for r in row), "split": meta.split, "files": row}

    path_prefix = ""  # "" = split-file paths relative to the export folder; else the folder's absolute path + "/"
    SLOT_WORDS = ("left_down", "right", "up", "color", "depth", "normal")
    CLASS_NAMES = ("Matterport3D", "Stanford2D3D", "SunCG")

    def with_absolute_paths(self, folder: str) -> "ThreeD60":
        """A copy writing absolute paths under `folder`, refused (ExportError) when the loader would
        misread them: a slot word in the lower-cased folder path, a class name, or a space."""
        low = folder.lower()
        bad = [w for w in self.SLOT_WORDS if w in low] + [c for c in self.CLASS_NAMES if c in folder]
        if " " in folder:
            bad.append("a space")
        if bad:
            raise F.ExportError(f"{folder}: the 3D60 loader finds files by substrings of their full path, and this "
                                f"folder's path contains {', '.join(map(repr, bad))}; choose another --out or "
                                f"leave out --absolute-paths (paths relative to the export folder)")
        other = ThreeD60()
        other.path_prefix = folder.rstrip("/") + "/"
        return other

    def finish_files(self, records):
        out = [(NORMALS_SIDECAR, normals_sidecar(self.name))]
        for split in sorted({r["split"] for r in records}):
            rows = sorted(r["row"] for r in records if r["split"] == split)
            out.append((f"3d60_{split}.txt", F.text("\n".join(rows) + "\n")))
        return out


class Pano3D(Format):
    """Pano3D: `<split>/<building>/<view>_spherical_1_<type>_<pos>_0.<ext>`, split files
    `pano3d_<split>.yaml` (building -> its `..._emission_center_0.png` names). The loader applies
    str.replace('center' / 'emission' / '.png') to whole paths: building folders containing those
    words (or other characters than [A-Za-z0-9_-]) get a hex name, and an export folder whose path
    contains them is refused."""

    name = "pano3d"
    cameras = ("center", "down", "up", "right")
    arrays = ("color", "depth", "depth_valid", "normal", "nyu40", "layout", "boundary_top", "boundary_bottom",
              "boundary_top_valid", "boundary_bottom_valid")
    forbidden_in_out = ("center", "emission", ".png")

    TYPES = (("emission", "png"), ("depth", "exr"), ("normal_map", "exr"), ("semantic_map", "exr"), ("layout", "exr"),
             ("layout", "npz"))

    def _bdir(self, meta) -> str:
        return safe_name(meta.building_id, ("center", "emission", "png"))

    def unit_names(self, meta, unit):
        view, bdir = unit[1], self._bdir(meta)
        return [f"{meta.split}/{bdir}/{view}_spherical_1_{kind}_{cam}_0.{ext}" for cam in self.cameras
                for kind, ext in self.TYPES]

    def unit_items(self, meta, unit, samples):
        view, bdir = unit[1], self._bdir(meta)
        names = iter(self.unit_names(meta, unit))
        out = []
        for cam in self.cameras:
            s = samples[cam]
            h = int(s["height"])
            layout_rows = np.stack([boundary_pixel_rows(s["boundary_top"], s["boundary_top_valid"], h),
                                    boundary_pixel_rows(s["boundary_bottom"], s["boundary_bottom_valid"], h)])
            for kind, payload in (("png_rgb", s["color"]), ("exr", depth_with_inf(s)), ("exr", s["normal"]),
                                  ("class_exr", s["nyu40"]), ("class_exr", s["layout"]),
                                  ("npz", {"arr_0": layout_rows})):
                out.append((next(names), kind, payload))
        center = f"{view}_spherical_1_emission_center_0.png"
        return out, {"split": meta.split, "building_dir": bdir, "name": center, "files": [r for r, _, _ in out]}

    def finish_files(self, records):
        out = [(NORMALS_SIDECAR, normals_sidecar(self.name))]
        for split in sorted({r["split"] for r in records}):
            by_b: dict[str, list[str]] = {}
            for r in records:
                if r["split"] == split:
                    by_b.setdefault(r["building_dir"], []).append(r["name"])
            lines = []
            for b in sorted(by_b):
                lines.append(f"{json.dumps(b)}:")
                lines += [f"  - {json.dumps(n)}" for n in sorted(by_b[b], key=lambda n: int(n.split('_', 1)[0]))]
            out.append((f"pano3d_{split}.yaml", F.text("\n".join(lines) + "\n")))
        return out


def check_round_trip(cor: np.ndarray, sample: dict, width: int, height: int, max_px: float = 1.0) -> None:
    """Raise CornerError unless the label as written, cor float (N, 3) of HorizonNet (x, y_ceiling,
    y_floor) rows, rebuilt into 1D boundaries the way the loader does (straight walls between
    consecutive corners, no occlusion flags), reproduces every valid stored column of the sample to
    `max_px` rows (issue 15: a free-standing column's narrow faces are not representable)."""
    back = WallCorners(x=cor[:, 0] + 0.5, theta_top=row_to_theta(cor[:, 1] + 0.5, height),
                       theta_bottom=row_to_theta(cor[:, 2] + 0.5, height), occlusion=np.zeros(len(cor), bool),
                       axis_deg=0.0)
    top, bottom = corners_to_boundaries(back, width)
    for name, rebuilt in (("top", top), ("bottom", bottom)):
        valid = np.asarray(sample[f"boundary_{name}_valid"], bool)
        err = theta_to_row(np.abs(rebuilt - np.asarray(sample[f"boundary_{name}"], np.float64)), height)
        err = np.where(valid, np.nan_to_num(err, nan=np.inf), 0.0)
        if err.max() > max_px:
            u = int(np.argmax(err))
            raise CornerError(f"the corners do not reproduce the stored {name} boundary (off by "
                              f"{err[u]:.1f} px at column {u}; {int((err > max_px).sum())} columns): an occluder "
                              "the corner format cannot represent")


class HorizonNet(Format):
    """HorizonNet: `<train|valid|test|demo|...>/img/<stem>.png` (1024 x 512) and
    `.../label_cor/<stem>.txt`: per wall corner a ceiling then a floor line `x y` (pixel coordinates,
    pixel centres at integers), corners ordered by x. Only layout_usable panoramas whose walls give
    Manhattan corners (v360.layout.corners) that reproduce every valid stored column to 1 px
    (check_round_trip) are exported; the others are excluded with their reason."""

    name = "horizonnet"
    cameras = ("center", "down", "up", "right")
    height = 512
    arrays = ("color", "normal", "boundary_top", "boundary_bottom", "boundary_top_valid", "boundary_bottom_valid",
              "column_status", "bottom_source")
    per_view = False
    layout_only = True
    split_folder = {"train": "train", "val": "valid", "test": "test"}

    def _stem_part(self, meta, unit) -> tuple[str, str]:
        _, view, cam = unit
        return (f"{meta.source}_{safe_name(meta.building_id)}_{view:04d}_{cam}",
                self.split_folder.get(meta.split, meta.split))

    def unit_names(self, meta, unit):
        stem, part = self._stem_part(meta, unit)
        return [f"{part}/img/{stem}.png", f"{part}/label_cor/{stem}.txt"]

    def unit_items(self, meta, unit, samples):
        s = samples[unit[2]]
        h, w = int(s["height"]), int(s["width"])
        corners = wall_corners(s["boundary_top"], s["boundary_bottom"], s["normal"],
                               layout_top_valid(s["boundary_top_valid"], s.get("column_status"),
                                                s.get("bottom_source")),
                               s["boundary_bottom_valid"])
        _, part = self._stem_part(meta, unit)
        # HorizonNet pixel coordinates have pixel centres at integers: x - 0.5, theta * H / pi - 0.5
        hx = (corners.x - 0.5) % w
        first = int(np.argmin(hx))  # the shift can wrap one corner (pair) past x = 0: rotate, keep the cycle
        lines, cor = [], []
        for i in np.roll(np.arange(len(corners)), -first):
            cor.append((float(f"{hx[i]:.4f}"), float(f"{theta_to_row(corners.theta_top[i], h) - 0.5:.4f}"),
                        float(f"{theta_to_row(corners.theta_bottom[i], h) - 0.5:.4f}")))
            lines.append(f"{cor[-1][0]:.4f} {cor[-1][1]:.4f}")
            lines.append(f"{cor[-1][0]:.4f} {cor[-1][2]:.4f}")
        check_round_trip(np.asarray(cor), s, w, h)
        img, txt = self.unit_names(meta, unit)
        out = [(img, "png_rgb", s["color"]), (txt, "text", "\n".join(lines) + "\n")]
        return out, {"split": part, "files": [img, txt], "n_corners": len(corners)}

    def finish_files(self, records):
        return []


FORMATS: dict[str, Format] = {f.name: f for f in (ThreeD60(), Pano3D(), HorizonNet())}
