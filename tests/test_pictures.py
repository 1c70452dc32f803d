"""The report's pictures (lift_core/pictures.py): the contact sheet's layout and content, the curves, and a
self-contained report.html."""

from __future__ import annotations

import re

import numpy as np

from lift_core.pictures import (
    LABEL_H,
    PAD,
    TILE_H,
    ReportPictures,
    contact_sheet,
    curves_image,
    curves_svg,
    path_renders,
    report_html,
)


def solid(colour, h=40, w=60):
    return np.full((h, w, 3), colour, np.uint8)


def pictures(levels=((("left", 1), ("right", 1)), (("left/up", 2),))):
    clips = [(clip, level, solid((10 * k, 200, 0)), solid((10 * k, 0, 200)))
             for k, (clip, level) in enumerate(c for lv in levels for c in lv)]
    depth = np.tile(np.linspace(1.0, 3.0, 60, dtype=np.float32), (40, 1))
    loss = [{"step": s, "loss": 1.0 / s} for s in (1, 50, 100)]
    evals = [{"step": s, "psnr": 15.0 + s / 10} for s in (50, 100)]
    return ReportPictures(solid((255, 0, 0)), depth, depth * 2, clips, np.stack([solid((0, 0, 255))] * 8), loss, evals)


def test_the_sheet_shows_the_input_first_then_one_row_per_level_then_the_path():
    sheet = contact_sheet(pictures())
    top = PAD + LABEL_H
    # the input photo, scaled to the tile height, at the top left
    assert np.all(sheet[top + 5:top + TILE_H - 5, PAD + 5:PAD + 60] == [255, 0, 0])
    row = lambda k: PAD + k * (TILE_H + LABEL_H + PAD) + LABEL_H + TILE_H // 2           # noqa: E731
    # row 1: level 1's two clips, first frame (green) then last (blue); row 2: level 2's clip; row 3: the renders
    line1, line2, line3 = sheet[row(1)], sheet[row(2)], sheet[row(3)]
    greens = lambda line: int(np.sum((line[:, 1] == 200) & (line[:, 2] == 0)))      # noqa: E731
    assert greens(line1) == 2 * 180 and greens(line2) == 180 and greens(line3) == 0
    assert int(np.sum(np.all(line3 == [0, 0, 255], axis=1))) == 8 * 180
    assert sheet.shape[0] == PAD + 4 * (TILE_H + LABEL_H + PAD)


def test_rows_wrap_at_the_sheet_width():
    many = tuple((f"c{k}", 1) for k in range(12))            # 12 clips x 360 px: more than one 1600 px row
    sheet = contact_sheet(pictures(levels=(many,)))
    assert sheet.shape[1] <= 1600 + 2 * PAD + 360 and sheet.shape[0] > PAD + 4 * (TILE_H + LABEL_H + PAD)


def test_curves_draw_the_loss_and_the_psnr():
    p = pictures()
    image = curves_image(p.loss, p.evals)
    blue = np.sum((image[..., 2] > 150) & (image[..., 0] < 100))
    red = np.sum((image[..., 0] > 150) & (image[..., 2] < 100))
    assert blue > 20 and red > 20
    svg = curves_svg(p.loss, p.evals)
    assert svg.count("<polyline") == 2 and "held-out PSNR" in svg and ">25<" in svg    # PSNR 25 dB at step 100
    assert curves_svg([], []).count("<polyline") == 0


def test_path_renders_are_spread_along_the_video():
    frames = np.arange(30)[:, None, None, None] * np.ones((1, 2, 2, 3), np.uint8)
    assert path_renders(frames)[:, 0, 0, 0].tolist() == [0, 4, 8, 12, 17, 21, 25, 29]
    assert len(path_renders(frames[:5])) == 5


def test_the_html_page_is_self_contained_and_names_cached_stages_with_their_computing_time():
    report = {"image": {"source": "photo.png"}, "config": "tiny", "seconds": 1.5,
              "backends": {"generation": {"backend": "warp", "stand_in": True, "paper": "motionctrl"}},
              "counts": {"views": 13, "gaussians": 5000}}
    page = report_html(report, pictures(), [["training", "Cached", "12.34", "0.05"]])
    sources = re.findall(r'src="([^"]+)"', page)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    assert len(sources) == 1 + 2 + 3 + 8                      # input, two depths, three clips, eight renders
    assert "<td>Cached</td><td>12.34</td><td>0.05</td>" in page and "yes: not the paper&#x27;s model" in page
    assert "http" not in page.replace("http://www.w3.org/2000/svg", "")
