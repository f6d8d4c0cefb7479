#!/usr/bin/env python3
"""Regenerates the gRPC stubs shipped in seeq_client/_proto from the repository's proto/ with grpcio-tools.

    python clients/python/gen_stubs.py            # rewrite the shipped stubs
    python clients/python/gen_stubs.py --out DIR  # write them elsewhere (the freshness test diffs the two)

The only post-processing: protoc writes `from seeq.v1 import critic_pb2` into the service module, an absolute
import of a top-level `seeq` package that does not exist here; it becomes a relative import within _proto.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent
PROTO_ROOT = HERE.parent.parent / "proto"
PROTO = "seeq/v1/critic.proto"
DEFAULT_OUT = HERE / "seeq_client" / "_proto"
# The files this script owns in the output directory.
GENERATED = ("critic_pb2.py", "critic_pb2.pyi", "critic_pb2_grpc.py")
ABSOLUTE_IMPORT = "from seeq.v1 import critic_pb2 as seeq_dot_v1_dot_critic__pb2"
RELATIVE_IMPORT = "from . import critic_pb2 as seeq_dot_v1_dot_critic__pb2"


def generate(out: pathlib.Path, proto_root: pathlib.Path = PROTO_ROOT) -> list[pathlib.Path]:
    from grpc_tools import protoc  # a build-time tool, not a runtime dependency

    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        include = pathlib.Path(protoc.__file__).parent / "_proto"  # google/protobuf/*.proto
        args = [
            "grpc_tools.protoc",
            f"-I{proto_root}",
            f"-I{include}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            str(proto_root / PROTO),
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed on {proto_root / PROTO}")
        written = []
        for name in GENERATED:
            src = pathlib.Path(tmp) / "seeq" / "v1" / name
            text = src.read_text()
            if name == "critic_pb2_grpc.py":
                if ABSOLUTE_IMPORT not in text:
                    raise RuntimeError(f"unexpected import layout in {name}; update gen_stubs.py")
                text = text.replace(ABSOLUTE_IMPORT, RELATIVE_IMPORT)
            dst = out / name
            dst.write_text(text)
            written.append(dst)
    init = out / "__init__.py"
    if not init.exists():
        init.write_text('"""Generated from proto/seeq/v1/critic.proto by clients/python/gen_stubs.py. Do not edit."""\n')
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=DEFAULT_OUT)
    parser.add_argument("--proto-root", type=pathlib.Path, default=PROTO_ROOT)
    args = parser.parse_args(argv)
    for path in generate(args.out, args.proto_root):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
