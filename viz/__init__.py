"""Visualisation: flow colour legends (and, with the viz extra, the viser app, videos, plots).

Plot helpers import matplotlib lazily; install it with ``pip install 'pcflow[viz]'``.
"""

from viz.flow_colors import flow_legend_image, save_flow_legend

__all__ = ["flow_legend_image", "save_flow_legend"]
