"""Python client of the SeeQ critic (seeq-serve), and best-of-N steering for openpi policies.

    from seeq_client import CriticClient
    with CriticClient("localhost:50051") as critic:
        result = critic.score({"base_0_rgb": image}, candidates, "fold the towel", embodiment="bimanual_eef")
        best_chunk = candidates[result.best_index]
"""

__version__ = "0.1.0"

from ._proto import critic_pb2 as pb  # noqa: E402  (the generated messages, for the raw layer)
from .client import (  # noqa: E402
    ActionSpace,
    CriticClient,
    DecodeResult,
    ModelInfo,
    RetryPolicy,
    ScoreResult,
    encode_image,
    make_candidates,
    make_observation,
)
from .errors import (  # noqa: E402
    AbortedError,
    AlreadyExistsError,
    CancelledError,
    CriticError,
    DataLossError,
    DeadlineExceededError,
    FailedPreconditionError,
    InternalError,
    InvalidArgumentError,
    NotFoundError,
    OutOfRangeError,
    PermissionDeniedError,
    ResourceExhaustedError,
    UnauthenticatedError,
    UnavailableError,
    UnimplementedError,
    UnknownError,
)
from .steering import ACTION_SPACES, SteeredPolicy, chunkwise_delta  # noqa: E402

__all__ = [
    "pb",
    "ActionSpace",
    "CriticClient",
    "DecodeResult",
    "ModelInfo",
    "RetryPolicy",
    "ScoreResult",
    "encode_image",
    "make_candidates",
    "make_observation",
    "AbortedError",
    "AlreadyExistsError",
    "CancelledError",
    "CriticError",
    "DataLossError",
    "DeadlineExceededError",
    "FailedPreconditionError",
    "InternalError",
    "InvalidArgumentError",
    "NotFoundError",
    "OutOfRangeError",
    "PermissionDeniedError",
    "ResourceExhaustedError",
    "UnauthenticatedError",
    "UnavailableError",
    "UnimplementedError",
    "UnknownError",
    "ACTION_SPACES",
    "SteeredPolicy",
    "chunkwise_delta",
]
