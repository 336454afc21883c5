"""What is in a volume: dimensions, placement, value statistics and suggested iso values.

:func:`suggest_iso_values` splits the histogram of the finite samples into
classes by Otsu's criterion (the thresholds that maximise the variance
between classes), the usual first guess for "air / soft tissue / bone" in CT
or "background / object" in simulations. :func:`describe` collects what
``mitsuba-trilinear info FILE`` prints (:func:`describe_series` for a time series).
"""

from __future__ import annotations

import numpy as np

from ..checks import as_int
from ..io.series import VolumeSeries
from ..volume import Volume

#: Histogram bins used for the iso suggestions.
BINS = 256


def suggest_iso_values(values, classes: int = 3, bins: int = BINS) -> list[float]:
    """Otsu thresholds of the finite samples: ``classes - 1`` increasing iso values.

    Parameters
    ----------
    values : array_like
        Samples (any shape); non-finite ones are ignored.
    classes : int
        2 or 3: one threshold (two classes) or two (three classes).
    bins : int
        Histogram bins over the finite value range (>= 8).

    Returns an empty list when there are fewer than two distinct finite values.
    Thresholds sit at bin edges, so they are within ``range / bins`` of the
    exact optimum.
    """
    if classes not in (2, 3):
        raise ValueError(f"classes: expected 2 or 3, got {classes!r}")
    n = as_int(bins, "bins", minimum=8)
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0 or v.min() == v.max():
        return []
    counts, edges = np.histogram(v, bins=n)
    p = counts / counts.sum()
    centres = 0.5 * (edges[:-1] + edges[1:])
    w = np.concatenate([[0.0], np.cumsum(p)])  # weight of bins [0, k)
    m = np.concatenate([[0.0], np.cumsum(p * centres)])  # first moment of bins [0, k)

    def between(a, b):  # sum over classes of w * mean^2 for the class of bins [a, b)
        wc = w[b] - w[a]
        mc = m[b] - m[a]
        return np.where(wc > 0, mc * mc / np.where(wc > 0, wc, 1.0), 0.0)

    if classes == 2:
        k = np.arange(1, n)
        score = between(0, k) + between(k, n)
        return [float(edges[k[np.argmax(score)]])]
    a, b = np.meshgrid(np.arange(1, n), np.arange(1, n), indexing="ij")
    ok = a < b
    score = np.where(ok, between(0, a) + between(a, b) + between(b, n), -np.inf)
    ia, ib = np.unravel_index(np.argmax(score), score.shape)
    return [float(edges[a[ia, ib]]), float(edges[b[ia, ib]])]


#: Volumes up to this many samples get topology-based suggestions by default (a few seconds).
TOPOLOGY_SAMPLES = 2**24


def stable_suggestions(topo, count: int = 3) -> list[dict]:
    """The middles of the ``count`` longest intervals of iso values over which the isosurface's
    topology stays the same (and the surface is not empty), longest first."""
    spans = [(b - a, a, b, betti) for a, b, betti in topo.intervals() if betti[0] > 0]
    spans.sort(key=lambda s: -s[0])
    return [{"iso": 0.5 * (a + b), "from": a, "to": b, "betti": list(betti)} for _, a, b, betti in spans[:count]]


