"""The one-command demo and the paper-scale run: a local fabloop deployment driven end to end.

* :mod:`fabloop.demo.procs`: child processes in their own process groups, stopped on exit or signal;
* :mod:`fabloop.demo.stack`: database, tokens, ``fabloop serve`` and ``fabloop worker`` processes;
* :mod:`fabloop.demo.run`: the demo itself (:func:`run_demo`, :class:`DemoConfig`, :data:`PRESETS`);
* :mod:`fabloop.demo.report`: export files, best-so-far plots and the Markdown results report.
"""

from fabloop.demo.run import PRESETS, DemoConfig, report_run, run_demo

__all__ = ["PRESETS", "DemoConfig", "report_run", "run_demo"]
