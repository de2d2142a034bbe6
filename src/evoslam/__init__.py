"""evoslam: 2D laser SLAM by evolutionary optimisation.

Public entry points: :func:`evoslam.io.read_log` (CARMEN or ROS bag into a
:class:`evoslam.log.Log`), :mod:`evoslam.geometry` (SE(2) pose arrays),
:mod:`evoslam.sim` (thesis simulator), :mod:`evoslam.metrics`.
"""

__version__ = "0.1.0"
