"""``python -m workers``: the worker daemon's command line (:mod:`workers.cli`, the same as ``fabloop worker``)."""

from workers.cli import main

if __name__ == "__main__":
    main()
