"""The openai and anthropic backends through their real SDK clients against a loopback server
(tests/llm_server.py): valid plans, re-prompts, invalid_plan, 429 retries, backoff and retry-after,
the SDK timeout and the outer deadline, auth headers and request bodies, the cache, concurrency and
accounting. All traffic goes to 127.0.0.1; every request loop is bounded."""
import asyncio
import json
import types
import urllib.error
import urllib.request

import numpy as np
import pytest

from llm_server import API_KEY, Behaviour, FakeLLMServer, first_user_text
from ledger_jax.planner import Accounting, Decision, llm, make_planner, system_message
from ledger_jax.planner.llm import PlannerConfigError
from test_planner_prompt import APPENDIX_PROMPT

IDS = ["A", "B", "C"]
GOOD = [("pick", "B", "pick up the container at <> that hides the green cube")]
BAD = 'my plan: {"steps": [{"action": "pick", "obj": "B", "subgoal": "grab the green thing"}]}'


@pytest.fixture(scope="module")
def server():
    s = FakeLLMServer().start()
    yield s
    s.stop()


@pytest.fixture(params=["openai", "anthropic"])
def backend(request, server, tmp_path):
    server.reset()

    def make(**cfg):
        url = server.openai_url if request.param == "openai" else server.anthropic_url
        opts = dict(base_url=url, api_key=API_KEY, model="fake-model", timeout_s=5.0, backoff_s=0.01, temperature=0.0,
                    max_retries=2, max_reprompts=2)
        opts.update(cfg)
        return make_planner(request.param, **opts)
    make.name = request.param
    return make


def plan_of(r):
    return [(s.action, s.obj, s.subgoal) for s in r.steps]


def decision(i=0, **kw):
    return Decision(i, APPENDIX_PROMPT, IDS, None, **kw)


def test_valid_plan_with_image_and_accounting(backend, server):
    acc = Accounting()
    img = np.zeros((8, 8, 3), np.uint8)
    img[2, 3] = (255, 0, 0)
    (r,) = backend().decide_batch_sync([decision(image=img, accounting=acc)])
    assert r.status == "ok" and plan_of(r) == GOOD and r.calls == 1
    assert r.tokens_in > 0 and r.tokens_out > 0 and r.latency_s > 0
    assert (acc.decisions, acc.calls, acc.tokens_in) == (1, 1, r.tokens_in)
    (req,) = server.requests
    body = req["body"]
    assert first_user_text(body) == APPENDIX_PROMPT and body["model"] == "fake-model"
    if backend.name == "openai":
        assert req["path"] == "/v1/chat/completions"
        assert body["messages"][0] == {"role": "system", "content": system_message()}
        url = body["messages"][1]["content"][1]["image_url"]["url"]
        assert url.startswith("data:image/png;base64,")
    else:
        assert req["path"] == "/v1/messages" and body["system"] == system_message()
        assert body["messages"][0]["content"][0]["source"]["media_type"] == "image/png"


def test_invalid_reply_is_reprompted_with_the_error(backend, server):
    server.reset(Behaviour(reply=BAD))
    (r,) = backend().decide_batch_sync([decision()])
    assert r.status == "ok" and plan_of(r) == GOOD and r.calls == 2
    assert len(r.errors) == 1 and "matches no template" in r.errors[0]
    msgs = server.requests[1]["body"]["messages"]
    assert msgs[-2]["role"] == "assistant" and msgs[-2]["content"] == BAD
    assert msgs[-1]["role"] == "user" and r.errors[0] in msgs[-1]["content"]


def test_persistent_invalid_reply_is_invalid_plan(backend, server):
    server.reset(default=Behaviour(reply=BAD))
    acc = Accounting()
    (r,) = backend(max_reprompts=2).decide_batch_sync([decision(accounting=acc)])
    assert r.status == "invalid_plan" and r.steps == [] and len(r.replies) == 3 and len(r.errors) == 3
    assert len(server.requests) == 3 and acc.invalid == 3


