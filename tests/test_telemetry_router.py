"""Acceptance: publisher (the companion) and subscriber (this test) connected only through a `qfc router`
started by the test: both are zenoh clients whose one endpoint is the router's."""

from __future__ import annotations

import re
import threading
from collections import defaultdict

from qfc.ground.link import GroundLink
from qfc.ground.session import SessionSettings
from qfc.procs import Child
from tests.ground_support import tcp_endpoint, wait_until


def test_publisher_and_subscriber_through_router(children, plant):
    router_ep = tcp_endpoint()
    router = Child(["router", "--listen", router_ep], echo=False)
    children.append(router)
    router.wait_for(re.compile(r"listening on"), 20)

    samples: dict[str, list] = defaultdict(list)
    lock = threading.Lock()

    def on_sample(name, data, wall):
        with lock:
            samples[name].append(data)

    client = SessionSettings("client", [], [router_ep])
    link = GroundLink(client, "viarouter", on_sample)
    try:
        info = link.session.info
        assert len(info.routers_zid()) == 1 and info.peers_zid() == []
        zenoh_args = ["--telemetry", "--vehicle", "viarouter", "--zenoh-mode", "client", "--zenoh-connect", router_ep]
        _, port = plant("--scenario", "hover", "--duration", "3", *zenoh_args)
        fly = Child(["fly", "--scenario", "hover", "--duration", "3", "--plant", f"127.0.0.1:{port}", *zenoh_args],
                    echo=False)
        children.append(fly)
        assert fly.wait(60) == 0, fly.output
        assert wait_until(lambda: len(samples["state"]) >= 300 and len(samples["truth"]) >= 300, 5), \
            {k: len(v) for k, v in samples.items()}
        # Still only the router: the subscriber never had a direct link to the publishers.
        assert info.peers_zid() == [] and len(info.routers_zid()) == 1
        seqs = [d["seq"] for d in samples["state"]]
        assert seqs == list(range(len(seqs))), "client sessions through the router lost samples"
        assert {"state", "reference", "estimate", "thrust", "mode", "loop", "truth"} <= set(samples)
    finally:
        link.close()
    router.stop()
    assert router.proc.returncode == 0 and "[router] closed" in router.output
