"""Figures written to files: the headless pyplot every plot here draws with, and one way to save them."""

from __future__ import annotations

from pathlib import Path


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed), imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path, dpi: int = 110, layout: bool = True, **savefig) -> Path:
    """Lay `fig` out (unless `layout` is False), write it to `path` (creating its folder) and close
    it; returns the path."""
    path = Path(path)
    if layout:
        fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, **savefig)
    pyplot().close(fig)
    return path
