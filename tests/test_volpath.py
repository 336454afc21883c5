"""The ``iso_volpath`` integrator: media bounded by isosurfaces.

Every render comparison is against Mitsuba's own ``volpath`` on the same scene
built from Mitsuba's ``sphere`` (radius 0.8): the isosurface spheres are the
level 0.8 of a grid of distances to the centre (``inside = below``), fine
enough that their geometric error (< 0.1 % of the radius) is far below the
noise. Each estimator renders K independent images; block means and the image
mean must agree within a z-limit derived from the measured spread
(Bonferroni-corrected), and the comparison must be able to see a 4 % change
(its power), so a pass is not just noise.
"""

from __future__ import annotations

from pathlib import Path
from statistics import NormalDist

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear.plugins.base import iso_shapes
from mitsuba_trilinear.plugins.integrators import common
from mitsuba_trilinear.scene.policy import IntegratorSubstitution, IsoIntegratorError
from mitsuba_trilinear.tet.build import cube_grid_tets

T = mi.ScalarTransform4f
ALPHA = 1e-3  # family-wise false-alarm probability of one comparison
RADIUS = 0.8
N = 48  # grid samples per axis over [-1, 1]^3
GRID_TO_WORLD = T().translate([-1.0, -1.0, -1.0]).scale(2.0)  # unit placement -> [-1, 1]^3


