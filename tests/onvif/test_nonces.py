"""WS-UsernameToken nonces (issue 20): one user can't lock out the others, and a restart doesn't open a replay.

Each user's nonces have a room of their own in memory, and every accepted nonce is claimed in the
store (a real SQLite file), so a token sniffed before a restart is still refused after it.
"""

import os

import pytest

from pantilt_service.onvif.faults import SoapFault
from pantilt_service.onvif.soap import parse_envelope
from pantilt_service.onvif.server import OnvifServer
from pantilt_service.onvif.wsse import SKEW_S, Authenticator, User
from pantilt_service.store import Store
from tests.onvif.conftest import PASSWORD, USER, envelope
from tests.onvif.test_wsse import NOW, _iso
from tests.onvif.test_wsse import envelope as token_envelope

USERS = [User("nvr", "s3cret-pass", "operator"), User("view", "viewer-pass", "viewer")]


def refused(auth, data) -> str:
    with pytest.raises(SoapFault) as e:
        auth.identify(parse_envelope(data))
    assert e.value.subcodes == ("ter:NotAuthorized",)
    return e.value.reason


def test_one_user_filling_their_room_with_future_dated_tokens_locks_out_no_one_else():
    auth = Authenticator(USERS, cache_size=8, clock=lambda: NOW)
    for i in range(40):   # valid tokens dated as far ahead as the window allows
        assert auth.identify(parse_envelope(token_envelope(created=_iso(NOW + SKEW_S - 50 + i)))) is not None
    # the other user is untouched: today's tokens pass, as many as their own room holds
    for _ in range(8):
        assert auth.identify(parse_envelope(token_envelope("view", "viewer-pass"))).name == "onvif:view"
    # the flooder's own room fails closed: a token as old as one it had to forget can't be told from a replay
    assert "already used" in refused(auth, token_envelope())


def test_created_beyond_the_allowed_skew_into_the_future_is_refused():
    auth = Authenticator(USERS, future_skew_s=30.0, clock=lambda: NOW)
    assert auth.identify(parse_envelope(token_envelope(created=_iso(NOW + 20)))) is not None
    assert "30 s ahead" in refused(auth, token_envelope(created=_iso(NOW + 60)))
    assert "300 s back" in refused(auth, token_envelope(created=_iso(NOW - SKEW_S - 10)))


def test_a_token_replayed_after_a_restart_is_refused(tmp_path):
    db = tmp_path / "pantilt.db"
    sniffed = token_envelope(created=_iso(NOW - 5), nonce=os.urandom(16))
    store = Store(db)
    assert Authenticator(USERS, store=store, clock=lambda: NOW).identify(parse_envelope(sniffed)) is not None
    store.close()
    store = Store(db)   # a new process: an empty memory, the same file
    try:
        later = Authenticator(USERS, store=store, clock=lambda: NOW + 60)
        assert "already used" in refused(later, sniffed)
        assert later.identify(parse_envelope(token_envelope(created=_iso(NOW + 60)))) is not None
        # claims end when the token's Created leaves the window: the store holds no more than that
        assert store.once_keys_count("onvif:nvr") == 2 and store.once_keys_count("onvif:view") == 0
        assert store.claim_once("onvif:nvr", "probe", NOW + 1, now=NOW + SKEW_S + 10)
    finally:
        store.close()


def test_a_restarted_onvif_door_refuses_a_request_it_answered_before(onvif_factory):
    dev = onvif_factory()
    nonce = os.urandom(16)
    body = f"<tptz:GetStatus><tptz:ProfileToken>{dev.head}</tptz:ProfileToken></tptz:GetStatus>"
    status, _ = dev.soap(body, nonce=nonce, created=None)
    assert status == 200
    raw = envelope(body, USER, PASSWORD, nonce=nonce + b"!")   # another request, to replay after the restart
    assert dev.soap("", raw=raw.encode())[0] == 200
    dev.onvif.stop()
    again = OnvifServer(dev.control, dev.live.app.state.config, rest_port=dev.live.port, host="127.0.0.1",
                        port=0).start()
    try:
        dev.onvif = again
        status, root = dev.soap("", raw=raw.encode())
        assert status == 400 and "already used" in "".join(root.itertext()), status
        assert dev.soap(body)[0] == 200   # fresh tokens pass
    finally:
        again.stop()
