"""Shared fixtures: the vehicle parameters, MAVLink peers on loopback, real plant/companion processes.

Every process a test starts runs on 127.0.0.1 with a free port and is stopped at teardown, also when the
test fails. Every socket a test opens is closed at teardown.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from qfc.model import QBall2Params, load_vehicle
from qfc.procs import Child, start_plant
from tests.support import Flights, MavPeer


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """Compile the loop's and the plant's kernels (qfc.jit) once, in this process, before any test: numba keeps
    them in __pycache__, where the plant and companion processes the tests start load them. On a fresh checkout
    the first process compiles them all (about a minute on a slow 2-core machine), which a test waiting 30 s for a
    companion's hello mistook for a dead companion."""
    from qfc.sim import simulate

    simulate("hover", duration=0.05)  # the realistic plant and the default companion, diagnosers and supervisor


@pytest.fixture(autouse=True)
def fresh_warnings() -> Iterator[None]:
    """Each test starts as a new process would: no configuration warning printed yet (qfc.loop prints each one
    once per process)."""
    from qfc import loop

    printed = set(loop._WARNED)
    loop._WARNED.clear()
    yield
    loop._WARNED.clear()
    loop._WARNED.update(printed)


@pytest.fixture(scope="session")
def params() -> QBall2Params:
    """The QBall2 as configs/vehicle/qball2.toml describes it."""
    return load_vehicle("qball2")


@pytest.fixture
def mav_peer() -> Iterator[Callable[[int, int], MavPeer]]:
    """Factory of :class:`MavPeer` sockets, all closed at teardown."""
    made: list[MavPeer] = []

    def make(sysid: int, compid: int) -> MavPeer:
        peer = MavPeer(sysid, compid)
        made.append(peer)
        return peer

    yield make
    for peer in made:
        peer.close()


@pytest.fixture
def children() -> Iterator[list[Child]]:
    """Children a test starts go in this list; each is stopped at teardown."""
    started: list[Child] = []
    yield started
    for child in started:
        child.stop()


@pytest.fixture
def plant(children, tmp_path) -> Callable[..., tuple[Child, int]]:
    """Start ``qfc sitl ARGS --port 0``; returns (child, port). Stopped at teardown. Its truth log goes under
    the test's tmp_path unless ARGS name one (never into the repository's runs/)."""

    def start(*args: str) -> tuple[Child, int]:
        if "--log" not in args:
            args = (*args, "--log", str(tmp_path / f"plant-{len(children)}-truth.csv"))
        child, port = start_plant(list(args), echo=False)
        children.append(child)
        return child, port

    return start


@pytest.fixture(scope="session")
def flights(tmp_path_factory) -> Flights:
    return Flights(tmp_path_factory.mktemp("flights"))
