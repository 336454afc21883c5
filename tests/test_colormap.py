"""The ``colormap`` texture (colour by a second field): values against a numpy trilinear
interpolant through matplotlib's colour maps, at random points and at isosurface hits,
clamping, NaN colour, outside the box, placements, XML and dicts, bad input; Mitsuba's
own ``volume`` texture on an isosurface; the example scene."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear.plugins.base import iso_shapes

T = mi.ScalarTransform4f
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True, scope="module")
def _variant():
    mt.plugins.register("llvm_ad_rgb")


# -- independent references -------------------------------------------------
def trilinear_numpy(values: np.ndarray, q: np.ndarray) -> np.ndarray:
    """float64 trilinear interpolant of ``values[z, y, x]`` at grid points ``q`` (N, 3: x, y, z),
    clamped to the box; NaN where any of the cell's eight samples is NaN."""
    nz, ny, nx = values.shape
    q = np.clip(q, 0.0, [nx - 1, ny - 1, nz - 1])
    i = np.minimum(np.floor(q).astype(int), [nx - 2, ny - 2, nz - 2])
    f = q - i
    out = np.zeros(len(q))
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                     * (f[:, 2] if dz else 1 - f[:, 2]))
                out += w * values[i[:, 2] + dz, i[:, 1] + dy, i[:, 0] + dx]
    return out


