"""Tuning by gradient through whole-flight replays (``jvslam tune``; docs/tuning.md).

A filter plugs in as a *tunable model* ``(values, flight) -> StepOutputs`` (:class:`InsModel`,
:class:`InsCameraModel` (the INS plus a camera-rotation term: time offset and mount),
:class:`RandomWalkModel`, :class:`SlamModel` (the EKF-SLAM's own step over prepared frames));
:class:`ParamSet` maps an unconstrained vector to its noise levels
and calibration values; :class:`Loss` picks innovation NLL / position / attitude / NEES terms;
:func:`tune` runs optax Adam over a vmapped, device-sharded batch of flights with early stopping
on held-out flights; :func:`random_search` is the baseline.
"""

from ._camera import InsCameraFlight as InsCameraFlight
from ._camera import InsCameraModel as InsCameraModel
from ._camera import camera_pairs_for_steps as camera_pairs_for_steps
from ._camera import stack_camera_flights as stack_camera_flights
from ._data import pad_flight as pad_flight
from ._data import prepare_ins_flight as prepare_ins_flight
from ._data import stack_flights as stack_flights
from ._model import InsFlight as InsFlight
from ._model import InsModel as InsModel
from ._model import RandomWalkFlight as RandomWalkFlight
from ._model import RandomWalkModel as RandomWalkModel
from ._model import StepOutputs as StepOutputs
from ._model import ins_initial_cov as ins_initial_cov
from ._model import scan_checkpointed as scan_checkpointed
from ._objective import LOSSES as LOSSES
from ._objective import Loss as Loss
from ._objective import batch_metrics as batch_metrics
from ._objective import flight_sharding as flight_sharding
from ._objective import gradient_mode_for as gradient_mode_for
from ._objective import make_objective as make_objective
from ._objective import put_batch as put_batch
from ._optimise import TuneResult as TuneResult
from ._optimise import evaluate as evaluate
from ._optimise import random_search as random_search
from ._optimise import tune as tune
from ._optimise import write_tuned_toml as write_tuned_toml
from ._params import CALIBRATION_PARAMS as CALIBRATION_PARAMS
from ._params import INS_PARAMS as INS_PARAMS
from ._params import SLAM_PARAMS as SLAM_PARAMS
from ._params import Param as Param
from ._params import ParamSet as ParamSet
from ._params import ins_param_set as ins_param_set
from ._params import noise_from_values as noise_from_values
from ._params import slam_param_set as slam_param_set
from ._params import values_from_noise as values_from_noise
from ._slam_model import SlamFlight as SlamFlight
from ._slam_model import SlamModel as SlamModel
from ._slam_model import prepare_slam_flight as prepare_slam_flight
