"""The report's figures (matplotlib, object API with the Agg canvas: no pyplot state, no display needed).

Each function writes `<stem>.<fmt>` for every requested format (PNG for Markdown, PDF for LaTeX) and returns
the paths, or an empty list when the store holds nothing to draw.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from orchestrator.report.model import DatasetInfo, ReportData
from orchestrator.report.tables import pick_baseline, rank_rows

#: Histograms are cut where this share of the pixels is reached, so a long tail does not squash the plot.
HISTOGRAM_MASS = 0.995


def _save(fig: Figure, stem: Path, formats: tuple[str, ...], tight: bool = True) -> list[Path]:
    FigureCanvasAgg(fig)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for f in formats:
        path = stem.with_suffix("." + f)
        fig.savefig(path, dpi=120, bbox_inches="tight" if tight else None)
        out.append(path)
    return out


def disparity_histograms(datasets: list[DatasetInfo], stem: Path, formats=("png",)) -> list[Path]:
    """One panel per dataset with a stored histogram: percentage of valid pixels per disparity bin."""
    shown = [d for d in datasets if d.stats and (d.stats.get("histogram") or {}).get("counts")]
    if not shown:
        return []
    cols = min(4, len(shown))
    rows = math.ceil(len(shown) / cols)
    # a fixed grid instead of a layout engine: with a dozen panels, measuring every tick label dominates
    fig = Figure(figsize=(3.4 * cols, 2.6 * rows))
    axes = fig.subplots(rows, cols, squeeze=False, gridspec_kw={
        "left": 0.5 / (3.4 * cols), "right": 1 - 0.1 / (3.4 * cols), "bottom": 0.45 / (2.6 * rows),
        "top": 1 - 0.3 / (2.6 * rows), "wspace": 0.35, "hspace": 0.55})
    for ax, info in zip(axes.flat, shown):
        hist = info.stats["histogram"]
        edges = np.asarray(hist["edges"], float)
        counts = np.asarray(hist["counts"], float)
        percent = 100 * counts / max(counts.sum(), 1)
        cut = int(np.searchsorted(np.cumsum(percent) / 100, HISTOGRAM_MASS)) + 1
        cut = min(max(cut, 1), len(counts))
        ax.stairs(percent[:cut], edges[:cut + 1], fill=True,
                  color="tab:red" if info.role == "benchmark" else "tab:blue")
        ax.set_title(f"{info.name}" + (" (test)" if info.role == "benchmark" else ""), fontsize=10)
        ax.set_xlim(edges[0], edges[cut])
        ax.set_xlabel("disparity (px)", fontsize=8)
        ax.set_ylabel("% of pixels", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(shown):]:
        ax.set_visible(False)
    return _save(fig, stem, formats, tight=False)


def mix_curve(data: ReportData, stem: Path, formats=("png",)) -> list[Path]:
    """Error of MIX_k against k: one line per benchmark and a thick one for the mean (measured mixes of the
    ranking model only); the baseline's mean as a dashed reference."""
    fig = mix_curve_figure(data)
    return [] if fig is None else _save(fig, stem, formats)


def mix_curve_figure(data: ReportData) -> Figure | None:
    """The figure of `mix_curve`, its legend beside the axes (None without measured mixes)."""
    mixes = sorted(data.of_ranking_model(data.of_kind("mix", imported=False)), key=lambda r: r.k or len(r.datasets))
    if not mixes:
        return None
    ks = [r.k or len(r.datasets) for r in mixes]
    fig = Figure(figsize=(6.4, 4.0), layout="constrained")
    ax = fig.subplots()
    for b in data.benchmarks:
        ys = [r.value(b) if r.value(b) is not None else np.nan for r in mixes]
        ax.plot(ks, ys, marker="o", linewidth=1.2, label=data.label(b))
    means = [r.mean(data.benchmarks) if r.mean(data.benchmarks) is not None else np.nan for r in mixes]
    ax.plot(ks, means, marker="s", linewidth=2.8, color="black", label="Mean")
    base = pick_baseline(data)
    if base is not None and base.mean(data.benchmarks) is not None:
        ax.axhline(base.mean(data.benchmarks), color="grey", linestyle="--", linewidth=1,
                   label=f"{data.baseline_label} mean")
    ax.set_xticks(ks)
    ax.set_xlabel("k (number of top-ranked datasets in the mix)")
    ax.set_ylabel("error (%)")
    ax.set_title("MIX$_k$: zero-shot error against k")
    ax.grid(alpha=0.3)
    # beside the axes, never over a line (inside, the five lines leave it no empty corner)
    fig.legend(*ax.get_legend_handles_labels(), loc="outside right upper", fontsize=8)
    return fig


