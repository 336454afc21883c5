"""Time series (issue 12 part 3): a 4-D NIfTI file, a list of files or a glob pattern loads as a
:class:`~mitsuba_trilinear.io.series.VolumeSeries`, read frame by frame when used; the
``trilinear`` shape shows one frame (``frame``, ``set_frame``, the ``<id>.frame`` parameter),
each frame rendering as a scene loaded from that frame's 3-D volume alone, with no kernel
compiled anew for a new frame."""

from __future__ import annotations

import json

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

nibabel = pytest.importorskip("nibabel")

import mitsuba_trilinear as mt  # noqa: E402
from mitsuba_trilinear import cli, data  # noqa: E402
from mitsuba_trilinear.io import series as series_module  # noqa: E402
from mitsuba_trilinear.plugins.base import iso_shapes  # noqa: E402
from mitsuba_trilinear.plugins.sources import volume_from_props  # noqa: E402
from mitsuba_trilinear.tet.build import cube_grid_tets  # noqa: E402
from tests.helpers.kernels import kernel_hashes  # noqa: E402
from tests.helpers.scenes import blob_scene  # noqa: E402

N = 12
FRAMES = 4
BASE = data.blobs("cube", N).values.astype(np.float32)
SPACING = 1.0 / (N - 1)  # the grid box is [0, 1]^3 in the files' own coordinates


def _frame_values(k: int) -> np.ndarray:
    """Frame ``k``: the blobs, growing and drifting from frame to frame ([z, y, x])."""
    return (BASE * np.float32(0.8 + 0.25 * k) + np.float32(0.02 * k) * np.arange(N, dtype=np.float32)).astype(np.float32)


def _write_nifti(path, frames, spacing=SPACING, offset=(0.0, 0.0, 0.0)):
    """A NIfTI file of ``frames`` ([z, y, x] arrays), 4-D if there are several; voxels [i, j, k]."""
    stack = np.stack([f.transpose(2, 1, 0) for f in frames], axis=-1)
    affine = np.diag([spacing, spacing, spacing, 1.0])
    affine[:3, 3] = offset
    nibabel.save(nibabel.Nifti1Image(stack if len(frames) > 1 else stack[..., 0], affine), str(path))
    return path


@pytest.fixture
def fmri(tmp_path):
    return _write_nifti(tmp_path / "fmri.nii.gz", [_frame_values(k) for k in range(FRAMES)])


class _Spy:
    """Counts the calls of a module function (the frame readers) and what they were asked."""

    def __init__(self, monkeypatch, name: str) -> None:
        self.calls: list = []
        original = getattr(series_module, name)

        def spy(*args):
            self.calls.append(args)
            return original(*args)

        monkeypatch.setattr(series_module, name, spy)


def _scene(shape: dict) -> mi.Scene:
    return blob_scene({"type": "trilinear", "iso": 0.4, "bsdf": {"type": "diffuse"}, **shape})


def _render(scene: mi.Scene) -> np.ndarray:
    return np.array(mt.render(scene, spp=4, seed=3))


# -- loading ------------------------------------------------------------------
def test_4d_nifti_is_a_series_read_frame_by_frame(fmri, monkeypatch):
    reads = _Spy(monkeypatch, "_read_nifti_frame")
    series = mt.load_series(fmri)
    assert isinstance(series, mt.VolumeSeries) and len(series) == FRAMES
    assert series.shape == (N, N, N) and series.resolution == (N, N, N)
    assert reads.calls == [] and series.cached_frames == ()  # the header only
    one = mt.load_volume(fmri, volume=2)
    np.testing.assert_allclose(series.spacing, one.spacing)
    np.testing.assert_array_equal(series.offset, one.offset)
    np.testing.assert_allclose(series.grid_to_world, one.grid_to_world)
    assert series.placed and series.source == str(fmri)
    frame = series.frame(2)
    assert [call[-1] for call in reads.calls] == [2] and series.cached_frames == (2,)
    np.testing.assert_array_equal(frame.values, one.values)
    np.testing.assert_array_equal(frame.grid_to_world, one.grid_to_world)
    assert not frame.values.flags.writeable
    assert series.frame(2) is frame and len(reads.calls) == 1  # read once
    assert "volume 2" in frame.source and series.sources[2] == frame.source
    # the same file again: the same series, while it lives
    assert mt.load_series(fmri) is series


