"""The two charts of the benchmark (matplotlib, Agg backend, no display needed)."""

from __future__ import annotations

import numpy as np

#: One colour per method / baseline, stable across charts.
COLOURS = {
    "interval": "#1f77b4",
    "marmitt": "#ff7f0e",
    "neubauer": "#2ca02c",
    "analytic": "#d62728",
    "march": "#9467bd",
    "sdfgrid": "#8c564b",
    "mesh": "#e377c2",
    "mesh_lorensen": "#7f7f7f",
}
FLOOR = 1e-9  # log axes: exact (zero) errors are drawn here


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _param_text(row) -> str:
    return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in row["params"].values())


def accuracy_vs_speed(results: dict, path) -> None:
    """Left: p99 |dt| (cells) vs camera Mrays/s; right: failure rate vs Mrays/s.

    One line per method through its parameter sweep, one labelled point per
    baseline."""
    plt = _plt()
    summary = results["summary"]
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.6), constrained_layout=True)
    panels = (
        ("p99_dt_near", "p99 |dt| (cells, log), every volume and family but 'far' weighted alike"),
        ("failure_rate", "(fn + fp + wrong) / checked rays (log)"),
    )
    methods = []
    for r in summary:
        if r["method"] not in methods:
            methods.append(r["method"])
    for ax, (key, xlabel) in zip(axes, panels):
        for name in methods:
            rows = [r for r in summary if r["method"] == name and r["camera_mrays_per_s"] is not None]
            if not rows:
                continue
            colour = COLOURS.get(name, None)
            xs = [max(r.get(key) or 0.0, FLOOR) for r in rows]
            ys = [r["camera_mrays_per_s"] for r in rows]
            baseline = rows[0]["kind"] == "baseline"
            if baseline:
                ax.scatter(xs, ys, marker="s", s=70, color=colour, edgecolor="k", zorder=3, label=name)
                for x, y in zip(xs, ys):
                    ax.annotate(name, (x, y), textcoords="offset points", xytext=(6, -10), fontsize=8)
            else:
                order = np.argsort(xs)
                key_name = next(iter(rows[0]["params"]), None)
                ax.plot(np.array(xs)[order], np.array(ys)[order], "-o", color=colour, zorder=2,
                        label=f"{name} ({key_name})" if key_name else name)
                for r, x, y in zip(rows, xs, ys):
                    text = _param_text(r)
                    if text:
                        ax.annotate(text, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7,
                                    color=colour)
                    if r["is_default"]:
                        ax.scatter([x], [y], s=140, facecolor="none", edgecolor=colour, linewidth=1.5, zorder=4)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel + f"; 0 drawn at {FLOOR:g}")
        ax.set_ylabel("throughput, camera rays (Mrays/s, geometric mean over volumes)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    m = results["machine"]
    fig.suptitle(f"Speed against accuracy ({'quick' if results['settings']['quick'] else 'full'} run; "
                 f"{m['cpu']}, {m['cores']} cores, {m['variant']}); circled: default parameters", fontsize=10)
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def failures(results: dict, path) -> None:
    """Heat map: fn + fp + wrong per configuration (rows) and ray family (columns), all volumes."""
    plt = _plt()
    from matplotlib.colors import LogNorm

    summary = results["summary"]
    fams = results["settings"]["families"]
    rows = [r["label"] for r in summary]
    grid = np.zeros((len(rows), len(fams)))
    checked = np.zeros_like(grid)
    for i, r in enumerate(summary):
        for j, f in enumerate(fams):
            p = r["by_family"].get(f)
            if p:
                grid[i, j] = p["failures"]
                checked[i, j] = p["checked"]
    fig, ax = plt.subplots(figsize=(1.1 * len(fams) + 4, 0.32 * len(rows) + 1.8), constrained_layout=True)
    shown = np.where(grid > 0, grid, np.nan)
    vmax = max(1.0, float(np.nanmax(shown)) if np.isfinite(shown).any() else 1.0)
    im = ax.imshow(shown, aspect="auto", cmap="Reds", norm=LogNorm(vmin=1, vmax=max(vmax, 2)))
    for i in range(len(rows)):
        for j in range(len(fams)):
            v = int(grid[i, j])
            ax.text(j, i, str(v), ha="center", va="center", fontsize=7,
                    color="white" if v > np.sqrt(vmax) * 3 else "black")
    ax.set_xticks(range(len(fams)), fams, rotation=30, ha="right")
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    ax.set_title("missed + invented + wrong first hits, summed over volumes "
                 "(near-tangent rays excluded; 0 = none)", fontsize=9)
    fig.colorbar(im, ax=ax, label="failures (log)")
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)