ERROR_MAX_PX = 5.0   # the error maps' colour scale ends here (beyond: the brightest colour)


def read_disparity(path: Path) -> np.ndarray:
    """A stored prediction: PFM, 16-bit PNG (disparity × 256, the KITTI convention) or NumPy."""
    from stereo import io

    suffix = path.suffix.lower()
    if suffix == ".pfm":
        return io.read_pfm(path)
    if suffix == ".png":
        return io.read_png16(path).astype(np.float32) / 256.0
    return io.read_npy(path)


def default_runs(data: ReportData, limit: int = 3) -> list[str]:
    """The runs a qualitative grid shows by default, among those with stored predictions: the baseline, the
    best single run, the best mix."""
    predicted = {p.row for p in data.predictions if Path(p.path).is_file()}
    names = []
    base = pick_baseline(data)
    if base is not None and not base.imported and base.name in predicted:
        names.append(base.name)
    for kind in ("single", "mix"):
        rows = [r for r in data.of_ranking_model(data.of_kind(kind, imported=False)) if r.name in predicted]
        ranked = [s for s in rank_rows(rows, data.benchmarks) if s.rank]
        if ranked:
            names.append(ranked[0].row.name)
    return names[:limit]


def qualitative_grid(data: ReportData, stem: Path, formats=("png",), runs: list[str] | None = None,
                     per_benchmark: int = 1) -> list[Path]:
    """The figure of `qualitative_figure`, saved (nothing without predictions)."""
    fig = qualitative_figure(data, runs, per_benchmark)
    return [] if fig is None else _save(fig, stem, formats)


def qualitative_figure(data: ReportData, runs: list[str] | None = None, per_benchmark: int = 1) -> Figure | None:
    """Rows: benchmark images predicted by every selected run; columns: the left image and the ground truth
    (when the data is readable), then each run's disparity (one colour scale per row, magma, near = bright) beside
    its error map (|prediction - ground truth| on the GT pixels, 0 to ERROR_MAX_PX, black: no GT)."""
    from stereo import io

    runs = runs or default_runs(data)
    # files removed since (a cleaned run folder) are left out rather than failing the whole report
    by_key = {(p.row, p.benchmark, p.image): p.path for p in data.predictions if Path(p.path).is_file()}
    images = []
    for b in data.benchmarks:
        names = sorted({p.image for p in data.predictions if p.benchmark == b})
        common = [n for n in names if all((r, b, n) in by_key for r in runs)]
        images += [(b, n) for n in common[:per_benchmark]]
    if not runs or not images:
        return None
    with_left = any((b, n) in data.left_images for b, n in images)
    with_gt = any((b, n) in data.ground_truth for b, n in images)
    cols = int(with_left) + int(with_gt) + len(runs) * (2 if with_gt else 1)
    loaded = [[read_disparity(Path(by_key[(r, b, n)])) for r in runs] for b, n in images]
    width = 3.2 if cols <= 4 else 2.4
    # rows as tall as their images at `width` in per column (KITTI is 3.3:1, Middlebury about 1.4:1), plus titles
    heights = [width * preds[0].shape[0] / preds[0].shape[1] + 0.45 for preds in loaded]
    fig = Figure(figsize=(width * cols + 1.6, sum(heights)), layout="constrained")
    axes = fig.subplots(len(images), cols, squeeze=False, gridspec_kw={"height_ratios": heights})
    for i, ((b, n), preds) in enumerate(zip(images, loaded)):
        gt = data.ground_truth.get((b, n))
        finite = np.concatenate([p[np.isfinite(p)].ravel() for p in preds] +
                                ([gt[0][gt[1]].ravel()] if gt is not None else []))
        vmin, vmax = (np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0))
        vmax = max(vmax, vmin + 1e-6)
        j = 0
        if with_left:
            ax = axes[i, 0]
            left = data.left_images.get((b, n))
            if left is not None:
                ax.imshow(io.read_image(left))
            ax.set_title(f"{data.label(b)} {n}", fontsize=9)
            j = 1
        if with_gt:
            axes[i, j].set_facecolor("black")      # pixels without GT
            if gt is not None:
                axes[i, j].imshow(np.where(gt[1], gt[0], np.nan), cmap="magma", vmin=vmin, vmax=vmax)
            axes[i, j].set_title("ground truth", fontsize=9)
            j += 1
        errors = None
        for r, pred in zip(runs, preds):
            ax = axes[i, j]
            shown = ax.imshow(pred, cmap="magma", vmin=vmin, vmax=vmax)
            ax.set_title(r if with_left else f"{r} — {data.label(b)} {n}", fontsize=9)
            j += 1
            if with_gt:
                ax = axes[i, j]
                ax.set_facecolor("black")
                if gt is not None and gt[0].shape == pred.shape:
                    error = np.where(gt[1], np.abs(pred - gt[0]), np.nan)
                    errors = ax.imshow(error, cmap="inferno", vmin=0, vmax=ERROR_MAX_PX)
                    scored = error[np.isfinite(error)]
                    ax.set_title(f"error, EPE {scored.mean():.2f} px" if scored.size else "error", fontsize=9)
                j += 1
        fig.colorbar(shown, ax=axes[i, -1], fraction=0.05, pad=0.02).set_label("disparity (px)", fontsize=8)
        if errors is not None:
            fig.colorbar(errors, ax=axes[i, -1], fraction=0.05, pad=0.02).set_label(
                f"|error| (px, {ERROR_MAX_PX:g}+ clipped)", fontsize=8)
        for ax in axes[i]:
            ax.set_xticks([])
            ax.set_yticks([])
    return fig