def describe(volume: Volume, topology: bool | None = None) -> dict:
    """Shape, placement and value statistics of ``volume``, with suggested iso values: Otsu
    thresholds, and with ``topology`` (default: for volumes of at most :data:`TOPOLOGY_SAMPLES`
    finite samples) the middles of the longest intervals of stable topology."""
    v = volume.values
    finite = np.isfinite(v)
    vals = v[finite]
    out = {
        "source": volume.source,
        "shape_zyx": list(v.shape),
        "resolution_xyz": list(volume.resolution),
        "spacing": list(volume.spacing),
        "offset": list(volume.offset),
        "extent": list(volume.extent),
        "orientation": [list(row) for row in volume.orientation],
        "placed": volume.placed,
        "dtype": str(v.dtype),
        "finite_fraction": float(finite.mean()),
        "non_finite": int((~finite).sum()),
    }
    if vals.size:
        out.update({
            "min": float(vals.min()), "max": float(vals.max()),
            "mean": float(vals.mean()),
            "percentiles": {str(q): float(x) for q, x in zip((1, 50, 99), np.percentile(vals, (1, 50, 99)))},
        })
    suggestions = []
    for iso in suggest_iso_values(vals, classes=3) if vals.size else []:
        suggestions.append({"iso": iso, "above_fraction": float((vals > iso).mean())})
    out["suggested_iso"] = suggestions
    if topology is None:
        topology = v.size <= TOPOLOGY_SAMPLES
    out["topology"] = None
    if topology and vals.size == v.size and vals.size and vals.min() < vals.max():
        from ..topo import topology as compute

        try:
            topo = compute(volume)
        except ImportError:  # scipy: the topology extra
            pass
        else:
            out["topology"] = {"changes": len(topo.changes), "stable_iso": stable_suggestions(topo)}
    return out


def describe_series(series: VolumeSeries) -> dict:
    """:func:`describe` of a series' first frame (the only one read), with ``frames``, the
    number of frames, and the series' ``source``."""
    return {**describe(series.frame(0)), "source": series.source, "frames": len(series)}


def format_description(info: dict) -> str:
    """The text ``mitsuba-trilinear info`` prints."""
    lines = [
        f"file        {info['source']}",
    ]
    if "frames" in info:
        lines.append(f"frames      {info['frames']} (a time series; the values below are those of frame 0)")
    lines += [
        f"samples     {' x '.join(map(str, info['resolution_xyz']))} (x, y, z), {info['dtype']}",
        f"spacing     {', '.join(f'{s:g}' for s in info['spacing'])}",
        f"offset      {', '.join(f'{s:g}' for s in info['offset'])}",
        f"extent      {', '.join(f'{s:g}' for s in info['extent'])}",
    ]
    axes = np.asarray(info["orientation"])
    if not np.array_equal(axes, np.eye(3)):
        lines.append("axes        oblique: x, y, z along " + "; ".join(
            "(" + ", ".join(f"{c:.4g}" for c in axes[:, a]) + ")" for a in range(3)))
    lines.append("placement   " + ("recorded in the file (a scene shape uses it: placement 'volume')" if info["placed"]
                                   else "not recorded (a scene shape fills the unit box: placement 'unit')"))
    if "min" in info:
        pct = info["percentiles"]
        lines.append(f"values      min {info['min']:g}, max {info['max']:g}, mean {info['mean']:g}; "
                     f"1 / 50 / 99 % at {pct['1']:g} / {pct['50']:g} / {pct['99']:g}")
    if info["non_finite"]:
        lines.append(f"non-finite  {info['non_finite']} samples (cells touching them never produce hits)")
    if info["suggested_iso"]:
        lines.append("suggested   " + "; ".join(
            f"iso {s['iso']:g} ({100 * s['above_fraction']:.1f} % of samples above)" for s in info["suggested_iso"]))
    else:
        lines.append("suggested   none: " + ("the volume is constant" if "min" in info else "no finite samples"))
    topo = info.get("topology")
    if topo:
        lines.append(f"topology    {topo['changes']} changes; stable around " + "; ".join(
            f"iso {s['iso']:g} ({s['from']:g} .. {s['to']:g}: {describe_betti(s['betti'])})" for s in topo["stable_iso"]))
    elif "min" in info and info["non_finite"] == 0 and info["min"] < info["max"]:
        lines.append("topology    not computed (by default for at most 2^24 samples, and with scipy): "
                     "mitsuba-trilinear topology FILE")
    return "\n".join(lines)


def describe_betti(betti) -> str:
    """``(b0, b1, b2)`` of an isosurface in words: ``"2 pieces, 1 closed, 3 tunnels"``."""
    b0, b1, b2 = betti
    words = [f"{b0} piece{'s' if b0 != 1 else ''}"]
    if b2:
        words.append(f"{b2} closed")
    if b1:
        words.append(f"{b1} loop{'s' if b1 != 1 else ''}")
    return ", ".join(words)