def linear_from_srgb(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def cmap_numpy(name: str, v: np.ndarray, vmin: float, vmax: float, raw: bool = False, interpolate=True) -> np.ndarray:
    """matplotlib's colour of ``v``: its table interpolated at ``t`` (or ``cmap(t)`` as matplotlib
    looks it up), linearised unless ``raw``."""
    cmap = matplotlib.colormaps[name]
    t = np.clip((v - vmin) / (vmax - vmin), 0, 1)
    if interpolate:
        table = cmap(np.linspace(0, 1, cmap.N))[:, :3]
        rgb = np.stack([np.interp(t, np.linspace(0, 1, cmap.N), table[:, c]) for c in range(3)], -1)
    else:
        rgb = cmap(t)[:, :3]
    return rgb if raw else linear_from_srgb(rgb)


def interactions(points: np.ndarray) -> mi.SurfaceInteraction3f:
    si = dr.zeros(mi.SurfaceInteraction3f, len(points))
    si.p = mi.Point3f(*(points[:, k].astype(np.float32) for k in range(3)))
    return si


def rgb_at(texture, points: np.ndarray) -> np.ndarray:
    return np.array(texture.eval(interactions(points))).T


def world_to_grid(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    inv = np.linalg.inv(matrix)
    return points @ inv[:3, :3].T + inv[:3, 3]


@pytest.fixture(scope="module")
def field():
    rng = np.random.default_rng(7)
    return rng.random((6, 7, 8)).astype(np.float32)  # [z, y, x]


# -- values ---------------------------------------------------------------------
def test_random_points_match_numpy_with_to_world(field):
    """A Volume with spacing, offset and a rotation-scale to_world: world points -> grid by the
    inverse of to_world @ grid_to_world, trilinear, then matplotlib's map (linearised)."""
    rng = np.random.default_rng(1)
    vol = mt.Volume(field, spacing=(0.5, 0.25, 2.0), offset=(1.0, -2.0, 3.0))
    to_world = T().translate([0.3, 0.1, -0.2]).rotate([1, 2, 3], 40).scale([1.5, 0.7, 1.1])
    tex = mt.load_dict({"type": "colormap", "data": vol, "cmap": "magma", "vmin": 0.1, "vmax": 0.9,
                        "to_world": to_world})
    matrix = np.array(to_world.matrix, dtype=np.float64) @ vol.grid_to_world
    q = rng.random((500, 3)) * [7, 6, 5]
    points = q @ matrix[:3, :3].T + matrix[:3, 3]
    expected = cmap_numpy("magma", trilinear_numpy(field.astype(np.float64), world_to_grid(matrix, points)), 0.1, 0.9)
    np.testing.assert_allclose(rgb_at(tex, points), expected, atol=1e-4)
    # matplotlib's own (nearest-colour) lookup differs by at most a step of its table
    direct = cmap_numpy("magma", trilinear_numpy(field.astype(np.float64), q), 0.1, 0.9, interpolate=False)
    assert np.abs(rgb_at(tex, points) - direct).max() < 0.03


def test_clamping_range_default_and_raw(field):
    """Values outside [vmin, vmax] get the end colours; vmin/vmax default to the finite range;
    raw=True gives matplotlib's sRGB values unchanged."""
    rng = np.random.default_rng(2)
    points = rng.random((300, 3))  # placement unit: grid box [0, 1]^3
    q = points * [7, 6, 5]
    v = trilinear_numpy(field.astype(np.float64), q)
    lo, hi = np.quantile(v, [0.3, 0.7])
    tex = mt.load_dict({"type": "colormap", "data": field, "cmap": "viridis", "vmin": lo, "vmax": hi, "raw": True})
    got = rgb_at(tex, points)
    viridis = matplotlib.colormaps["viridis"]
    np.testing.assert_allclose(got[v < lo], np.broadcast_to(viridis(0.0)[:3], got[v < lo].shape), atol=1e-6)
    np.testing.assert_allclose(got[v > hi], np.broadcast_to(viridis(1.0)[:3], got[v > hi].shape), atol=1e-6)
    np.testing.assert_allclose(got, cmap_numpy("viridis", v, lo, hi, raw=True), atol=1e-4)
    default = mt.load_dict({"type": "colormap", "data": field, "cmap": "viridis"})
    assert str(default).endswith(f"vmin={field.min():g}, vmax={field.max():g}, source=\"colormap texture '<unnamed>' "
                                 "parameter 'data'\"]")
    np.testing.assert_allclose(rgb_at(default, points), cmap_numpy("viridis", v, field.min(), field.max()), atol=1e-4)


def test_nan_samples_and_outside_the_box(field):
    """Points in a cell with a NaN sample get nan_color (default grey), others their colour;
    outside the grid box: 'clamp' reads the nearest point of the box, 'nan' gives nan_color."""
    rng = np.random.default_rng(3)
    values = field.copy()
    values[2, 3, 4] = np.nan
    nan_color = [1.0, 0.0, 1.0]
    tex = mt.load_dict({"type": "colormap", "data": values, "cmap": "plasma", "vmin": 0, "vmax": 1,
                        "nan_color": nan_color})
    grey = mt.load_dict({"type": "colormap", "data": values, "vmin": 0, "vmax": 1})
    points = rng.random((400, 3))
    v = trilinear_numpy(values.astype(np.float64), points * [7, 6, 5])
    touched = np.isnan(v)
    assert 10 < touched.sum() < 390
    got = rgb_at(tex, points)
    np.testing.assert_allclose(got[touched], np.broadcast_to(nan_color, got[touched].shape))
    np.testing.assert_allclose(got[~touched], cmap_numpy("plasma", v[~touched], 0, 1), atol=1e-4)
    np.testing.assert_allclose(rgb_at(grey, points)[touched], 0.5)

    outside = rng.random((200, 3)) * 3 - 1  # [-1, 2]^3: mostly outside the unit box
    out = np.any((outside < 0) | (outside > 1), axis=1)
    assert out.sum() > 150
    clamp = mt.load_dict({"type": "colormap", "data": field, "vmin": 0, "vmax": 1})
    np.testing.assert_allclose(rgb_at(clamp, outside), rgb_at(clamp, np.clip(outside, 0, 1)), atol=1e-6)
    as_nan = mt.load_dict({"type": "colormap", "data": field, "vmin": 0, "vmax": 1, "outside": "nan",
                           "nan_color": nan_color})
    got = rgb_at(as_nan, outside)
    np.testing.assert_allclose(got[out], np.broadcast_to(nan_color, got[out].shape))
    np.testing.assert_allclose(got[~out], rgb_at(clamp, outside)[~out], atol=1e-6)


def test_placement_unit_and_volume(field):
    """A Volume places itself by default (its millimetres); placement 'unit' puts its grid box on [0, 1]^3."""
    vol = mt.Volume(field, spacing=2.0, offset=(10.0, 20.0, 30.0))
    placed = mt.load_dict({"type": "colormap", "data": vol})
    unit = mt.load_dict({"type": "colormap", "data": vol, "placement": "unit"})
    np.testing.assert_allclose(placed.world_box()[0], [10, 20, 30])
    np.testing.assert_allclose(placed.world_box()[1], [24, 32, 40])
    np.testing.assert_allclose(unit.world_box()[0], 0)
    np.testing.assert_allclose(unit.world_box()[1], 1)
    rng = np.random.default_rng(4)
    u = rng.random((100, 3))
    np.testing.assert_allclose(rgb_at(placed, u * [14, 12, 10] + [10, 20, 30]), rgb_at(unit, u), atol=1e-5)


def test_eval_1_eval_3_mean_and_parameters(field):
    rng = np.random.default_rng(5)
    tex = mt.load_dict({"type": "colormap", "data": field, "cmap": "coolwarm", "vmin": 0.2, "vmax": 0.8})
    points = rng.random((50, 3))
    si = interactions(points)
    rgb = np.array(tex.eval_3(si)).T
    np.testing.assert_allclose(rgb, np.array(tex.eval(si)).T)
    np.testing.assert_allclose(np.array(tex.eval_1(si)), rgb @ [0.212671, 0.715160, 0.072169], rtol=1e-5)
    lum = cmap_numpy("coolwarm", field.reshape(-1).astype(np.float64), 0.2, 0.8) @ [0.212671, 0.715160, 0.072169]
    assert tex.is_spatially_varying()
    assert float(tex.mean()[0]) == pytest.approx(lum.mean(), rel=1e-4)
    assert tex.max() == pytest.approx(lum.max(), rel=1e-4)
    params = mi.traverse(tex)
    params["vmin"], params["vmax"] = 0.0, 1.0
    params.update()
    v = trilinear_numpy(field.astype(np.float64), points * [7, 6, 5])
    np.testing.assert_allclose(np.array(tex.eval(si)).T, cmap_numpy("coolwarm", v, 0.0, 1.0), atol=1e-4)
    params["vmin"] = 2.0
    with pytest.raises(ValueError, match=r"colormap texture '<unnamed>': expected finite 'vmin' < 'vmax', got vmin=2, "
                                         r"vmax=1 \(kept the old range\)"):
        params.update()
    np.testing.assert_allclose(np.array(tex.eval(si)).T, cmap_numpy("coolwarm", v, 0.0, 1.0), atol=1e-4)


# -- on isosurfaces and Mitsuba's shapes -------------------------------------
def _sphere_volume(n: int = 24) -> np.ndarray:
    x = np.linspace(-1, 1, n)
    z, y, xx = np.meshgrid(x, x, x, indexing="ij")
    return np.sqrt(xx**2 + y**2 + z**2).astype(np.float32)


def _scene(shape: dict, res: int = 24) -> dict:
    return {
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 40, "to_world": T().look_at([0.5, 0.8, 3.5], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}}},
        "shape": shape,
    }