def frontier(data: ReportData, stem: Path, formats=("png",)) -> list[Path]:
    """The fidelity–compute frontier of `data.frontier` (`orchestrator.report.frontier`)."""
    fig = frontier_figure(data.frontier) if data.frontier else None
    return [] if fig is None else _save(fig, stem, formats)


def frontier_figure(result: dict, title: str | None = None) -> Figure | None:
    """Kendall's tau against compute share from `strategies.simulate`'s `result`: the strategies of one name
    (their parameter settings) joined by a line in order of compute, each point's 95 % intervals (tau and
    compute, over replicates) as a shaded box around it, and the noise ceiling (when known) as a grey band."""
    strategies = [s for s in result.get("strategies", []) if s["kendall_tau"]["mean"] is not None]
    if not strategies:
        return None
    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    ax = fig.subplots()
    ceiling = result.get("noise_ceiling")
    if ceiling and ceiling["kendall_tau"]["mean"] is not None:
        iv = ceiling["kendall_tau"]["interval"]
        if iv:
            ax.axhspan(iv[0], iv[1], color="0.85", zorder=0)
        ax.axhline(ceiling["kendall_tau"]["mean"], color="0.45", linestyle="--", linewidth=1,
                   label="noise ceiling")
    names = list(dict.fromkeys(s["name"] for s in strategies))
    colours = {n: f"C{i % 10}" for i, n in enumerate(names)}
    for name in names:
        group = sorted((s for s in strategies if s["name"] == name),
                       key=lambda s: (s["compute_fraction"]["mean"], s["strategy"]))
        xs = [100 * s["compute_fraction"]["mean"] for s in group]
        ys = [s["kendall_tau"]["mean"] for s in group]
        for s, x, y in zip(group, xs, ys):
            tiv, civ = s["kendall_tau"]["interval"], s["compute_fraction"]["interval"]
            lo, hi = (tiv if tiv else (y, y))
            left, right = ((100 * civ[0], 100 * civ[1]) if civ else (x, x))
            width = max(right - left, 0.8)
            ax.fill_between([min(left, x - 0.4), min(left, x - 0.4) + width], lo, hi, color=colours[name],
                            alpha=0.18, linewidth=0)
        ax.plot(xs, ys, marker="o", color=colours[name], label=name, linewidth=1.2, markersize=4)
    ax.set_xlabel("compute (% of the full ranking's iterations × batch)")
    ax.set_ylabel("Kendall's τ against the full ranking")
    ax.set_xlim(0, 105)
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    return fig
