"""Scene loading (integrator mapping, XML rewriting) and the example scenes in ``scenes/``."""

from __future__ import annotations

import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba")
mt = pytest.importorskip("mitsuba_trilinear")

from mitsuba_trilinear import data  # noqa: E402
from mitsuba_trilinear.examples import demo  # noqa: E402
from mitsuba_trilinear import scene as msc  # noqa: E402
from mitsuba_trilinear.io.images import film_channels  # noqa: E402
from mitsuba_trilinear.plugins.base import iso_shapes  # noqa: E402

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def _tiny_volume(n: int = 12) -> np.ndarray:
    """One blob ``exp(-4 |p|^2)`` on [-1, 1]^3; at iso 0.4 a ball of radius ~0.48."""
    axis = np.linspace(-1.0, 1.0, n)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    return np.exp(-4.0 * (x**2 + y**2 + z**2)).astype(np.float32)


def _tiny_dict(integrator: dict | None = None, **shape) -> dict:
    """A small scene: one trilinear shape in front of a camera, a constant light."""
    d = {
        "type": "scene",
        "sensor": {
            "type": "perspective",
            "fov": 25,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": 12, "height": 10, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 2},
        },
        "blob": {
            "type": "trilinear",
            "data": _tiny_volume(),
            "iso": 0.4,
            "to_world": mi.ScalarTransform4f().translate([-1, -1, -1]).scale(2),
            **shape,
        },
        "light": {"type": "constant"},
    }
    if integrator is not None:
        d["integrator"] = integrator
    return d


def _integrator_plugin(scene) -> str:
    return msc.integrator_name(scene.integrator())


def _substitutions(record) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, msc.IntegratorSubstitution)]


# --------------------------------------------------------------------------
# Dictionary scenes
# --------------------------------------------------------------------------


def test_load_dict_without_integrator_gets_iso_path():
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        scene = mt.load_dict(_tiny_dict())
    assert _integrator_plugin(scene) == "iso_path"
    assert not _substitutions(record)  # nothing was replaced, so no notice


@pytest.mark.parametrize("builtin, ours", [("path", "iso_path"), ("direct", "iso_direct"), ("prb", "iso_prb"),
                                           ("prb_projective", "iso_prb_projective")])
def test_load_dict_replaces_builtin_integrator_with_notice(builtin, ours):
    with pytest.warns(msc.IntegratorSubstitution, match=rf"'{builtin}' replaced by '{ours}'"):
        scene = mt.load_dict(_tiny_dict({"type": builtin}))
    assert _integrator_plugin(scene) == ours


def test_load_dict_keeps_parameters_of_replaced_integrator():
    # iso_path with max_depth=1 sees only emitters: the blob (not an emitter) renders black
    with pytest.warns(msc.IntegratorSubstitution):
        scene = mt.load_dict(_tiny_dict({"type": "path", "max_depth": 1}))
    image = np.asarray(mt.render(scene, spp=2))
    assert image.shape == (10, 12, 3)
    # max_depth=1 shows emitters only: the ball in the middle is black, the sky around it is not
    assert np.all(image[4:6, 5:7] == 0.0)
    assert image[0, 0].min() > 0.5
    with pytest.warns(msc.IntegratorSubstitution):
        lit = mt.load_dict(_tiny_dict({"type": "path", "max_depth": 3}))
    assert np.asarray(mt.render(lit, spp=2))[4:6, 5:7].min() > 0.05


def test_load_dict_replaces_aov_and_its_nested_integrator():
    d = _tiny_dict({"type": "aov", "aovs": "dd:depth,nn:sh_normal", "img": {"type": "path", "max_depth": 3}})
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        scene = mt.load_dict(d)
    notes = _substitutions(record)
    assert any("'aov' replaced by 'iso_aov'" in n for n in notes)
    assert any("'path'" in n and "nested in 'aov'" in n for n in notes)
    assert _integrator_plugin(scene) == "iso_aov"
    mt.render(scene, spp=1)
    names = list(film_channels(scene.sensors()[0].film()))
    assert names[:3] == ["R", "G", "B"] and "dd.T" in names and "nn.X" in names
    # the input dict is not modified
    assert d["integrator"]["type"] == "aov" and d["integrator"]["img"]["type"] == "path"


