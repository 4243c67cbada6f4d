"""``focuspool-serve``: run the policy server.

    focuspool-serve --bundle bundles/lift --http-port 8000 --zenoh-listen tcp/0.0.0.0:7447
    focuspool-serve --config serve.yaml           # settings file (YAML or JSON)
    FOCUSPOOL_TOKEN=... focuspool-serve           # any setting as FOCUSPOOL_<NAME>
    focuspool-serve --bundle DIR --check          # verify + load the bundle, print a summary, exit

Every setting of ``service.config.ServeSettings`` is a flag (``--max-batch 4``, lists
repeat the flag, booleans have ``--no-...``). Exit status: 0 ok; 2 invalid setting,
refused bundle or taken port (one line); 1 a bug.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import typing

from clients.cli_support import add_debug_flag, run_cli

from .config import ServeSettings, load_settings


def _is_bool(annotation) -> bool:
    return annotation is bool


def _is_list(annotation) -> bool:
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _is_list(typing.get_args(annotation)[0])
    return origin is list


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="focuspool-serve", description="FocusPool policy server (HTTP + Zenoh).",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS,
                   help="YAML or JSON settings file (also FOCUSPOOL_CONFIG)")
    p.add_argument("--check", action="store_true", help="verify and load the bundle, print a summary, exit")
    p.add_argument("--print-settings", action="store_true", help="print the effective settings and exit")
    add_debug_flag(p)
    for name, f in ServeSettings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        help_ = f.description or name
        if _is_bool(f.annotation):
            p.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
                           help=help_)
        elif _is_list(f.annotation):
            p.add_argument(flag, dest=name, action="append", metavar="VALUE", default=argparse.SUPPRESS,
                           help=help_ + " (repeat the flag for several)")
        else:
            p.add_argument(flag, dest=name, metavar=name.split("_")[-1].upper(), default=argparse.SUPPRESS,
                           help=help_)
    return p


def main(argv: list[str] | None = None) -> int:
    args = vars(build_parser().parse_args(argv))
    debug = args.pop("debug")
    return run_cli("focuspool-serve", lambda: _serve(args), debug)


def _serve(args: dict) -> int:
    check = args.pop("check")
    print_settings = args.pop("print_settings")
    config_file = args.pop("config", None)
    settings = load_settings(args, config_file)  # SettingsError (a ValueError) names every bad field
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if print_settings:
        print(json.dumps(settings.public_dict(), indent=2))
        return 0

    from .bundle import BundleError
    from .server import PolicyServer

    server = PolicyServer(settings)
    try:
        if check:
            rt = server.load()
            print(json.dumps({"ok": True, **rt.info()}, indent=2))
            return 0
        server.run()
    except BundleError as exc:
        raise BundleError(f"bundle refused: {exc}") from exc
    return 0  # a port or endpoint that is taken raises StartupError, an OSError: one line, exit 2


if __name__ == "__main__":
    sys.exit(main())
