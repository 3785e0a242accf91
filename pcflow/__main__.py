"""``python -m pcflow``: the command line (``pcflow.jobs.cli``)."""

from pcflow.jobs.cli import main

main()
