"""What CriticClient fills in when the caller leaves it out: the critic's only embodiment, asked once."""

from __future__ import annotations

from concurrent import futures

import grpc
import numpy as np
import pytest

from seeq_client import CriticClient, pb
from seeq_client._proto import critic_pb2_grpc as pb_grpc

IMAGES = {"base_0_rgb": np.zeros((4, 4, 3), np.uint8)}
CANDIDATES = np.zeros((2, 3, 14), np.float32)


class Recorder(pb_grpc.CriticServiceServicer):
    """A critic with these embodiments that records the embodiment of each ScoreCandidates call."""

    def __init__(self, embodiments: list[str]):
        self.embodiments = embodiments
        self.info_calls = 0
        self.scored: list[str] = []

    def GetModelInfo(self, request, context):
        self.info_calls += 1
        return pb.GetModelInfoResponse(model_version="recorder", action_dim=14, embodiments=self.embodiments)

    def ScoreCandidates(self, request, context):
        self.scored.append(request.observation.embodiment)
        return pb.ScoreCandidatesResponse(q_values=[0.0, 1.0], best_index=1, subtask="s", model_version="recorder")


@pytest.fixture()
def recorder():
    servers = []

    def start(embodiments: list[str]) -> tuple[Recorder, CriticClient]:
        servicer = Recorder(embodiments)
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
        pb_grpc.add_CriticServiceServicer_to_server(servicer, server)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        servers.append(server)
        return servicer, CriticClient(f"127.0.0.1:{port}", retries=0)

    yield start
    for s in servers:
        s.stop(grace=None)


def test_score_uses_the_critics_only_embodiment_and_asks_for_it_once(recorder) -> None:
    servicer, critic = recorder(["bimanual_eef"])
    for _ in range(3):
        assert critic.score(IMAGES, CANDIDATES, "fold").best_index == 1
    assert servicer.scored == ["bimanual_eef"] * 3 and servicer.info_calls == 1
    critic.score(IMAGES, CANDIDATES, "fold", embodiment="other")  # a named one goes as it is
    critic.score(IMAGES, CANDIDATES, "fold", normalized=True)  # normalized actions need none
    assert servicer.scored[3:] == ["other", ""] and servicer.info_calls == 1


def test_score_without_an_embodiment_names_the_choices_when_there_are_several(recorder) -> None:
    servicer, critic = recorder(["aloha_eef", "galaxea_r1"])
    with pytest.raises(ValueError, match=r"embodiment: the critic has several, \['aloha_eef', 'galaxea_r1'\]"):
        critic.score(IMAGES, CANDIDATES, "fold")
    assert servicer.scored == []  # refused before anything was scored
    critic.score(IMAGES, CANDIDATES, "fold", embodiment="galaxea_r1")
    critic.score(IMAGES, CANDIDATES, "fold", normalized=True)
    assert servicer.scored == ["galaxea_r1", ""]
