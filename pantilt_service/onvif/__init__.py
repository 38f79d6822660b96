"""The ONVIF PTZ device (spec section 9): SOAP <-> the head-control core.

``soap`` reads and writes envelopes with a hardened parser, ``faults`` turns refusals into SOAP faults,
``wsse`` checks WS-UsernameToken digests, ``discovery`` answers WS-Discovery probes.
"""
