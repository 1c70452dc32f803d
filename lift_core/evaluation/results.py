"""Benchmark results: rows (one per scene x config) to Parquet, the summary with means per dataset, markdown, and an
HTML page with each scene's comparison picture.

The Parquet file keeps one row per (dataset, scene, config): a new run replaces the rows it re-evaluated and keeps
the others, so several configs or partial runs accumulate in one file (pandas, Polars and DuckDB read it).
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

ROW_KEY = ("dataset", "scene", "config")
METRICS = ("psnr", "ssim", "lpips", "lpips_vgg", "l1", "psnr_before", "ssim_before", "lpips_before",
           "lpips_vgg_before", "l1_before")


def write_parquet(rows: list[dict], path: str | Path) -> int:
    """Merge `rows` into the Parquet file at `path` (replacing rows with the same dataset, scene and config);
    return the number of rows the file holds."""
    path = Path(path)
    fresh = {tuple(r[k] for k in ROW_KEY) for r in rows}
    kept = []
    if path.is_file():
        kept = [r for r in pq.read_table(path).to_pylist() if tuple(r.get(k) for k in ROW_KEY) not in fresh]
    every = kept + rows
    columns = list(dict.fromkeys(k for r in every for k in r))       # pyarrow takes the columns of row 0 alone
    table = pa.Table.from_pylist([{k: r.get(k) for k in columns} for r in every])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".parquet.tmp")
    pq.write_table(table, tmp)
    tmp.replace(path)                      # never a half-written results file
    return table.num_rows


def _means(rows: list[dict]) -> dict:
    out = {}
    for key in METRICS:
        values = [r.get(key) for r in rows]
        out[key] = None if not values or any(v is None for v in values) else round(float(np.mean(values)), 4)
    return out


def summarize(rows: list[dict]) -> dict:
    """The summary: scene and failure counts, metric means over the scenes that finished (None where a metric is
    unavailable for any of them), and the same per dataset."""
    ok = [r for r in rows if r["status"] == "ok"]
    datasets = sorted({r["dataset"] for r in rows})
    return {"scenes": len(rows), "failed": len(rows) - len(ok), **_means(ok),
            "by_dataset": {d: {"scenes": sum(r["dataset"] == d for r in rows),
                               **_means([r for r in ok if r["dataset"] == d])} for d in datasets}}


def _cell(value) -> str:
    if value is None:
        return "n/a"
    return f"{value:.3f}" if isinstance(value, float) else str(value)


TABLE_COLUMNS = ("psnr", "ssim", "lpips", "psnr_before", "l1_before", "l1")


def _table_row(r: dict, error_chars: int) -> list[str]:
    """A scene's cells: dataset, scene, config, status (a failure with its error cut to `error_chars`), the scores."""
    ok = r["status"] == "ok"
    status = r["status"] if ok else f"failed: {r.get('error', '')[:error_chars]}"
    cells = [_cell(r.get(c)) for c in TABLE_COLUMNS] if ok else [""] * len(TABLE_COLUMNS)
    return [r["dataset"], r["scene"], r["config"], status, *cells]


def to_markdown(rows: list[dict], summary: dict) -> str:
    """Per-scene table and the means per dataset (LPIPS n/a where the weights are not installed)."""
    lines = ["# Benchmark", "", f"{summary['scenes']} scenes, {summary['failed']} failed.", "",
             "| dataset | scene | config | status | " + " | ".join(TABLE_COLUMNS) + " |",
             "|---" * (4 + len(TABLE_COLUMNS)) + "|"]
    lines += ["| " + " | ".join(_table_row(r, 80)) + " |" for r in rows]
    lines += ["", "## Means per dataset (after test-pose refinement)", "",
              "| dataset | scenes | PSNR | SSIM | LPIPS (alex) | PSNR before refinement |", "|---|---|---|---|---|---|"]
    for d, m in summary["by_dataset"].items():
        lines.append(f"| {d} | {m['scenes']} | {_cell(m['psnr'])} | {_cell(m['ssim'])} | {_cell(m['lpips'])} | "
                     f"{_cell(m['psnr_before'])} |")
    return "\n".join(lines) + "\n"


def to_html(rows: list[dict], summary: dict, pictures: dict[str, bytes]) -> str:
    """The per-scene table as one self-contained HTML page, each scene's row with its comparison picture (PNG bytes
    by scene name: input, ground truth and render side by side) embedded."""
    head = "".join(f"<th>{c}</th>" for c in ("dataset", "scene", "config", "status", *TABLE_COLUMNS,
                                             "input | ground truth | render"))
    body = []
    for r in rows:
        picture = pictures.get(r["scene"])
        image = (f'<img src="data:image/png;base64,{base64.b64encode(picture).decode()}" '
                 f'alt="{html.escape(r["scene"])}: input, ground truth, render">') if picture else ""
        body.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in _table_row(r, 200))
                    + f"<td>{image}</td></tr>")
    return ("<!doctype html><html><head><meta charset='utf-8'><title>Benchmark</title><style>"
            "body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}td,th{border:1px solid #ccc;"
            "padding:2px 8px;font-size:13px}img{height:96px}</style></head><body><h1>Benchmark</h1>"
            f"<p>{summary['scenes']} scenes, {summary['failed']} failed.</p><table><thead><tr>{head}</tr></thead>"
            f"<tbody>{''.join(body)}</tbody></table></body></html>")
