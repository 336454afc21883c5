"""Scene loading (integrator mapping, XML rewriting) and the example scenes in ``scenes/``."""

from __future__ import annotations

import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba")
mt = pytest.importorskip("mitsuba_trilinear")

from mitsuba_trilinear import data, demo  # noqa: E402
from mitsuba_trilinear import scene as msc  # noqa: E402
from mitsuba_trilinear.image import film_channels  # noqa: E402
from mitsuba_trilinear.shape import iso_shapes  # noqa: E402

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


@pytest.mark.parametrize("builtin, ours", [("path", "iso_path"), ("direct", "iso_direct")])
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


@pytest.mark.parametrize("kind", ["volpath", "prb", "depth", "moment"])
def test_load_dict_refuses_integrators_that_cannot_see_isosurfaces(kind):
    with pytest.raises(msc.IsoIntegratorError, match=rf"integrator '{kind}'.*cannot see trilinear"):
        mt.load_dict(_tiny_dict({"type": kind}))


def test_load_dict_refuses_unsupported_integrator_nested_in_aov():
    with pytest.raises(msc.IsoIntegratorError, match=r"'volpath'.*nested in 'aov'"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", msc.IntegratorSubstitution)
            mt.load_dict(_tiny_dict({"type": "aov", "aovs": "dd:depth", "x": {"type": "volpath"}}))


def test_load_dict_integrator_under_another_key_is_found():
    d = _tiny_dict()
    d["my_integrator"] = {"type": "volpath"}
    with pytest.raises(msc.IsoIntegratorError, match=r"'volpath' \(scene entry 'my_integrator'\)"):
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
    path = xml_scene('<default name="integ" value="volpath"/><integrator type="$integ"/>')
    with pytest.raises(msc.IsoIntegratorError, match="'volpath'"):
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


@pytest.mark.parametrize("kind", ["volpath", "prb"])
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


@pytest.mark.parametrize("arrangement", demo.ARRANGEMENTS)
def test_committed_volume_equals_generator(arrangement):
    committed = np.load(SCENES / "data" / f"blobs_{arrangement}.npy", allow_pickle=False)
    fresh = data.blobs(arrangement, 64).values
    assert committed.dtype == np.float32 and committed.shape == (64, 64, 64)
    np.testing.assert_array_equal(committed, fresh)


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
    assert sorted(p.name for p in paths) == ["blobs_cube.npy", "blobs_tetrahedron.npy"]
    np.testing.assert_array_equal(np.load(paths[0]), data.blobs("cube", 8).values)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in paths)  # no temp files