def _distances(n: int = N, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    x = np.linspace(-1.0, 1.0, n)
    z, y, xx = np.meshgrid(x, x, x, indexing="ij")
    c = np.asarray(centre)
    return np.sqrt((xx - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2).astype(np.float32)


def _fog(albedo=0.8, sigma_t=2.0, g=0.3, scale=1.0) -> dict:
    def value(v):
        return {"type": "rgb", "value": v} if isinstance(v, list) else v

    return {"type": "homogeneous", "albedo": value(albedo), "sigma_t": value(sigma_t), "scale": scale,
            "phase": {"type": "hg", "g": g}}


def _boundary(kind: str, bsdf: dict, interior: dict) -> dict:
    """The radius-0.8 sphere as ``kind``: Mitsuba's ``sphere``, ``trilinear`` or ``tetrahedral``."""
    if kind == "sphere":
        return {"type": "sphere", "radius": RADIUS, "bsdf": bsdf, "interior": interior}
    if kind == "trilinear":
        return {"type": "trilinear", "data": _distances(), "iso": RADIUS, "inside": "below",
                "to_world": GRID_TO_WORLD, "bsdf": bsdf, "interior": interior}
    n = 28  # 6 tets per cell; piecewise-linear error ~0.1 % of the radius
    mesh = cube_grid_tets(_distances(n), spacing=2.0 / (n - 1), offset=(-1.0, -1.0, -1.0))
    return {"type": "tetrahedral", "mesh": mesh, "iso": RADIUS, "inside": "below", "bsdf": bsdf, "interior": interior}


def _scene(ball: dict, integrator: dict, res: int = 24, extra: dict | None = None, sensor_medium=None) -> dict:
    sensor = {"type": "perspective", "fov": 32, "to_world": T().look_at([0, 0.6, 4.0], [0, 0, 0], [0, 1, 0]),
              "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
              "sampler": {"type": "independent"}}
    if sensor_medium is not None:
        sensor["medium"] = sensor_medium
    d = {"type": "scene", "integrator": integrator, "sensor": sensor, "ball": ball,
         "env": {"type": "constant", "radiance": 0.25},
         "light": {"type": "point", "position": [2.0, 3.0, 3.0], "intensity": 10.0}}
    d.update(extra or {})
    return d


def _load(d: dict) -> mi.Scene:
    """Our loader for scenes with isosurfaces, Mitsuba's for the references."""
    has_iso = any(isinstance(v, dict) and v.get("type") in ("trilinear", "tetrahedral") for v in d.values())
    return mt.load_dict(d) if has_iso else mi.load_dict(d)


def _renders(d: dict, spp: int, k: int = 6) -> np.ndarray:
    scene = _load(d)
    return np.stack([np.array(mi.render(scene, spp=spp, seed=s)) for s in range(k)]).astype(np.float64)


def _z(a: np.ndarray, b: np.ndarray, block: int) -> tuple[np.ndarray, np.ndarray]:
    """z-scores of mean(a) - mean(b) per ``block`` x ``block`` pixel block and over the image
    (per channel); each image of a stack is one independent estimate."""
    def stat(x, sel):
        per_image = x[:, sel].mean(axis=1)  # (K, C)
        return per_image.mean(0), per_image.var(0, ddof=1) / len(x)

    h, w = a.shape[1:3]
    scores = []
    sels = [np.s_[y:y + block, x:x + block] for y in range(0, h, block) for x in range(0, w, block)]
    for sel in sels + [np.s_[:, :]]:
        mask = np.zeros((h, w), bool)
        mask[sel] = True
        (ma, va), (mb, vb) = stat(a, mask), stat(b, mask)
        scores.append((ma - mb) / np.sqrt(va + vb + 1e-12))
    return np.array(scores[:-1]), scores[-1]


def assert_same_radiance(ours: np.ndarray, ref: np.ndarray, block: int = 8, power_scale: float = 1.04) -> str:
    """Assert two stacks of renders estimate the same image; return the measured figures."""
    zb, zg = _z(ours, ref, block)
    limit = NormalDist().inv_cdf(1 - ALPHA / (2 * (zb.size + zg.size)))
    se = lambda x: x.mean(axis=(1, 2, 3)).std(ddof=1) / np.sqrt(len(x))  # noqa: E731
    figures = (f"mean {ours.mean():.4f} +- {se(ours):.4f} (ours) vs {ref.mean():.4f} +- {se(ref):.4f} (volpath); "
               f"max block |z| {np.abs(zb).max():.2f}, image z {np.round(zg, 2)}, limit {limit:.2f}")
    assert np.abs(zb).max() < limit and np.abs(zg).max() < limit, f"estimators differ: {figures}"
    zb_s, zg_s = _z(ours, ref * power_scale, block)
    assert max(np.abs(zb_s).max(), np.abs(zg_s).max()) > limit, f"comparison too noisy to be meaningful: {figures}"
    return figures


def _compare(ball_ours: dict, ball_ref: dict, integrator: dict, spp: int, **kw) -> str:
    """Renders of ``ball_ours`` by ``iso_volpath`` against ``ball_ref`` by ``volpath`` (same settings)."""
    ours = _renders(_scene(ball_ours, {"type": "iso_volpath", **integrator}, **kw), spp)
    ref = _renders(_scene(ball_ref, {"type": "volpath", **integrator}, **kw), spp)
    return assert_same_radiance(ours, ref)


# ---------------------------------------------------------------------------
# Against Mitsuba's volpath
# ---------------------------------------------------------------------------


def test_dielectric_trilinear_sphere_with_scattering_interior_matches_volpath():
    """The issue's test: glass sphere full of scattering fog, trilinear vs Mitsuba's sphere."""
    bsdf = {"type": "dielectric", "int_ior": 1.33}
    print(_compare(_boundary("trilinear", bsdf, _fog()), _boundary("sphere", bsdf, _fog()), {"max_depth": 64}, spp=64))


def test_null_boundary_with_chromatic_medium_matches_volpath():
    """A null isosurface as a pure medium boundary; RGB extinction (volpath's spectral weights)."""
    fog = _fog(albedo=[0.9, 0.7, 0.5], sigma_t=[0.2, 0.5, 1.0], scale=5.0, g=-0.2)
    null = {"type": "null"}
    print(_compare(_boundary("trilinear", null, fog), _boundary("sphere", null, dict(fog)), {"max_depth": 64}, spp=64))


@pytest.mark.slow  # ~10 s: kernels of its own
def test_tetrahedral_boundary_matches_volpath():
    bsdf = {"type": "roughdielectric", "alpha": 0.2, "int_ior": 1.5}
    print(_compare(_boundary("tetrahedral", bsdf, _fog()), _boundary("sphere", bsdf, _fog()), {"max_depth": 64}, spp=64))


@pytest.mark.parametrize("settings", [{"max_depth": 1}, {"max_depth": 3, "hide_emitters": True}, {"max_depth": 2, "rr_depth": 1}])
def test_depth_and_hidden_emitters_match_volpath(settings):
    """max_depth counts medium and surface scattering but not null crossings; hidden emitters
    (an area light in view and the environment) vanish only from camera rays."""
    lamp = {"lamp": {"type": "rectangle", "to_world": T().translate([0.0, 1.4, -1.0]).rotate([1, 0, 0], 70).scale(0.6),
                     "emitter": {"type": "area", "radiance": 4.0}}}
    fog = _fog(albedo=0.95, sigma_t=3.0)
    null = {"type": "null"}
    spp = 96 if settings.get("hide_emitters") else 32  # a darker image: more samples for the same power
    print(_compare(_boundary("trilinear", null, fog), _boundary("sphere", null, dict(fog)), settings, spp=spp, extra=lamp))


@pytest.mark.slow  # ~10 s: kernels of its own
def test_camera_medium_matches_volpath():
    """The sensor's ``medium``: the camera sits inside a large null isosurface sphere filled with fog
    (world radius 3.2 around a small diffuse ball)."""
    fog = dict(albedo=0.7, sigma_t=0.25, g=0.0)
    big = {"type": "trilinear", "data": _distances(24), "iso": RADIUS, "inside": "below",
           "to_world": T().scale(4.0) @ GRID_TO_WORLD, "bsdf": {"type": "null"}, "interior": _fog(**fog)}
    big_ref = {"type": "sphere", "radius": 4.0 * RADIUS, "bsdf": {"type": "null"}, "interior": _fog(**fog)}
    inner = {"small": {"type": "sphere", "radius": 0.5, "bsdf": {"type": "diffuse", "reflectance": 0.6}}}
    ours = _renders(_scene(big, {"type": "iso_volpath"}, extra=inner, sensor_medium=_fog(**fog)), spp=32)
    ref = _renders(_scene(big_ref, {"type": "volpath"}, extra=inner, sensor_medium=_fog(**fog)), spp=32)
    print(assert_same_radiance(ours, ref))


def test_isosurface_inside_a_mitsuba_medium_matches_volpath():
    """A diffuse trilinear ball inside fog bounded by Mitsuba's null ``sphere``: shadow rays from
    the isosurface cross Mitsuba's null boundary; the isosurface is no medium transition."""
    fog = {"type": "homogeneous", "albedo": 0.9, "sigma_t": 0.6}
    ball = {"small": {"type": "trilinear", "data": _distances(32), "iso": RADIUS, "inside": "below",
                      "to_world": T().scale(0.5) @ GRID_TO_WORLD, "bsdf": {"type": "diffuse", "reflectance": 0.7}}}
    ball_ref = {"small": {"type": "sphere", "radius": 0.5 * RADIUS, "bsdf": {"type": "diffuse", "reflectance": 0.7}}}
    fogball = {"type": "sphere", "radius": 1.2, "bsdf": {"type": "null"}, "interior": fog}
    ours = _renders(_scene(fogball, {"type": "iso_volpath"}, extra=ball), spp=32)
    ref = _renders(_scene(dict(fogball, interior=dict(fog)), {"type": "volpath"}, extra=ball_ref), spp=32)
    print(assert_same_radiance(ours, ref))


# ---------------------------------------------------------------------------
# Heterogeneous media: the scan itself as density
# ---------------------------------------------------------------------------

#: An off-centre ball, so that flipped or shifted density axes would show.
CENTRE = (0.15, -0.1, 0.05)


def _scan_medium(scan, **placement) -> dict:
    """``heterogeneous`` medium whose density is the scan (distances: 0 at the centre, 0.8 on the surface)."""
    return {"type": "heterogeneous", "albedo": 0.8, "scale": 5.0,
            "sigma_t": {"type": "gridvolume", "data": scan, "to_world": GRID_TO_WORLD, **placement}}


def test_gridvolume_of_the_scan_lines_up_with_its_isosurface():
    """A gridvolume given the shape's scan (numpy or Volume) and to_world: Mitsuba's own lookup
    equals the iso value on the isosurface hits and the trilinear interpolant of the samples
    (numpy) at random points."""
    scan = _distances(24, CENTRE)
    scene = mt.load_dict({"type": "scene", "ball": {"type": "trilinear", "data": scan, "iso": 0.5, "inside": "below",
                                                    "to_world": GRID_TO_WORLD}})
    rng = np.random.default_rng(5)
    n = 4096
    o = rng.normal(size=(n, 3))
    o = 3.0 * o / np.linalg.norm(o, axis=1, keepdims=True)
    target = np.asarray(CENTRE) + 0.3 * rng.uniform(-1, 1, size=(n, 3))
    d = target - o
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, k]) for k in range(3))),
                   mi.Vector3f(*(mi.Float(d[:, k] / np.linalg.norm(d, axis=1)) for k in range(3))))
    si, on_iso = common.intersect(scene, iso_shapes(scene), ray)
    assert np.array(on_iso).mean() > 0.9
    for data in (scan, mt.Volume(scan)):
        volume = mt.load_dict({"type": "gridvolume", "data": data, "placement": "unit", "to_world": GRID_TO_WORLD})
        it = dr.zeros(mi.Interaction3f, n)
        it.p = si.p
        on_surface = np.array(volume.eval_1(it))[np.array(on_iso)]
        assert np.abs(on_surface - 0.5).max() < 2e-4
        assert _off_interpolant(volume, scan, rng) < 1e-5


