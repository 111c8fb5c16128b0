"""rlps.experiments: ``rlps experiment`` (run a grid of trainings) and ``rlps report`` (the paper's tables).

What the paper fixes:

* ``paper``     - its names for the rules (checked against the server's registry), its thresholds, its order

``rlps experiment`` (entry points ``runner.add_arguments`` / ``runner.run``):

* ``grid``      - environments x rules x nets x seeds, presets (``paper``, ``quick``, ``ll-claim``,
                ``ll-nets``, ``others``), grid files
* ``store``     - the experiment folder: experiment.json, status.json, the one rule of a finished run
                (``done_state``), packed round logs (rounds.jsonl.gz), portable records, the lock
* ``procs``     - one run's processes: start ``rlps train``, reap, stop, find stragglers by marker
* ``tail``      - follows a growing round log
* ``views``     - progress, plain lines or rich
* ``scheduler`` - runs a list of runs, N at a time, until done or signalled
* ``estimate``  - ``--estimate``: short real runs, the grid's expected duration
* ``runner``    - the command line

``rlps report`` (entry points ``report.add_arguments`` / ``report.run``):

* ``logs``      - reads an experiment folder (round logs, done markers)
* ``stats``     - the numbers (R̄, R̄_end, % of Baseline-sum, steps to threshold, spread, rliable IQM / P(improvement))
* ``cells``     - those numbers per (environment, network), shared by tables and figures
* ``markdown``  - number formats, tables, definitions, the experiment folder as a portable path
* ``tables``    - the report's tables
* ``claims``    - "The paper's claims": one row per claim, 95 % interval, verdict (``claims.decide``)
* ``figures``   - the PNG figures (matplotlib)
* ``report``    - REPORT.md: the sections in order, and the command line

``python -m rlps.experiments experiment|report ...`` works without rlps.cli.
"""

from . import grid, stats  # noqa: F401  (light imports; runner/report load on use)

__all__ = ["grid", "stats", "runner", "report", "logs"]
