"""Threads: intersections on separate and shared isosurfaces, ``set_iso`` / ``set_clip``
beside them, and scenes whose shapes Mitsuba builds on its own threads.

The contract: a result computed in a thread equals the serial one, bit for bit;
an intersection on a surface that another thread changes meanwhile sees one
whole state (one iso value and one cut: the old or the new, never parts of
both). The threaded scenarios run in a fresh interpreter with a time bound
(``tests.helpers.isolated``): drjit aborts the process on some races, and a
deadlock must fail the test, not hang the run.
"""

from __future__ import annotations

import json
import threading

import mitsuba as mi
import numpy as np
import pytest

import mitsuba_trilinear as mt
from mitsuba_trilinear import frozen
from mitsuba_trilinear.cache import SharedCache

from tests.helpers.isolated import run_isolated

# Shared by the scripts: rays, the bytes of every field of a Hits (exact comparisons),
# and WAIT, the bound on each future (the watchdog of run_isolated prints the stacks).
PRELUDE = """
    import concurrent.futures as cf
    import json
    import threading

    import numpy as np

    import mitsuba_trilinear as mt

    WAIT = 60
    rng = np.random.default_rng(0)
    o = rng.normal(size=(2000, 3)) * 3
    d = rng.uniform(-1, 1, (2000, 3)) - o / 3

    def key(hits):
        return b"".join(np.ascontiguousarray(getattr(hits, f)).tobytes() for f in ("t", "normal", "cell", "local"))
"""

# Changes beside intersections: a setter walks through iso values and cuts (each
# set_iso / set_clip is its own step, so every (iso, cut) pair is a state a reader may
# see), readers intersect until it is done. Each result must be one state's serial result.
MIXED = """
    def mixed(surf, states, count, readers=3):
        \"\"\"``readers`` threads intersect ``count`` times each while a setter walks through
        ``states``; returns the results and the state set last.\"\"\"
        reading = threading.Event()
        changed = threading.Event()  # the setter has set a second state
        last = []

        def setter():
            k = 0
            while reading.is_set() or k == 0:
                iso, cut = states[k % len(states)]
                surf.set_iso(iso)
                surf.set_clip(plane=cut)
                last[:] = [(iso, cut)]
                k += 1
                if k == 2:
                    changed.set()
            return k

        def reader():  # half the calls, then the other half once the state has changed at least once
            out = [key(surf.intersect(o, d)) for _ in range(count // 2)]
            changed.wait(WAIT)
            return out + [key(surf.intersect(o, d)) for _ in range(count - count // 2)]

        reading.set()
        with cf.ThreadPoolExecutor(readers + 1) as pool:
            setting = pool.submit(setter)
            results = [pool.submit(reader) for _ in range(readers)]
            try:
                seen = [k for f in results for k in f.result(timeout=WAIT)]
            finally:
                reading.clear()
            assert setting.result(timeout=WAIT) > 1
        return seen, last[0]

    def report_mixed(build, serial, isos, cuts, what, **options):
        \"\"\":func:`mixed` over every (iso, cut) state: no intersection may see a torn state and
        the surface ends in the last one set; prints the counts the tests check.\"\"\"
        states = [(iso, cut) for iso in isos for cut in cuts]
        surf = build(*states[0])
        seen, final = mixed(surf, states, **options)
        known = {v: k for k, v in serial.items()}
        torn = sum(k not in known for k in seen)
        assert torn == 0, f"{torn} of {len(seen)} intersections saw no single state (torn)"
        assert key(surf.intersect(o, d)) == serial[final], f"the {what} does not end in the last state set"
        print(json.dumps({"results": len(seen), "states_seen": len({known[k] for k in seen})}))
"""

