"""Zenoh telemetry of qfc: key expressions (keys), sessions (session), the loop's background publisher
(queue, publisher), the ground side (ground) and ``qfc router`` (router). README "Telemetry" lists every
key and field.
"""
