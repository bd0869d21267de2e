"""The batch report: ``summary.json``, ``summary.csv`` and ``report.html`` in the batch folder.

``summary.json``: ``{"scenes": [{"name", "status", "psnr", ...} per scene in spec order], "mean": {column: mean
over the scenes that have it}, "failed": [{"name", "reason"}]}``; ``summary.csv`` holds the same table (one row
per scene, then a "mean" row). ``report.html`` is one static file that opens offline: the table and mean, the
failed scenes with their reasons, plots of the per-scene figures and of the mIoU-vs-threshold curves (inline SVG
drawn with matplotlib), and each scene's mesh thumbnail (inline PNG). Nothing is loaded from the network.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from opengs_fusion.batch.job import scene_dir

#: (column, header, digits) of the table, in order.
COLUMNS: tuple[tuple[str, str, int], ...] = (
    ("psnr", "PSNR dB", 2), ("ssim", "SSIM", 3), ("depth_l1_cm", "depth L1 cm", 2), ("ate_rmse_cm", "ATE cm", 2),
    ("fps", "FPS", 2), ("gaussians", "Gaussians", 0), ("fixed_miou", "fixed mIoU", 1),
    ("adaptive_miou", "adaptive mIoU", 1), ("oracle_miou", "oracle mIoU", 1), ("fixed_macc", "fixed mAcc", 1),
    ("adaptive_macc", "adaptive mAcc", 1), ("oracle_macc", "oracle mAcc", 1), ("frames", "frames", 0),
    ("map_seconds", "map s", 1),
)  # fmt: skip
PLOTTED: tuple[str, ...] = ("psnr", "ssim", "depth_l1_cm", "fps", "gaussians", "ate_rmse_cm")


def _number(v: object) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        return None
    return float(v)


def mean_row(rows: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Mean of every table column over the ok scenes that have a number for it (columns nobody has are left out)."""
    out: dict[str, float] = {}
    ok = [r for r in rows if r.get("status") == "ok"]
    for col, _, digits in COLUMNS:
        vals = [x for x in (_number(r.get(col)) for r in ok) if x is not None]
        if vals:
            out[col] = round(sum(vals) / len(vals), max(digits, 2) + 1)
    return out


