"""Writers of the synthetic buildings in the real Matterport3D and Stanford2D3D file formats."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from ..obj import write_mtl, write_obj, z_up_to_y_up
from ..ply import write_house_ply
from ..tables import mp3d_categories
from .geometry import GENERATOR_VERSION, TEXTURE_SIZE, Truth
from .scenes import mesh_hash, Scene

# --------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------
def _write_texture(path: Path, color) -> None:
    import cv2  # local import: only the generator needs OpenCV

    img = np.empty((TEXTURE_SIZE, TEXTURE_SIZE, 3), dtype=np.uint8)
    img[:] = (color[2], color[1], color[0])  # BGR
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cv2.imwrite failed for {path}")


def _fmt(x: float) -> str:
    return f"{x:.6f}"


def _write_house(path: Path, sc: Scene, truth_: Truth, V: np.ndarray) -> None:
    m = sc.mesher
    surfaces = m.surfaces
    lo_all, hi_all = V.min(axis=0), V.max(axis=0)
    regions = sc.regions
    lines_L = [f"L  0 {len(regions)} -  " + " ".join(map(_fmt, (lo_all + hi_all) / 2)) + "  "
               + " ".join(map(_fmt, lo_all)) + "  " + " ".join(map(_fmt, hi_all)) + "  0 0 0 0 0"]
    lines_R, lines_S, lines_V = [], [], []
    nverts = 0
    for ri, r in enumerate(regions):
        lo, hi = np.asarray(r["lo"], float), np.asarray(r["hi"], float)
        c = (lo + hi) / 2
        lines_R.append(f"R  {ri} 0 0 0 {r['label']}  " + " ".join(map(_fmt, c)) + "  " + " ".join(map(_fmt, lo))
                       + "  " + " ".join(map(_fmt, hi)) + f"  {hi[2] - lo[2]:.6f}  0 0 0 0")
        outline = r["outline"] or [(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])]
        lines_S.append(f"S  {ri} {ri} 0 floor  {c[0]:.6f} {c[1]:.6f} {lo[2]:.6f}  0 0 1  " + " ".join(map(_fmt, lo))
                       + "  " + " ".join(map(_fmt, (hi[0], hi[1], lo[2]))) + "  0 0 0 0 0")
        for x, y in outline:
            lines_V.append(f"V  {nverts} {ri} -  {x:.6f} {y:.6f} {lo[2]:.6f}  0 0 1  0 0 0")
            nverts += 1
    lines_Pt: list[str] = []  # real houses have no portal P lines (sc.portals stays in the truth only)
    lines_P, lines_I = [], []
    n_img = 0
    for i, (nm, p) in enumerate(zip(truth_.scan_names, truth_.scan_xyz)):
        lines_P.append(f"P  {nm}  {i} {sc.scan_region[i]}  0  " + " ".join(map(_fmt, p)) + "  0 0 0 0 0")
        for cam in range(3):
            for yaw in range(6):
                a = yaw * math.pi / 3
                R = np.array([[math.cos(a), math.sin(a), 0], [0, 0, -1], [-math.sin(a), math.cos(a), 0]])
                cz = p + np.array([0.0, 0.0, (cam - 1) * 0.2])
                E = np.eye(4)
                E[:3, :3], E[:3, 3] = R, -R @ cz
                K = [1075.0, 0, 640.0, 0, 1075.0, 512.0, 0, 0, 1]
                lines_I.append(f"I  {n_img} {i}  {nm}  {cam} {yaw}  "  # real I lines name the bare panorama uuid
                               + " ".join(f"{x:.6f}" for x in E.ravel()) + "  " + " ".join(f"{x:g}" for x in K)
                               + "  1280 1024  " + " ".join(map(_fmt, cz)) + "  0 0 0 0 0")
                n_img += 1
    # Categories as in real houses: a C line for every category_mapping.tsv row, category index =
    # mapping index - 1, names from raw_category ('#' for spaces).
    cats = mp3d_categories()
    c_index = {cid: cid - 1 for cid in cats}
    lines_C = [f"C  {cid - 1}  {cid} {row['raw_category'].replace(' ', '#')}  {row['mpcat40index']} "
               f"{row['mpcat40'].replace(' ', '#')}  0 0 0 0 0" for cid, row in sorted(cats.items())]
    lines_O, lines_E = [], []
    obj_names = list(m.objects)
    for oi, on in enumerate(obj_names):
        o = m.objects[on]
        sids = o["surfaces"]
        cidx = c_index.get(surfaces[sids[0]].label_id, -1)
        pts = np.concatenate([[s.origin, s.origin + s.u + s.v] for s in (surfaces[i] for i in sids)])
        c, half = (pts.min(0) + pts.max(0)) / 2, (pts.max(0) - pts.min(0)) / 2
        lines_O.append(f"O  {oi} {o['region']} {cidx}  " + " ".join(map(_fmt, c)) + "  1 0 0  0 1 0  "
                       + " ".join(map(_fmt, half)) + "  0 0 0 0 0 0 0 0")
    for si, s in enumerate(surfaces):
        oi = obj_names.index(s.object_name)
        p0, p1 = s.origin, s.origin + s.u + s.v
        area = float(np.linalg.norm(np.cross(s.u, s.v)))
        lines_E.append(f"E  {si} {oi} {si} {area:.6f}  " + " ".join(map(_fmt, (p0 + p1) / 2)) + "  "
                       + " ".join(map(_fmt, np.minimum(p0, p1))) + "  " + " ".join(map(_fmt, np.maximum(p0, p1)))
                       + "  0 0 0 0 0")
    n_obj = len(lines_O)
    head = (f"H  {sc.name} -  {len(lines_I)} {len(lines_P)} {len(lines_V)} {len(lines_S)} {len(lines_E)} {n_obj} "
            f"{len(lines_C)} {len(lines_R)} {len(lines_Pt)} {len(lines_L)}  0 0 0 0 0  " + " ".join(map(_fmt, lo_all))
            + "  " + " ".join(map(_fmt, hi_all)) + "  0 0 0 0 0")
    body = ["ASCII 1.1", head] + lines_L + lines_R + lines_Pt + lines_S + lines_V + lines_P + lines_I + lines_C \
        + lines_O + lines_E
    path.write_text("\n".join(body) + "\n", encoding="ascii")


def _write_mp3d(sc: Scene, truth_: Truth, out_dir: Path, layout: str) -> dict[str, str]:
    V, UV, F, FS, VS, surf_mat, colors, perm = sc.arrays
    surfaces = sc.mesher.surfaces
    base = out_dir / sc.name / sc.name if layout == "nested" else out_dir / sc.name
    hs = base / "house_segmentations"
    hs.mkdir(parents=True, exist_ok=True)
    normals = np.array([s.normal for s in surfaces])[VS] if sc.vertex_normals is None else sc.vertex_normals
    vcol = np.array([s.color for s in surfaces], dtype=np.uint8)[VS]
    label_ids = np.array([s.label_id for s in surfaces], dtype=np.int32)
    obj_index = {n: i for i, n in enumerate(sc.mesher.objects)}
    seg_of_surface = np.arange(len(surfaces), dtype=np.int32)
    obj_of_surface = np.array([obj_index[s.object_name] for s in surfaces], dtype=np.int32)
    ply_path = hs / f"{sc.name}.ply"
    write_house_ply(ply_path, V, F, normals=normals, uv=UV, colors=vcol, material_id=seg_of_surface[FS],
                    segment_id=obj_of_surface[FS], category_id=label_ids[FS],
                    comment=f"v360 synthetic generator {GENERATOR_VERSION}")
    house_path = hs / f"{sc.name}.house"
    _write_house(house_path, sc, truth_, V)
    h = mesh_hash(sc.name)
    md = base / "matterport_mesh" / h
    md.mkdir(parents=True, exist_ok=True)
    mats = []
    for col, k in colors.items():
        tex = f"{h}_{k:03d}.png"
        _write_texture(md / tex, col)
        mats.append((f"{h}_{k:03d}", tuple(c / 255.0 for c in col), tex))
    write_mtl(md / f"{h}.mtl", mats)
    V, UV, F, FS, VS, surf_mat, colors, perm = sc.obj_arrays
    # Textured OBJ: the same triangles (another grid where sc.colour_cell is set), faces grouped by
    # material, vertices in reverse order.
    n = len(V)
    rev = n - 1 - np.arange(n)
    obj_faces = rev[F[perm]]
    write_obj(md / f"{h}.obj", V[::-1], obj_faces, uv=UV[::-1], face_uv=obj_faces,
              face_material=surf_mat[FS][perm], material_names=[m[0] for m in mats], mtllib=f"{h}.mtl",
              header=f"v360 synthetic {sc.name} (generator {GENERATOR_VERSION})")
    return {"house": str(house_path), "ply": str(ply_path), "obj": str(md / f"{h}.obj"), "mtl": str(md / f"{h}.mtl"),
            "house_dir": str(base)}


def _write_s2d3d(sc: Scene, truth_: Truth, out_dir: Path) -> dict[str, str]:
    V, UV, F, FS, VS, surf_mat, colors, perm = sc.arrays
    surfaces = sc.mesher.surfaces
    area = out_dir / sc.name
    d3 = area / "3d"
    (d3 / "rgb_textures").mkdir(parents=True, exist_ok=True)
    mats = []
    for col, k in colors.items():
        tex = f"rgb_textures/tex_{k:03d}.png"
        _write_texture(d3 / tex, col)
        mats.append((f"rgb_material_{k:03d}", tuple(c / 255.0 for c in col), tex))
    write_mtl(d3 / "rgb.mtl", mats)
    normals = np.array([s.normal for s in surfaces])[VS]
    write_obj(d3 / "rgb.obj", V, F[perm], uv=UV, face_uv=F[perm], normals=normals, face_material=surf_mat[FS][perm],
              material_names=[m[0] for m in mats], mtllib="rgb.mtl", up="y")
    # semantic.obj: one material per object instance; per-instance vertex blocks, quads, negative indices.
    counters: dict[str, int] = {}
    inst_names = {}
    for on, o in sc.mesher.objects.items():
        if not o["surfaces"]:
            continue
        lab = o["label"]
        k = counters.get(lab, 0)
        counters[lab] = k + 1
        nm = f"{lab}_{k}_office_1_1" if lab != "<UNK>" else "<UNK>_0_<UNK>_0_0"
        if lab == "ceiling" and k == 0:
            nm += ".001"  # Blender-style duplicate suffix: the reader must strip it
        inst_names[on] = nm
    Vy = z_up_to_y_up(V)
    out = ["# v360 synthetic semantic mesh\n", "mtllib semantic.mtl\n"]
    for on, nm in inst_names.items():
        fsel = np.flatnonzero(np.isin(FS, sc.mesher.objects[on]["surfaces"]))
        vsel = np.unique(F[fsel])
        local = np.full(len(V), -1, dtype=np.int64)
        local[vsel] = np.arange(len(vsel))
        out.append(f"o {nm}\n")
        out.append("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in Vy[vsel]))
        out.append(f"usemtl {nm}\n")
        tri = local[F[fsel]] - len(vsel)  # negative (relative) indices, -1 = last vertex of this block
        # faces come in cell pairs (c00,c10,c11),(c00,c11,c01) -> one quad c00 c10 c11 c01
        pairs = tri.reshape(-1, 2, 3)
        quads = np.stack([pairs[:, 0, 0], pairs[:, 0, 1], pairs[:, 0, 2], pairs[:, 1, 2]], axis=1)
        out.append("".join(f"f {a} {b} {c} {e}\n" for a, b, c, e in quads.tolist()))
    (d3 / "semantic.obj").write_text("".join(out), encoding="utf-8")
    rng = np.random.default_rng(0)
    write_mtl(d3 / "semantic.mtl", [(nm, tuple(rng.random(3)), None) for nm in inst_names.values()])
    pose = area / "pano" / "pose"
    pose.mkdir(parents=True, exist_ok=True)
    for nm, p in zip(truth_.scan_names, truth_.scan_xyz):
        uuid = nm.split("_")[1]
        R = np.eye(3)
        data = {"camera_uuid": uuid, "room": "office_1", "camera_location": [float(x) for x in p],
                "camera_rt_matrix": np.c_[R, -R @ p].tolist(), "final_camera_rotation": [math.pi / 2, 0.0, 0.0],
                "camera_original_rotation": [math.pi / 2, 0.0, 0.0], "frame_num": 0,
                "camera_k_matrix": [[1024.0, 0.0, 1024.0], [0.0, 1024.0, 512.0], [0.0, 0.0, 1.0]]}
        (pose / f"{nm}_frame_equirectangular_domain_pose.json").write_text(json.dumps(data, indent=1))
    return {"rgb": str(d3 / "rgb.obj"), "semantic": str(d3 / "semantic.obj"), "pose_dir": str(pose),
            "area_dir": str(area)}


def write_scene(sc: Scene, truth_: Truth, out_dir: os.PathLike | str, layout: str) -> Truth:
    out_dir = Path(out_dir)
    if layout not in ("flat", "nested"):
        raise ValueError("layout must be 'flat' or 'nested'")
    if sc.format == "matterport3d":
        truth_.files = _write_mp3d(sc, truth_, out_dir, layout)
    else:
        truth_.files = _write_s2d3d(sc, truth_, out_dir)
    return truth_

