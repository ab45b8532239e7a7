"""The REST + WebSocket API through TestClient (lifespan running), on a fast fake run."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from console.app import ConsoleConfig, create_app
from tests.console_fakes import FakeRun, fake_bundle

TOKEN = "test-token-123"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def make_client(tmp_path, run: FakeRun | None = None, **kw):
    run = run or FakeRun(step_delay_s=0.01)
    kw.setdefault("presence_timeout_s", 60.0)  # the watchdog has its own tests
    kw.setdefault("allow_hosts", ("testserver",))  # TestClient's Host
    cfg = ConsoleConfig(db_path=tmp_path / "log.db", token=TOKEN, viser_port=None,
                        build_run=lambda _c: fake_bundle(run), **kw)
    return TestClient(create_app(cfg)), run


def approval(status: dict, **override) -> dict:
    """The approve body for what ``status`` shows: run, suture, its hash, the status seq."""
    body = {"run_id": status["run_id"], "suture": status["suture"],
            "suture_hash": status["plan"]["suture_hash"], "status_seq": status["last_seq"],
            "operator": "operator"}
    return {**body, **override}


def wait_for(client, pred, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        s = client.get("/api/status").json()
        if pred(s):
            return s
        time.sleep(0.02)
    raise AssertionError(f"timed out; last status {s}")


@pytest.fixture
def client(tmp_path):
    c, run = make_client(tmp_path)
    with c:
        c.run = run
        yield c


def kinds(client):
    return [r["kind"] for r in client.get("/api/events").json()["events"]]


def test_status_dashboard_and_openapi(client):
    s = wait_for(client, lambda s: s["phase"] == "AWAITING_APPROVAL")
    assert s["suture"] == 1 and s["n_sutures"] == 2 and s["plan"]["hash"] == "ab" * 32
    assert "approve" in s["allowed"] and "resume" not in s["allowed"]
    page = client.get("/")
    assert page.status_code == 200 and "PAUSE" in page.text
    for asset in ("/", "/static/app.js", "/static/style.css"):  # nothing from the internet
        text = client.get(asset).text
        assert "http://" not in text and "https://" not in text and "//cdn" not in text
    paths = client.get("/openapi.json").json()["paths"]
    for p in ("/api/status", "/api/approve", "/api/pause", "/api/resume", "/api/takeover",
              "/api/handback", "/api/abort", "/api/events", "/api/metrics"):
        assert p in paths


@pytest.mark.parametrize("path,body", [
    ("/api/approve", {"run_id": "r", "suture": 1, "suture_hash": "01" * 32, "status_seq": 1}),
    ("/api/resume", {}), ("/api/takeover", {}), ("/api/abort", {}),
    ("/api/handback", {"error_type": "A", "choice": "retry"}),
    ("/api/speed", {"factor": 2.0}),
])
def test_control_needs_the_token_and_changes_nothing(client, path, body):
    wait_for(client, lambda s: s["phase"] == "AWAITING_APPROVAL")
    before = kinds(client)
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic abc"}):
        r = client.post(path, json=body, headers=headers)
        assert r.status_code == 401, r.text
        assert r.json()["detail"]["error"] == "unauthorized"
    assert client.get("/api/status").json()["phase"] == "AWAITING_APPROVAL"
    assert kinds(client) == before


def test_pause_needs_no_token_and_is_logged_as_such(client):
    wait_for(client, lambda s: s["phase"] == "AWAITING_APPROVAL")
    r = client.post("/api/pause", json={"source": "dr-in-charge"})
    assert r.status_code == 200 and r.json()["held"] is True and r.json()["seq"] > 0
    s = wait_for(client, lambda s: s["phase"] == "PAUSED")
    assert s["paused"] and "resume" in s["allowed"]
    r2 = client.post("/api/pause", json={"source": "bedside"}, headers=AUTH)
    assert r2.status_code == 200
    recs = [r for r in client.get("/api/events").json()["events"] if r["kind"] == "console.pause_request"]
    # Without the token the caller does not choose its logged name: the server describes it.
    assert [(r["data"]["source"], r["data"]["authenticated"]) for r in recs] == [
        ("api:testclient", False), ("bedside", True)]
    assert recs[0]["data"]["claimed_source"] == "dr-in-charge"
    assert recs[0]["data"]["caller"] == recs[1]["data"]["caller"] == "api:testclient"


@pytest.mark.parametrize("raw", [
    '{"factor": NaN}', '{"factor": Infinity}', '{"factor": -Infinity}', '{"factor": 1e400}',
    '{"factor": 0.0}', '{"factor": 21}', '{"factor": "fast"}', '{"factor": 2, "extra": 1}',
])
def test_non_finite_or_out_of_range_numbers_are_422(client, raw):
    r = client.post("/api/speed", content=raw, headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422, r.text


@pytest.mark.parametrize("path,body", [
    ("/api/approve", {"run_id": "r", "suture": 1, "suture_hash": "not-hex", "status_seq": 1}),
    ("/api/approve", {"run_id": "r", "suture": 1, "suture_hash": "01" * 32, "status_seq": 1, "operator": "x" * 100}),
    ("/api/approve", {"plan_hash": "01" * 32}),  # the old body: names neither run, suture nor view
    ("/api/handback", {"error_type": "Q", "choice": "retry"}),
    ("/api/handback", {"error_type": "A", "choice": "later"}),
    ("/api/handback", {"error_type": "A", "choice": "retry", "note": "n" * 501}),
])
def test_bad_bodies_are_422_and_change_nothing(client, path, body):
    wait_for(client, lambda s: s["phase"] == "AWAITING_APPROVAL")
    before = kinds(client)
    assert client.post(path, json=body, headers=AUTH).status_code == 422
    assert kinds(client) == before


@pytest.mark.parametrize("content,ctype", [
    (b'{"source": "' + b"x" * 65 + b'"}', "application/json"),
    (b'{"source": "ok", "speed": 1}', "application/json"),
    (b'{"source": 5}', "application/json"),
    (b"{not json", "application/json"),
    (b"source=pedal", "application/x-www-form-urlencoded"),
    (b"PAUSE", "text/plain"),
    (b"\xff\xfe\x00", "application/octet-stream"),
    (b"[1, 2]", "application/json"),
    (b"x" * 10000, "application/json"),
    (b"", ""),
])
def test_any_pause_holds_then_reports_what_it_could_not_read(client, content, ctype):
    """Issue 11: a pause is never refused for its body; the hold comes first."""
    wait_for(client, lambda s: s["phase"] == "AWAITING_APPROVAL")
    calls = []
    real = client.run.request_pause
    client.run.request_pause = lambda src: (calls.append(src), real(src))
    headers = {"Content-Type": ctype} if ctype else {}
    r = client.post("/api/pause", content=content, headers=headers)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["held"] and calls and client.run.held
    assert bool(body["problems"]) == bool(content), body
    rec = [e for e in client.get("/api/events").json()["events"] if e["kind"] == "console.pause_request"][-1]
    assert rec["data"]["source"] == "api:testclient" and rec["data"].get("problems", []) == body["problems"]
    wait_for(client, lambda s: s["phase"] == "PAUSED")


def test_pause_is_held_even_from_a_foreign_host_or_origin(client):
    for headers in ({"Host": "evil.com"}, {"Origin": "http://evil.com"}):
        r = client.post("/api/pause", headers=headers)
        assert r.status_code == 200 and r.json()["held"], r.text
        assert any("evil.com" in p for p in r.json()["problems"])


def test_a_cross_origin_pause_is_logged_as_such_and_coalesced_on_its_own(client):
    """Held, never refused, but the log says where it came from (even with the token and a
    name), and its flood is one record, kept apart from this address's own pauses."""
    wait_for(client, lambda s: s["phase"] == "AWAITING_APPROVAL")
    evil = {"Origin": "http://evil.com", **AUTH}
    replies = [client.post("/api/pause", headers=evil, json={"source": "surgeon"}).json() for _ in range(30)]
    assert all(r["held"] for r in replies) and replies[-1]["coalesced"] == 29
    own = client.post("/api/pause").json()  # the same address, same-origin: a record of its own
    assert own["coalesced"] == 0 and own["seq"] != replies[0]["seq"]
    recs = [e for e in client.get("/api/events").json()["events"] if e["kind"] == "console.pause_request"]
    assert [e["data"]["source"] for e in recs] == ["api:testclient (cross-origin)", "api:testclient"]
    assert recs[0]["data"]["claimed_source"] == "surgeon" and recs[0]["data"]["authenticated"] is True
    assert any("cross-origin" in p for p in recs[0]["data"]["problems"])
    r = client.post("/api/pause", headers={"Host": "evil.com"})
    assert r.json()["coalesced"] == 0  # a foreign Host is a caller of its own too
    last = client.get("/api/events").json()["events"]
    assert [e["data"]["source"] for e in last if e["kind"] == "console.pause_request"][-1] == \
        "api:testclient (foreign host)"


