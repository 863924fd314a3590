"""Two real Zenoh sessions on loopback exchange every message type."""

from __future__ import annotations

import argparse
import threading
from typing import Any, cast

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings

import protocol
from protocol import transport
from protocol.settings import ConfigError
from tests.test_protocol import all_messages, sample_messages
from tests.waiting import wait_until

KEY = "tfm/test/messages"


def _wait_matched(pub_session: zenoh.Session, key: str, matched: bool = True) -> None:
    """Wait until the publisher side sees a subscriber for ``key`` (route established), or,
    with ``matched=False``, sees none any more (the last one's undeclaration has arrived)."""
    pub = pub_session.declare_publisher(key)
    try:
        wait_until(lambda: pub.matching_status.matching == matched, 5.0,
                   f"{'a' if matched else 'no'} subscriber on {key}")
    finally:
        pub.undeclare()


@pytest.fixture(scope="module")
def module_pair() -> object:
    from tests.conftest import free_port

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with transport.open_session(transport.ZenohSettings(listen=(ep,), connect=())) as a, \
            transport.open_session(transport.ZenohSettings(listen=("tcp/127.0.0.1:0",),
                                                           connect=(ep,))) as b:
        yield a, b


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(msg=all_messages)
def test_every_message_type_crosses_zenoh(module_pair: tuple[zenoh.Session, zenoh.Session],
                                          msg: protocol.codec.Message) -> None:
    a, b = module_pair
    got: list[object] = []
    arrived = threading.Event()

    def on_message(m: object) -> None:
        got.append(m)
        arrived.set()

    # The previous example's subscriber must be gone on a's side first: while its route is
    # still there, a's publisher matches it, and the put below can go to it rather than to
    # the new one, whose declaration is still on its way (seen once in CI under load).
    _wait_matched(a, KEY, matched=False)
    with transport.Subscription(b, KEY, on_message) as sub:
        _wait_matched(a, KEY)
        with transport.MessagePublisher(a, KEY) as pub:
            pub.put(msg)
            assert arrived.wait(5.0), f"{msg.TYPE} did not arrive"
    assert got == [msg] and sub.stats.bad == 0