@pytest.mark.parametrize("kind", ["ptracer", "prb_basic", "depth", "moment"])
def test_load_dict_refuses_integrators_that_cannot_see_isosurfaces(kind):
    with pytest.raises(msc.IsoIntegratorError, match=rf"integrator '{kind}'.*cannot see trilinear"):
        mt.load_dict(_tiny_dict({"type": kind}))


def test_load_dict_refuses_unsupported_integrator_nested_in_aov():
    with pytest.raises(msc.IsoIntegratorError, match=r"'ptracer'.*nested in 'aov'"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", msc.IntegratorSubstitution)
            mt.load_dict(_tiny_dict({"type": "aov", "aovs": "dd:depth", "x": {"type": "ptracer"}}))


def test_load_dict_integrator_under_another_key_is_found():
    d = _tiny_dict()
    d["my_integrator"] = {"type": "ptracer"}
    with pytest.raises(msc.IsoIntegratorError, match=r"'ptracer' \(scene entry 'my_integrator'\)"):
        mt.load_dict(d)


@pytest.mark.parametrize("kind", ["trilinear", "tetrahedral"])
def test_load_dict_sees_isosurface_shapes_loaded_beforehand(kind):
    """A shape object (loaded on its own) in a scene dict counts like its dict entry:
    recognised by IS_ISOSURFACE, so a built-in integrator is replaced, or iso_path added."""
    if kind == "trilinear":
        shape = mt.load_dict(_tiny_dict()["blob"])
    else:
        mesh = mt.cube_grid_tets(_tiny_volume(), spacing=(2 / 11,) * 3, offset=(-1.0,) * 3)
        shape = mt.load_dict({"type": "tetrahedral", "mesh": mesh, "iso": 0.4})
    assert type(shape).__name__ == {"trilinear": "TrilinearShape", "tetrahedral": "TetrahedralShape"}[kind]
    d = _tiny_dict({"type": "path"})
    d["blob"] = shape
    with pytest.warns(msc.IntegratorSubstitution, match="'path' replaced by 'iso_path'"):
        scene = mt.load_dict(d)
    assert _integrator_plugin(scene) == "iso_path" and mt.iso_shapes(scene) == [shape]
    del d["integrator"]
    assert _integrator_plugin(mt.load_dict(d)) == "iso_path"
    d["integrator"] = {"type": "ptracer"}
    with pytest.raises(msc.IsoIntegratorError, match="'ptracer'"):
        mt.load_dict(d)


def test_scene_without_trilinear_shapes_passes_through():
    d = _tiny_dict({"type": "volpath"})
    del d["blob"]
    d["ball"] = {"type": "sphere"}
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        scene = mt.load_dict(d)
    assert not _substitutions(record)
    assert scene.integrator().class_name() == "VolumetricPathIntegrator"
    mt.render(scene, spp=1)  # nothing to refuse without trilinear shapes


def test_render_refuses_builtin_integrator_with_trilinear_shape():
    # bypass load_dict's rewriting: Mitsuba's own loader keeps the C++ path integrator
    d = _tiny_dict({"type": "path"})
    d["blob"]["data"] = mi.TensorXf(d["blob"]["data"])
    scene = mi.load_dict(d)
    with pytest.raises(msc.IsoIntegratorError, match=r"'PathIntegrator'.*cannot see trilinear"):
        mt.render(scene)


def test_render_checks_arguments():
    scene = mt.load_dict(_tiny_dict())
    with pytest.raises(ValueError, match="spp"):
        mt.render(scene, spp=0)
    with pytest.raises(ValueError, match="sensor"):
        mt.render(scene, sensor=3)
    with pytest.raises(TypeError, match="Scene"):
        mt.render({"type": "scene"})


def test_render_seed_is_reproducible_and_matters():
    scene = mt.load_dict(_tiny_dict())
    a = np.asarray(mt.render(scene, spp=2, seed=1))
    b = np.asarray(mt.render(scene, spp=2, seed=1))
    c = np.asarray(mt.render(scene, spp=2, seed=2))
    np.testing.assert_allclose(a, b, atol=1e-5)
    assert np.abs(a - c).max() > 1e-3


# --------------------------------------------------------------------------
# XML scenes
# --------------------------------------------------------------------------

_XML = """<?xml version="1.0"?>
<!-- a comment
     spanning lines -->
<scene version="3.0.0">
    <default name="iso" value="0.4"/>
    {integrator}
    <sensor type="perspective">
        <transform name="to_world"><lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="12"/><integer name="height" value="10"/></film>
        <sampler type="independent"><integer name="sample_count" value="2"/></sampler>
    </sensor>
    <shape type="trilinear">
        <string name="filename" value="{volume}"/>
        <float name="iso" value="$iso"/>
        <transform name="to_world"><scale value="2"/><translate value="-1, -1, -1"/></transform>
    </shape>
    <emitter type="constant"/>
</scene>
"""


@pytest.fixture
def xml_scene(tmp_path):
    """``xml_scene(integrator_xml) -> path``: a scene file reading ``vol/blob.npy`` next to it."""
    (tmp_path / "vol").mkdir()
    np.save(tmp_path / "vol" / "blob.npy", _tiny_volume())

    def make(integrator: str = "", volume: str = "vol/blob.npy", name: str = "scene.xml") -> Path:
        path = tmp_path / name
        path.write_text(_XML.format(integrator=integrator, volume=volume))
        return path

    return make


def test_load_file_without_integrator_gets_iso_path(xml_scene, tmp_path, monkeypatch):
    path = xml_scene()
    monkeypatch.chdir(tmp_path.parent)  # the volume path is relative to the scene file, not the cwd
    scene = mt.load_file(path)
    assert _integrator_plugin(scene) == "iso_path"
    (shape,) = iso_shapes(scene)
    assert shape.iso == pytest.approx(0.4)


def test_load_file_leaves_the_file_resolver_as_it_was(xml_scene):
    before = [str(p) for p in mi.file_resolver()]
    mt.load_file(xml_scene())
    assert [str(p) for p in mi.file_resolver()] == before


def test_load_file_parameters_and_defaults(xml_scene):
    path = xml_scene()
    (shape,) = iso_shapes(mt.load_file(path, iso="0.25"))
    assert shape.iso == pytest.approx(0.25)
    (shape,) = iso_shapes(mt.load_file(path, iso=0.3))
    assert shape.iso == pytest.approx(0.3)
    with pytest.raises(RuntimeError, match=r"(?s)unused parameters.*nope"):
        mt.load_file(path, nope="1")


def test_load_file_replaces_path_with_notice(xml_scene):
    path = xml_scene('<integrator type="path"><integer name="max_depth" value="3"/></integrator>')
    with pytest.warns(msc.IntegratorSubstitution, match="'path' replaced by 'iso_path'"):
        scene = mt.load_file(path)
    assert _integrator_plugin(scene) == "iso_path"
    assert path.read_text().count('type="path"') == 1  # the file itself is untouched


def test_load_file_replaces_parametrised_integrator_type(xml_scene):
    path = xml_scene('<default name="integ" value="ptracer"/><integrator type="$integ"/>')
    with pytest.raises(msc.IsoIntegratorError, match="'ptracer'"):
        mt.load_file(path)
    with pytest.warns(msc.IntegratorSubstitution, match="'direct' replaced by 'iso_direct'"):
        scene = mt.load_file(path, integ="direct")
    assert _integrator_plugin(scene) == "iso_direct"


def test_load_file_nested_aov(xml_scene):
    path = xml_scene(
        '<integrator type="aov"><string name="aovs" value="dd:depth"/>'
        '<integrator type="path" name="img"/></integrator>'
    )
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        scene = mt.load_file(path)
    notes = _substitutions(record)
    assert len(notes) == 2 and any("nested in 'aov'" in n for n in notes)
    assert _integrator_plugin(scene) == "iso_aov"


@pytest.mark.parametrize("kind", ["ptracer", "prb_basic"])
def test_load_file_refuses_integrators_that_cannot_see_isosurfaces(xml_scene, kind):
    with pytest.raises(msc.IsoIntegratorError, match=rf"integrator '{kind}'"):
        mt.load_file(xml_scene(f'<integrator type="{kind}"/>'))


def test_load_file_sees_trilinear_shape_in_included_file(tmp_path):
    np.save(tmp_path / "blob.npy", _tiny_volume())
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "shape.xml").write_text(
        '<scene version="3.0.0"><shape type="trilinear"><string name="filename" value="blob.npy"/>'
        '<float name="iso" value="0.4"/></shape></scene>'
    )
    main = tmp_path / "main.xml"
    main.write_text(
        '<scene version="3.0.0"><integrator type="path"/><include filename="parts/shape.xml"/></scene>'
    )
    with pytest.warns(msc.IntegratorSubstitution):
        scene = mt.load_file(main)
    assert _integrator_plugin(scene) == "iso_path"
    assert len(iso_shapes(scene)) == 1