def test_a_pause_flood_is_one_record_per_burst(client):
    wait_for(client, lambda s: s["phase"] == "AWAITING_APPROVAL")
    replies = [client.post("/api/pause").json() for _ in range(60)]
    assert all(r["held"] for r in replies)
    assert len({r["seq"] for r in replies}) == 1 and replies[-1]["coalesced"] == 59
    ks = kinds(client)
    assert ks.count("console.pause_request") == 1
    end = time.monotonic() + 5
    while "console.pause_burst" not in (ks := kinds(client)) and time.monotonic() < end:
        time.sleep(0.1)  # written once the caller has been quiet for a second
    burst = [e for e in client.get("/api/events").json()["events"] if e["kind"] == "console.pause_burst"]
    assert len(burst) == 1 and burst[0]["data"]["repeats"] == 59
    # after a resume, the next pause is a new record (it holds a robot that was moving)
    assert client.post("/api/resume", headers=AUTH).status_code == 200
    wait_for(client, lambda s: s["phase"] == "AWAITING_APPROVAL")
    assert client.post("/api/pause").json()["coalesced"] == 0
    assert kinds(client).count("console.pause_request") == 2


def test_query_numbers_are_validated(client):
    assert client.get("/api/events?limit=0").status_code == 422
    assert client.get("/api/events?after=-1").status_code == 422
    assert client.get("/api/events?limit=nan").status_code == 422


