"""The ground station: everything between the loop and a ground station, nothing the tick needs.

- zenoh telemetry: key expressions and fields (keys), sessions (session), the loop's and the plant's publishers
  (publisher: the tap; queue: its thread, or process and worker: its own process), the supervisor's mode as
  telemetry and the GCS view name it (mode), the ground side of a session (link), ``qfc router`` (router);
- the MAVLink GCS view a companion serves (gcs);
- the tools: the live dashboard (monitor), MCAP recording (record), PNG figures of a recording (plot);
- the command line of all of it (options: ``--telemetry``/``--gcs-port`` and the ground verbs).

README "Telemetry and ground station" lists every key and field.
"""
