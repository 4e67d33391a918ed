"""``python -m marabunta`` is the ``marabunta`` command."""

from marabunta.cli import main

raise SystemExit(main())