def test_429_is_retried_with_backoff(backend, server):
    server.reset(Behaviour(status=429), Behaviour(status=503))
    (r,) = backend(max_retries=2).decide_batch_sync([decision()])
    assert r.status == "ok" and plan_of(r) == GOOD and r.calls == 3 and len(server.requests) == 3


def test_retries_are_bounded(backend, server):
    server.reset(default=Behaviour(status=429))
    (r,) = backend(max_retries=1).decide_batch_sync([decision()])
    assert r.status == "planner_error" and "2 attempt" in r.errors[0] and len(server.requests) == 2


def test_non_retryable_error_fails_at_once(backend, server):
    server.reset(default=Behaviour(status=401))
    (r,) = backend(max_retries=3).decide_batch_sync([decision()])
    assert r.status == "planner_error" and len(server.requests) == 1


def test_timeout_is_retried(backend, server):
    # the first request outlives the client's timeout 3 times over; the retry is answered at once and
    # has a whole second (a loopback reply takes milliseconds, but a 0.2 s timeout failed in CI while
    # the other test worker loaded both cores)
    server.reset(Behaviour(delay=3.0))
    (r,) = backend(timeout_s=1.0, max_retries=1).decide_batch_sync([decision()])
    assert r.status == "ok" and plan_of(r) == GOOD and r.calls == 2 and len(server.requests) == 2


def test_cache_hit_makes_no_request(backend, server, tmp_path):
    planner = backend(cache_dir=str(tmp_path / "cache"))
    (a,) = planner.decide_batch_sync([decision()])
    assert len(server.requests) == 1 and a.calls == 1
    acc = Accounting()
    (b,) = backend(cache_dir=str(tmp_path / "cache")).decide_batch_sync([decision(accounting=acc)])
    assert len(server.requests) == 1, "the cached reply must be replayed without a request"
    assert plan_of(b) == plan_of(a) and b.calls == 0 and b.cache_hits == 1 and acc.cache_hits == 1
    img = np.ones((4, 4, 3), np.uint8)
    planner.decide_batch_sync([decision(image=img)])
    assert len(server.requests) == 2, "a different image is a different cache key"


@pytest.mark.parametrize("n,limit", [(8, 8), (6, 3)])
def test_concurrent_decisions_are_in_flight_together(backend, server, n, limit):
    # the server answers only once `limit` requests are in flight: N decisions take about
    # N / limit call latencies, and never more than `limit` requests overlap
    server.reset(default=Behaviour(hold=limit))
    rs = backend(max_concurrency=limit).decide_batch_sync([decision(i) for i in range(n)])
    assert [r.episode_id for r in rs] == list(range(n)) and all(r.status == "ok" for r in rs)
    assert len(server.requests) == n
    assert server.max_in_flight == min(n, limit)


