"""The data set registry: real scans that installable packages ship (mitsuba_trilinear.data.scans)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mitsuba")
pytest.importorskip("mitsuba_trilinear")

from mitsuba_trilinear.cache import SharedCache  # noqa: E402
from mitsuba_trilinear.data import scans as datasets  # noqa: E402
from mitsuba_trilinear.analysis.summary import suggest_iso_values  # noqa: E402


def _load_or_skip(name: str):
    try:
        return datasets.load(name)
    except datasets.DatasetUnavailable as exc:
        pytest.skip(str(exc))  # the message names the install command


def test_registry_names_and_entries():
    assert datasets.NAMES == ("stent", "mni152", "mni152_gm", "mni152_wm", "ch2", "ch2bet")
    for name in datasets.NAMES:
        entry = datasets.get(name)
        assert entry.name == name and entry.iso and entry.licence
        assert entry.install.startswith(("pip install ", "apt-get install "))
    assert datasets.get("mni152").install == 'pip install "mitsuba-trilinear[data]"'
    assert datasets.get("ch2").install == "apt-get install mricron-data"
    with pytest.raises(ValueError, match=r"unknown data set 'head'; known: stent, mni152, mni152_gm, mni152_wm, ch2, ch2bet"):
        datasets.load("head")


@pytest.mark.parametrize("name", datasets.NAMES)
def test_dataset_matches_its_registry_entry(name):
    vol = _load_or_skip(name)
    entry = datasets.get(name)
    nz, ny, nx = vol.values.shape
    assert (nx, ny, nz) == entry.dims
    assert vol.spacing == entry.spacing
    assert datasets.path(name).is_file() and datasets.available(name)
    lo, hi = float(vol.values.min()), float(vol.values.max())
    for surface, iso in entry.iso.items():
        above = float((vol.values > iso).mean())
        # each suggested surface is a real part of the scan, neither empty nor everything
        assert lo < iso < hi and 0.001 < above < 0.5, (surface, iso, above)
    # shapes naming one data set share one read-only Volume
    assert datasets.load(name) is vol and not vol.values.flags.writeable


def test_stent_values():
    vol = _load_or_skip("stent")
    assert datasets.path("stent").name == "stent_vol.ssdf"
    assert vol.offset == (0.0, 0.0, 0.0) and not vol.placed  # the file records no placement
    steps = vol.values / 62.5
    assert float(vol.values.min()) == 0.0 and float(vol.values.max()) == 2000.0
    np.testing.assert_array_equal(steps, np.round(steps))  # stored uint8 times colorscale
    # the metal: a thin wire frame, well under 1 % of the samples
    assert 0.001 < float((vol.values > datasets.STENT_ISO).mean()) < 0.01


@pytest.mark.parametrize("name, offset, top", [
    ("mni152", (-98.0, -134.0, -72.0), 255.0),
    ("mni152_gm", (-98.0, -134.0, -72.0), 255.0),
    ("mni152_wm", (-98.0, -134.0, -72.0), 255.0),
    ("ch2", (-90.0, -125.0, -71.0), 254.0),
    ("ch2bet", (-90.0, -125.0, -71.0), 133.0),
])
def test_nifti_placement_and_values(name, offset, top):
    vol = _load_or_skip(name)
    assert vol.offset == offset and vol.placed and vol.axis_aligned  # the affine: 1 mm RAS
    assert float(vol.values.min()) == 0.0 and float(vol.values.max()) == top


def test_mni152_iso_values_near_otsu():
    vol = _load_or_skip("mni152")
    brain, white = suggest_iso_values(vol.values)  # 74.7 and 176.3
    iso = datasets.get("mni152").iso
    assert abs(iso["brain"] - brain) < 5 and abs(iso["white_matter"] - white) < 10


def test_ch2_skin_is_the_outermost_surface_and_the_brain_lies_inside():
    head = _load_or_skip("ch2").values
    brain = _load_or_skip("ch2bet").values
    skin_iso = datasets.get("ch2").iso["skin"]
    brain_iso = datasets.get("ch2bet").iso["brain"]
    # along the rows of the middle axial slice, the skin iso value is crossed
    # within 3 mm of the first sample that holds anything at all (rows that
    # only graze the head, e.g. through an ear, may take longer)
    rows = head[head.shape[0] // 2]
    rows = rows[np.any(rows > skin_iso, axis=1)]
    depth = np.argmax(rows > skin_iso, axis=1) - np.argmax(rows > 0, axis=1)
    assert len(rows) > 150 and np.median(depth) <= 2 and np.percentile(depth, 90) <= 3
    # the brain is the extracted part of the same scan, and well inside the skin
    inside = brain > 0
    np.testing.assert_array_equal(brain[inside], head[inside])
    skin_box = np.argwhere(head > skin_iso)
    brain_box = np.argwhere(brain > brain_iso)
    assert np.all(brain_box.min(0)[1:] - skin_box.min(0)[1:] >= 8)  # y, x: scalp and skull, front and side
    assert np.all(skin_box.max(0) - brain_box.max(0) >= 8)


# --------------------------------------------------------------------------
# Missing packages: one clear error naming the install command
# --------------------------------------------------------------------------


@pytest.mark.parametrize("name, package", [("stent", "visvis"), ("mni152", "nilearn")])
def test_missing_pip_package(name, package, monkeypatch):
    real = datasets._package_dir
    monkeypatch.setattr(datasets, "_package_dir", lambda p: None if p == package else real(p))
    with pytest.raises(datasets.DatasetUnavailable) as info:
        datasets.load(name)
    message = str(info.value)
    assert f"data set {name!r}" in message and f"{package} is not installed" in message
    assert message.endswith('install it: pip install "mitsuba-trilinear[data]"')
    assert "\n" not in message
    assert not datasets.available(name)


def test_package_without_the_file(monkeypatch, tmp_path):
    monkeypatch.setattr(datasets, "_package_dir", lambda p: tmp_path)
    with pytest.raises(datasets.DatasetUnavailable, match=r"stent_vol.ssdf is missing from the installed visvis"):
        datasets.path("stent")


@pytest.mark.parametrize("name", ["ch2", "ch2bet"])
def test_missing_apt_package(name, monkeypatch, tmp_path):
    monkeypatch.setattr(datasets, "MRICRON_TEMPLATES", tmp_path / "none")
    with pytest.raises(datasets.DatasetUnavailable) as info:
        datasets.load(name)
    message = str(info.value)
    assert "Debian/Ubuntu package mricron-data" in message and f"{name}.nii.gz not found" in message
    assert message.endswith("install it: apt-get install mricron-data")


def test_missing_nifti_reader(monkeypatch):
    if not datasets.available("ch2"):
        pytest.skip(datasets.get("ch2").install)
    real = datasets._has_module
    monkeypatch.setattr(datasets, "_has_module", lambda m: False if m == "nibabel" else real(m))
    monkeypatch.setattr(datasets, "_LOADED", SharedCache())  # nothing loaded yet
    with pytest.raises(datasets.DatasetUnavailable, match=r"needs nibabel: pip install \"mitsuba-trilinear\[nifti\]\""):
        datasets.load("ch2")


def test_unavailable_data_set_in_a_scene(monkeypatch):
    import mitsuba_trilinear as mt

    monkeypatch.setattr(datasets, "_package_dir", lambda p: None)
    scene = {"type": "scene", "s": {"type": "trilinear", "dataset": "stent", "iso": 800.0}}
    with pytest.raises(Exception, match=r"mitsuba-trilinear\[data\]"):
        mt.load_dict(scene)