def test_unknown_and_wrong_state_commands(client):
    wait_for(client, lambda s: s["phase"] == "AWAITING_APPROVAL")
    before = kinds(client)
    r = client.post("/api/fly", headers=AUTH)
    assert r.status_code == 404 and "known: approve" in r.json()["detail"]["message"]
    r = client.post("/api/resume", headers=AUTH)
    assert r.status_code == 409 and "PAUSED" in r.json()["detail"]["message"]
    r = client.post("/api/handback", json={"error_type": "T", "choice": "retry"}, headers=AUTH)
    assert r.status_code == 409
    s = client.get("/api/status").json()
    r = client.post("/api/approve", json=approval(s, suture_hash="cd" * 32), headers=AUTH)
    assert r.status_code == 409 and r.json()["detail"]["error"] == "plan_changed"
    r = client.post("/api/approve", json=approval(s, suture=2), headers=AUTH)  # another suture's view
    assert r.status_code == 409
    r = client.post("/api/approve", json=approval(s, run_id="20260101-000000-abcdef"), headers=AUTH)
    assert r.status_code == 409 and r.json()["detail"]["error"] == "stale_view"
    r = client.post("/api/approve", json=approval(s, status_seq=1), headers=AUTH)  # before this wait
    assert r.status_code == 409 and r.json()["detail"]["error"] == "stale_view"
    assert client.get("/api/status").json()["phase"] == "AWAITING_APPROVAL"
    assert kinds(client) == before


