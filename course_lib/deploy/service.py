"""What a policy server answers, whatever carries the requests: :class:`PolicyService`.

Why a module of its own: the course's sockets (:class:`~course_lib.deploy.server.PolicyServer`) and gRPC
(:class:`~course_lib.deploy.grpc_transport.GrpcPolicyServer`) both build on it, so it must sit below both;
when it lived in the socket server's module, the gRPC server imported that module and the socket server's
command line imported gRPC's, a circle. Here are the three requests and every check made on them:

=============  ===============================================================================================
``health``     ``status`` ok, ``protocol`` version, ``policy`` name, ``chunk_size``, ``uptime_s``, ``waiting``
``features``   the observation the policy needs: name -> dtype and shape
``infer``      ``instruction`` plus the observation's arrays -> ``chunk`` (chunk_size, 6), ``compute_ms``
=============  ===============================================================================================

Anything wrong (an unknown request, a wrong token, a camera at the wrong size, NaN in the joint state, a
policy that raises or returns NaN) is answered with an ``error`` message that says what and how to fix it;
the service keeps serving. The model takes one request at a time in a
:class:`~course_lib.deploy.admission.ModelLine` ("busy" when it is full), a request whose client stopped
waiting is dropped before the model sees it, and the log gets one line per kind of problem at most every
``LOG_INTERVAL_S`` (a traceback only for a policy that raised).
"""

from __future__ import annotations

import hmac
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from course_lib.deploy.admission import Busy, LogLimiter, ModelLine
from course_lib.deploy.listening import check_token
from course_lib.deploy.policies import ChunkPolicy, N_JOINTS, observation_problem, observation_value_problem
from course_lib.deploy.protocol import BUSY, PROTOCOL_VERSION, Message, ProtocolError, decode, encode

MAX_ERROR_CHARS = 2000  # an error reply stays far below the protocol's header limit
LOGGER_NAME = "course_lib.deploy.server"
"""The policy server's log, whatever its transport: the name it had before this module was split off."""

Reply = tuple[str, dict[str, Any], dict[str, np.ndarray]]

logger = logging.getLogger(LOGGER_NAME)


class BadRequest(ValueError):
    """The client asked for something wrong (its fault, not the policy's): answered; ``kind`` groups it in the log."""

    def __init__(self, message: str, kind: str):
        super().__init__(message)
        self.kind = kind


class PolicyFailure(RuntimeError):
    """The policy answered, but with actions no robot may receive (NaN, a wrong shape)."""


class _Abandoned(Exception):
    """The client stopped waiting before the model's turn came: nobody would read the answer."""


@dataclass
class Call:
    """One request as its transport received it: when, and how to tell whether its client still waits."""

    received: float
    """``time.monotonic()`` when the request had arrived."""
    client_gone: Callable[[], bool]


def _never() -> bool:
    return False


