"""The shipped stubs are what grpcio-tools makes from proto/ today."""

from __future__ import annotations

import importlib.util
import pathlib
import shutil
import sys

import pytest

HERE = pathlib.Path(__file__).resolve().parent
PKG = HERE.parent
sys.path.insert(0, str(PKG))
import gen_stubs  # noqa: E402

SHIPPED = PKG / "seeq_client" / "_proto"


def test_shipped_stubs_match_a_fresh_generation_from_the_proto(tmp_path: pathlib.Path) -> None:
    gen_stubs.generate(tmp_path)
    for name in gen_stubs.GENERATED:
        fresh, shipped = (tmp_path / name).read_text(), (SHIPPED / name).read_text()
        assert fresh == shipped, (
            f"seeq_client/_proto/{name} is stale against proto/: run `python clients/python/gen_stubs.py` and commit"
        )


def test_the_freshness_check_notices_a_changed_proto(tmp_path: pathlib.Path) -> None:
    proto_root = tmp_path / "proto"
    shutil.copytree(gen_stubs.PROTO_ROOT, proto_root)
    proto = proto_root / gen_stubs.PROTO
    text = proto.read_text()
    assert "repeated float q_values = 1;" in text
    proto.write_text(text.replace("repeated float q_values = 1;", "repeated float scores = 1;"))
    gen_stubs.generate(tmp_path / "out", proto_root)
    assert (tmp_path / "out" / "critic_pb2.py").read_text() != (SHIPPED / "critic_pb2.py").read_text()


def test_stubs_describe_the_service_in_the_proto() -> None:
    from seeq_client import pb

    service = pb.DESCRIPTOR.services_by_name["CriticService"]
    assert [m.name for m in service.methods] == ["DecodeSubtask", "ScoreCandidates", "GetModelInfo"]
    assert pb.DESCRIPTOR.package == "seeq.v1"
    fields = {f.name: f.number for f in pb.ScoreCandidatesRequest.DESCRIPTOR.fields}
    assert fields == {"observation": 1, "subtask": 2, "candidates": 3, "valid_steps": 4, "normalized": 5}


@pytest.mark.parametrize("module", ["seeq_client._proto.critic_pb2", "seeq_client._proto.critic_pb2_grpc"])
def test_stubs_import_inside_the_package(module: str) -> None:
    assert importlib.util.find_spec(module) is not None