def test_frames_in_memory_stay_few(fmri, monkeypatch):
    series = mt.load_series(fmri)
    for k in range(FRAMES):
        np.testing.assert_array_equal(series.frame(k).values, mt.load_volume(fmri, volume=k).values)
    # nothing else holds them: only the last two read stay (cache_frames=2)
    assert series.cached_frames == (FRAMES - 2, FRAMES - 1)
    held = series.frame(0)  # a frame in use elsewhere stays, and is the same object
    for k in range(1, FRAMES):
        series.frame(k)
    assert 0 in series.cached_frames and series.frame(0) is held


def test_uncompressed_nifti_frames_are_memory_mapped(tmp_path):
    path = _write_nifti(tmp_path / "fmri.nii", [_frame_values(k) for k in range(FRAMES)])
    series = mt.load_series(path)
    image = series_module._nifti_image(path)
    assert image.dataobj.is_proxy and isinstance(image.dataobj.get_unscaled(), np.memmap)
    np.testing.assert_array_equal(series.frame(3).values, mt.load_volume(path, volume=3).values)


def test_file_list_and_glob_in_natural_order(tmp_path, monkeypatch):
    folder = tmp_path / "frames"
    folder.mkdir()
    order = [2, 10, 1]  # written out of order; t_10 sorts after t_2 (natural order)
    for k in order:
        np.save(folder / f"t_{k}.npy", _frame_values(k))
    reads = _Spy(monkeypatch, "_read_file")
    by_glob = mt.load_series(str(folder / "t_*.npy"), spacing=0.5)
    assert [p.rsplit("/", 1)[-1] for p in by_glob.sources] == ["t_1.npy", "t_2.npy", "t_10.npy"]
    assert reads.calls == []  # .npy headers only
    assert by_glob.spacing == (0.5, 0.5, 0.5) and by_glob.placed
    np.testing.assert_array_equal(by_glob.frame(2).values, _frame_values(10))
    assert len(reads.calls) == 1
    listed = mt.load_series([folder / "t_2.npy", folder / "t_1.npy"])
    assert len(listed) == 2 and not listed.placed
    np.testing.assert_array_equal(listed.frame(0).values, _frame_values(2))
    # a frame file is the Volume a scene naming that file alone gets (one device copy)
    assert listed.frame(1) is mt.load_volume(folder / "t_1.npy")


def test_series_of_nifti_files_checks_headers_only(tmp_path, monkeypatch):
    paths = [_write_nifti(tmp_path / f"v{k}.nii.gz", [_frame_values(k)]) for k in range(3)]
    reads = _Spy(monkeypatch, "_read_file")
    series = mt.load_series(str(tmp_path / "v?.nii.gz"))
    assert len(series) == 3 and reads.calls == [] and series.placed
    np.testing.assert_array_equal(series.frame(1).values, mt.load_volume(paths[1]).values)


def test_a_frame_file_changed_since_loading_is_refused_when_read(tmp_path):
    for k in range(2):
        np.save(tmp_path / f"t{k}.npy", _frame_values(k))
    series = mt.load_series(str(tmp_path / "t*.npy"))
    np.save(tmp_path / "t1.npy", _frame_values(1)[:-1])
    with pytest.raises(mt.VolumeFileError, match=r"t1\.npy: frame 1 of .*t\*\.npy has shape \(nz, ny, nx\) "
                                                 r"\(11, 12, 12\), expected \(12, 12, 12\)$"):
        series.frame(1)
    np.testing.assert_array_equal(series.frame(0).values, _frame_values(0))


def test_from_volumes():
    volumes = [mt.Volume(_frame_values(k), spacing=0.2) for k in range(3)]
    series = mt.VolumeSeries.from_volumes(volumes, source="simulation")
    assert len(series) == 3 and series.frame(1) is volumes[1] and series.spacing == (0.2, 0.2, 0.2)
    assert repr(series) == f"VolumeSeries('simulation', 3 frames of {N}x{N}x{N})"
    with pytest.raises(ValueError, match=r"^simulation frame 1 \(values\): shape \(nz, ny, nx\) \(12, 12, 11\), "
                                         r"unlike \(12, 12, 12\) of frame 0"):
        mt.VolumeSeries.from_volumes([volumes[0], mt.Volume(_frame_values(1)[..., :-1], spacing=0.2)],
                                     source="simulation")


