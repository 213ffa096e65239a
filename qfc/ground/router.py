"""``qfc router``: an eclipse-zenoh session in router mode (a stand-in for zenohd, which is not on PyPI).

Ground stations on other machines connect to it in client mode, and so may the companion and the plant
(``--zenoh-mode client --zenoh-connect tcp/ROUTER:7447``); a real zenohd on the same endpoint works the same.
"""

from __future__ import annotations

import signal
import threading

from qfc.ground.session import SessionSettings, open_session

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


def run_router(listen: list[str], connect: list[str] | None = None, duration: float | None = None) -> int:
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    session = open_session(SessionSettings("peer", list(listen), list(connect or [])), router=True)
    try:
        print(f"[router] zenoh router {session.zid()} listening on {', '.join(listen)}", flush=True)
        stop.wait(duration)
    finally:
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    print("[router] closed", flush=True)
    return 0