#: The sphere volume's grid box [-1, 1]^3 (object space [0, 1]^3 scaled by 2, moved by -1).
BOX = T().translate([-1, -1, -1]).scale(2)


def _albedo_and_position(scene) -> tuple[np.ndarray, np.ndarray]:
    out = np.array(mi.render(scene, integrator=mi.load_dict({"type": "iso_aov", "aovs": "a:albedo,p:position"}),
                             spp=1))
    hit = np.any(out[..., 3:6] != 0, axis=-1)
    return out[..., :3][hit], out[..., 3:6][hit]


def test_hits_on_a_trilinear_shape_through_iso_aov(field):
    """A trilinear sphere whose reflectance is a second field (its own grid and to_world):
    the albedo at each hit equals numpy's trilinear field at the hit position through the map."""
    field_to_world = T().translate([-1.2, -1.1, -1.3]).scale([2.5, 2.3, 2.4])
    bsdf = {"type": "diffuse", "reflectance": {"type": "colormap", "data": field, "cmap": "viridis",
                                               "vmin": 0.2, "vmax": 0.8, "to_world": field_to_world}}
    scene = mt.load_dict(_scene({"type": "trilinear", "data": _sphere_volume(), "iso": 0.8, "to_world": BOX,
                                 "bsdf": bsdf}))
    albedo, position = _albedo_and_position(scene)
    assert len(position) > 100
    assert np.abs(np.linalg.norm(position, axis=1) - 0.8).max() < 0.02  # on the sphere
    matrix = np.array(field_to_world.matrix, dtype=np.float64) @ np.diag([1 / 7, 1 / 6, 1 / 5, 1])
    v = trilinear_numpy(field.astype(np.float64), world_to_grid(matrix, position.astype(np.float64)))
    np.testing.assert_allclose(albedo, cmap_numpy("viridis", v, 0.2, 0.8), atol=1e-4)


