"""The ONVIF event service (PullPoint) driven by onvif-zeep-async's own PullPoint helpers (what Home
Assistant's ONVIF integration runs), on a simulated FLIR head: the head's moves and halts arrive as
tns1:PTZController topics; subscriptions are bounded in number and life, and belong to their account."""

from __future__ import annotations

import datetime as dt
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from lxml import etree
from zeep.exceptions import Fault

from tests.onvif.conftest import NS, PASSWORD, USER, VIEWER, VIEWER_PASSWORD, arun, envelope, fault_codes, serving

TEV = "http://www.onvif.org/ver10/events/wsdl"
WSNT = "http://docs.oasis-open.org/wsn/b-2"
EVENTS_NS = {**NS, "tev": TEV, "wsnt": WSNT, "wsa": "http://www.w3.org/2005/08/addressing"}
WRAP = f'xmlns:tev="{TEV}" xmlns:wsnt="{WSNT}"'


@pytest.fixture(scope="module")
def device(tmp_path_factory):
    """One simulated FLIR head with REST and ONVIF, no camera (events need none), shared by the module."""
    with serving(tmp_path_factory.mktemp("onvif-events")) as start:
        yield start(camera=False)


def topics_of(messages) -> list[tuple[str, dict]]:
    """(topic, Data items) of zeep's NotificationMessage objects."""
    out = []
    for m in messages:
        topic = m.Topic._value_1
        msg = m.Message._value_1
        data = {i.Name: i.Value for i in (msg.Data.SimpleItem or [])}
        source = {i.Name: i.Value for i in (msg.Source.SimpleItem or [])}
        out.append((topic, {**data, "source": source.get("PTZConfigurationToken"), "op": msg.PropertyOperation}))
    return out


async def pull_until(pullpoint, want, timeout=20.0):
    """Pull (Timeout PT2S) until a message whose topic ends with ``want`` comes; all messages so far."""
    seen = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        r = await pullpoint.PullMessages({"Timeout": dt.timedelta(seconds=2), "MessageLimit": 50})
        seen += topics_of(r.NotificationMessage or [])
        if any(t.endswith(want) for t, _ in seen):
            return seen
    raise AssertionError(f"no {want} among {seen}")


def test_moves_and_a_halt_arrive_through_onvif_zeeps_pullpoint_manager(device):
    async def body():
        cam = device.camera()
        try:
            await cam.update_xaddrs()
            assert TEV in cam.xaddrs and cam.xaddrs[TEV].endswith("/onvif/events_service")
            lost = []
            manager = await cam.create_pullpoint_manager(dt.timedelta(seconds=60), lambda: lost.append(1))
            pullpoint = manager.get_service()
            ptz = await cam.create_ptz_service()
            await ptz.AbsoluteMove({"ProfileToken": device.head, "Position": {"PanTilt": {"x": 0.1, "y": 0.05}}})
            seen = await pull_until(pullpoint, "Move/Completed")
            # a property's value comes first, as it is now; then the changes
            assert seen[0] == ("tns1:PTZController/Link", {"State": "up", "source": device.head, "op": "Initialized"})
            started = [d for t, d in seen if t == "tns1:PTZController/Move/Started"]
            assert started and started[0]["source"] == device.head and started[0]["Kind"] == "absolute"
            (done,) = [d for t, d in seen if t == "tns1:PTZController/Move/Completed"]
            assert done["Reason"] == "arrived"

            await ptz.ContinuousMove({"ProfileToken": device.head, "Velocity": {"PanTilt": {"x": 0.3, "y": 0}}})
            await pull_until(pullpoint, "Move/Started")
            await ptz.Stop({"ProfileToken": device.head, "PanTilt": True})
            seen = await pull_until(pullpoint, "Move/Aborted")
            (aborted,) = [d for t, d in seen if t.endswith("Move/Aborted")]
            assert aborted["Kind"] == "velocity" and aborted["source"] == device.head

            await pullpoint.SetSynchronizationPoint()
            r = await pullpoint.PullMessages({"Timeout": dt.timedelta(seconds=2), "MessageLimit": 5})
            assert topics_of(r.NotificationMessage)[0][1]["op"] == "Initialized"

            empty = time.monotonic()
            r = await pullpoint.PullMessages({"Timeout": dt.timedelta(seconds=0.3), "MessageLimit": 5})
            assert not r.NotificationMessage and 0.25 < time.monotonic() - empty < 5   # it waited its Timeout
            assert r.TerminationTime > r.CurrentTime
            await manager.shutdown()          # Unsubscribe
            with pytest.raises(Fault) as e:
                await pullpoint.PullMessages({"Timeout": dt.timedelta(seconds=0.1), "MessageLimit": 5})
            assert "ResourceUnknownFault" in [q.localname for q in e.value.subcodes or []]
            assert not lost
        finally:
            await cam.close()
    arun(body)