def test_load_file_errors_name_the_file_and_line(xml_scene, tmp_path):
    with pytest.raises(msc.SceneFileError, match="no such scene file"):
        mt.load_file(tmp_path / "missing.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<scene version='3.0.0'><shape type='trilinear'></scene>")
    with pytest.raises(msc.SceneFileError, match="bad.xml: not well-formed XML"):
        mt.load_file(bad)
    path = xml_scene(volume="vol/none.npy")
    with pytest.raises(RuntimeError) as info:
        mt.load_file(path)
    message = str(info.value)
    # the <shape> element sits on line 12 of the file, after a multi-line comment
    assert "scene.xml" in message and "line 12" in message and "none.npy" in message
    assert "Traceback" not in message


def test_xml_without_trilinear_shapes_passes_through(tmp_path):
    path = tmp_path / "plain.xml"
    path.write_text('<scene version="3.0.0"><integrator type="volpath"/><shape type="sphere"/></scene>')
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        scene = mt.load_file(path)
    assert not _substitutions(record)
    assert scene.integrator().class_name() == "VolumetricPathIntegrator"


# --------------------------------------------------------------------------
# The example scenes
# --------------------------------------------------------------------------

# The committed data were made on one CPU; numpy's vectorised exp gives results
# that differ in the last bit between CPUs (AVX2 and AVX-512 code paths), so the
# blob values match to a few units in the last place, not bit for bit. What is
# computed without transcendental functions (random points, their Delaunay
# tetrahedra, grid shapes) still matches exactly.
EXP_RTOL_F64 = 8 * np.finfo(np.float64).eps
#: float32 samples: a last-bit difference in float64 may round to the neighbouring float32
EXP_RTOL_F32 = np.finfo(np.float32).eps


