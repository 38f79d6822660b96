"""``pantilt fleet``: every head on an MQTT broker behind one REST API and dashboard.

:mod:`.directory` is the MQTT side (retained state, availability, command round trips),
:mod:`.app` the web side. The hosts' own MQTT door is :mod:`pantilt_service.mqtt.adapter`.
"""