def _off_interpolant(volume: mi.Volume, scan: np.ndarray, rng) -> float:
    """Largest difference, at random points, between ``volume`` and numpy's trilinear
    interpolation of ``scan`` placed over [-1, 1]^3 (sample [0, 0, 0] at (-1, -1, -1))."""
    n, m = 4096, scan.shape[0] - 1
    idx = rng.uniform(0, m, size=(n, 3))
    it = dr.zeros(mi.Interaction3f, n)
    it.p = mi.Point3f(*(mi.Float(-1.0 + 2.0 * idx[:, k] / m) for k in range(3)))
    i0 = np.minimum(np.floor(idx).astype(int), m - 1)
    f = idx - i0
    ref = sum(np.where(dx, f[:, 0], 1 - f[:, 0]) * np.where(dy, f[:, 1], 1 - f[:, 1])
              * np.where(dz, f[:, 2], 1 - f[:, 2]) * scan[i0[:, 2] + dz, i0[:, 1] + dy, i0[:, 0] + dx]
              for dz in (0, 1) for dy in (0, 1) for dx in (0, 1))
    return float(np.abs(np.array(volume.eval_1(it)) - ref).max())


def test_xml_gridvolume_reads_the_scan_file(tmp_path):
    """From XML, a gridvolume ``filename`` in one of our formats, placed as the shape places it:
    ``placement`` unit with the shape's ``to_world``, or the file's own spacing and offset."""
    scan = _distances(24, CENTRE)
    np.save(tmp_path / "scan.npy", scan)
    unit = """<volume version="3.0.0" type="gridvolume"><string name="filename" value="$f"/>
        <transform name="to_world"><scale value="2"/><translate value="-1, -1, -1"/></transform></volume>"""
    placed = """<volume version="3.0.0" type="gridvolume"><string name="filename" value="$f"/>
        <float name="spacing" value="$s"/><point name="offset" value="-1, -1, -1"/></volume>"""
    rng = np.random.default_rng(8)
    for text, params in ((unit, {}), (placed, {"s": str(2.0 / 23)})):
        volume = mt.load_string(text, f=str(tmp_path / "scan.npy"), **params)
        assert _off_interpolant(volume, scan, rng) < 2e-5
    assert not list(tmp_path.glob("*.vol"))
    stent = mt.load_string('<volume version="3.0.0" type="gridvolume"><string name="dataset" value="stent"/></volume>')
    assert np.array_equal(np.array(mi.traverse(stent)["data"])[..., 0], mt.data.scans.load("stent").values)
    with pytest.raises(ValueError, match="gridvolume .*'placement' must be one of"):
        mt.load_string(unit.replace("</volume>", '<string name="placement" value="world"/></volume>'),
                       f=str(tmp_path / "scan.npy"))


