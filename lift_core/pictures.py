"""The pictures of a lift's report: the contact sheet (one PNG) and the self-contained report.html.

Contact sheet, top to bottom: the input photo, the coarse (registered) and calibrated depth of the input view and the
training curves; one row per trajectory level with the first and last frame of each of its clips, labelled with the
clip's path ("left", "left/up", ...); eight renders along the novel-view path. The curves are the training loss and
the held-out PSNR per iteration, drawn here (OpenCV) for the PNG and as inline SVG for the HTML.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass

import cv2
import numpy as np

from lift_core.export import depth_preview

TILE_H = 120            # every picture of the sheet is scaled to this height
MAX_WIDTH = 1600        # rows wrap past this width
PAD = 6
LABEL_H = 18
BACKGROUND = (245, 245, 245)


@dataclass
class ReportPictures:
    """What the report shows, as arrays: input [H, W, 3] uint8; coarse and calibrated depth [h, w] of the input view
    (0 = invalid); clips: (clip id, level, first frame, last frame) in plan order; renders [K, H, W, 3] uint8 along the
    novel-view path; the training log's "loss" and "eval" entries."""

    input: np.ndarray
    coarse_depth: np.ndarray
    calibrated_depth: np.ndarray
    clips: list[tuple[str, int, np.ndarray, np.ndarray]]
    renders: np.ndarray
    loss: list[dict]
    evals: list[dict]


def path_renders(frames: np.ndarray, count: int = 8) -> np.ndarray:
    """`count` frames evenly spaced along a video's frames [F, H, W, 3] (all of them when it has fewer)."""
    return frames[np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int))]


def _fit(image: np.ndarray, height: int = TILE_H) -> np.ndarray:
    scale = height / image.shape[0]
    return cv2.resize(image, (max(1, round(image.shape[1] * scale)), height), interpolation=cv2.INTER_AREA)


