"""The head-control core: the one API every front door (REST, jog socket, CLI, ONVIF, MQTT) calls.

:class:`~pantilt_service.core.control.Control` takes typed commands
(:mod:`.commands`), enforces the rules (leases, limits, halt first, newest
move wins, dead-man, deadlines and duplicates, audit) and answers with typed
outcomes (:mod:`.outcomes`) or a refusal from :mod:`.errors`.
"""