@pytest.mark.parametrize("second, message", [
    (lambda p: np.save(p / "b.npy", _frame_values(1)[:, :, :-1]),
     r"b\.npy: shape \(nz, ny, nx\) \(12, 12, 11\), unlike \(12, 12, 12\) of .*a\.npy; the frames of a series need"),
    (lambda p: _write_nifti(p / "b.nii", [_frame_values(1)], spacing=2 * SPACING),
     r"b\.nii: spacing \(0\.18.*\), unlike \(0\.09.*\) of .*a\.nii"),
    (lambda p: _write_nifti(p / "b.nii", [_frame_values(1)], offset=(0, 0, 1)),
     r"b\.nii: offset \(0\.0, 0\.0, 1\.0\), unlike \(0\.0, 0\.0, 0\.0\) of .*a\.nii"),
])
def test_frames_that_differ_name_the_file_and_how(tmp_path, second, message):
    if "nii" in message:
        _write_nifti(tmp_path / "a.nii", [_frame_values(0)])
    else:
        np.save(tmp_path / "a.npy", _frame_values(0))
    second(tmp_path)
    with pytest.raises(mt.VolumeFileError, match=message) as info:
        mt.load_series(sorted(str(p) for p in tmp_path.iterdir()))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("source, options, message", [
    ("{dir}/none_*.npy", {}, r"none_\*\.npy: no file matches this pattern$"),
    ([], {}, r"^series: expected at least one file, got an empty list$"),
    (["{dir}/fmri.nii.gz"], {"volume": 1}, None),  # one file with volume=: a one-frame series
    (["{dir}/fmri.nii.gz", "{dir}/fmri.nii.gz"], {"volume": 1}, r"volume= picks one volume of one file"),
    (["{dir}/fmri.nii.gz", "{dir}/fmri.nii.gz"], {}, r"fmri\.nii\.gz: 4-D data of shape \(12, 12, 12, 4\); each file "
                                                     r"of a series must hold one 3-D volume$"),
    (["{dir}/missing.npy"], {}, r"missing\.npy: no such file$"),
])
def test_bad_series_sources(tmp_path, fmri, source, options, message):
    source = [s.format(dir=tmp_path) for s in source] if isinstance(source, list) else source.format(dir=tmp_path)
    if message is None:
        series = mt.load_series(source, **options)
        assert len(series) == 1
        np.testing.assert_array_equal(series.frame(0).values, mt.load_volume(fmri, volume=1).values)
        return
    with pytest.raises(ValueError, match=message) as info:
        mt.load_series(source, **options)
    assert "\n" not in str(info.value)


def test_4d_data_where_one_volume_is_required(fmri):
    with pytest.raises(mt.VolumeFileError, match=r"4-D file with 4 volumes; choose one with volume= \(0\.\.3\), "
                                                 r"or load it as a series \(mitsuba_trilinear\.load_series\)$"):
        mt.load_volume(fmri)
    props = mi.Properties("colormap")
    props["filename"] = str(fmri)
    with pytest.raises(ValueError, match=r"^colormap texture 'c': .*fmri\.nii\.gz is a series of 4 volumes; this "
                                         r"plugin takes one 3-D volume \('volume' picks one of a 4-D NIfTI file\)$"):
        volume_from_props(props, "colormap texture 'c'")
    props["volume"] = 3
    volume, placed = volume_from_props(props, "colormap texture 'c'")
    assert placed and volume is mt.load_volume(fmri, volume=3)


# -- the trilinear shape ------------------------------------------------------
def test_each_frame_renders_as_its_own_volume(fmri, monkeypatch):
    reads = _Spy(monkeypatch, "_read_nifti_frame")
    scene = _scene({"filename": str(fmri), "frame": 1})
    (shape,) = iso_shapes(scene)
    assert [call[-1] for call in reads.calls] == [1]  # only the frame shown is read
    assert (shape.frame_count, shape.frame) == (FRAMES, 1) and isinstance(shape.series, mt.VolumeSeries)
    renders = []
    for k in (1, 3, 0, 2):
        if k != 1:
            shape.set_frame(k)
        assert shape.frame == k
        image = _render(scene)
        np.testing.assert_array_equal(image, _render(_scene({"filename": str(fmri), "volume": k})))
        np.testing.assert_array_equal(image, _render(_scene({"filename": str(fmri), "frame": k})))
        renders.append(image)
    assert not any(np.array_equal(renders[0], r) for r in renders[1:])  # the frames differ
    assert sorted({call[-1] for call in reads.calls}) == list(range(FRAMES))


