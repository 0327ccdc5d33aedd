"""Plots at the imperative edge (matplotlib Agg canvases written to PNG; no pyplot state).

:mod:`jvslam.viz._flow`: flow fields, relative depth, SSD error surfaces, histograms of
:mod:`jvslam.flow` results (docs/flow.md).
"""

from ._flow import plot_depth as plot_depth
from ._flow import plot_error_surface as plot_error_surface
from ._flow import plot_flow_field as plot_flow_field
from ._flow import plot_histograms as plot_histograms
from ._flow import window_surface as window_surface