def test_each_type_at_least_once(module_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = module_pair
    seen: set[str] = set()
    examples = sample_messages()
    wanted = {m.TYPE for m in protocol.ALL_MESSAGES}
    _wait_matched(a, KEY, matched=False)  # the last test's subscriber gone (see above)
    with transport.Subscription(b, KEY, lambda m: seen.add(type(m).TYPE)):
        _wait_matched(a, KEY)
        with transport.MessagePublisher(a, KEY, control=True) as pub:
            for m in examples:
                pub.put(m)
        wait_until(lambda: seen == wanted, 5.0, "every message type")


def test_bad_payload_is_counted_and_stream_goes_on(
        session_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = session_pair
    good: list[protocol.LedCommand] = []
    with transport.Subscription(b, KEY, good.append, expect=protocol.LedCommand) as sub:
        _wait_matched(a, KEY)
        with transport.MessagePublisher(a, KEY, control=True) as pub:
            pub.put(protocol.LedCommand("finger0", 1, 1, True))
            pub.put_raw(b"\x93garbage")
            pub.put(protocol.YawCommand("panda0", 1, 1, 0.0, 0.5, 10, 0, 0))  # wrong type
            pub.put_raw(b"")
            pub.put(protocol.LedCommand("finger0", 2, 2, False))
            wait_until(lambda: len(good) == 2 and sub.stats.bad == 3, 5.0, "good + bad")
    assert [m.seq for m in good] == [1, 2]
    assert "expected LedCommand" in sub.stats.last_error or "msgpack" in sub.stats.last_error


def test_failing_callback_does_not_kill_subscriber(
        session_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = session_pair
    seen: list[int] = []

    def handler(m: protocol.LedCommand) -> None:
        seen.append(m.seq)
        if m.seq == 1:
            raise RuntimeError("boom")

    with transport.Subscription(b, KEY, handler) as sub:
        _wait_matched(a, KEY)
        with transport.MessagePublisher(a, KEY, control=True) as pub:
            for seq in (1, 2):
                pub.put(protocol.LedCommand("finger0", seq, seq, True))
            wait_until(lambda: seen == [1, 2], 5.0, "both messages")
    assert sub.stats.callback_errors == 1


def test_query_server_replies_and_counts_bad_queries(
        session_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = session_pair
    key = "tfm/test/clock"

    def answer(req: protocol.ClockProbe | None) -> protocol.ClockReply:
        t1 = req.t1_wall_ns if req else 0
        return protocol.ClockReply("finger0", t1, 100, 101)

    with transport.QueryServer(a, key, answer, expect=protocol.ClockProbe) as server:
        wait_until(lambda: bool(transport.query(b, key, protocol.ClockProbe(7), timeout_s=0.5)
                                .replies), 5.0, "queryable reachable")
        result = transport.query(b, key, protocol.ClockProbe(42), protocol.ClockReply)
        assert [r.t1_wall_ns for r in result.replies] == [42]
        bad = transport.query(b, key, protocol.LedCommand("finger0", 1, 1, True))
        assert bad.replies == [] and any("bad request" in e for e in bad.errors)
        empty = transport.query(b, key, None, protocol.ClockReply)
        assert [r.t1_wall_ns for r in empty.replies] == [0]
    assert server.stats.bad == 1


class _CountingSession:
    """A session whose ``get`` calls are counted: the first one ending sets ``asked``."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session, self.gets, self.asked = session, 0, threading.Event()

    def get(self, *args: Any, **kwargs: Any) -> list[Any]:
        replies = list(self.session.get(*args, **kwargs))
        self.gets += 1
        self.asked.set()
        return replies


def test_a_query_hears_a_queryable_that_comes_up_within_its_timeout(
        session_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    """Zenoh ends a query at once when no queryable is known yet (eclipse-zenoh/zenoh#2767,
    also just after a session opens); ``query`` asks again within its timeout."""
    import time

    a, b = session_pair
    key = "tfm/test/late"
    counted = _CountingSession(b)
    up, done = threading.Event(), threading.Event()

    def serve_after_the_first_ask() -> None:
        counted.asked.wait(10.0)  # the first ask ended unanswered: nobody served the key then
        with transport.QueryServer(a, key, lambda req: protocol.ClockReply("finger0", 5, 6, 7)):
            up.set()
            done.wait(10.0)

    server = threading.Thread(target=serve_after_the_first_ask)
    server.start()
    try:
        result = transport.query(cast(Any, counted), key, None, protocol.ClockReply, timeout_s=5.0)
    finally:
        done.set()
        server.join(15.0)
    assert up.is_set() and [r.t2_wall_ns for r in result.replies] == [6], result
    assert counted.gets >= 2  # answered by asking again, after the unanswered first ask
    nobody = time.monotonic()
    assert transport.query(b, "tfm/test/nobody", None, timeout_s=0.5) == transport.QueryResult([], [])
    assert time.monotonic() - nobody >= 0.4  # nobody there: it waits its timeout, asking again


def test_liveliness_token_visible_then_withdrawn(
        session_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = session_pair
    key = "tfm/finger/ftest/alive"
    with transport.liveliness_token(a, key):
        wait_until(lambda: transport.alive_keys(b, "tfm/finger/*/alive") == [key], 5.0, "token")
    wait_until(lambda: transport.alive_keys(b, "tfm/finger/*/alive") == [], 5.0, "withdrawal")


def test_default_mesh_survives_rendezvous_holder_leaving(zenoh_port: int) -> None:
    """Default topology: every process listens on the rendezvous port if free."""
    s = transport.loopback_settings(zenoh_port)
    first = transport.open_session(s)
    with transport.open_session(s) as b, transport.open_session(s) as c:
        got: list[protocol.LedCommand] = []
        with transport.Subscription(c, KEY, got.append):
            _wait_matched(b, KEY)
            first.close()
            with transport.MessagePublisher(b, KEY, control=True) as pub:
                wait_until(lambda: (pub.put(protocol.LedCommand("finger0", 1, 1, True)) or
                                    bool(got)), 5.0, "delivery after the holder left")


def test_settings_from_flags_and_toml(tmp_path: object) -> None:
    from pathlib import Path

    cfg = Path(str(tmp_path)) / "c.toml"
    cfg.write_text('[zenoh]\nmode = "client"\nconnect = ["tcp/10.0.0.5:7447"]\n')
    parser = argparse.ArgumentParser()
    transport.add_connection_args(parser)
    s = transport.settings_from_args(parser.parse_args(["--config", str(cfg)]))
    assert s.mode == "client" and s.connect == ("tcp/10.0.0.5:7447",)
    assert s.multicast_scouting is False
    s = transport.settings_from_args(parser.parse_args(
        ["--config", str(cfg), "--connect", "tcp/127.0.0.1:9000", "--mode", "peer"]))
    assert s.connect == ("tcp/127.0.0.1:9000",) and s.mode == "peer"
    d = transport.settings_from_args(parser.parse_args([]))
    assert d.connect == (transport.DEFAULT_ENDPOINT,)
    assert all("127.0.0.1" in ep for ep in d.listen)
    cfg.write_text('[zenoh]\nmode = "bogus"\n')
    with pytest.raises(ConfigError, match="mode"):
        transport.settings_from_args(parser.parse_args(["--config", str(cfg)]))
    cfg.write_text('[zenoh]\nlisten = "tcp/127.0.0.1:1"\n')
    with pytest.raises(ConfigError, match="expected a list"):
        transport.settings_from_args(parser.parse_args(["--config", str(cfg)]))
    cfg.write_text('[zenoh]\nlisen = []\n')
    with pytest.raises(ConfigError, match="unknown key"):
        transport.settings_from_args(parser.parse_args(["--config", str(cfg)]))
    cfg.write_text("[zenoh\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        transport.settings_from_args(parser.parse_args(["--config", str(cfg)]))


def test_session_config_has_scouting_off_and_loopback_listen() -> None:
    conf = transport.ZenohSettings().to_config()
    text = str(conf.get_json("scouting/multicast/enabled"))
    assert text == "false"
    assert "127.0.0.1" in str(conf.get_json("listen/endpoints"))


def test_subscription_can_hand_over_the_payload_as_received(
        session_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = session_pair
    got: list[tuple[protocol.LedCommand, bytes]] = []
    with transport.Subscription(b, KEY, lambda m, raw: got.append((m, raw)),
                                expect=protocol.LedCommand, with_payload=True) as sub:
        _wait_matched(a, KEY)
        sent = protocol.LedCommand("finger0", 7, 7, True).encode()
        with transport.MessagePublisher(a, KEY, control=True) as pub:
            pub.put_raw(b"\xc1")
            pub.put_raw(sent)
            wait_until(lambda: bool(got), 5.0, "the good message")
    assert got == [(protocol.decode(sent), sent)] and sub.stats.bad == 1