class PolicyService:
    """What a policy server answers, whatever carries the requests: :class:`~course_lib.deploy.server.PolicyServer`
    (its own sockets) and :class:`~course_lib.deploy.grpc_transport.GrpcPolicyServer` (gRPC) check and refuse the
    very same things.
    """

    def __init__(self, policy: ChunkPolicy, token: str | None = None):
        self.policy, self.token = policy, check_token(token)
        self.started = time.monotonic()
        self._handlers = {"health": self._health, "features": self._features, "infer": self._infer}
        self._model = ModelLine()
        self._log_limiter = LogLimiter()

    @property
    def policy_name(self) -> str:
        """``act``, ``smolvla``, ``vla``, ``dummy``…: a served policy need not have a ``name``, any object will do."""
        return getattr(self.policy, "name", type(self.policy).__name__)

    def answer_encoded(self, data: bytes, client_gone: Callable[[], bool] = _never) -> bytes:
        """The reply to one whole encoded request (a gRPC body); a broken one is refused, and the next read as usual."""
        try:
            request = decode(data, sender="client", receiver="server")
        except ProtocolError as error:
            self._note("bad message", f"refused a broken message: {error}")
            return error_reply(f"bad message: {error}")
        return self.answer(request, client_gone) or error_reply("the client stopped waiting for this answer")

    def answer(self, request: Message, client_gone: Callable[[], bool] = _never) -> bytes | None:
        """The encoded reply to one request; every failure becomes an ``error`` reply that names it.

        ``client_gone`` says whether the client has hung up: if it had before the model's turn came, the
        request is dropped and there is no reply (``None``).
        """
        try:
            return encode(*self._dispatch(request, Call(time.monotonic(), client_gone)))
        except BadRequest as error:
            self._note(error.kind, f"refused a {request.kind!r} request: {error}")
            return error_reply(str(error))
        except Busy as error:
            self._note(BUSY, f"told a client busy: {error}")
            return busy_reply(str(error))
        except _Abandoned:
            self._note("abandoned", "dropped a request: its client had stopped waiting before the model's turn came")
            return None
        except PolicyFailure as error:
            self._note(f"{request.kind} failure", f"a {request.kind!r} request failed: {error}")
            return error_reply(f"{request.kind} failed: {error}")
        except Exception as error:  # a bug in the policy (or here): reported, logged, and the server goes on
            self._note(f"{request.kind} {type(error).__name__}", f"a {request.kind!r} request failed", exc_info=True)
            return error_reply(f"{request.kind} failed: {type(error).__name__}: {error}")

    def _note(self, kind: str, message: str, exc_info: bool = False) -> None:
        """Log ``message`` unless a line of the same ``kind`` went out less than ``LOG_INTERVAL_S`` ago."""
        held_back = self._log_limiter.allow(kind)
        if held_back is not None:
            more = f" (and {held_back} more like it since the last such line)" if held_back else ""
            logger.log(logging.ERROR if exc_info else logging.WARNING, "%s%s", message, more, exc_info=exc_info)

    def authenticate(self, header: dict[str, Any]) -> None:
        """Refuse a request without the server's token (a no-op without one); given the header, before the payload."""
        if self.token is None:
            return
        given = header.get("token")
        if not isinstance(given, str):
            raise BadRequest("this server requires a token: pass the shared token (PolicyClient(token=...))", "token")
        if not hmac.compare_digest(given.encode(), self.token.encode()):  # same time for every wrong guess
            raise BadRequest("wrong token: use the token the server was started with", "token")

    def _dispatch(self, request: Message, call: Call) -> Reply:
        self.authenticate(request.fields)
        handler = self._handlers.get(request.kind)
        if handler is None:
            raise BadRequest(f"unknown request type {request.kind!r}; requests: {', '.join(self._handlers)}",
                             "unknown request")
        return handler(request, call)

    # ── Requests ────────────────────────────────────────────────────────────────────────────

    def _health(self, request: Message, _call: Call) -> Reply:
        return "health", {"status": "ok", "protocol": PROTOCOL_VERSION,
                          "policy": self.policy_name,
                          "chunk_size": self.policy.chunk_size,
                          "uptime_s": time.monotonic() - self.started,
                          "waiting": self._model.waiting}, {}

    def _features(self, request: Message, _call: Call) -> Reply:
        return "features", {"features": self.policy.features}, {}

    def _infer(self, request: Message, call: Call) -> Reply:
        instruction = request.fields.get("instruction")
        if not isinstance(instruction, str):
            raise BadRequest("an infer request needs an 'instruction' string, e.g. "
                             "'pick the red cube and place it in the bin'", "instruction")
        problem = observation_problem(request.arrays, self.policy.features)
        if problem:
            raise BadRequest(problem, "observation features")
        problem = observation_value_problem(request.arrays)
        if problem:
            raise BadRequest(problem, "observation values")
        timeout_s = _client_timeout_s(request.fields)
        with self._model.turn(self._model.longest_wait_s(call.received, timeout_s)):
            if call.client_gone() or (timeout_s is not None and time.monotonic() > call.received + timeout_s):
                raise _Abandoned
            start = time.perf_counter()
            chunk = self.policy.predict_chunk(request.arrays, instruction)
            compute_s = time.perf_counter() - start
            self._model.record(compute_s)
        return "infer", {"compute_ms": compute_s * 1000}, {"chunk": self._checked_chunk(chunk)}

    def _checked_chunk(self, chunk: np.ndarray) -> np.ndarray:
        """The policy's chunk as float32, or an error: a robot must never receive NaN as a joint target."""
        chunk = np.asarray(chunk, dtype=np.float32)
        expected = (self.policy.chunk_size, N_JOINTS)
        if chunk.shape != expected:
            raise PolicyFailure(f"the policy returned actions of shape {chunk.shape}, expected {expected}")
        non_finite = int(np.sum(~np.isfinite(chunk)))
        if non_finite:
            raise PolicyFailure(f"the policy produced {non_finite} non-finite actions (NaN or inf); "
                                "none were sent to the robot")
        return chunk


def error_reply(message: str) -> bytes:
    """An encoded ``error`` reply, cut to ``MAX_ERROR_CHARS``."""
    return encode("error", {"message": message[:MAX_ERROR_CHARS]})


def busy_reply(message: str) -> bytes:
    """An encoded ``error`` reply with ``code`` busy: the client raises ``ServerBusy`` and may retry."""
    return encode("error", {"message": message[:MAX_ERROR_CHARS], "code": BUSY})


def _client_timeout_s(fields: dict[str, Any]) -> float | None:
    """The ``timeout_s`` the client sent (how long it waits for this answer), or ``None`` if it sent none."""
    timeout_s = fields.get("timeout_s")
    if timeout_s is None:
        return None
    if type(timeout_s) not in (int, float) or not math.isfinite(timeout_s) or timeout_s <= 0:
        raise BadRequest(f"'timeout_s' must be a positive number of seconds, got {timeout_s!r}", "timeout_s")
    return float(timeout_s)
