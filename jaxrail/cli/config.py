"""`jaxrail config show`: the whole resolved configuration with units."""

from __future__ import annotations

from jaxrail.cli._common import add_scenario_args, scenario_from_args


def register(sub) -> None:
    p = sub.add_parser(
        "config",
        help="show the resolved configuration",
        description="Show the resolved configuration: every default (docs/model.md M9) with its unit, "
        "after the example, file and --set overrides. The TOML output is a valid scenario file.",
    )
    csub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    show = csub.add_parser("show", help="print every key with its value and unit")
    add_scenario_args(show, tolerances=False)
    show.add_argument(
        "--json",
        action="store_true",
        help='print {"name", "config", "units", "bounds" (each number\'s accepted [lo, hi], SI)} as one JSON object',
    )
    show.set_defaults(run=run)


def run(args) -> int:
    from jaxrail.cli._common import print_json
    from jaxrail.scenario.config import bounds, to_toml, units

    scenario = scenario_from_args(args)
    if args.json:
        print_json({"name": scenario.name, "config": scenario.config, "units": units(), "bounds": bounds()})
    else:
        print(f"# jaxrail scenario: {scenario.name} (SI units unless a key says otherwise)\n")
        print(to_toml(scenario.config), end="")
    return 0
