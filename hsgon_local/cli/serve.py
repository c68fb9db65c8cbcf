"""``hsgon serve``: the agent behind a local HTTP/JSON service (``hsgon_local.robot.serve``).

Everything is checked before the port is bound: the HTTP stack (the ``serve`` extra), the run configuration
(flags or ``--config``; without either, the ``local`` profile with ``--perception models``), that its
perception can serve real frames (no oracle), the address and token rule, the limits. Ctrl-C or SIGTERM
stops the service (open episodes end with it) and exits 0.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from hsgon_local.cli.run_options import add_run_options, episode_config
from hsgon_local.config.run_config import perception_presets

TOKEN_ENV = "HSGON_SERVE_TOKEN"


def register(subparsers: argparse._SubParsersAction) -> None:
    from hsgon_local.robot import serve
    parser = subparsers.add_parser("serve", help="the agent behind a local HTTP/JSON service (for robot stacks)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; another needs --token)")
    parser.add_argument("--port", type=int, default=8765, help="port (default 8765; 0 picks a free one)")
    parser.add_argument("--token", default=None,
                        help=f"every request must send 'Authorization: Bearer T' (default ${TOKEN_ENV}; a token on the "
                             "command line is visible to other users of the machine)")
    parser.add_argument("--max-episodes", type=int, default=serve.DEFAULT_MAX_EPISODES, help="open episodes at most")
    parser.add_argument("--max-body-mb", type=float, default=serve.DEFAULT_MAX_BODY / 2**20,
                        help="largest request body in MiB (default 32); larger ones get 413 unread")
    parser.add_argument("--max-connections", type=int, default=serve.DEFAULT_MAX_CONNECTIONS,
                        help="open connections at most (default 16); at the cap the one that has waited longest for "
                             "its request is dropped to make room, and only when all are being served a new one gets 503")
    parser.add_argument("--request-timeout", type=float, default=serve.DEFAULT_REQUEST_TIMEOUT_S, metavar="S",
                        help="a whole request (head and body) must arrive within S seconds (default 30); else 408")
    parser.add_argument("--plugin", type=Path, action="append", default=[], metavar="FILE.py",
                        help="a Python file that registers adapters (register_adapter of "
                        "hsgon_local.config.adapter_registry) for --config")
    parser.add_argument("--log", action="store_true", help="log every request on stderr")
    add_run_options(parser)
    parser.set_defaults(handler=run)


def load_plugins(paths: list[Path]) -> None:
    import importlib.util

    from hsgon_local.cli import UserError

    for path in paths:
        if not path.is_file() or path.suffix != ".py":
            raise UserError(f"--plugin {path}: not a Python file")
        sys.path.insert(0, str(path.resolve().parent))
        spec = importlib.util.spec_from_file_location(path.stem, path)
        if spec is None or spec.loader is None:
            raise UserError(f"--plugin {path}: can't be imported")
        module = importlib.util.module_from_spec(spec)
        sys.modules[path.stem] = module
        try:
            spec.loader.exec_module(module)
        except Exception as exc:  # noqa: BLE001 - the user's code: whatever it raises is theirs to fix
            sys.modules.pop(path.stem, None)
            raise UserError(f"--plugin {path}: importing it failed{_where_in(exc, path)}: {type(exc).__name__}: "
                            f"{str(exc)[:200]}") from None


def _where_in(exc: BaseException, path: Path) -> str:
    """`` at line N``: the plugin's own line that raised (a SyntaxError says its line itself)."""
    import traceback

    if isinstance(exc, SyntaxError) and exc.lineno:
        return f" at line {exc.lineno}"
    own = path.resolve()
    lines = [frame.lineno for frame in traceback.extract_tb(exc.__traceback__) if Path(frame.filename).resolve() == own]
    return f" at line {lines[-1]}" if lines else ""


def run(args: argparse.Namespace) -> int:
    import math

    from hsgon_local.cli import UserError
    from hsgon_local.robot.serve import ServeOptions, check_options, check_servable, make_server

    if not (math.isfinite(args.max_body_mb) and args.max_body_mb > 0):
        raise UserError(f"--max-body-mb must be a positive number, got {args.max_body_mb}")
    options = check_options(ServeOptions(
        host=args.host, port=args.port, token=args.token or os.environ.get(TOKEN_ENV) or None,
        max_body_bytes=int(args.max_body_mb * 2**20), max_episodes=args.max_episodes,
        max_connections=args.max_connections, request_timeout_s=args.request_timeout))
    load_plugins(args.plugin)
    if not args.config and not args.perception and "models" in perception_presets():
        args.perception = "models"  # robot frames carry no simulator truth: the default is model perception
    config = episode_config(args)
    check_servable(config)
    try:
        server = make_server(config, options, log=args.log)  # the serve extra is checked first, then models load
    except OSError as exc:
        raise UserError(f"--host {args.host} --port {args.port}: can't listen there ({exc.strerror or exc})") from None
    host, port = server.server_address[:2]
    print(f"hsgon serve: http://{host}:{port} ({'token required' if options.token else 'no token'}; "
          f"at most {options.max_episodes} episodes; schema at /openapi.json); Ctrl-C stops", file=sys.stderr, flush=True)
    try:
        server.serve_forever()  # uvicorn turns SIGTERM/Ctrl-C into a graceful stop, then re-raises it
    except KeyboardInterrupt:
        print("hsgon serve: stopped", file=sys.stderr)
    finally:
        server.server_close()
    return 0
