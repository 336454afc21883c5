"""Damaged volume files: every loader gives a right Volume or a VolumeFileError naming the file.

Valid files are written by the test, then cut short, bytes flipped, 4-byte fields
overwritten with lies (lengths, dimensions), or the magic changed; whatever the
damage, ``mt.load_volume`` returns a Volume (of the shape the bytes still say) or
raises :class:`VolumeFileError` (a ``ValueError``) whose message names the file --
never another exception, and never memory in proportion to a lied-about size.
Hypothesis draws the damage (derandomized: the same cases on every run; set
``HYPOTHESIS_PROFILE=fuzz`` for many more).
"""

from __future__ import annotations

import gzip
import io
import os
import resource
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mitsuba_trilinear as mt
from mitsuba_trilinear.io import formats
from mitsuba_trilinear.io.errors import VolumeFileError

settings.register_profile("ci", max_examples=60, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
settings.register_profile("fuzz", max_examples=3000, deadline=None,
                          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

VALUES = (np.arange(5 * 6 * 7, dtype=np.float32).reshape(5, 6, 7) % 11) / 10.0


def _npy() -> bytes:
    buf = io.BytesIO()
    np.save(buf, VALUES)
    return buf.getvalue()


def _npz(compressed: bool) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, scan=VALUES)
    return buf.getvalue()


def _vol(tmp_path) -> bytes:
    path = tmp_path / "valid.vol"
    formats.write_vol(path, mt.Volume(VALUES, spacing=0.5))
    return path.read_bytes()


def _nifti(tmp_path, compressed: bool) -> bytes:
    nibabel = pytest.importorskip("nibabel")
    img = nibabel.Nifti1Image(np.asfortranarray(VALUES.transpose(2, 1, 0)), np.diag([0.5, 0.5, 0.5, 1.0]))
    path = tmp_path / ("valid.nii.gz" if compressed else "valid.nii")
    nibabel.save(img, str(path))
    return path.read_bytes()


FORMATS = {
    ".npy": (lambda tmp: _npy(), {}),
    ".npz": (lambda tmp: _npz(False), {}),
    ".npz (deflated)": (lambda tmp: _npz(True), {}),
    ".raw": (lambda tmp: VALUES.astype("<f4").tobytes(), {"dims": (7, 6, 5), "dtype": "float32"}),
    ".vol": (_vol, {}),
    ".nii": (lambda tmp: _nifti(tmp, False), {}),
    ".nii.gz": (lambda tmp: _nifti(tmp, True), {}),
}


def _suffix(name: str) -> str:
    return name.split(" ")[0]


def _damage(data: bytes, kind: str, where: float, value: int) -> bytes:
    """``data`` damaged: cut at, one byte changed at, or a 4-byte field overwritten at
    ``where`` (a fraction of the length, biased to the header), or the first bytes changed."""
    n = len(data)
    at = min(int(where * n), n - 1)
    if kind == "cut":
        return data[:at]
    if kind == "flip":
        return data[:at] + bytes([data[at] ^ (value & 0xFF or 1)]) + data[at + 1:]
    if kind == "lie":
        at = min(at, n - 4)
        return data[:at] + struct.pack("<I", value & 0xFFFFFFFF) + data[at + 4:]
    if kind == "magic":
        return bytes([value & 0xFF]) + data[1:]
    raise AssertionError(kind)


def _load_damaged(tmp_path, name: str, data: bytes):
    suffix = _suffix(name)
    path = tmp_path / f"damaged{suffix}"
    path.write_bytes(data)
    options = FORMATS[name][1]
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        volume = mt.load_volume(path, **options)
    except VolumeFileError as exc:
        assert str(path) in str(exc), str(exc)  # names the file
        assert "\n" not in str(exc).strip(), str(exc)  # one line
        volume = None
    grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024
    assert grown < 256 << 20, f"{grown} bytes for a {len(data)}-byte file"
    if volume is not None:
        assert volume.values.ndim == 3 and min(volume.values.shape) >= 2
    return volume


@pytest.mark.parametrize("array", [np.asfortranarray(VALUES), VALUES.astype(">f4"), VALUES.astype("<u2"),
                                   VALUES.astype("i1")], ids=["fortran", "big-endian", "uint16", "int8"])
def test_npy_layouts_and_types_load(tmp_path, array):
    path = tmp_path / "layout.npy"
    np.save(path, array)
    np.testing.assert_array_equal(mt.load_volume(path).values, array)
    np.savez(tmp_path / "layout.npz", scan=array)
    np.testing.assert_array_equal(mt.load_volume(tmp_path / "layout.npz").values, array)


@pytest.mark.parametrize("array, message", [
    (np.zeros((3, 3, 3), dtype=[("a", "<f4")]), "samples of type"),
    (np.zeros((3, 3, 3), "complex64"), "samples of type complex64"),
    (np.zeros((3, 3, 3), "U2"), "samples of type <U2"),
])
def test_npy_of_other_types_is_refused(tmp_path, array, message):
    path = tmp_path / "other.npy"
    np.save(path, array)
    with pytest.raises(VolumeFileError, match=f"other.npy: {message}"):
        mt.load_volume(path)


@pytest.mark.parametrize("name", list(FORMATS))
def test_valid_files_load(tmp_path, name):
    volume = _load_damaged(tmp_path, name, FORMATS[name][0](tmp_path))
    np.testing.assert_array_equal(np.asarray(volume.values, np.float32), VALUES)


@pytest.mark.parametrize("name", list(FORMATS))
@given(kind=st.sampled_from(["cut", "flip", "lie", "magic"]),
       where=st.one_of(st.floats(0.0, 0.05), st.floats(0.0, 1.0)),
       value=st.one_of(st.integers(0, 255), st.integers(0, 2**32 - 1), st.sampled_from([0, 1, 2**31 - 1, 2**32 - 1])))
def test_damaged_files_load_right_or_fail_clearly(tmp_path, name, kind, where, value):
    valid = FORMATS[name][0](tmp_path)
    _load_damaged(tmp_path, name, _damage(valid, kind, where, value))


@pytest.mark.parametrize("claim", [(10**6, 10**6, 10**6), (2**31, 2, 2), (3, 0, 3)])
def test_npy_header_claiming_huge_shapes_is_refused_without_allocating(tmp_path, claim):
    header = {"descr": "<f4", "fortran_order": False, "shape": claim}
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    for suffix in (".npy", ".npz"):
        path = tmp_path / f"liar{suffix}"
        body = buf.getvalue() + VALUES.tobytes()
        if suffix == ".npz":
            import zipfile

            with zipfile.ZipFile(path, "w") as z:
                z.writestr("scan.npy", body)
        else:
            path.write_bytes(body)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        with pytest.raises(VolumeFileError, match=r"liar\.np[yz].*: (truncated|extra bytes): its header claims shape"):
            mt.load_volume(path)
        assert (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024 < 64 << 20


def test_gzip_stream_cut_short(tmp_path):
    data = gzip.compress(_npy())
    path = tmp_path / "cut.nii.gz"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(VolumeFileError, match="cut.nii.gz"):
        mt.load_volume(path)


@pytest.mark.parametrize("damage", ["cut", "flip"])
def test_command_line_names_a_damaged_npz(tmp_path, capsys, damage):
    """The reported case: a truncated or byte-flipped .npz once gave 'File is not a zip file'."""
    from mitsuba_trilinear import cli

    data = _npz(False)
    path = tmp_path / "scan.npz"
    path.write_bytes(data[: len(data) // 2] if damage == "cut" else _damage(data, "flip", 60 / len(data), 0xFF))
    assert cli.main(["info", str(path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"mitsuba-trilinear: error: {path}: "), err


# -- DICOM series and tetrahedral mesh files ---------------------------------------------


def _dicom_series(folder) -> None:
    from tests.helpers.dicom import ct_slice

    folder.mkdir()
    pixels = (VALUES[0] * 100).astype(np.int16)
    for k in range(3):
        ct_slice(folder / f"slice{k}.dcm", float(k), pixels + k)


@given(slice_index=st.integers(0, 2), kind=st.sampled_from(["cut", "flip", "lie", "magic"]),
       where=st.one_of(st.floats(0.0, 0.3), st.floats(0.0, 1.0)), value=st.integers(0, 2**32 - 1))
@settings(max_examples=40)
def test_damaged_dicom_series_load_right_or_fail_clearly(tmp_path_factory, slice_index, kind, where, value):
    pytest.importorskip("pydicom")
    folder = tmp_path_factory.mktemp("dicom") / "series"
    _dicom_series(folder)
    damaged = folder / f"slice{slice_index}.dcm"
    damaged.write_bytes(_damage(damaged.read_bytes(), kind, where, value))
    try:
        volume = mt.load_volume(folder)
    except VolumeFileError as exc:
        assert str(folder) in str(exc) and "\n" not in str(exc), str(exc)
    else:
        assert volume.values.ndim == 3


def _tet_file(tmp_path, suffix: str) -> bytes:
    meshio = pytest.importorskip("meshio")
    points = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float)
    tets = np.array([[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7], [0, 5, 1, 7]])
    path = tmp_path / f"valid{suffix}"
    meshio.write(str(path), meshio.Mesh(points, [("tetra", tets)], point_data={"f": points.sum(axis=1)}))
    return path.read_bytes()


@pytest.mark.parametrize("suffix", [".vtu", ".vtk", ".msh"])
@given(kind=st.sampled_from(["cut", "flip", "lie", "magic"]),
       where=st.one_of(st.floats(0.0, 0.2), st.floats(0.0, 1.0)), value=st.integers(0, 2**32 - 1))
@settings(max_examples=40)
def test_damaged_mesh_files_load_right_or_fail_clearly(tmp_path_factory, suffix, kind, where, value):
    tmp = tmp_path_factory.mktemp("mesh")
    path = tmp / f"damaged{suffix}"
    path.write_bytes(_damage(_tet_file(tmp, suffix), kind, where, value))
    try:
        mesh = mt.load_tet_mesh(path)
    except ValueError as exc:  # TetMeshFileError, or TetMeshError on what the file holds
        assert str(path) in str(exc) and "\n" not in str(exc).strip(), f"{type(exc).__name__}: {exc}"
    else:
        assert mesh.tets.shape[1] == 4


@pytest.mark.parametrize("method", ["ZIP_BZIP2", "ZIP_LZMA"])
def test_npz_members_compressed_otherwise_load_or_fail_clearly(tmp_path, method):
    import zipfile

    path = tmp_path / "other.npz"
    with zipfile.ZipFile(path, "w", compression=getattr(zipfile, method)) as z:
        z.writestr("scan.npy", _npy())
    np.testing.assert_array_equal(mt.load_volume(path).values, VALUES)
    data = path.read_bytes()
    for at in range(40, len(data) - 30, 7):  # damage inside the compressed member
        path.write_bytes(data[:at] + bytes([data[at] ^ 0x5A]) + data[at + 1:])
        try:
            mt.load_volume(path)
        except VolumeFileError as exc:
            assert str(path) in str(exc) and "\n" not in str(exc)


# -- NIfTI 4-D series ----------------------------------------------------------------------

SERIES = np.stack([VALUES + k for k in range(3)])  # (t, z, y, x)


def _nifti_series(tmp_path, compressed: bool) -> bytes:
    nibabel = pytest.importorskip("nibabel")
    img = nibabel.Nifti1Image(np.asfortranarray(SERIES.transpose(3, 2, 1, 0)), np.diag([0.5, 0.5, 0.5, 1.0]))
    path = tmp_path / ("series.nii.gz" if compressed else "series.nii")
    nibabel.save(img, str(path))
    return path.read_bytes()


def _load_damaged_series(tmp_path, suffix: str, data: bytes):
    """Every frame of a damaged 4-D NIfTI file (frames are read lazily, so each is read), and
    one volume through ``load_volume(..., volume=1)``: right, or VolumeFileError naming the file."""
    path = tmp_path / f"damaged{suffix}"
    path.write_bytes(data)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    frames = one = None
    try:
        frames = [frame.values for frame in mt.load_series(path)]
    except VolumeFileError as exc:
        assert str(path) in str(exc) and "\n" not in str(exc).strip(), str(exc)
    try:
        one = mt.load_volume(path, volume=1).values
    except VolumeFileError as exc:
        assert str(path) in str(exc) and "\n" not in str(exc).strip(), str(exc)
    grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024
    assert grown < 256 << 20, f"{grown} bytes for a {len(data)}-byte file"
    if frames is not None:
        assert len(frames) >= 2 and all(f.ndim == 3 and f.shape == frames[0].shape for f in frames)
    return frames, one


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_valid_nifti_series_loads(tmp_path, suffix):
    frames, one = _load_damaged_series(tmp_path, suffix, _nifti_series(tmp_path, suffix == ".nii.gz"))
    np.testing.assert_array_equal(np.asarray(frames, np.float32), SERIES)
    np.testing.assert_array_equal(np.asarray(one, np.float32), SERIES[1])


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
@given(kind=st.sampled_from(["cut", "flip", "lie", "magic"]),
       where=st.one_of(st.floats(0.0, 0.05), st.floats(0.0, 1.0)),
       value=st.one_of(st.integers(0, 255), st.integers(0, 2**32 - 1), st.sampled_from([0, 1, 2**31 - 1, 2**32 - 1])))
def test_damaged_nifti_series_load_right_or_fail_clearly(tmp_path, suffix, kind, where, value):
    valid = _nifti_series(tmp_path, suffix == ".nii.gz")
    _load_damaged_series(tmp_path, suffix, _damage(valid, kind, where, value))


@pytest.mark.parametrize("dim", [1, 2, 3, 4])
def test_nifti_series_header_with_an_empty_axis_is_refused(tmp_path, dim):
    # found by the fuzz profile: dim[k] = 0 made the first frame raise a bare ValueError
    data = bytearray(_nifti_series(tmp_path, False))
    struct.pack_into("<h", data, 40 + 2 * dim, 0)  # the header's dim[1..4] are int16 at offsets 42..48
    path = tmp_path / "empty_axis.nii"
    path.write_bytes(bytes(data))
    with pytest.raises(VolumeFileError, match="empty_axis.nii"):
        list(mt.load_series(path))
