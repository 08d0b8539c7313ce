"""``python scripts/run_stack.py`` from a checkout: the same as the ``cea-train`` command."""

from cea_app.train import main

if __name__ == "__main__":
    raise SystemExit(main())
