#!/usr/bin/env python3
"""Writes the golden request/response pairs in clients/contract/golden/ (protobuf JSON mapping), one file
per case: {"rpc": NAME, "request": {...}, "response": {...}}. The requests are built from the parity fixture
(tests/fixtures/parity) and answered by a live `seeq serve --checkpoint tests/fixtures/parity/checkpoint`.

    clients/python/.venv/bin/python clients/contract/make_golden.py   # SEEQ_BIN overrides target/debug/seeq

Run it only when the contract changes on purpose (a new field, a new RPC); the Python and Rust clients'
tests replay every file against a live server and compare the responses (floats to 1e-4).
"""

from __future__ import annotations

import io
import json
import pathlib
import sys

import numpy as np
from google.protobuf import json_format
from PIL import Image

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "python" / "tests"))
from seeq_server import GOLDEN, Fixture, SeeqServer  # noqa: E402

from seeq_client import CriticClient, make_candidates, pb  # noqa: E402


def to_json(message) -> dict:
    return json_format.MessageToDict(message, always_print_fields_with_no_presence=True)


def raw_image(camera: str, image: np.ndarray) -> pb.Image:
    h, w, _ = image.shape
    return pb.Image(camera=camera, raw=pb.RawImage(height=h, width=w, rgb8=image.tobytes()))


def png_image(camera: str, image: np.ndarray) -> pb.Image:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", optimize=False)
    return pb.Image(camera=camera, encoded=buf.getvalue())


def observation(fx: Fixture, name: str, robot: str, png: tuple[str, ...] = ()) -> pb.Observation:
    case = fx.cases[name]
    images = [(png_image if c in png else raw_image)(c, img) for c, img in fx.images(name).items()]
    return pb.Observation(robot_id=robot, task=case["task"], embodiment=case["embodiment"], images=images)


def score_request(fx: Fixture, name: str, robot: str, png: tuple[str, ...] = ()) -> pb.ScoreCandidatesRequest:
    case = fx.cases[name]
    request = pb.ScoreCandidatesRequest(
        observation=observation(fx, name, robot, png),
        candidates=make_candidates(fx.candidates(name)),
        valid_steps=case["valid_steps"],
        normalized=case["normalized"],
    )
    if case["subtask"] is not None:
        request.subtask = case["subtask"]
    return request


def cases(fx: Fixture) -> list[tuple[str, str, object]]:
    return [
        ("GetModelInfo", "GetModelInfo", pb.GetModelInfoRequest()),
        ("DecodeSubtask", "DecodeSubtask", pb.DecodeSubtaskRequest(observation=observation(fx, "d_decode_long", "golden"))),
        ("ScoreCandidates", "ScoreCandidates.decoded_subtask", score_request(fx, "c_decode", "golden")),
        (
            "ScoreCandidates",
            "ScoreCandidates.given_subtask_png_normalized",
            score_request(fx, "b_left_missing_norm", "golden", png=("base_0_rgb",)),
        ),
    ]


def main() -> int:
    fx = Fixture()
    GOLDEN.mkdir(parents=True, exist_ok=True)
    with SeeqServer() as server, CriticClient(server.target, timeout=30) as critic:
        for rpc, file, request in cases(fx):
            response = critic.call(rpc, request)
            if rpc == "ScoreCandidates":  # sanity: the server agrees with the fixture
                name = "c_decode" if "decoded" in file else "b_left_missing_norm"
                np.testing.assert_allclose(response.q_values, fx.q_values(name), atol=1e-4)
            path = GOLDEN / f"{file}.json"
            doc = {"rpc": rpc, "request": to_json(request), "response": to_json(response)}
            path.write_text(json.dumps(doc, indent=1) + "\n")
            print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