def test_tetrahedral_shape_and_mitsuba_sphere(field):
    """The same texture on a tetrahedral shape (iso_aov) and on Mitsuba's own sphere with
    Mitsuba's own aov integrator: albedo = the map of the field at the hit."""
    tex = {"type": "colormap", "data": field, "cmap": "cividis", "vmin": 0.1, "vmax": 0.9, "to_world": BOX}
    rng = np.random.default_rng(6)
    points = rng.random((3000, 3)) * 2 - 1
    values = np.linalg.norm(points, axis=1)
    from scipy.spatial import Delaunay

    tet = mt.load_dict(_scene({"type": "tetrahedral", "points": points, "tets": Delaunay(points).simplices,
                               "values": values, "iso": 0.7, "bsdf": {"type": "diffuse", "reflectance": tex}}))
    # through mt.load_dict for the numpy data, then rendered by Mitsuba's own aov integrator
    sphere = mt.load_dict(_scene({"type": "sphere", "radius": 0.7, "bsdf": {"type": "diffuse", "reflectance": tex}}))
    out = np.array(mi.render(sphere, integrator=mi.load_dict({"type": "aov", "aovs": "a:albedo,p:position"}), spp=1))
    hit = np.any(out[..., 3:6] != 0, axis=-1)
    tet_albedo, tet_position = _albedo_and_position(tet)
    for albedo, position in ((out[..., :3][hit], out[..., 3:6][hit]), (tet_albedo, tet_position)):
        assert len(position) > 100
        q = (position.astype(np.float64) + 1) / 2 * [7, 6, 5]
        expected = cmap_numpy("cividis", trilinear_numpy(field.astype(np.float64), q), 0.1, 0.9)
        np.testing.assert_allclose(albedo, expected, atol=1e-4)


@pytest.mark.parametrize("integrator", ["iso_path", "iso_direct", "iso_prb"])
def test_iso_integrators_render_it(integrator, field):
    """A uniform sky lights a diffuse sphere whose reflectance is a constant-colour field; the
    image equals the one with Mitsuba's rgb texture of that colour (same rays, same samples)."""
    const = np.full((4, 4, 4), 0.5, np.float32)
    colour = linear_from_srgb(np.array(matplotlib.colormaps["viridis"](0.5)[:3]))

    def image(reflectance):
        d = _scene({"type": "trilinear", "data": _sphere_volume(), "iso": 0.8, "to_world": BOX,
                    "bsdf": {"type": "diffuse", "reflectance": reflectance}}, res=16)
        d["integrator"] = {"type": integrator, **({} if integrator == "iso_direct" else {"max_depth": 3})}
        d["sky"] = {"type": "constant"}
        return np.array(mt.render(mt.load_dict(d), spp=4, seed=1))

    got = image({"type": "colormap", "data": const, "vmin": 0, "vmax": 1, "to_world": BOX})
    ref = image({"type": "rgb", "value": colour.tolist()})
    assert got[..., :3].max() > 0.05
    np.testing.assert_allclose(got, ref, atol=1e-4)