def _labelled(image: np.ndarray, label: str) -> np.ndarray:
    tile = np.full((image.shape[0] + LABEL_H, image.shape[1], 3), BACKGROUND, np.uint8)
    tile[LABEL_H:] = image
    cv2.putText(tile, label, (2, LABEL_H - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (40, 40, 40), 1, cv2.LINE_AA)
    return tile


def _curves(loss: list[dict], evals: list[dict]) -> tuple[float, list[tuple]]:
    """(the last iteration, [(name, steps, values scaled to [0, 1], least value, greatest value)]) of the loss and the
    held-out PSNR, each on its own scale; a curve without finite values is left out."""
    out = []
    for name, entries, key in (("loss", loss, "loss"), ("held-out PSNR (dB)", evals, "psnr")):
        pts = np.array([(e["step"], e[key]) for e in entries if e.get(key) is not None and np.isfinite(e[key])],
                       float).reshape(-1, 2)
        if len(pts):
            lo, hi = float(pts[:, 1].min()), float(pts[:, 1].max())
            scaled = np.full(len(pts), 0.5) if hi - lo < 1e-12 else (pts[:, 1] - lo) / (hi - lo)
            out.append((name, pts[:, 0], scaled, lo, hi))
    span = max([1.0] + [float(x.max()) for _, x, _, _, _ in out])
    return span, out


def curves_image(loss: list[dict], evals: list[dict], width: int = 320, height: int = TILE_H) -> np.ndarray:
    """The training loss (blue, left scale) and held-out PSNR (red, right scale) against the iteration, as RGB."""
    out = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 8, width - 8, 8, height - 16
    cv2.rectangle(out, (left, top), (right, bottom), (200, 200, 200), 1)
    span, curves = _curves(loss, evals)
    for name, x, ys, _, _ in curves:
        colour = (40, 90, 200) if name == "loss" else (200, 50, 40)
        pts = np.stack([left + x / span * (right - left), bottom - ys * (bottom - top)], -1).round().astype(np.int32)
        cv2.polylines(out, [pts], False, colour, 1, cv2.LINE_AA)
        if len(pts) == 1:                  # a single point draws no line
            cv2.circle(out, (int(pts[0, 0]), int(pts[0, 1])), 2, colour, -1)
    label = "loss (blue), held-out PSNR (red) by iteration"
    cv2.putText(out, label, (left, height - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (60, 60, 60), 1, cv2.LINE_AA)
    return out


def _rows(tiles: list[np.ndarray]) -> list[np.ndarray]:
    """Tiles of equal height laid left to right, wrapped into rows no wider than MAX_WIDTH."""
    rows, current, width = [], [], 0
    for tile in tiles:
        if current and width + PAD + tile.shape[1] > MAX_WIDTH:
            rows.append(current)
            current, width = [], 0
        current.append(tile)
        width += PAD + tile.shape[1]
    if current:
        rows.append(current)
    out = []
    for row in rows:
        gap = np.full((row[0].shape[0], PAD, 3), BACKGROUND, np.uint8)
        out.append(np.concatenate([part for tile in row for part in (tile, gap)][:-1], axis=1))
    return out


def contact_sheet(p: ReportPictures) -> np.ndarray:
    """The contact sheet (module docstring) as an RGB image."""
    head = [_labelled(_fit(p.input), "input"), _labelled(_fit(depth_preview(p.coarse_depth)), "coarse depth"),
            _labelled(_fit(depth_preview(p.calibrated_depth)), "calibrated depth"),
            _labelled(curves_image(p.loss, p.evals), "training")]
    rows = _rows(head)
    for level in sorted({level for _, level, _, _ in p.clips}):
        tiles = [_labelled(np.concatenate([_fit(first), _fit(last)], axis=1), f"{clip} (first, last)")
                 for clip, lv, first, last in p.clips if lv == level]
        rows += _rows(tiles)
    rows += _rows([_labelled(_fit(r), f"path {k + 1}") for k, r in enumerate(p.renders)])
    width = max(r.shape[1] for r in rows) + 2 * PAD
    parts = []
    for row in rows:
        band = np.full((row.shape[0] + PAD, width, 3), BACKGROUND, np.uint8)
        band[PAD:, PAD:PAD + row.shape[1]] = row
        parts.append(band)
    parts.append(np.full((PAD, width, 3), BACKGROUND, np.uint8))
    return np.concatenate(parts, axis=0)


def png_bytes(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def _img(image: np.ndarray, title: str, height: int = 160) -> str:
    data = base64.b64encode(png_bytes(_fit(image, height))).decode()
    return (f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(title)}">'
            f"<figcaption>{html.escape(title)}</figcaption></figure>")


def curves_svg(loss: list[dict], evals: list[dict], width: int = 560, height: int = 220) -> str:
    """The training curves as inline SVG: loss (left axis) and held-out PSNR (right axis) against the iteration."""
    left, right, top, bottom = 50, width - 50, 12, height - 30
    span, curves = _curves(loss, evals)
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" class="curves">',
             f'<rect x="{left}" y="{top}" width="{right - left}" height="{bottom - top}" fill="none" stroke="#ccc"/>',
             f'<text x="{(left + right) / 2}" y="{height - 8}" text-anchor="middle">'
             f"iteration (0 to {int(span)})</text>"]
    for name, x, ys, lo, hi in curves:
        colour, anchor, at = ("#2860c8", "end", left - 4) if name == "loss" else ("#c83228", "start", right + 4)
        coords = " ".join(f"{left + s / span * (right - left):.1f},{bottom - v * (bottom - top):.1f}"
                          for s, v in zip(x, ys))
        parts.append(f'<polyline points="{coords}" fill="none" stroke="{colour}" stroke-width="1.5"><title>{name}'
                     "</title></polyline>")
        parts.append(f'<text x="{at}" y="{top + 10}" text-anchor="{anchor}" fill="{colour}">{hi:.3g}</text>')
        parts.append(f'<text x="{at}" y="{bottom}" text-anchor="{anchor}" fill="{colour}">{lo:.3g}</text>')
        parts.append(f'<text x="{at}" y="{(top + bottom) / 2}" text-anchor="{anchor}" fill="{colour}">{name}</text>')
    parts.append("</svg>")
    return "".join(parts)


def _table(header: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


STYLE = ("body{font-family:sans-serif;margin:2em;color:#222}figure{display:inline-block;margin:4px;text-align:center}"
         "figcaption{font-size:12px}table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ccc;"
         "padding:2px 8px;font-size:13px}svg text{font-size:11px}.stand-in{color:#b00;font-weight:bold}")


def report_html(report: dict, p: ReportPictures, stage_rows: list[list]) -> str:
    """The report (tasks.report's dict) with its pictures as one self-contained HTML page (images embedded)."""
    title = f"Lift of {report['image']['source']}"
    backends = [[name, row["backend"], "yes: not the paper's model" if row.get("stand_in") else "no",
                 row.get("paper", "")] for name, row in report["backends"].items()]
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
             f"<style>{STYLE}</style></head><body><h1>{html.escape(title)}</h1>",
             f"<p>Config <code>{html.escape(report['config'])}</code>, {report['seconds']:.1f} s in all.</p>",
             "<h2>Backends</h2>", _table(["stage", "backend", "weight-free stand-in", "the paper's"], backends),
             "<h2>Input and depth of the input view</h2>", _img(p.input, "input"),
             _img(depth_preview(p.coarse_depth), "coarse depth (registered)"),
             _img(depth_preview(p.calibrated_depth), "calibrated depth")]
    for level in sorted({level for _, level, _, _ in p.clips}):
        parts.append(f"<h2>Generated clips, level {level} (first and last frame)</h2>")
        parts += [_img(np.concatenate([_fit(first), _fit(last)], axis=1), clip)
                  for clip, lv, first, last in p.clips if lv == level]
    parts += ["<h2>Along the novel-view path</h2>"] + [_img(r, f"path {k + 1}") for k, r in enumerate(p.renders)]
    parts += ["<h2>Training</h2>", curves_svg(p.loss, p.evals)]
    parts += ["<h2>Stages</h2>", _table(["stage", "state", "seconds to compute", "seconds this run"], stage_rows)]
    parts += ["<h2>Counts</h2>", _table(["count", "value"], [[k, v] for k, v in report["counts"].items()
                                                             if v is not None])]
    parts.append("</body></html>")
    return "\n".join(parts)
