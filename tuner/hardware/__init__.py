"""Rigs in the loop: run gains on a rig, log it, judge it, identify parameters from logs.

- :mod:`tuner.hardware.runner`: :func:`~tuner.hardware.runner.run_rig`, one experiment end
  to end;
- :mod:`tuner.hardware.experiment`: the experiment and its limits (``RunSpec``);
- :mod:`tuner.hardware.loop`: the paced loop, its watchdog and its safe stop;
- :mod:`tuner.hardware.signals`: signal handlers for a block (the CLI's and the loop's);
- :mod:`tuner.hardware.log`: ``log.csv`` streamed during the run and read back;
- :mod:`tuner.hardware.realtime`: SCHED_FIFO and locked memory for the loop, where permitted;
- :mod:`tuner.hardware.prediction`: the model's prediction of a logged experiment;
- :mod:`tuner.hardware.report`: verdict, exit codes, ``metrics.json`` and ``compare.png``;
- :mod:`tuner.hardware.identify`: parameters from a log (``cltune identify``).
"""
