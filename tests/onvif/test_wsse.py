"""WS-UsernameToken digests: the right password passes once; wrong, stale, replayed or clear-text ones don't."""

import base64
import os
from datetime import datetime, timezone

import pytest

from pantilt_service.onvif.faults import SoapFault
from pantilt_service.onvif.soap import parse_envelope
from pantilt_service.onvif.wsse import Authenticator, NonceCache, User, password_digest

NOW = 1_800_000_000.0


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def envelope(user="nvr", password="s3cret-pass", created=None, nonce=None, pw_type="PasswordDigest",
             digest=None) -> bytes:
    nonce = nonce if nonce is not None else os.urandom(16)
    created = created if created is not None else _iso(NOW)
    pw = digest if digest is not None else (password_digest(nonce, created, password) if pw_type == "PasswordDigest"
                                            else password)
    return f"""<s:Envelope xmlns:s="http://www.w3.org/2003/05/soap-envelope"><s:Header>
<wsse:Security xmlns:wsse="http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-secext-1.0.xsd"
 xmlns:wsu="http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-utility-1.0.xsd"><wsse:UsernameToken>
<wsse:Username>{user}</wsse:Username>
<wsse:Password Type="http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-username-token-profile-1.0#{pw_type}">{pw}</wsse:Password>
<wsse:Nonce>{base64.b64encode(nonce).decode()}</wsse:Nonce><wsu:Created>{created}</wsu:Created>
</wsse:UsernameToken></wsse:Security></s:Header>
<s:Body><GetStatus xmlns="http://www.onvif.org/ver20/ptz/wsdl"/></s:Body></s:Envelope>""".encode()


@pytest.fixture
def auth():
    return Authenticator([User("nvr", "s3cret-pass", "operator"), User("view", "viewer-pass", "viewer")],
                         clock=lambda: NOW)


def refused(auth, data) -> str:
    with pytest.raises(SoapFault) as e:
        auth.identify(parse_envelope(data))
    assert e.value.code == "Sender" and e.value.subcodes == ("ter:NotAuthorized",)
    return e.value.reason


def test_a_correct_digest_names_the_user_and_role(auth):
    who = auth.identify(parse_envelope(envelope()))
    assert (who.role, who.name) == ("operator", "onvif:nvr")
    assert auth.identify(parse_envelope(envelope("view", "viewer-pass"))).role == "viewer"


def test_no_security_header_is_anonymous_not_an_error(auth):
    env = parse_envelope(b'<s:Envelope xmlns:s="http://www.w3.org/2003/05/soap-envelope"><s:Body>'
                         b'<x xmlns="urn:x"/></s:Body></s:Envelope>')
    assert auth.identify(env) is None


def test_wrong_password_and_unknown_user_are_refused_alike(auth):
    a = refused(auth, envelope(password="wrong-pass"))
    b = refused(auth, envelope(user="nobody"))
    assert a == b and "not valid" in a


def test_a_replayed_nonce_is_refused(auth):
    data = envelope()
    auth.identify(parse_envelope(data))
    assert "already used" in refused(auth, data)


def test_created_outside_the_skew_window_is_refused_inside_it_accepted(auth):
    assert auth.identify(parse_envelope(envelope(created=_iso(NOW - 290)))) is not None
    assert auth.identify(parse_envelope(envelope(created=_iso(NOW + 290)))) is not None
    assert "window" in refused(auth, envelope(created=_iso(NOW - 310)))
    assert "window" in refused(auth, envelope(created=_iso(NOW + 310)))


def test_created_with_an_offset_or_fraction_is_understood(auth):
    assert _iso(NOW) == "2027-01-15T08:00:00Z"
    assert auth.identify(parse_envelope(envelope(created="2027-01-15T08:00:00.250+00:00"))) is not None
    assert auth.identify(parse_envelope(envelope(created="2027-01-15T09:00:00+01:00"))) is not None
    t = datetime.fromtimestamp(NOW, timezone.utc)
    assert auth.identify(parse_envelope(envelope(created=t.strftime("%Y-%m-%dT%H:%M:%S.123456Z")))) is not None
    assert auth.identify(parse_envelope(envelope(
        created=t.astimezone().isoformat(timespec="seconds")))) is not None


def test_password_text_garbage_and_missing_fields_are_refused(auth):
    assert "PasswordText" in refused(auth, envelope(pw_type="PasswordText"))
    assert "not an xs:dateTime" in refused(auth, envelope(created="yesterday"))
    assert "Base64" in refused(auth, envelope().replace(b"<wsse:Nonce>", b"<wsse:Nonce>***"))
    assert "needs a Nonce" in refused(auth, envelope().replace(b"Nonce>", b"Salt>"))
    assert "needs a Username" in refused(auth, envelope().replace(b"Password", b"Passphrase"))


def test_the_nonce_cache_stays_bounded_and_refuses_what_it_can_no_longer_tell_apart():
    c = NonceCache(size=3, lifetime_s=600)
    assert all(c.add(bytes([i]), NOW + i, NOW + 10) for i in range(3))
    assert c.add(b"\x09", NOW + 9, NOW + 10) and len(c) == 3      # drops the oldest (created NOW + 0)...
    assert not c.add(b"\x00", NOW + 0, NOW + 10)                   # ...and its replay can't slip through
    assert not c.add(b"\x42", NOW - 1, NOW + 10)                   # nor anything created as early
    assert c.add(b"\x43", NOW + 5, NOW + 10)                       # fresh tokens still pass
    assert len(c) == 3
    # entries older than the lifetime leave by themselves
    assert c.add(b"\x44", NOW + 700, NOW + 700) and len(c) <= 3


def test_an_account_has_one_name_however_it_logs_in(auth):
    """WS-UsernameToken on the SOAP endpoints and HTTP Digest on the images and RTSP (accounts_from_config)
    name an ONVIF account alike in the audit log (Digest said "nvr" where UsernameToken said "onvif:nvr")."""
    from pantilt_service.config import OnvifConfig, OnvifUserConfig
    from pantilt_service.edge.digest import accounts_from_config
    from tests.service.conftest import make_config
    config = make_config([])
    config.onvif = OnvifConfig(port=0, discovery=False, users=[OnvifUserConfig("nvr", "s3cret-pass", "operator")])
    [account] = accounts_from_config(config)
    assert account.principal == auth.identify(parse_envelope(envelope()))
    assert account.principal.name == "onvif:nvr"