def test_mitsuba_volume_texture_on_an_isosurface():
    """Mitsuba's own ``volume`` texture with a ``gridvolume`` of a linear ramp (x mapped to
    [0, 1] over the grid box): its albedo at each hit of a trilinear sphere is the ramp at the hit."""
    n = 9
    ramp = np.broadcast_to(np.linspace(0, 1, n, dtype=np.float32)[None, None, :, None], (n, n, n, 1)).copy()
    grid_box = T().translate([-1, -1, -1]).scale(2)
    bsdf = {"type": "diffuse", "reflectance": {"type": "volume", "volume": {
        "type": "gridvolume", "data": mi.TensorXf(ramp), "to_world": grid_box, "filter_type": "trilinear"}}}
    scene = mt.load_dict(_scene({"type": "trilinear", "data": _sphere_volume(), "iso": 0.8, "to_world": BOX,
                                 "bsdf": bsdf}))
    albedo, position = _albedo_and_position(scene)
    assert len(position) > 100
    # gridvolume puts sample i at the centre of cell i of n over the box: ramp value (u * n - 0.5) / (n - 1)
    u = (position[:, 0].astype(np.float64) + 1) / 2
    expected = np.clip((u * n - 0.5) / (n - 1), 0, 1)
    np.testing.assert_allclose(albedo, np.repeat(expected[:, None], 3, axis=1), atol=1e-4)


# -- scene files and dicts -----------------------------------------------------
SCENE_XML = """<scene version="3.0.0">
    <sensor type="perspective"><float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0.5, 0.8, 3.5" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="16"/>
            <rfilter type="box"/></film></sensor>
    <integrator type="{integrator}"><string name="aovs" value="a:albedo,p:position"/></integrator>
    {shape}
</scene>"""

TEXTURE_XML = """<bsdf type="diffuse"><texture type="colormap" name="reflectance" id="field">
    <string name="filename" value="{filename}"/><string name="cmap" value="viridis"/>
    <float name="vmin" value="0.2"/><float name="vmax" value="0.8"/>
    <transform name="to_world"><scale value="2"/><translate value="-1, -1, -1"/></transform>
</texture></bsdf>"""


@pytest.mark.parametrize("kind", ["trilinear", "sphere"])
def test_xml_relative_filename_matches_dict(kind, field, tmp_path, monkeypatch):
    """A scene file naming the field relative to itself (loaded from another folder), with an
    isosurface shape and with only Mitsuba's sphere: the same image as the dict with the array."""
    folder = tmp_path / "scene"
    folder.mkdir()
    np.save(folder / "field.npy", field)
    np.save(folder / "sphere.npy", _sphere_volume())
    texture = TEXTURE_XML.format(filename="field.npy")
    if kind == "trilinear":
        shape = (f'<shape type="trilinear"><string name="filename" value="sphere.npy"/><float name="iso" value="0.8"/>'
                 f'<transform name="to_world"><scale value="2"/><translate value="-1, -1, -1"/></transform>{texture}</shape>')
    else:
        shape = f'<shape type="sphere"><float name="radius" value="0.8"/>{texture}</shape>'
    integrator = "iso_aov" if kind == "trilinear" else "aov"
    (folder / "scene.xml").write_text(SCENE_XML.format(shape=shape, integrator=integrator))
    monkeypatch.chdir(tmp_path)
    from_xml = np.array(mt.render(mt.load_file(folder / "scene.xml"), spp=1))
    tex = {"type": "colormap", "data": field, "vmin": 0.2, "vmax": 0.8, "to_world": BOX}
    d = _scene({"type": "trilinear", "data": _sphere_volume(), "iso": 0.8, "to_world": BOX,
                "bsdf": {"type": "diffuse", "reflectance": tex}} if kind == "trilinear" else
               {"type": "sphere", "radius": 0.8, "bsdf": {"type": "diffuse", "reflectance": tex}}, res=16)
    d["integrator"] = {"type": integrator, "aovs": "a:albedo,p:position"}
    from_dict = np.array(mt.render(mt.load_dict(d), spp=1))
    assert np.any(from_xml[..., :3] > 0)
    np.testing.assert_allclose(from_xml, from_dict, atol=1e-5)


