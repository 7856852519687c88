"""`jaxrail examples`: the paper's examples No.01-11, its figures and Table 4."""

from __future__ import annotations

import argparse
import math
import sys

from jaxrail.cli._common import add_force

HELP = """Run the paper's numerical examples No.01-11 (docs/model.md M10) and print
their summaries. Examples of one static structure (wear on/off, which rails
carry a hump) run as one compiled, vmapped batch.

--out DIR writes fig09.png (No.01-03), fig10.png (No.04-07), fig12.png (No.04
against No.08), fig13.png (No.09-11), table4.csv and table4.md (muzzle
velocity against the taper Delta_d, No.04 as Delta_d = 0) and summaries.json;
files there already are replaced only with --force (checked before the
examples run). An example that does not reach the muzzle shows "-" for what
it did not reach and the command exits 1.

--json prints one JSON object keyed "01".."11"; each value is the summary
object of `jaxrail simulate --json` (SI units)."""


def register(sub) -> None:
    p = sub.add_parser(
        "examples",
        help="run the paper's examples No.01-11 and draw its figures",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", metavar="DIR", help="write the figures, Table 4 and the summaries into DIR")
    p.add_argument("--json", action="store_true", help='print {"01": summary, ..., "11": summary} as one JSON object')
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one value in every example, e.g. --set contact.k_r=2e6 (repeatable)",
    )
    add_force(p)
    p.set_defaults(run=run)


OUT_FILES = ("fig09.png", "fig10.png", "fig12.png", "fig13.png", "table4.csv", "table4.md", "summaries.json")


def run(args) -> int:
    from jaxrail.cli._common import print_json
    from jaxrail.studies import paper

    if args.out:
        from jaxrail.io.files import check_output_dir

        check_output_dir(args.out, "--out", OUT_FILES, force=args.force)  # before anything is computed
    from jaxrail.cli.simulate import simulate_memory
    from jaxrail.scenario.config import load_scenario

    simulate_memory(load_scenario(example=4, overrides=args.set), copies=11)  # the eleven, before any runs
    runs = paper.run_examples(overrides=args.set, progress=True)  # a bad --set fails before compiling
    summaries = paper.summaries(runs)
    failed = [k for k, s in summaries.items() if s["result"] != "muzzle"]
    if args.out and failed:  # the figures and Table 4 are of launches that reached the muzzle
        print(f"jaxrail examples: nothing written to {args.out}: not every example reached the muzzle", file=sys.stderr)
    elif args.out:
        paths = paper.write_outputs(runs, args.out)
        for path in paths.values():
            print(f"written {path}", file=sys.stderr)
    if args.json:
        print_json(summaries)
    else:
        print(
            f"{'No.':<4} {'muzzle [m/s]':>12} {'exit [ms]':>9} {'max|x| [mm]':>11} {'max|θ| [deg]':>12} "
            f"{'lean [mm]':>9} {'side':>5} {'W_1 [mm]':>8} {'W_2 [mm]':>8}  result"
        )
        for k, s in summaries.items():
            print(
                f"{k:<4} {_cell(s['muzzle_velocity'], 1, '12.2f')} {_cell(s['exit_time'], 1e3, '9.4f')} "
                f"{_cell(s['max_abs_x'], 1e3, '11.4f')} {_cell(s['max_abs_theta'], math.degrees(1), '12.3f')} "
                f"{_cell(s['lean_mean'], 1e3, '+9.4f')} {s['lean_side'] or '-':>5} "
                f"{_cell(s['wear_right'], 1e3, '8.4f')} {_cell(s['wear_left'], 1e3, '8.4f')}  {s['result']}"
            )
    if failed:
        from jaxrail.cli._common import EXIT_FAILED

        print(
            f"jaxrail examples: failed: No.{', No.'.join(failed)} did not reach the muzzle "
            f"({', '.join(summaries[k]['result'] for k in failed)}); their values at the muzzle are not reported",
            file=sys.stderr,
        )
        return EXIT_FAILED
    return 0


def _cell(value, scale: float, spec: str) -> str:
    """A table cell: value x scale in `spec`, or "-" right-aligned where the
    launch did not reach it (None)."""
    width = int(spec.lstrip("+").split(".")[0])
    return f"{'-':>{width}}" if value is None else f"{value * scale:>{spec}}"
