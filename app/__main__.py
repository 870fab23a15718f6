"""python -m app …: the cell's command line."""

from app.cli import main

raise SystemExit(main())
