"""``contactkit serve export|run`` and ``contactkit registry push|list|show|alias|pull``.

Every verb imports its implementation lazily, and none imports torch or the training stack except
``serve export`` (which reads a checkpoint: the ``export`` extra), so the robot PC runs
``contactkit registry pull`` and ``serve run`` with the ``serve`` extra alone (no torch).
"""

from __future__ import annotations

import json
from pathlib import Path

from contactkit.cli.verbs import FromEnv, Verb, arg


def serve_export(args) -> int:
    """Export a checkpoint for serving: contactkit serve export CKPT OUT_DIR"""
    from contactkit.serve.export import export_model

    out = export_model(Path(args.checkpoint), Path(args.out_dir), metrics=args.metrics,
                       onnx=not args.no_onnx, overwrite=args.overwrite)
    cfg = json.loads((out / "config.json").read_text())
    for name, mod in cfg["modules"].items():
        err = mod.get("parity_max_abs_err")
        print(f"{name:>10}: {mod.get('onnx', '(no onnx)')}" + ("" if err is None else f"  parity {err:.1e}"))
    print(f"exported {cfg['family']} to {out}")
    return 0


def serve_run(args) -> int:
    """Run the inference service: contactkit serve run --registry URL [--host --port --token-file --log-level]"""
    from contactkit.serve.service import serve

    if args.token and args.token_file:
        raise SystemExit("serve run: give --token or --token-file, not both")
    serve(args.registry or _default_registry(), host=args.host, port=args.port, token=args.token,
          token_file=args.token_file, max_batch=args.max_batch, docs=args.docs,
          cache_dir=args.cache, max_body=args.max_body, log_level=args.log_level)
    return 0


def _default_registry() -> str:
    from contactkit.serve.registry import default_registry_url

    return default_registry_url()


def _registry(args):
    from contactkit.serve.registry import Registry

    return Registry(args.registry, token=args.token, cache_dir=args.cache)


def registry_push(args) -> int:
    """Push an exported model directory as a new version: contactkit registry push DIR NAME"""
    m = _registry(args).push(Path(args.dir), args.name)
    print(f"pushed {m['name']}:{m['version']} ({len(m['files'])} files, family {m['family']})")
    return 0


def registry_list(args) -> int:
    """List the models in the registry with their versions and aliases."""
    from contactkit.serve.registry import broken_records

    rows = _registry(args).list()
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for r in rows:
        aliases = ", ".join(f"@{a}={v}" for a, v in sorted(r["aliases"].items()))
        print(f"{r['name']}: versions {r['versions'][0]}..{r['versions'][-1]} ({len(r['versions'])})"
              + (f"  {aliases}" if aliases else ""))
        for what, why in broken_records(r):
            print(f"  broken {r['name']}{what}: {why}")
    if not rows:
        print("(no models)")
    return 0


def registry_show(args) -> int:
    """Show a model (NAME) or one version's manifest (NAME:VERSION or NAME@ALIAS) as JSON."""
    print(json.dumps(_registry(args).show(args.ref), indent=1, sort_keys=True))
    return 0


def registry_alias(args) -> int:
    """Point an alias at a version: contactkit registry alias NAME VERSION ALIAS"""
    rec = _registry(args).alias(args.name, args.version, args.alias)
    print(f"{rec['name']}@{rec['alias']} -> {rec['version']}")
    return 0


def registry_pull(args) -> int:
    """Pull a verified copy: contactkit registry pull NAME@ALIAS [--to DIR]"""
    path = _registry(args).pull(args.ref, to=args.to)
    print(path)
    return 0


#: Where a registry verb finds the store.
STORE_ARGS = (
    arg("--registry", default=None,
        help="store URL: a path, an fsspec URL or http(s)://service (default $CONTACTKIT_REGISTRY)"),
    arg("--token", default=FromEnv("CONTACTKIT_TOKEN"),
        help="bearer token for an http(s) registry (default $CONTACTKIT_TOKEN)"),
    arg("--cache", default=None, help="pull cache directory (default $CONTACTKIT_CACHE)"),
)

VERBS = [
    Verb("serve", "export", serve_export, args=(
        arg("checkpoint", help="checkpoint.pt written by contactkit train fit"),
        arg("out_dir", help="directory to create"),
        arg("--metrics", default=None, help="eval metrics.json (default: eval/ beside the checkpoint)"),
        arg("--no-onnx", action="store_true", help="skip the ONNX graphs"),
        arg("--overwrite", action="store_true", help="replace OUT_DIR if it exists"),
    )),
    Verb("serve", "run", serve_run, args=(
        arg("--registry", default=None, help="store to serve: a path or fsspec URL"),
        arg("--host", default="127.0.0.1", help="bind address (0.0.0.0 for the robot network)"),
        arg("--port", type=int, default=8080),
        arg("--token", default=None,
            help="require this bearer token (visible in the process list: prefer --token-file or "
                 "$CONTACTKIT_TOKEN)"),
        arg("--token-file", default=None,
            help="require the bearer token in this file's first line (default $CONTACTKIT_TOKEN_FILE, "
                 "then $CONTACTKIT_TOKEN)"),
        arg("--docs", action="store_true", help="serve /docs and /openapi.json (behind the token)"),
        arg("--cache", default=None, help="the service's model cache directory"),
        arg("--max-body", type=int, default=4 << 20, help="largest predict body, bytes"),
        arg("--max-batch", type=int, default=64,
            help="most samples run as one batch from concurrent predict requests (1: no batching)"),
        arg("--log-level", default="info", choices=("debug", "info", "warning", "error"),
            help="stderr log: the address, registry and models at start, then one access line per "
                 "request (warning: warnings and errors only, no access log; default info)"),
    )),
    Verb("registry", "push", registry_push, args=(
        arg("dir", help="exported model directory"),
        arg("name", help="model name, [a-z0-9][a-z0-9_-]*"),
        *STORE_ARGS,
    )),
    Verb("registry", "list", registry_list, args=(
        arg("--json", action="store_true", help="machine-readable output"),
        *STORE_ARGS,
    )),
    Verb("registry", "show", registry_show, args=(
        arg("ref", help="NAME, NAME:VERSION or NAME@ALIAS"),
        *STORE_ARGS,
    )),
    Verb("registry", "alias", registry_alias, args=(
        arg("name"),
        arg("version", type=int),
        arg("alias", help="e.g. production, staging"),
        *STORE_ARGS,
    )),
    Verb("registry", "pull", registry_pull, args=(
        arg("ref", help="NAME@ALIAS or NAME:VERSION"),
        arg("--to", default=None, help="copy the verified version here (default: cache only)"),
        *STORE_ARGS,
    )),
]
