"""One owned-folder type (pipeline.ownership.OwnedFolder) behind the report and the export folders:
folders written by earlier versions stay v360's own, names are validated, and an interrupted or
failed run leaves no temp file and loses no ownership."""
from __future__ import annotations

import hashlib
import json

import pytest

from v360.errors import ExportError, OwnershipError
from v360.export.files import JOURNAL, MARKER, ExportFolder
from v360.pipeline.ownership import REPORT_JOURNAL, REPORT_MANIFEST, OwnedFolder, ReportFolder


def test_report_and_export_folders_are_one_type():
    assert issubclass(ReportFolder, OwnedFolder) and issubclass(ExportFolder, OwnedFolder)
    for name in ("check", "claim", "begin", "target", "close"):  # neither re-implements these
        assert name not in vars(ReportFolder) and name not in vars(ExportFolder), name


def test_an_export_folder_of_the_previous_format_stays_ours(tmp_path):
    """Earlier v360-export: marker {"tool", "format", "store", "created"} (no file list), journal of
    {"path", "sha256"} lines, one cut short by a kill."""
    out = tmp_path / "e"
    out.mkdir()
    (out / MARKER).write_text(json.dumps({"tool": "v360-export", "format": "3d60", "store": "s.zarr", "created": 1.0}))
    (out / JOURNAL).write_text(json.dumps({"path": "a/x.png", "sha256": "00"}) + "\n" + '{"path": "a/y.p')
    (out / "a").mkdir()
    (out / "a" / "x.png").write_bytes(b"old")
    (out / "a" / "y.png").write_bytes(b"someone's")  # named only by the torn line: not ours
    folder = ExportFolder(out, "3d60", "s.zarr")
    assert folder.write("a/x.png", b"new") == "written" and (out / "a" / "x.png").read_bytes() == b"new"
    with pytest.raises(ExportError, match="y.png: exists and was not written by v360-export"):
        folder.write("a/y.png", b"ours?")
    assert folder.write("b.txt", b"t") == "written" and folder.write("b.txt", b"t") == "skipped"
    (out / "same.txt").write_bytes(b"s")  # a user's file that happens to hold what the export would write
    assert folder.write("same.txt", b"s") == "skipped"
    folder.finish()
    folder.close()
    marker = json.loads((out / MARKER).read_text())
    assert marker["tool"] == "v360-export" and marker["format"] == "3d60" and marker["created"] == 1.0
    assert marker["files"] == ["a/x.png", "b.txt"]
    lines = [json.loads(ln) for ln in (out / JOURNAL).read_text().splitlines()[2:]]  # after the old and the torn one
    assert lines[-2:] == [{"path": "a/x.png", "sha256": hashlib.sha256(b"new").hexdigest()},
                          {"path": "b.txt", "sha256": hashlib.sha256(b"t").hexdigest()}]
    assert (out / "a" / "y.png").read_bytes() == b"someone's"
    assert "same.txt" not in marker["files"]  # skipped, never adopted
    # reopened from the new marker alone: its files are still ours; another format is refused
    again = ExportFolder(out, "3d60", "s.zarr")
    assert again.write("a/x.png", b"newer") == "written"
    with pytest.raises(ExportError, match="same.txt: exists and was not written by v360-export"):
        again.write("same.txt", b"other")
    again.close()
    with pytest.raises(ExportError, match="holds a '3d60' export"):
        ExportFolder(out, "pano3d", "s.zarr")


def test_a_report_folder_of_the_previous_format_stays_ours(tmp_path):
    """Earlier reports: manifest {"created_by", "store", "files": [...]}, journal of plain names."""
    rep, store = tmp_path / "r", str(tmp_path / "s.zarr")
    rep.mkdir()
    (rep / REPORT_MANIFEST).write_text(json.dumps({"created_by": "v360", "store": str(tmp_path / "s.zarr"),
                                                   "files": ["index.html"]}))
    (rep / REPORT_JOURNAL).write_text("b/p.html\n")
    (rep / "index.html").write_text("old")
    (rep / "b").mkdir()
    (rep / "b" / "p.html").write_text("old page")
    folder = ReportFolder(rep, store)
    folder.begin()
    folder.write_text("index.html", "new")
    folder.finish()  # b/p.html (ours, from the journal) was not written again: deleted, with b/
    assert (rep / "index.html").read_text() == "new" and not (rep / "b").exists()
    assert json.loads((rep / REPORT_MANIFEST).read_text())["files"] == ["index.html"]


@pytest.mark.parametrize("rel", ["../x", "/abs", "a//b", "./a", "a/../../b", REPORT_MANIFEST, REPORT_JOURNAL])
def test_names_outside_the_folder_are_refused(tmp_path, rel):
    folder = ReportFolder(tmp_path / "r", str(tmp_path / "s.zarr"))
    folder.begin()
    with pytest.raises(ValueError, match="not a file name inside it"):
        folder.write_text(rel, "x")
    folder.close()
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == [REPORT_JOURNAL, REPORT_MANIFEST]


@pytest.mark.parametrize("rel", ["../x", "/abs", MARKER, JOURNAL])
def test_export_names_outside_the_folder_are_refused(tmp_path, rel):
    folder = ExportFolder(tmp_path / "e", "3d60", "s.zarr")
    with pytest.raises(ValueError, match="not a file name inside it"):
        folder.write(rel, b"x")
    folder.close()
    assert not (tmp_path / "x").exists()


def test_a_failed_run_leaves_no_temp_file_and_keeps_ownership(tmp_path, monkeypatch):
    """An error between a temp file's creation and its rename (here: the rename itself fails):
    close() after the error removes the temp file; the journal keeps the name, so the next run
    knows the file as its own."""
    import v360.fileio as fileio

    out = tmp_path / "e"
    folder = ExportFolder(out, "3d60", "s.zarr")
    folder.write("a.txt", b"one")
    real = fileio.os.replace

    def killed(src, dst):
        raise KeyboardInterrupt  # not an OSError: replace_atomically leaves its temp file

    monkeypatch.setattr(fileio.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        folder.write("b.txt", b"two")
    monkeypatch.setattr(fileio.os, "replace", real)
    assert [p.name for p in out.iterdir() if p.name.endswith(".tmp")]  # the interrupted write's temp file
    folder.close()
    assert not [p.name for p in out.rglob("*.tmp")]
    assert (out / JOURNAL).is_file()
    (out / "b.txt").write_bytes(b"partial")  # say the rename happened after all, or a later crash
    again = ExportFolder(out, "3d60", "s.zarr")
    assert again.write("b.txt", b"two") == "written"  # ours (journalled before the write), replaced
    again.finish()
    assert json.loads((out / MARKER).read_text())["files"] == ["a.txt", "b.txt"]


def test_foreign_folders_are_refused_naming_them(tmp_path):
    theirs = tmp_path / "t"
    theirs.mkdir()
    (theirs / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match="not created by v360-export"):
        ExportFolder(theirs, "3d60", "s.zarr")
    with pytest.raises(OwnershipError, match="v360 writes a report only into a new or empty folder"):
        ReportFolder(theirs, str(tmp_path / "s.zarr")).check()
    assert sorted(p.name for p in theirs.iterdir()) == ["notes.txt"]