def test_glob_in_scene_xml_resolves_against_the_scene_folder(tmp_path, monkeypatch):
    (tmp_path / "frames").mkdir()
    for k in range(3):
        np.save(tmp_path / "frames" / f"t{k}.npy", _frame_values(k))
    xml = """<scene version="3.0.0">
    <default name="frame" value="0"/>
    <integrator type="iso_path"><integer name="max_depth" value="3"/></integrator>
    <sensor type="perspective">
        <transform name="to_world"><lookat origin="2.2, 1.6, 2.6" target="0.5, 0.5, 0.5" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="24"/><integer name="height" value="24"/>
            <rfilter type="box"/></film>
    </sensor>
    <emitter type="constant"/>
    <shape type="trilinear" id="blob">
        <string name="filename" value="{filename}"/>
        {frame}
        <float name="iso" value="0.4"/>
        <bsdf type="diffuse"/>
    </shape>
</scene>"""
    (tmp_path / "series.xml").write_text(xml.format(filename="frames/t*.npy",
                                                    frame='<integer name="frame" value="$frame"/>'))
    monkeypatch.chdir(tmp_path.parent)  # the pattern is relative to the scene file, not the cwd
    scene = mt.load_file(tmp_path / "series.xml", frame=2)
    (shape,) = iso_shapes(scene)
    assert (shape.frame_count, shape.frame) == (3, 2)
    for k in (2, 0):
        shape.set_frame(k)
        (tmp_path / f"one{k}.xml").write_text(xml.format(filename=f"frames/t{k}.npy", frame=""))
        np.testing.assert_array_equal(_render(scene), _render(mt.load_file(tmp_path / f"one{k}.xml")))
    (tmp_path / "none.xml").write_text(xml.format(filename="frames/x*.npy", frame=""))
    with pytest.raises(RuntimeError, match=r"frames/x\*\.npy: no file matches this pattern \(looked in .*\)"):
        mt.load_file(tmp_path / "none.xml")


def test_a_new_frame_recompiles_nothing(fmri):
    scene = _scene({"filename": str(fmri)})
    (shape,) = iso_shapes(scene)
    params = mi.traverse(scene)
    first = kernel_hashes(lambda: (shape.set_frame(1), _render(scene)))
    # another frame, through the shape and through the parameter: the same kernels
    assert kernel_hashes(lambda: (shape.set_frame(2), _render(scene))) <= first
    params["blob.frame"] = 3
    assert kernel_hashes(lambda: (params.update(), _render(scene))) <= first
    assert shape.frame == 3
    # the occupied bricks differ from frame to frame and with the iso value: still the same kernels
    assert shape.isosurface.occupied_bricks != mt.Isosurface(shape.series.frame(1), 0.4).occupied_bricks
    assert kernel_hashes(lambda: (shape.set_iso(0.7), _render(scene))) <= first


def test_frame_parameter(fmri):
    scene = _scene({"filename": str(fmri)})
    (shape,) = iso_shapes(scene)
    params = mi.traverse(scene)
    value = params["blob.frame"]
    assert isinstance(value, mi.Int32) and dr.width(value) == 1 and int(value[0]) == 0
    assert params.flags("blob.frame") & mi.ParamFlags.NonDifferentiable
    np.testing.assert_array_equal(np.array(params["blob.data"]), _frame_values(0))
    params["blob.frame"] = 2
    params.update()
    assert shape.frame == 2
    np.testing.assert_array_equal(np.array(params["blob.data"]), _frame_values(2))  # the frame shown
    np.testing.assert_array_equal(_render(scene), _render(_scene({"filename": str(fmri), "volume": 2})))
    shape.set_frame(1)  # the Python API shows in the parameters
    for p in (params, mi.traverse(scene)):
        assert int(p["blob.frame"][0]) == 1
        np.testing.assert_array_equal(np.array(p["blob.data"]), _frame_values(1))
    # frame and data in one update: the data replace that frame's samples
    params["blob.frame"] = 3
    params["blob.data"] = mi.TensorXf(_frame_values(0) * np.float32(1.1))
    params.update()
    assert shape.frame == 3
    np.testing.assert_array_equal(_render(scene), _render(_scene({"data": mt.Volume(
        _frame_values(0) * np.float32(1.1), spacing=SPACING, placed=True)})))


@pytest.mark.parametrize("value, message", [
    (7, r"expected a frame index in 0\.\.3 \(4 frames\), got 7$"),
    (-1, r"expected a frame index in 0\.\.3 \(4 frames\), got -1$"),
    (mi.Int32(1, 2), r"expected one value, got 2$"),
])
def test_bad_frame_parameter_changes_nothing(fmri, value, message):
    scene = _scene({"filename": str(fmri), "frame": 1})
    (shape,) = iso_shapes(scene)
    before = _render(scene)
    params = mi.traverse(scene)
    params["blob.iso"] = 0.3  # a good change in the same update
    params["blob.frame"] = value
    with pytest.raises(ValueError, match=r"^trilinear shape 'blob' parameter 'frame': " + message) as info:
        params.update()
    assert "\n" not in str(info.value)
    assert shape.frame == 1 and shape.iso == pytest.approx(0.4)
    assert int(params["blob.frame"][0]) == 1 and float(params["blob.iso"][0]) == pytest.approx(0.4)
    np.testing.assert_array_equal(_render(scene), before)
    params.update()  # Mitsuba still holds the keys as changed: the restored values apply again
    np.testing.assert_array_equal(_render(scene), before)


