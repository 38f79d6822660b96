"""HTTP Digest (edge/digest.py): answers computed by hand as RFC 7616 says, replays and stale nonces."""

from __future__ import annotations

import pytest

from pantilt_service.auth import Principal
from pantilt_service.core.errors import Unauthorized
from pantilt_service.edge.digest import Account, DigestAuth, parse_params, response_for

ALICE = Account("alice", "alice-password", Principal("viewer", "alice"))
TOKEN = Account(None, "a-plain-token", Principal("operator", "op"))


def answer(auth: DigestAuth, user: str, password: str, *, nc: str = "00000001", method: str = "DESCRIBE",
           uri: str = "rtsp://h/ptu1", nonce: str | None = None, realm: str | None = None) -> str:
    nonce = nonce or parse_params(auth.challenge().split(" ", 1)[1])["nonce"]
    realm = realm or auth.realm
    r = response_for(user, password, realm, method, uri, nonce, nc, "c0ffee", "auth")
    return (f'Digest username="{user}", realm="{realm}", nonce="{nonce}", uri="{uri}", response="{r}", '
            f'qop=auth, nc={nc}, cnonce="c0ffee", algorithm=MD5')


def test_accounts_and_tokens_answer():
    auth = DigestAuth([ALICE, TOKEN])
    assert auth.verify("DESCRIBE", answer(auth, "alice", "alice-password")) == ALICE.principal
    assert auth.verify("DESCRIBE", answer(auth, "whoever", "a-plain-token")) == TOKEN.principal


@pytest.mark.parametrize("user,password", [("alice", "wrong"), ("bob", "alice-password")])
def test_wrong_credentials(user, password):
    auth = DigestAuth([ALICE, TOKEN])
    with pytest.raises(Unauthorized, match="wrong username or password"):
        auth.verify("DESCRIBE", answer(auth, user, password))


def test_the_answer_is_bound_to_its_method():
    auth = DigestAuth([ALICE])
    header = answer(auth, "alice", "alice-password", method="DESCRIBE")
    with pytest.raises(Unauthorized):
        auth.verify("PLAY", header)


def test_a_replayed_answer_is_refused():
    auth = DigestAuth([ALICE])
    header = answer(auth, "alice", "alice-password")
    auth.verify("DESCRIBE", header)
    with pytest.raises(Unauthorized, match="replay"):
        auth.verify("DESCRIBE", header)
    nonce = parse_params(header.split(" ", 1)[1])["nonce"]
    assert auth.verify("DESCRIBE", answer(auth, "alice", "alice-password", nonce=nonce, nc="00000002"))


def test_an_old_nonce_is_stale_and_a_foreign_one_refused():
    now = [1000.0]
    auth = DigestAuth([ALICE], clock=lambda: now[0], ttl_s=300)
    header = answer(auth, "alice", "alice-password")
    now[0] += 301
    with pytest.raises(Unauthorized) as e:
        auth.verify("DESCRIBE", header)
    assert e.value.stale is True
    other = DigestAuth([ALICE])
    with pytest.raises(Unauthorized, match="not made by this device"):
        other.verify("DESCRIBE", answer(auth, "alice", "alice-password"))


@pytest.mark.parametrize("header", ["Basic YWxpY2U6eA==", "Digest garbage", 'Digest username="alice"',
                                    'Digest ' + 'a="b", ' * 2000])
def test_malformed_headers_say_what_is_wrong(header):
    with pytest.raises(Unauthorized):
        DigestAuth([ALICE]).verify("DESCRIBE", header)


def test_without_qop_is_refused():
    auth = DigestAuth([ALICE])
    nonce = parse_params(auth.challenge().split(" ", 1)[1])["nonce"]
    r = response_for("alice", "alice-password", auth.realm, "DESCRIBE", "rtsp://h/ptu1", nonce)
    with pytest.raises(Unauthorized, match="qop"):
        auth.verify("DESCRIBE", f'Digest username="alice", realm="{auth.realm}", nonce="{nonce}", '
                                f'uri="rtsp://h/ptu1", response="{r}"')


def test_an_answer_for_another_uri_is_refused():
    auth = DigestAuth([ALICE])
    header = answer(auth, "alice", "alice-password", uri="rtsp://h/ptu1")
    with pytest.raises(Unauthorized, match="not this request's URI"):
        auth.verify("DESCRIBE", header, "rtsp://h/ptu2")
    assert auth.verify("DESCRIBE", header, "rtsp://h/ptu1") == ALICE.principal