def test_dict_takes_a_top_level_texture_reference(field):
    """A texture declared at the scene's top level and referenced by id ('ref') gets its numpy data converted too."""
    d = _scene({"type": "trilinear", "data": _sphere_volume(), "iso": 0.8, "to_world": BOX,
                "bsdf": {"type": "diffuse", "reflectance": {"type": "ref", "id": "tex"}}})
    d["tex"] = {"type": "colormap", "data": field, "to_world": BOX}
    albedo, _ = _albedo_and_position(mt.load_dict(d))
    assert albedo.std() > 0.01


# -- bad input --------------------------------------------------------------------
def _texture(**kw):
    return mt.load_dict({"type": "colormap", **kw})


BAD_SCENE = """<scene version="3.0.0">
    <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="8"/><integer name="height" value="8"/>
    </film></sensor>
    <shape type="trilinear" id="ball"><string name="filename" value="sphere.npy"/><float name="iso" value="0.8"/>
        <bsdf type="diffuse"><texture type="colormap" name="reflectance" id="field">{options}</texture></bsdf>
    </shape>
</scene>"""

FIELD = '<string name="filename" value="field.npy"/>'
BAD_OPTIONS = {
    "misspelt cmap": (FIELD + '<string name="cmap" value="virdis"/>',
                      r"colormap texture 'field': 'cmap' 'virdis' is not a matplotlib colour map; did you mean viridis"
                      r".*\? e\.g\. viridis, magma, plasma"),
    "unknown cmap": (FIELD + '<string name="cmap" value="xyzzy"/>',
                     r"colormap texture 'field': 'cmap' 'xyzzy' is not a matplotlib colour map; e\.g\. viridis, magma"),
    "vmin = vmax": (FIELD + '<float name="vmin" value="1"/><float name="vmax" value="1"/>',
                    r"colormap texture 'field': expected 'vmin' < 'vmax', got vmin=1, vmax=1"),
    "vmin above the data": (FIELD + '<float name="vmin" value="2"/>',
                            r"colormap texture 'field': expected 'vmin' < 'vmax', got vmin=2, vmax=0\.9"),
    "no field": ('<string name="cmap" value="viridis"/>',
                 r"colormap texture 'field': give exactly one of 'filename', 'data' or 'dataset'$"),
    "missing file": ('<string name="filename" value="nope.npy"/>', r"nope\.npy: no such file"),
    "outside": (FIELD + '<string name="outside" value="wrap"/>',
                r"colormap texture 'field': 'outside' must be one of clamp, nan, got 'wrap'"),
    "placement": (FIELD + '<string name="placement" value="world"/>',
                  r"colormap texture 'field': 'placement' must be one of unit, volume, got 'world'"),
    "no overlap": (FIELD + '<transform name="to_world"><translate value="3, 0, 0"/></transform>',
                   r"colormap texture 'field' \(field .*field\.npy\): its box \[3, 0, 0\] - \[4, 1, 1\] does not "
                   r"overlap trilinear shape 'ball''s bounding box \[0, 0, 0\] - \[1, 1, 1\]"),
}


