"""`seeq-steer-proxy`: an openpi policy server that steers another one with the SeeQ critic.

    seeq-steer-proxy --policy ws://HOST:PORT --critic HOST:PORT --action-space SPACE --port P \
        [--num-candidates 8] [--decode-every 4]

Robots connect with openpi-client's `WebsocketClientPolicy(host, P)` as if to the policy server itself. For
each robot connection the proxy opens its own connection to the policy server, sends the robot the policy's
metadata (plus a "seeq" entry), and answers each observation with the best of N chunks, adding `q_values`
and `predicted_subtask`. Errors are reported as openpi does: the traceback in a text frame, then close 1011.
The policy's action space must be stated (--action-space) and be the critic's, or convertible to it; else the
proxy exits 2 before serving.
`GET /healthz` answers 200 "OK".
"""

from __future__ import annotations

import argparse
import http
import logging
import os
import signal
import sys
import threading
import time
import traceback
from typing import Any

from . import __version__
from .client import CriticClient, ModelInfo, RetryPolicy
from .errors import CriticError, DeadlineExceededError, UnavailableError
from .openpi import WebsocketPolicy, packb, unpackb
from .steering import ACTION_SPACES, DEFAULT_CAMERA_ALIASES, SteeredPolicy, stated_action_space

log = logging.getLogger("seeq_client.proxy")

INTERNAL_ERROR = 1011
ERROR_REASON = "Internal server error. Traceback included in previous frame."


