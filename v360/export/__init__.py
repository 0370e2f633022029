"""`v360-export`: a built store written in the layouts public training code reads.

    v360-export --store out/360v.zarr --format 3d60 --out export/3d60
    v360-export --store out/360v.zarr --format pano3d --out export/pano3d
    v360-export --store out/360v.zarr --format horizonnet --out export/hnet

Formats (docs/conventions.md, "Export"): `3d60` (VCL3D/3D60, ThreeD60.get_datasets), `pano3d`
(VCL3D/Pano3D), `horizonnet` (sunset1995/HorizonNet PanoCorBonDataset). The store is read only
through `v360.reader`; files go only into a folder the exporter created or owns (`files.py`).
"""
