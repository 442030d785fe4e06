"""teletune: teleoperation and live controller tuning for robot arms.

Packages: ``robots`` (bodies), ``controllers`` (laws), ``sim`` (closed-loop simulator),
``server`` (realtime worker, API, dashboard: coming), ``teletune`` (command line).
"""

__version__ = "0.1.0"
