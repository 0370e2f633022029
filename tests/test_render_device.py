"""render.device / render.gpu_ids: resolution against what Blender reports, the start-up check
(status 2 naming the backends found), the device selection in Cycles' preferences, and the dask
resource a GPU render asks for. No GPU needed (tests/test_gpu_parity.py is the GPU side)."""
from __future__ import annotations

from pathlib import Path

import pytest

from v360.errors import ConfigError
from v360.render import devices, scene
from v360.render.params import GPU_BACKENDS, RenderParams

CPU_ONLY = {"blender": "5.0.1", "compiled": ["optix", "cuda", "hip", "oneapi"],
            "devices": {"cpu": ["AMD EPYC"], "optix": [], "cuda": [], "hip": [], "oneapi": []}}
TWO_NVIDIA = {"blender": "5.0.1", "compiled": ["optix", "cuda", "hip", "oneapi"],
              "devices": {"cpu": ["Xeon"], "optix": ["GPU A", "GPU B"], "cuda": ["GPU A", "GPU B"],
                          "hip": [], "oneapi": []}}
ONE_AMD = {"blender": "5.0.1", "compiled": ["cuda", "hip"],
           "devices": {"cpu": ["Ryzen"], "cuda": [], "hip": ["Radeon"]}}


# ----------------------------------------------------------------------------- params

def test_device_params_defaults_and_checks():
    p = RenderParams()
    assert p.device == "cpu" and p.gpu_ids == ()
    with pytest.raises(ConfigError, match=r"render\.device = 'gpu': must be one of \['cpu', 'auto', 'optix'"):
        RenderParams(device="gpu")
    with pytest.raises(ConfigError, match=r"render\.gpu_ids = \[0, 0\]: must be distinct"):
        RenderParams(device="cuda", gpu_ids=(0, 0))
    with pytest.raises(ConfigError, match=r"render\.gpu_ids = \[-1\]"):
        RenderParams(device="cuda", gpu_ids=(-1,))
    with pytest.raises(ConfigError, match=r"render\.gpu_ids = \[1\]: only for a GPU render\.device"):
        RenderParams(gpu_ids=(1,))
    with pytest.raises(ConfigError, match=r"render\.gpu_ids\[0\] = 'a': expected an integer"):
        RenderParams(device="auto", gpu_ids=("a",))


def test_device_is_not_in_the_task_key():
    """The decision of docs/conventions.md ('Render device'): the device used is recorded, not keyed."""
    base = RenderParams().significant()
    for d in ("auto", *GPU_BACKENDS):
        assert RenderParams(device=d).significant() == base
        assert RenderParams(device=d, gpu_ids=(1,)).significant() == base
    assert RenderParams(device="cuda").resolved()["device"] == "cuda"  # but the marker's params say it


# ----------------------------------------------------------------------------- resolution

def test_auto_takes_the_first_backend_with_a_device_in_order():
    c = devices.resolve("auto", (), TWO_NVIDIA)
    assert (c.backend, c.ids, c.names) == ("optix", (0, 1), ("GPU A", "GPU B"))
    assert c.on_gpu and "rendering with optix on 2 device(s): GPU A, GPU B" in c.note
    c = devices.resolve("auto", (), ONE_AMD)
    assert (c.backend, c.ids, c.names) == ("hip", (0,), ("Radeon",))


def test_auto_falls_back_to_the_cpu_and_says_so():
    c = devices.resolve("auto", (), CPU_ONLY)
    assert c.backend == "cpu" and not c.on_gpu and c.ids == ()
    assert "no GPU device" in c.note and "rendering on the CPU" in c.note and "cpu (AMD EPYC)" in c.note
    assert "unused" in devices.resolve("auto", (2,), CPU_ONLY).note