GRID = """
    import mitsuba as mi

    from mitsuba_trilinear.frozen import package_call

    vol = mt.data.blobs("cube", n=32)
    ISOS = (0.2, 0.3, 0.45, 0.6)
    CUTS = (None, ((0.5, 0.5, 0.5), (1.0, 0.0, 0.0)))
    grid_o = mi.Point3f(*(np.float32(o.T) * 31))  # kernel space: grid coordinates
    grid_d = mi.Vector3f(*np.float32(d.T))

    def build(iso, cut=None):
        surf = mt.Isosurface(vol, iso)
        surf.set_clip(plane=cut)
        return surf

    def frozen_t(surf):
        # Reading the hits is drjit code of the test's own: inside package_call, as the
        # frozen module asks, or it could spin on drjit's lock holding the GIL while
        # another thread replays (both hung, once in a CI run)
        with package_call():
            return np.array(surf.intersect_kernel(grid_o, grid_d, 0.0, np.inf, frozen=True).t).tobytes()

    serial = {(iso, cut): key(build(iso, cut).intersect(o, d)) for iso in ISOS for cut in CUTS}
    assert len(set(serial.values())) == len(serial), "every state must give other hits"
    serial_frozen = {iso: frozen_t(build(iso)) for iso in ISOS}

    # separate surfaces, built and used in the threads (numpy and frozen drjit calls)
    def own(iso):
        surf = build(iso)
        return [(key(surf.intersect(o, d)), frozen_t(surf)) for _ in range(3)]

    with cf.ThreadPoolExecutor(4) as pool:
        jobs = [(iso, pool.submit(own, iso)) for iso in ISOS * 2]
        for iso, job in jobs:
            for hits, t in job.result(timeout=WAIT):
                assert hits == serial[(iso, None)], f"separate surfaces: iso {iso} differs from the serial result"
                assert t == serial_frozen[iso], f"separate surfaces, frozen: iso {iso} differs"

    # one shared surface
    shared = build(0.3)
    with cf.ThreadPoolExecutor(4) as pool:
        jobs = [pool.submit(lambda: key(shared.intersect(o, d))) for _ in range(24)]
        assert all(job.result(timeout=WAIT) == serial[(0.3, None)] for job in jobs), "shared surface differs"

    # changes beside intersections
    report_mixed(build, serial, ISOS, CUTS, "surface", count=10)
"""

TET = """
    vol = mt.data.blobs("cube", n=12)
    mesh = mt.cube_grid_tets(vol.values, vol.spacing, vol.offset)
    ISOS = (0.2, 0.35, 0.5)
    CUTS = (None, ((0.5, 0.5, 0.5), (0.0, 1.0, 0.0)))

    def build(iso, cut=None):
        surf = mt.TetIsosurface(mesh, iso)
        surf.set_clip(plane=cut)
        return surf

    serial = {(iso, cut): key(build(iso, cut).intersect(o, d)) for iso in ISOS for cut in CUTS}
    assert len(set(serial.values())) == len(serial), "every state must give other hits"

    def own(iso):
        surf = build(iso)
        return [key(surf.intersect(o, d)) for _ in range(2)]

    with cf.ThreadPoolExecutor(3) as pool:
        jobs = [(iso, pool.submit(own, iso)) for iso in ISOS * 2]
        for iso, job in jobs:
            assert all(k == serial[(iso, None)] for k in job.result(timeout=WAIT)), f"separate meshes: iso {iso}"

    shared = build(0.35)
    with cf.ThreadPoolExecutor(3) as pool:
        jobs = [pool.submit(lambda: key(shared.intersect(o, d))) for _ in range(9)]
        assert all(job.result(timeout=WAIT) == serial[(0.35, None)] for job in jobs), "shared mesh differs"

    report_mixed(build, serial, ISOS, CUTS, "mesh", count=8, readers=2)
"""


def test_grid_isosurfaces_in_threads_give_the_serial_results():
    result = json.loads(run_isolated(PRELUDE, MIXED, GRID, timeout=150).splitlines()[-1])
    assert result["results"] == 30
    assert result["states_seen"] >= 2  # the readers did run while the states changed


def test_tet_isosurfaces_in_threads_give_the_serial_results():
    result = json.loads(run_isolated(PRELUDE, MIXED, TET, timeout=150).splitlines()[-1])
    assert result["results"] == 16
    assert result["states_seen"] >= 2


def test_frozen_replays_beside_other_threads_do_not_deadlock():
    """Regression: a frozen call holds drjit's lock while it runs Python and while it
    evaluates without the GIL; a thread calling drjit meanwhile spun on that lock holding
    the GIL, and both hung (every run of this scenario did, within 3 s)."""
    out = run_isolated(PRELUDE, """
        import sys
        import time

        sys.setswitchinterval(1e-5)  # hand the GIL over often: the hazard is a hand-over inside a frozen call
        vol = mt.data.blobs("cube", n=24)
        a, b, c = (mt.Isosurface(vol, 0.3) for _ in range(3))
        o, d = o[:500], d[:500]
        expected = key(a.intersect(o, d))
        stop = time.perf_counter() + 3

        def replays():  # frozen replays whenever no other thread is inside the package
            n = 0
            while time.perf_counter() < stop:
                assert key(a.intersect(o, d)) == expected
                n += 1
            return n

        def changes():
            n = 0
            while time.perf_counter() < stop:
                b.set_iso(0.3 + 0.1 * (n % 3))
                n += 1
            return n

        def traces():
            n = 0
            while time.perf_counter() < stop:
                c.intersect(o[:50], d[:50])
                n += 1
            return n

        with cf.ThreadPoolExecutor(3) as pool:
            jobs = [pool.submit(f) for f in (replays, changes, traces)]
            print(json.dumps([job.result(timeout=WAIT) for job in jobs]))
    """, timeout=60)
    assert min(json.loads(out.splitlines()[-1])) >= 5  # every thread got on