def test_whole_supervised_trial(client):
    run = client.run
    s = wait_for(client, lambda s: s["phase"] == "AWAITING_APPROVAL")
    r = client.post("/api/approve", json=approval(s, operator="dr-a"), headers=AUTH)
    assert r.status_code == 200, r.text
    wait_for(client, lambda s: s["phase"] in ("INSERTION", "THREAD_SWEEP", "EXTRACTION"))
    assert client.post("/api/pause").status_code == 200
    wait_for(client, lambda s: s["phase"] == "PAUSED")
    assert client.post("/api/takeover", json={"operator": "dr-a"}, headers=AUTH).status_code == 200
    wait_for(client, lambda s: s["phase"] == "TAKEN_OVER")
    r = client.post("/api/handback", headers=AUTH,
                    json={"operator": "dr-a", "error_type": "T", "note": "thread caught", "choice": "retry"})
    assert r.status_code == 200, r.text
    for _ in range(2):  # suture 1 (again), then suture 2
        s = wait_for(client, lambda s: s["phase"] in ("AWAITING_APPROVAL", "DONE"))
        if s["phase"] == "DONE":
            break
        client.post("/api/approve", json=approval(s), headers=AUTH)
        time.sleep(0.05)
    s = wait_for(client, lambda s: s["phase"] == "DONE", timeout=10)
    assert s["finished"] and s["allowed"] == ["pause"]
    assert all(allowed for _, allowed in run.motions)
    end = time.monotonic() + 5
    while "trial_end" not in (ks := kinds(client)) and time.monotonic() < end:
        time.sleep(0.05)  # the status can show DONE a moment before the last records commit
    for k in ("console.approval", "approval", "pause", "takeover", "handback", "suture_done", "trial_end"):
        assert k in ks
    hb = [r for r in client.get("/api/events").json()["events"] if r["kind"] == "handback"][0]
    assert hb["data"]["error_type"] == "T" and hb["data"]["note"] == "thread caught"
    assert client.get("/api/log/verify").json()["ok"]
    m = client.get("/api/metrics").json()
    assert m["this_run"]["trials"] == 1 and m["this_run"]["avg_sutures"] == 2
    assert m["this_run"]["errors"]["total"] == 0  # core.metrics counts failures; a corrected take-over is none
    assert m["all_runs"]["trials"] == 1
    csv_ = client.get("/api/metrics?format=csv")
    assert csv_.headers["content-type"].startswith("text/csv")
    header, this_run, all_runs = csv_.text.strip().splitlines()
    assert "avg_sutures" in header and this_run.startswith("this_run,") and all_runs.startswith("all_runs,")
    ev_csv = client.get("/api/events?format=csv&all_runs=true").text.splitlines()
    assert ev_csv[0].startswith("seq,run_id") and len(ev_csv) == len(ks) + 1


def test_websocket_live_state_and_auth(client):
    with client.websocket_connect("/api/ws") as ws:
        first = ws.receive_json()
        assert first["type"] == "status" and "phase" in first["status"]
        ws.send_json({"type": "fly"})
        while (msg := ws.receive_json())["type"] != "error":
            pass
        assert "unknown message type" in msg["message"]
        ws.send_json({"type": "auth", "token": "wrong"})
        while (msg := ws.receive_json())["type"] != "auth":
            pass
        assert msg["ok"] is False
        assert client.get("/api/status").json()["operators"] == 0
        ws.send_json({"type": "auth", "token": TOKEN})
        while (msg := ws.receive_json())["type"] != "auth":
            pass
        assert msg["ok"] is True
        assert client.get("/api/status").json()["operators"] == 1
        client.post("/api/pause")
        while (msg := ws.receive_json())["type"] != "event" or msg["record"]["kind"] != "console.pause_request":
            pass
    assert client.get("/api/status").json()["operators"] == 0


def test_api_docs_page_is_offline_and_lists_every_call(client):
    page = client.get("/docs")
    assert page.status_code == 200
    assert "cdn" not in page.text.lower() and "<script" not in page.text
    for p in ("/api/approve", "/api/pause", "/api/handback", "/api/metrics"):
        assert p in page.text
    assert "maximum 20.0" in page.text  # the speed limits are documented


# --- the API against a hostile network and a careless client (issue 15) ----------------


@pytest.mark.parametrize("path", ["/", "/api/status", "/api/events", "/api/metrics", "/openapi.json"])
def test_a_foreign_host_is_refused(client, path):
    """DNS rebinding: a page on evil.com that resolves to this machine reads nothing."""
    r = client.get(path, headers={"Host": "evil.com"})
    assert r.status_code == 400 and r.json()["detail"]["error"] == "bad_host"
    assert client.get(path, headers={"Host": "localhost:8000"}).status_code == 200


def test_allow_host_adds_a_name(tmp_path):
    c, _ = make_client(tmp_path, allow_hosts=("testserver", "console.lab"))
    with c:
        assert c.get("/api/status", headers={"Host": "console.lab:8000"}).status_code == 200
        assert c.get("/api/status", headers={"Host": "console.lab.evil.com"}).status_code == 400