def test_a_named_backend_without_a_device_names_what_blender_reports():
    with pytest.raises(ConfigError) as e:
        devices.resolve("cuda", (), CPU_ONLY)
    msg = str(e.value)
    assert msg.startswith("render.device = 'cuda': Blender 5.0.1 finds no CUDA device")
    assert "cpu (AMD EPYC)" in msg and "built in but without a device here: optix, cuda, hip, oneapi" in msg
    with pytest.raises(ConfigError, match=r"no OPTIX device on this machine; it reports: cpu \(Ryzen\), hip \(Radeon\)"):
        devices.resolve("optix", (), ONE_AMD)
    with pytest.raises(ConfigError, match="no METAL device"):  # not even built in
        devices.resolve("metal", (), TWO_NVIDIA)


def test_gpu_ids_choose_devices_and_are_range_checked():
    c = devices.resolve("cuda", (1,), TWO_NVIDIA)
    assert (c.backend, c.ids, c.names) == ("cuda", (1,), ("GPU B",))
    assert c.as_record() == {"requested": "cuda", "backend": "cuda", "ids": [1], "names": ["GPU B"]}
    with pytest.raises(ConfigError, match=r"render\.gpu_ids = \[0, 2\]: Blender 5\.0\.1 reports 2 OPTIX "
                                          r"device\(s\) on this machine \(0: GPU A, 1: GPU B\)"):
        devices.resolve("optix", (0, 2), TWO_NVIDIA)


def test_cpu_asks_blender_nothing(monkeypatch):
    def no_probe(*a, **k):
        raise AssertionError("probed for render.device = 'cpu'")

    monkeypatch.setattr(devices, "probe_in_subprocess", no_probe)
    assert devices.check_at_start(RenderParams()).backend == "cpu"


def test_recorded_devices_in_words():
    from helpers.store_files import marker_json
    from v360.pipeline.state.state import BadMarker, Marker

    gpu = Marker.from_json(marker_json(facts={"render_device": {"backend": "optix", "names": ["GPU A"]}}))
    cpu = Marker.from_json(marker_json(facts={"render_device": {"backend": "cpu", "names": []}}))
    old = Marker.from_json(marker_json(facts={}))  # a marker from before devices were recorded
    bad = BadMarker("m.json", "completion marker m.json is empty")  # damage: no device to count
    assert devices.recorded_devices([gpu, cpu, gpu, old, None, bad]) == {"optix: GPU A": 2, "cpu": 1,
                                                                         "cpu (not recorded)": 1}


# ----------------------------------------------------------------------------- Cycles preferences

class _Entry:
    def __init__(self, name, type_):
        self.name, self.type, self.use = name, type_, type_ != "CPU"


class _FakePrefs:
    """The part of Cycles' preferences `_use_device` drives (get_devices_for_type lists the CPU too)."""

    def __init__(self):
        self.compute_device_type = "NONE"
        self.devices = [_Entry("Xeon", "CPU"), _Entry("GPU A", "OPTIX"), _Entry("GPU B", "OPTIX"),
                        _Entry("GPU A", "CUDA"), _Entry("GPU B", "CUDA")]

    def get_devices_for_type(self, t):
        return [d for d in self.devices if d.type == t] + [d for d in self.devices if d.type == "CPU"]


def test_use_device_enables_exactly_the_chosen_gpus(monkeypatch):
    prefs = _FakePrefs()
    monkeypatch.setattr(scene, "_cycles_preferences", lambda: prefs)
    assert scene._use_device(devices.resolve("optix", (1,), TWO_NVIDIA)) == "GPU"
    assert prefs.compute_device_type == "OPTIX"
    assert [(d.name, d.type) for d in prefs.devices if d.use] == [("GPU B", "OPTIX")]  # never the CPU beside
    assert scene._use_device(devices.resolve("cuda", (), TWO_NVIDIA)) == "GPU"
    assert [(d.name, d.type) for d in prefs.devices if d.use] == [("GPU A", "CUDA"), ("GPU B", "CUDA")]
    prefs.compute_device_type = "untouched"
    assert scene._use_device(devices.resolve("auto", (), CPU_ONLY)) == "CPU"
    assert scene._use_device(None) == "CPU" and prefs.compute_device_type == "untouched"


