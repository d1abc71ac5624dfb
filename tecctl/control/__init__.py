"""Controllers of the TEC current.

Every controller outputs the TEC current directly (A, positive heats the cold side, see
:mod:`tecctl.plant.params`), is handed the control period ``dt`` on every call and never reads a
clock: the same object runs a board in real time and the simulator as fast as the CPU allows.

- :mod:`tecctl.control.pid`: the discrete PID every later controller builds on (the paper's
  fixed-gain PID and its integral-separated IS-PID are two settings of it).
- :mod:`tecctl.control.registry`: every controller by name, what it needs
  (``spec(name).requires``) and the typed resources it is built from;
  :func:`tecctl.control.build.build_controller` builds one with its estimator.
- :mod:`tecctl.control.plantcontrols`: what a scenario may ask of a simulated plant.
- :mod:`tecctl.control.simloop`: a minimal closed-loop simulation against the three-node plant,
  for tuning and tests.
"""
