"""Prometheus metrics for one app (its own registry, so several apps can live in one process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class Metrics:
    def __init__(self):
        r = self.registry = CollectorRegistry()
        self.commands = Counter("pantilt_head_commands", "Commands sent to a head's unit (polls included)",
                                ["head", "command"], registry=r)
        self.errors = Counter("pantilt_head_errors", "Failed unit commands by exception class",
                              ["head", "error"], registry=r)
        self.reconnects = Gauge("pantilt_head_reconnects", "Times the head's link was reopened after a loss",
                                ["head"], registry=r)
        self.link_down = Counter("pantilt_head_link_down", "Times the service saw the head's link go down",
                                 ["head"], registry=r)
        self.latency = Histogram("pantilt_head_command_seconds", "Time a unit command takes, wire included",
                                 ["head", "command"], registry=r,
                                 buckets=(0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0))
        self.http = Counter("pantilt_http_responses", "HTTP responses by route and status",
                            ["method", "route", "status"], registry=r)
        self.audit_failures = Counter("pantilt_audit_failures", "Audit records that could not be written "
                                      "(the command they record went out all the same)", registry=r)
        self.connected = Gauge("pantilt_head_connected", "1 when the head answers", ["head"], registry=r)
        self.verification_error = Gauge("pantilt_verification_pointing_error_px",
                                        "Median pointing error (px) of the last verification of the head's active "
                                        "calibration (NaN: none yet)", ["head"], registry=r)
        self.verification_drifted = Gauge("pantilt_verification_drifted",
                                          "1 when the last verification of the active calibration said drifted, "
                                          "0 when ok (NaN: none yet)", ["head"], registry=r)

    def render(self) -> bytes:
        return generate_latest(self.registry)