class SteerProxy:
    """The proxy's server side; `steer` holds SteeredPolicy's keyword arguments for each connection."""

    def __init__(
        self,
        policy_uri: str,
        critic: CriticClient,
        model_info: ModelInfo,
        *,
        host: str = "0.0.0.0",
        port: int = 8000,
        policy_api_key: str | None = None,
        policy_open_timeout: float = 10.0,
        **steer: Any,
    ):
        self.policy_uri = policy_uri
        self.critic = critic
        self.info = model_info
        self.host, self.port = host, port
        self.policy_api_key = policy_api_key
        self.policy_open_timeout = policy_open_timeout
        self.steer = steer
        self._server: Any = None

    def _health(self, connection: Any, request: Any) -> Any:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    def _handle(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        peer = ws.remote_address
        # The robot's credentials for the policy server pass through.
        auth = ws.request.headers.get("Authorization") if ws.request is not None else None
        try:
            upstream = WebsocketPolicy(
                self.policy_uri,
                api_key=self.policy_api_key,
                headers={"Authorization": auth} if auth and not self.policy_api_key else None,
                open_timeout=self.policy_open_timeout,
            )
        except Exception as exc:
            log.error("robot %s: cannot reach the policy server %s: %s", peer, self.policy_uri, exc)
            ws.close(INTERNAL_ERROR, f"policy server unreachable: {exc}"[:120])
            return
        log.info("robot %s connected; policy server %s", peer, self.policy_uri)
        try:
            steered = SteeredPolicy(upstream, self.critic, model_info=self.info, **self.steer)
            metadata = dict(upstream.metadata)
            metadata["seeq"] = {
                "proxy_version": __version__,
                "critic": self.critic.target,
                "model_version": self.info.model_version,
                "demo": self.info.demo,
                "embodiment": steered.embodiment,
                "action_space": steered.action_space,
                "num_candidates": steered.num_candidates,
                "decode_every": steered.decode_every,
            }
            ws.send(packb(metadata))
            prev_total_ms = None
            while True:
                try:
                    frame = ws.recv()
                except ConnectionClosed:
                    break
                start = time.monotonic()
                try:
                    if isinstance(frame, str):
                        raise ValueError("expected a binary msgpack frame, got text")
                    obs = unpackb(frame)
                    if not isinstance(obs, dict):
                        raise ValueError(f"expected an observation dict, got {type(obs).__name__}")
                    reply = steered.infer(obs)
                    if "server_timing" in reply:
                        reply["policy_server_timing"] = reply.pop("server_timing")
                    timing = {"infer_ms": (time.monotonic() - start) * 1000}
                    if prev_total_ms is not None:
                        timing["prev_total_ms"] = prev_total_ms
                    reply["server_timing"] = timing
                    ws.send(packb(reply))
                    prev_total_ms = (time.monotonic() - start) * 1000
                except ConnectionClosed:
                    break
                except Exception:
                    text = traceback.format_exc()
                    log.error("robot %s: inference failed:\n%s", peer, text)
                    try:
                        ws.send(text)
                        ws.close(INTERNAL_ERROR, ERROR_REASON)
                    except ConnectionClosed:
                        pass
                    break
        finally:
            upstream.close()
            log.info("robot %s disconnected", peer)

    def serve_forever(self, ready: threading.Event | None = None) -> None:
        import websockets.sync.server

        with websockets.sync.server.serve(
            self._handle,
            self.host,
            self.port,
            compression=None,
            max_size=None,
            process_request=self._health,
        ) as server:
            self._server = server
            self.port = server.socket.getsockname()[1]
            log.info("seeq-steer-proxy listening on ws://%s:%d", self.host, self.port)
            if ready is not None:
                ready.set()
            server.serve_forever()

    def shutdown(self) -> None:
        if self._server is not None:
            self._server.shutdown()


def _camera_map(pairs: list[str]) -> dict[str, str]:
    mapping = dict(DEFAULT_CAMERA_ALIASES)
    for pair in pairs:
        name, sep, camera = pair.partition("=")
        if not sep or not name or not camera:
            raise SystemExit(f"--camera expects NAME=CRITIC_CAMERA, got {pair!r}")
        mapping[name] = camera
    return mapping


def _wait_for_critic(critic: CriticClient, wait_s: float) -> ModelInfo:
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return critic.model_info(timeout=max(1.0, min(10.0, deadline - time.monotonic())))
        except (UnavailableError, DeadlineExceededError) as exc:
            if time.monotonic() >= deadline:
                raise
            log.info("waiting for the critic at %s: %s", critic.target, exc)
            time.sleep(0.5)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="seeq-steer-proxy",
        description="An openpi policy server that steers another one (--policy) with the SeeQ critic (--critic).",
    )
    p.add_argument("--policy", required=True, help="the openpi policy server, ws://HOST:PORT")
    p.add_argument(
        "--critic",
        required=True,
        help="the critic's gRPC address, HOST:PORT (https://HOST:PORT: TLS); several replicas, balanced round-robin: "
        "IP:PORT,IP:PORT,... or dns:///NAME:PORT (every address NAME resolves to)",
    )
    p.add_argument(
        "--action-space",
        choices=list(ACTION_SPACES),
        default=None,
        help="REQUIRED: what the policy's actions are. eef_chunk_delta: chunk-wise EEF deltas (docs/method.md), the "
        "critic's own, scored as they are; eef_absolute: absolute 14-D EEF poses, scored as their chunk-wise deltas "
        "w.r.t. obs['state']; joint: joint positions (openpi's stock ALOHA policies), refused by a SeeQ critic, "
        "since joint angles have no EEF deltas without the robot's kinematics. The critic reports the space it "
        "scores; a policy whose space is neither it nor convertible to it is refused at start (exit 2)",
    )
    p.add_argument("--port", type=int, default=8000, help="port to serve robots on (default 8000)")
    p.add_argument("--host", default="0.0.0.0", help="address to serve robots on (default 0.0.0.0)")
    p.add_argument("--num-candidates", type=int, default=8, help="N, chunks scored per step (default 8)")
    p.add_argument("--decode-every", type=int, default=4, help="re-decode the subtask every k steps (default 4)")
    p.add_argument("--embodiment", default=None, help="the critic's embodiment (default: its only one)")
    p.add_argument(
        "--batch-key",
        default=None,
        help="sample the N chunks in one policy call, sending obs[KEY] = N (the policy returns N x H x D)",
    )
    p.add_argument(
        "--camera",
        action="append",
        default=[],
        metavar="NAME=CRITIC_CAMERA",
        help="map an observation camera to a critic camera (repeatable; ALOHA's cam_high etc. are mapped already)",
    )
    p.add_argument("--valid-steps", type=int, default=None, help="leading action steps that are real (default all)")
    p.add_argument("--normalized", action="store_true", help="the policy's actions are already normalized")
    p.add_argument(
        "--absolute-actions",
        action="store_true",
        help="the older spelling of --action-space eef_absolute",
    )
    p.add_argument("--image-format", choices=["raw", "jpeg", "png"], default="raw", help="how images go to the critic")
    p.add_argument("--default-prompt", default=None, help="task for observations without a 'prompt'")
    p.add_argument("--critic-token", default=os.environ.get("SEEQ_CRITIC_TOKEN"), help="bearer token (env SEEQ_CRITIC_TOKEN)")
    p.add_argument("--critic-tls", action="store_true", help="TLS to the critic with the system's roots")
    p.add_argument("--critic-ca", default=None, help="PEM file of roots to trust for the critic (turns TLS on)")
    p.add_argument("--critic-tls-name", default=None, help="name to check in the critic's certificate")
    p.add_argument("--critic-timeout", type=float, default=5.0, help="deadline of each critic call, s (default 5)")
    p.add_argument("--critic-retries", type=int, default=3, help="retries on UNAVAILABLE (default 3)")
    p.add_argument("--critic-wait", type=float, default=60.0, help="wait this long for the critic at start, s")
    p.add_argument("--policy-api-key", default=None, help="api key for the policy server (default: the robot's)")
    p.add_argument("--log-level", default="INFO")
    p.add_argument("--version", action="version", version=f"seeq-steer-proxy {__version__}")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        action_space = stated_action_space(args.action_space, args.absolute_actions)  # before waiting for the critic
    except ValueError as exc:
        print(f"seeq-steer-proxy: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("websockets").setLevel(logging.WARNING)
    root_certificates = open(args.critic_ca, "rb").read() if args.critic_ca else None
    critic = CriticClient(
        args.critic,
        tls=args.critic_tls,
        root_certificates=root_certificates,
        tls_server_name=args.critic_tls_name,
        token=args.critic_token,
        timeout=args.critic_timeout,
        retries=RetryPolicy(retries=args.critic_retries),
    )
    try:
        info = _wait_for_critic(critic, args.critic_wait)
    except CriticError as exc:
        print(f"seeq-steer-proxy: the critic at {args.critic} is not usable: {exc}", file=sys.stderr)
        return 2
    embodiment = args.embodiment
    if embodiment is None:
        if len(info.embodiments) > 1:
            print(f"seeq-steer-proxy: pass --embodiment, one of {list(info.embodiments)}", file=sys.stderr)
            return 2
        embodiment = info.embodiments[0] if info.embodiments else ""
    try:
        proxy = SteerProxy(
            args.policy,
            critic,
            info,
            host=args.host,
            port=args.port,
            policy_api_key=args.policy_api_key,
            embodiment=embodiment,
            num_candidates=args.num_candidates,
            decode_every=args.decode_every,
            batch_key=args.batch_key,
            camera_map=_camera_map(args.camera),
            valid_steps=args.valid_steps,
            normalized=args.normalized,
            action_space=action_space,
            image_format=args.image_format,
            default_prompt=args.default_prompt,
        )
        # Checks the steering options against the critic before any robot connects.
        SteeredPolicy(None, critic, model_info=info, **proxy.steer)
    except ValueError as exc:
        print(f"seeq-steer-proxy: {exc}", file=sys.stderr)
        return 2
    if info.demo:
        log.warning("the critic serves the DEMO model (random weights): its scores mean nothing")

    def stop(signum: int, _frame: Any) -> None:
        log.info("signal %d: shutting down", signum)
        threading.Thread(target=proxy.shutdown, daemon=True).start()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    log.info(
        "steering %s with the critic at %s (%s, N=%d, decode every %d, embodiment %r, %s actions)",
        args.policy,
        args.critic,
        info.model_version,
        args.num_candidates,
        args.decode_every,
        embodiment,
        action_space,
    )
    proxy.serve_forever()
    critic.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