def summary(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The ``summary.json`` object (per-scene rows without their bulky curve / per-class entries)."""
    slim = [{k: v for k, v in r.items() if k not in ("threshold_curve", "spec", "skipped")
             and not k.endswith("per_class_iou")} for r in rows]
    failed = [{"name": r["name"], "reason": r.get("reason", "")} for r in rows if r.get("status") != "ok"]
    return {"scenes": slim, "mean": mean_row(rows), "failed": failed}


def write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> Path:
    """The table as CSV: name, status, the :data:`COLUMNS`, reason; a last "mean" row."""
    from opengs_fusion.io.atomic import atomic_path

    cols = ["name", "status", *[c for c, _, _ in COLUMNS], "reason"]
    mean = {"name": "mean", "status": "", **mean_row(rows)}
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in [*rows, mean]:
            w.writerow({c: ("" if r.get(c) is None else r.get(c)) for c in cols})
    return path


def _svg(fig: Any) -> str:
    buf = io.StringIO()
    fig.savefig(buf, format="svg", bbox_inches="tight")
    text = buf.getvalue()
    return text[text.find("<svg"):]


def figure_plot(rows: Sequence[dict[str, Any]]) -> str:
    """Inline SVG: one bar chart per figure (scenes on x), and fixed vs adaptive mIoU grouped bars."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    ok = [r for r in rows if r.get("status") == "ok"]
    names = [str(r["name"]) for r in ok]
    panels = [c for c in PLOTTED if any(_number(r.get(c)) is not None for r in ok)]
    seg = [m for m in ("fixed_miou", "adaptive_miou", "oracle_miou") if any(_number(r.get(m)) is not None for r in ok)]
    n = len(panels) + (1 if seg else 0)
    if not ok or n == 0:
        return "<p>No scene finished: nothing to plot.</p>"
    cols = min(3, n)
    fig = Figure(figsize=(4.2 * cols, 2.8 * math.ceil(n / cols)))
    label = {c: h for c, h, _ in COLUMNS}
    for i, col in enumerate(panels):
        ax = fig.add_subplot(math.ceil(n / cols), cols, i + 1)
        ax.bar(names, [_number(r.get(col)) or 0.0 for r in ok], color="#4c72b0")
        ax.set_title(label[col], fontsize=10)
        ax.tick_params(axis="x", labelrotation=30, labelsize=8)
    if seg:
        ax = fig.add_subplot(math.ceil(n / cols), cols, n)
        width = 0.8 / len(seg)
        for k, m in enumerate(seg):
            xs = [j + (k - (len(seg) - 1) / 2) * width for j in range(len(ok))]
            ax.bar(xs, [_number(r.get(m)) or 0.0 for r in ok], width, label=label[m])
        ax.set_xticks(range(len(ok)), names, rotation=30, fontsize=8)
        ax.set_title("mIoU %: fixed vs adaptive", fontsize=10)
        top = max((_number(r.get(m)) or 0.0 for r in ok for m in seg), default=0.0)
        ax.set_ylim(0, 1.35 * top if top > 0 else 1.0)  # head room: the legend sits above the bars
        ax.legend(fontsize=7, ncol=len(seg), loc="upper center")
    fig.tight_layout()
    return _svg(fig)


def curve_plot(rows: Sequence[dict[str, Any]]) -> str:
    """Inline SVG: each scene's voxel-level mIoU over the similarity threshold, with the fixed threshold 0.6."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    curves = [(str(r["name"]), r["threshold_curve"]) for r in rows if r.get("status") == "ok"
              and isinstance(r.get("threshold_curve"), dict) and r["threshold_curve"].get("thresholds")]
    if not curves:
        return "<p>No similarity / threshold curve (no scene ran the segmentation step).</p>"
    fig = Figure(figsize=(6, 3.4))
    ax = fig.add_subplot(1, 1, 1)
    for name, c in curves:
        ax.plot(c["thresholds"], [100 * v for v in c["miou"]], marker=".", label=name)
    ax.axvline(0.6, color="grey", linestyle="--", linewidth=1, label="fixed 0.6")
    ax.set_xlabel("threshold on the normalised similarity")
    ax.set_ylabel("semantic-voxel mIoU %")
    ax.set_title("one global threshold on the semantic voxels (no objects)", fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _svg(fig)


def _fmt(v: object, digits: int) -> str:
    x = _number(v)
    if x is None:
        return "&ndash;"
    return f"{x:,.0f}" if digits == 0 else f"{x:.{digits}f}"


def table_html(rows: Sequence[dict[str, Any]]) -> str:
    """The per-scene table with a mean row (only the columns some scene has)."""
    mean = mean_row(rows)
    cols = [(c, h, d) for c, h, d in COLUMNS if c in mean]
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h, _ in cols)
    body = []
    for r in rows:
        status = html.escape(str(r.get("status")))
        cells = "".join(f"<td>{_fmt(r.get(c), d)}</td>" for c, _, d in cols)
        body.append(f'<tr class="{status}"><td>{html.escape(str(r["name"]))}</td><td>{status}</td>{cells}</tr>')
    cells = "".join(f"<td>{_fmt(mean.get(c), d)}</td>" for c, _, d in cols)
    body.append(f'<tr class="mean"><td>mean</td><td></td>{cells}</tr>')
    return f'<table id="scenes"><thead><tr><th>scene</th><th>status</th>{head}</tr></thead><tbody>' \
           f'{"".join(body)}</tbody></table>'


def thumbnails_html(out: Path, rows: Sequence[dict[str, Any]]) -> str:
    """Each finished scene's mesh thumbnail as an inline PNG."""
    items = []
    for r in rows:
        png = scene_dir(out, str(r["name"])) / "thumbnail.png"
        if r.get("status") != "ok" or not png.is_file():
            continue
        data = base64.b64encode(png.read_bytes()).decode("ascii")
        name = html.escape(str(r["name"]))
        items.append(f'<figure><img alt="{name} mesh" src="data:image/png;base64,{data}"><figcaption>{name}'
                     f'</figcaption></figure>')
    return "".join(items) or "<p>No thumbnails.</p>"


_STYLE = """body{font-family:sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse;font-size:13px}
td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}td:first-child,th:first-child{text-align:left}
tr.failed{background:#fde2e2}tr.mean{font-weight:bold;background:#eef}figure{display:inline-block;margin:6px}
figcaption{text-align:center;font-size:12px}.plots svg{max-width:100%;height:auto}"""


def report_html(out: Path, rows: Sequence[dict[str, Any]], title: str = "opengs-fusion batch report") -> str:
    """The whole static page."""
    failed = [r for r in rows if r.get("status") != "ok"]
    fail_html = "".join(f"<li><b>{html.escape(str(r['name']))}</b>: {html.escape(str(r.get('reason', '')))}</li>"
                        for r in failed)
    ok = len(rows) - len(failed)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title><style>{_STYLE}</style></head>
<body><h1>{html.escape(title)}</h1>
<p>{ok} of {len(rows)} scenes finished{f", {len(failed)} failed" if failed else ""}.</p>
<h2>Scenes</h2>{table_html(rows)}
{f'<h2>Failed scenes</h2><ul id="failed">{fail_html}</ul>' if failed else ''}
<h2>Per-scene figures</h2><div class="plots" id="figures">{figure_plot(rows)}</div>
<h2>Similarity / threshold curves</h2><p class="note">Each class's similarity thresholded on the semantic voxels
(one global threshold, before any object is formed), scored per voxel. The table's mIoU scores the Gaussians of the
objects each method returns (clustering, relevance test and instance stage included), so at 0.6 the two differ,
most on small or sparse maps.</p><div class="plots" id="curves">{curve_plot(rows)}</div>
<h2>Meshes</h2><div id="thumbnails">{thumbnails_html(out, rows)}</div>
</body></html>
"""


def write_report(out: Path, rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Write ``summary.json``, ``summary.csv`` and ``report.html`` into ``out``; returns the summary."""
    from opengs_fusion.io.atomic import atomic_write_bytes, atomic_write_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = summary(rows)
    atomic_write_json(out / "summary.json", data, indent=2, default=str)
    write_csv(out / "summary.csv", rows)
    atomic_write_bytes(out / "report.html", [report_html(out, rows).encode("utf-8")])
    return data


__all__ = ["COLUMNS", "mean_row", "summary", "write_csv", "figure_plot", "curve_plot", "table_html",
           "thumbnails_html", "report_html", "write_report"]