@pytest.mark.slow  # ~10 s: kernels of its own
def test_heterogeneous_scan_density_matches_volpath():
    """The scan as the density of the medium its own isosurface bounds (dielectric boundary)."""
    scan = _distances(N, CENTRE)
    bsdf = {"type": "dielectric", "int_ior": 1.2}
    ball = {"type": "trilinear", "data": scan, "iso": RADIUS, "inside": "below", "to_world": GRID_TO_WORLD,
            "bsdf": bsdf, "interior": _scan_medium(mt.Volume(scan), placement="unit")}
    ref = {"type": "sphere", "radius": RADIUS, "to_world": T().translate(list(CENTRE)), "bsdf": bsdf,
           "interior": _scan_medium(scan)}
    ours = _renders(_scene(ball, {"type": "iso_volpath", "max_depth": 64}), spp=48)
    # The reference's gridvolume goes through the same rewrite (checked above), loaded by Mitsuba.
    ref = _renders(mt.scene.dicts.rewrite_dict(_scene(ref, {"type": "volpath", "max_depth": 64}))[0], spp=48)
    print(assert_same_radiance(ours, ref))


def test_media_scene_file_density_lines_up_with_its_isosurface():
    """``scenes/blobs_media.xml``: the glass blobs' interior density is the shape's own file
    (gridvolume ``filename`` rewritten by the XML loader); on the isosurface the medium's
    extinction is ``scale * iso``."""
    scene_file = Path(__file__).resolve().parent.parent / "scenes" / "blobs_media.xml"
    with pytest.warns(IntegratorSubstitution):
        scene = mt.load_file(scene_file, res=8)
    assert type(scene.integrator()).PLUGIN == "iso_volpath"
    shape = iso_shapes(scene)[0]
    medium = shape.interior_medium()
    data = np.array(mi.traverse(medium)["sigma_t.data"])[..., 0]
    assert np.array_equal(data, np.load(scene_file.parent / "data" / "blobs_cube.npy"))
    rng = np.random.default_rng(2)
    n = 2048
    o = rng.normal(size=(n, 3))
    o = 3.0 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.uniform(-0.6, 0.6, size=(n, 3)) - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, k]) for k in range(3))), mi.Vector3f(*(mi.Float(d[:, k]) for k in range(3))))
    si, on_iso = common.intersect(scene, [shape], ray)
    mei = dr.zeros(mi.MediumInteraction3f, n)
    mei.p = si.p
    sigma_t = np.array(medium.get_scattering_coefficients(mei, on_iso)[2])[0][np.array(on_iso)]
    assert np.array(on_iso).sum() > 200
    assert np.abs(sigma_t / 12.0 - shape.iso).max() < 1e-3


