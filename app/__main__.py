"""python -m app …: the cell's command line."""

from app.cli import main

if __name__ == "__main__":  # not when a spawned process (the twin's) imports it as __mp_main__
    raise SystemExit(main())
