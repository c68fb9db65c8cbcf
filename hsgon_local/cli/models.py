"""``hsgon models list|verify|path|quantize|doctor``: what model files are known, present, intact, and
where; requantised copies; which llama.cpp build is installed.

Exit codes: 0 done; 1 ``verify`` found a present file whose checksum is wrong; 2 bad input
(unknown model name, malformed registry, ``path`` of a model that is not present).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

from hsgon_local.cli import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, UserError
from hsgon_local.models.registry import (
    ROLES,
    ModelChecksumError,
    ModelEntry,
    ModelNotFoundError,
    Registry,
    RegistryError,
    load_registry,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", action="store_true", help="machine-readable output")
    common.add_argument(
        "--registry", metavar="PATH", help="model registry JSON (default: $HSGON_MODEL_REGISTRY, else the built-in)"
    )

    parser = subparsers.add_parser(
        "models",
        help="list, verify and locate model files",
        description="The model registry: which model files the backends know, where each is, and checksums.",
    )
    sub = parser.add_subparsers(dest="models_command", metavar="ACTION", required=True)

    listing = sub.add_parser("list", parents=[common], help="every known model, present or not, and where")
    listing.add_argument("--role", choices=ROLES, help="only models of this role")
    listing.set_defaults(handler=cmd_list)

    check = sub.add_parser(
        "verify", parents=[common], help="check sha256 of present files (exit 1 on a mismatch), list missing ones"
    )
    check.add_argument("names", nargs="*", metavar="NAME", help="models to check (default: all)")
    check.set_defaults(handler=cmd_verify)

    path = sub.add_parser("path", parents=[common], help="print a model's file path (a chunked package is assembled first)")
    path.add_argument("name", metavar="NAME")
    path.add_argument("--verify", action="store_true", help="also check its sha256 (exit 1 on a mismatch)")
    path.set_defaults(handler=cmd_path)

    quantize = sub.add_parser(
        "quantize", parents=[common], help="write a q4_0/q8_0 copy of a GGUF LLM, or an int8 copy of the CenterNet "
        "detector (calibrated on offline-world frames), into the user's model folder"
    )
    quantize.add_argument("name", metavar="NAME")
    quantize.add_argument("--type", dest="qtype", required=True, choices=("q4_0", "q8_0", "int8"),
                          help="q4_0 / q8_0: GGUF language models; int8: the ONNX CenterNet detector")
    quantize.add_argument("--folder", metavar="DIR", help="user model folder (default: $HSGON_MODELS_DIR, else "
                          "~/.cache/hsgon/models)")
    quantize.add_argument("--threads", type=int, default=2)
    quantize.add_argument("--replace", action="store_true", help="overwrite a copy recorded before")
    quantize.set_defaults(handler=cmd_quantize)

    doctor = sub.add_parser("doctor", parents=[common], help="the llama.cpp build (CPU flags) and the registries in use")
    doctor.set_defaults(handler=cmd_doctor)

    from hsgon_local.models.tools import vlm_builder
    build = sub.add_parser("build-random", help="build a random-weight VLM (text GGUF + mmproj) to measure what a "
                           "real-size model costs (never its quality)")
    vlm_builder.add_arguments(build)
    build.set_defaults(handler=vlm_builder.run)


# --------------------------------------------------------------------------------------------- helpers


def _registry(args: argparse.Namespace) -> Registry:
    try:
        return load_registry(args.registry)
    except RegistryError as exc:
        raise UserError(str(exc)) from None


def _size(n: int | None) -> str:
    if n is None:
        return "?"
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


def _table(rows: Sequence[Sequence[str]], header: Sequence[str]) -> str:
    widths = [max(len(str(row[i])) for row in [header, *rows]) for i in range(len(header))]
    lines = []
    for row in [header, *rows]:
        cells = [str(cell).ljust(width) for cell, width in zip(row, widths, strict=True)]
        lines.append("  ".join(cells).rstrip())
    return "\n".join(lines)


def _print_json(data: Any) -> None:
    json.dump(data, sys.stdout, indent=2)
    sys.stdout.write("\n")


def _state(entry: ModelEntry) -> dict[str, Any]:
    """Presence of a model without hashing or writing anything."""
    location = entry.locate()
    if location is not None:
        return {"status": "present", "path": str(location.path), "via": location.via}
    if entry.assemblable() is not None:
        return {"status": "assemblable", "path": None, "via": None}
    return {"status": "missing", "path": None, "via": None}


# --------------------------------------------------------------------------------------------- commands


def cmd_list(args: argparse.Namespace) -> int:
    registry = _registry(args)
    entries = registry.by_role(args.role) if args.role else list(registry)
    states = [(entry, _state(entry)) for entry in entries]
    if args.json:
        _print_json(
            {
                "registry": registry.origin,
                "models": [{**entry.to_dict(), **state, "how_to_get": entry.how_to_get()} for entry, state in states],
            }
        )
        return EXIT_OK
    rows = []
    for entry, state in states:
        if state["status"] == "present":
            where = f"{state['path']}  [{state['via']}]"
        elif state["status"] == "assemblable":
            where = f"run: hsgon models path {entry.name}"
        else:
            where = "get: " + " | ".join(source.summary() for source in entry.sources)
        rows.append((entry.name, entry.role, entry.format, _size(entry.size_bytes), state["status"], where))
    print(f"registry: {registry.origin}")
    print(_table(rows, ("NAME", "ROLE", "FORMAT", "SIZE", "STATUS", "WHERE")))
    present = sum(1 for _, state in states if state["status"] == "present")
    print(f"{present} of {len(states)} present; `hsgon models list --json` gives how to get each one")
    return EXIT_OK


def cmd_verify(args: argparse.Namespace) -> int:
    registry = _registry(args)
    results = registry.verify(args.names or None)
    mismatched = [r for r in results if r.status == "mismatch"]
    missing = [r for r in results if r.status == "missing"]
    if args.json:
        _print_json(
            {
                "registry": registry.origin,
                "ok": not mismatched,
                "results": [r.to_dict() for r in results],
                "mismatched": [r.name for r in mismatched],
                "missing": [r.name for r in missing],
            }
        )
        return EXIT_FAILED if mismatched else EXIT_OK
    rows = []
    for r in results:
        if r.status == "missing":
            continue
        detail = {"ok": "sha256 ok", "unknown": "no sha256 in the registry", "mismatch": "CHECKSUM MISMATCH"}
        rows.append((r.name, r.role, r.status, detail[r.status], str(r.path)))
    if rows:
        print(_table(rows, ("NAME", "ROLE", "STATUS", "CHECK", "PATH")))
    for r in mismatched:
        print(f"error: {r.message}", file=sys.stderr)
    if missing:
        print(f"missing ({len(missing)}): {', '.join(r.name for r in missing)}")
        if args.names:
            for r in missing:
                print(f"  {r.message}")
    checked = len(results) - len(missing)
    print(f"{checked} present, {len(mismatched)} mismatched, {len(missing)} missing")
    return EXIT_FAILED if mismatched else EXIT_OK


def cmd_path(args: argparse.Namespace) -> int:
    registry = _registry(args)
    entry = registry.get(args.name)
    try:
        path = entry.resolve(verify=args.verify)
    except ModelNotFoundError as exc:
        if not args.json:
            raise
        _print_json({"name": entry.name, "role": entry.role, "path": None, "error": str(exc)})
        return EXIT_BAD_INPUT
    except ModelChecksumError as exc:
        if args.json:
            _print_json({"name": entry.name, "role": entry.role, "path": str(exc.path), "error": str(exc)})
        else:
            print(f"hsgon: error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    if args.json:
        _print_json({"name": entry.name, "role": entry.role, "format": entry.format, "path": str(path)})
    else:
        print(path)
    return EXIT_OK


def cmd_quantize(args: argparse.Namespace) -> int:
    from hsgon_local.models.tools.quantize import quantize

    if args.threads < 1:
        raise UserError(f"--threads must be >= 1, got {args.threads}")
    if args.qtype == "int8":
        return _quantize_detector(args)
    copy = quantize(args.name, args.qtype, registry=_registry(args), folder=args.folder, threads=args.threads,
                    replace=args.replace)
    return _print_copy(args, copy, {"source_type": copy.source_type}, f"requantised from {copy.source_type}",
                       "--llm-model")


def _quantize_detector(args: argparse.Namespace) -> int:
    from hsgon_local.envs.calibration import calibration_frames
    from hsgon_local.models.tools.quantize import writable_model_folder
    from hsgon_local.models.tools.quantize_onnx import quantize_detector

    writable_model_folder(args.folder)  # before the calibration frames are rendered

    copy = quantize_detector(args.name, registry=_registry(args), folder=args.folder, replace=args.replace,
                             frames=calibration_frames())
    return _print_copy(args, copy, {"calibration_frames": copy.calibration_frames},
                       f"calibrated on {copy.calibration_frames} offline-world views", "--detector-model")


def _print_copy(args: argparse.Namespace, copy: Any, facts: dict[str, Any], how: str, flag: str) -> int:
    """What a quantised copy is and where it went (JSON or a sentence), and the flag that uses it."""
    if args.json:
        _print_json({**copy.entry.to_dict(), "path": str(copy.path), "user_registry": str(copy.registry_path), **facts})
    else:
        print(f"{copy.entry.name}: {copy.path} ({_size(copy.entry.size_bytes)}, sha256 {copy.entry.sha256[:12]}..., "
              f"{how}); recorded in {copy.registry_path}")
        print(f"use it with {flag} {copy.entry.name}")
    return EXIT_OK


def cmd_doctor(args: argparse.Namespace) -> int:
    from hsgon_local.models.tools.cpu_features import RECORD_FILE, detect, read_record

    record = read_record()
    report: dict[str, Any] = {"llama_build": record, "recommended": detect().cmake_args}
    try:
        import llama_cpp  # only to report what is installed

        report["llama_cpp"] = {"version": llama_cpp.__version__,
                               "system_info": llama_cpp.llama_print_system_info().decode(errors="replace").strip()}
    except ImportError:
        report["llama_cpp"] = None
    report["registry"] = _registry(args).origin
    if args.json:
        _print_json(report)
        return EXIT_OK
    if record:
        print(f"llama.cpp build: {record['build']} ({record['reason']})\n  CMAKE_ARGS: {record['cmake_args']}")
    else:
        print(f"llama.cpp build: not recorded ({sys.prefix}/{RECORD_FILE} missing: built outside install.sh)")
    print(f"  this CPU's widest working build: {report['recommended']}")
    if report["llama_cpp"]:
        print(f"llama-cpp-python {report['llama_cpp']['version']}: {report['llama_cpp']['system_info']}")
    else:
        print("llama-cpp-python: not installed (pip install 'hsgon-local[llamacpp]' or ./install.sh local)")
    print(f"registry: {report['registry']}")
    return EXIT_OK
