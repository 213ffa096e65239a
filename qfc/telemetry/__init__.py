"""Zenoh telemetry of qfc: key expressions (keys), sessions (session), the loop's publisher (publisher: the tap;
queue: its thread, or process and worker: its own process), the ground side (ground) and ``qfc router`` (router).
README "Telemetry" lists every key and field.
"""
