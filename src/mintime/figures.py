"""Figures without pyplot: a `matplotlib.figure.Figure` on its own Agg canvas.

No backend is chosen for the process and no global figure registry is used, so making a figure
here changes nothing for the caller (an interactive session keeps its backend). PNG is drawn by
the Agg canvas; PDF and SVG by matplotlib's vector backends, which `Figure.savefig` picks for
the format.
"""

from __future__ import annotations

import io
from typing import Any


def new_figure(figsize: tuple[float, float], dpi: int = 100, ncols: int = 1) -> tuple[Any, Any]:
    """A figure and its axes (an array of `ncols` axes when `ncols` > 1)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols) if ncols > 1 else fig.add_subplot()
    return fig, axes


def figure_bytes(fig: Any, format: str = "png") -> bytes:
    """The figure rendered as a `format` file (png, pdf, svg)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format=format)
    return buffer.getvalue()
