"""A real HTTP server on 127.0.0.1 that speaks the OpenAI chat-completions and the Anthropic messages
protocols, for driving the planner's SDK clients in tests (no traffic leaves the machine).

By default it answers with the ``ledger`` rule planner's reply to the prompt it received (the first
user message). A script of per-request behaviours overrides that, in order:
``Behaviour(reply="text")`` a scripted (e.g. invalid) reply, ``Behaviour(status=429)`` an error
status (sent with ``retry-after: Behaviour.retry_after``), ``Behaviour(delay=0.5)`` a delay before
answering, ``Behaviour(trickle=2.0)`` the headers at once and then the body one padding byte every
``TRICKLE_BYTE_S`` for 2 s (each read is quick, only the whole answer is slow), ``Behaviour(hold=k)`` no
answer until k requests are in flight together (bounded wait). It records every request (path, headers,
body, arrival time) and the largest number of requests it had in flight at once.

Like the real services it checks each protocol's auth headers (OpenAI ``Authorization: Bearer KEY``;
Anthropic ``x-api-key: KEY`` or, as its 2.x SDKs send it, ``Authorization: Bearer KEY``, and an
``anthropic-version``: 401 otherwise) and the request body's
required fields and message layout (400 otherwise), before any scripted behaviour: a client that sends
them wrong fails.
"""
from __future__ import annotations

import collections
import dataclasses
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Deque, List, Optional

from ledger_jax.planner import rules
from ledger_jax.planner.prompt import PromptError


@dataclasses.dataclass
class Behaviour:
    reply: Optional[str] = None   # None: the ledger planner's reply to the received prompt
    status: int = 200
    delay: float = 0.0
    hold: int = 0       # no answer (up to HOLD_S) before this many requests were in flight at once
    retry_after: str = "0"   # the retry-after header sent with an error status
    trickle: float = 0.0     # seconds over which the body's padding bytes arrive, one every TRICKLE_BYTE_S


def _text(content) -> str:
    if isinstance(content, str):
        return content
    return "".join(p.get("text", "") for p in content if isinstance(p, dict) and p.get("type") == "text")


def first_user_text(body: dict) -> str:
    for m in body.get("messages", []):
        if m.get("role") == "user":
            return _text(m.get("content", ""))
    return ""


HOLD_S = 5.0
TRICKLE_BYTE_S = 0.1
API_KEY = "test-key"
_OPENAI_ROLES = ("system", "user", "assistant")


def _content_error(content, anthropic: bool) -> Optional[str]:
    if isinstance(content, str):
        return None
    if not isinstance(content, list) or not content:
        return "content must be a string or a non-empty list of parts"
    for part in content:
        kind = part.get("type") if isinstance(part, dict) else None
        if kind == "text" and isinstance(part.get("text"), str):
            continue
        if not anthropic and kind == "image_url" and isinstance((part.get("image_url") or {}).get("url"), str):
            continue
        src = part.get("source") if anthropic and kind == "image" else None
        if isinstance(src, dict) and src.get("type") == "base64" and src.get("media_type") and src.get("data"):
            continue
        return f"bad content part {part!r:.80}"
    return None


def body_error(body, anthropic: bool) -> Optional[str]:
    """Why the body is not a valid chat-completions / messages request (None when it is)."""
    if not isinstance(body, dict):
        return "the body must be a JSON object"
    if not isinstance(body.get("model"), str) or not body["model"]:
        return "model: required string"
    msgs = body.get("messages")
    if not isinstance(msgs, list) or not msgs:
        return "messages: required non-empty list"
    if anthropic:
        if not isinstance(body.get("max_tokens"), int) or body["max_tokens"] < 1:
            return "max_tokens: required positive integer"
        if "system" in body and not isinstance(body["system"], (str, list)):
            return "system: must be a string or a list of blocks"
        roles = ("user", "assistant")
        if msgs[0].get("role") != "user":
            return "messages: the first message must have the user role"
    else:
        roles = _OPENAI_ROLES
        for f in ("max_tokens", "max_completion_tokens"):
            if f in body and not isinstance(body[f], int):
                return f"{f}: must be an integer"
    for i, m in enumerate(msgs):
        if not isinstance(m, dict) or m.get("role") not in roles:
            return f"messages.{i}.role: must be one of {roles}"
        err = _content_error(m.get("content"), anthropic)
        if err:
            return f"messages.{i}.{err}"
    return None


def auth_error(headers, anthropic: bool, key: str) -> Optional[str]:
    if anthropic:   # x-api-key; the SDK's 2.x releases send the same key as a bearer token
        if headers.get("x-api-key") != key and headers.get("authorization") != f"Bearer {key}":
            return "x-api-key (or authorization: Bearer <key>): missing or wrong"
        if not headers.get("anthropic-version"):
            return "anthropic-version: required header"
    elif headers.get("authorization") != f"Bearer {key}":
        return "authorization: expected 'Bearer <key>'"
    return None


