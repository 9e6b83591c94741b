"""``python -m dqpipe.report``: see :mod:`dqpipe.report.cli`."""

from dqpipe.report.cli import main

raise SystemExit(main())
