"""Replays each golden request (clients/contract/golden, protobuf JSON mapping) against a live server and
compares the response with the golden one: floats to 1e-4, everything else exactly."""

from __future__ import annotations

import json
import math
import pathlib

import pytest
from google.protobuf import json_format
from seeq_server import GOLDEN

from seeq_client import CriticClient, pb

FILES = sorted(GOLDEN.glob("*.json"))
RPCS = {
    "GetModelInfo": (pb.GetModelInfoRequest, pb.GetModelInfoResponse),
    "DecodeSubtask": (pb.DecodeSubtaskRequest, pb.DecodeSubtaskResponse),
    "ScoreCandidates": (pb.ScoreCandidatesRequest, pb.ScoreCandidatesResponse),
}


def assert_close(got, want, path: str = "$") -> None:
    if isinstance(want, dict):
        assert isinstance(got, dict) and set(got) == set(want), f"{path}: keys {sorted(got)} != {sorted(want)}"
        for k in want:
            assert_close(got[k], want[k], f"{path}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), f"{path}: {got!r} != {want!r}"
        for i, (g, w) in enumerate(zip(got, want)):
            assert_close(g, w, f"{path}[{i}]")
    elif isinstance(want, float) and not isinstance(want, bool):
        assert math.isclose(got, want, abs_tol=1e-4), f"{path}: {got} != {want} (1e-4)"
    else:
        assert got == want, f"{path}: {got!r} != {want!r}"


def test_there_is_a_golden_pair_for_every_rpc() -> None:
    rpcs = {json.loads(f.read_text())["rpc"] for f in FILES}
    assert rpcs == set(RPCS) == {m.name for m in pb.DESCRIPTOR.services_by_name["CriticService"].methods}


@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
def test_golden_pair_replays(server, path: pathlib.Path) -> None:
    doc = json.loads(path.read_text())
    request_type, response_type = RPCS[doc["rpc"]]
    request = json_format.ParseDict(doc["request"], request_type())
    # The golden response parses as the proto's response type: the JSON names still exist.
    json_format.ParseDict(doc["response"], response_type())
    with CriticClient(server.target, timeout=30) as critic:
        response = critic.call(doc["rpc"], request)
    got = json_format.MessageToDict(response, always_print_fields_with_no_presence=True)
    assert_close(got, doc["response"])
