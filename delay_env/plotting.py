"""Plotting helpers shared by the packages (``agents``, ``experiments``): matplotlib on the Agg backend.

matplotlib is optional (the ``plot`` extra): :func:`pyplot` returns None without it, and the callers skip
their figures.
"""

from __future__ import annotations

from pathlib import Path


def pyplot():
    """matplotlib.pyplot on the Agg backend, or None when the ``plot`` extra is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def save_figure(plt, fig, path: Path, dpi: int = 120) -> Path:
    """Lay out (unless the figure has its own layout engine), write and close a matplotlib figure; returns its
    path."""
    if fig.get_layout_engine() is None:
        fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


__all__ = ["pyplot", "save_figure"]
