"""Converters from real datasets to jaxslam mission logs (``jaxslam convert``).

- :func:`convert_mrclam`: a UTIAS MRCLAM robot (odometry, barcode detections, Vicon);
- :func:`convert_stpere`: the Sant Pere Pescador marina logs (DVL, MTi AHRS, DGPS);
- :func:`revisit_truth`: the simulator's loop-event truth on a real log's ground truth.

Each returns a :class:`jaxslam.logs.MissionLog`; write it with :func:`jaxslam.logs.write_log`.
Malformed input raises :class:`jaxslam.logs.LogFormatError` naming the file and line.
"""

from jaxslam.convert.mrclam import convert_mrclam
from jaxslam.convert.stpere import convert_stpere
from jaxslam.convert.truth import revisit_truth

__all__ = ["convert_mrclam", "convert_stpere", "revisit_truth"]