def test_cross_origin_websocket_and_commands_are_refused(client):
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises(WebSocketDisconnect) as exc:
        with client.websocket_connect("/api/ws", headers={"Origin": "http://evil.com"}):
            pass
    assert exc.value.code == 1008
    with client.websocket_connect("/api/ws", headers={"Origin": "http://testserver"}) as ws:
        assert ws.receive_json()["type"] == "status"  # the dashboard's own origin
    wait_for(client, lambda s: s["phase"] == "AWAITING_APPROVAL")
    before = kinds(client)
    s = client.get("/api/status").json()
    r = client.post("/api/approve", json=approval(s), headers={**AUTH, "Origin": "http://evil.com"})
    assert r.status_code == 403 and r.json()["detail"]["error"] == "cross_origin"
    assert kinds(client) == before


@pytest.mark.parametrize("raw", ['{"factor": "5"}', '{"factor": true}', '{"factor": [5]}', '{"factor": null}'])
def test_bodies_are_strict(client, raw):
    r = client.post("/api/speed", content=raw, headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    r = client.post("/api/approve", content='{"run_id": "r", "suture": 1, "suture_hash": 12345678, "status_seq": 1}',
                    headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422


def test_speed_takes_an_integer_factor(client):
    r = client.post("/api/speed", json={"factor": 5}, headers=AUTH)
    assert r.status_code == 409 and r.json()["detail"]["error"] == "unsupported"  # the fake has no pace


@pytest.mark.parametrize("method,path", [("POST", "/api/status"), ("GET", "/api/approve"),
                                         ("PUT", "/api/pause"), ("DELETE", "/api/events")])
def test_wrong_methods_are_405(client, method, path):
    assert client.request(method, path, headers=AUTH).status_code == 405


def test_unauthenticated_malformed_bodies_are_401_not_422(client):
    for raw in ("{not json", '{"plan_hash": 5}', ""):
        r = client.post("/api/approve", content=raw, headers={"Content-Type": "application/json"})
        assert r.status_code == 401, (raw, r.text)


def test_openapi_documents_codes_media_types_and_a_tokenless_pause(client):
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    assert paths["/api/pause"]["post"].get("security") == []
    for name in ("approve", "resume", "takeover", "handback", "abort", "speed"):
        op = paths[f"/api/{name}"]["post"]
        assert op["security"] == [{"HTTPBearer": []}]
        assert {"200", "400", "401", "403", "409", "422", "503"} <= set(op["responses"]), name
    for p in ("/api/events", "/api/metrics"):
        assert "text/csv" in paths[p]["get"]["responses"]["200"]["content"]


def _every_state():
    from dataclasses import replace

    from core.control import machine as m
    from core.control.machine import Phase

    base = m.MachineState(n_sutures=2, plan_hash="ab" * 32, suture_hashes=("01" * 32, "02" * 32),
                          approved=("01" * 32, 1), phase=Phase.INSERTION)
    for p in Phase:
        if p is Phase.PAUSED:
            for q in Phase:
                if q is not Phase.PAUSED and q not in m.TERMINAL:
                    yield replace(base, phase=p, interrupted=q, pause_source="console")
        else:
            yield replace(base, phase=p, failed_phase=Phase.INSERTION
                          if p in (Phase.FAILED, Phase.TAKEN_OVER) else None,
                          review_phase=Phase.INSERTION if p is Phase.REVIEW else None)


_BODIES = {"approve": {"run_id": "r", "suture": 1, "suture_hash": "01" * 32, "status_seq": 1},
           "resume": {}, "takeover": {}, "abort": {}, "remeasure": {}, "accept": {},
           "handback": {"error_type": "A", "choice": "retry"}}


def test_a_refused_command_changes_nothing_in_any_phase(tmp_path):
    """Issue 11: for every phase (PAUSED from each phase it can interrupt) and every command
    the machine does not accept there: 409 before any effect; status, log, arms and pending
    pause requests all as before; and the status offers exactly what the machine accepts."""
    from core.control import machine as m

    volatile = ("t_s", "seconds_without_operator", "operators")
    checked = 0
    for i, state in enumerate(_every_state()):
        run = FakeRun(frozen=state)
        c, _ = make_client(tmp_path / str(i), run)
        with c:
            before = {k: v for k, v in c.get("/api/status").json().items() if k not in volatile}
            assert before["phase"] == state.phase.value
            assert set(before["allowed"]) == set(m.allowed_names(state)) | {"pause"}
            log_before = kinds(c)
            for cls in m.COMMANDS:
                if cls is m.Pause or cls in m.allowed(state):
                    continue
                r = c.post(f"/api/{cls.name}", json=_BODIES[cls.name], headers=AUTH)
                assert r.status_code == 409, (state.phase, state.interrupted, cls.name, r.text)
                assert not run.held and run.pending_pause is None, (state.phase, cls.name)
                checked += 1
            time.sleep(0.05)
            after = {k: v for k, v in c.get("/api/status").json().items() if k not in volatile}
            assert after == before and kinds(c) == log_before and run.state == state
    assert checked >= 40


def test_200_random_pause_bodies_all_hold(tmp_path):
    """Issue 11's acceptance: random bytes under random content types, 200 of them: every
    reply is 200 with the robot held, and the hold came before the body was looked at."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    c, run = make_client(tmp_path)
    holds: list[str] = []
    real = run.request_pause
    run.request_pause = lambda src: (holds.append(src), real(src))
    ctypes = st.sampled_from(["application/json", "text/plain", "application/x-www-form-urlencoded",
                              "multipart/form-data; boundary=x", "application/json; charset=latin-1",
                              "", "image/png", "application/json\x7f"])
    json_ish = st.recursive(st.none() | st.booleans() | st.floats() | st.text(max_size=80),
                            lambda k: st.lists(k, max_size=4) | st.dictionaries(st.text(max_size=10), k, max_size=4),
                            max_leaves=8).map(lambda v: __import__("json").dumps(v).encode())

    with c:
        @settings(max_examples=200, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(body=st.binary(max_size=300) | json_ish, ctype=ctypes)
        def one(body, ctype):
            n = len(holds)
            headers = {"Content-Type": ctype} if ctype else {}
            try:
                r = c.post("/api/pause", content=body, headers=headers)
            except UnicodeEncodeError:  # the client cannot even send that header: not a request
                return
            assert r.status_code == 200, r.text
            assert r.json()["held"] and len(holds) > n

        one()
        assert run.held and wait_for(c, lambda s: s["phase"] == "PAUSED")
        recs = [e for e in c.get("/api/events", params={"limit": 10000}).json()["events"]
                if e["kind"] == "console.pause_request"]
        assert 1 <= len(recs) <= 5  # one caller holding throughout: coalesced


def test_metrics_after_two_take_overs_typed_a_and_t(tmp_path):
    """Issue 11: a console trial with two take-overs typed A and T: both are in the metrics,
    as corrections of the trial and as errors of the paper's autonomous and +1 rows."""
    c, run = make_client(tmp_path, FakeRun(step_delay_s=0.01, ticks_per_subtask=3))
    with c:
        for typed in ("A", "T"):
            s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL")
            assert c.post("/api/approve", json=approval(s, operator="dr-a"), headers=AUTH).status_code == 200
            assert c.post("/api/takeover", json={"operator": "dr-a"}, headers=AUTH).status_code == 200
            r = c.post("/api/handback", headers=AUTH, json={"operator": "dr-a", "error_type": typed,
                                                          "note": "by hand", "choice": "retry"})
            assert r.status_code == 200, r.text
        for _ in range(3):  # then the trial runs to its end
            s = wait_for(c, lambda s: s["phase"] in ("AWAITING_APPROVAL", "DONE"))
            if s["phase"] == "DONE":
                break
            c.post("/api/approve", json=approval(s), headers=AUTH)
        wait_for(c, lambda s: s["phase"] == "DONE")
        end = time.monotonic() + 5
        while "trial_end" not in kinds(c) and time.monotonic() < end:
            time.sleep(0.05)
        m = c.get("/api/metrics").json()["this_run"]
        assert m["corrections"] == 2 and m["errors"]["total"] == 0 and m["avg_sutures"] == 2
        assert m["corrections_by"]["surgeon"] == {"A": 1, "T": 1, "I": 0, "M": 0, "none": 0}
        rows = m["paper_rows"]
        assert rows["autonomous"]["errors"] == {"A": 1, "T": 0, "I": 0, "M": 0, "total": 1}
        assert rows["autonomous"]["errors_by"]["surgeon"]["A"] == 1 and rows["autonomous"]["avg_sutures"] == 0
        assert rows["+1"]["errors"]["T"] == 1 and rows["+1"]["corrections"] == 1
        assert rows["+2"]["errors"]["total"] == 0 and rows["+2"]["corrections"] == 2
        assert rows["+2"]["avg_sutures"] == 2
