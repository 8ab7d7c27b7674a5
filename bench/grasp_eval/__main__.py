"""``python -m bench.grasp_eval`` (the ``make bench`` entry): the default run, its table printed."""

from bench.grasp_eval.cli import main

main()