def test_event_properties_list_the_topics_and_capabilities_say_pullpoint(device):
    async def body():
        cam = device.camera(VIEWER, VIEWER_PASSWORD)
        try:
            await cam.update_xaddrs()
            events = await cam.create_events_service()
            props = await events.GetEventProperties()
            assert props.FixedTopicSet is True
            assert "http://www.onvif.org/ver10/tev/topicExpression/ConcreteSet" in props.TopicExpressionDialect
            sc = await events.GetServiceCapabilities()
            assert sc.WSPullPointSupport is True and sc.MaxPullPoints >= 1
            caps = await cam.get_capabilities()
            assert caps["Events"]["WSPullPointSupport"] is True
            assert caps["Events"]["XAddr"].endswith("/onvif/events_service")
        finally:
            await cam.close()
    arun(body)
    status, root = device.soap(f'<tev:GetEventProperties {WRAP}/>', path="events_service")
    assert status == 200
    topic_set = root.find(".//{http://docs.oasis-open.org/wsn/t-1}TopicSet")
    marked = [etree.QName(e).localname for e in topic_set.iter()
              if e.get("{http://docs.oasis-open.org/wsn/t-1}topic") == "true"]
    assert {"Started", "Completed", "Aborted", "Link", "Tracking", "Run"} <= set(marked)


def create(device, extra: str = "", user=USER, password=PASSWORD):
    status, root = device.soap(f"<tev:CreatePullPointSubscription {WRAP}>{extra}</tev:CreatePullPointSubscription>",
                               user, password, path="events_service")
    address = root.findtext(".//tev:SubscriptionReference/wsa:Address", namespaces=EVENTS_NS)
    return status, root, address


def at(device, address: str, body: str, user=USER, password=PASSWORD):
    return device.soap(body, user, password, path=address.split("/onvif/", 1)[1])


def test_subscriptions_are_bounded_expire_and_belong_to_their_account(device):
    from pantilt_service.onvif.events import MAX_SUBSCRIPTIONS, MAX_TERMINATION_S
    made = []
    try:
        status, root, first = create(device, "<tev:InitialTerminationTime>PT1.5S</tev:InitialTerminationTime>")
        assert status == 200, etree.tostring(root)
        made.append(first)
        pull = (f'<tev:PullMessages {WRAP}><tev:Timeout>{{}}</tev:Timeout><tev:MessageLimit>5</tev:MessageLimit>'
                '</tev:PullMessages>')
        status, root = at(device, first, pull.format("PT0S"))     # the properties' values, at once
        assert status == 200 and root.findtext(".//wsnt:Topic", namespaces=EVENTS_NS) == "tns1:PTZController/Link"
        # its life bounds a pull's wait, and then it is gone
        t0 = time.monotonic()
        status, root = at(device, first, pull.format("PT5S"))
        assert status == 200 and time.monotonic() - t0 < 3
        status, root = at(device, first, f'<wsnt:Renew {WRAP}><wsnt:TerminationTime>PT60S</wsnt:TerminationTime>'
                                         '</wsnt:Renew>')
        assert status == 400 and "ResourceUnknownFault" in fault_codes(root)
        made.clear()
        # a long life is granted up to the bound, and the answer says what was granted
        status, root, addr = create(device, "<tev:InitialTerminationTime>PT99999S</tev:InitialTerminationTime>")
        made.append(addr)
        granted = [dt.datetime.fromisoformat(root.findtext(f".//wsnt:{k}", namespaces=EVENTS_NS).replace("Z", "+00:00"))
                   for k in ("CurrentTime", "TerminationTime")]
        assert abs((granted[1] - granted[0]).total_seconds() - MAX_TERMINATION_S) <= 2
        # another account may not pull it, renew it or end it
        for op in (pull.format("PT0S"), f"<wsnt:Unsubscribe {WRAP}/>"):
            status, root = at(device, addr, op, VIEWER, VIEWER_PASSWORD)
            assert status == 403 and "NotAuthorized" in fault_codes(root)
        with ThreadPoolExecutor(4) as pool:    # as NVRs would, side by side
            for status, root, addr in pool.map(lambda _: create(device), range(MAX_SUBSCRIPTIONS - 1)):
                assert status == 200, etree.tostring(root)
                made.append(addr)
        status, root, _ = create(device)
        assert status == 503 and "MaxPullPoints" in fault_codes(root)
    finally:
        with ThreadPoolExecutor(4) as pool:
            for status, root in pool.map(lambda a: at(device, a, f"<wsnt:Unsubscribe {WRAP}/>"), made):
                assert status == 200, etree.tostring(root)
    status, root, addr = create(device)       # room again once they are gone
    assert status == 200
    at(device, addr, f"<wsnt:Unsubscribe {WRAP}/>")


