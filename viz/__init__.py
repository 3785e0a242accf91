"""Visualisation: the viser 3D app, flow colour legends, headless screenshots.

Example::

    import viz
    viewer = viz.show_flow(points, flow, colors=colors)   # (N, 3) arrays; prints the URL
    viewer.update(points, gt_flow=new_flow)                # live: nodes update in place

viser, matplotlib and selenium are imported when used (``pip install 'pcflow[viz]'``).
"""

from viz.app import EpisodeBrowser, FlowViewer, StepPrediction, TrainingView, browse_data, show_flow
from viz.flow_colors import flow_legend_image, save_flow_legend
from viz.scene import FlowFrame, FlowScene, flow_frame_from_rgbd

__all__ = [
    "EpisodeBrowser",
    "FlowFrame",
    "FlowScene",
    "FlowViewer",
    "StepPrediction",
    "TrainingView",
    "browse_data",
    "flow_frame_from_rgbd",
    "flow_legend_image",
    "save_flow_legend",
    "show_flow",
]
