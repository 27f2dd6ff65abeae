"""``python -m jbeam``: the jbeam command line."""

from jbeam.cli import main

raise SystemExit(main())
