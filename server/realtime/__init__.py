"""The realtime side: what runs an experiment in a worker process at the loop's rate, and what
the server uses to start, command and read it.

- :mod:`.spec` (what the worker runs), :mod:`.messages` (the typed commands and events),
  :mod:`.session` (one running worker, seen from the server);
- :mod:`.worker` (the process, its loop and its command intake), :mod:`.rt` and
  :mod:`._rtclock` (the clock), :mod:`.cpus`, :mod:`.lifeline` (it dies with the server);
- :mod:`.experiment`, :mod:`.experiment_base`, :mod:`.arm_experiment`,
  :mod:`.teleop_experiment` (one tick of an arm or a teleoperation, in Python), and the
  compiled ticks and loops (:mod:`._fast_tick`, :mod:`._fast_loop`, :mod:`.generated.units`, generated);
- :mod:`.offline` (an offline teleoperation run on the compiled loop, run free);
- :mod:`.telemetry` (the shared-memory ring), :mod:`.recorder` (ring to MCAP);
- :mod:`.safety` and :mod:`._safety` (torque limits, rate limit, faults);
- :mod:`.devices` (the simulated arm, the Omni) and :mod:`.hd` with ``hd_servo.c`` (libHD).
"""