@pytest.mark.parametrize("arrangement", demo.ARRANGEMENTS)
def test_committed_volume_equals_generator(arrangement):
    committed = np.load(SCENES / "data" / f"blobs_{arrangement}.npy", allow_pickle=False)
    fresh = data.blobs(arrangement, 64).values
    assert committed.dtype == np.float32 and committed.shape == (64, 64, 64)
    np.testing.assert_allclose(committed, fresh, rtol=EXP_RTOL_F32, atol=0)


@pytest.mark.parametrize("arrangement", demo.ARRANGEMENTS)
def test_xml_defaults_match_demo(arrangement):
    root = ET.parse(SCENES / f"blobs_{arrangement}.xml").getroot()
    defaults = {el.get("name"): el.get("value") for el in root.iter("default")}
    assert float(defaults["iso"]) == data.BLOB_ISO_VALUES[arrangement][0]
    assert int(defaults["spp"]) == demo.DEFAULT_SPP
    assert int(defaults["res"]) == demo.DEFAULT_RES


@pytest.mark.parametrize("arrangement", demo.ARRANGEMENTS)
def test_xml_scene_renders_like_demo_dict(arrangement, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # the XML's data path must resolve relative to the XML file
    iso = data.BLOB_ISO_VALUES[arrangement][1]
    from_xml = mt.load_file(SCENES / f"blobs_{arrangement}.xml", iso=iso, res=24, spp=4)
    from_dict = mt.load_dict(demo.paper_scene(arrangement, iso, res=24, spp=4))
    a = np.asarray(mt.render(from_xml, seed=3))
    b = np.asarray(mt.render(from_dict, seed=3))
    assert a.shape == b.shape == (24, 24, 4)
    # scatter-add order in the film and float32 transform rounding leave ~1e-5
    np.testing.assert_allclose(a, b, atol=2e-4, rtol=1e-3)
    # the comparison can see the scene: a different iso value gives another image
    other = mt.load_dict(demo.paper_scene(arrangement, data.BLOB_ISO_VALUES[arrangement][0], res=24, spp=4))
    c = np.asarray(mt.render(other, seed=3))
    assert np.abs(a - c).max() > 0.05


def test_paper_scene_checks_arguments():
    with pytest.raises(ValueError, match="arrangement"):
        demo.paper_scene("sphere")
    with pytest.raises(ValueError, match="res"):
        demo.paper_scene("cube", 0.6, res=0)
    assert demo.output_stem("cube", 0.35) == "blobs_cube_iso0.35"


def test_write_scene_data(tmp_path):
    paths = demo.write_scene_data(tmp_path, n=8)
    assert sorted(p.name for p in paths) == ["blobs_cube.npy", "blobs_scattered.vtu", "blobs_tetrahedron.npy"]
    np.testing.assert_array_equal(np.load(paths[0]), data.blobs("cube", 8).values)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in paths)  # no temp files