class FakeLLMServer:
    def __init__(self, default: Optional[Behaviour] = None, api_key: str = API_KEY):
        self.api_key = api_key
        self.default = default or Behaviour()
        self.script: Deque[Behaviour] = collections.deque()
        self.requests: List[dict] = []
        self.in_flight = 0
        self.max_in_flight = 0
        self._lock = threading.Condition()
        self._httpd: Optional[ThreadingHTTPServer] = None
        self._thread: Optional[threading.Thread] = None

    # -- lifecycle
    def start(self) -> "FakeLLMServer":
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # quiet
                pass

            def do_POST(self):
                server._handle(self)

        self._httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._httpd.daemon_threads = True
        self._httpd.handle_error = lambda request, client_address: None  # clients that timed out hang up
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None

    @property
    def port(self) -> int:
        return self._httpd.server_address[1]

    @property
    def openai_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    @property
    def anthropic_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def reset(self, *script: Behaviour, default: Optional[Behaviour] = None) -> None:
        """New script; first lets requests of an earlier test that are still sleeping finish (bounded wait)."""
        deadline = time.monotonic() + 5.0
        while self.in_flight and time.monotonic() < deadline:
            time.sleep(0.02)
        with self._lock:
            self.script = collections.deque(script)
            self.default = default or Behaviour()
            self.requests = []
            self.max_in_flight = 0

    # -- one request
    def _handle(self, h: BaseHTTPRequestHandler) -> None:
        t = time.monotonic()
        n = int(h.headers.get("content-length") or 0)
        anthropic = h.path.rstrip("/").endswith("/messages")
        try:
            body = json.loads(h.rfile.read(n))
        except ValueError:
            body = None
        headers = {k.lower(): v for k, v in h.headers.items()}
        with self._lock:
            self.requests.append({"path": h.path, "headers": headers, "body": body, "t": t})
        if h.path.rstrip("/") not in ("/v1/messages", "/v1/chat/completions"):
            self._send(h, 404, {"error": {"message": f"no route {h.path}", "type": "not_found"}})
            return
        err = auth_error(headers, anthropic, self.api_key)
        if err:
            self._send(h, 401, self._error(anthropic, "authentication_error", err))
            return
        err = body_error(body, anthropic)
        if err:
            self._send(h, 400, self._error(anthropic, "invalid_request_error", err))
            return
        with self._lock:
            b = self.script.popleft() if self.script else self.default
            self.in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)
            self._lock.notify_all()
            if b.hold:
                self._lock.wait_for(lambda: self.max_in_flight >= b.hold, timeout=HOLD_S)
        answered = False

        def done():  # leave the in-flight count before the client can see the answer
            nonlocal answered
            if not answered:
                answered = True
                with self._lock:
                    self.in_flight -= 1
        try:
            if b.delay:
                time.sleep(b.delay)
            if b.status != 200:
                err = self._error(anthropic, "rate_limit_error" if b.status == 429 else "api_error",
                                  f"scripted {b.status}")
                done()
                self._send(h, b.status, err, {"retry-after": b.retry_after})
                return
            text = b.reply
            if text is None:
                try:
                    text = rules.reply(first_user_text(body))
                except PromptError as e:
                    text = f"cannot read the prompt: {e}"
            tin, tout = len(json.dumps(body)) // 4, len(text) // 4
            if anthropic:
                resp = {"id": f"msg_{len(self.requests)}", "type": "message", "role": "assistant",
                        "model": body.get("model", ""), "content": [{"type": "text", "text": text}],
                        "stop_reason": "end_turn", "stop_sequence": None,
                        "usage": {"input_tokens": tin, "output_tokens": tout}}
            else:
                resp = {"id": f"chatcmpl-{len(self.requests)}", "object": "chat.completion", "created": int(time.time()),
                        "model": body.get("model", ""),
                        "choices": [{"index": 0, "message": {"role": "assistant", "content": text},
                                     "finish_reason": "stop"}],
                        "usage": {"prompt_tokens": tin, "completion_tokens": tout, "total_tokens": tin + tout}}
            done()
            self._send(h, 200, resp, pad=int(round(b.trickle / TRICKLE_BYTE_S)))
        except (BrokenPipeError, ConnectionResetError):
            pass
        finally:
            done()

    @staticmethod
    def _error(anthropic: bool, kind: str, message: str) -> dict:
        if anthropic:
            return {"type": "error", "error": {"type": kind, "message": message}}
        return {"error": {"message": message, "type": kind, "code": None}}

    @staticmethod
    def _send(h: BaseHTTPRequestHandler, status: int, obj: dict, headers: Optional[dict] = None, pad: int = 0) -> None:
        """``pad`` leading spaces (valid JSON whitespace) go out one every TRICKLE_BYTE_S before the object."""
        data = json.dumps(obj).encode()
        h.send_response(status)
        h.send_header("content-type", "application/json")
        h.send_header("content-length", str(pad + len(data)))
        for k, v in (headers or {}).items():
            h.send_header(k, v)
        h.end_headers()
        h.wfile.flush()
        for _ in range(pad):
            h.wfile.write(b" ")
            h.wfile.flush()
            time.sleep(TRICKLE_BYTE_S)
        h.wfile.write(data)