def test_missing_key_is_a_clear_error_before_any_request(backend, server, monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.delenv("ANTHROPIC_API_KEY", raising=False)
    p = backend(api_key=None)
    with pytest.raises(PlannerConfigError, match="OPENAI_API_KEY|ANTHROPIC_API_KEY"):
        p.check()
    with pytest.raises(PlannerConfigError):
        p.decide_batch_sync([decision()])
    assert server.requests == []
    monkeypatch.setenv("MY_KEY", "k")
    backend(api_key=None, api_key_env="MY_KEY").check()


def test_bad_options_name_the_field(backend):
    with pytest.raises(TypeError, match="max_concurrency"):
        backend(max_concurency=2)
    with pytest.raises(PlannerConfigError, match="max_concurrency"):
        backend(max_concurrency=0)


def test_async_api_from_a_running_loop(backend, server):
    async def main():
        return await backend().decide_batch([decision(0), decision(1)])
    rs = asyncio.run(main())
    assert [plan_of(r) for r in rs] == [GOOD, GOOD]


def test_overlapping_batches_share_one_concurrency_limit(backend, server):
    server.reset(default=Behaviour(hold=2))
    planner = backend(max_concurrency=2)

    async def main():
        return await asyncio.gather(planner.decide_batch([decision(0), decision(1)]),
                                    planner.decide_batch([decision(2), decision(3)]))
    a, b = asyncio.run(main())
    assert all(r.status == "ok" for r in a + b) and len(server.requests) == 4
    assert server.max_in_flight == 2


def test_openai_max_completion_tokens_field(server):
    server.reset()
    p = make_planner("openai", base_url=server.openai_url, api_key=API_KEY, model="m", max_tokens=77,
                     max_tokens_field="max_completion_tokens")
    (r,) = p.decide_batch_sync([decision()])
    body = server.requests[0]["body"]
    assert r.ok and body["max_completion_tokens"] == 77 and "max_tokens" not in body


# -- backoff, retry-after and the two timeouts, measured on the server's clock ---------------------

@pytest.fixture
def llm_asyncio(monkeypatch):
    """The planner module's view of asyncio (only its own calls), with every sleep it asks for recorded."""
    proxy = types.SimpleNamespace(**{k: getattr(asyncio, k) for k in dir(asyncio) if not k.startswith("__")})
    proxy.slept = []
    real_sleep = asyncio.sleep

    async def sleep(s, *a, **kw):
        proxy.slept.append(s)
        return await real_sleep(s, *a, **kw)
    proxy.sleep = sleep
    monkeypatch.setattr(llm, "asyncio", proxy)
    return proxy


def gaps(server):
    ts = [q["t"] for q in server.requests]
    return [b - a for a, b in zip(ts, ts[1:])]


def test_backoff_doubles_from_backoff_s(backend, server, llm_asyncio):
    server.reset(*[Behaviour(status=503)] * 3)
    (r,) = backend(backoff_s=0.1, max_backoff_s=10.0, max_retries=3).decide_batch_sync([decision()])
    assert r.status == "ok" and r.calls == 4
    assert llm_asyncio.slept == pytest.approx([0.1, 0.2, 0.4])
    # the server saw the waits: each retry arrived no sooner than its backoff after the failure
    assert all(g >= w for g, w in zip(gaps(server), [0.1, 0.2, 0.4])), gaps(server)


def test_retry_after_is_honoured_when_longer_than_the_backoff(backend, server, llm_asyncio):
    server.reset(Behaviour(status=429, retry_after="0.6"))
    (r,) = backend(backoff_s=0.01, max_backoff_s=10.0).decide_batch_sync([decision()])
    assert r.status == "ok" and r.calls == 2
    assert llm_asyncio.slept == pytest.approx([0.6])
    assert gaps(server)[0] >= 0.6


def test_max_backoff_caps_backoff_and_retry_after(backend, server, llm_asyncio):
    server.reset(*[Behaviour(status=429, retry_after="30")] * 3)
    (r,) = backend(backoff_s=0.2, max_backoff_s=0.3, max_retries=3).decide_batch_sync([decision()])
    assert r.status == "ok" and r.calls == 4
    assert llm_asyncio.slept == pytest.approx([0.3, 0.3, 0.3])   # retry-after 30 s capped; 0.2, 0.4, 0.8 too
    g = gaps(server)
    assert all(x >= 0.3 for x in g) and all(x < 10.0 for x in g), g   # far from retry-after's 30 s
    server.reset(*[Behaviour(status=503)] * 3)
    (r,) = backend(backoff_s=0.2, max_backoff_s=0.3, max_retries=3).decide_batch_sync([decision()])
    assert r.status == "ok" and llm_asyncio.slept[3:] == pytest.approx([0.2, 0.3, 0.3])


def test_sdk_timeout_alone_cuts_a_slow_answer(backend, server, llm_asyncio):
    """The outer deadline is taken away: only the SDK client's own timeout can end the 3 s wait."""
    llm_asyncio.wait_for = lambda aw, timeout: aw
    server.reset(Behaviour(delay=3.0))
    (r,) = backend(timeout_s=1.0, max_retries=1).decide_batch_sync([decision()])
    assert r.status == "ok" and r.calls == 2 and len(server.requests) == 2
    assert gaps(server)[0] < 2.9     # the retry was sent before the slow answer came


def test_outer_deadline_cuts_an_answer_that_trickles(backend, server):
    """Headers at once, then a byte every 0.1 s for 3 s: no single read outlasts the SDK's 1 s timeout,
    so only the planner's outer ``wait_for`` can end the call; the retry is answered at once."""
    server.reset(Behaviour(trickle=3.0))
    (r,) = backend(timeout_s=1.0, max_retries=1).decide_batch_sync([decision()])
    assert r.status == "ok" and plan_of(r) == GOOD and r.calls == 2 and len(server.requests) == 2
    assert gaps(server)[0] < 2.9


# -- auth headers and request bodies: the server rejects what the real services reject -------------

def _post(server, path, body, headers):
    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    req = urllib.request.Request(f"http://127.0.0.1:{server.port}{path}", data=data, method="POST",
                                 headers={"content-type": "application/json", **headers})
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


OPENAI_OK = {"model": "m", "messages": [{"role": "system", "content": "s"}, {"role": "user", "content": "hi"}]}
ANTHROPIC_OK = {"model": "m", "max_tokens": 8, "system": "s", "messages": [{"role": "user", "content": "hi"}]}
OPENAI_AUTH = {"authorization": f"Bearer {API_KEY}"}
ANTHROPIC_AUTH = {"x-api-key": API_KEY, "anthropic-version": "2023-06-01"}


@pytest.mark.parametrize("path, body, headers, status", [
    ("/v1/chat/completions", OPENAI_OK, OPENAI_AUTH, 200),
    ("/v1/chat/completions", OPENAI_OK, {}, 401),
    ("/v1/chat/completions", OPENAI_OK, {"authorization": "Bearer wrong"}, 401),
    ("/v1/chat/completions", OPENAI_OK, {"x-api-key": API_KEY}, 401),            # the other protocol's header
    ("/v1/chat/completions", {**OPENAI_OK, "model": ""}, OPENAI_AUTH, 400),
    ("/v1/chat/completions", {"model": "m", "messages": [{"role": "robot", "content": "x"}]}, OPENAI_AUTH, 400),
    ("/v1/chat/completions", {"model": "m", "messages": [{"role": "user", "content": [{"type": "image"}]}]},
     OPENAI_AUTH, 400),
    ("/v1/chat/completions", b"{not json", OPENAI_AUTH, 400),
    ("/v1/messages", ANTHROPIC_OK, ANTHROPIC_AUTH, 200),
    ("/v1/messages", ANTHROPIC_OK, {"x-api-key": API_KEY}, 401),                 # no anthropic-version
    ("/v1/messages", ANTHROPIC_OK, {"authorization": f"Bearer {API_KEY}", "anthropic-version": "2023-06-01"}, 200),
    ("/v1/messages", ANTHROPIC_OK, {"x-api-key": "wrong", "anthropic-version": "2023-06-01"}, 401),
    ("/v1/messages", ANTHROPIC_OK, {"anthropic-version": "2023-06-01"}, 401),
    ("/v1/messages", {k: v for k, v in ANTHROPIC_OK.items() if k != "max_tokens"}, ANTHROPIC_AUTH, 400),
    ("/v1/messages", {**ANTHROPIC_OK, "messages": OPENAI_OK["messages"]}, ANTHROPIC_AUTH, 400),  # system role
    ("/v1/messages", {**ANTHROPIC_OK, "messages": [{"role": "assistant", "content": "x"}]}, ANTHROPIC_AUTH, 400),
    ("/v1/other", ANTHROPIC_OK, ANTHROPIC_AUTH, 404),
])
def test_server_checks_auth_and_body(server, path, body, headers, status):
    server.reset()
    got, reply = _post(server, path, body, headers)
    assert got == status, reply


def test_wrong_key_fails_without_retries(backend, server):
    server.reset()
    (r,) = backend(api_key="not-the-key", max_retries=3).decide_batch_sync([decision()])
    assert r.status == "planner_error" and len(server.requests) == 1 and "401" in r.errors[0]


def test_missing_sdk_names_the_extra(backend, monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, backend.name, None)      # import of the SDK fails
    with pytest.raises(PlannerConfigError, match=r"ledger_jax\[llm\]"):
        backend().check()