@pytest.mark.parametrize("case", list(BAD_OPTIONS))
def test_bad_options_are_one_line_errors_and_no_file(case, field, tmp_path, capsys):
    from mitsuba_trilinear import cli

    np.save(tmp_path / "field.npy", np.clip(field, 0.1, 0.9))
    np.save(tmp_path / "sphere.npy", _sphere_volume(8))
    options, message = BAD_OPTIONS[case]
    (tmp_path / "scene.xml").write_text(BAD_SCENE.format(options=options))
    out = tmp_path / "out.exr"
    status = cli.main(["render", str(tmp_path / "scene.xml"), "-o", str(out), "--spp", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status != 0 and len(err) == 1 and err[0].startswith("mitsuba-trilinear: error: "), err
    assert __import__("re").search(message, err[0]), err[0]
    assert not out.exists() and not out.with_suffix(".png").exists()


@pytest.mark.parametrize("kw, message", [
    ({"vmin": float("nan")}, r"colormap texture '<unnamed>': 'vmin' must be finite, got nan"),
    ({"nan_color": [1.0, float("nan"), 0.0]},
     r"colormap texture '<unnamed>': 'nan_color' must be three finite numbers, got \[1.0, nan, 0.0\]"),
    ({"data": np.full((3, 3, 3), 2.0, np.float32)}, None),  # a constant field: vmax = vmin + 1
])
def test_bad_python_values(kw, message, field):
    if message is None:
        assert str(_texture(**kw)).split("vmin=")[1].startswith("2, vmax=3,")
        return
    with pytest.raises(Exception, match=message):
        _texture(data=field, **kw)


def test_missing_and_unreadable_fields(tmp_path):
    with pytest.raises(Exception, match=r"colormap texture '<unnamed>': give exactly one of 'filename', 'data' or "
                                        r"'dataset'$"):
        _texture(cmap="viridis")
    with pytest.raises(Exception, match=r"nope\.npy: no such file"):
        _texture(filename=str(tmp_path / "nope.npy"))
    with pytest.raises(Exception, match=r"no finite samples, so no default 'vmin'/'vmax'"):
        _texture(data=np.full((3, 3, 3), np.nan, np.float32))


def test_missing_matplotlib_names_the_extra(field, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now raises ImportError
    with pytest.raises(Exception, match=r"'cmap' needs matplotlib, which is not installed: "
                                        r"pip install \"mitsuba-trilinear\[colormap\]\""):
        _texture(data=field)


def test_field_that_misses_the_shape(field, tmp_path):
    """A field whose box does not overlap the isosurface's box is refused at scene load, naming
    the texture, its file and both boxes (dict and XML); a Mitsuba sphere is not checked."""
    far = T().translate([5, 5, 5])
    d = _scene({"type": "trilinear", "data": _sphere_volume(), "iso": 0.8, "to_world": BOX,
                "bsdf": {"type": "diffuse", "reflectance": {"type": "colormap", "data": field, "to_world": far}}})
    with pytest.raises(ValueError, match=r"colormap texture 'reflectance' \(field colormap texture 'reflectance' parameter "
                                         r"'data'\): its box \[5, 5, 5\] - \[6, 6, 6\] does not overlap trilinear shape "
                                         r"'shape''s bounding box \[-1, -1, -1\] - \[1, 1, 1\]"):
        mt.load_dict(d)
    np.save(tmp_path / "field.npy", field)
    np.save(tmp_path / "sphere.npy", _sphere_volume())
    texture = TEXTURE_XML.format(filename="field.npy").replace('<translate value="-1, -1, -1"/>',
                                                               '<translate value="10, 0, 0"/>')
    shape = (f'<shape type="trilinear" id="ball"><string name="filename" value="sphere.npy"/>'
             f'<float name="iso" value="0.8"/>{texture}</shape>')
    (tmp_path / "scene.xml").write_text(SCENE_XML.format(shape=shape, integrator="iso_aov"))
    with pytest.raises(ValueError, match=r"scene\.xml: colormap texture 'field' \(field .*field\.npy\): its box "
                                         r"\[10, 0, 0\] - \[12, 2, 2\] does not overlap trilinear shape 'ball''s "
                                         r"bounding box \[0, 0, 0\] - \[1, 1, 1\]"):
        mt.load_file(tmp_path / "scene.xml")
    sphere = _scene({"type": "sphere", "bsdf": {"type": "diffuse", "reflectance": {
        "type": "colormap", "data": field, "to_world": far}}})
    mt.load_dict(sphere)


# -- other variants and the example ------------------------------------------------
def test_spectral_and_mono_variants_match_mitsubas_rgb_texture():
    """In llvm_ad_spectral, a constant field's colour equals Mitsuba's own srgb texture of that
    colour (the sRGB spectral model) at the same wavelengths; in llvm_ad_mono, its luminance
    (a separate process: other variants)."""
    code = textwrap.dedent("""
        import drjit as dr, mitsuba as mi, numpy as np, matplotlib
        import mitsuba_trilinear as mt
        mt.plugins.register("llvm_ad_spectral")
        c = np.array(matplotlib.colormaps["magma"](64 / 255)[:3])
        c = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
        # 64/255: a node of the 256-colour table, whose colour matplotlib gives for it
        tex = mt.load_dict({"type": "colormap", "data": np.full((3, 3, 3), 64 / 255, np.float32), "cmap": "magma",
                            "vmin": 0, "vmax": 1})
        ref = mi.load_dict({"type": "srgb", "color": c.tolist()})
        si = dr.zeros(mi.SurfaceInteraction3f, 4)
        si.p = mi.Point3f(0.5, 0.5, 0.5)
        si.wavelengths = mi.Spectrum([400, 450, 500, 550], [600, 650, 700, 420], [480, 520, 580, 620], [660, 690, 410, 530])
        a, b = np.array(tex.eval(si)), np.array(ref.eval(si))
        assert np.abs(a - b).max() < 1e-4 * max(1, np.abs(b).max()), (a, b)
        assert np.allclose(np.array(tex.eval_3(si)), c[:, None], atol=1e-5)
        mt.plugins.register("llvm_ad_mono")  # monochrome: the luminance, as Mitsuba's own srgb texture
        tex = mt.load_dict({"type": "colormap", "data": np.full((3, 3, 3), 64 / 255, np.float32), "cmap": "magma",
                            "vmin": 0, "vmax": 1})
        ref = mi.load_dict({"type": "srgb", "color": c.tolist()})
        si = dr.zeros(mi.SurfaceInteraction3f, 2)
        si.p = mi.Point3f(0.5, 0.5, 0.5)
        a, b = np.array(tex.eval(si)), np.array(ref.eval(si))
        assert np.abs(a - b).max() < 1e-5, (a, b)
        print("ok")
    """)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr[-2000:]


def test_example_scene_renders():
    """scenes/mri_brain_colormap.xml at 16x16 renders; at hits of its brain surface (camera rays,
    the shape's own intersection) the texture's colour is numpy's trilinear grey-matter map at
    the hit (back in MNI millimetres) through viridis, 0..128."""
    from mitsuba_trilinear.data import scans
    from mitsuba_trilinear.plugins.textures import colormap_textures

    scene = mt.load_file(ROOT / "scenes" / "mri_brain_colormap.xml", res=16, spp=1)
    image = np.array(mt.render(scene, spp=1))
    assert image.shape == (16, 16, 4) and np.isfinite(image).all() and image[..., :3].max() > 0.01
    (cortex,) = iso_shapes(scene)
    (texture,) = colormap_textures(cortex.bsdf())
    u = np.linspace(0.3, 0.7, 12)
    film = mi.Point2f(*(np.array(a, dtype=np.float32).ravel() for a in np.meshgrid(u, u)))
    ray, _ = scene.sensors()[0].sample_ray(0.0, 0.5, film, mi.Point2f(0.5, 0.5))
    si = cortex.compute_interaction(ray, cortex.intersect_preliminary(ray))
    hit = np.isfinite(np.array(si.t))
    assert hit.sum() > 60
    position = np.array(si.p).T[hit].astype(np.float64)
    to_world = T().translate([0, -0.1125, 0.2125]).rotate([0, 1, 0], 180).rotate([1, 0, 0], -90).scale(0.0125)
    gm = scans.load("mni152_gm")
    matrix = np.array(to_world.matrix, dtype=np.float64) @ gm.grid_to_world
    v = trilinear_numpy(gm.values.astype(np.float64), world_to_grid(matrix, position))
    assert np.ptp(v) > 50  # the map varies over the surface
    np.testing.assert_allclose(np.array(texture.eval(si)).T[hit], cmap_numpy("viridis", v, 0.0, 128.0), atol=2e-3)
