"""Hierarchical RGB template-matching optical flow.

Windows of frame 0 are matched in frame 1 under a translation + rotation model by SSD over the
RGB channels, coarse to fine over a binomial pyramid (:func:`hierarchical_flow`), at given
points only (:func:`flow_at_points`), or as stored landmark templates tracked from predictions
inside a search ellipse (:func:`extract_point_templates`, :func:`track_point_templates`).
Images are (H, W, 3) RGB: uint8 at the edges, float32 in [0, 1] inside. See ``docs/flow.md``.
"""

from ._config import FlowConfig as FlowConfig
from ._depth import DepthFilterState as DepthFilterState
from ._depth import MetricDepth as MetricDepth
from ._depth import advect_to_grid as advect_to_grid
from ._depth import depth_filter_fuse as depth_filter_fuse
from ._depth import depth_filter_init as depth_filter_init
from ._depth import depth_filter_step as depth_filter_step
from ._depth import depth_from_flow as depth_from_flow
from ._depth import predict_depth as predict_depth
from ._depth import relative_depth as relative_depth
from ._depth import remove_rotational_flow as remove_rotational_flow
from ._depth import rotational_flow as rotational_flow
from ._flo import densify_grid as densify_grid
from ._flo import load_flow_npz as load_flow_npz
from ._flo import read_flo as read_flo
from ._flo import sample_dense as sample_dense
from ._flo import sample_valid as sample_valid
from ._flo import save_flow_npz as save_flow_npz
from ._flo import write_flo as write_flo
from ._hierarchy import FlowResult as FlowResult
from ._hierarchy import LevelResult as LevelResult
from ._hierarchy import flow_at_points as flow_at_points
from ._hierarchy import hierarchical_flow as hierarchical_flow
from ._hierarchy import hierarchical_flow_pyr as hierarchical_flow_pyr
from ._hierarchy import window_centers as window_centers
from ._inverse_compositional import inverse_compositional as inverse_compositional
from ._points import LevelTemplates as LevelTemplates
from ._points import PointTemplates as PointTemplates
from ._points import PointTrack as PointTrack
from ._points import empty_point_templates as empty_point_templates
from ._points import extract_point_templates as extract_point_templates
from ._points import levels_for_radius as levels_for_radius
from ._points import scatter_point_templates as scatter_point_templates
from ._points import search_radius as search_radius
from ._points import track_point_templates as track_point_templates
from ._pyramid import BINOMIAL_KERNEL as BINOMIAL_KERNEL
from ._pyramid import binomial_blur as binomial_blur
from ._pyramid import build_pyramid as build_pyramid
from ._pyramid import pyr_down as pyr_down
from ._pyramid import pyramid_shapes as pyramid_shapes
from ._pyramid import to_float_image as to_float_image
from ._quality import MatchQuality as MatchQuality
from ._quality import combined_quality as combined_quality
from ._quality import match_quality as match_quality
from ._quality import median_test as median_test
from ._sampling import bilinear_sample as bilinear_sample
from ._search import SearchResult as SearchResult
from ._search import descent as descent
from ._search import descent_path as descent_path
from ._search import error_surface as error_surface
from ._search import gauss_newton as gauss_newton
from ._search import linearize as linearize
from ._search import particles as particles
from ._search import surface_argmin as surface_argmin
from ._template import Evaluation as Evaluation
from ._template import Template as Template
from ._template import evaluate as evaluate
from ._template import make_template as make_template
from ._template import patch_ssd as patch_ssd
from ._template import residuals as residuals
from ._template import template_offsets as template_offsets
