"""Compute-frontier labels: legible (no two overlap, none outside the axes) when points crowd."""

from __future__ import annotations

from difftetris_cli.analysis.figures import _new_figure, place_labels


def test_crowded_labels_do_not_overlap():
    fig, (ax,) = _new_figure(1, width=6.0, height=4.0)
    xs = [20.0, 21.0, 22.0, 23.0, 60.0, 61.0, 300.0, 310.0]
    ys = [4.0, 4.1, 3.9, 4.0, 2.0, 2.05, 5.0, 5.0]
    ax.plot(xs, ys, "o")
    ax.set_xscale("log")
    ax.set_ylim(0, 7)
    ax.set_xlim(10, 600)
    anns = place_labels(ax, list(zip(xs, ys, strict=True)), [f"Mask + Heur run {i}"
                                                             for i in range(len(xs))])
    renderer = fig.canvas.get_renderer()
    boxes = [a.get_window_extent(renderer) for a in anns]
    frame = ax.get_window_extent(renderer)
    for i, a in enumerate(boxes):
        assert frame.x0 <= a.x0 and a.x1 <= frame.x1 and frame.y0 <= a.y0 and a.y1 <= frame.y1
        for b in boxes[i + 1:]:
            assert not a.overlaps(b)