def test_committed_tet_mesh_equals_generator():
    from mitsuba_trilinear.io.meshes import load_tet_mesh

    committed = load_tet_mesh(SCENES / "data" / "blobs_scattered.vtu", values="f")
    fresh = demo.scattered_blobs()
    np.testing.assert_array_equal(committed.points, fresh.points)
    np.testing.assert_array_equal(committed.tets, fresh.tets)
    assert committed.values.dtype == fresh.values.dtype == np.float64
    np.testing.assert_allclose(committed.values, fresh.values, rtol=EXP_RTOL_F64, atol=0)


def test_tet_scene_renders_its_isosurface(tmp_path):
    """scenes/tet_blobs.xml at 16x16: the tetrahedral surface covers the middle of the image
    (iso_aov's cell channel), and is gone with the iso value above every sample."""
    from mitsuba_trilinear.scene import load_file_with

    scene = load_file_with(SCENES / "tet_blobs.xml", {"spp": 1}, film_size=(16, 16), aovs=["cell"])
    (shape,) = mt.iso_shapes(scene)
    assert type(shape).__name__ == "TetrahedralShape"
    cell = np.array(mt.render(scene, spp=1))[..., -1]
    assert (cell[6:10, 6:10] >= 0).all()
    with pytest.warns(mt.EmptySurfaceWarning):
        shape.set_iso(10.0)
    assert (np.array(mt.render(scene, spp=1))[..., -1] < 0).all()


# --------------------------------------------------------------------------
# Scenes of real scans (data sets from installable packages)
# --------------------------------------------------------------------------

#: scene -> {shape id: (data set, its suggested surface, the XML default naming its iso value)}
REAL_SCENES = {
    "ct_stent": {"stent": ("stent", "metal", "iso")},
    "mri_head": {"skin": ("ch2", "skin", "skin_iso"), "brain": ("ch2bet", "brain", "brain_iso")},
    "mri_brain": {"cortex": ("mni152", "brain", "brain_iso"), "white_matter": ("mni152", "white_matter", "white_iso")},
}


def _need_datasets(*names: str) -> None:
    from mitsuba_trilinear.data import scans as datasets

    for name in names:
        try:
            datasets.path(name)
        except datasets.DatasetUnavailable as exc:
            pytest.skip(str(exc))  # names the install command


