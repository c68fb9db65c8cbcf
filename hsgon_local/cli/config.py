"""``hsgon config show``: the resolved run configuration, as JSON or TOML (a file ``--config`` reads back)."""

from __future__ import annotations

import argparse
import sys

from hsgon_local.cli.common import emit_json
from hsgon_local.cli.run_options import add_run_options, episode_config


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("config", help="the run configuration")
    actions = parser.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = actions.add_parser("show", help="print the resolved configuration (profile, --config file and flags)")
    show.add_argument("--toml", action="store_true", help="TOML, for a file that --config reads back")
    show.add_argument("--provenance", action="store_true",
                      help="with the sha256 of every model and scene file (they must be present)")
    show.add_argument("--json", action="store_true", help="JSON (the default output)")
    add_run_options(show)
    show.set_defaults(handler=run_show)


def run_show(args: argparse.Namespace) -> int:
    from hsgon_local.config.toml_io import config_to_toml, dumps

    config = episode_config(args)
    if args.provenance:
        from hsgon_local.bench.provenance import digest, provenance

        record = provenance(config)
        record["digest"] = digest(record)
        if args.toml:
            sys.stdout.write(dumps(record))
        else:
            emit_json(record)
        return 0
    if args.toml:
        sys.stdout.write(config_to_toml(config))
    else:
        emit_json(config.to_dict())
    return 0