def test_an_isosurface_built_in_one_thread_works_in_another():
    """Regression: building left the cell bits' scatter pending in the builder's drjit
    thread state; another thread's kernel then failed ("remains dirty", or "collect():
    found variable ... in unsupported state")."""
    out = run_isolated(PRELUDE, """
        vol = mt.data.blobs("cube", n=24)
        here = mt.Isosurface(vol, 0.3)
        with cf.ThreadPoolExecutor(1) as pool:
            there = pool.submit(mt.Isosurface, vol, 0.3).result(timeout=WAIT)
            in_thread = pool.submit(lambda: key(here.intersect(o, d))).result(timeout=WAIT)
        assert key(there.intersect(o, d)) == in_thread == key(mt.Isosurface(vol, 0.3).intersect(o, d))
        print("ok")
    """, timeout=90)
    assert out.split() == ["ok"]


PARALLEL_LOAD = """
    import mitsuba as mi
    from mitsuba_trilinear.grid import isosurface
    from mitsuba_trilinear.volume import Volume

    builders = set()  # threads that built an isosurface: evidence that the load was parallel
    init = isosurface.Isosurface.__init__

    def recording_init(self, *args, **kwargs):
        builders.add(threading.get_ident())
        init(self, *args, **kwargs)

    isosurface.Isosurface.__init__ = recording_init

    base = mt.data.blobs("cube", n=48).values
    ISOS = [0.15 + 0.07 * k for k in range(8)]

    def shapes_of(vol, render=False):
        # iso_range "iso": each shape asks the volume's store for other bricks, so the
        # store changes while the other shapes are being built
        shapes = {f"s{k}": {"type": "trilinear", "data": vol, "iso": iso, "iso_range": "iso", "placement": "volume"}
                  for k, iso in enumerate(ISOS)}
        if not render:
            return {"type": "scene", **shapes}
        for k, shape in enumerate(shapes.values()):
            shape["to_world"] = mi.ScalarTransform4f().translate([2.2 * (k % 4) - 3.3, 2.2 * (k // 4) - 1.1, 0])
        return {"type": "scene", **shapes, "integrator": {"type": "iso_path", "max_depth": 3},
                "sensor": {"type": "perspective", "fov": 60,
                           "to_world": mi.ScalarTransform4f().look_at([0, 0, 8], [0, 0, 0], [0, 1, 0]),
                           "film": {"type": "hdrfilm", "width": 32, "height": 24}},
                "light": {"type": "constant"}}

    def by_id(scene):
        return {s.id(): s.isosurface for s in mt.iso_shapes(scene)}

    stale = []
    for rep in range(6):
        par = by_id(mt.load_dict(shapes_of(Volume(base.copy())), parallel=True))  # a new volume: an empty store
        ser = by_id(mt.load_dict(shapes_of(Volume(base.copy())), parallel=False))
        assert sorted(par) == sorted(ser) == [f"s{k}" for k in range(8)]
        stores = {surf.grid.values.index for surf in par.values()}
        if len(stores) > 1:
            stale.append(rep)
        for name, surf in par.items():
            assert surf.stored_bricks == ser[name].stored_bricks, f"load {rep}, {name}: another store"
            assert key(surf.intersect(o, d)) == key(ser[name].intersect(o, d)), f"load {rep}, {name}: other hits"
    assert not stale, f"loads {stale}: the shapes of one volume kept more than one store"

    # a render of the shapes built in parallel equals that of the shapes built one by one
    images = [np.array(mt.render(mt.load_dict(shapes_of(Volume(base.copy()), render=True), parallel=p), spp=4))
              for p in (True, False)]
    assert images[0].tobytes() == images[1].tobytes(), "the parallel-built scene renders otherwise"
    assert images[0].max() > 0

    print(json.dumps({"builders": len(builders)}))
"""


