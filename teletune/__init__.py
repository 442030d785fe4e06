"""teletune: teleoperation and live controller tuning for robot arms.

Packages: ``robots`` (bodies), ``controllers`` (laws), ``sim`` (closed-loop simulator),
``scenarios`` (typed studies), ``server`` (realtime worker, API, store, dashboard), ``teletune``
(command line and figures).
"""

__version__ = "0.1.0"
