"""LLM planner backends: ``openai`` (chat completions: hosted, vLLM, SGLang, Ollama) and ``anthropic``
(Messages API), through the official SDKs (host code).

Per decision: system message + prompt (+ the annotated frame as a PNG) -> reply -> strict validation;
an invalid reply is sent back with the validation error up to ``max_reprompts`` times, then the
decision is ``invalid_plan``. Per call: at most ``max_concurrency`` requests in flight over the whole
batch, a ``timeout_s`` cap, retries with exponential backoff on 429 / 5xx / timeouts / connection
errors (the SDKs' own retries are off so every request is counted), and an on-disk cache keyed by
provider + model + the full conversation + image hash, so a sweep replays at zero cost.

The SDKs are the ``llm`` extra (``pip install 'ledger_jax[llm]'``); ``check()`` names it when the
planner's SDK is not installed. Keys come from the environment (``OPENAI_API_KEY`` / ``ANTHROPIC_API_KEY``, or ``api_key_env``);
``check()`` raises before a sweep starts when it is missing. Local servers without auth accept any
key, e.g. ``OPENAI_API_KEY=EMPTY``.
"""
from __future__ import annotations

import asyncio
import base64
import dataclasses
import difflib
import hashlib
import importlib
import json
import os
import tempfile
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ledger_jax.planner.base import Planner, accounted
from ledger_jax.planner.prompt import reprompt_message, system_message
from ledger_jax.planner.types import STATUS_ERROR, STATUS_INVALID, STATUS_OK, Decision, PlanResult
from ledger_jax.planner.validate import PlanError, validate


class PlannerConfigError(RuntimeError):
    """The backend cannot run as configured (missing key, bad option); raised by ``check``."""


class PlannerCallError(RuntimeError):
    """No reply after all retries, or a non-retryable API error."""


@dataclasses.dataclass
class LLMConfig:
    model: Optional[str] = None
    base_url: Optional[str] = None
    api_key: Optional[str] = None
    api_key_env: Optional[str] = None
    max_concurrency: int = 16
    timeout_s: float = 60.0
    max_retries: int = 4
    backoff_s: float = 1.0
    max_backoff_s: float = 30.0
    max_reprompts: int = 2
    max_tokens: int = 1024
    max_tokens_field: str = "max_tokens"  # openai: "max_completion_tokens" for models that require it
    temperature: Optional[float] = None  # None: the server's default (Anthropic's SDK 2.x has no such argument)
    cache_dir: Optional[str] = None
    images: bool = True

    def check(self) -> None:
        if int(self.max_concurrency) < 1:
            raise PlannerConfigError(f"max_concurrency={self.max_concurrency!r} must be >= 1")
        for f in ("max_retries", "max_reprompts"):
            if int(getattr(self, f)) < 0:
                raise PlannerConfigError(f"{f}={getattr(self, f)!r} must be >= 0")
        if self.max_tokens_field not in ("max_tokens", "max_completion_tokens"):
            raise PlannerConfigError(f"max_tokens_field={self.max_tokens_field!r} must be 'max_tokens' or "
                                     "'max_completion_tokens'")
        if not float(self.timeout_s) > 0:
            raise PlannerConfigError(f"timeout_s={self.timeout_s!r} must be positive")
        for f in ("backoff_s", "max_backoff_s"):
            if float(getattr(self, f)) < 0:
                raise PlannerConfigError(f"{f}={getattr(self, f)!r} must be >= 0")


def encode_png(image: np.ndarray) -> bytes:
    import cv2
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))  # RGB -> BGR for OpenCV
    if not ok:
        raise ValueError("could not encode the annotated frame as PNG")
    return buf.tobytes()


class DiskCache:
    """One JSON file per key under ``root`` (written atomically)."""

    def __init__(self, root: str):
        self.root = root
        os.makedirs(root, exist_ok=True)

    def _path(self, key: str) -> str:
        return os.path.join(self.root, key[:2], key + ".json")

    def get(self, key: str) -> Optional[dict]:
        try:
            with open(self._path(key)) as f:
                return json.load(f)
        except (OSError, json.JSONDecodeError):
            return None

    def put(self, key: str, value: dict) -> None:
        path = self._path(key)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(value, f)
        os.replace(tmp, path)


