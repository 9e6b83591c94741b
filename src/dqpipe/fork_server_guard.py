"""Imported first by the workers' fork server (:func:`dqpipe.workers.start_fork_server`), before the modules it
preloads: the server then ends with the process that started it even while it still imports them (seconds: torch).
The server's own loop notices its owner's end only after the imports; a stage stopped during its setup (a Ctrl-C, a
kill) left the server importing, and holding the stage's stdout, after the stage had ended."""

import os

from dqpipe.workers import FORK_SERVER_OWNER_ENV, _end_with

_end_with(int(os.environ.get(FORK_SERVER_OWNER_ENV) or os.getppid()))