@pytest.mark.slow
def test_shapes_built_in_parallel_by_mitsuba_equal_those_built_one_by_one():
    """Regression: a shape whose store another thread replaced while it was rebuilding
    kept the old store (a second copy of the samples; every other load on 2 cores) -- or,
    had the two rebuilds interleaved otherwise, cell bits of one store with the samples of
    the other (wrong hits)."""
    result = json.loads(run_isolated(PRELUDE, PARALLEL_LOAD, timeout=240).splitlines()[-1])
    assert result["builders"] >= 2  # Mitsuba did build shapes on more than one thread


def test_shapes_of_one_file_loaded_in_parallel_share_one_volume(tmp_path):
    np.save(tmp_path / "blobs.npy", mt.data.blobs("cube", n=24).values)
    shapes = "".join(f'<shape type="trilinear" id="s{k}"><string name="filename" value="blobs.npy"/>'
                     f'<float name="iso" value="{0.2 + 0.1 * k}"/></shape>' for k in range(4))
    (tmp_path / "scene.xml").write_text(f'<scene version="3.0.0">{shapes}</scene>')
    out = run_isolated(PRELUDE, f"""
        scene = mt.load_file({str(tmp_path / "scene.xml")!r})
        surfs = [s.isosurface for s in mt.iso_shapes(scene)]
        assert len(surfs) == 4
        assert len({{id(s.volume) for s in surfs}}) == 1, "one file, several Volumes"
        assert len({{s.grid.values.index for s in surfs}}) == 1, "one volume, several stores"
        for s in surfs:
            assert key(s.intersect(o, d)) == key(mt.Isosurface(s.volume, s.iso).intersect(o, d))
        print("ok")
    """, timeout=90)
    assert out.split() == ["ok"]


# -- the thread rules of frozen.py, in process ----------------------------------------

def _thread(target) -> threading.Thread:
    thread = threading.Thread(target=target, daemon=True)  # daemon: a hang cannot block the exit
    thread.start()
    return thread


def test_a_frozen_call_traces_plainly_while_another_thread_is_inside_the_package():
    calls = []

    def note():  # the frozen function's closure holds this function, not the changing list
        calls.append(threading.get_ident())

    @frozen.frozen_kernel()
    def double(x):
        note()
        return x * 2

    x = mi.Float(1, 2, 3)
    assert np.array(double(x)).tolist() == [2, 4, 6] and len(calls) == 1  # recorded
    assert np.array(double(x)).tolist() == [2, 4, 6] and len(calls) == 1  # replayed: no Python run
    inside, leave = threading.Event(), threading.Event()

    def stay_inside():
        with frozen.package_call():
            inside.set()
            leave.wait(30)

    other = _thread(stay_inside)
    try:
        assert inside.wait(30)
        assert np.array(double(x)).tolist() == [2, 4, 6]
        assert len(calls) == 2  # traced as plain drjit code, not replayed beside the other thread
    finally:
        leave.set()
        other.join(30)
    assert not other.is_alive()
    assert np.array(double(x)).tolist() == [2, 4, 6] and len(calls) == 2  # alone again: replayed


def test_package_calls_wait_while_a_frozen_call_records():
    recording, release = threading.Event(), threading.Event()

    def hold():
        recording.set()
        release.wait(30)

    @frozen.frozen_kernel()
    def slow(x):
        hold()
        return x + 1

    entered = threading.Event()

    def enter():
        recording.wait(30)
        with frozen.package_call():
            entered.set()

    other = _thread(enter)
    result = []
    caller = _thread(lambda: result.append(np.array(slow(mi.Float(1, 2))).tolist()))
    try:
        assert recording.wait(30)
        assert not entered.wait(0.5), "a package call ran beside a frozen recording"
    finally:
        release.set()
    caller.join(30)
    other.join(30)
    assert entered.is_set() and result == [[2, 3]]
    assert not frozen._INSIDE and frozen._REPLAYING is None  # nothing left marked


def test_shared_cache_gives_every_thread_the_first_value_stored():
    cache: SharedCache[str, object] = SharedCache(weak=False)
    start = threading.Barrier(6)
    made, got = [], []

    def make():
        value = object()
        made.append(value)
        return value

    def work():
        start.wait(30)
        got.append(cache.get_or_make("key", make))

    threads = [_thread(work) for _ in range(6)]
    for thread in threads:
        thread.join(30)
    assert len(got) == 6 and len({id(v) for v in got}) == 1
    assert any(got[0] is v for v in made)  # one of the values made, the same for all
    assert cache.get("key") is got[0]
