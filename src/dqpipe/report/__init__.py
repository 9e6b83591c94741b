"""Figures and ``report.md`` from metrics files only: no number in the report is typed by hand.

Inputs (written by the training and evaluate stages, see ``dqpipe.learn.train`` and ``dqpipe.evaluate``):

- ``metrics/eval.json``: final reach errors (metres, radians) with 95 % t-intervals, success and grasp rates,
  overall, per object, for the oracle and for the held-out objects;
- ``metrics/{pretrain,finetune}/episodes.csv``: every training episode (env step at its end, return);
- ``metrics/{pretrain,finetune}/validation.csv`` and ``summary.json``: validations and the best checkpoint.

Two entry points:

- :func:`build_report` (the DVC ``report`` stage): one run, ``report.md`` and ``figures/*.png``;
- ``python -m dqpipe.report aggregate --runs DIR... [--experiments exp.json] --out reports/aggregate``:
  several runs grouped by configuration (``configurations``: all params but the reward and the seed, one code revision and precision), per
  group a DQ-vs-Euler verdict, Table III and Fig. 4 with t-intervals over seeds and Fig. 3 with a band;
- ``python -m dqpipe.report table --runs DIR... --out table.csv``: one row per run.
- ``python -m dqpipe.report per-object --runs DIR... [--metric M] [--split S]``: runs side by side per object.

Modules: ``inputs`` (metrics files) → ``configurations``, ``statistics`` → ``figures`` and ``markdown`` (with ``provenance`` and
``paper``'s figures) → ``targets`` → ``single`` (one run), ``aggregate`` (several) and ``per_object``.

Figures are drawn with matplotlib's Agg renderer on ``matplotlib.figure.Figure`` objects (no pyplot
global state, no display needed).
"""

from dqpipe.report.aggregate import *  # noqa: F401,F403
from dqpipe.report.cli import main  # noqa: F401
from dqpipe.report.configurations import *  # noqa: F401,F403
from dqpipe.report.figures import *  # noqa: F401,F403
from dqpipe.report.inputs import *  # noqa: F401,F403
from dqpipe.report.markdown import *  # noqa: F401,F403
from dqpipe.report.paper import *  # noqa: F401,F403
from dqpipe.report.per_object import *  # noqa: F401,F403
from dqpipe.report.provenance import *  # noqa: F401,F403
from dqpipe.report.single import *  # noqa: F401,F403
from dqpipe.report.statistics import *  # noqa: F401,F403
from dqpipe.report.targets import *  # noqa: F401,F403
