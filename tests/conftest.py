import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

RIGS = ROOT / "drivers" / "sim" / "rigs"

# Tests that measure wall-clock behaviour (wire pacing, backoff, halt latency, dead-man timeouts,
# jog keep-alives, "nothing moved within t"). `make test` runs them in a second pass, apart from the
# CPU-heavy rendering and calibration tests, so that a loaded machine doesn't make them lie. A module
# that only waits for things with generous timeouts (a demo to start, a link to come back) and asserts
# no durations belongs in the first pass: its waiting hides in the CPU pass's.
TIMING_MODULES = {
    "tests.dashboard.test_api_docs",     # Swagger UI drawn within 15 s: not under the CPU pass
    "tests.dashboard.test_camera",
    "tests.dashboard.test_dashboard",
    "tests.dashboard.test_handoff",
    "tests.dashboard.test_layout_access",
    "tests.dashboard.test_operator_forms",
    "tests.dashboard.test_operator_safety",
    "tests.dashboard.test_registration_panel",
    "tests.dashboard.test_run_page",
    "tests.dashboard.test_url_credentials",
    "tests.dashboard.test_verification_panel",   # the camera answers within 5 s: not under the CPU pass
    "tests.drivers.test_camera_server",
    "tests.drivers.test_contract",
    "tests.drivers.test_driver_edge_cases",
    "tests.drivers.test_faults",
    "tests.drivers.test_flir_limit_modes",
    "tests.drivers.test_flir_sim",
    "tests.drivers.test_flir_unit",
    "tests.drivers.test_halt_between_queries",   # counts the polls a poller gets through in ~0.7 s
    "tests.drivers.test_pelco_sim",
    "tests.drivers.test_pelco_unit",
    "tests.drivers.test_sim_server",
    "tests.drivers.test_transport",
    "tests.mqtt.test_bridges",
    "tests.mqtt.test_commands",
    "tests.mqtt.test_fleet",
    "tests.mqtt.test_fleet_edge",
    "tests.mqtt.test_halt_runs_mqtt",
    "tests.mqtt.test_holes",
    "tests.mqtt.test_resilience",
    "tests.mqtt.test_safety",
    "tests.mqtt.test_track",
    "tests.mqtt.test_world",             # the fleet page's hand-off in Chromium
    "tests.onvif.test_auth",
    "tests.onvif.test_client",
    "tests.onvif.test_discovery",
    "tests.onvif.test_edge",
    "tests.onvif.test_events",           # a pull waits its Timeout, a subscription's life bounds it
    "tests.onvif.test_fuzz",
    "tests.onvif.test_loop",
    "tests.service.test_api",
    "tests.service.test_control",
    "tests.service.test_halt",
    "tests.service.test_halt_path",
    "tests.service.test_halt_runs",
    "tests.service.test_link_faults",
    "tests.service.test_load",
    "tests.service.test_misuse",
    "tests.service.test_shared_work",
    "tests.service.test_slow_clients",
    "tests.service.test_track",
    "tests.service.test_track_pelco",
    "tests.service.test_track_together",
    "tests.service.test_velocity_limits",
    "tests.service.test_verification",   # waits (25 CPU-s in minutes), on a camera that answers within 5 s
    "tests.service.test_video",
    "tests.service.test_worker",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module.__name__ in TIMING_MODULES:
            item.add_marker(pytest.mark.timing)


@pytest.fixture(scope="module")
def module_harness(request, tmp_path_factory):
    """tests/harness.py's Harness for one module's shared stacks (its tests leave them as they found them)."""
    from tests.harness import Harness
    h = Harness(tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1]))
    yield h
    h.close()
