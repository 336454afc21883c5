"""Topology of the trilinear interpolant (mitsuba_trilinear/topo): critical points and Betti
numbers, against fields of known topology and against an independent count (marching cubes
on the interpolant sampled 8 times finer, tests/helpers/topology.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import mitsuba_trilinear as mt
from mitsuba_trilinear.topo import topology
from mitsuba_trilinear.topo.critical import critical_set
from mitsuba_trilinear.topo.field import perturbed
from tests.helpers.topology import fine_betti

import tests.test_fuzz_loaders  # noqa: F401  (the hypothesis profiles)


def _grid(n: int, half: float = 1.5):
    g = np.linspace(-half, half, n)
    return np.meshgrid(g, g, g, indexing="ij")  # Z, Y, X


def _longest_intervals(topo, values, share=0.03):
    span = float(np.ptp(values))  # 0 for a constant volume: its intervals are the tie-break's only
    return [(a, b, betti) for a, b, betti in topo.intervals() if span > 0 and b - a >= share * span]


# -- fields of known topology ---------------------------------------------------------------

def test_sphere_torus_and_nested_shells():
    z, y, x = _grid(24)
    r = np.sqrt(x * x + y * y + z * z)
    assert topology(-r * r).betti(-1.0) == (1, 0, 1)
    torus = -((np.sqrt(x * x + y * y) - 0.8) ** 2 + z * z)
    assert topology(torus).betti(-0.35 ** 2) == (1, 2, 1)
    shells = -(r - 0.9) ** 2  # {f = -0.04}: spheres of radius 0.7 and 1.1, one inside the other
    assert topology(shells).betti(-0.04) == (2, 0, 2)


def test_surfaces_cut_by_the_box_are_open():
    z, y, x = _grid(12)
    assert topology(z).betti(0.1) == (1, 0, 0)  # a plane: a disk
    assert topology(x * x + y * y).betti(1.0) == (1, 1, 0)  # a cylinder, open at both ends
    assert topology(z).betti(5.0) == (0, 0, 0)  # above every sample: no surface


def test_two_gaussians_merge_at_their_saddle():
    z, y, x = _grid(33)
    f = np.exp(-((x - 0.6) ** 2 + y * y + z * z) / 0.1) + np.exp(-((x + 0.6) ** 2 + y * y + z * z) / 0.1)
    topo = topology(f)
    saddle = 2 * np.exp(-0.36 / 0.1)  # the analytic field's, at the origin
    peak = f.max()
    assert topo.betti(0.5 * (saddle + peak)) == (2, 0, 2)
    assert topo.betti(0.5 * saddle) == (1, 0, 1)
    merge = [c for c in topo.changes if c.before == (1, 0, 1) and c.after == (2, 0, 2)]
    assert len(merge) == 1 and abs(merge[0].value - saddle) < 0.02 * saddle, merge
    # a saddle of the interpolant sits there, at the midpoint between the blobs
    at = topo.critical_points[np.isclose(topo.critical_points["value"], merge[0].value)]
    assert len(at) == 1 and at["kind"][0] == "saddle" and at["index"][0] == 2  # two ways down: between maxima
    np.testing.assert_allclose(at["position"][0], [16, 16, 16], atol=0.5)  # grid units: an array's placement


def test_merge_trees_of_two_gaussians():
    z, y, x = _grid(20)
    f = np.exp(-((x - 0.6) ** 2 + y * y + z * z) / 0.1) + np.exp(-((x + 0.6) ** 2 + y * y + z * z) / 0.1)
    topo = topology(f)
    join = topo.merge_tree("join")
    top = join[join["value"] > 0.05]  # the two blobs; the rest are joins near the box's corners
    leaves, meet = top[top["kind"] == "maximum"], top[top["kind"] == "join"]
    assert len(leaves) == 2 and len(meet) == 1
    (merge,) = [c for c in topo.changes if c.before == (1, 0, 1) and c.after == (2, 0, 2)]
    assert np.isclose(meet["value"][0], merge.value, rtol=1e-6)
    meet_row = int(np.flatnonzero((join["kind"] == "join") & (join["value"] > 0.05))[0])
    assert set(leaves["parent"]) == {meet_row}
    np.testing.assert_allclose(np.sort(leaves["position"][:, 0]), [6, 13])  # the blobs' peaks, x in grid units
    # every node but the roots has a parent with a value below it; the split tree rises instead
    for tree, sign in ((join, 1), (topo.merge_tree("split"), -1)):
        child = tree["parent"] >= 0
        assert np.all(sign * (tree["value"][child] - tree["value"][tree["parent"][child]]) >= 0)
    # one root per component of the whole box's superlevel set: the box is connected
    assert np.sum(join["parent"] == -1) == 1
    with pytest.raises(ValueError, match="which: expected 'join' or 'split'"):
        topo.merge_tree("contour")


@pytest.mark.slow
def test_marschner_lobb_against_the_fine_count():
    volume = mt.data.marschner_lobb(41)
    topo = topology(volume)
    spans = sorted(_longest_intervals(topo, volume.values, 0.01), key=lambda s: s[0] - s[1])[:3]
    assert len(spans) == 3
    for a, b, betti in spans:
        assert fine_betti(volume.values, a + 0.4142 * (b - a), 4) == betti, (a, b)


# -- marching-cubes ambiguity cases: one cell -----------------------------------------------

def _cell(high: list[tuple[int, int, int]]) -> np.ndarray:
    v = np.zeros((2, 2, 2))
    for corner in high:
        v[corner] = 1.0
    return v


def test_face_saddle_of_an_ambiguous_face():
    v = _cell([(0, 0, 0), (0, 1, 1)])  # face z = 0: high on one diagonal
    v[0] += np.array([[0.0, 0.1], [0.2, 0.0]])  # break the symmetry
    topo = topology(v)
    faces = topo.critical_points[topo.critical_points["location"] == "face"]
    face = faces[np.isclose(faces["position"][:, 2], 0)]
    assert len(face) == 1 and face["kind"][0] == "saddle" and face["boundary"][0]
    a00, a01, a10, a11 = v[0, 0, 0], v[0, 0, 1], v[0, 1, 0], v[0, 1, 1]
    s = (a00 * a11 - a01 * a10) / (a00 + a11 - a01 - a10)
    assert np.isclose(face["value"][0], s)
    np.testing.assert_allclose(face["position"][0, :2], [(a00 - a10) / (a00 + a11 - a01 - a10),
                                                         (a00 - a01) / (a00 + a11 - a01 - a10)])
    # the two high corners are joined below the saddle value and apart above it
    below, above = topo.betti(s - 0.05), topo.betti(s + 0.05)
    assert (below[0], above[0]) == (1, 2)
    assert below == fine_betti(v, s - 0.05, 16) and above == fine_betti(v, s + 0.05, 16)


def test_body_saddles_of_the_tunnel_case():
    v = _cell([(0, 0, 0), (1, 1, 1)])  # two opposite corners high: a tube through the cell
    v += np.random.default_rng(3).uniform(-0.02, 0.02, v.shape)
    topo = topology(v)
    body = topo.critical_points[topo.critical_points["location"] == "body"]
    assert len(body) >= 1 and set(body["kind"]) == {"saddle"}
    for iso in np.linspace(0.05, 0.95, 13):
        assert topo.betti(iso) == fine_betti(v, iso, 16), iso
    assert {topo.betti(iso)[0] for iso in np.linspace(0.05, 0.95, 13)} == {1, 2}


# -- every field: the same as the independent count, and consistent -------------------------

VOLUMES = st.one_of(
    # values on a grid of 1e-6: float64 resolves their tie-breaks beside each other (see below)
    hnp.arrays(np.float64, st.tuples(st.integers(2, 6), st.integers(2, 6), st.integers(2, 6)),
               elements=st.floats(-1, 1).map(lambda v: round(v, 6))),
    hnp.arrays(np.int64, st.tuples(st.integers(2, 6), st.integers(2, 6), st.integers(2, 6)),
               elements=st.integers(0, 3)),  # ties everywhere
    hnp.arrays(bool, st.tuples(st.integers(2, 6), st.integers(2, 6), st.integers(2, 6))),  # masks
)


@given(values=VOLUMES)
def test_critical_points_account_for_the_whole_box(values):
    # the changes of chi over all critical points add up to chi(box) = 1, for {f >= c} and {f <= c}
    cs = critical_set(perturbed(values.astype(np.float64)))
    assert cs.upper_change.sum() == 1 and cs.lower_change.sum() == 1


@pytest.mark.slow
@given(values=VOLUMES)
def test_betti_numbers_equal_the_fine_count(values):
    values = values.astype(np.float64)
    topo = topology(values)
    for a, b, betti in _longest_intervals(topo, values):
        iso = a + 0.4142 * (b - a)  # not a midpoint: those of two samples are samples of the finer grid
        assert fine_betti(values, iso, 8) == betti, (a, b)


def test_unresolvable_dynamic_range_is_reported():
    # a plateau of zeros whose gap to the next value (1.2e-38, float32's smallest normal) is
    # 1e38 times smaller than a neighbour (1.0): its tie-break steps vanish beside 1.0 in float64
    v = np.zeros((2, 2, 2))
    v[0, 0, 0], v[0, 0, 1] = 1.0, 1.17549435e-38
    with pytest.warns(mt.topo.TopologyWarning, match="not resolved in float64"):
        assert not topology(v).resolved
    assert topology(np.random.default_rng(0).random((4, 4, 4))).resolved


def test_ties_count_equal_samples_as_above():
    v = np.zeros((3, 3, 3))
    v[1, 1, 1] = 1.0
    topo = topology(v)
    assert topo.betti(0.5) == (1, 0, 1)  # a small closed surface around the centre
    assert topo.betti(1.0) == (1, 0, 1)  # the centre sample equals iso: above it, still enclosed
    assert topo.betti(0.0) == (0, 0, 0)  # every sample is at or above: nothing below
    assert topo.betti(1.5) == (0, 0, 0)


# -- the API ---------------------------------------------------------------------------------

def test_critical_points_fields_and_world_positions():
    z, y, x = _grid(17, 1.0)
    f = np.exp(-((x - 0.25) ** 2 + (y + 0.125) ** 2 + z * z) * 8)
    spacing, offset = (0.5, 2.0, 1.0), (10.0, -4.0, 3.0)
    topo = topology(mt.Volume(f, spacing=spacing, offset=offset))
    cp = topo.critical_points
    assert cp.dtype.names == ("position", "value", "kind", "index", "location", "boundary")
    assert cp["position"].shape == (len(cp), 3) and np.all(np.diff(cp["value"]) >= 0)
    assert set(cp["kind"]) <= {"minimum", "maximum", "saddle"} and set(cp["location"]) <= {"vertex", "face", "body"}
    top = cp[(cp["kind"] == "maximum") & ~cp["boundary"]]
    assert len(top) == 1 and top["location"][0] == "vertex" and top["index"][0] == 3
    # the peak at grid sample (x, y, z) = (10, 7, 8): world offset + spacing * index
    np.testing.assert_allclose(top["position"][0], np.array(offset) + np.array(spacing) * [10, 7, 8])
    assert np.isclose(top["value"][0], np.float32(f.max()))
    assert topology(f, spacing=spacing, offset=offset).betti(0.5) == topo.betti(0.5) == (1, 0, 1)


def test_changes_and_intervals():
    z, y, x = _grid(20)
    f = np.exp(-((x - 0.6) ** 2 + y * y + z * z) / 0.1) + np.exp(-((x + 0.6) ** 2 + y * y + z * z) / 0.1)
    topo = topology(f)
    values = [c.value for c in topo.changes]
    assert values == sorted(values) and all(c.before != c.after and c.text for c in topo.changes)
    assert np.array_equal(np.asarray(topo.changes, float), values)  # the changes are the values themselves
    for c in topo.changes:  # each change is a change of betti() across its value (float32 steps)
        assert c.below < c.value < c.above and np.float32(c.below) == c.below and np.float32(c.above) == c.above
        assert topo.betti(c.below) == c.before and topo.betti(c.above) == c.after
    assert all(a.after == b.before for a, b in zip(topo.changes[:-1], topo.changes[1:]))
    spans = topo.intervals()
    assert spans[0][0] == topo.value_range[0] and spans[-1][1] == topo.value_range[1]
    assert all(a < b for a, b, _ in spans)


@pytest.mark.parametrize("data, kwargs, message", [
    (np.zeros((2, 2)), {}, "3-D"),
    (np.full((3, 3, 3), np.nan), {}, "finite samples"),
    (mt.Volume(np.zeros((3, 3, 3))), {"spacing": 2}, "a Volume carries its own"),
])
def test_bad_input_is_refused(data, kwargs, message):
    with pytest.raises(ValueError, match=message):
        topology(data, **kwargs)


def test_bad_iso_is_refused():
    with pytest.raises(ValueError, match="iso: expected a finite number"):
        topology(np.random.default_rng(0).random((3, 3, 3))).betti(np.nan)


# -- the command line ------------------------------------------------------------------------

@pytest.fixture
def gaussians_file(tmp_path):
    z, y, x = _grid(20)
    f = np.exp(-((x - 0.6) ** 2 + y * y + z * z) / 0.1) + np.exp(-((x + 0.6) ** 2 + y * y + z * z) / 0.1)
    path = tmp_path / "two.npy"
    np.save(path, f.astype(np.float32))
    return path, topology(f.astype(np.float32))


def test_command_reports_changes_intervals_and_suggestions(gaussians_file, capsys):
    import json

    from mitsuba_trilinear import cli

    path, topo = gaussians_file
    assert cli.main(["topology", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [c["value"] for c in report["changes"]] == [c.value for c in topo.changes]
    merge = [c for c in report["changes"] if c["before"] == [1, 0, 1] and c["after"] == [2, 0, 2]]
    assert len(merge) == 1 and merge[0]["what"] == "a piece splits in two"
    assert report["suggested_iso"] and all(s["betti"][0] > 0 for s in report["suggested_iso"])
    lo, hi = merge[0]["value"] - 0.01, merge[0]["value"] + 0.01
    assert cli.main(["topology", str(path), "--range", f"{lo}:{hi}"]) == 0
    text = capsys.readouterr().out
    assert "changes     1 in [" in text and "a piece splits in two" in text and "(1, 0, 1) -> (2, 0, 2)" in text


@pytest.mark.parametrize("argv, status, message", [
    (["--range", "5:1"], 2, "--range: expected LO < HI"),
    (["--range", "abc"], 2, "--range: expected LO:HI"),
    (["--dims", "2,2"], 2, "dims: expected three integers"),
])
def test_command_usage_errors(gaussians_file, capsys, argv, status, message):
    from mitsuba_trilinear import cli

    assert cli.main(["topology", str(gaussians_file[0]), *argv]) == status
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_command_bad_file_is_one_line(tmp_path, capsys):
    from mitsuba_trilinear import cli

    assert cli.main(["topology", str(tmp_path / "missing.npy")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.npy: no such file" in err[0], err


def test_info_suggests_iso_values_in_stable_intervals(gaussians_file, capsys):
    import json

    from mitsuba_trilinear import cli

    path, topo = gaussians_file
    assert cli.main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    stable = info["topology"]["stable_iso"]
    assert info["topology"]["changes"] == len(topo.changes) and len(stable) >= 2
    for s in stable:  # the middle of an interval without changes, with a surface
        assert s["from"] < s["iso"] < s["to"] and topo.betti(s["iso"]) == tuple(s["betti"])
        assert not any(s["from"] < c.value < s["to"] for c in topo.changes)
    lengths = [s["to"] - s["from"] for s in stable]
    assert lengths == sorted(lengths, reverse=True)


def test_animate_stops_before_and_after_each_change(tmp_path, capsys):
    from pathlib import Path

    from mitsuba_trilinear import cli
    from mitsuba_trilinear.io.images import read_exr_header

    scene = Path(__file__).resolve().parents[1] / "scenes" / "blobs_cube.xml"
    topo = topology(np.load(scene.parent / "data" / "blobs_cube.npy"))
    lo, hi = 0.2, 0.35
    inside = [c for c in topo.changes if lo < c.value < hi]
    out = tmp_path / "frames"
    assert cli.main(["animate", str(scene), "-o", str(out), "--iso-sweep", f"blobs={lo}:{hi}:40", "--at-changes",
                     "--spp", "1", "--res", "8", "--quiet"]) == 0
    from mitsuba_trilinear.scene.animation import Sweep, topology_sweep_plan

    plan = topology_sweep_plan(Sweep("blobs", lo, hi, 40), topo.changes)
    values = [frame.iso[0][1] for frame in plan.frames]
    assert len(values) == 2 * len(inside) > 0
    for (before, after), change in zip(zip(values[::2], values[1::2]), inside):
        assert before < change.value < after
        assert topo.betti(before) == change.before and topo.betti(after) == change.after
    frames = sorted(out.glob("frame_*.exr"))  # the command rendered that plan
    assert len(frames) == len(values)
    np.testing.assert_allclose([float(read_exr_header(f)["iso"]) for f in frames], values, rtol=1e-5)
    capsys.readouterr()
    assert cli.main(["animate", str(scene), "-o", str(tmp_path / "x"), "--turntable", "3", "--at-changes"]) == 2
    assert "--at-changes: needs exactly one --iso-sweep" in capsys.readouterr().err
    assert cli.main(["animate", str(scene), "-o", str(tmp_path / "y"), "--iso-sweep", "blobs=0.5:0.6:4",
                     "--at-changes"]) == 1
    assert "the topology does not change between 0.5 and 0.6" in capsys.readouterr().err
