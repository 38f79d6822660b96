"""The edge every door is built on: who may call and from where, how slowly, and how refusals look.

A door (REST, ONVIF, MQTT, the fleet front, and the doors to come) parses its wire format, asks the
edge who is calling, calls the core, and renders the outcome through the one error table here.
"""