class LLMPlanner(Planner):
    takes_options = True
    provider = "llm"
    sdk = ""            # the official SDK's module (the ``llm`` extra)
    key_env = "API_KEY"
    default_model = ""
    model_env = ""

    ALIASES = {"concurrency": "max_concurrency"}

    def __init__(self, **cfg: Any):
        for a, f in self.ALIASES.items():
            if a in cfg:
                if f in cfg:
                    raise TypeError(f"planner {self.name!r}: give {f!r} or its alias {a!r}, not both")
                cfg[f] = cfg.pop(a)
        fields = {f.name for f in dataclasses.fields(LLMConfig)}
        bad = [k for k in cfg if k not in fields]
        if bad:
            close = difflib.get_close_matches(bad[0], fields, n=1, cutoff=0.0)
            raise TypeError(f"planner {self.name!r}: unknown option {bad[0]!r}; closest: {close[0]!r} "
                            f"(valid: {', '.join(sorted(fields))})")
        self.cfg = LLMConfig(**cfg)
        self.cfg.check()
        self.model = self.cfg.model or os.environ.get(self.model_env) or self.default_model
        self.cache = DiskCache(self.cfg.cache_dir) if self.cfg.cache_dir else None
        self._sem: Optional[asyncio.Semaphore] = None
        self._sem_loop = None

    @property
    def wants_image(self) -> bool:
        """Multimodal: the annotated front frame goes with every decision (``images`` option)."""
        return self.cfg.images

    def _semaphore(self) -> asyncio.Semaphore:
        """One limit per planner and event loop, shared by overlapping ``decide_batch`` calls."""
        loop = asyncio.get_running_loop()
        if self._sem is None or self._sem_loop is not loop:
            self._sem, self._sem_loop = asyncio.Semaphore(int(self.cfg.max_concurrency)), loop
        return self._sem

    # -- configuration
    def api_key(self) -> Optional[str]:
        return self.cfg.api_key or os.environ.get(self.cfg.api_key_env or self.key_env)

    def check(self) -> None:
        self.cfg.check()
        try:
            importlib.import_module(self.sdk)
        except ImportError as e:
            raise PlannerConfigError(f"planner {self.name!r} needs the {self.sdk!r} SDK, which is not installed: "
                                     "pip install 'ledger_jax[llm]'") from e
        if not self.api_key():
            env = self.cfg.api_key_env or self.key_env
            raise PlannerConfigError(f"planner {self.name!r} needs an API key: set the environment variable {env} "
                                     "(any value, e.g. EMPTY, for a local server without auth) or pass api_key")
        if not self.model:
            raise PlannerConfigError(f"planner {self.name!r} needs a model: pass model=... or set {self.model_env}")

    # -- provider hooks
    def _client(self):
        raise NotImplementedError

    async def _request(self, client, system: str, messages: List[dict], png: Optional[bytes]) -> Tuple[str, int, int]:
        raise NotImplementedError

    def _retryable(self, e: BaseException) -> bool:
        raise NotImplementedError

    # -- the decision loop
    async def decide_batch(self, decisions: Sequence[Decision]) -> List[PlanResult]:
        self.check()
        sem = self._semaphore()
        async with self._client() as client:
            return list(await asyncio.gather(*(self._decide(client, sem, d) for d in decisions)))

    async def _decide(self, client, sem: asyncio.Semaphore, d: Decision) -> PlanResult:
        png = encode_png(d.image) if (d.image is not None and self.cfg.images) else None
        system = system_message()
        messages: List[dict] = [{"role": "user", "content": d.prompt}]
        r = PlanResult(d.episode_id, STATUS_INVALID, [], [], [])
        for _ in range(int(self.cfg.max_reprompts) + 1):
            try:
                text = await self._complete(client, sem, system, messages, png, r)
            except PlannerCallError as e:
                r.status = STATUS_ERROR
                r.errors.append(f"{self.name}: {e}")
                return accounted(d, r)
            r.replies.append(text)
            try:
                r.steps = validate(text, d.tracked_ids, d.gripper)
            except PlanError as e:
                r.errors.append(str(e))
                messages += [{"role": "assistant", "content": text}, {"role": "user", "content": reprompt_message(str(e))}]
                continue
            r.status = STATUS_OK
            return accounted(d, r)
        return accounted(d, r)

    def cache_key(self, system: str, messages: List[dict], png: Optional[bytes]) -> str:
        blob = json.dumps({"provider": self.provider, "model": self.model, "system": system, "messages": messages,
                           "image": hashlib.sha256(png).hexdigest() if png else None,
                           "max_tokens": self.cfg.max_tokens, "temperature": self.cfg.temperature}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()

    async def _complete(self, client, sem, system, messages, png, r: PlanResult) -> str:
        key = self.cache_key(system, messages, png) if self.cache else None
        if key and (hit := self.cache.get(key)) is not None:
            r.cache_hits += 1
            r.tokens_in += hit.get("tokens_in", 0)
            r.tokens_out += hit.get("tokens_out", 0)
            return hit["text"]
        last: Optional[BaseException] = None
        for attempt in range(int(self.cfg.max_retries) + 1):
            wait = None
            async with sem:
                t0 = time.perf_counter()
                r.calls += 1
                try:
                    text, tin, tout = await asyncio.wait_for(self._request(client, system, messages, png),
                                                             self.cfg.timeout_s)
                except Exception as e:  # classified: timeouts and retryable API errors are retried
                    last = e
                    if not (isinstance(e, asyncio.TimeoutError) or self._retryable(e)):
                        raise PlannerCallError(f"{type(e).__name__}: {e}") from e
                    wait = _retry_after(e)
                else:
                    r.tokens_in += tin
                    r.tokens_out += tout
                    if key:
                        self.cache.put(key, {"text": text, "tokens_in": tin, "tokens_out": tout})
                    return text
                finally:
                    r.latency_s += time.perf_counter() - t0
            if attempt < self.cfg.max_retries:
                backoff = min(self.cfg.backoff_s * 2 ** attempt, self.cfg.max_backoff_s)
                await asyncio.sleep(max(backoff, min(wait or 0.0, self.cfg.max_backoff_s)))
        raise PlannerCallError(f"no reply after {int(self.cfg.max_retries) + 1} attempt(s); last: "
                               f"{type(last).__name__}: {last}")


def _retry_after(e: BaseException) -> Optional[float]:
    resp = getattr(e, "response", None)
    try:
        return float(resp.headers.get("retry-after")) if resp is not None and resp.headers.get("retry-after") else None
    except (TypeError, ValueError):
        return None


def _status_retryable(sdk, e: BaseException) -> bool:
    if isinstance(e, (sdk.RateLimitError, sdk.InternalServerError, sdk.APIConnectionError)):
        return True
    return isinstance(e, sdk.APIStatusError) and (e.status_code in (408, 409, 429) or e.status_code >= 500)


class OpenAIPlanner(LLMPlanner):
    """``openai``: any OpenAI-compatible chat-completions server; set ``base_url`` for vLLM/SGLang/Ollama."""
    name = label = "openai"
    provider = "openai"
    sdk = "openai"
    key_env = "OPENAI_API_KEY"
    model_env = "LEDGER_OPENAI_MODEL"
    default_model = "gpt-4o"

    def _client(self):
        import openai
        return openai.AsyncOpenAI(api_key=self.api_key(), base_url=self.cfg.base_url, timeout=self.cfg.timeout_s,
                                  max_retries=0)

    def _retryable(self, e):
        import openai
        return _status_retryable(openai, e)

    async def _request(self, client, system, messages, png):
        msgs: List[Dict[str, Any]] = [{"role": "system", "content": system}]
        for i, m in enumerate(messages):
            if i == 0 and png is not None:
                url = "data:image/png;base64," + base64.b64encode(png).decode()
                msgs.append({"role": "user", "content": [{"type": "text", "text": m["content"]},
                                                         {"type": "image_url", "image_url": {"url": url}}]})
            else:
                msgs.append(dict(m))
        extra = {} if self.cfg.temperature is None else {"temperature": self.cfg.temperature}
        extra[self.cfg.max_tokens_field] = self.cfg.max_tokens
        resp = await client.chat.completions.create(model=self.model, messages=msgs, **extra)
        text = resp.choices[0].message.content or ""
        u = resp.usage
        return text, int(getattr(u, "prompt_tokens", 0) or 0), int(getattr(u, "completion_tokens", 0) or 0)


class AnthropicPlanner(LLMPlanner):
    """``anthropic``: the Messages API (``base_url`` for a proxy or a compatible server)."""
    name = label = "anthropic"
    provider = "anthropic"
    sdk = "anthropic"
    key_env = "ANTHROPIC_API_KEY"
    model_env = "LEDGER_ANTHROPIC_MODEL"
    default_model = "claude-sonnet-4-5"

    def _client(self):
        import anthropic
        return anthropic.AsyncAnthropic(api_key=self.api_key(), base_url=self.cfg.base_url, timeout=self.cfg.timeout_s,
                                        max_retries=0)

    def _retryable(self, e):
        import anthropic
        return _status_retryable(anthropic, e)

    async def _request(self, client, system, messages, png):
        msgs: List[Dict[str, Any]] = []
        for i, m in enumerate(messages):
            if i == 0 and png is not None:
                img = {"type": "image", "source": {"type": "base64", "media_type": "image/png",
                                                   "data": base64.b64encode(png).decode()}}
                msgs.append({"role": "user", "content": [img, {"type": "text", "text": m["content"]}]})
            else:
                msgs.append(dict(m))
        extra = {} if self.cfg.temperature is None else {"extra_body": {"temperature": self.cfg.temperature}}
        resp = await client.messages.create(model=self.model, system=system, messages=msgs,
                                            max_tokens=self.cfg.max_tokens, **extra)
        text = "".join(b.text for b in resp.content if getattr(b, "type", "") == "text")
        u = resp.usage
        return text, int(getattr(u, "input_tokens", 0) or 0), int(getattr(u, "output_tokens", 0) or 0)