@pytest.mark.parametrize("stem", REAL_SCENES)
def test_real_scan_scene_xml_names_its_data_sets_and_iso_values(stem):
    from mitsuba_trilinear.data import scans as datasets

    root = ET.parse(SCENES / f"{stem}.xml").getroot()
    defaults = {el.get("name"): el.get("value") for el in root.iter("default")}
    assert int(defaults["res"]) == demo.DEFAULT_RES and int(defaults["spp"]) >= demo.DEFAULT_SPP
    assert "max_depth" in defaults
    shapes = {el.get("id"): el for el in root.iter("shape") if el.get("type") == "trilinear"}
    assert sorted(shapes) == sorted(REAL_SCENES[stem])
    for shape_id, (dataset, surface, default) in REAL_SCENES[stem].items():
        props = {el.get("name"): el.get("value") for el in shapes[shape_id]}
        assert props["dataset"] == dataset and "filename" not in props  # by name: no paths to install
        assert props["iso"] == f"${default}"
        assert float(defaults[default]) == datasets.get(dataset).iso[surface]


def _without(scene, hidden: list, seed: int = 1) -> np.ndarray:
    """Render with the isosurfaces of ``hidden`` shapes moved above every sample (none left)."""
    from mitsuba_trilinear.volume import EmptySurfaceWarning

    saved = {s.shape_id: s.iso for s in hidden}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EmptySurfaceWarning)
        for s in hidden:
            s.set_iso(1e9)
        image = np.asarray(mt.render(scene, seed=seed))
        for s in hidden:
            s.set_iso(saved[s.shape_id])
    return image


@pytest.mark.parametrize("stem", REAL_SCENES)
def test_real_scan_scene_renders_every_isosurface(stem, monkeypatch, tmp_path):
    _need_datasets(*{d for d, _, _ in REAL_SCENES[stem].values()})
    monkeypatch.chdir(tmp_path)
    scene = mt.load_file(SCENES / f"{stem}.xml", res=16, spp=2, max_depth=3)
    shapes = {s.shape_id: s for s in iso_shapes(scene)}
    assert sorted(shapes) == sorted(REAL_SCENES[stem])
    full = np.asarray(mt.render(scene, seed=1))
    assert full.shape == (16, 16, 4) and np.all(np.isfinite(full))
    # same seed, same image (up to the film's scatter-add order): differences below are the shapes'
    np.testing.assert_allclose(_without(scene, []), full, atol=1e-5)
    # every isosurface is in the picture: hiding it changes a good part of the image
    for shape_id, shape in shapes.items():
        changed = np.abs(_without(scene, [shape]) - full)[..., :3].max(-1) > 0.02
        assert changed.mean() > 0.05, f"{stem}: shape {shape_id!r} hardly visible ({changed.mean():.3f})"
    assert (np.abs(_without(scene, list(shapes.values())) - full)[..., :3].max(-1) > 0.02).mean() > 0.15


def test_mri_scenes_use_the_scans_millimetres_and_cut_the_glass():
    _need_datasets("ch2", "ch2bet", "mni152")
    head = {s.shape_id: s for s in iso_shapes(mt.load_file(SCENES / "mri_head.xml", res=4, spp=1))}
    brain = {s.shape_id: s for s in iso_shapes(mt.load_file(SCENES / "mri_brain.xml", res=4, spp=1))}
    for s in (*head.values(), *brain.values()):
        assert s.placement == "volume"  # NIfTI data sets place themselves
    # both MNI shapes keep one copy of the template
    assert brain["cortex"].isosurface.volume is brain["white_matter"].isosurface.volume


def test_ct_stent_xml_renders_like_demo_dict(monkeypatch, tmp_path):
    _need_datasets("stent")
    monkeypatch.chdir(tmp_path)
    from_xml = mt.load_file(SCENES / "ct_stent.xml", res=24, spp=4)
    from_dict = mt.load_dict(demo.stent_scene(res=24, spp=4))
    a = np.asarray(mt.render(from_xml, seed=3))
    b = np.asarray(mt.render(from_dict, seed=3))
    # the wires are thinner than a pixel: float32 rounding of the two transforms
    # may flip a sample at a wire's edge, hence the wider tolerance than the blobs'
    np.testing.assert_allclose(a, b, atol=5e-3, rtol=1e-3)
    other = mt.load_dict(demo.stent_scene(iso=1500.0, res=24, spp=4))
    assert np.abs(np.asarray(mt.render(other, seed=3)) - a).max() > 0.05