def test_bad_frame_at_load_and_in_set_frame(fmri, tmp_path):
    with pytest.raises(RuntimeError, match=r"ValueError: trilinear shape 'blob' parameter 'frame': expected a frame "
                                           r"index in 0\.\.3 \(4 frames\), got 4"):
        _scene({"filename": str(fmri), "frame": 4})
    np.save(tmp_path / "one.npy", _frame_values(0))
    with pytest.raises(RuntimeError, match=r"parameter 'frame': expected a frame index in 0\.\.0 \(1 frame\), got 1"):
        _scene({"filename": str(tmp_path / "one.npy"), "frame": 1})
    scene = _scene({"filename": str(fmri), "frame": 2})
    (shape,) = iso_shapes(scene)
    before = _render(scene)
    for bad in (4, -1, 1.5, "1"):
        with pytest.raises(ValueError, match=r"^trilinear shape 'blob' parameter 'frame': expected a frame index in "
                                             r"0\.\.3 \(4 frames\), got "):
            shape.set_frame(bad)
    assert shape.frame == 2
    np.testing.assert_array_equal(_render(scene), before)


def test_plain_volumes_and_tetrahedral_shapes_have_one_frame():
    scene = mt.load_dict({"type": "scene",
                          "a": {"type": "trilinear", "data": _frame_values(0), "iso": 0.4},
                          "b": {"type": "tetrahedral", "mesh": cube_grid_tets(data.blobs("cube", 6).values), "iso": 0.4}},
                         optimize=False)
    for shape in iso_shapes(scene):
        assert (shape.frame_count, shape.frame) == (1, 0)
        shape.set_frame(0)
        with pytest.raises(ValueError, match=rf"^{shape.KIND} shape '{shape.shape_id}' parameter 'frame': expected a "
                                             r"frame index in 0\.\.0 \(1 frame\), got 1$"):
            shape.set_frame(1)
    params = mi.traverse(scene)
    assert int(params["a.frame"][0]) == 0 and "b.frame" not in params.keys()


def test_load_dict_takes_a_series_and_shapes_share_frames(fmri, monkeypatch):
    series = mt.load_series(fmri)
    reads = _Spy(monkeypatch, "_read_nifti_frame")
    scene = mt.load_dict({"type": "scene",
                          "a": {"type": "trilinear", "data": series, "iso": 0.4, "frame": 1},
                          "b": {"type": "trilinear", "data": series, "iso": 0.5, "frame": 2}}, optimize=False)
    a, b = sorted(iso_shapes(scene), key=lambda s: s.shape_id)
    assert (a.frame, b.frame) == (1, 2) and a.series is series is b.series
    b.set_frame(1)  # the frame a shows: one Volume, one device copy of its samples
    assert a.isosurface.volume is b.isosurface.volume
    assert a.isosurface.grid.values is b.isosurface.grid.values
    assert sorted(call[-1] for call in reads.calls) == [1, 2]
    np.testing.assert_array_equal(a.isosurface.volume.grid_to_world, mt.load_volume(fmri, volume=1).grid_to_world)


def test_info_shows_the_frames(fmri, tmp_path, capsys):
    assert cli.main(["info", str(fmri)]) == 0
    out = capsys.readouterr().out
    assert "frames      4 (a time series; the values below are those of frame 0)" in out
    assert f"samples     {N} x {N} x {N} (x, y, z)" in out
    assert cli.main(["info", str(fmri), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == FRAMES and info["max"] == pytest.approx(float(_frame_values(0).max()), rel=1e-6)
    assert cli.main(["info", str(fmri), "--volume", "3", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert "frames" not in info and info["max"] == pytest.approx(float(_frame_values(3).max()), rel=1e-6)
    for k in range(2):
        np.save(tmp_path / f"f{k}.npy", _frame_values(k))
    assert cli.main(["info", str(tmp_path / "f*.npy")]) == 0
    assert "frames      2 " in capsys.readouterr().out
    assert cli.main(["info", str(tmp_path / "g*.npy")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "g*.npy: no file matches this pattern" in err[0]
