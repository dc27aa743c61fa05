"""Entry point of `python -m lanechange.bench`."""

from __future__ import annotations

import importlib
import json

from lanechange.cli import ArgumentParser, run_cli

SUBCOMMANDS = {
    "env": ("lanechange.bench.env", "policy steps per second of every scenario, with highway-fast-v0 as reference"),
    "planner": ("lanechange.bench.planner", "wall time of the optimizer: inference b1, training b32, scipy reference"),
    "agent": ("lanechange.bench.agent", "closed-loop step time of difflane (predictor + optimizer, batch 1)"),
    "episodes": ("lanechange.bench.episodes", "closed-loop throughput: episodes one at a time against side by side, batched"),
    "dataset": ("lanechange.bench.dataset", "opening a dataset with and without its content-hash check, and the hash alone"),
    "waymo": ("lanechange.bench.waymo", "WOMD scenarios converted per second by one worker, on synthetic scenario files"),
}


def main(argv: list[str] | None = None) -> int:
    """Parse the subcommand's arguments (every one checked before any benchmark runs), run it, print its result."""
    parser = ArgumentParser(prog="python -m lanechange.bench", description="Benchmarks; medians measured in one run.")
    # parser_class: the subcommands' errors are one line too
    sub = parser.add_subparsers(dest="which", required=True, metavar="{" + ",".join(SUBCOMMANDS) + "}", parser_class=ArgumentParser)
    modules = {}
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--json", action="store_true", help="print one JSON object only")
        try:
            modules[name] = importlib.import_module(module_name)
        except ImportError:  # a benchmark whose module is not there yet
            continue
        modules[name].add_arguments(p)
    args = parser.parse_args(argv)
    if args.which not in modules:
        parser.error(f"benchmark '{args.which}' is not available in this build")
    result = modules[args.which].run(args)
    if args.json:
        print(json.dumps(result))
    else:
        _print(result)
    return 0


def _print(result: dict, indent: int = 0) -> None:
    """One ``key: value`` line per entry; nested tables indented under their key."""
    for k, v in result.items():
        if isinstance(v, dict):
            print(" " * indent + f"{k}:")
            _print(v, indent + 4)
        else:
            print(" " * indent + f"{k}: {v}")


if __name__ == "__main__":
    run_cli(main)