# --------------------------------------------------------------------------
# The demo: contact sheet and the CT scan
# --------------------------------------------------------------------------


def _ink(pixels: np.ndarray) -> np.ndarray:
    """Pixels of a label strip nearer the ink colour than the paper's: the text."""
    from mitsuba_trilinear.examples.contact_sheet import LABEL_INK, LABEL_PAPER

    return pixels.astype(int).sum(-1) < (sum(LABEL_PAPER) + sum(LABEL_INK)) / 2


def test_labels_fit_their_tile():
    pytest.importorskip("matplotlib")
    from mitsuba_trilinear.examples import contact_sheet as cs

    labels = [cs.tile_label(a, iso) for a, iso in demo.demo_jobs()]
    assert labels[0] == "cube\niso 0.6"
    small, wide = cs.label_layout(90, labels), cs.label_layout(384, labels)
    assert wide[0] == cs.LABEL_SIZES[1] and cs.LABEL_SIZES[0] <= small[0] < wide[0]  # shrunk to fit 90 px
    assert small[1] < wide[1] and small[1] > 2 * small[0]  # two lines
    size, band = small
    cover = cs.draw_label("tetrahedron\niso 0.25", 90, band, size)
    assert cover.shape == (band, 90) and cover.max() > 0.9
    rows, cols = np.nonzero(cover > 0.5)
    assert cols.min() >= 1 and cols.max() < 90 - 1  # the longest line fits, inside a margin
    assert rows.min() >= 1 and rows.max() < band - 1
    lines = np.flatnonzero((cover > 0.5).any(axis=1))
    assert np.diff(lines).max() > 1  # two lines of text, a gap between them
    longer = np.nonzero(cs.draw_label("tetrahedron", 90, band, size) > 0.5)[1].max()
    assert np.nonzero(cs.draw_label("cube", 90, band, size) > 0.5)[1].max() < longer
    assert not cs.draw_label("", 90, band, size).any()


def test_contact_sheet_layout_and_labels():
    pytest.importorskip("matplotlib")
    from mitsuba_trilinear.examples import contact_sheet as cs

    rng = np.random.default_rng(0)
    tiles = [[(rng.integers(0, 255, (40, 90, 3), dtype=np.uint8), cs.tile_label(a, iso)) for iso in (0.6, 0.25)]
             for a in ("cube", "tetrahedron")]
    tiles[1][1] = (None, "blank")
    sheet = cs.contact_sheet(tiles)
    size, band = cs.label_layout(90, [label for row in tiles for _, label in row])
    assert sheet.shape == (2 * (40 + band), 2 * 90, 3)
    np.testing.assert_array_equal(sheet[:40, 90:], tiles[0][1][0])
    np.testing.assert_array_equal(sheet[40 + band:80 + band, :90], tiles[1][0][0])
    assert np.all(sheet[40 + band:80 + band, 90:] == cs.LABEL_PAPER)  # no image: blank
    # each label is its text drawn in the strip below its tile, ink on paper
    strips = {}
    for r, c in ((0, 0), (0, 1), (1, 0), (1, 1)):
        strip = sheet[r * (40 + band) + 40:(r + 1) * (40 + band), c * 90:(c + 1) * 90]
        cover = cs.draw_label(tiles[r][c][1], 90, band, size)[..., None]
        paper, ink = np.array(cs.LABEL_PAPER), np.array(cs.LABEL_INK)
        np.testing.assert_array_equal(strip, np.round(paper + cover * (ink - paper)))
        strips[r, c] = _ink(strip)
        assert strips[r, c].sum() > 50
    assert (strips[0, 0] != strips[0, 1]).sum() > 10  # iso 0.6 and iso 0.25 read differently
    bare = cs.contact_sheet(tiles, labels=False)  # no matplotlib needed
    assert bare.shape == (80, 180, 3)
    np.testing.assert_array_equal(bare[40:80, :90], tiles[1][0][0])
    with pytest.raises(ValueError, match="same size"):
        cs.contact_sheet([[(tiles[0][0][0], "a"), (tiles[0][0][0][:10], "b")]])