# ----------------------------------------------------------------------------- start-up (real Blender)

def _build(tmp: Path, capsys, monkeypatch, *args: str) -> tuple[int, str]:
    """v360-build in this process (the failures tested here happen before any worker starts)."""
    from v360.pipeline.cli.build import build_main

    monkeypatch.chdir(tmp)
    capsys.readouterr()
    rc = build_main(["--buildings", "list.txt", "--out", "out/s.zarr", "--workers", "0",
                     "--data-root", f"synthetic={tmp / 'src'}", *args])
    return rc, capsys.readouterr().err


@pytest.fixture(scope="module")
def probe():
    return devices.probe_in_subprocess()


@pytest.mark.blender
def test_probe_reports_blender_and_the_cpu(probe):
    assert probe["blender"].startswith("5.") and probe["devices"]["cpu"]
    assert set(probe["compiled"]) <= set(GPU_BACKENDS)
    assert all(isinstance(n, str) for names in probe["devices"].values() for n in names)


@pytest.mark.blender
def test_missing_backend_is_a_status_2_error_at_start_up(tmp_path, probe, capsys, monkeypatch):
    """On a machine without CUDA (this one), render.device = cuda stops the run before any store
    work, with status 2, naming the backends Blender reports; a dry run says the same."""
    missing = next((b for b in ("cuda", *GPU_BACKENDS) if not probe["devices"].get(b)), None)
    if missing is None:
        pytest.skip(f"every GPU backend has a device here ({devices.describe(probe)})")
    (tmp_path / "list.txt").write_text("synthetic/box_room\n")
    expected = (f"v360: error: render.device = '{missing}': Blender {probe['blender']} finds no "
                f"{GPU_BACKENDS[missing]} device on this machine; it reports: {devices.describe(probe)}")
    rc, err = _build(tmp_path, capsys, monkeypatch, "--set", f"render.device={missing}")  # a real probe
    assert rc == 2 and expected in err, err
    monkeypatch.setattr(devices, "probe_in_subprocess", lambda *a, **k: probe)  # the same machine, asked once
    rc, err = _build(tmp_path, capsys, monkeypatch, "--set", f"render.device={missing}", "--dry-run")
    assert rc == 2 and expected in err, err
    assert not (tmp_path / "out").exists() and not (tmp_path / "src").exists()  # nothing was touched


def test_bad_gpu_ids_is_a_status_2_error_naming_the_key(tmp_path, capsys, monkeypatch):
    (tmp_path / "list.txt").write_text("synthetic/box_room\n")
    rc, err = _build(tmp_path, capsys, monkeypatch, "--set", "render.gpu_ids=[0, 0]", "--set", "render.device=auto")
    assert rc == 2 and "render.gpu_ids = [0, 0]: must be distinct indices >= 0" in err, err
    assert not (tmp_path / "out").exists()


def test_dry_run_says_the_device_and_that_it_is_not_keyed(tmp_path, capsys, monkeypatch):
    """auto on a (described) machine with two NVIDIA GPUs: said once, and the dry run names the device."""
    monkeypatch.setattr(devices, "probe_in_subprocess", lambda *a, **k: TWO_NVIDIA)
    (tmp_path / "list.txt").write_text("synthetic/box_room\n")
    from v360.pipeline.cli.build import build_main

    monkeypatch.chdir(tmp_path)
    rc = build_main(["--buildings", "list.txt", "--out", "out/s.zarr", "--data-root", f"synthetic={tmp_path / 'src'}",
                     "--set", "render.device=auto", "--dry-run"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert err.count("v360: note: render.device = 'auto': rendering with optix on 2 device(s): GPU A, GPU B") == 1
    assert "render device: optix: GPU A, GPU B\n" in out and devices.SIGNIFICANCE in out
    assert not (tmp_path / "out").exists()