# ---------------------------------------------------------------------------
# Loader policy and parameters
# ---------------------------------------------------------------------------


def test_loader_replaces_volpath(tmp_path):
    d = _scene(_boundary("trilinear", {"type": "null"}, _fog()), {"type": "volpath", "max_depth": 7, "rr_depth": 3})
    with pytest.warns(IntegratorSubstitution, match="'volpath' .*replaced by 'iso_volpath'"):
        scene = mt.load_dict(d)
    integrator = scene.integrator()
    assert type(integrator).PLUGIN == "iso_volpath"
    assert (integrator.max_depth, integrator.rr_depth, integrator.hide_emitters) == (7, 3, False)
    np.save(tmp_path / "ball.npy", _distances(8))
    (tmp_path / "scene.xml").write_text("""<scene version="3.0.0">
        <integrator type="volpath"><boolean name="hide_emitters" value="true"/></integrator>
        <shape type="trilinear"><string name="filename" value="ball.npy"/><float name="iso" value="0.8"/>
            <string name="inside" value="below"/><bsdf type="null"/>
            <medium type="homogeneous" name="interior"><float name="sigma_t" value="2"/></medium></shape>
    </scene>""")
    with pytest.warns(IntegratorSubstitution, match="'volpath'"):
        scene = mt.load_file(tmp_path / "scene.xml")
    assert type(scene.integrator()).PLUGIN == "iso_volpath" and scene.integrator().hide_emitters
    shape = iso_shapes(scene)[0]
    assert shape.is_medium_transition() and shape.interior_medium().is_homogeneous()
    with pytest.raises(IsoIntegratorError, match="'volpath', which are replaced by .*iso_volpath"):
        mt.load_dict({**d, "integrator": {"type": "ptracer"}})


def test_bad_parameters():
    for props, message in (({"max_depth": -2}, "max_depth"), ({"rr_depth": 0}, "rr_depth"),
                           ({"hide_emitter": True}, "unknown parameter")):
        with pytest.raises((ValueError, RuntimeError), match=message):
            mi.load_dict({"type": "iso_volpath", **props})
    with pytest.raises(ValueError, match="gridvolume 'sigma_t'.*'placement'"):
        mt.load_dict(_scene(_boundary("trilinear", {"type": "null"}, {
            "type": "heterogeneous", "sigma_t": {"type": "gridvolume", "data": _distances(8), "placement": "world"}}),
            {"type": "iso_volpath"}))
