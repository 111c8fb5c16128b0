"""rlps.experiments: ``rlps experiment`` (run a grid of trainings) and ``rlps report`` (the paper's tables).

* ``grid``   - environments x rules x nets x seeds, presets ``paper`` and ``quick``, grid files
* ``runner`` - launches ``rlps train`` per run, resumable, with a rich progress view
* ``logs``   - reads an experiment folder (round logs, done markers)
* ``stats``  - the numbers (R̄, R̄_end, % of Baseline-sum, steps to threshold, spread, rliable IQM / P(improvement))
* ``report`` - REPORT.md and PNG figures

For rlps.cli::

    from rlps.experiments import runner, report
    p = sub.add_parser("experiment"); runner.add_arguments(p); p.set_defaults(func=runner.run)
    p = sub.add_parser("report");     report.add_arguments(p); p.set_defaults(func=report.run)

``python -m rlps.experiments experiment|report ...`` works without rlps.cli.
"""

from . import grid, stats  # noqa: F401  (light imports; runner/report load on use)

__all__ = ["grid", "stats", "runner", "report", "logs"]
