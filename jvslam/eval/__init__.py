"""Trajectory evaluation: the numbers every jvslam feature reports through (numpy, no JAX).

Trajectories (:class:`Trajectory`: ``t`` s, ``p`` (N, 3) m, ``q`` (N, 4) Hamilton
``[w, x, y, z]`` ``world_from_body``), TUM and EuRoC files, association by time stamp,
interpolation (linear / slerp), Umeyama SE(3) / Sim(3) alignment, ATE, APE rotation, RPE over
frames / metres / seconds, attitude error, and NEES / NIS with chi-square bands. The trajectory
metrics equal evo's (``evo_ape`` / ``evo_rpe``); see ``docs/eval.md``.

Typical use::

    from jvslam import eval as jeval
    est, gt = jeval.read_tum("est.txt"), jeval.read_euroc("data.csv")
    summary = jeval.evaluate(est, gt, align="se3")   # dict, JSON-ready
    summary["ate_m"]["rmse"]
"""

from jvslam.eval._consistency import nees as nees
from jvslam.eval._consistency import nees_band as nees_band
from jvslam.eval._consistency import nees_dof as nees_dof
from jvslam.eval._consistency import nees_summary as nees_summary
from jvslam.eval._consistency import nis as nis
from jvslam.eval._metrics import STAT_NAMES as STAT_NAMES
from jvslam.eval._metrics import AttitudeError as AttitudeError
from jvslam.eval._metrics import Comparison as Comparison
from jvslam.eval._metrics import ErrorSeries as ErrorSeries
from jvslam.eval._metrics import RpeResult as RpeResult
from jvslam.eval._metrics import Sim3 as Sim3
from jvslam.eval._metrics import align as align
from jvslam.eval._metrics import align_umeyama as align_umeyama
from jvslam.eval._metrics import ape_rotation as ape_rotation
from jvslam.eval._metrics import associate as associate
from jvslam.eval._metrics import ate as ate
from jvslam.eval._metrics import attitude_error as attitude_error
from jvslam.eval._metrics import compare as compare
from jvslam.eval._metrics import error_stats as error_stats
from jvslam.eval._metrics import evaluate as evaluate
from jvslam.eval._metrics import interpolate as interpolate
from jvslam.eval._metrics import match_timestamps as match_timestamps
from jvslam.eval._metrics import quat_to_euler_zyx as quat_to_euler_zyx
from jvslam.eval._metrics import rpe as rpe
from jvslam.eval._metrics import rpe_pairs as rpe_pairs
from jvslam.eval._metrics import slerp as slerp
from jvslam.eval._metrics import wrap_deg as wrap_deg
from jvslam.eval._trajectory import EvalError as EvalError
from jvslam.eval._trajectory import Trajectory as Trajectory
from jvslam.eval._trajectory import detect_format as detect_format
from jvslam.eval._trajectory import read_euroc as read_euroc
from jvslam.eval._trajectory import read_trajectory as read_trajectory
from jvslam.eval._trajectory import read_tum as read_tum
from jvslam.eval._trajectory import write_euroc as write_euroc
from jvslam.eval._trajectory import write_tum as write_tum
