"""MQTT: a service's heads on a broker (:mod:`.adapter`), the topics (:mod:`.topics`), the client
(:mod:`.client`), command payloads and replies (:mod:`.wire`), Home Assistant discovery
(:mod:`.discovery`) and a Mosquitto of our own for tests and demos (:mod:`.broker`).
``pantilt fleet`` (:mod:`pantilt_service.fleet`) is the other end: every head on the broker.
"""
