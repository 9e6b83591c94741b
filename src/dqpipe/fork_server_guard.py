"""Imported first by the workers' fork server (:func:`dqpipe.workers.start_fork_server`), before the modules it
preloads: the server then ends with the process that started it even while it still imports them (seconds: torch).
The server's own loop notices its owner's end only after the imports; a stage stopped during its setup (a Ctrl-C, a
kill) left the server importing, and holding the stage's stdout, after the stage had ended.

The watch is a thread (``_end_with``) that the server has when it forks each worker: Python 3.11, which pyproject
pins, forks it without a word; 3.12 and later would warn at every fork that the process has threads.
"""

import os

from dqpipe.workers import FORK_SERVER_OWNER_ENV, _end_with

_end_with(int(os.environ.get(FORK_SERVER_OWNER_ENV) or os.getppid()))
