"""A real HTTP server on 127.0.0.1 that speaks the OpenAI chat-completions and the Anthropic messages
protocols, for driving the planner's SDK clients in tests (no traffic leaves the machine).

By default it answers with the ``ledger`` rule planner's reply to the prompt it received (the first
user message). A script of per-request behaviours overrides that, in order:
``Behaviour(reply="text")`` a scripted (e.g. invalid) reply, ``Behaviour(status=429)`` an error
status, ``Behaviour(delay=0.5)`` a delay before answering, ``Behaviour(hold=k)`` no answer until k requests
are in flight together (bounded wait). It records every request body and the
largest number of requests it had in flight at once.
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


class FakeLLMServer:
    def __init__(self, default: Optional[Behaviour] = None):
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
        n = int(h.headers.get("content-length") or 0)
        body = json.loads(h.rfile.read(n) or b"{}")
        with self._lock:
            self.requests.append({"path": h.path, "body": body})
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
            anthropic = h.path.rstrip("/").endswith("/messages")
            if b.status != 200:
                err = ({"type": "error", "error": {"type": "rate_limit_error" if b.status == 429 else "api_error",
                                                   "message": f"scripted {b.status}"}} if anthropic else
                       {"error": {"message": f"scripted {b.status}", "type": "scripted", "code": b.status}})
                done()
                self._send(h, b.status, err, {"retry-after": "0"})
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
            self._send(h, 200, resp)
        except (BrokenPipeError, ConnectionResetError):
            pass
        finally:
            done()

    @staticmethod
    def _send(h: BaseHTTPRequestHandler, status: int, obj: dict, headers: Optional[dict] = None) -> None:
        data = json.dumps(obj).encode()
        h.send_response(status)
        h.send_header("content-type", "application/json")
        h.send_header("content-length", str(len(data)))
        for k, v in (headers or {}).items():
            h.send_header(k, v)
        h.end_headers()
        h.wfile.write(data)
