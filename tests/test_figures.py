"""What a reader sees in the figures: labels legible on fog, bubbles inside their axes."""

from __future__ import annotations

import numpy as np


def test_the_eval_sheet_label_is_legible_on_a_white_fog_sky():
    """White text with a thin outline vanished on a fog sky (~245 DN)."""
    from enhance.evaluate import _label

    sky = np.full((256, 512, 3), 245, np.uint8)
    out = _label(sky, "enhanced 23.41 dB / 0.8123")
    band = out[:20, :200].astype(int)
    text = band.max(axis=2) > 200
    assert 0.05 < text.mean() < 0.5  # the glyphs
    assert np.median(band[~text]) < 80  # on a dark band: contrast > 3:1 against white
    np.testing.assert_array_equal(out[40:], sky[40:])  # the image below is untouched


def test_figure1_keeps_every_bubble_inside_the_axes_and_legend_markers_small():
    from paper.table2 import MODELS, figure1_plot

    doc = {
        "scale": "cpu",
        "results": [{"model": m, "ssim": 0.8 + 0.02 * i} for i, m in enumerate(MODELS)],
    }
    fig = figure1_plot(doc)
    fig.canvas.draw()
    ax = fig.axes[0]
    box = ax.get_window_extent()
    pts = fig.dpi / 72.0
    for coll in ax.collections:
        (size,) = set(coll.get_sizes())
        radius = np.sqrt(size) / 2 * pts  # marker area in points^2 -> radius in pixels
        for x, y in ax.transData.transform(coll.get_offsets()):
            assert box.x0 <= x - radius and x + radius <= box.x1, (x, radius, box)
            assert box.y0 <= y - radius and y + radius <= box.y1, (y, radius, box)
    legend = ax.get_legend()
    assert {float(s) for h in legend.legend_handles for s in h.get_sizes()} == {30.0}
