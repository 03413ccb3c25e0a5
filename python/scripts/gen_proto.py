#!/usr/bin/env python3
"""Regenerate (or check) the Python gRPC stubs of `proto/abpolicy/v1/policy.proto`.

The stubs are committed so that installing `abpolicy` needs no protoc: this script is how they are
made, and `--check` is how `make test` proves the committed ones match the proto (it regenerates
into a temporary directory and fails, naming the stale files, when they differ).

    python python/scripts/gen_proto.py            # rewrite python/abpolicy/v1/policy_pb2*.py{,i}
    python python/scripts/gen_proto.py --check    # exit 1 if the committed stubs are stale

Run it with the interpreter that has the pinned `grpcio-tools` (python/requirements-dev.txt):
another protoc version writes different files and `--check` reports them as stale.
"""

from __future__ import annotations

import argparse
import filecmp
import re
import shutil
import sys
import tempfile
from pathlib import Path

#: Repository root (this file is python/scripts/gen_proto.py).
REPO_ROOT = Path(__file__).resolve().parents[2]
#: Include root handed to protoc: imports and output paths are relative to it (`abpolicy/v1/...`).
PROTO_ROOT = REPO_ROOT / "proto"
#: The proto files to compile, relative to PROTO_ROOT.
PROTO_FILES = ("abpolicy/v1/policy.proto",)
#: Where the generated package tree lands (python/abpolicy/v1/...).
OUT_ROOT = REPO_ROOT / "python"
#: Files protoc writes per proto file (suffixes replacing `.proto`).
GENERATED_SUFFIXES = ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py")


def generated_paths() -> list[Path]:
    """Paths, relative to the output root, of every file this script generates."""
    out = []
    for proto in PROTO_FILES:
        stem = proto.removesuffix(".proto")
        out.extend(Path(stem + suffix) for suffix in GENERATED_SUFFIXES)
    return out


def generate(out_root: Path) -> None:
    """Run grpcio-tools' bundled protoc on PROTO_FILES, writing the stubs under `out_root`."""
    try:
        from grpc_tools import protoc
        import grpc_tools
    except ImportError:
        sys.exit("gen_proto: grpcio-tools is not installed: pip install -r python/requirements-dev.txt")
    # The well-known types (none used today) ship inside grpc_tools.
    well_known = Path(grpc_tools.__file__).parent / "_proto"
    args = [
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"-I{well_known}",
        f"--python_out={out_root}",
        f"--pyi_out={out_root}",
        f"--grpc_python_out={out_root}",
        *(str(PROTO_ROOT / p) for p in PROTO_FILES),
    ]
    code = protoc.main(args)
    if code != 0:
        sys.exit(f"gen_proto: protoc failed with exit code {code}")
    for path in out_root.rglob("*_pb2_grpc.py"):
        keep_client_only(path)


#: Where the server-side half of a generated `*_pb2_grpc.py` begins (the servicer base class).
SERVICER_START = re.compile(r"^class \w+Servicer:", re.MULTILINE)


def keep_client_only(path: Path) -> None:
    """Cut a generated `*_pb2_grpc.py` down to its version check and client stubs.

    abpolicy is a client package. grpcio-tools also writes the server's half (a servicer base class
    for a server to subclass, and the helper that registers it), which no client calls, so that half
    is left out. The tests' fake server registers its own handlers.
    """
    text = path.read_text()
    start = SERVICER_START.search(text)
    if start is not None:
        path.write_text(text[: start.start()].rstrip() + "\n")


def check() -> int:
    """Regenerate into a temporary directory and compare with the committed stubs; 0 when equal."""
    with tempfile.TemporaryDirectory(prefix="abp-gen-proto-") as tmp:
        generate(Path(tmp))
        stale = []
        for rel in generated_paths():
            fresh, committed = Path(tmp) / rel, OUT_ROOT / rel
            if not committed.is_file() or not filecmp.cmp(fresh, committed, shallow=False):
                stale.append(str(committed.relative_to(REPO_ROOT)))
    if stale:
        print(
            "gen_proto: stale generated stubs (run `python python/scripts/gen_proto.py`): "
            + ", ".join(stale),
            file=sys.stderr,
        )
        return 1
    print(f"gen_proto: {len(generated_paths())} generated files are up to date")
    return 0


def main() -> int:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--check",
        action="store_true",
        help="regenerate into a temporary directory and fail if the committed stubs differ",
    )
    args = parser.parse_args()
    if args.check:
        return check()
    with tempfile.TemporaryDirectory(prefix="abp-gen-proto-") as tmp:
        # Generate aside first so a protoc failure leaves the committed files untouched.
        generate(Path(tmp))
        for rel in generated_paths():
            dest = OUT_ROOT / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(Path(tmp) / rel, dest)
    print(f"gen_proto: wrote {len(generated_paths())} files under {OUT_ROOT.relative_to(REPO_ROOT)}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