def test_a_topic_filter_picks_the_messages_and_a_wrong_one_is_refused(device):
    filt = ('<tev:Filter><wsnt:TopicExpression Dialect="http://www.onvif.org/ver10/tev/topicExpression/ConcreteSet" '
            'xmlns:tns1="http://www.onvif.org/ver10/topics">{}</wsnt:TopicExpression></tev:Filter>')
    status, root, _ = create(device, filt.format("tns1:PTZController/Teleport"))
    assert status == 400 and "InvalidFilterFault" in fault_codes(root)
    status, root, addr = create(device, filt.format("tns1:PTZController/Move/Started"))
    assert status == 200
    try:
        r = device.live.client.post(f"/heads/{device.head}/move", json={"pan_deg": 3.0, "tilt_deg": 1.0})
        assert r.status_code in (200, 202), r.text
        device.live.wait_idle(device.head)
        status, root = at(device, addr, f'<tev:PullMessages {WRAP}><tev:Timeout>PT5S</tev:Timeout>'
                                        '<tev:MessageLimit>10</tev:MessageLimit></tev:PullMessages>')
        topics = [t.text for t in root.iter(f"{{{WSNT}}}Topic")]
        assert topics and set(topics) == {"tns1:PTZController/Move/Started"}, topics
    finally:
        at(device, addr, f"<wsnt:Unsubscribe {WRAP}/>")


def test_the_events_service_answers_http_digest_and_asks_for_it(device):
    url = f"http://127.0.0.1:{device.port}/onvif/events_service"
    body = envelope(f"<tev:GetEventProperties {WRAP}/>", None, None).encode()
    headers = {"Content-Type": "application/soap+xml; charset=utf-8"}
    r = httpx.post(url, content=body, headers=headers, timeout=10)
    assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Digest")
    r = httpx.post(url, content=body, headers=headers, auth=httpx.DigestAuth(VIEWER, VIEWER_PASSWORD), timeout=10)
    assert r.status_code == 200 and b"TopicSet" in r.content


@pytest.mark.parametrize("where,body,named", [
    ("create", "<tev:InitialTerminationTime>soon</tev:InitialTerminationTime>", "InitialTerminationTime"),
    ("create", "<tev:InitialTerminationTime>2001-01-01T00:00:00Z</tev:InitialTerminationTime>", "not in the future"),
    ("pull", "<tev:Timeout>ten</tev:Timeout><tev:MessageLimit>5</tev:MessageLimit>", "Timeout"),
    ("pull", "<tev:Timeout>PT1S</tev:Timeout><tev:MessageLimit>many</tev:MessageLimit>", "MessageLimit"),
    ("pull", "<tev:Timeout>PT1S</tev:Timeout>", "MessageLimit"),
    ("service", "<tev:Timeout>PT1S</tev:Timeout><tev:MessageLimit>5</tev:MessageLimit>", "subscription's own address"),
])
def test_bad_requests_are_faults_naming_what_is_wrong(device, where, body, named):
    reason = ".//{http://www.w3.org/2003/05/soap-envelope}Text"
    if where == "create":
        status, root, _ = create(device, body)
    else:
        status, root, addr = create(device)
        try:
            pull = f"<tev:PullMessages {WRAP}>{body}</tev:PullMessages>"
            status, root = (at(device, addr, pull) if where == "pull"
                            else device.soap(pull, path="events_service"))
        finally:
            at(device, addr, f"<wsnt:Unsubscribe {WRAP}/>")
    assert status == 400 and named in root.findtext(reason), (status, etree.tostring(root))