def test_demo_writes_contact_sheet_of_its_images(tmp_path):
    pytest.importorskip("matplotlib")
    from mitsuba_trilinear.examples import contact_sheet as cs
    from mitsuba_trilinear.io.images import read_png

    written = demo.run_demo(tmp_path, res=12, spp=1, scan=False)
    jobs = demo.demo_jobs()
    assert [p.name for p in written] == [f"{demo.output_stem(a, iso)}.exr" for a, iso in jobs]
    sheet = read_png(tmp_path / demo.CONTACT_SHEET)
    _, band = cs.label_layout(12, [cs.tile_label(a, iso) for a, iso in jobs])
    rows, cols = len(demo.ARRANGEMENTS), len(data.BLOB_ISO_VALUES["cube"])
    assert sheet.shape == (rows * (12 + band), cols * 12, 3)
    for r, arrangement in enumerate(demo.ARRANGEMENTS):
        for c, iso in enumerate(data.BLOB_ISO_VALUES[arrangement]):
            tile = sheet[r * (12 + band):r * (12 + band) + 12, c * 12:(c + 1) * 12]
            png = read_png(tmp_path / f"{demo.output_stem(arrangement, iso)}.png")
            np.testing.assert_array_equal(tile, png[..., :3])
            assert _ink(sheet[r * (12 + band) + 12:(r + 1) * (12 + band), c * 12:(c + 1) * 12]).sum() > 5
    # the tiles differ (the comparison above can fail)
    assert np.abs(sheet[:12, :12].astype(int) - sheet[:12, 12:24]).max() > 10
    assert not (tmp_path / f"{demo.SCAN_STEM}.exr").exists()


def test_demo_without_matplotlib_writes_a_sheet_without_labels(tmp_path, monkeypatch):
    import sys

    from mitsuba_trilinear.io.images import read_png

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed
    with pytest.warns(demo.DemoNote, match=r'no labels: they need matplotlib: pip install "mitsuba-trilinear\[data\]"'):
        demo.run_demo(tmp_path, res=8, spp=1, jobs=[("cube", 0.6), ("cube", 0.25)], scan=False)
    sheet = read_png(tmp_path / demo.CONTACT_SHEET)
    assert sheet.shape == (8, 16, 3)
    np.testing.assert_array_equal(sheet[:, 8:], read_png(tmp_path / f"{demo.output_stem('cube', 0.25)}.png")[..., :3])


def test_demo_renders_the_ct_scan(tmp_path):
    _need_datasets("stent")
    from mitsuba_trilinear.io.images import read_exr, read_exr_header

    lines = []
    written = demo.run_demo(tmp_path, res=12, spp=1, jobs=[], report=lines.append)
    assert written == [tmp_path / f"{demo.SCAN_STEM}.exr"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ct_stent.exr", "ct_stent.png"]
    assert read_exr(written[0])["R"].shape == (12, 12)
    assert read_exr_header(written[0])["iso"] == "800"
    assert len(lines) == 1 and "stent" in lines[0]


def test_demo_without_the_scan_package_says_what_to_install(tmp_path, monkeypatch):
    from mitsuba_trilinear.data import scans as datasets

    monkeypatch.setattr(datasets, "_package_dir", lambda package: None)
    with pytest.warns(demo.DemoNote, match=r'stent CT scan is left out.*pip install "mitsuba-trilinear\[data\]"'):
        written = demo.run_demo(tmp_path, res=8, spp=1, jobs=[("cube", 0.6)])
    assert [p.name for p in written] == ["blobs_cube_iso0.6.exr"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blobs_cube_iso0.6.exr", "blobs_cube_iso0.6.png",
                                                           "contact_sheet.png"]
