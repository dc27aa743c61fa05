"""Benchmarks: `python -m lanechange.bench {env,planner,agent} [--json]`.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> dict``;
the result maps names to medians (and ratios measured side by side in the same run).
"""
